"""Fuzzing ``cbfrrt run`` with Hypothesis-generated scenario files.

Every generated file (wrong types, missing and unknown keys, NaN and infinities, huge and
negative numbers, overlapping or enclosing obstacles, empty robot lists, bad kinds,
broken TOML) goes through :func:`cbfrrt.experiments.cli.main` in-process, plan only, with a
tiny planning budget.  Every case must end with exit code 0, 1 or 2 and no traceback:

* exit 2 (bad input): exactly one line on stderr, ``cbfrrt: error: ...``, and no output
  folder (nor a staging folder beside it);
* exit 0 or 1: a complete output folder (``summary.json`` and the files it lists), no
  staging folder left, and never ``cbfrrt: internal error`` (an unexpected exception).

``max_examples`` is 200 by default (derandomized, so the suite is reproducible); set
``CBFRRT_FUZZ_EXAMPLES=5000`` for a longer, randomized campaign.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import os
import tempfile
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from cbfrrt.experiments import scenario
from cbfrrt.experiments.cli import main

_ENV_EXAMPLES = os.environ.get("CBFRRT_FUZZ_EXAMPLES")
EXAMPLES = int(_ENV_EXAMPLES) if _ENV_EXAMPLES else 200
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=_ENV_EXAMPLES is None,
                database=None, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])
BUDGET = ["--set", "planner.max_iterations=30"]
BUDGET_KEYS = {"max_iterations", "max_time_s"}  # robots' own budgets: kept small


# --------------------------------------------------------------------------- TOML out


def _key(k: str) -> str:
    bare = k and all(c.isascii() and (c.isalnum() or c in "-_") for c in k)
    return k if bare else json.dumps(k)


def toml_value(v) -> str:
    """Any generated value as an inline TOML value (``nan``, ``inf`` included)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def dump(d: dict) -> str:
    return "\n".join(f"{_key(k)} = {toml_value(v)}" for k, v in d.items()) + "\n"


# --------------------------------------------------------------------------- strategies

WEIRD_NUMBERS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 1e300, 1e-300, 5e-324, -1e-300,
                 10**30, -(10**30), 2**63 - 1, -(2**63), 0, 0.0, -0.0, -1, -1.0, -1e6, 1e6]
weird_number = st.sampled_from(WEIRD_NUMBERS)
short_text = st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=6)
small = st.floats(-10, 10, allow_nan=False)
weird_value = st.one_of(
    weird_number, short_text, st.booleans(), st.lists(small, max_size=3), st.just([]),
    st.just({}), st.dictionaries(st.sampled_from(["a", "k", "x"]), small, max_size=2),
    st.lists(st.just({"center": [1.0, 1.0]}), min_size=1, max_size=2),
)


def strategies(wild: bool):
    """The scenario-dict strategy: ``wild`` mixes weird values into every field; otherwise
    every field is plausible (the mutations of :func:`scenario_text` add the weirdness)."""

    def num(lo: float, hi: float):
        good = st.floats(lo, hi, allow_nan=False)
        return st.one_of(good, good, good, weird_number, weird_value) if wild else good

    def count(lo: int, hi: int):
        good = st.integers(lo, hi)
        return st.one_of(good, good, good, weird_number, weird_value) if wild else good

    def pick(good: list, bad: list):
        return st.sampled_from(good + bad if wild else good)

    in_box = st.lists(st.floats(-2, 8, allow_nan=False), min_size=2, max_size=2)
    point = (st.one_of(in_box, in_box, in_box, st.lists(num(-20, 20), max_size=3), weird_value)
             if wild else in_box)
    robot = st.fixed_dictionaries(
        {"name": st.one_of(st.sampled_from(["r0", "r1", "robot_2", "r0"]), weird_value)
         if wild else st.sampled_from(["r0", "r1", "robot_2"]),
         "kind": pick(["single-integrator", "single-integrator", "unicycle"],
                      ["diff-drive", "Unicycle", "", 3, "arm"]),
         "start": point, "goal": point},
        optional={"start_yaw": num(-4, 4), "goal_radius": num(0.05, 1.0),
                  "radius": num(0.02, 0.3), "u_max": num(0.1, 6), "speed": num(0.1, 2),
                  "omega_max": num(0.1, 5),
                  "unsafe_start": pick(["reject", "recover"], ["ignore", 1]),
                  # per-robot budgets override the tiny one of the command line: never
                  # huge (10**30 iterations for 1e308 s is a valid, endless request)
                  "max_iterations": st.one_of(st.integers(1, 30), *(
                      [st.sampled_from([0, -1, 1.5, "x", math.nan])] if wild else [])),
                  "max_time_s": st.one_of(st.floats(0.01, 2), *(
                      [st.sampled_from([0, -1.0, math.nan, math.inf, "x"])] if wild else []))},
    )
    vel = st.lists(st.floats(-1, 1), min_size=2, max_size=2)
    obstacle = st.one_of(
        st.fixed_dictionaries({"center": point, "radius": num(0.05, 1.0 if not wild else 2.0)},
                              optional={"velocity": st.one_of(vel, point) if wild else vel}),
        st.fixed_dictionaries({"center": point, "radius": num(0.05, 1.0)}),
        # enclosing: the whole workspace, the start or the goal inside one circle
        st.builds(lambda c, r: {"center": c, "radius": r}, in_box, st.floats(3, 50)),
        st.just({"center": [-1.0, -1.0], "radius": 0.5}),
        st.just({"center": [7.0, 7.0], "radius": 0.5, "velocity": [0.1, 0.0]}),
    )
    obstacles = st.one_of(st.lists(obstacle, max_size=6),
                          st.lists(obstacle, min_size=1, max_size=3).map(overlapping),
                          *([weird_value] if wild else []))
    planner = st.fixed_dictionaries({}, optional={
        "k": num(0.01, 5), "k1": num(0.01, 5), "k2": num(0.01, 5), "sigma2": num(0.001, 3),
        "v_ref": num(0.01, 2), "heading_gain": num(0.1, 5), "n_sub": count(1, 150),
        "edge_duration": num(0.01, 5),
        "vertex_sampling": pick(["uniform", "mixed"], ["random", 0]),
        "eta_vs": num(0, 1),
        "fewest_children_tie": pick(["newest", "oldest", "random"], ["x"]),
        "state_sampling": pick(["goal-biased", "mixed"], ["uniform"]), "eta_ss": num(0, 1),
        "max_time_s": num(0.01, 2), "margin": num(0, 0.2),
        "qp_backend": pick(["proxsuite", "daqp"], ["osqp", 0]),
        "closed_form": st.one_of(st.booleans(), weird_value) if wild else st.booleans(),
        "priority_order": st.one_of(pick(["file", "random"], ["reverse"]),
                                    st.lists(st.integers(-1, 3), max_size=3))
        if wild else pick(["file", "random"], []),
    })
    sim = st.fixed_dictionaries({}, optional={
        "physics_dt": num(1e-4, 0.01), "control_dt": num(1e-3, 0.1),
        "lookahead": num(0.01, 0.5), "tracker": pick(["plain"], ["mpc", "pid"]),
        "video_width": count(64, 640),
        "mpc": st.one_of(st.fixed_dictionaries({}, optional={"horizon": count(1, 10),
                                                             "gamma": num(0.01, 1)}),
                         *([weird_value] if wild else [])),
    })
    box = st.just([-2.0, 8.0, -2.0, 8.0])
    return st.fixed_dictionaries(
        {"name": st.one_of(st.just("fuzz"), st.just("fuzz"), weird_value) if wild
         else st.just("fuzz"),
         "bounds": st.one_of(box, box, st.lists(num(-10, 10), max_size=5), weird_value)
         if wild else box,
         "robots": st.one_of(st.lists(robot, min_size=1, max_size=3), st.just([]), weird_value)
         if wild else st.lists(robot, min_size=1, max_size=2)},
        optional={"type": pick(["mobile", "mobile"], ["arm", "bogus", 1]),
                  "description": st.one_of(short_text, weird_value) if wild else short_text,
                  "seed": st.one_of(st.integers(0, 2**32), weird_number) if wild
                  else st.integers(0, 2**32),
                  "obstacles": obstacles,
                  "planner": st.one_of(planner, planner, weird_value) if wild else planner,
                  "sim": st.one_of(sim, weird_value) if wild else sim},
    )


def overlapping(obstacles: list[dict]) -> list[dict]:
    """Add a circle overlapping the first one (the same centre, a bit larger)."""
    o = obstacles[0]
    if isinstance(o, dict) and isinstance(o.get("radius"), (int, float)):
        return obstacles + [{"center": o.get("center"), "radius": o["radius"] * 1.5}]
    return obstacles


WILD, TAME = strategies(wild=True), strategies(wild=False)


def _paths(d, prefix=()):
    """Every (path, container) of nested dicts and lists in d."""
    yield prefix, d
    items = d.items() if isinstance(d, dict) else enumerate(d) if isinstance(d, list) else []
    for k, v in items:
        if isinstance(v, (dict, list)):
            yield from _paths(v, (*prefix, k))


@st.composite
def scenario_text(draw) -> str:
    """A scenario file: a generated dict (wild or tame), then up to 3 mutations (delete a
    key or an item, add an unknown key, replace a value by a weird one, replace a number
    by a weird number), or broken TOML."""
    if draw(st.integers(0, 19)) == 0:  # 5%: not valid TOML (or TOML of the wrong shape)
        return draw(st.sampled_from([
            "", "name = ", "[[robots]\nname = 'r'", "robots = [1, 2", "= 3", "\x00",
            "bounds = [nan, nan, nan, nan]\n", "[robots]\nname = 1\n", "a.b.c = 1\na = 2\n",
            "name = 'x'\nname = 'y'\n",
        ]) | short_text)
    wild = draw(st.integers(0, 2)) == 0  # a third wild, two thirds tame + mutations
    d = copy.deepcopy(draw(WILD if wild else TAME))  # st.just values are shared
    for _ in range(draw(st.sampled_from([0, 0, 1, 2, 3]))):
        containers = [c for _, c in _paths(d) if isinstance(c, dict) or c]
        target = draw(st.sampled_from(containers))
        op = draw(st.sampled_from(["delete", "unknown", "replace", "number", "number"]))
        if op == "number":  # a weird number where a number is expected: the type is right
            leaves = [(c, k) for _, c in _paths(d)
                      for k, v in (c.items() if isinstance(c, dict) else enumerate(c))
                      if isinstance(v, (int, float)) and not isinstance(v, bool)
                      and k not in BUDGET_KEYS]
            if leaves:
                c, k = draw(st.sampled_from(leaves))
                c[k] = draw(weird_number)
            continue
        if isinstance(target, dict):
            keys = list(target)
            if op == "unknown" or not keys:
                key = draw(st.sampled_from(["colour", "Radius", "robots_", "extra", "K"]))
                target[key] = copy.deepcopy(draw(weird_value))
            elif op == "delete":
                del target[draw(st.sampled_from(keys))]
            else:
                target[draw(st.sampled_from(keys))] = copy.deepcopy(draw(weird_value))
        elif isinstance(target, list) and target:
            i = draw(st.integers(0, len(target) - 1))
            if op == "delete":
                del target[i]
            else:
                target[i] = copy.deepcopy(draw(weird_value))
    return dump(d)


# --------------------------------------------------------------------------- the check


def run_case(text: str) -> tuple[int, str]:
    with tempfile.TemporaryDirectory(prefix="cbfrrt-fuzz-") as tmp:
        tmp = Path(tmp)
        path = tmp / "scenario.toml"
        path.write_text(text, encoding="utf-8")
        out = tmp / "out"
        err, std = io.StringIO(), io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
            rc = main(["run", str(path), "--plan-only", "--no-recording", "--out", str(out),
                       "-q", *BUDGET])
        stderr = err.getvalue()
        note = f"exit {rc}, stderr {stderr!r}\nscenario:\n{text}"
        assert rc in (0, 1, 2), note
        assert "Traceback" not in stderr and "Traceback" not in std.getvalue(), note
        assert "internal error" not in stderr, note
        leftovers = sorted(p.name for p in tmp.iterdir() if p.name not in ("scenario.toml",
                                                                            "out"))
        assert not leftovers, f"staging folders left: {leftovers}\n{note}"
        if rc == 2:
            lines = stderr.strip("\n").split("\n")
            assert len(lines) == 1 and lines[0].startswith("cbfrrt: error: "), note
            assert not out.exists(), note
        else:
            summary = json.loads((out / "summary.json").read_text())
            missing = [f for f in summary["artifacts"].values() if not (out / f).is_file()]
            assert not missing, f"missing {missing}\n{note}"
            assert summary["success"] == (rc == 0), note
        return rc, stderr


@FUZZ
@given(scenario_text())
def test_fuzzed_scenarios_end_cleanly(text):
    rc, _ = run_case(text)
    event(f"exit {rc}")  # pytest --hypothesis-show-statistics: the mix of outcomes


# --------------------------------------------------------------------------- fixed cases


def _single_robot() -> dict:
    return tomllib.loads((scenario.SCENARIO_DIR / "single-robot.toml").read_bytes().decode())


def test_toml_writer_round_trips():
    d = _single_robot()
    assert tomllib.loads(dump(d)) == d
    weird = {"a": [math.inf, -math.inf, 10**30], "b": {"c d": [], "e": {}}}
    assert tomllib.loads(dump(weird)) == weird
    assert math.isnan(tomllib.loads(dump({"x": math.nan}))["x"])


@pytest.mark.parametrize("edit", [
    lambda d: d.update(robots=[]),
    lambda d: d["planner"].update(k=math.nan),
    lambda d: d["planner"].update(edge_duration=math.inf),
    lambda d: d["planner"].update(n_sub=10**30),
    lambda d: d["robots"][0].update(radius=-1.0),
    lambda d: d["robots"][0].update(kind="diff-drive"),
    lambda d: d["robots"][0].pop("goal"),
    lambda d: d.update(colour="red"),
    lambda d: d["obstacles"].append({"center": [3.0, 3.0], "radius": 40.0}),  # encloses all
    lambda d: d.update(bounds=[8.0, -2.0, -2.0, 8.0]),
    lambda d: d.update(type="bogus"),
], ids=["empty-robots", "nan-gain", "inf-edge", "huge-n_sub", "negative-radius", "bad-kind",
        "missing-goal", "unknown-key", "enclosing-obstacle", "reversed-bounds", "bad-type"])
def test_known_bad_inputs_are_exit_2(edit):
    d = _single_robot()
    edit(d)
    rc, stderr = run_case(dump(d))
    assert rc == 2, stderr


@pytest.mark.parametrize("edit", [
    lambda d: None,
    # overlapping circles (one inside another) are a valid, if odd, scene
    lambda d: d["obstacles"].append({"center": [1.5, 1.5], "radius": 0.7}),
    lambda d: d["planner"].update(max_time_s=86400.0),  # the largest budget allowed
    lambda d: d["robots"][0].update(unsafe_start="recover", start=[1.4, 1.4]),
], ids=["as-is", "overlapping", "huge-time-budget", "start-inside-recover"])
def test_valid_variants_run(edit):
    d = _single_robot()
    edit(d)
    rc, stderr = run_case(dump(d))
    assert rc in (0, 1), stderr


# --------------------------------------------------------------------------- flags


def run_argv(argv: list[str], tmp: Path) -> tuple[int, str]:
    """``cbfrrt run`` in-process with ``argv`` (plan only, tiny budget) from ``tmp``: exit
    0 or 1 with a complete output, or exit 2 with one line and nothing written."""
    out = tmp / "out"
    err, std = io.StringIO(), io.StringIO()
    cwd = os.getcwd()
    try:
        os.chdir(tmp)
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
            try:
                rc = main(["run", *argv, "--plan-only", "--no-recording", "--out", str(out),
                           "-q", *BUDGET])
            except SystemExit as exc:  # a usage error, from argparse
                rc = exc.code
    finally:
        os.chdir(cwd)
    stderr = err.getvalue()
    note = f"argv {argv!r}: exit {rc}, stderr {stderr!r}"
    assert rc in (0, 1, 2), note
    assert "Traceback" not in stderr and "internal error" not in stderr, note
    if rc == 2:
        assert len(stderr.strip("\n").split("\n")) == 1, note
        assert not out.exists(), note
    else:
        assert (out / "summary.json").is_file(), note
    assert not [p for p in tmp.iterdir() if p.name.startswith(".")], note
    return rc, stderr


set_values = st.lists(st.sampled_from(
    ["1", "0.5", "-1", "x", "mpc", '"s"', "[1, 2]", "\n", "\r\n", "[sim]", "physics_dt = 0.5",
     "k2 = 3", "#", " ", "\0", "nan", "inf", "=", "{a = 1}", '"""a\nb"""', "1e999", "true"]),
    min_size=1, max_size=5).map("".join)
set_keys = st.sampled_from(["planner.k", "planner.max_iterations", "sim.tracker", "description",
                            "name", "seed", "planner", "robots", "bounds", "planner.k.x"])


@settings(max_examples=100, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(set_keys, set_values)
def test_fuzzed_set_values_end_cleanly(tmp_path_factory, key, value):
    """No value is cut at a line break: it is one TOML value, a bare word, or an error."""
    with tempfile.TemporaryDirectory(prefix="cbfrrt-fuzz-") as tmp:
        rc, _ = run_argv(["single-robot", "--set", f"{key}={value}"], Path(tmp))
    if "\n" in value or "\r" in value:
        multi_line_string = value.count('"""') >= 2
        assert rc == 2 or multi_line_string, f"{key}={value!r} was accepted"
    event(f"exit {rc}")


scenario_names = st.one_of(
    st.sampled_from(scenario.available() + ["", " ", ".", "..", "/", "-", "x.toml", "X.TOML",
                                            "single-robot/", "./single-robot", "a" * 300]),
    st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=12),
)


@settings(max_examples=80, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(scenario_names, st.booleans())
def test_fuzzed_scenario_names_end_cleanly(name, shadow):
    """Any name: the bundled scenario, or a path, or one line and exit 2; a folder of the
    same name in the current folder (``shadow``) changes nothing."""
    if name.startswith("-"):
        name = "./" + name  # an option to argparse, not a name
    with tempfile.TemporaryDirectory(prefix="cbfrrt-fuzz-") as tmp:
        if shadow and name and "/" not in name and "\0" not in name and len(name) < 200 \
                and not name.startswith(".") and name != "out":  # hidden: a staging folder
            (Path(tmp) / name).mkdir(exist_ok=True)
        rc, _ = run_argv([name], Path(tmp))
    bundled = name in scenario.available()
    assert (rc in (0, 1)) if bundled else rc == 2, (name, rc)  # 1: the tiny budget

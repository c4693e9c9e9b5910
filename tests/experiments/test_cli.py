"""The ``cbfrrt`` command line: outputs, determinism, budgets, bad inputs, bench.

Most runs call :func:`cbfrrt.experiments.cli.main` in-process (fast); one bad input runs the
installed console script as a subprocess to show that the user never sees a traceback.
"""

from __future__ import annotations

import copy
import json
import math
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfrrt.experiments import scenario
from cbfrrt.experiments.cli import main

BIN = Path(sys.executable).parent
SUMMARY_KEYS = {"scenario", "seed", "success", "plan_time_s", "tree_nodes", "qp_solves",
                "qp_infeasible", "path_length", "min_barrier", "versions", "artifacts", "robots"}
FILES = {"summary.json", "path.npz", "tree.npz", "plot.png", "recording.rrd"}


def rerun_binary() -> str | None:
    cand = BIN / "rerun"
    return str(cand) if cand.exists() else shutil.which("rerun")


def base_dict() -> dict:
    return tomllib.loads((scenario.SCENARIO_DIR / "single-robot.toml").read_bytes().decode())


class Raw(str):
    """A TOML value written verbatim (e.g. ``nan``)."""


def _value(v) -> str:
    if isinstance(v, Raw):
        return str(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and math.isnan(v):
            return "nan"
        if isinstance(v, float) and math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(type(v))


def dump_toml(d: dict, prefix: str = "") -> str:
    """A small TOML writer for scenario dicts (scalars, arrays, tables, arrays of tables)."""
    lines = []
    tables, arrays = {}, {}
    for k, v in d.items():
        if isinstance(v, dict):
            tables[k] = v
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays[k] = v
        else:
            lines.append(f"{k} = {_value(v)}")
    for k, items in arrays.items():
        for item in items:
            lines.append(f"\n[[{prefix}{k}]]")
            lines.append(dump_toml(item, f"{prefix}{k}."))
    for k, v in tables.items():
        lines.append(f"\n[{prefix}{k}]")
        lines.append(dump_toml(v, f"{prefix}{k}."))
    return "\n".join(lines)


def test_dump_toml_round_trips():
    d = base_dict()
    assert tomllib.loads(dump_toml(d)) == d


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    rc = main(["run", "single-robot", "--plan-only", "--out", str(out), "-q"])
    return rc, out


# --------------------------------------------------------------------------- a good run


def test_run_plan_only_writes_everything(good_run):
    rc, out = good_run
    assert rc == 0
    assert FILES <= {p.name for p in out.iterdir()}
    s = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(s)
    assert s["scenario"] == "single-robot" and s["seed"] == 0 and s["success"] is True
    assert s["plan_time_s"] > 0 and s["tree_nodes"] >= 2 and s["qp_solves"] >= 0
    assert s["qp_infeasible"] == 0 and s["path_length"] > math.dist([-1, -1], [7, 7]) - 0.3
    assert s["min_barrier"] >= -1e-9
    assert {"python", "numpy", "proxsuite", "daqp"} <= set(s["versions"])
    assert set(s["artifacts"].values()) == FILES
    assert all((out / f).is_file() for f in s["artifacts"].values())
    (r,) = s["robots"]
    assert r["name"] == "robot0" and r["plan_success"] is True and r["start_safe"] is True
    assert r["tree_nodes"] == s["tree_nodes"]

    with np.load(out / "path.npz") as z:
        path = z["robot0"]
        assert path.ndim == 2 and path.shape[1] == 3 and len(path) >= 2  # (K, 3): t, x, y
        assert np.all(np.diff(path[:, 0]) > 0)
        np.testing.assert_allclose(path[0, 1:], [-1.0, -1.0])
        assert np.linalg.norm(path[-1, 1:] - [7.0, 7.0]) <= 0.3 + 1e-12
        assert z["obstacle_xy"].shape == (8, 2)
        assert z["obstacle_radius"].shape == (8,)
        assert z["obstacle_velocity"].shape == (8, 2)
        np.testing.assert_array_equal(z["robot_radius"], [0.1])
    with np.load(out / "tree.npz") as z:
        n = len(z["robot0_vertex_states"])
        assert n == s["tree_nodes"]
        assert z["robot0_edge_offsets"][-1] == len(z["robot0_edge_states"])
    assert (out / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "recording.rrd").stat().st_size > 0
    # no staging folder is left next to the output
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


@pytest.mark.skipif(rerun_binary() is None, reason="rerun binary not installed")
def test_recording_passes_rerun_verify(good_run):
    _, out = good_run
    proc = subprocess.run([rerun_binary(), "rrd", "verify", str(out / "recording.rrd")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_same_seed_same_path(good_run, tmp_path):
    _, out = good_run
    rc = main(["run", "single-robot", "--plan-only", "--seed", "0", "--no-recording", "-q",
               "--out", str(tmp_path / "again")])
    assert rc == 0
    with np.load(out / "path.npz") as a, np.load(tmp_path / "again" / "path.npz") as b:
        assert set(a.files) == set(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])
    with np.load(out / "tree.npz") as a, np.load(tmp_path / "again" / "tree.npz") as b:
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])
    assert not (tmp_path / "again" / "recording.rrd").exists()


def test_budget_too_small_exits_1_and_still_writes(tmp_path, capsys):
    out = tmp_path / "fail"
    rc = main(["run", "single-robot", "--plan-only", "--out", str(out),
               "--set", "planner.max_iterations=2"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "run failed" in err
    assert FILES <= {p.name for p in out.iterdir()}
    s = json.loads((out / "summary.json").read_text())
    assert s["success"] is False and s["path_length"] is None
    assert "iteration budget" in s["robots"][0]["stop_reason"]
    with np.load(out / "path.npz") as z:
        assert z["robot0"].shape == (0, 3)


# --------------------------------------------------------------------------- bad inputs


def _edit(d, path, value):
    node = d
    for p in path[:-1]:
        node = node[p]
    if value is DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value


DELETE = object()

# name -> list of (path, value) edits of the single-robot scenario
BAD_FILES = {
    "wrong-type-radius": [(("obstacles", 0, "radius"), "0.3")],
    "nan-radius": [(("obstacles", 0, "radius"), math.nan)],
    "inf-radius": [(("obstacles", 0, "radius"), math.inf)],
    "nan-start": [(("robots", 0, "start"), [math.nan, 0.0])],
    "negative-radius": [(("obstacles", 0, "radius"), -0.3)],
    "negative-robot-radius": [(("robots", 0, "radius"), -0.1)],
    "zero-edge-duration": [(("planner", "edge_duration"), 0.0)],
    "zero-sub-steps": [(("planner", "n_sub"), 0)],
    "unknown-key-top": [(("colour",), "red")],
    "unknown-key-nested": [(("planner", "kk"), 1.0)],
    "unknown-key-robot": [(("robots", 0, "wheel"), 1.0)],
    "goal-inside-obstacle": [(("robots", 0, "goal"), [1.5, 1.5])],
    "start-inside-obstacle": [(("robots", 0, "start"), [1.5, 1.4]),
                              (("robots", 0, "unsafe_start"), "reject")],
    "start-out-of-bounds": [(("robots", 0, "start"), [-3.0, -1.0])],
    "goal-out-of-bounds": [(("robots", 0, "goal"), [7.0, 8.5])],
    "empty-robot-list": [(("robots",), [])],
    "no-robots": [(("robots",), DELETE)],
    "bad-bounds": [(("bounds",), [8.0, -2.0, -2.0, 8.0])],
    "bad-sampling": [(("planner", "vertex_sampling"), "nearest")],
}


def _bad_file(tmp_path, name) -> Path:
    d = copy.deepcopy(base_dict())
    for path, value in BAD_FILES[name]:
        _edit(d, path, value)
    p = tmp_path / f"{name}.toml"
    p.write_text(dump_toml(d), encoding="utf-8")
    return p


def assert_bad_input(argv, tmp_path, capsys, out):
    rc = main(argv)
    cap = capsys.readouterr()
    assert rc == 2, cap.err
    lines = cap.err.strip("\n").split("\n")
    assert len(lines) == 1 and lines[0].startswith("cbfrrt: error: "), cap.err
    assert "Traceback" not in cap.err and cap.out == ""
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]
    return lines[0]


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_scenario_file(name, tmp_path, capsys):
    path = _bad_file(tmp_path, name)
    out = tmp_path / "out"
    msg = assert_bad_input(["run", str(path), "--plan-only", "--out", str(out)], tmp_path,
                           capsys, out)
    assert str(path) in msg or path.name in msg


RAW_FILES = {
    "malformed": b"name = \n[[robots",
    "not-utf8": b"name = \"\xff\xfe\"\n",
}


@pytest.mark.parametrize("name", sorted(RAW_FILES))
def test_unparsable_file(name, tmp_path, capsys):
    path = tmp_path / f"{name}.toml"
    path.write_bytes(RAW_FILES[name])
    out = tmp_path / "out"
    msg = assert_bad_input(["run", str(path), "--plan-only", "--out", str(out)], tmp_path,
                           capsys, out)
    assert ("malformed TOML" in msg) if name == "malformed" else ("cannot read" in msg)


@pytest.mark.parametrize("target", ["no-such-scenario", "missing.toml", "dir/missing.toml"])
def test_unknown_scenario(target, tmp_path, capsys):
    out = tmp_path / "out"
    msg = assert_bad_input(["run", target, "--plan-only", "--out", str(out)], tmp_path,
                           capsys, out)
    assert "single-robot" in msg if target == "no-such-scenario" else "no such" in msg


def test_unreadable_file(tmp_path, capsys):
    """A path that names a folder, not a file (root can read any mode-000 file)."""
    d = tmp_path / "folder.toml"
    d.mkdir()
    out = tmp_path / "out"
    assert_bad_input(["run", str(d), "--plan-only", "--out", str(out)], tmp_path, capsys, out)


@pytest.mark.parametrize("item", [
    "planner.k",  # no '='
    "planner.k=abc",  # string for a float
    "planner.k=-1",  # negative gain
    "planner.kk=1",  # unknown key
    "planner.k.x=1",  # k is not a table
    "robots.radius=1",  # robots is a list, not a table
    "planner.edge_duration=0",
    "planner.max_iterations=nan",
    "planner.k=1\n[sim]\nphysics_dt=0.5",  # a second table, once silently dropped
    "planner.k=1\nplanner.k2=3",  # a second key
    "planner.k=1\r\n[sim]",
    "description=one\ntwo",  # a bare word with a line break
    "description=a\0b",
])
def test_bad_set(item, tmp_path, capsys):
    out = tmp_path / "out"
    assert_bad_input(["run", "single-robot", "--plan-only", "--out", str(out), "--set", item],
                     tmp_path, capsys, out)


def test_unicycle_paper_start_rejected(tmp_path, capsys):
    """The paper's unicycle start lies inside a circle: 'reject' refuses it."""
    d = tomllib.loads((scenario.SCENARIO_DIR / "unicycle-paper-start.toml").read_bytes().decode())
    d["robots"][0]["unsafe_start"] = "reject"
    path = tmp_path / "u.toml"
    path.write_text(dump_toml(d), encoding="utf-8")
    out = tmp_path / "out"
    msg = assert_bad_input(["run", str(path), "--plan-only", "--out", str(out)], tmp_path,
                           capsys, out)
    assert "start" in msg and "inside obstacles[2]" in msg


def test_subprocess_bad_input_has_no_traceback(tmp_path):
    exe = BIN / "cbfrrt"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "cbfrrt.experiments.cli"]
    path = _bad_file(tmp_path, "nan-radius")
    out = tmp_path / "out"
    proc = subprocess.run(cmd + ["run", str(path), "--plan-only", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert len(proc.stderr.strip("\n").split("\n")) == 1, proc.stderr
    assert "Traceback" not in proc.stderr and "obstacles[0].radius" in proc.stderr
    assert not out.exists()


# --------------------------------------------------------------------------- bench


def test_bench_writes_results(tmp_path, capsys):
    out = tmp_path / "bench"
    rc = main(["bench", "single-robot", "--seeds", "2", "--first-seed", "3", "--out", str(out),
               "--backends", "proxsuite,closed-form,daqp", "--set", "planner.max_iterations=400"])
    cap = capsys.readouterr()
    assert rc == 0
    assert "median time / proxsuite" in cap.out and "single-robot" in cap.out
    assert "CPU:" in cap.out and "proxsuite 0.8" in cap.out
    res = json.loads((out / "results.json").read_text())
    assert res["configs"] == ["proxsuite", "closed-form", "daqp"]
    assert res["seeds"] == {"first": 3, "count": 2}
    assert res["overrides"] == {"planner.max_iterations": 400}
    for cfg in res["configs"]:
        entry = res["scenarios"]["single-robot"][cfg]
        assert [r["seed"] for r in entry["records"]] == [3, 4]
        s = entry["summary"]
        assert s["n"] == 2 and 0 <= s["success_ci95"][0] <= s["success_ci95"][1] <= 1
        assert s["plan_time_p90_s"] >= s["plan_time_median_s"] > 0
    # the configurations plan the same trees (exact shortcuts, solvers agree)
    nodes = {c: [r["tree_nodes"] for r in res["scenarios"]["single-robot"][c]["records"]]
             for c in res["configs"]}
    assert nodes["closed-form"] == nodes["daqp"] == nodes["proxsuite"]
    assert (out / "results.md").read_text().startswith("# cbfrrt bench")


@pytest.mark.parametrize("argv", [
    ["bench", "single-robot", "--backends", "cvxopt"],
    ["bench", "no-such-scenario", "--seeds", "1"],
    ["bench", "single-robot", "--seeds", "1", "--set", "planner.k=abc"],
])
def test_bench_bad_input(argv, tmp_path, capsys):
    out = tmp_path / "out"
    assert_bad_input(argv + ["--out", str(out)], tmp_path, capsys, out)


@pytest.mark.parametrize("argv, words", [
    (["run", "single-robot", "--seed", "-1"], "0..9223372036854775807"),
    (["run", "single-robot", "--seed", "1.5"], "whole number"),
    (["run", "single-robot", "--seed", str(2**63)], "0..9223372036854775807"),
    (["bench", "single-robot", "--seeds", "0"], ">= 1, got 0"),
    (["bench", "single-robot", "--seeds", "-1"], ">= 1, got -1"),
    (["bench", "planner", "--seeds", "1000000000000"], "at most 1,000,000"),
    (["bench", "planner", "--first-seed", str(2**63 - 1), "--seeds", "2"], "largest seed"),
    (["sweep", "single-robot", "--seeds", "1000001"], "at most 1,000,000"),
    (["sweep", "single-robot", "--first-seed", "-3"], "0..9223372036854775807"),
    (["campaign", "--robustness-seeds", "0"], ">= 1"),
])
def test_bad_seed_flags_are_usage_errors(argv, words, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert words in one_line(err) and "Traceback" not in err and "internal error" not in err
    assert not (tmp_path / "runs").exists()


def one_line(text: str) -> str:
    lines = text.strip("\n").split("\n")
    assert len(lines) == 1, text
    return lines[0]


@pytest.mark.parametrize("argv", [
    ["run", "single-robot", "--out", ""], ["run", "single-robot", "--out", " "],
    ["bench", "planner", "--out", ""], ["bench", "multi", "--report", ""],
    ["bench", "planner", "--backends", ""],
    ["sweep", "single-robot", "--out", ""], ["sweep", "single-robot", "--levels", ""],
    ["sweep", "single-robot", "--ray", ""], ["campaign", "--scenarios", ""],
    ["campaign", "--out", ""], ["campaign", "--report", ""], ["campaign", "--ray", ""],
], ids=lambda a: " ".join(a) + "''")
def test_empty_flag_values_are_errors(argv, tmp_path, monkeypatch, capsys):
    """An empty value is never taken for the default."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "must not be empty" in one_line(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- names, paths


def test_bare_name_is_the_bundled_scenario_even_if_shadowed(tmp_path, monkeypatch, capsys):
    """A folder or a file named like a bundled scenario in the current folder is not read:
    a bare name is the bundled scenario, a path is a path."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "single-robot").mkdir()
    (tmp_path / "unicycle").write_text("this is not TOML [")
    for name in ("single-robot", "unicycle"):
        assert scenario.resolve(name) == scenario.SCENARIO_DIR / f"{name}.toml"
    rc = main(["run", "single-robot", "--plan-only", "--no-recording", "-q", "--out", "o"])
    assert rc == 0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["scenario"] == "single-robot"
    msg = assert_bad_input(["run", "./single-robot", "--plan-only", "--out", "p"], tmp_path,
                           capsys, tmp_path / "p")
    assert "no such scenario file" in msg
    msg = assert_bad_input(["run", "./unicycle", "--plan-only", "--out", "p"], tmp_path,
                           capsys, tmp_path / "p")
    assert "malformed TOML" in msg


def test_a_local_file_needs_a_path(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    d = base_dict()
    d["name"] = "mine"
    (tmp_path / "mine").write_text(dump_toml(d), encoding="utf-8")
    msg = assert_bad_input(["run", "mine", "--plan-only", "--out", "o"], tmp_path, capsys,
                           tmp_path / "o")
    assert "unknown scenario 'mine'" in msg and "./mine" in msg
    assert main(["run", "./mine", "--plan-only", "--no-recording", "-q", "--out", "o"]) == 0
    with pytest.raises(ValueError, match="no such scenario file"):  # a path by its suffix
        scenario.resolve("X.TOML")


def test_set_value_is_one_toml_value_or_an_error():
    """Whatever follows a line break is never dropped: parse_value returns what TOML
    parses for the whole text, or the bare word itself, or raises."""

    @settings(max_examples=300, deadline=None, derandomize=True, database=None)
    @given(st.lists(st.sampled_from(["1", "2.5", "x", '"s"', "[1, 2]", "\n", "\r\n",
                                     "[sim]", "k = 3", "#c", " ", '"""a\nb"""', "=", "{a=1}"]),
                    min_size=1, max_size=6).map("".join))
    def check(text):
        try:
            value = scenario.parse_value(text, "--set k")
        except ValueError as err:
            assert "\n" not in str(err)
            return
        try:
            assert tomllib.loads(f"v = {text}") == {"v": value}
        except tomllib.TOMLDecodeError:
            assert value == text and not any(c in text for c in "\n\r")

    check()


def test_bench_execute_reports_mujoco_safety(tmp_path):
    """--execute adds executed figures measured by MuJoCo (reached goal, contacts, clearance)."""
    out = tmp_path / "bench"
    code = main(["bench", "single-robot", "--seeds", "1", "--backends", "closed-form",
                 "--execute", "--no-qp-instances", "--no-plots", "--out", str(out)])
    assert code == 0
    res = json.loads((out / "results.json").read_text())
    ex = res["execution"]["single-robot"]
    assert ex["n"] == 1 and ex["reached_goal"] == 1 and ex["runs_with_collision"] == 0
    assert ex["min_clearance_m"] > 0 and ex["realtime_factor_median"] > 0
    assert "Executed in MuJoCo" in (out / "results.md").read_text()


@pytest.mark.parametrize("argv, words", [
    (["bench", "multi", "two-link-arm"], "needs two or more mobile robots: two-link-arm is an arm"),
    (["bench", "multi", "single-robot"], "single-robot has 1 mobile robot"),
    (["bench", "multi", "four-robots", "unicycle"], "unicycle has 1 mobile robot"),
    (["bench", "loop", "two-link-arm"], "bench loop needs mobile robots"),
    (["bench", "loop", "baxter-7dof"], "baxter-7dof is an arm scenario"),
    (["bench", "revision", "two-link-arm", "--baseline", "none"], "bench revision needs mobile"),
    (["bench", "arm", "single-robot"], "bench arm needs an arm scenario"),
    (["bench", "arm", "two-link-arm", "four-robots-mpc"], "four-robots-mpc has 4 mobile"),
])
def test_bench_on_the_wrong_kind_of_scenario_is_exit_2(argv, words, tmp_path, capsys):
    out = tmp_path / "out"
    msg = assert_bad_input(argv + ["--seeds", "1", "--out", str(out)], tmp_path, capsys, out)
    assert words in msg


def test_bench_revision_worker_failure_is_one_line(tmp_path, monkeypatch, capsys):
    from cbfrrt.experiments.bench import revision

    real = subprocess.run

    def failing(cmd, *a, **kw):
        if "cbfrrt.experiments.bench.revision" not in cmd:
            return real(cmd, *a, **kw)
        return subprocess.CompletedProcess(cmd, 1, "", "Traceback (most recent call last):\n"
                                           '  File "x.py", line 1\nKeyError: \'boom\'\n')

    monkeypatch.setattr(revision.subprocess, "run", failing)
    rc = main(["bench", "revision", "single-robot", "--baseline", "none", "--seeds", "1"])
    err = capsys.readouterr().err
    assert rc == 1 and one_line(err) == ("cbfrrt: error: bench revision: the 'after' worker "
                                         "failed on single-robot: KeyError: 'boom'")


def test_bench_revision_takes_a_scenario_file_by_path(tmp_path, monkeypatch, capsys):
    """The workers run in a folder of their own: a relative path still reaches them."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.toml").write_text(dump_toml(base_dict()), encoding="utf-8")
    rc = main(["bench", "revision", "mine.toml", "--baseline", "none", "--seeds", "1",
               "--set", "planner.max_iterations=200"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "== mine.toml: 1 seeds" in cap.out and "identical on 1/1 seeds" in cap.out


def test_the_widest_allowed_workspace_gets_a_video(tmp_path):
    """MuJoCo caps an orthographic camera's fovy below 180 (m): past 170 m the top camera
    is a perspective one, so a workspace the schema allows never fails after planning."""
    half, out = 1e6, tmp_path / "o"
    rc = main(["run", "single-robot", "--no-recording", "-q", "--out", str(out),
               "--set", f"bounds=[{-half}, {half}, {-half}, {half}]",
               "--set", "sim.video_width=64", "--set", "sim.video_height=64",
               "--set", "sim.extra_time_s=0"])
    assert rc == 0 and (out / "video.mp4").stat().st_size > 0
    from cbfrrt.experiments.mobile.execute import build_scene
    from cbfrrt.sim.video import render_frame

    scene = build_scene(scenario.load("single-robot", {"bounds": [-half, half, -half, half]}))
    frame = render_frame(scene.render_model, scene.render_data(), width=64, height=64)
    assert frame.std() > 5  # the floor grid and the workspace outline are in the frame

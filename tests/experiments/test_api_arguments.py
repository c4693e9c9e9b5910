"""The Python API's arguments: ``scenario.load``, ``Family.plan``, ``RunOptions`` and
``cbfrrt.experiments.run.run`` refuse a wrong type with a ``TypeError`` and a bad value with
a ``ValueError``, each naming the argument (Hypothesis draws the wrong ones); paths may be
any ``os.PathLike``; ``seed=None`` draws a seed from the OS, uses it and records it."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path, PurePath

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfrrt.experiments import families, scenario
from cbfrrt.experiments.errors import InputError
from cbfrrt.experiments.families.base import MAX_SEED, RunOptions, check_seed
from cbfrrt.experiments.run import run

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True, database=None)
BUDGET = {"planner.max_iterations": 30}
BUNDLED = scenario.SCENARIO_DIR / "single-robot.toml"
DEEP: list = [1]
for _ in range(20):
    DEEP = [DEEP]


class FsPath:
    """A minimal ``os.PathLike`` that is not a ``pathlib.Path``."""

    def __init__(self, path):
        self.path = str(path)

    def __fspath__(self) -> str:
        return self.path


not_a_name = st.one_of(
    st.none(), st.integers(), st.floats(), st.booleans(), st.binary(max_size=8),
    st.lists(st.text(max_size=3), max_size=2), st.dictionaries(st.text(max_size=2),
                                                                st.integers(), max_size=2),
    st.just(PurePath("x").parts), st.builds(object),
)


@pytest.fixture(scope="module")
def scn():
    return scenario.load("single-robot", BUDGET)


# --------------------------------------------------------------------------- scenario.load


@SETTINGS
@given(not_a_name)
def test_load_refuses_what_is_not_a_name_or_path(value):
    with pytest.raises(TypeError, match="name_or_path"):
        scenario.load(value)


@pytest.mark.parametrize("make", [Path, FsPath, str], ids=["Path", "PathLike", "str"])
def test_load_takes_any_path(make):
    s = scenario.load(make(BUNDLED), BUDGET)
    assert s.name == "single-robot" and s.planner.max_iterations == 30


def test_a_pathlike_is_always_a_path(tmp_path, monkeypatch):
    """Path('single-robot') names a file in the current folder, never the bundled scenario."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="no such scenario file"):
        scenario.load(Path("single-robot"))


@SETTINGS
@given(st.one_of(st.lists(st.text(max_size=3), max_size=2), st.text(max_size=4),
                 st.integers(), st.tuples(st.text(max_size=2)), st.floats(), st.booleans()))
def test_load_refuses_overrides_that_are_not_a_mapping(overrides):
    with pytest.raises(TypeError, match="overrides"):
        scenario.load("single-robot", overrides)


@pytest.mark.parametrize("overrides, error", [
    ({1: 2}, TypeError), ({None: 2}, TypeError), ({"": 1}, ValueError),
    ({"planner..k": 1}, ValueError), ({"planner.k": "abc"}, ValueError),
    ({"planner.k": object()}, ValueError), ({"planner.k": DEEP}, ValueError),
])
def test_load_refuses_bad_overrides(overrides, error):
    with pytest.raises(error) as exc:
        scenario.load("single-robot", overrides)
    assert "\n" not in str(exc.value)


def test_bad_input_is_a_value_error():
    with pytest.raises(ValueError, match="unknown scenario"):
        scenario.load("no-such-scenario")
    assert issubclass(InputError, ValueError)


@pytest.mark.parametrize("items", ["planner.k=1", [1], (None,), 3])
def test_parse_overrides_refuses_what_is_not_a_list_of_strings(items):
    with pytest.raises(TypeError, match="items"):
        scenario.parse_overrides(items)


def test_parse_refuses_what_is_not_a_dict():
    with pytest.raises(TypeError, match="data"):
        scenario.parse(["name", "x"])


# --------------------------------------------------------------------------- seeds

bad_type_seed = st.one_of(
    st.booleans(), st.floats(), st.text(max_size=3), st.none().map(lambda _: "a"),
    st.just(np.float64(1.0)), st.just(np.bool_(True)), st.lists(st.integers(), max_size=2),
    st.just(1.5), st.just(True),
)
bad_value_seed = st.one_of(st.integers(max_value=-1), st.integers(min_value=MAX_SEED + 1))


@SETTINGS
@given(bad_type_seed)
def test_seed_of_a_wrong_type_is_a_type_error(seed):
    with pytest.raises(TypeError, match="seed"):
        check_seed(seed)
    with pytest.raises(TypeError, match="RunOptions.seed"):
        RunOptions(seed=seed)


@SETTINGS
@given(bad_value_seed)
def test_seed_out_of_range_is_a_value_error(seed):
    with pytest.raises(ValueError, match="seed"):
        check_seed(seed)


@SETTINGS
@given(st.one_of(st.integers(0, MAX_SEED), st.integers(0, 2**32).map(np.int64)))
def test_any_whole_seed_in_range_is_taken(seed):
    assert check_seed(seed) == int(seed) and type(check_seed(seed)) is int


@pytest.mark.parametrize("seed, error", [(-1, ValueError), ("a", TypeError), (1.5, TypeError),
                                         (True, TypeError), (2**63, ValueError)])
def test_plan_refuses_bad_seeds(scn, seed, error):
    family = families.family_for(scn)
    with pytest.raises(error, match="seed"):
        family.plan(scn, seed, RunOptions(quiet=True))


def test_plan_with_seed_none_records_the_seed_it_drew(scn):
    family = families.family_for(scn)
    plan = family.plan(scn, None, RunOptions(quiet=True))
    drawn = family.summary(plan)["seed"]
    assert isinstance(drawn, int) and 0 <= drawn <= MAX_SEED
    again = family.summary(family.plan(scn, drawn, RunOptions(quiet=True)))
    assert again["seed"] == drawn and again["tree_nodes"] == family.summary(plan)["tree_nodes"]


def test_plan_refuses_what_is_not_its_scenario_or_options(scn):
    family = families.family_for(scn)
    with pytest.raises(TypeError, match="scn"):
        family.plan({"name": "x"}, 0, RunOptions(quiet=True))
    with pytest.raises(TypeError, match="opts"):
        family.plan(scn, 0, {"quiet": True})
    arm = scenario.load("two-link-arm")
    with pytest.raises(TypeError, match="scn"):
        family.plan(arm, 0, RunOptions(quiet=True))


# --------------------------------------------------------------------------- RunOptions, run


@pytest.mark.parametrize("kwargs, error, name", [
    ({"out": 3}, TypeError, "out"), ({"out": b"runs"}, TypeError, "out"),
    ({"out": ""}, ValueError, "out"), ({"out": "  "}, ValueError, "out"),
    ({"video": "no"}, TypeError, "video"), ({"quiet": 1}, TypeError, "quiet"),
    ({"plan_only": None}, TypeError, "plan_only"), ({"recording": np.bool_(True)}, TypeError,
                                                    "recording"),
    ({"extra": []}, TypeError, "extra"),
])
def test_run_options_are_checked(kwargs, error, name):
    with pytest.raises(error, match=f"RunOptions.{name}"):
        RunOptions(**kwargs)


def test_run_options_take_any_pathlike(tmp_path):
    assert RunOptions(out=FsPath(tmp_path / "a")).out == tmp_path / "a"
    assert RunOptions(out=str(tmp_path / "b")).out == tmp_path / "b"


@SETTINGS
@given(not_a_name)
def test_run_refuses_what_is_not_a_scenario(value):
    with pytest.raises(TypeError, match="scn"):
        run(value, RunOptions(quiet=True))


def test_run_refuses_options_changed_afterwards(scn, tmp_path):
    opts = RunOptions(out=tmp_path / "out", quiet=True)
    opts.seed = True
    with pytest.raises(TypeError, match="RunOptions.seed"):
        run(scn, opts)
    with pytest.raises(TypeError, match="opts"):
        run(scn, {"quiet": True})
    assert not (tmp_path / "out").exists()


def test_run_with_pathlike_out_and_numpy_seed(scn, tmp_path):
    out = FsPath(tmp_path / "run")
    code = run(scn, RunOptions(seed=np.int64(5), out=out, plan_only=True, recording=False,
                               quiet=True))
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert code in (0, 1) and summary["seed"] == 5 and type(summary["seed"]) is int
    assert not math.isnan(summary["plan_time_s"]) and os.listdir(tmp_path) == ["run"]


@pytest.mark.parametrize("text", ['"s"\r\n#', "1 # c", "[1, 2] # x", '"s" # c', "[1,\n2]"])
def test_a_set_value_that_toml_would_cut_is_refused(text):
    """TOML drops a comment and reads past a line break: a ``--set`` value is one value on
    one line, so nothing the user typed is silently dropped."""
    with pytest.raises(InputError, match="one TOML value on one line"):
        scenario.parse_value(text, "--set planner.k")


@pytest.mark.parametrize(("text", "value"), [("1\n", 1), ('"a#b"', "a#b"),
                                             ('["a#b", 2]', ["a#b", 2]), ('"""a\nb"""', "a\nb")])
def test_a_set_value_with_nothing_dropped_is_kept(text, value):
    assert scenario.parse_value(text, "--set planner.k") == value

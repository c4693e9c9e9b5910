"""``cbfrrt sweep``: grid expansion, job files and resume, the Ray path, robustness levels."""

from __future__ import annotations

import itertools
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from cbfrrt.experiments import scenario
from cbfrrt.experiments.bench import robustness, sweep
from cbfrrt.experiments.cli import main
from cbfrrt.experiments.errors import InputError

FAST = ["--set", "planner.max_iterations=400"]


def _results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


# --------------------------------------------------------------------------- the grid


def test_split_values_keeps_brackets_and_quotes():
    assert sweep.split_values("0.5,1,2") == ["0.5", "1", "2"]
    assert sweep.split_values("[1, 2],[3, 4]") == ["[1, 2]", "[3, 4]"]
    assert sweep.split_values('"a,b",c') == ['"a,b"', "c"]


def test_grid_expansion_is_the_cartesian_product():
    axes = sweep.parse_axes(["planner.k=0.5,1,2", "planner.sigma2=0.1,0.2",
                             'planner.qp_backend="daqp"'])
    assert axes == [("planner.k", [0.5, 1, 2]), ("planner.sigma2", [0.1, 0.2]),
                    ("planner.qp_backend", ["daqp"])]
    grid = sweep.expand_grid(axes)
    assert len(grid) == 6
    assert grid[0] == {"planner.k": 0.5, "planner.sigma2": 0.1, "planner.qp_backend": "daqp"}
    assert grid[1]["planner.sigma2"] == 0.2  # the last axis varies fastest
    assert {(g["planner.k"], g["planner.sigma2"]) for g in grid} == {
        (k, s) for k in (0.5, 1, 2) for s in (0.1, 0.2)}
    assert sweep.expand_grid([]) == [{}]
    # lists stay values
    assert sweep.parse_axes(["robots.x=[1, 2],[3, 4]"]) == [("robots.x", [[1, 2], [3, 4]])]
    for bad in (["planner.k"], ["=1"], ["planner.k=1,"], ["planner.k=1", "planner.k=2"]):
        with pytest.raises(InputError):
            sweep.parse_axes(bad)


def test_job_keys_are_deterministic_and_distinct():
    ident = sweep.scenario_identity("single-robot")
    grid = sweep.expand_grid(sweep.parse_axes(["planner.k=0.5,1"]))
    a = sweep.build_specs(ident, grid, {}, range(2), False, [("-", None)])
    b = sweep.build_specs(ident, grid, {}, range(2), False, [("-", None)])
    assert [s["key"] for s in a] == [s["key"] for s in b]
    assert len({s["key"] for s in a}) == 4
    c = sweep.build_specs(ident, grid, {}, range(2), True, [("-", None)])
    assert not {s["key"] for s in a} & {s["key"] for s in c}  # executing is another job


def test_a_crashing_job_is_a_record_not_an_exception(tmp_path):
    ident = sweep.scenario_identity("single-robot")
    (spec,) = sweep.build_specs(ident, [{}], {"planner.k": -1.0}, [0], False, [("-", None)])
    rec = sweep.run_job(spec)
    assert rec["success"] is False and "planner.k" in rec["error"]
    assert "Traceback" not in rec["error"] and "\n" not in rec["error"]
    sweep.write_json_atomic(tmp_path / f"{spec['key']}.json", rec)
    assert sweep.load_finished(tmp_path, spec["key"]) is None  # a crash is retried


def test_bad_input_is_exit_2_before_any_job(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["sweep", "single-robot", "--set", "planner.k=1,-1", "--seeds", "1",
                 "--out", str(out), "-q"]) == 2
    assert not out.exists()
    assert main(["sweep", "single-robot", "--levels", "mass-0", "--out", str(out), "-q"]) == 2
    assert main(["sweep", "no-such-scenario", "--out", str(out), "-q"]) == 2
    assert not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("cbfrrt: error:") for e in err)


# --------------------------------------------------------------------------- local pool


def test_local_sweep_writes_jobs_and_results_then_resumes(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", "single-robot", "--set", "planner.k=0.5,1", "--seeds", "2",
            "--out", str(out), "--workers", "2", "-q", *FAST]
    assert main(argv) == 0
    jobs = sorted((out / "jobs").glob("*.json"))
    assert len(jobs) == 4
    assert not list((out / "jobs").glob(".*"))  # no temporary files left
    res = _results(out)
    assert res["run"] == res["run"] | {"jobs": 4, "ran": 4, "skipped": 0, "errors": 0}
    assert [p["params"] for p in res["points"]] == [{"planner.k": 0.5}, {"planner.k": 1}]
    for p in res["points"]:
        s = p["summary"]
        assert s["n"] == 2 and s["errors"] == 0 and 0 <= s["successes"] <= 2
        lo, hi = s["success_ci95"]
        assert 0 <= lo <= s["success_rate"] <= hi <= 1
        assert s["plan_time_median_s"] > 0 and s["plan_time_p90_s"] >= s["plan_time_median_s"]
        assert s["tree_nodes_median"] >= 2 and 0 <= s["qp_time_share"] < 1  # 0: closed form only
    rec = json.loads(jobs[0].read_text())
    assert set(sweep.RECORD_KEYS) <= set(rec) and rec["error"] is None
    md = (out / "results.md").read_text()
    assert "| planner.k |" in md and md.count("\n| 0.5 ") + md.count("\n| 1 ") == 2
    assert "| planner.k |" in capsys.readouterr().out

    # the same sweep again: nothing recomputed, identical records
    mtimes = {f.name: f.stat().st_mtime_ns for f in jobs}
    assert main(argv) == 0
    res2 = _results(out)
    assert res2["run"]["ran"] == 0 and res2["run"]["skipped"] == 4
    assert {f.name: f.stat().st_mtime_ns for f in jobs} == mtimes
    assert [p["summary"] for p in res2["points"]] == [p["summary"] for p in res["points"]]

    # one more seed: only the two new jobs run
    argv[argv.index("--seeds") + 1] = "3"
    assert main(argv) == 0
    res3 = _results(out)
    assert res3["run"]["ran"] == 2 and res3["run"]["skipped"] == 4
    assert len(list((out / "jobs").glob("*.json"))) == 6
    assert all(p["summary"]["n"] == 3 for p in res3["points"])


# --------------------------------------------------------------------------- Ray


@pytest.fixture(scope="module")
def ray_local():
    try:
        import ray
    except ImportError as err:
        pytest.skip(f"Ray could not start: not installed ({err}); pip install 'cbfrrt[ray]'")
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    except Exception as err:  # noqa: BLE001 - any start failure is a skip reason
        pytest.skip(f"Ray could not start: {type(err).__name__}: {err}")
    yield ray
    ray.shutdown()


def test_ray_path_runs_two_jobs(tmp_path, ray_local):
    out = tmp_path / "ray"
    argv = ["sweep", "single-robot", "--seeds", "2", "--out", str(out), "--ray", "local",
            "--workers", "2", "-q", *FAST]
    assert main(argv) == 0
    res = _results(out)
    assert res["run"]["ran"] == 2 and res["run"]["executor"] == "Ray (local)"
    assert res["points"][0]["summary"]["n"] == 2
    recs = [json.loads(f.read_text()) for f in (out / "jobs").glob("*.json")]
    assert len(recs) == 2 and all(r["error"] is None for r in recs)
    # same jobs as the local pool: the same keys and the same trees
    local = tmp_path / "local"
    assert main(["sweep", "single-robot", "--seeds", "2", "--out", str(local), "--workers",
                 "2", "-q", *FAST]) == 0
    lrecs = {json.loads(f.read_text())["key"]: json.loads(f.read_text())
             for f in (local / "jobs").glob("*.json")}
    assert set(lrecs) == {r["key"] for r in recs}
    for r in recs:
        assert r["tree_nodes"] == lrecs[r["key"]]["tree_nodes"]
        assert r["success"] == lrecs[r["key"]]["success"]


# --------------------------------------------------------------------------- robustness


def test_robustness_mode_runs_one_level_on_one_seed(tmp_path):
    out = tmp_path / "rob"
    assert main(["sweep", "single-robot", "--robustness", "--levels", "mass-1.3",
                 "--seeds", "1", "--out", str(out), "--workers", "1", "-q"]) == 0
    res = _results(out)
    assert res["robustness"] == ["mass-1.3"] and res["execute"] is True
    (p,) = res["points"]
    assert p["level"] == "mass-1.3" and p["perturbation"] == {"mass": 1.3}
    s = p["summary"]
    assert s["n"] == 1 and s["executed"] == 1
    assert set(s) >= {"reached_goal_rate", "collision_free_rate", "collision_steps_total",
                      "min_clearance_m"}
    (f,) = (out / "jobs").glob("*.json")
    rec = json.loads(f.read_text())
    assert rec["executed"] is True and rec["error"] is None
    assert set(sweep.EXEC_KEYS) <= set(rec)
    assert "mass-1.3" in (out / "results.md").read_text()


def test_levels_parse():
    assert robustness.parse_levels("nominal,mass-1.3+noise-0.05") == [
        ("nominal", {}), ("mass-1.3+noise-0.05", {"mass": 1.3, "noise": 0.05})]
    assert [n for n, _ in robustness.DEFAULT_LEVELS] == robustness.DEFAULT_LEVEL_NAMES
    for bad in ("mass", "mass-x", "weight-2", "gain--1", "noise-nan", "mass-1+mass-2", ""):
        with pytest.raises(InputError):
            robustness.parse_levels(bad)


def test_perturbations_change_the_model():
    from cbfrrt.experiments.mobile import execute

    scn = scenario.load("single-robot")
    nominal = execute.build_scene(scn).model
    level = robustness.Perturbation({"mass": 1.3, "friction": 0.7, "gain": 1.2,
                                     "noise": 0.05}, 0)
    assert level.scenario(scn) is scn
    scene = execute.build_scene(scn)
    level.scene(scene)
    m = scene.model
    base = m.body("robot0/").id
    robot = np.flatnonzero(m.body_rootid == base)
    np.testing.assert_allclose(m.body_mass[robot], 1.3 * nominal.body_mass[robot])
    np.testing.assert_allclose(m.body_inertia[robot], 1.3 * nominal.body_inertia[robot])
    g = m.geom("robot0/left_wheel").id
    assert math.isclose(m.geom_friction[g, 0], 0.7 * nominal.geom_friction[g, 0])
    a = m.actuator("robot0/right_wheel").id
    assert math.isclose(m.actuator_gainprm[a, 0], 1.2 * nominal.actuator_gainprm[a, 0])
    assert m.actuator_biasprm[a, 2] == nominal.actuator_biasprm[a, 2]
    obstacles = np.flatnonzero(m.body_rootid != base)
    np.testing.assert_array_equal(m.body_mass[obstacles], nominal.body_mass[obstacles])


def test_noise_level_runs_with_the_mpc_tracker(tmp_path):
    """Sensing noise wraps the chassis filters (NoisyFilter): the CBF-MPC loop then takes the
    per-robot path and calls them with the circles and the other robots swapped in."""
    from cbfrrt.experiments.families.base import RunOptions
    from cbfrrt.experiments.mobile import execute
    from cbfrrt.experiments.mobile.plan import plan_all
    from cbfrrt.experiments.outputs import OutputDir

    scn = scenario.load("four-robots-mpc")
    plans = plan_all(scn, 0)
    opts = RunOptions(video=False, recording=False, quiet=True)
    res = execute.execute_mobile(scn, plans, OutputDir(tmp_path), opts, lambda *a: None,
                                 perturbation=robustness.Perturbation({"noise": 0.05}, 0))
    summ = res["summary"]
    assert summ["executed"] and summ["robots_planned"] == 4
    assert summ["collisions"] == 0 and summ["robot_collisions"] == 0
    assert sum(r["filter_active_steps"] for r in summ["robots_exec"]) > 0


def test_obstacle_speed_level_moves_every_obstacle():
    scn = scenario.load("single-robot")
    moved = robustness.moved_obstacles(scn, 0.5, seed=3)
    speeds = [math.hypot(*o.velocity) for o in moved.obstacles]
    np.testing.assert_allclose(speeds, 0.5)
    assert [o.center for o in moved.obstacles] == [o.center for o in scn.obstacles]
    again = robustness.moved_obstacles(scn, 0.5, seed=3)
    assert [o.velocity for o in again.obstacles] == [o.velocity for o in moved.obstacles]
    # a moving obstacle keeps its direction
    uni = scenario.load("unicycle-moving-paper-start")
    fast = robustness.moved_obstacles(uni, 0.5, seed=0)
    for o, f in zip(uni.obstacles, fast.obstacles, strict=True):
        if any(o.velocity):
            d = np.array(o.velocity) / np.hypot(*o.velocity)
            np.testing.assert_allclose(np.array(f.velocity), 0.5 * d)


def test_noisy_filter_perturbs_the_circles_only():
    from cbfrrt.experiments.mobile import execute
    from cbfrrt.experiments.mobile import plan as mobile

    scn = scenario.load("single-robot", {"planner.max_iterations": 400})
    plans = mobile.plan_all(scn, 0)
    scene = execute.build_scene(scn)
    ((_, filt),) = execute.make_controllers(scn, plans, scene, 0.02)
    noisy = robustness.NoisyFilter(filt, 0.05, np.random.default_rng(0))
    pose = np.array([-1.0, -1.0, 0.7])
    seen = noisy.perturbed(filt.barrier).discs
    assert seen.centers.shape == filt.barrier.discs.centers.shape
    assert not np.array_equal(seen.centers, filt.barrier.discs.centers)
    np.testing.assert_array_equal(seen.radii, filt.barrier.discs.radii)
    before = filt.barrier
    v, w, status = noisy.filter(0.0, pose, 0.3, 0.0)
    assert filt.barrier is before and math.isfinite(v) and math.isfinite(w)


# --------------------------------------------------------------------------- input checks


@pytest.mark.parametrize("item", ["planner.k=1,1.0,1", "planner.k=1,1", "planner.k=2,1,2.0",
                                  "robots.x=[1, 2],[1.0, 2]", "planner.k=nan,nan",
                                  'planner.qp_backend="daqp","daqp"'])
def test_a_grid_value_given_twice_is_an_error(item):
    key = item.split("=")[0]
    with pytest.raises(InputError, match=f"--set {key}: .* list each grid value once"):
        sweep.parse_axes([item])


def test_distinct_grid_values_stay():
    assert sweep.parse_axes(["planner.k=true,1"]) == [("planner.k", [True, 1])]
    assert sweep.parse_axes(["planner.k=1,1.5"]) == [("planner.k", [1, 1.5])]
    assert not sweep.same_value([1, 2], [1, 2, 3]) and sweep.same_value({"a": 1}, {"a": 1.0})


def test_duplicate_grid_values_are_exit_2_naming_the_key(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["sweep", "single-robot", "--set", "planner.k=1,1.0,1", "--out", str(out),
                 "-q"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("cbfrrt: error: --set planner.k: '1' and '1.0' are the same value")
    assert not out.exists()


@pytest.mark.parametrize("levels", ["mass-1.3,mass-1.30", "nominal,none",
                                    "mass-1.3+noise-0.05,noise-0.05+mass-1.3"])
def test_a_level_given_twice_is_an_error(levels):
    with pytest.raises(InputError, match="is the same level as"):
        robustness.parse_levels(levels)


@pytest.mark.parametrize("argv", [["--levels", ""], ["--levels", " "], ["--ray", ""],
                                  ["--ray", "not an address"], ["--ray", "host:99999"]])
def test_empty_or_malformed_levels_and_ray_are_exit_2(argv, tmp_path, capsys):
    out = tmp_path / "out"
    try:
        code = main(["sweep", "single-robot", "--seeds", "1", "--out", str(out), "-q", *argv])
    except SystemExit as exit_:  # refused by the flag parser (a usage error)
        code = exit_.code
    assert code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not out.exists()


def test_jobs_are_generated_lazily():
    ident = sweep.scenario_identity("single-robot")
    grid = sweep.expand_grid(sweep.parse_axes(["planner.k=0.5,1"]))
    t0 = time.perf_counter()
    jobs = sweep.build_specs(ident, grid, {}, range(10**12), False, [("-", None)])
    assert len(jobs) == 2 * 10**12
    first = list(itertools.islice(jobs, 3))
    assert time.perf_counter() - t0 < 1.0
    assert [s["seed"] for s in first] == [0, 1, 2]
    assert all(s["params"] == {"planner.k": 0.5} for s in first)
    small = sweep.build_specs(ident, grid, {}, range(2), False, [("-", None)])
    assert [(p, [s["seed"] for s in specs]) for p, _, _, specs in small.points()] == [
        ({"planner.k": 0.5}, [0, 1]), ({"planner.k": 1}, [0, 1])]


def _sweep_args(out, **kw):
    import argparse

    base = dict(scenario="single-robot", set=None, seeds=1, first_seed=0, out=str(out),
                workers=1, ray=None, execute=False, robustness=False, levels=None, quiet=True)
    return argparse.Namespace(**(base | kw))


def test_huge_sweeps_are_refused_before_anything(tmp_path, capsys):
    """Bounded inside as well as by the flag: jobs are grid points x levels x seeds."""
    out = tmp_path / "out"
    t0 = time.perf_counter()
    with pytest.raises(InputError, match=r"1,000,000,000,000 jobs .* more than the "):
        sweep.run_sweep(_sweep_args(out, seeds=10**12))
    with pytest.raises(InputError, match=r"55,000,000 jobs \(5 grid points x 11 levels"):
        sweep.run_sweep(_sweep_args(out, seeds=10**6, robustness=True,
                                    set=["planner.k=1,2,3,4,5"]))
    # the grid is sized before it is expanded: 10 axes of 10 values are 10^10 points
    axes = [f"planner.x{i}=" + ",".join(map(str, range(10))) for i in range(10)]
    with pytest.raises(InputError, match="10000000000 grid points"):
        sweep.run_sweep(_sweep_args(out, set=axes))
    assert time.perf_counter() - t0 < 10
    assert not out.exists()
    try:
        code = main(["sweep", "single-robot", "--seeds", "1000000000000", "--out", str(out),
                     "-q"])
    except SystemExit as exit_:  # refused by the flag parser (a usage error)
        code = exit_.code
    assert code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not out.exists()


def test_the_pool_is_fed_a_window_of_jobs_at_a_time():
    """At most ``window`` jobs are submitted ahead of the finished ones."""
    from concurrent.futures import Future

    pulled, seen = [], []

    def specs():
        for i in range(50):
            pulled.append(i)
            yield {"key": str(i), "seed": i, "params": {}}

    class Pool:
        def submit(self, fn, spec):
            f = Future()
            f.set_result({"key": spec["key"]})
            return f

    def on_done(rec):
        seen.append(rec["key"])
        assert len(pulled) - len(seen) <= 4

    sweep.drain(Pool(), specs(), 4, on_done)
    assert sorted(seen, key=int) == [str(i) for i in range(50)]

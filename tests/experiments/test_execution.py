"""Closed-loop execution in MuJoCo: safety measured by the simulator, outputs, video, recording."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from cbfrrt.control.reference import distance_to_polyline  # noqa: E402
from cbfrrt.experiments import scenario  # noqa: E402
from cbfrrt.experiments.cli import main  # noqa: E402
from cbfrrt.experiments.families.base import RunOptions  # noqa: E402
from cbfrrt.experiments.mobile.execute import build_scene, execute_mobile  # noqa: E402
from cbfrrt.experiments.mobile.plan import plan_all  # noqa: E402
from cbfrrt.experiments.outputs import OutputDir  # noqa: E402

QUIET = RunOptions(video=False, recording=False, quiet=True)


def _execute(name, seed, tmp_path, **overrides):
    scn = scenario.load(name, overrides)
    plans = plan_all(scn, seed)
    assert all(p.result.success for p in plans), f"{name} seed {seed}: no plan"
    out = tmp_path / f"{name}-{seed}"
    out.mkdir()
    return scn, plans, execute_mobile(scn, plans, OutputDir(out), QUIET, lambda *a: None)


@pytest.mark.parametrize("name", ["single-robot", "unicycle", "unicycle-moving"])
def test_scene_compiles_for_every_mobile_scenario(name):
    scn = scenario.load(name)
    scene = build_scene(scn)
    assert scene.n_robots == len(scn.robots)
    assert scene.n_obstacles == len(scn.obstacles)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_single_robot_executes_without_collision(seed, tmp_path):
    _, _, res = _execute("single-robot", seed, tmp_path)
    s = res["summary"]
    assert s["reached_goal"]
    assert s["collisions"] == 0
    assert s["min_clearance_m"] >= 0.0  # measured on MuJoCo's geoms, not with a barrier


@pytest.mark.parametrize(("name", "seed"), [("unicycle", 0), ("unicycle", 1),
                                            ("unicycle-moving", 0), ("unicycle-moving", 2)])
def test_unicycle_executes_without_collision(name, seed, tmp_path):
    """Kanayama tracking of the constant-speed plan (paper §6, start moved out of the
    circle it is printed in) reaches the goal; clearance measured by MuJoCo."""
    _, _, res = _execute(name, seed, tmp_path)
    s = res["summary"]
    assert s["reached_goal"]
    assert s["collisions"] == 0
    assert s["min_clearance_m"] >= 0.0
    assert s["tracking_error_m"]["max"] < 0.5


def test_unicycle_paper_start_cannot_be_executed_cleanly(tmp_path):
    """The printed start is inside a circle: the run begins in penetration, and says so,
    with the planar depth (the chassis ends 1.08 m inside the circle; MuJoCo's 3-D
    mj_geomDistance said -0.105, the vertical way out), and names its measure."""
    _, _, res = _execute("unicycle-paper-start", 0, tmp_path)
    s, traj = res["summary"], res["trajectory"]
    assert s["min_clearance_m"] < 0 and s["collisions"] > 0 and not s["reached_goal"]
    # The disc formula on the logged poses; the chassis, tilted up to ~4 degrees as it is
    # pushed, has its footprint a few mm off (its centre 0.06 m up moves, its rim leans).
    disc = (np.linalg.norm(traj["robot_xy"][:, 0, None] - traj["obstacle_xy"], axis=2)
            - traj["obstacle_radius"] - traj["robot_radius"][0]).min(axis=1)
    assert disc.min() == pytest.approx(-1.0832, abs=1e-3)
    np.testing.assert_allclose(traj["clearance_obstacles"][:, 0], disc, rtol=0, atol=8e-3)
    assert s["min_clearance_m"] == pytest.approx(-1.0839, abs=1e-3)
    assert s["min_clearance_m"] == s["robots_exec"][0]["min_clearance_m"]
    measure = s["clearance_measure"]
    assert measure["min_clearance_m"].startswith("planar signed distance between the robot's "
                                                 "and the obstacle's footprints (m)")
    assert measure["min_robot_clearance_m"].startswith("planar signed distance")


def test_governor_does_not_wait_for_a_robot_ahead_of_its_reference():
    """A robot ahead of the reference (ex < 0) keeps the reference time running: waiting
    would leave the reference behind it and stall Kanayama's law (v -> 0)."""
    from cbfrrt.control.mobile.tracking import PathReference, UnicycleTracker

    t = np.array([0.0, 10.0])
    x = np.array([[0.0, 0.0, 0.0], [15.0, 0.0, 0.0]])  # 1.5 m/s along +x
    tr = UnicycleTracker(PathReference(t, x), dt=0.02)
    tr.clock.tau = 2.0  # reference at x = 3
    tr.command(2.0, (3.8, 0.0, 0.0))  # robot 0.8 m ahead (> e_max)
    assert tr.clock.tau == pytest.approx(2.02)
    tr.command(2.0, (2.2, 0.0, 0.0))  # 0.8 m behind: the reference waits
    assert tr.clock.tau == pytest.approx(2.02)


def test_moving_obstacles_follow_their_velocity(tmp_path):
    scn = scenario.load("single-robot", {"obstacles": [
        {"center": [3.0, 6.0], "radius": 0.3, "velocity": [0.1, -0.05]}]})
    _, _, res = _execute("single-robot", 0, tmp_path, obstacles=[
        {"center": [3.0, 6.0], "radius": 0.3, "velocity": [0.1, -0.05]}])
    traj = res["trajectory"]
    c = scn.circles()[0]
    expected = c.center[None] + traj["t"][:, None] * c.velocity[None]
    np.testing.assert_allclose(traj["obstacle_xy"][:, 0], expected, atol=1e-9)


def test_distance_to_polyline():
    poly = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    pts = np.array([[0.5, 0.5], [2.0, 0.5], [-1.0, 0.0], [1.0, 2.0]])
    np.testing.assert_allclose(distance_to_polyline(pts, poly), [0.5, 1.0, 1.0, 1.0])


def test_run_writes_video_and_verified_recording(tmp_path):
    out = tmp_path / "run"
    code = main(["run", "single-robot", "--out", str(out), "-q",
                 "--set", "sim.video_width=160", "--set", "sim.video_height=120"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("executed", "reached_goal", "min_clearance_m", "collisions", "tracking_error_m",
                "sim_time_s", "wall_time_s", "realtime_factor"):
        assert key in summary
    assert summary["executed"] and summary["reached_goal"] and summary["collisions"] == 0
    traj = np.load(out / "trajectory.npz")
    T = len(traj["t"])
    assert traj["robot_xy"].shape == (T, 1, 2) and traj["command"].shape == (T, 1, 2)
    assert traj["obstacle_xy"].shape == (T, 8, 2)

    import imageio.v3 as iio

    frames = iio.imread(out / "video.mp4", plugin="pyav") if _has_pyav() else None
    if frames is None:
        import imageio

        reader = imageio.get_reader(out / "video.mp4", format="FFMPEG")
        frames = np.stack([f for f in reader])
        reader.close()
    expected = int(np.floor(summary["sim_time_s"] * 30 + 1e-6)) + 1
    assert abs(len(frames) - expected) <= 1
    assert frames.shape[1:] == (120, 160, 3)
    assert frames[len(frames) // 2].std() > 5.0  # not blank

    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    res = subprocess.run([rerun, "rrd", "verify", str(out / "recording.rrd")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


def _has_pyav() -> bool:
    try:
        import av  # noqa: F401
    except ImportError:
        return False
    return True


def test_unstable_simulation_fails_with_exit_1_and_keeps_files(tmp_path, monkeypatch, capsys):
    """A run whose physics goes bad stops there, exits 1 and still publishes what it has."""
    from cbfrrt.sim.mobile.scene import MobileScene

    calls = {"n": 0}
    real = MobileScene.check_unstable

    def unstable_after_50_steps(self, raise_error=False, after_step=False):
        calls["n"] += 1
        if calls["n"] > 50:
            return "qpos is not finite (injected by the test)"
        return real(self, raise_error, after_step)

    monkeypatch.setattr(MobileScene, "check_unstable", unstable_after_50_steps)
    out = tmp_path / "run"
    code = main(["run", "single-robot", "--out", str(out), "--no-video", "--no-recording"])
    assert code == 1
    assert "unstable" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["unstable"].startswith("qpos is not finite")
    assert not summary["success"] and not summary["reached_goal"]
    traj = np.load(out / "trajectory.npz")
    assert len(traj["t"]) == 51  # the initial sample and 50 good steps (not the bad state)


@pytest.mark.parametrize("name,seed,overrides,reaches", [
    # the reference ran 0.3 m ahead round a circle and the robot stalled on the filter's
    # boundary; the scenario's governor_e_max = 0.1 keeps it moving
    ("single-robot", 57, {}, True),
    ("single-robot", 57, {"sim.governor_e_max": 0.3, "sim.max_replans": 0}, False),
    # ... and bounded waiting plans again from where it stalled
    ("single-robot", 57, {"sim.governor_e_max": 0.3}, True),
    # the extension to the goal kept the last heading; the robot skirted the goal's rim
    ("unicycle-moving", 5, {}, True),
])
def test_campaign_misses_reach_the_goal(name, seed, overrides, reaches, tmp_path):
    _, _, res = _execute(name, seed, tmp_path, **overrides)
    s = res["summary"]
    assert s["collisions"] == 0
    assert s["reached_goal"] is reaches


def test_unicycle_goal_extension_heads_along_the_segment():
    from types import SimpleNamespace

    from cbfrrt.control.mobile.controllers import reference_to_goal

    t = np.array([0.0, 1.0])
    x = np.array([[0.0, 0.0, 3.0], [1.0, 0.0, 3.0]])  # heading ~ pi, goal straight ahead (+x)
    p = SimpleNamespace(result=SimpleNamespace(path_t=t, path_x=x),
                        spec=SimpleNamespace(goal=[1.0, 1.0]))
    t2, x2 = reference_to_goal(p)
    assert len(t2) == 3 and np.allclose(x2[-1, :2], [1.0, 1.0])
    assert abs(x2[-1, 2] - x2[-2, 2]) <= np.pi
    assert np.isclose(np.cos(x2[-1, 2]), 0.0, atol=1e-12) and np.sin(x2[-1, 2]) > 0


def test_perturbation_is_passed_in_and_leaves_the_module_alone(tmp_path):
    """A robustness level given to execute_mobile changes the run (against the nominal
    run, and to the recorded figures of this level and seed), and execute's functions
    stay as they are."""
    from cbfrrt.experiments.bench import robustness
    from cbfrrt.experiments.mobile import execute

    scn = scenario.load("single-robot")
    plans = plan_all(scn, 0)
    before = (execute.build_scene, execute.make_controllers)
    runs = {}
    for name, p in (("nominal", None),
                    ("perturbed", robustness.Perturbation({"noise": 0.05, "mass": 1.3}, 0))):
        out = tmp_path / name
        out.mkdir()
        res = execute_mobile(scn, plans, OutputDir(out), QUIET, lambda *a: None, perturbation=p)
        assert (execute.build_scene, execute.make_controllers) == before
        runs[name] = res
    xy = runs["perturbed"]["trajectory"]["robot_xy"]
    s = runs["perturbed"]["summary"]
    # recorded: single-robot, seed 0, noise-0.05+mass-1.3 (nominal: 1406 steps, 26 active)
    assert xy.shape == (1484, 1, 2)
    np.testing.assert_allclose(xy[-1, 0], [7.069462702247559, 6.711830589064741], atol=1e-9)
    assert abs(s["min_clearance_m"] - 0.052425693917917196) < 1e-9
    assert s["robots_exec"][0]["filter_active_steps"] == 171
    nominal = runs["nominal"]["trajectory"]["robot_xy"]
    n = min(len(xy), len(nominal))
    assert not np.array_equal(xy[:n], nominal[:n])


@pytest.mark.parametrize("case", ["walk", "random", "3-d", "repeated-knots", "two-knots"])
def test_distance_to_polyline_equals_the_reference(case):
    """The compiled, pruned distance equals the all-segments numpy reference."""
    from cbfrrt.control.reference import distance_to_polyline_reference

    rng = np.random.default_rng(11)
    poly = np.cumsum(rng.normal(0, 0.1, (700, 2)), axis=0)
    pts = poly[::3] + rng.normal(0, 0.05, (len(poly[::3]), 2))
    if case == "random":
        pts = rng.uniform(-5, 5, (300, 2))
    elif case == "3-d":
        poly = np.cumsum(rng.normal(0, 0.1, (200, 3)), axis=0)
        pts = rng.uniform(-2, 2, (100, 3))
    elif case == "repeated-knots":
        poly = np.repeat(poly[:50], 3, axis=0)
    elif case == "two-knots":
        poly = poly[:2]
    np.testing.assert_allclose(distance_to_polyline(pts, poly),
                               distance_to_polyline_reference(pts, poly), rtol=0, atol=1e-12)


def test_summary_puts_totals_before_per_robot_detail():
    from cbfrrt.experiments.run import totals_first

    s = {"a": 1, "robots": [{"name": "r0"}], "b": [1, 2], "robots_exec": [{"x": 1}], "c": {"d": 2}}
    out = totals_first(s)
    assert out == s and list(out) == ["a", "b", "c", "robots", "robots_exec"]

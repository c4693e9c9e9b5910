"""OMPL baselines, bench with baselines, QP backends on recorded instances.

Validity is checked here independently of the planner's checker: the inflated circles
come from :func:`cbfrrt.experiments.mobile.plan.circle_discs` (the planner's geometry), the arm
clearance from :func:`cbfrrt.planning.arm.barriers.min_capsule_clearance` (the kinematics'
own segments, not the batched pass the checker uses).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("ompl", reason="the OMPL baselines need pip install .[baselines]")

from cbfrrt.experiments.bench import baselines as bl  # noqa: E402
from cbfrrt.experiments.bench.qp import compare_qp_instances, record_qp_instances  # noqa: E402
from cbfrrt.experiments.cli import main  # noqa: E402
from cbfrrt.experiments.mobile.plan import circle_discs  # noqa: E402
from cbfrrt.experiments.scenario import load  # noqa: E402


def _outside_inflated_circles(scn, xy) -> bool:
    robot = scn.robots[0]
    discs = circle_discs(scn, robot)
    x, y = xy
    inside_box = scn.bounds[0] <= x <= scn.bounds[1] and scn.bounds[2] <= y <= scn.bounds[3]
    d = np.hypot(x - discs.centers[:, 0], y - discs.centers[:, 1])
    return inside_box and bool(np.all(d >= discs.radii))


@pytest.mark.parametrize("planner", ["rrt", "rrtconnect"])
@pytest.mark.parametrize("seed", [0, 1])
def test_geometric_point_robot_valid_path(planner, seed):
    scn = load("single-robot")
    robot = scn.robots[0]
    r = bl.plan(scn, planner, seed)
    assert r.success, r.status
    assert r.path_valid
    assert np.allclose(r.path[0], robot.start)
    assert np.hypot(*(r.path[-1] - np.array(robot.goal))) <= robot.goal_radius + 1e-9
    for xy in r.path:
        assert _outside_inflated_circles(scn, xy), xy
    assert r.tree_nodes >= 2
    assert r.path_length == pytest.approx(float(np.linalg.norm(np.diff(r.path, axis=0),
                                                               axis=1).sum()))
    # the same seed gives the same path (OMPL's global seed is set per plan)
    again = bl.plan(scn, planner, seed)
    assert np.array_equal(again.path, r.path) and again.tree_nodes == r.tree_nodes


def test_kinodynamic_unicycle_runs():
    scn = load("unicycle-paper-start")
    robot = scn.robots[0]
    r = bl.plan(scn, "kinodynamic", 0, time_limit=1.0)
    assert isinstance(r, bl.BaselineResult) and r.planner == "kinodynamic"
    assert r.plan_time_s < 5.0 and r.tree_nodes >= 1
    if r.success:
        assert r.path_valid
        assert np.allclose(r.path[0], [*robot.start, robot.start_yaw])
        assert np.hypot(*(r.path[-1, :2] - np.array(robot.goal))) <= robot.goal_radius + 1e-9
        # constant speed: consecutive propagation steps are chords of length <= v * dt
        step = np.linalg.norm(np.diff(r.path[:, :2], axis=0), axis=1)
        assert step.max() <= robot.speed * r.info["propagation_step_s"] + 1e-9


def test_unicycle_arc_is_exact():
    # a full circle of radius v / w returns to the start; a straight segment for w = 0
    v, w = 1.5, 2.0
    x, y, th = bl.unicycle_arc(0.0, 0.0, 0.3, v, w, 2 * math.pi / w)
    assert (x, y) == pytest.approx((0.0, 0.0), abs=1e-12) and th == pytest.approx(0.3 + 2 * math.pi)
    x, y, th = bl.unicycle_arc(1.0, 2.0, 0.0, v, 0.0, 2.0)
    assert (x, y, th) == pytest.approx((4.0, 2.0, 0.0))
    # integrating in small steps gives the same point
    s = (0.0, 0.0, 0.5)
    for _ in range(100):
        s = bl.unicycle_arc(*s, v, -1.3, 0.01)
    assert s == pytest.approx(bl.unicycle_arc(0.0, 0.0, 0.5, v, -1.3, 1.0), abs=1e-12)


def test_geometric_arm_valid_path():
    from cbfrrt.planning.arm.barriers import min_capsule_clearance
    from cbfrrt.sim.arm.model import robot_model

    scn = load("two-link-arm")
    r = bl.plan(scn, "rrtconnect", 0)
    assert r.success and r.path_valid
    kin = robot_model(scn.robot).kinematics()
    for q in r.path:
        assert min_capsule_clearance(kin, scn.spheres(), scn.full_q(q)) >= scn.planner.margin
    assert np.linalg.norm(r.path[-1] - np.array(scn.goal)) <= scn.goal_radius + 1e-9


def test_not_applicable_reasons():
    assert "moving" in bl.not_applicable(load("unicycle-moving-paper-start"), "kinodynamic")
    assert "multi-robot" in bl.not_applicable(load("four-robots"), "rrt")
    assert bl.not_applicable(load("unicycle-paper-start"), "rrt") is not None
    assert bl.not_applicable(load("single-robot"), "rrtconnect") is None
    assert bl.not_applicable(load("two-link-arm"), "rrt") is None


def test_bench_with_baselines_writes_files(tmp_path, capsys):
    out = tmp_path / "bench"
    rc = main(["bench", "planner", "single-robot", "two-link-arm", "--seeds", "3", "--out", str(out),
               "--backends", "closed-form", "--baselines", "rrt,rrtconnect",
               "--set", "planner.max_iterations=300"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    for f in ("results.json", "results.md", "plan_time.png", "tree_size.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert (out / "plan_time.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((out / "results.json").read_text())
    assert res["planners"] == ["rrt", "rrtconnect"] and "ompl" in res["versions"]
    assert res["date"] and res["machine"]["cpu_model"]
    for name in ("single-robot", "two-link-arm"):
        for p in ("rrt", "rrtconnect"):
            entry = res["baselines"][name][p]
            assert [r["seed"] for r in entry["records"]] == [0, 1, 2]
            s = entry["summary"]
            assert s["n"] == 3 and 0 <= s["success_ci95"][0] <= s["success_ci95"][1] <= 1
            assert s["plan_time_p90_s"] >= s["plan_time_median_s"] > 0
        q = res["qp_instances"][name]["backends"]
        assert q["proxsuite"]["max_abs_diff_vs_daqp"] < 1e-6
    ratios = {(r["scenario"], r["baseline"]): r for r in res["ratios"]}
    assert ratios["single-robot", "ompl-rrt"]["plan_time_ratio"] > 0
    md = (out / "results.md").read_text()
    assert "ompl-rrtconnect" in md and "## Ratios" in md and "## QP backends" in md
    assert "![plan_time.png](plan_time.png)" in md and "CPU:" in md and "date:" in md


def test_bench_unknown_baseline_is_bad_input(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["bench", "planner", "single-robot", "--seeds", "1", "--baselines", "prm",
               "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown planner 'prm'" in err and len(err.strip().split("\n")) == 1
    assert not out.exists()


@pytest.mark.parametrize("name,iters", [("single-robot", 150), ("unicycle-paper-start", 60),
                                        ("two-link-arm", 60)])
def test_qp_backends_agree_on_recorded_instances(name, iters):
    scn = load(name, {"planner.max_iterations": iters, "planner.closed_form": False})
    inst = record_qp_instances(scn, 0)
    assert len(inst) > 0
    rep = compare_qp_instances(inst, max_instances=600)
    b = rep["backends"]
    assert b["daqp"]["instances"] > 0 and b["proxsuite"]["compared_with_daqp"] > 0
    assert b["proxsuite"]["max_abs_diff_vs_daqp"] < 1e-6
    if b["closed-form"]["compared_with_daqp"]:
        assert b["closed-form"]["max_abs_diff_vs_daqp"] < 1e-6

"""Bounded waiting: a robot held in place is planned again from where it stands.

The plans here are hand-made straight lines through an obstacle (or through each other),
so the robot is certain to be held by its safety filter; the assertions are on what MuJoCo
measured (goal reached, contacts, clearance), not on the planner.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from cbfrrt.experiments import scenario  # noqa: E402
from cbfrrt.experiments.families.base import RunOptions  # noqa: E402
from cbfrrt.experiments.mobile.execute import execute_mobile  # noqa: E402
from cbfrrt.experiments.mobile.plan import RobotPlan, barrier_for, circle_discs, initial_state  # noqa: E402
from cbfrrt.experiments.outputs import OutputDir  # noqa: E402
from cbfrrt.planning.rrt import PlanResult, PlanStats, Tree  # noqa: E402

QUIET = RunOptions(seed=0, video=False, recording=False, quiet=True)


def _scenario(robots, obstacles, tracker="plain", **sim):
    data = {"name": "blocked", "bounds": [-1.0, 5.0, -2.5, 2.5], "robots": robots,
            "obstacles": obstacles,
            "planner": {"closed_form": True, "sigma2": 0.5, "vertex_sampling": "mixed"},
            "sim": {"tracker": tracker, "extra_time_s": 8.0, **sim}}
    return scenario.parse(data)


def _straight_plan(scn, i, speed=0.5):
    """A plan straight from start to goal at ``speed``, whatever lies in between."""
    r = scn.robots[i]
    a, b = np.array(r.start, float), np.array(r.goal, float)
    n = 40
    t = np.linspace(0.0, np.linalg.norm(b - a) / speed, n)
    x = a + (b - a) * (t / t[-1])[:, None]
    res = PlanResult(True, t, x, Tree(), PlanStats(), n - 1)
    bar = barrier_for(scn, r, circle_discs(scn, r))
    return RobotPlan(r, res, bar, bar, True, initial_state(r), i)


def _run(scn, tmp_path):
    tmp_path.mkdir(exist_ok=True)
    plans = [_straight_plan(scn, i) for i in range(len(scn.robots))]
    return execute_mobile(scn, plans, OutputDir(tmp_path), QUIET, lambda *a: None)["summary"]


ROBOT = {"name": "r0", "kind": "single-integrator", "start": [0.0, 0.0], "goal": [4.0, 0.0]}
BLOCK = [{"center": [2.0, 0.0], "radius": 0.4}]


def test_a_robot_blocked_by_a_circle_stalls_without_replanning(tmp_path):
    s = _run(_scenario([ROBOT], BLOCK, max_replans=0), tmp_path)
    assert not s["reached_goal"]
    assert s["replans"] == []
    assert s["collisions"] == 0 and s["min_clearance_m"] > 0.0


def test_a_robot_blocked_by_a_circle_replans_and_reaches_its_goal(tmp_path):
    scn = _scenario([ROBOT], BLOCK)
    s = _run(scn, tmp_path)
    assert s["reached_goal"]
    assert s["replans"] and s["replans"][0]["success"]
    assert s["replans"][0]["t_s"] >= scn.sim.replan_after_s  # waited one window first
    assert s["collisions"] == 0 and s["min_clearance_m"] > 0.0


@pytest.mark.parametrize("prediction", ["constant-velocity", "horizon"])
def test_an_mpc_robot_held_by_a_robot_replans_around_it(tmp_path, prediction):
    """Robot r1 has no plan and stays at its start, in the gap between two circles on
    r0's straight path: the MPC's robot-robot barrier holds r0 there; replanning (r1 as a
    disc where it stands) takes r0 round the circles.  Exercises the batched MPC's
    reference swap and the per-robot path."""
    robots = [ROBOT, {**ROBOT, "name": "r1", "start": [2.0, 0.0], "goal": [2.0, 2.0]}]
    gate = [{"center": [2.0, 0.6], "radius": 0.3}, {"center": [2.0, -0.6], "radius": 0.3}]
    scn = _scenario(robots, gate, tracker="mpc", mpc={"robot_prediction": prediction})
    results = []
    for replans in (0, 5):
        s = scn.model_copy(update={"sim": scn.sim.model_copy(update={"max_replans": replans})})
        plans = [_straight_plan(s, 0), _straight_plan(s, 1)]
        plans[1] = plans[1].__class__(**{**plans[1].__dict__, "result": PlanResult(
            False, np.zeros(0), np.zeros((0, 2)), Tree(), PlanStats())})
        out = tmp_path / str(replans)
        out.mkdir()
        results.append(execute_mobile(s, plans, OutputDir(out), QUIET, lambda *a: None)["summary"])
    no, yes = results
    assert no["robots_exec"][0]["reached_goal"] is False and no["replans"] == []
    assert yes["robots_exec"][0]["reached_goal"], yes["replans"]
    assert yes["robots_exec"][0]["replans"] >= 1
    for s in results:
        assert s["robot_collisions"] == 0 and s["min_robot_clearance_m"] > 0.0


def test_replanner_decides_without_mujoco():
    """The decisions live in cbfrrt.control.mobile.replan: fed poses only, a stalled robot is
    planned again once its window is full, through the planning passed in, and a robot
    near a moving one waits for it to pass."""
    from cbfrrt.control.mobile.replan import Replanner

    scn = _scenario([ROBOT, {**ROBOT, "name": "r1", "start": [0.0, 2.0], "goal": [4.0, 2.0]}],
                    [], replan_after_s=0.1, max_replans=1)
    plans = [_straight_plan(scn, i) for i in range(2)]
    asked = []

    def plan_again(p, x0, t, others_xy, others_r, attempt):
        asked.append((p.spec.name, list(x0), t, attempt))
        return p.result

    rp = Replanner(scn, plans, 0.02, plan_again, lambda p, res: ("adopted", p.spec.name))
    still = [(0.0, 0.0, 0.0), (0.0, 2.0, 0.0)]
    window = rp.window
    assert [rp.due(still, [0, 1]) for _ in range(window - 1)] == [[]] * (window - 1)
    assert rp.due(still, [0, 1]) == [0, 1]  # both stalled, neither near the other
    assert rp.replan(0, 1.5, still, plans) == ("adopted", "r0")
    assert asked == [("r0", [0.0, 0.0], 1.5, 0)] and rp.left == [0, 1]
    assert rp.events[0]["robot"] == "r0" and rp.events[0]["success"]
    # r1 beside a robot on its way that still moves: it waits for that one to pass
    rp2 = Replanner(scn, plans, 0.02, plan_again, lambda p, res: p)
    for k in range(window):
        due = rp2.due([(0.0, 0.5 + 0.1 * k, 0.0), (0.0, 2.0, 0.0)], [0, 1])
    assert due == []

"""``planner.robot_separation``: planned paths keep the separation the closed loop keeps,
and a replan sees the other robots with that separation alone (swarm-64 seed 6: two robots
planned past a parked one at 0.30 m, which the CBF-MPC's 0.35 m could not follow, and every
replan started inside 0.45 m discs; both stayed short of their goals)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cbfrrt.experiments import scenario
from cbfrrt.experiments.mobile import plan
from tests.helpers import ring_scenario


def _positions(res, t):
    """A planned path's positions at times ``t``, held before its start and after its end
    (as the planner's path discs)."""
    return np.stack([np.interp(t, res.path_t, res.path_x[:, d]) for d in (0, 1)], axis=1)


def test_tracker_separation_is_the_mpc_gap():
    scn = scenario.load("swarm-16")
    sim = scn.sim
    assert sim.robot_separation() == pytest.approx(2 * sim.lookahead + sim.mpc.robot_margin)
    plain = scenario.load("four-robots")
    assert plain.sim.robot_separation() == plain.sim.safety_margin


@pytest.mark.parametrize("mode", ["margin", "tracker"])
def test_planned_paths_keep_the_chosen_separation(tmp_path, mode):
    scn = scenario.load(ring_scenario(tmp_path, 6), {"planner.robot_separation": mode})
    gap = plan.robot_gap(scn)
    assert gap == (scn.planner.margin if mode == "margin" else scn.sim.robot_separation())
    plans = plan.plan_all(scn, 0)
    assert all(p.result.success for p in plans)
    closest = np.inf
    for a, b in itertools.permutations(plans, 2):
        if a.priority <= b.priority:
            continue  # a planned after b: a's sub-nodes kept clear of b's path
        t = a.result.path_t
        d = np.linalg.norm(a.result.path_x[:, :2] - _positions(b.result, t), axis=1)
        need = a.spec.radius + b.spec.radius + gap
        closest = min(closest, float(np.min(d - need)))
    assert closest >= -1e-9


def test_replan_sees_others_with_the_tracker_gap_only(tmp_path):
    """A replan from 0.36 m beside a standing robot: with "tracker" the robot's disc is its
    radius plus the tracker's separation (0.35 m from the centre), its start is outside
    and the new path keeps that distance; with "margin" the planner margin comes on top
    (0.45 m): the start is inside, what swarm-64 seed 6's replans all met."""
    scn = scenario.load(ring_scenario(tmp_path, 2), {"planner.robot_separation": "tracker"})
    p = plan.plan_all(scn, 0)[0]
    other = np.array(p.spec.start) + [0.0, 0.36]
    r_other = scn.robots[1].radius + scn.sim.robot_separation()
    res = plan.replan(scn, p, p.spec.start, 0.0, [other], [r_other], seed=0, attempt=0)
    assert res.success
    d = np.linalg.norm(res.path_x[:, :2] - other, axis=1)
    assert d.min() >= p.spec.radius + r_other - 1e-9

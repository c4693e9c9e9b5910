"""``PlannerOptions.stop_dead_end``: a planner whose only live vertex has an infeasible QP
stops at once, with the tree and the outcome of the whole budget; a tree that grows is
not changed by it."""

from __future__ import annotations

import dataclasses

import numpy as np

from cbfrrt.planning.cbf.barriers import BarrierStack, BoxBarrier
from cbfrrt.planning.cbf.safety_filter import SafetyFilter
from cbfrrt.planning.dynamics import SingleIntegrator
from cbfrrt.planning.mobile.barriers import DiscBarrier
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs
from cbfrrt.planning.rrt import PlannerOptions, SteeringCBFRRT


def squeezed(gap: float, max_iterations: int, stop: bool) -> SteeringCBFRRT:
    """Robot at the origin between two discs of radius 1.3 closing in at 0.6 m/s, |u_i| <=
    0.2: both rows hold only while the centres are farther than 1.76 m (the rows
    ``u_x >= 0.6 - k h / (2 c)`` and its mirror), so ``gap = 1.7`` is infeasible at t = 0."""
    discs = ConstantVelocityDiscs([[-gap, 0.0], [gap, 0.0]], [[0.6, 0.0], [-0.6, 0.0]],
                                  [1.3, 1.3])
    barrier = BarrierStack([DiscBarrier(discs, k=1.0), BoxBarrier([-5, -5], [5, 5], k=1.0)])
    qp = SafetyFilter([-0.2, -0.2], [0.2, 0.2], backend="daqp")
    opts = PlannerOptions(n_sub=50, edge_duration=2.0, vertex_sampling="uniform",
                          max_iterations=max_iterations, goal_radius=0.1, stop_dead_end=stop)
    return SteeringCBFRRT(SingleIntegrator(2, 0.2), barrier, qp, opts)


def plan(planner):
    return planner.plan(np.zeros(2), np.array([0.0, 4.0]), np.random.default_rng(0))


def test_dead_start_stops_with_the_tree_of_the_whole_budget():
    full, stopped = plan(squeezed(1.7, 200, False)), plan(squeezed(1.7, 200, True))
    assert not full.success and not stopped.success
    assert len(full.tree) == len(stopped.tree) == 1
    assert np.array_equal(full.tree.states[0], stopped.tree.states[0])
    assert full.stats.iterations == 200 and full.stats.empty_edges == 200
    assert stopped.stats.iterations == 1 and stopped.stats.empty_edges == 1
    assert stopped.stats.stop_reason.startswith("the only live vertex is infeasible")


def test_a_growing_tree_is_not_changed():
    """Feasible at the start (gap 2.5), edges cut by the squeeze end in dead vertices while
    other vertices stay live: the same tree with and without the option."""
    a, b = plan(squeezed(2.5, 30, False)), plan(squeezed(2.5, 30, True))
    assert a.stats.edges_truncated >= 1 and len(a.tree) > 1
    assert dataclasses.astuple(a.stats)[:6] == dataclasses.astuple(b.stats)[:6]
    assert len(a.tree) == len(b.tree)
    for ea, eb in zip(a.tree.edge_states, b.tree.edge_states, strict=True):
        assert np.array_equal(ea, eb)

"""Steering CBF-RRT: forward invariance, determinism, success, truncation, budgets.

Trees are checked sub-node by sub-node: every point of every edge polyline is
evaluated with the barrier the planner used (circles inflated by the robot radius
and the planning margin, plus the state bounds) at that point's time stamp, and,
independently, with the plain geometry (centre distance minus radii).

Single integrator: the discrete sub-steps keep ``h >= 0`` exactly (up to round-off)
when ``k dt <= 1``: ``h`` is convex in ``(x, t)`` for a disc moving at constant
velocity, so ``h(x + dt u, t + dt) >= h + dt h' >= (1 - k dt) h``.  The unicycle's
exponential CBF holds in continuous time only; its discrete worst case is measured.

Set ``CBFRRT_SLOW=1`` to run the 10-seed goal tests of the unicycle scenarios (each
plan takes seconds; they run in the benchmark, ``cbfrrt bench``, as well).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib

import numpy as np
import pytest

from cbfrrt.experiments import scenario
from cbfrrt.experiments.errors import InputError
from cbfrrt.experiments.mobile.plan import (
    barrier_for,
    circle_discs,
    initial_state,
    input_bounds,
    model_for,
    plan_all,
    planner_options,
)
from cbfrrt.planning.cbf.barriers import BarrierStack, BoxBarrier
from cbfrrt.planning.cbf.safety_filter import QPStatus, SafetyFilter
from cbfrrt.planning.dynamics import SingleIntegrator
from cbfrrt.planning.mobile.barriers import DiscBarrier
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs
from cbfrrt.planning.rrt import PlannerOptions, PlanStats, SteeringCBFRRT

SLOW = bool(os.environ.get("CBFRRT_SLOW"))
H_TOL = 1e-9


def scenario_dict(name: str) -> dict:
    return tomllib.loads((scenario.SCENARIO_DIR / f"{name}.toml").read_text())


def make(name: str, planner: dict | None = None, robot: dict | None = None,
         obstacles=None):
    """A bundled scenario with some fields replaced, validated like a file."""
    d = scenario_dict(name)
    d.setdefault("planner", {}).update(planner or {})
    d["robots"][0].update(robot or {})
    if obstacles is not None:
        d["obstacles"] = obstacles
    return scenario.parse(d, f"<{name} modified>")


# fast settings for the single-integrator properties: 25 sub-steps of 0.08 s (k dt = 0.08)
FAST = {"n_sub": 25, "max_iterations": 150}


def tree_points(tree):
    X = np.concatenate(tree.edge_states)
    T = np.concatenate(tree.edge_times)
    return X, T


def tree_h(plan) -> np.ndarray:
    """``h`` of the planner's barrier at every sub-node of every edge: ``(K, m)``."""
    X, T = tree_points(plan.result.tree)
    return plan.barrier.values_batch(X, T)


def geometric_clearance(scn, plan) -> tuple[float, float]:
    """Over the tree: smallest centre distance minus (obstacle + robot radius), and the
    smallest distance of the robot's centre to the state bounds."""
    X, T = tree_points(plan.result.tree)
    r = plan.spec.radius
    worst = math.inf
    for c in scn.circles():
        centres = c.center[None] + T[:, None] * c.velocity[None]
        worst = min(worst, float(np.min(np.linalg.norm(X[:, :2] - centres, axis=1)
                                        - (c.radius + r))))
    xmin, xmax, ymin, ymax = scn.bounds
    bounds = min(float(np.min(X[:, 0] - xmin)), float(np.min(xmax - X[:, 0])),
                 float(np.min(X[:, 1] - ymin)), float(np.min(ymax - X[:, 1])))
    return worst, bounds


def moving_obstacles(name: str, speed: float, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    obs = scenario_dict(name)["obstacles"]
    out = []
    for o in obs:
        a = rng.uniform(-math.pi, math.pi)
        out.append({**o, "velocity": [speed * math.cos(a), speed * math.sin(a)]})
    return out


# --------------------------------------------------------------------------- forward invariance


def _check_invariance(scn, seeds):
    n_edges = 0
    for seed in seeds:
        (p,) = plan_all(scn, seed)
        assert p.start_safe
        assert len(p.result.tree) > 1
        H = tree_h(p)
        n_edges += len(p.result.tree.edge_states)
        j = np.unravel_index(np.argmin(H), H.shape)
        assert H[j] >= -H_TOL, f"seed {seed}: h[{p.barrier.labels[j[1]]}] = {H[j]:.3g}"
        circles, bounds = geometric_clearance(scn, p)
        assert circles >= scn.planner.margin - 1e-9, f"seed {seed}: circle clearance {circles}"
        assert bounds >= -1e-9, f"seed {seed}: bound clearance {bounds}"
    return n_edges


def test_forward_invariance_single_integrator_static():
    scn = make("single-robot", FAST)
    assert _check_invariance(scn, range(20)) >= 200


def test_forward_invariance_single_integrator_moving():
    """Paper sim 3: every circle moves at 0.1 m/s (direction drawn per seed)."""
    n_edges = 0
    for seed in range(20):
        scn = make("single-robot", FAST, obstacles=moving_obstacles("single-robot", 0.1, seed))
        n_edges += _check_invariance(scn, [seed])
    assert n_edges >= 200


def _worst_h_unicycle(scn, seeds):
    """Worst h over the trees, for barriers safe at the start, and the start-violated ones."""
    worst_safe, worst_unsafe_drop = math.inf, -math.inf
    for seed in seeds:
        (p,) = plan_all(scn, seed)
        h0 = p.barrier.values(p.x_init, 0.0)
        H = tree_h(p)
        safe = h0 >= 0
        if safe.any():
            worst_safe = min(worst_safe, float(H[:, safe].min()))
        if (~safe).any():
            # a barrier violated at the start never gets worse than at the start
            drop = float(np.max(h0[~safe] - H[:, ~safe].min(0)))
            worst_unsafe_drop = max(worst_unsafe_drop, drop)
    return worst_safe, worst_unsafe_drop


# The exponential CBF holds in continuous time only; between sub-steps (dt = 0.01 s) h may
# dip.  Measured with the exact 1-D solver (closed_form), seeds 0-3, 150 iterations: worst
# h over the barriers safe at the start = 0.553 (unicycle), 0.0628 (unicycle-moving); full
# runs to the goal, seeds 0-9 (closed_form): 0.0973 and 0.0628, i.e. no violation.  The
# barrier violated at the (paper's) start never went below its start value (h = -2.3975).
# Tolerance asserted:
UNICYCLE_H_TOL = 1e-3


@pytest.mark.parametrize("name", ["unicycle-paper-start", "unicycle-moving-paper-start"])
def test_unicycle_worst_h_exact_solver(name):
    scn = make(name, {"max_iterations": 150, "closed_form": True})
    worst_safe, drop = _worst_h_unicycle(scn, range(4))
    assert worst_safe >= -UNICYCLE_H_TOL
    assert drop <= 1e-12


def test_unicycle_worst_h_default_solver():
    """Regression (fixed in 4a9d173): with stale warm-started ProxQP answers this tree left
    the safe set (barrier x>=lo down to h = -0.055); exact solvers stay >= 0.35 here."""
    scn = scenario.load("unicycle-paper-start")
    worst_safe, drop = _worst_h_unicycle(scn, [4])
    assert worst_safe >= -UNICYCLE_H_TOL and drop <= 1e-12


# --------------------------------------------------------------------------- determinism


def build_planner(scn, compiled: bool) -> tuple[SteeringCBFRRT, np.ndarray, np.ndarray]:
    robot = scn.robots[0]
    barrier = barrier_for(scn, robot, circle_discs(scn, robot))
    lo, hi = input_bounds(robot)
    qp = SafetyFilter(lo, hi, backend=scn.planner.qp_backend, closed_form=scn.planner.closed_form)
    opts = dataclasses.replace(planner_options(scn, robot), compiled=compiled)
    planner = SteeringCBFRRT(model_for(scn, robot), barrier, qp, opts)
    return planner, initial_state(robot), np.array(robot.goal)


def assert_same_tree(a, b, tol):
    assert len(a) == len(b)
    assert a.parents == b.parents
    np.testing.assert_allclose(np.array(a.times), np.array(b.times), rtol=0, atol=tol)
    np.testing.assert_allclose(np.array(a.states), np.array(b.states), rtol=0, atol=tol)
    for ea, eb in zip(a.edge_states, b.edge_states, strict=True):
        assert ea.shape == eb.shape
        np.testing.assert_allclose(ea, eb, rtol=0, atol=tol)


@pytest.mark.parametrize(("name", "planner", "seeds"), [
    ("single-robot", {}, [0]),
    ("unicycle-paper-start", {"max_iterations": 30}, [0]),
    ("unicycle-moving-paper-start", {"max_iterations": 30, "closed_form": True}, [1]),
])
def test_compiled_and_reference_give_the_same_tree(name, planner, seeds):
    scn = make(name, planner)
    for seed in seeds:
        trees = []
        for compiled in (True, False):
            pl, x0, goal = build_planner(scn, compiled)
            res = pl.plan(x0, goal, np.random.default_rng(seed))
            trees.append(res)
        a, b = trees
        assert_same_tree(a.tree, b.tree, 1e-9)
        assert a.success == b.success
        assert a.stats.qp_solves == b.stats.qp_solves
        assert a.stats.edges_truncated == b.stats.edges_truncated
        if a.success:
            np.testing.assert_allclose(a.path_x, b.path_x, rtol=0, atol=1e-9)


def test_same_seed_same_tree_different_seed_different_tree():
    scn = scenario.load("single-robot")
    (a,), (b,), (c,) = plan_all(scn, 5), plan_all(scn, 5), plan_all(scn, 6)
    assert_same_tree(a.result.tree, b.result.tree, 0.0)
    np.testing.assert_array_equal(a.result.path_x, b.result.path_x)
    np.testing.assert_array_equal(a.result.path_t, b.result.path_t)
    assert len(a.result.tree) != len(c.result.tree) or not np.array_equal(
        np.array(a.result.tree.states), np.array(c.result.tree.states))
    assert not np.array_equal(a.result.tree.edge_states[0], c.result.tree.edge_states[0])


# --------------------------------------------------------------------------- reaching the goal


def _check_goal(scn, seeds):
    for seed in seeds:
        (p,) = plan_all(scn, seed)
        r = p.result
        assert r.success, f"{scn.name} seed {seed}: {r.stats.stop_reason}"
        assert r.stats.stop_reason == "goal reached"
        np.testing.assert_array_equal(r.path_x[0], p.x_init)
        assert np.linalg.norm(r.path_x[-1, :2] - p.spec.goal) <= p.spec.goal_radius + 1e-12
        assert np.all(np.diff(r.path_t) > 0)
        # the path is the chain of tree edges from the root to the goal vertex
        assert r.goal_vertex == len(r.tree) - 1
        np.testing.assert_array_equal(r.path_x[-1], r.tree.states[r.goal_vertex])


def test_goal_reached_single_robot_30_seeds():
    scn = scenario.load("single-robot")
    _check_goal(scn, range(30))
    _check_invariance(scn, range(30, 33))  # and with the file's settings (100 sub-steps)


@pytest.mark.skipif(not SLOW, reason="10 unicycle plans of seconds each: set CBFRRT_SLOW=1")
@pytest.mark.parametrize("name", ["unicycle-paper-start", "unicycle-moving-paper-start"])
def test_goal_reached_unicycle_10_seeds(name):
    _check_goal(scenario.load(name), range(10))


@pytest.mark.parametrize(("name", "seed"), [("unicycle-paper-start", 0), ("unicycle-moving-paper-start", 1)])
def test_goal_reached_unicycle_smoke(name, seed):
    """One seed per unicycle scenario in the default run, with the exact 1-D solver."""
    _check_goal(make(name, {"closed_form": True}), [seed])


# --------------------------------------------------------------------------- truncated edges


def squeeze_planner(max_iterations=5):
    """Robot at the origin between two discs closing in on it at 0.6 m/s, |u_i| <= 0.2.

    Left disc row: ``u_x >= 0.6 - k h / (2 c)`` with centre distance ``c = 2.5 - 0.6 t``;
    feasible at t = 0 (``u_x >= -0.31``), and both rows cannot hold with ``|u_x| <= 0.2``
    once ``c < 1.76`` (t ~ 1.2 s, inside the first 2 s edge).
    """
    discs = ConstantVelocityDiscs([[-2.5, 0.0], [2.5, 0.0]], [[0.6, 0.0], [-0.6, 0.0]],
                                  [1.3, 1.3])
    barrier = BarrierStack([DiscBarrier(discs, k=1.0),
                            BoxBarrier([-5, -5], [5, 5], k=1.0)])
    qp = SafetyFilter([-0.2, -0.2], [0.2, 0.2], backend="daqp")
    opts = PlannerOptions(n_sub=50, edge_duration=2.0, vertex_sampling="uniform",
                          max_iterations=max_iterations, goal_radius=0.1)
    return SteeringCBFRRT(SingleIntegrator(2, 0.2), barrier, qp, opts), barrier


def test_infeasible_qp_cuts_the_edge_which_is_kept():
    planner, barrier = squeeze_planner()
    x0, goal = np.zeros(2), np.array([0.0, 4.0])
    assert np.all(barrier.values(x0, 0.0) > 0)
    stats = PlanStats()
    X, T, reached, status = planner.safe_steer(x0, 0.0, np.array([0.0, 1.0]), goal, stats)
    assert status is QPStatus.INFEASIBLE and not reached
    assert 2 <= len(X) <= 50  # cut part-way: kept up to the last feasible sub-step
    assert stats.substeps == len(X) - 1
    assert np.all(barrier.values_batch(X, T) >= -H_TOL)

    planner, barrier = squeeze_planner()  # fresh filter statistics
    res = planner.plan(x0, goal, np.random.default_rng(0))
    st = res.stats
    assert not res.success
    assert st.edges_truncated >= 1 and st.qp_infeasible >= 1
    assert st.edges == len(res.tree) - 1 and st.edges + st.empty_edges == st.iterations
    short = [e for e in res.tree.edge_states if len(e) < 51]
    assert len(short) >= st.edges_truncated  # truncated edges are in the tree
    # every edge that was cut, or could not start, ended in one failed QP call
    assert st.qp_infeasible + st.qp_not_converged == st.edges_truncated + st.empty_edges
    qs = planner.qp.stats
    assert qs.calls == st.substeps + st.edges_truncated + st.empty_edges
    assert st.substeps == res.tree.n_subnodes - 1
    assert np.all(barrier.values_batch(*tree_points(res.tree)[:1], tree_points(res.tree)[1])
                  >= -H_TOL)


def test_stats_add_up_on_a_real_run():
    (p,) = plan_all(make("unicycle-paper-start", {"max_iterations": 30, "closed_form": True}), 0)
    st, tree = p.result.stats, p.result.tree
    assert st.edges + st.empty_edges == st.iterations == 30
    assert st.edges == len(tree) - 1
    assert st.substeps == tree.n_subnodes - 1
    assert st.qp_infeasible + st.qp_not_converged == st.edges_truncated + st.empty_edges
    assert st.qp_infeasible >= 1  # the unicycle does cut edges


# --------------------------------------------------------------------------- budgets, inputs


def test_iteration_budget():
    (p,) = plan_all(make("single-robot", {"max_iterations": 3}), 0)
    r = p.result
    assert not r.success
    assert r.stats.iterations == 3
    assert "iteration budget" in r.stats.stop_reason
    assert len(r.path_t) == 0 and r.path_x.shape == (0, 2)
    assert len(r.tree) <= 4


def test_time_budget():
    (p,) = plan_all(make("single-robot", {"max_time_s": 1e-6}), 0)
    assert not p.result.success
    assert "time budget" in p.result.stats.stop_reason


def test_unicycle_paper_start_is_unsafe_and_reported():
    (p,) = plan_all(make("unicycle-paper-start", {"max_iterations": 3}), 0)
    assert p.start_safe is False
    h0 = p.barrier.values(p.x_init, 0.0)
    assert h0.min() < 0 and p.barrier.labels[int(np.argmin(h0))] == "disc2"


def test_unicycle_paper_start_with_reject_raises():
    with pytest.raises(InputError, match="start"):
        make("unicycle-paper-start", robot={"unsafe_start": "reject"})


def test_start_inside_the_planning_margin_with_reject_raises_in_plan_all():
    """Outside the disc + robot radius (the loader accepts it) but inside the margin."""
    d = scenario_dict("single-robot")
    c, r = d["obstacles"][0]["center"], d["obstacles"][0]["radius"]
    rr = d["robots"][0]["radius"]
    start = [c[0] - (r + rr + 0.5 * 0.05), c[1]]
    scn = make("single-robot", {"margin": 0.05}, robot={"start": start})
    with pytest.raises(InputError, match="violates barrier disc0"):
        plan_all(scn, 0)


# --------------------------------------------------------------------------- dead ends


def test_unicycle_seed_537_dead_ends_are_not_sampled():
    """The end of an edge cut by an infeasible QP (§7.4) is a dead end: that QP does not
    depend on the steering parameter, so every edge from it is empty, and with
    ``fewest_children_tie = "newest"`` biased picks would keep choosing it (``unicycle``
    seed 537 spent 15345 of 20000 iterations on empty edges).  Dead ends stay in the tree
    but are not sampled, so seed 537 plans well within its budget."""
    scn = scenario.load("unicycle")
    (p,) = plan_all(scn, 537)
    res, tree = p.result, p.result.tree
    assert res.success, res.stats.stop_reason
    assert res.stats.empty_edges == 0
    assert res.stats.iterations <= 2000
    live = set(tree.live)
    dead = [v for v in range(len(tree)) if v not in live]
    assert res.stats.edges_truncated >= 10 and len(dead) == res.stats.edges_truncated
    assert all(tree.parents[v] in live for v in range(1, len(tree)))
    lo, hi = input_bounds(p.spec)
    for v in dead:  # the QP at a dead end is infeasible for any reference
        A, b = p.barrier.rows(tree.states[v], tree.times[v])
        for w in (-4.0, 0.0, 4.0):
            assert SafetyFilter(lo, hi, backend="daqp").solve(
                np.array([w]), A, b).status is QPStatus.INFEASIBLE

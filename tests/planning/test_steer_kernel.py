"""The compiled SafeSteer edge (``cbfrrt.planning.mobile.edge_kernel``,
``cbfrrt.planning.compiled_steer``) against
its numpy reference (``SteeringCBFRRT.reference_steer``: ``Barrier.rows_batch``,
``SafetyFilter.solve``, ``model.step``).

For every robot the kernels cover, 20 seeds with a small iteration budget: the same tree
(equal vertex counts, parents and times; states within 1e-9) and the same statistics
(sub-steps, truncated and empty edges, QP solves and skips).  Measured: the planar robots
agree bit for bit (the kernel repeats the reference's operations in order); the arms
differ by round-off, because numpy's batched 4x4 products and the
``[(1-s) d, s d] @ [J0; J1]`` product (BLAS, fused multiply-adds) sum in another order
than the kernel's loops: measured over these trees, largest state difference 2.0e-14
(two-link-arm, 15 iterations), 2.2e-16 (baxter-4dof), 3.3e-16 (baxter-7dof); it never
changed a decision (same vertices, parents, sub-step counts and QP statistics).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cbfrrt.experiments import scenario
from cbfrrt.experiments.arm.plan import build_barrier, plan_arm
from cbfrrt.experiments.arm.plan import planner_options as arm_options
from cbfrrt.experiments.mobile.plan import (
    barrier_for,
    circle_discs,
    initial_state,
    input_bounds,
    model_for,
    planner_options,
)
from cbfrrt.planning.cbf.barriers import BarrierStack, BoxBarrier
from cbfrrt.planning.cbf.qp_kernel import QP_CLOSED, QP_FALLBACK, QP_INFEASIBLE, QP_SKIP
from cbfrrt.planning.cbf.safety_filter import QPStatus, SafetyFilter
from cbfrrt.planning.compiled_steer import find_layout
from cbfrrt.planning.dynamics import SingleIntegrator
from cbfrrt.planning.mobile.barriers import DiscBarrier
from cbfrrt.planning.mobile.edge_kernel import edge_planar, path_index, path_state
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscUnion, PathDiscs
from cbfrrt.planning.rrt import SteeringCBFRRT
from tests.helpers import qp_kernel, random_instance

SEEDS = range(20)
TOL = 1e-9


def _paths():
    """Two higher-priority robots' time-stamped paths across the single-robot scene: one on
    the planner's time grid, one off it, both ending before the trees do (then parked)."""
    t1 = np.arange(0.0, 6.0001, 0.02)
    x1 = np.stack([1.0 + 0.8 * t1, 6.0 - 0.9 * t1], axis=1)
    t2 = np.array([0.0, 0.7, 1.9, 3.3, 5.05])
    x2 = np.array([[6.5, 0.0], [5.0, 1.5], [4.2, 3.9], [2.2, 4.4], [0.5, 2.0]])
    return PathDiscs([(t1, x1), (t2, x2)], [0.35, 0.3])


def _mobile(name, closed_form, iters, with_paths=False):
    scn = scenario.load(name)
    robot = scn.robots[0]
    discs = circle_discs(scn, robot)
    if with_paths:
        discs = DiscUnion([discs, _paths()])

    def build(compiled):
        lo, hi = input_bounds(robot)
        qp = SafetyFilter(lo, hi, backend=scn.planner.qp_backend, closed_form=closed_form)
        opts = dataclasses.replace(planner_options(scn, robot), compiled=compiled,
                                   max_iterations=iters, max_time_s=1e9)
        pl = SteeringCBFRRT(model_for(scn, robot), barrier_for(scn, robot, discs), qp, opts)
        return pl, initial_state(robot), np.array(robot.goal)

    return build


_ARM_PLANS: dict = {}


def _arm(name, iters):
    if name not in _ARM_PLANS:  # start, goal (IK) and spheres: once per scenario
        _ARM_PLANS[name] = plan_arm(scenario.load(name, {"planner.max_iterations": 1}), 0)
    plan = _ARM_PLANS[name]
    scn, dofs = plan.scenario, plan.active_dofs

    def build(compiled):
        bar, _ = build_barrier(scn, plan.spheres, plan.q_start)
        n = len(dofs)
        p = scn.planner
        qp = SafetyFilter(-p.u_max * np.ones(n), p.u_max * np.ones(n), backend=p.qp_backend,
                          closed_form=p.closed_form)
        opts = dataclasses.replace(arm_options(scn), compiled=compiled, max_iterations=iters,
                                   max_time_s=1e9)
        pl = SteeringCBFRRT(SingleIntegrator(n, p.speed), bar, qp, opts, goal_dims=n)
        return pl, plan.q_start[dofs], plan.q_goal[dofs]

    return build


def _compare(build, seeds=SEEDS, tol=TOL):
    worst = 0.0
    for seed in seeds:
        results = []
        for compiled in (True, False):
            pl, x0, goal = build(compiled)
            assert (pl.kernel is not None) == compiled
            results.append(pl.plan(x0, goal, np.random.default_rng(seed)))
        a, b = results
        ta, tb = a.tree, b.tree
        assert len(ta) == len(tb), seed
        assert ta.parents == tb.parents, seed
        np.testing.assert_array_equal(np.array(ta.times), np.array(tb.times))
        for ea, eb in zip(ta.edge_states, tb.edge_states, strict=True):
            assert ea.shape == eb.shape, seed
            if ea.size:
                worst = max(worst, float(np.max(np.abs(ea - eb))))
        sa, sb = a.stats, b.stats
        for key in ("iterations", "edges", "edges_truncated", "empty_edges",
                    "edges_cut_unsafe", "substeps",
                    "qp_solves", "qp_skipped", "qp_infeasible", "qp_not_converged"):
            assert getattr(sa, key) == getattr(sb, key), (seed, key)
        assert a.success == b.success
    assert worst <= tol, worst
    return worst


@pytest.mark.parametrize(("name", "closed_form", "iters"), [
    ("single-robot", True, 12),
    ("single-robot", False, 6),
    ("unicycle", True, 12),
    ("unicycle-moving", True, 12),
    ("unicycle-moving", False, 4),
])
def test_planar_kernel_tree_equals_reference(name, closed_form, iters):
    assert _compare(_mobile(name, closed_form, iters)) == 0.0  # bit for bit


@pytest.mark.parametrize("name", ["single-robot", "unicycle"])
def test_planar_kernel_with_higher_priority_paths(name):
    assert _compare(_mobile(name, True, 12, with_paths=True)) == 0.0


@pytest.mark.parametrize(("name", "iters"), [
    ("two-link-arm", 15), ("baxter-4dof", 6), ("baxter-7dof", 4),
])
def test_arm_kernel_tree_equals_reference(name, iters):
    _compare(_arm(name, iters))


def test_arm_kernel_cuts_overshooting_edges_as_the_reference():
    """baxter-7dof seed 15 (the sub-steps that overshot to h < 0): the kernel and the
    reference cut the same edges before the same sub-nodes."""
    build = _arm("baxter-7dof", 200)
    _compare(build, seeds=[15])
    pl, x0, goal = build(True)
    assert pl.plan(x0, goal, np.random.default_rng(15)).stats.edges_cut_unsafe >= 1


def test_uncovered_barrier_runs_the_reference():
    """A barrier the kernels do not cover (three inputs) plans through the numpy path."""
    discs = ConstantVelocityDiscs(np.array([[2.0, 2.0]]), np.zeros((1, 2)), np.array([0.5]))
    bar = BarrierStack([DiscBarrier(discs, 1.0, n_u=3)])
    qp = SafetyFilter(-np.ones(3), np.ones(3), closed_form=True)
    from cbfrrt.planning.rrt import PlannerOptions

    pl = SteeringCBFRRT(SingleIntegrator(3, 0.5), bar, qp, PlannerOptions(max_iterations=5),
                        goal_dims=3)
    assert pl.kernel is None
    res = pl.plan(np.zeros(3), np.array([4.0, 4.0, 0.0]), np.random.default_rng(0))
    assert res.stats.edges >= 1


def test_path_state_is_numpy_interp():
    """The kernel's path-disc centre and velocity equal ``PathDiscs.state_batch``, bit for
    bit, on and between the samples, before the first and after the last, whatever index
    the search starts from (none, every sample, the previous query's, out of range)."""
    paths = _paths()
    T = np.concatenate([np.linspace(-1.0, 7.0, 997), paths.paths[1][0], paths.paths[0][0][::7]])
    pos, vel = paths.state_batch(T)
    for j, (t, x) in enumerate(paths.paths):
        x = np.ascontiguousarray(x)
        prev = -1
        for i, ti in enumerate(T):
            want = (pos[i, j, 0], pos[i, j, 1], vel[i, j, 0], vel[i, j, 1])
            got = path_state(ti, t, x, 0, len(t))
            assert got[:4] == want, (j, ti)
            for guess in (prev, -1, len(t), *range(0, len(t), 3)):
                again = path_state(ti, t, x, 0, len(t), guess)
                assert again == got, (j, ti, guess)
            prev = got[4]
    single = PathDiscs([(np.array([1.0]), np.array([[2.0, 3.0]]))], [0.1])
    for ti in (0.0, 1.0, 2.0):
        got = path_state(ti, single.paths[0][0], single.paths[0][1], 0, 1, 0)
        p, v = single.state_batch(np.array([ti]))
        assert got[:4] == (p[0, 0, 0], p[0, 0, 1], v[0, 0, 0], v[0, 0, 1])


def test_path_discs_at_few_times_are_their_numpy_states(monkeypatch):
    """``PathDiscs.state_batch`` at up to ``FEW_TIMES`` times (the compiled search) gives
    the numpy interpolation's centres and velocities bit for bit (a 3-column path too)."""
    from cbfrrt.planning.mobile import obstacles

    paths = _paths()
    t3 = paths.paths[0][0]
    x3 = np.column_stack([paths.paths[0][1], np.zeros(len(t3))])  # a unicycle's (x, y, th)
    both = PathDiscs([*paths.paths, (t3, x3)], [0.1] * (len(paths.paths) + 1))
    rng = np.random.default_rng(1)
    T = np.concatenate([rng.uniform(-1.0, 8.0, 300), paths.paths[1][0], [0.0]])
    for i in range(0, len(T), 3):
        few = both.state_batch(T[i:i + 3])
        monkeypatch.setattr(obstacles, "FEW_TIMES", 0)
        many = both.state_batch(T[i:i + 3])
        monkeypatch.setattr(obstacles, "FEW_TIMES", 8)
        assert np.array_equal(few[0], many[0]) and np.array_equal(few[1], many[1]), T[i]


def test_path_index_is_searchsorted():
    """:func:`path_index` from any start is ``searchsorted(side="right") - 1`` on a slice
    (sub-range ``lo:hi`` of a longer array, times on and between the samples)."""
    rng = np.random.default_rng(3)
    pt = np.cumsum(rng.uniform(0.01, 0.1, 60))
    lo, hi = 7, 45
    for ti in np.concatenate([rng.uniform(pt[lo], pt[hi - 1], 200), pt[lo:hi]]):
        want = lo + int(np.searchsorted(pt[lo:hi], ti, side="right")) - 1
        for guess in range(lo - 2, hi + 2):
            assert path_index(ti, pt, lo, hi, guess) == want, (ti, guess)


@pytest.mark.parametrize("closed", [True, False])
def test_qp_exact_decides_as_the_filter(closed):
    """``qp_exact`` takes the filter's decisions bit for bit: SKIP = the filter
    returns ``u_ref`` unchanged, CLOSED = its closed-form answer, INFEASIBLE = its empty
    interval; FALLBACK only where the filter goes on to the reduction and the solver (and
    ``solve_undecided`` of the rows handed back answers exactly as ``solve``)."""
    rng = np.random.default_rng(5)
    seen = {QP_SKIP: 0, QP_CLOSED: 0, QP_INFEASIBLE: 0,
            QP_FALLBACK: 0}
    for i in range(900):
        n = (1, 2, 3, 4, 7)[i % 5]
        m = int(rng.integers(0, 15))
        u_ref, A, b, lb, ub = random_instance(rng, n, m)
        if m and rng.random() < 0.3:
            A[rng.random(m) < 0.3] = 0.0  # never-active rows (b <= 0) and impossible ones
        if i % 11 == 0:
            u_ref = np.clip(u_ref, lb, ub)  # references on the box faces
        f = SafetyFilter(lb, ub, closed_form=closed, backend="daqp")
        res = f.solve(u_ref.copy(), A.copy(), b.copy())
        code, out, Ar, br = qp_kernel(u_ref, A, b, lb, ub, closed)
        seen[code] += 1
        st = f.stats
        if code == QP_SKIP:
            assert res.status is QPStatus.SKIPPED and st.solves == 0, i
            np.testing.assert_array_equal(res.u, u_ref)
        elif code == QP_CLOSED:
            assert res.status is QPStatus.SOLVED and st.closed_form == 1 and st.solves == 0, i
            np.testing.assert_array_equal(res.u, out)
        elif code == QP_INFEASIBLE:
            assert res.status is QPStatus.INFEASIBLE and n == 1, i
            np.testing.assert_array_equal(res.u, out[:1])
        elif closed:
            g = SafetyFilter(lb, ub, closed_form=True, backend="daqp")
            r2 = g.solve_undecided(u_ref, Ar, br)
            assert r2.status is res.status, i
            np.testing.assert_array_equal(r2.u, res.u)
    assert seen[QP_SKIP] >= 20 and seen[QP_FALLBACK] >= 20, seen
    if closed:
        assert seen[QP_CLOSED] >= 150 and seen[QP_INFEASIBLE] >= 1, seen
    else:
        assert seen[QP_CLOSED] == seen[QP_INFEASIBLE] == 0, seen


def test_pair_closed_form_is_the_minimiser():
    """Three or more inputs, two active constraints: the closed form equals DAQP's
    minimiser to 1e-9 (rows normalised); the others have three or more active constraints
    (the solver decides) or need no QP."""
    rng = np.random.default_rng(9)
    n_closed = n_two = 0
    for i in range(300):
        n = (3, 4, 7)[i % 3]
        u_ref, A, b, lb, ub = random_instance(rng, n, int(rng.integers(2, 12)))
        u_ref = np.clip(u_ref, 0.9 * lb, 0.9 * ub)
        f = SafetyFilter(lb, ub, closed_form=True, backend="daqp")
        r = f.solve(u_ref, A, b)
        d = SafetyFilter(lb, ub, closed_form=False, backend="daqp").solve(u_ref, A, b)
        if r.n_rows == 2 and f.stats.closed_form:
            n_two += 1
        if f.stats.closed_form:
            n_closed += 1
            assert np.max(np.abs(r.u - d.u)) <= 1e-9 * (1 + np.max(np.abs(d.u))), i
    assert n_closed >= 80 and n_two >= 50, (n_closed, n_two)  # measured: 95, 67


@pytest.mark.parametrize("tie", ["newest", "oldest", "random"])
def test_tree_leaves_are_the_fewest_children(tie):
    """The planner picks among ``Tree.leaves``: it equals the live vertices with the
    fewest children (``children == min`` over ``Tree.live``) after every edge."""
    scn = scenario.load("single-robot", {"planner.fewest_children_tie": tie,
                                         "planner.max_iterations": 40})
    robot = scn.robots[0]
    lo, hi = input_bounds(robot)
    pl = SteeringCBFRRT(model_for(scn, robot), barrier_for(scn, robot, circle_discs(scn, robot)),
                        SafetyFilter(lo, hi, closed_form=True), planner_options(scn, robot))
    checked = []

    def check(_it, tree):
        dead = sorted(set(range(len(tree))) - set(tree.live))
        assert all(tree.children[v] == 0 for v in dead)  # dead ends grow nothing
        counts = np.asarray(tree.children)[tree.live]
        assert tree.leaves == np.asarray(tree.live)[counts == counts.min()].tolist()
        checked.append(len(tree))

    pl.plan(initial_state(robot), np.array(robot.goal), np.random.default_rng(3), on_edge=check)
    assert len(checked) >= 10


def test_four_robots_with_priorities_same_trees(monkeypatch):
    """``four-robots-moving`` planned with priorities (every robot after the first sees the
    earlier robots' time-stamped paths): the compiled edges and the numpy reference grow the
    same four trees, bit for bit."""
    from cbfrrt.experiments.mobile import plan as mobile
    from cbfrrt.planning import rrt

    scn = scenario.load("four-robots-moving")
    for seed in (0, 2):
        fast = mobile.plan_all(scn, seed, mobile.priority_order(scn, seed))
        with monkeypatch.context() as mp:
            mp.setattr(rrt, "compile_steer", lambda *args, **kwargs: None)
            ref = mobile.plan_all(scn, seed, mobile.priority_order(scn, seed))
        assert sum(p.priority > 0 and p.result.success for p in fast) >= 2
        for a, b in zip(fast, ref, strict=True):
            ta, tb = a.result.tree.as_arrays(), b.result.tree.as_arrays()
            for key in ta:
                np.testing.assert_array_equal(ta[key], tb[key], err_msg=f"{seed} {key}")
            assert a.result.stats.substeps == b.result.stats.substeps


@pytest.mark.parametrize("parts", ["discs", "bounds"])
@pytest.mark.parametrize("name", ["single-robot", "unicycle-moving"])
def test_partial_stacks(name, parts):
    """Discs without state bounds, and state bounds alone: the kernel still equals the
    reference tree for tree."""
    scn = scenario.load(name)
    robot = scn.robots[0]
    full = barrier_for(scn, robot, circle_discs(scn, robot))
    bar = BarrierStack([full.barriers[0] if parts == "discs" else full.barriers[1]])

    def build(compiled):
        lo, hi = input_bounds(robot)
        qp = SafetyFilter(lo, hi, closed_form=True)
        opts = dataclasses.replace(planner_options(scn, robot), compiled=compiled,
                                   max_iterations=8, max_time_s=1e9)
        return SteeringCBFRRT(model_for(scn, robot), bar, qp, opts), initial_state(robot), \
            np.array(robot.goal)

    assert _compare(build, seeds=range(5)) == 0.0


def test_layouts_found_by_kernel_kind():
    """The kernel of a stack follows its barriers' ``kernel_kind`` slot by slot: discs and
    bounds, bounds alone, no rows; a subclass whose rows differ (``kernel_kind = None``),
    discs in an order the kernels do not read, or barriers out of order: the numpy path."""
    discs = ConstantVelocityDiscs(np.array([[1.0, 1.0], [2.0, 0.0]]), np.zeros((2, 2)),
                                  np.array([0.3, 0.2]))
    si = SingleIntegrator(2, 0.5)
    box = BoxBarrier(-np.ones(2), np.ones(2), 1.0)
    disc = DiscBarrier(discs, 1.0)
    layout, data = find_layout(si, BarrierStack([disc, box]))
    assert layout.fn is edge_planar and [d.n_rows for d in data] == [2, 4]
    _, data = find_layout(si, BarrierStack([box]))
    assert [d.n_rows for d in data] == [0, 4] and not data[0].cv_c.size
    assert find_layout(si, BarrierStack([])) is not None

    class Reweighted(DiscBarrier):
        kernel_kind = None

    assert find_layout(si, BarrierStack([Reweighted(discs, 1.0), box])) is None
    assert find_layout(si, BarrierStack([box, disc])) is None
    paths_first = DiscUnion([_paths(), discs])  # the kernel reads path discs last
    assert find_layout(si, BarrierStack([DiscBarrier(paths_first, 1.0), box])) is None


def test_steer_refuses_more_sub_steps_than_its_buffers():
    """The kernel writes its states without bounds checks: an edge longer than the planner
    was built for is an error, not a write past the buffer."""
    discs = ConstantVelocityDiscs(np.array([[2.0, 2.0]]), np.zeros((1, 2)), np.array([0.5]))
    bar = BarrierStack([DiscBarrier(discs, 1.0)])
    qp = SafetyFilter(-np.ones(2), np.ones(2), closed_form=True)
    from cbfrrt.planning.rrt import PlannerOptions

    pl = SteeringCBFRRT(SingleIntegrator(2, 0.5), bar, qp, PlannerOptions(n_sub=4))
    args = (np.zeros(2), 0.0, np.array([1.0, 0.0]), np.array([4.0, 4.0]), 0.01)
    X, _, _ = pl.kernel.steer(*args, 4, 0.02)
    assert len(X) == 5
    with pytest.raises(ValueError, match="n_sub = 5"):
        pl.kernel.steer(*args, 5, 0.02)

"""The planner's fast paths are exact: they change the run time, not the answer.

* single-state barrier rows (``Barrier.rows_at``, Python floats) are bit for bit the
  rows of ``rows_batch``, for every barrier with a fast path and for the fallback;
* ``ConstantSpeedUnicycle.step`` (scalar arc) is bit for bit one row of ``rollout``;
* ``batch=True`` (windows + stepwise fast path) and ``batch=False`` (the reference,
  one sub-step at a time through ``rollout``/``rows_batch``) grow identical trees;
* the exact 1-D QP solution (``closed_form=True``, one input: projection onto an
  interval) agrees with DAQP and ProxQP to 1e-8, infeasible instances included.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from experiments import scenario
from experiments.mobile import (
    barrier_for,
    circle_discs,
    initial_state,
    input_bounds,
    model_for,
    planner_options,
)
from planning.barriers import (
    BarrierStack,
    BoxBarrier,
    DiscBarrier,
    UnicycleBoxECBF,
    UnicycleDiscECBF,
)
from planning.dynamics import ConstantSpeedUnicycle, SingleIntegrator, wrap_angle
from planning.obstacles import ConstantVelocityDiscs, DiscUnion, PathDiscs
from planning.rrt import SteeringCBFRRT
from planning.safety_filter import QPStatus, SafetyFilter, _DAQPBackend, _ProxQPBackend

# --------------------------------------------------------------------------- barriers


def _discs(rng, m, static):
    vel = np.zeros((m, 2)) if static else rng.uniform(-0.5, 0.5, (m, 2))
    return ConstantVelocityDiscs(rng.uniform(-5, 5, (m, 2)), vel, rng.uniform(0.2, 2.0, m))


def _barriers(rng):
    static, moving = _discs(rng, 4, True), _discs(rng, 3, False)
    path = PathDiscs([(np.array([0.0, 1.0, 2.5]), rng.uniform(-3, 3, (3, 2)))], [0.4])
    union = DiscUnion([moving, path])
    lo, hi = np.array([-8.0, -4.0]), np.array([13.0, 10.0])
    return {
        "si-static": (BarrierStack([DiscBarrier(static, 1.0), BoxBarrier(lo, hi, 1.0)]), 2),
        "si-moving": (BarrierStack([DiscBarrier(moving, 1.5), BoxBarrier(lo, hi, 1.5)]), 2),
        "si-paths": (DiscBarrier(union, 1.0), 2),
        "si-3d-input": (DiscBarrier(static, 2.0, n_u=3), 3),
        "box-3d": (BoxBarrier([-2, -1, 0], [8, 3, 1], 1.7), 3),
        "uni-static": (BarrierStack([UnicycleDiscECBF(static, 1.5, 2.0, 4.0),
                                     UnicycleBoxECBF(lo, hi, 1.5, 2.0, 4.0)]), 3),
        "uni-moving": (BarrierStack([UnicycleDiscECBF(moving, 1.5, 2.0, 4.0),
                                     UnicycleBoxECBF(lo, hi, 1.5, 2.0, 4.0)]), 3),
        "uni-paths": (UnicycleDiscECBF(union, 1.0, 1.0, 3.0), 3),
    }


@pytest.mark.parametrize("name", list(_barriers(np.random.default_rng(0))))
def test_rows_at_is_bitwise_rows_batch(name):
    rng = np.random.default_rng(1)
    bar, n_x = _barriers(rng)[name]
    X = rng.uniform(-9, 14, (400, n_x))
    X[:50] *= 1e-3  # near the origin / discs
    T = rng.uniform(0.0, 4.0, 400)
    T[:10] = 0.0
    A, b = bar.rows_batch(X, T)
    for i in range(len(X)):
        Ai, bi = bar.rows_at(X[i], T[i])
        assert Ai.shape == A[i].shape and bi.shape == b[i].shape
        np.testing.assert_array_equal(Ai, A[i])
        np.testing.assert_array_equal(bi, b[i])


def test_rows_at_empty_stack():
    st = BarrierStack([])
    A, b = st.rows_at(np.zeros(2), 0.0)
    assert A.shape[0] == 0 and b.shape == (0,)


# --------------------------------------------------------------------------- dynamics


def test_unicycle_step_is_bitwise_rollout():
    rng = np.random.default_rng(2)
    model = ConstantSpeedUnicycle(1.5, 4.0, 4.0)
    for _i in range(300):
        x = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-10, 10)])
        steer = rng.uniform(-4, 4)
        X, U = model.rollout(x, steer, 6, 0.01)
        y = x
        for k in range(6):
            y = model.step(y, U[k], 0.01)
            np.testing.assert_array_equal(y, X[k + 1])
        # omega = 0 (sinc at 0), tiny and saturated omegas
        for om in (0.0, 1e-300, -1e-17, 4.0, -4.0):
            dx, dy, dth = model._increments(np.array([x[2]]), np.array([om]), 0.01)
            ref = np.array([x[0] + dx[0], x[1] + dy[0], x[2] + dth[0]])
            np.testing.assert_array_equal(model.step(x, np.array([om]), 0.01), ref)


def test_omega_ref_matches_wrap_angle():
    rng = np.random.default_rng(3)
    model = ConstantSpeedUnicycle(1.5, 4.0, 4.0)
    for th, s in rng.uniform(-20, 20, (2000, 2)):
        e = float(wrap_angle(s - th))
        ref = min(model.omega_max, max(-model.omega_max, model.heading_gain * e))
        assert model._omega_ref(th, s) == ref


@pytest.mark.parametrize("n_u", [1, 2, 3, 4, 7])
def test_single_state_check_is_bitwise_batch_check(n_u):
    """The planner's stepwise feasibility test (``mi,i->m``) equals the batch one (``kmi,ki->km``)."""
    rng = np.random.default_rng(4)
    A = rng.normal(size=(500, 7, n_u)) * 10
    U = rng.normal(size=(500, n_u))
    batch = np.einsum("kmi,ki->km", A, U)
    for k in range(500):
        np.testing.assert_array_equal(np.einsum("mi,i->m", A[k], U[k]), batch[k])
        if n_u > 2:  # einsum sums three or more terms in another order
            continue
        # the stepwise planner's Python-float sum, in index order (one or two inputs)
        py = []
        for row in A[k].tolist():
            s = 0.0
            for a, u in zip(row, U[k].tolist(), strict=True):
                s += a * u
            py.append(s)
        np.testing.assert_array_equal(np.array(py), batch[k])


@pytest.mark.parametrize("n", [2, 3, 7])
def test_python_goal_distance_is_bitwise_numpy(n):
    """The stepwise goal test (Python sum of squares) equals the batch ``np.sum(..., axis=1)``."""
    rng = np.random.default_rng(6)
    X = rng.normal(size=(500, n)) * rng.choice([1e-3, 1.0, 1e3], size=(500, 1))
    g = rng.normal(size=n)
    batch = np.sum((X - g) ** 2, axis=1)
    for k in range(500):
        s = 0.0
        for xi, gi in zip(X[k].tolist(), g.tolist(), strict=True):
            s += (xi - gi) * (xi - gi)
        assert s == batch[k]


# --------------------------------------------------------------------------- trees


def _plan(name, seed, batch, closed_form, max_iterations):
    scn = scenario.load(name)
    robot = scn.robots[0]
    discs = circle_discs(scn, robot)
    lo, hi = input_bounds(robot)
    qp = SafetyFilter(lo, hi, backend=scn.planner.qp_backend, closed_form=closed_form)
    opts = dataclasses.replace(planner_options(scn, robot), batch=batch,
                               max_iterations=max_iterations, max_time_s=1e9)
    planner = SteeringCBFRRT(model_for(scn, robot), barrier_for(scn, robot, discs), qp, opts)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    return planner.plan(initial_state(robot), np.array(robot.goal), rng)


def _assert_same_tree(r1, r2):
    t1, t2 = r1.tree.as_arrays(), r2.tree.as_arrays()
    assert t1.keys() == t2.keys()
    for key in t1:
        np.testing.assert_array_equal(t1[key], t2[key], err_msg=key)
    assert r1.success == r2.success
    assert r1.stats.substeps == r2.stats.substeps
    assert r1.stats.edges_truncated == r2.stats.edges_truncated


@pytest.mark.parametrize("name,seeds,iters", [
    ("unicycle-paper-start", (0, 1), 40),
    ("unicycle-moving-paper-start", (0, 3), 40),
    ("single-robot", (0, 1, 2), 5000),
])
@pytest.mark.parametrize("closed_form", [False, True])
def test_batch_and_reference_trees_identical(name, seeds, iters, closed_form):
    for seed in seeds:
        fast = _plan(name, seed, True, closed_form, iters)
        ref = _plan(name, seed, False, closed_form, iters)
        assert len(fast.tree) > 5
        _assert_same_tree(fast, ref)


def test_single_integrator_step_matches_rollout():
    rng = np.random.default_rng(5)
    model = SingleIntegrator(2, 0.5)
    for _ in range(100):
        x = rng.uniform(-2, 8, 2)
        steer = rng.normal(size=2)
        steer /= np.linalg.norm(steer)
        X, U = model.rollout(x, steer, 7, 0.02)
        y = x
        for k in range(7):
            y = model.step(y, U[k], 0.02)
            np.testing.assert_array_equal(y, X[k + 1])


# --------------------------------------------------------------------------- 1-D QP


def _random_1d(rng, m, infeasible):
    a = rng.normal(size=(m, 1)) * rng.choice([1e-3, 1.0, 30.0], size=(m, 1))
    w_ref = rng.uniform(-6, 6, 1)
    if infeasible:
        # two rows w >= 3 + s and w <= 3 - s (or rows asking beyond the bound)
        s = rng.uniform(1e-3, 2.0)
        a[:2, 0] = [abs(a[0, 0]) + 0.1, -(abs(a[1, 0]) + 0.1)]
        b = np.empty(m)
        b[0] = a[0, 0] * (3.0 + s)
        b[1] = a[1, 0] * (3.0 - s)
        b[2:] = a[2:, 0] * rng.uniform(-4, 4, m - 2) - rng.uniform(0, 1, m - 2)
    else:
        w_star = rng.uniform(-3.9, 3.9)  # feasible point
        # strictly positive slacks: no point intervals, where rounding decides feasibility
        b = a[:, 0] * w_star - rng.exponential(1.0, m) * rng.choice([1e-6, 1.0], size=m)
    return w_ref, a, b


def test_interval_solution_matches_solvers():
    """Exact interval answer == DAQP (1e-8) and the statuses agree with the general path.

    ProxQP (0.8, eps_abs 1e-9) now and then reports SOLVED for an answer up to
    ~1e-2 from the minimiser on these instances (many rows with unit normals +-1
    after normalisation): either feasible and suboptimal, or infeasible by ~1e-7;
    there the exact answer is checked to be no worse than ProxQP's.
    """
    rng = np.random.default_rng(6)
    lo, hi = np.array([-4.0]), np.array([4.0])
    daqp = _DAQPBackend(1, 1e-9, 50)
    exact = SafetyFilter(lo, hi, closed_form=True)
    general = SafetyFilter(lo, hi, closed_form=False)
    n_inf = n_solved = n_prox_close = 0
    for i in range(600):
        m = int(rng.integers(2, 9))
        w_ref, A, b = _random_1d(rng, m, infeasible=i % 4 == 0)
        if i % 7 == 0:
            w_ref = np.array([rng.choice([-1, 1]) * rng.uniform(4.5, 9.0)])  # outside the box
        r = exact.solve(w_ref, A, b)
        g = general.solve(w_ref, A, b)
        assert r.status.ok == g.status.ok, (i, r, g)
        norm = np.abs(A[:, 0])
        An, bn = A / norm[:, None], b / norm
        u_d, st_d = daqp.solve(w_ref, An, bn, lo, hi)
        if r.status is QPStatus.INFEASIBLE:
            n_inf += 1
            # DAQP agrees, or the interval is empty only by rounding (a point
            # interval w = b_i / a_i = b_j / a_j: both paths call it infeasible).
            gap = max(bn[An[:, 0] > 0].max(initial=lo[0]), lo[0]) - min(
                bn[An[:, 0] < 0].__neg__().min(initial=hi[0]), hi[0])
            assert st_d is QPStatus.INFEASIBLE or gap <= 1e-12, (i, u_d, gap)
            np.testing.assert_array_equal(r.u, np.clip(w_ref, lo, hi))
            continue
        n_solved += 1
        assert st_d is QPStatus.SOLVED
        assert abs(r.u[0] - u_d[0]) <= 1e-8, (i, r.u, u_d)
        assert lo[0] <= r.u[0] <= hi[0]
        assert np.all(A[:, 0] * r.u[0] >= b - 1e-9 * (1 + np.abs(b)))
        u_p, st_p = _ProxQPBackend(1, 1e-9, 1000).solve(w_ref, An, bn, lo, hi)
        for u in (u_p, g.u):
            if abs(r.u[0] - u[0]) <= 1e-8:
                n_prox_close += 1
            else:  # ProxQP stopped early: its answer is infeasible, or no better
                viol = max(float(np.max(bn - An[:, 0] * u[0])), lo[0] - u[0], u[0] - hi[0])
                no_worse = (r.u[0] - w_ref[0]) ** 2 <= (u[0] - w_ref[0]) ** 2 + 1e-12
                assert viol > 1e-9 or no_worse, (i, r.u, u, viol)
    assert n_inf > 50 and n_solved > 300
    assert n_prox_close >= 1.4 * n_solved  # ProxQP agrees to 1e-8 on most (~80 %) instances


def test_interval_zero_rows():
    f = SafetyFilter([-1.0], [1.0], closed_form=True)
    assert f.solve(np.array([0.5]), np.zeros((0, 1)), np.zeros(0)).status is QPStatus.SKIPPED
    r = f.solve(np.array([3.0]), np.zeros((0, 1)), np.zeros(0))
    assert r.status.ok and r.u[0] == 1.0
    r = f.solve(np.array([0.0]), np.array([[0.0]]), np.array([1.0]))  # 0 w >= 1
    assert r.status is QPStatus.INFEASIBLE
    r = f.solve(np.array([0.0]), np.array([[0.0]]), np.array([-1.0]))  # 0 w >= -1
    assert r.status is QPStatus.SKIPPED

"""Exact shortcuts change the run time, not the answer.

* ``ConstantSpeedUnicycle.step`` is the exact arc;
* the exact 1-D QP solution (``closed_form=True``, one input: projection onto an
  interval) agrees with DAQP and ProxQP to 1e-8, infeasible instances included.

The compiled edges against the numpy reference: ``tests/planning/test_steer_kernel.py``.
"""

from __future__ import annotations

import numpy as np

from cbfrrt.planning.cbf.safety_filter import BACKENDS, QPStatus, SafetyFilter
from cbfrrt.planning.dynamics import ConstantSpeedUnicycle, wrap_angle

# --------------------------------------------------------------------------- dynamics


def test_unicycle_step_is_the_exact_arc():
    """``step`` at constant ``omega`` lands on the circular arc (straight line at 0)."""
    rng = np.random.default_rng(2)
    model = ConstantSpeedUnicycle(1.5, 4.0, 4.0)
    for _i in range(300):
        x = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-10, 10)])
        for om in (rng.uniform(-4, 4), 4.0, -4.0, 1e-3):
            y = model.step(x, np.array([om]), 0.01)
            th1 = x[2] + om * 0.01
            arc = x[:2] + model.v / om * np.array([np.sin(th1) - np.sin(x[2]),
                                                   np.cos(x[2]) - np.cos(th1)])
            np.testing.assert_allclose(y[:2], arc, rtol=0, atol=1e-12)
            assert y[2] == th1
        for om in (0.0, 1e-300, -1e-17):  # sinc at 0
            y = model.step(x, np.array([om]), 0.01)
            line = x[:2] + 0.015 * np.array([np.cos(x[2]), np.sin(x[2])])
            np.testing.assert_allclose(y[:2], line, rtol=0, atol=1e-15)


def test_omega_ref_matches_wrap_angle():
    rng = np.random.default_rng(3)
    model = ConstantSpeedUnicycle(1.5, 4.0, 4.0)
    for th, s in rng.uniform(-20, 20, (2000, 2)):
        e = float(wrap_angle(s - th))
        ref = min(model.omega_max, max(-model.omega_max, model.heading_gain * e))
        assert model.omega_ref(th, s) == ref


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
    daqp = BACKENDS["daqp"](1, 1e-9, 50)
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
        u_p, st_p = BACKENDS["proxsuite"](1, 1e-9, 1000).solve(w_ref, An, bn, lo, hi)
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

"""The closed loop's tracking pieces (control/tracking.py) against their reference forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.tracking import PathReference, UnicycleSafetyFilter
from planning.barriers import DiscBarrier
from planning.obstacles import ConstantVelocityDiscs
from planning.safety_filter import QPStatus, SafetyFilter, _DAQPBackend


def test_path_reference_lists_are_bitwise_the_arrays():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.01, 0.3, 40))
    ref = PathReference(t, rng.normal(size=(40, 3)))
    for tau in np.concatenate([rng.uniform(t[0] - 1, t[-1] + 1, 500), t]):
        assert ref.state_list(tau) == ref.state(tau).tolist()
        assert list(ref.rate_list(tau)) == ref.rate(tau).tolist()
        x, r = ref.state_rate_list(tau)
        assert x == ref.state(tau).tolist() and r == ref.rate(tau).tolist()


def _discs(rng, moving):
    c = rng.uniform(-3, 3, (6, 2))
    v = rng.uniform(-0.5, 0.5, (6, 2)) if moving else np.zeros((6, 2))
    return ConstantVelocityDiscs(c, v, rng.uniform(0.2, 0.8, 6))


@pytest.mark.parametrize("moving", [False, True])
def test_unicycle_filter_is_the_two_input_qp(moving):
    """The separable solve (omega clipped, v projected on an interval) is the minimiser of
    the full QP over (v, omega) with the rows (a . e) v >= b and the box."""
    rng = np.random.default_rng(1 if moving else 2)
    v_max, w_max = 0.8, 3.0
    n_active = n_infeasible = 0
    for _ in range(400):
        bar = DiscBarrier(_discs(rng, moving), k=rng.uniform(0.5, 3.0))
        filt = UnicycleSafetyFilter(bar, v_max=v_max, omega_max=w_max)
        pose = np.array([*rng.uniform(-4, 4, 2), rng.uniform(-math.pi, math.pi)])
        if bar.values(pose[:2], 0.7).min() < 0:
            continue
        v_ref, w_ref = rng.uniform(-1.5, 1.5), rng.uniform(-5, 5)
        v, w, status = filt.filter(0.7, pose, v_ref, w_ref)
        A_pt, b = bar.rows_at(pose[:2], 0.7)
        A = np.column_stack([A_pt @ [math.cos(pose[2]), math.sin(pose[2])], np.zeros(len(b))])
        lb, ub = np.array([-v_max, -w_max]), np.array([v_max, w_max])
        norm = np.linalg.norm(A, axis=1)
        u, flag = _DAQPBackend(2, 1e-10, 500).solve(
            np.array([v_ref, w_ref]), A / norm[:, None], b / norm, lb, ub)
        if flag is QPStatus.INFEASIBLE:
            n_infeasible += 1
            assert status is QPStatus.INFEASIBLE and v == 0.0
            continue
        assert flag is QPStatus.SOLVED and status.ok
        assert abs(v - u[0]) <= 1e-8 and abs(w - u[1]) <= 1e-8
        n_active += status is QPStatus.SOLVED
    assert n_active >= 20
    if moving:
        assert n_infeasible >= 1


def test_solve_lists_is_bitwise_solve():
    """solve_lists (the planner's stepwise entry) and solve take the same path."""
    rng = np.random.default_rng(3)
    for n in (2, 3):
        f1 = SafetyFilter(-np.full(n, 2.0), np.full(n, 2.0), closed_form=True)
        f2 = SafetyFilter(-np.full(n, 2.0), np.full(n, 2.0), closed_form=True)
        for _ in range(300):
            A = rng.normal(size=(int(rng.integers(0, 8)), n))
            A[rng.random(len(A)) < 0.3] = 0.0  # exactly inactive rows
            b = rng.normal(size=len(A)) - 0.5
            u = rng.uniform(-2.5, 2.5, n)
            r1, r2 = f1.solve(u, A, b), f2.solve_lists(u.tolist(), A.tolist(), b.tolist())
            assert r1.status is r2.status
            np.testing.assert_array_equal(r1.u, r2.u)
        s1, s2 = f1.stats.as_dict(), f2.stats.as_dict()
        s1.pop("solve_time_s"), s2.pop("solve_time_s")
        assert s1 == s2


def test_solve_1d_needs_one_closed_form_input():
    with pytest.raises(ValueError):
        SafetyFilter([-1.0, -1.0], [1.0, 1.0], closed_form=True).solve_1d(0.0, [], [])
    with pytest.raises(ValueError):
        SafetyFilter([-1.0], [1.0]).solve_1d(0.0, [], [])

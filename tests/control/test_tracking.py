"""The closed loop's tracking pieces (control/mobile/tracking.py) against their reference forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbfrrt.control.mobile.tracking import PathReference, UnicycleSafetyFilter
from cbfrrt.planning.cbf.safety_filter import BACKENDS, QPStatus
from cbfrrt.planning.mobile.barriers import DiscBarrier
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs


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
        A_pt, b = bar.rows(pose[:2], 0.7)
        A = np.column_stack([A_pt @ [math.cos(pose[2]), math.sin(pose[2])], np.zeros(len(b))])
        lb, ub = np.array([-v_max, -w_max]), np.array([v_max, w_max])
        norm = np.linalg.norm(A, axis=1)
        u, flag = BACKENDS["daqp"](2, 1e-10, 500).solve(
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

"""The compiled dual active-set QP solver (control/mobile/mpc_qp.py) against DAQP and
ProxSuite, degenerate problems included."""

from __future__ import annotations

import numpy as np
import pytest

from cbfrrt.control.mobile.mpc import MPCStatus, _DAQPBackend, _ProxBackend
from cbfrrt.control.mobile.mpc_qp import (
    QP_INFEASIBLE,
    QP_NOT_CONVERGED,
    QP_SOLVED,
    dual_active_set,
)
from cbfrrt.planning.cbf.qp_kernel import polish_active_set

n = 6
INF = 1e20
BOX = 5.0 * np.ones(n)


def solve(H, g, C, lo, up, lb=-BOX, ub=BOX):
    x = np.empty(n)
    C = np.ascontiguousarray(C, float).reshape(-1, n)
    code = dual_active_set(np.linalg.inv(H), g, C, np.asarray(lo, float), np.asarray(up, float),
                           lb, ub, 200, x)
    return code, x


def polished(H, g, C, lo, up, x, lb=-BOX, ub=BOX):
    z = np.empty(n)
    assert polish_active_set(H, g, np.ascontiguousarray(C, float).reshape(-1, n),
                             np.asarray(lo, float), np.asarray(up, float), lb, ub, x, 1e-6, z)
    return z


def random_qp(rng, feasible: bool):
    M = rng.normal(size=(n, n))
    H = M @ M.T + 0.5 * np.eye(n)
    g = rng.normal(scale=5, size=n)
    m = int(rng.integers(0, 12))
    C = rng.normal(size=(m, n))
    C /= np.maximum(np.linalg.norm(C, axis=1, keepdims=True), 1e-300)
    lo = rng.normal(size=m) + (-0.5 if feasible else 1.5)
    up = np.full(m, INF)
    if m > 1:  # a two-sided row
        up[0] = lo[0] + 0.3
    return H, g, C, lo, up


@pytest.mark.parametrize("backend", [_DAQPBackend, _ProxBackend])
def test_random_qps_match_the_reference_solvers(backend):
    rng = np.random.default_rng(3)
    counts = {QP_SOLVED: 0, QP_INFEASIBLE: 0, QP_NOT_CONVERGED: 0}
    for k in range(600):
        H, g, C, lo, up = random_qp(rng, feasible=k % 2 == 0)
        code, x = solve(H, g, C, lo, up)
        counts[code] += 1
        xr, status = backend(H, -BOX, BOX, 1e-9, 1000).solve(g, C, lo, up)
        if code == QP_SOLVED:
            assert status is MPCStatus.SOLVED
            np.testing.assert_allclose(x, xr, atol=1e-6, rtol=0)
            np.testing.assert_array_equal(polished(H, g, C, lo, up, x),
                                          polished(H, g, C, lo, up, xr))
        elif code == QP_INFEASIBLE and backend is _DAQPBackend:
            assert status is MPCStatus.INFEASIBLE
        if backend is _DAQPBackend and status is MPCStatus.SOLVED:
            assert code == QP_SOLVED  # everything DAQP solves, this solves
    assert counts[QP_SOLVED] > 250 and counts[QP_INFEASIBLE] > 100
    assert counts[QP_NOT_CONVERGED] <= 0.05 * 600  # left to DAQP by the MPC


def test_no_rows_interior_and_box_answers():
    H = np.diag([1.0, 2, 3, 4, 5, 6])
    g = np.array([1.0, -2, 3, -4, 50, -60])
    code, x = solve(H, g, np.zeros((0, n)), [], [])
    assert code == QP_SOLVED
    np.testing.assert_allclose(x, np.clip(-g / np.diag(H), -5, 5), atol=1e-14)
    code, x = solve(H, 0.1 * g, np.zeros((0, n)), [], [])  # interior: no constraint added
    assert code == QP_SOLVED
    np.testing.assert_array_equal(x, -(np.linalg.inv(H) @ (0.1 * g)))


def test_degenerate_rows():
    """A row given twice, an equality row (lo = up), and more rows tight at the answer
    than variables (a vertex with redundant rows through it)."""
    H, g = np.eye(n), -10.0 * np.ones(n)
    a = np.ones(n) / np.sqrt(n)
    C = np.array([a, a, np.eye(n)[0]])
    code, x = solve(H, g, C, [-INF, -INF, -INF], [1.0, 1.0, 0.5])
    assert code == QP_SOLVED
    np.testing.assert_allclose(x, a, atol=1e-12)  # the projection onto a.x <= 1
    code, x = solve(H, g, [np.eye(n)[1]], [0.25], [0.25])
    assert code == QP_SOLVED and abs(x[1] - 0.25) < 1e-13
    # every unit row x_i <= 1 and the rows x_0 + x_1 <= 2, x_0 - x_1 <= 0 all tight at 1
    C = np.vstack([np.eye(n), [[1, 1, 0, 0, 0, 0], [1, -1, 0, 0, 0, 0]]])
    lo, up = np.full(n + 2, -INF), np.r_[np.ones(n), 2.0, 0.0]
    code, x = solve(H, g, C, lo, up)
    assert code == QP_SOLVED
    np.testing.assert_allclose(x, np.ones(n), atol=1e-12)
    xd, status = _DAQPBackend(H, -BOX, BOX, 1e-9, 100).solve(g, C, lo, up)
    assert status is MPCStatus.SOLVED
    np.testing.assert_allclose(x, xd, atol=1e-9)
    # more tight rows than variables: the polish declines (the MPC then keeps the answer)
    assert not polish_active_set(H, g, C, lo, up, -BOX, BOX, x, 1e-6, np.empty(n))


def test_infeasible_problems_are_reported():
    H, g = np.eye(n), np.zeros(n)
    a = np.eye(n)[2]
    assert solve(H, g, [a, -a], [1.0, 0.0], [INF, INF])[0] == QP_INFEASIBLE  # x2 >= 1, x2 <= 0
    assert solve(H, g, [a], [6.0], [INF])[0] == QP_INFEASIBLE  # outside the box
    assert solve(H, g, [a], [2.0], [1.0])[0] == QP_INFEASIBLE  # lo > up


def test_compiled_fallback_matches_the_python_fallback():
    """The compiled fallback (backend "compiled") against the numpy-side one (SafetyFilter
    on DiscBarrier and BoxBarrier rows, then least_violation): the same choice among
    filter, recover and brake, and the same input to 1e-7, on random robots near and
    inside discs."""
    from cbfrrt.control.mobile.mpc import CBFMPC

    rng = np.random.default_rng(5)
    kw = dict(dt=0.02, u_max=0.4, state_lo=(-2, -2), state_hi=(2, 2), gamma=0.1)
    ref, cmp_ = CBFMPC(backend="daqp", **kw), CBFMPC(backend="compiled", **kw)
    seen = set()
    for _ in range(300):
        M = int(rng.integers(0, 8))
        c0 = rng.uniform(-1, 1, (M, 2))
        vel = rng.uniform(-0.3, 0.3, (M, 2))
        centres = c0[:, None] + vel[:, None] * (0.02 * np.arange(4))[None, :, None]
        radii = rng.uniform(0.1, 0.8, M)
        p0, t0 = rng.uniform(-2.1, 2.1, 2), float(rng.uniform(0, 10))
        uref = rng.uniform(-0.6, 0.6, 2)
        ua, fa = ref._fallback(p0, t0, uref, centres, radii)
        ub, fb = cmp_._fallback(p0, t0, uref, centres, radii)
        assert fa == fb
        np.testing.assert_allclose(ub, ua, atol=1e-7)
        seen.add(fa)
    assert {"safety_filter", "recover"} <= seen
    assert cmp_.stats.fallback_recover == ref.stats.fallback_recover

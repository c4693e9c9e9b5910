"""The compiled MPC step (control/mobile/mpc_kernel.py) against the numpy reference in CBFMPC."""

from __future__ import annotations

import numpy as np
import pytest

from cbfrrt.control.mobile import mpc_kernel as K
from cbfrrt.control.mobile.mpc import CBFMPC, MPCOptions, MPCStatus
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, PathDiscs

N = 3
DT = 0.02


def random_instance(rng, mpc, t0):
    m = int(rng.integers(1, 10))
    discs = ConstantVelocityDiscs(rng.uniform(-2, 8, (m, 2)), rng.uniform(-0.2, 0.2, (m, 2)),
                                  rng.uniform(0.2, 0.7, m))
    # mostly just outside some disc (rows built), sometimes anywhere (inside points too)
    # or near the workspace bounds (state-bound rows)
    j = int(rng.integers(m))
    c = discs.state_batch(np.array([t0]))[0][0, j]
    u = rng.random()
    if u < 0.6:
        a = rng.uniform(0, 2 * np.pi)
        p0 = c + (discs.radii[j] + rng.uniform(0.005, 0.4)) * np.array([np.cos(a), np.sin(a)])
    elif u < 0.7:
        p0 = rng.uniform(-2.5, 8.5, 2)
    elif u < 0.8:  # inside, near the rim
        p0 = c + rng.uniform(0.8, 1.0) * discs.radii[j] * np.array([1.0, 0.0])
    else:
        p0 = np.array([rng.choice([-2.0, 8.0]) + rng.uniform(-0.03, 0.03), rng.uniform(-2, 8)])
        p0 = p0[::-1].copy() if rng.random() < 0.5 else p0
    Cc, radii = mpc.predicted_centres(discs, t0)
    U = rng.normal(0, 0.4, (N, 2))
    return discs, p0, Cc, radii, U


def test_far_flags_equal_far_mask_bit_for_bit():
    rng = np.random.default_rng(5)
    mpc = CBFMPC(dt=DT, u_max=0.5, gamma=0.1)
    n_far = n_near = 0
    for _ in range(500):
        t0 = float(rng.uniform(0, 20))
        _, p0, Cc, radii, _ = random_instance(rng, mpc, t0)
        ref = mpc.far_mask(p0, Cc, radii)
        got = np.empty(len(radii), dtype=bool)
        K.far_flags(float(p0[0]), float(p0[1]), Cc, radii, mpc.gamma, mpc.config.step, N, got)
        np.testing.assert_array_equal(got, ref)
        n_far += int(ref.sum())
        n_near += int((~ref).sum())
    assert n_far > 200 and n_near > 200


@pytest.mark.parametrize("drop_inactive", [True, False])
def test_kernel_rows_equal_the_numpy_rows(drop_inactive):
    """Rows, disc counts and the exact infeasibility verdict of mpc_prepare are those of
    CBFMPC.disc_rows (numpy) plus the state-bound reduction, up to round-off."""
    rng = np.random.default_rng(7)
    lo, hi = np.array([-2.0, -2.0]), np.array([8.0, 8.0])
    mpc = CBFMPC(dt=DT, u_max=0.5, gamma=0.1, state_lo=lo, state_hi=hi,
                 options=MPCOptions(drop_inactive=drop_inactive, shortcut=False))
    n = 2 * N
    counts = {"rows": 0, "impossible": 0, "bounds": 0, "inside": 0}
    for _ in range(600):
        t0 = float(rng.uniform(0, 20))
        _, p0, Cc, radii, U = random_instance(rng, mpc, t0)
        Ubar = np.clip(U, -mpc.u_max, mpc.u_max)
        Xbar = mpc.rollout(p0, Ubar)
        A_ref, b_ref, n_ref, imp_disc = mpc.disc_rows(p0, Cc, radii, Xbar)
        # state-bound reduction (module docstring of control.mpc)
        slo, shi = np.tile(lo - p0, N), np.tile(hi - p0, N)
        reach = mpc.config.reach
        keep = (-reach < slo) | (reach > shi)
        imp_bounds = not imp_disc and bool(np.any(reach < slo) or np.any(-reach > shi))
        imp_ref = imp_disc or imp_bounds
        pts = p0 + np.cumsum(np.tile([0.1, 0.0], (N + 1, 1)), axis=0)
        A = np.empty((len(radii) * N + n, n))
        lo_o, up_o = np.empty(len(A)), np.empty(len(A))
        g, Uu, Xb = np.empty(n), np.empty(n), np.empty((N + 1, 2))
        cfg = mpc.config
        assert (cfg.bounded, cfg.exclude_far, cfg.drop_inactive, cfg.shortcut) == (
            True, True, drop_inactive, False)
        code, m, n_used = K.mpc_prepare(
            cfg, K.MPCInputs(p0, pts, U.copy(), U.copy(), False), K.Discs(Cc, radii),
            K.MPCBuffers(A, lo_o, up_o, g, Uu, Xb))
        assert n_used == n_ref
        if imp_ref:
            # rows reported: none when a disc row is impossible, else every row built
            assert code == K.IMPOSSIBLE and m == (0 if imp_disc else len(b_ref) + keep.sum())
            counts["impossible"] += 1
            continue
        assert code == K.NEEDS_QP
        nb = int(keep.sum())
        assert m == len(b_ref) + nb
        np.testing.assert_allclose(A[: len(b_ref)], A_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(lo_o[: len(b_ref)], b_ref, rtol=1e-12, atol=1e-12)
        assert np.all(up_o[: len(b_ref)] == K.INF_ROW)
        np.testing.assert_array_equal(A[len(b_ref): m], mpc.config.S[keep])
        np.testing.assert_allclose(lo_o[len(b_ref): m], slo[keep], rtol=0, atol=1e-15)
        np.testing.assert_allclose(up_o[len(b_ref): m], shi[keep], rtol=0, atol=1e-15)
        # the cost term
        g_ref = mpc.config.Gx @ (np.tile(p0, N) - pts[1:].reshape(-1)) - mpc.config.Gu @ U.reshape(-1)
        np.testing.assert_allclose(g, g_ref, rtol=1e-13, atol=1e-13)
        counts["rows"] += len(b_ref) > 0
        counts["bounds"] += nb > 0
        counts["inside"] += bool(np.any(np.linalg.norm(Xbar[None, 1:] - Cc[:, 1:], axis=2)
                                        < radii[:, None]))
    assert counts["rows"] > 150 and counts["impossible"] > 0 and counts["bounds"] > 20, counts
    assert counts["inside"] > 10, counts


def _reference_qp(mpc, p0, pts, us, Cc, radii, Ubar):
    """The MPC QP from the numpy reference (disc_rows, the state-bound reduction of the
    module docstring, the cost of the condensed formulation), solved by DAQP directly."""
    N_, lo, hi = mpc.N, mpc.state_lo, mpc.state_hi
    Xbar = mpc.rollout(p0, np.clip(Ubar, -mpc.u_max, mpc.u_max))
    A, b, _, impossible = mpc.disc_rows(p0, Cc, radii, Xbar)
    slo, shi, reach = np.tile(lo - p0, N_), np.tile(hi - p0, N_), mpc.config.reach
    if impossible or np.any(reach < slo) or np.any(-reach > shi):
        return None, MPCStatus.INFEASIBLE
    keep = (-reach < slo) | (reach > shi)
    C = np.concatenate([A, mpc.config.S[keep]])
    lo_r = np.concatenate([b, slo[keep]])
    up_r = np.concatenate([np.full(len(b), K.INF_ROW), shi[keep]])
    g = mpc.config.Gx @ (np.tile(p0, N_) - pts[1:].reshape(-1)) - mpc.config.Gu @ us.reshape(-1)
    daqp = CBFMPC(dt=mpc.dt, horizon=N_, u_max=mpc.u_max, state_lo=lo, state_hi=hi,
                  gamma=mpc.gamma, backend="daqp").backend
    return daqp.solve(g, C, lo_r, up_r)


def test_solve_equals_the_qp_of_the_numpy_rows_on_random_instances():
    """CBFMPC.solve (compiled rows, shortcut, ProxSuite) against the QP built from the
    numpy rows and solved by DAQP; warm-started steps (linearised about the shifted
    previous solution) included."""
    rng = np.random.default_rng(11)
    lo, hi = np.array([-2.0, -2.0]), np.array([8.0, 8.0])
    kw = dict(dt=DT, u_max=0.5, gamma=0.1, state_lo=lo, state_hi=hi)
    n_qp = n_short = n_warm = n_inf = 0
    for _ in range(300):
        t0 = float(rng.uniform(0, 20))
        fast = CBFMPC(**kw)
        discs, p0, Cc, radii, _ = random_instance(rng, fast, t0)
        pts = p0 + np.cumsum(np.tile(rng.normal(0, 0.01, 2), (N + 1, 1)), axis=0)
        us = np.diff(pts, axis=0) / DT
        Ubar = us
        if rng.random() < 0.5:  # a previous solution one step before: warm linearisation
            prev = np.clip(rng.normal(0, 0.3, (N, 2)), -0.5, 0.5)
            fast.set_previous_solution(prev, t0 - DT)
            Ubar = np.concatenate([prev[1:], prev[-1:]])
        r1 = fast.solve(p0, t0, pts, us, discs)
        U2, status2 = _reference_qp(fast, p0, pts, us, Cc, radii, Ubar)
        assert r1.status == status2
        n_warm += r1.linearised_about == "previous"
        if r1.status is MPCStatus.SOLVED:
            np.testing.assert_allclose(r1.U.reshape(-1), U2, atol=2e-6, rtol=0)
            n_qp += r1.solver != "unconstrained"
            n_short += r1.solver == "unconstrained"
        else:
            n_inf += 1
        np.testing.assert_allclose(r1.X_pred, fast.rollout(p0, r1.U), rtol=0, atol=0)
    assert n_qp > 30 and n_short > 30 and n_warm > 100 and n_inf > 5, (n_qp, n_short, n_warm,
                                                                        n_inf)


def test_sample_reference_is_path_reference_state():
    from cbfrrt.control.mobile.tracking import PathReference

    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.05, 0.5, 12))
    ref = PathReference(t, rng.uniform(-2, 8, (12, 3)))
    pts, uref = np.empty((N + 1, 2)), np.empty((N, 2))
    for tau in np.r_[t[0] - 1.0, rng.uniform(t[0], t[-1], 200), t[-1], t[-1] + 1.0, t]:
        K.sample_reference(*ref.planar_arrays(), float(tau), DT, pts, uref)
        want = np.array([ref.state(float(tau) + k * DT)[:2] for k in range(N + 1)])
        np.testing.assert_array_equal(pts, want)
        np.testing.assert_array_equal(uref, (want[1:] - want[:-1]) / DT)


def test_constant_velocity_predictions_are_the_documented_discs():
    rng = np.random.default_rng(4)
    R, Mc, l, t = 4, 5, 0.05, 3.7
    poses = np.c_[rng.uniform(-2, 8, (R, 2)), rng.uniform(-np.pi, np.pi, R)]
    vel = rng.normal(0, 0.5, (R, 2))
    kdt = DT * np.arange(N + 1)
    c0, cv = rng.uniform(-2, 8, (Mc, 2)), rng.normal(0, 0.1, (Mc, 2))
    others = np.array([[j for j in range(R) if j != i] for i in range(R)], dtype=np.int64)
    C = np.empty((R, Mc + R - 1, N + 1, 2))
    fc0, fv = np.empty((R, Mc + R - 1, 2)), np.empty((R, Mc + R - 1, 2))
    lp, lpv = np.empty((R, 2)), np.empty((R, 2))
    K.constant_velocity_predictions(poses, vel, l, t, kdt, c0, cv, others,
                                    K.Predictions(C, fc0, fv, lp, lpv))
    e = np.c_[np.cos(poses[:, 2]), np.sin(poses[:, 2])]
    n = np.c_[-e[:, 1], e[:, 0]]
    np.testing.assert_allclose(lp, poses[:, :2] + l * e, rtol=0, atol=1e-15)
    np.testing.assert_allclose(lpv, vel[:, :1] * e + l * vel[:, 1:] * n, rtol=0, atol=1e-15)
    for i in range(R):
        o = others[i]
        np.testing.assert_allclose(C[i, :Mc], c0[:, None] + cv[:, None] * (t + kdt)[None, :, None],
                                   rtol=0, atol=1e-14)
        np.testing.assert_allclose(C[i, Mc:], lp[o][:, None] + lpv[o][:, None] * kdt[None, :, None],
                                   rtol=0, atol=1e-14)
        cvel = vel[o, :1] * e[o]
        np.testing.assert_allclose(fv[i], np.r_[cv, cvel], rtol=0, atol=0)
        # the chassis discs are at the robots' positions at time t
        np.testing.assert_allclose(fc0[i, Mc:] + cvel * t, poses[o, :2], rtol=0, atol=1e-14)
        np.testing.assert_array_equal(fc0[i, :Mc], c0)


def test_path_discs_go_through_the_same_kernel():
    mpc = CBFMPC(dt=DT, u_max=0.5)
    path = PathDiscs([(np.array([0.0, 1.0]), np.array([[0.6, 0.0], [0.6, 1.0]]))], [0.3])
    Cc, radii = mpc.predicted_centres(path, 0.0)
    np.testing.assert_allclose(Cc[0, :, 1], DT * np.arange(N + 1))
    pts = np.column_stack([0.5 * DT * np.arange(N + 1), np.zeros(N + 1)])
    res = mpc.solve([0.0, 0.0], 0.0, pts, np.tile([0.5, 0.0], (N, 1)), path)
    assert res.n_discs == 1 and res.n_discs_used == 1 and res.status is MPCStatus.SOLVED
    with pytest.raises(ValueError, match="centres"):
        mpc.solve_centres([0.0, 0.0], 0.0, pts, np.zeros((N, 2)), np.zeros((2, N, 2)), [0.3, 0.3])

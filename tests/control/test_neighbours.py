"""The closed loop's broad phase (cbfrrt.control.mobile.neighbours and
mpc_kernel.neighbour_predictions): the grid finds exactly the pairs within the radius,
the reach radii cover every pair whose MPC or filter row can matter, and the neighbour
rows are the all-pairs rows wherever the pair can matter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbfrrt.control.mobile import mpc_kernel as K
from cbfrrt.control.mobile import neighbours as nb
from cbfrrt.control.mobile.filter_kernel import MovingDiscs, filter_work, lookahead_filter
from cbfrrt.control.mobile.mpc import CBFMPC
from cbfrrt.planning.compiled_steer import KERNEL_TOLS
from cbfrrt.planning.kernel_data import QPTables


def _within(xy, rho):
    R = len(xy)
    out, cnt = np.full((R, max(R - 1, 1)), -1, np.int64), np.zeros(R, np.int64)
    nb.neighbours_within(np.asarray(xy, float), rho, out, cnt)
    return [out[i, : cnt[i]] for i in range(R)]


@pytest.mark.parametrize("case", ["random", "clustered", "same-point", "one", "line", "inf"])
def test_grid_neighbours_equal_all_pairs(case):
    rng = np.random.default_rng(3)
    xy, rho = rng.uniform(-5, 15, (200, 2)), 1.3
    if case == "clustered":
        xy = np.concatenate([rng.normal(0, 0.2, (100, 2)), rng.uniform(-50, 50, (30, 2))])
    elif case == "same-point":
        xy = np.ones((20, 2))
    elif case == "one":
        xy = np.zeros((1, 2))
    elif case == "line":
        xy = np.stack([np.linspace(0, 30, 90), np.zeros(90)], axis=1)
    elif case == "inf":
        rho = math.inf
    got, ref = _within(xy, rho), nb.neighbours_reference(xy, rho)
    assert len(got) == len(ref)
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_array_equal(g, r)


def test_rings_visit_every_point_once_with_valid_bounds():
    rng = np.random.default_rng(4)
    xy = np.concatenate([rng.uniform(0, 20, (150, 2)), [[100.0, 100.0]]])
    for i in (0, 7, 150):
        ring, bound = np.empty(len(xy), np.int64), np.empty(len(xy))
        n = nb.nearest_first(xy, 0.7, i, ring, bound)
        assert n == len(xy) - 1 and sorted(ring[:n]) == [j for j in range(len(xy)) if j != i]
        d = np.hypot(*(xy[ring[:n]] - xy[i]).T)
        assert np.all(np.diff(bound[:n]) >= 0)
        # every point visited at or after q is at least bound[q] away
        assert np.all(np.minimum.accumulate(d[::-1])[::-1] >= bound[:n])


def test_beyond_the_mpc_reach_every_disc_is_far():
    """Discs moving at up to v_max, beyond mpc_reach of p0, pass CBFMPC.far_mask."""
    rng = np.random.default_rng(5)
    mpc = CBFMPC(dt=0.02, horizon=3, u_max=0.3, gamma=0.1)
    s, N = mpc.config.step, mpc.N
    for _ in range(200):
        v_max, r = rng.uniform(0, 2), rng.uniform(0.05, 1.0)
        rho = nb.mpc_reach(0.1, s, N, 0.02, r, v_max)
        ang, va = rng.uniform(0, 2 * np.pi, 2)
        c0 = rho * (1 + 1e-9) * np.array([np.cos(ang), np.sin(ang)])
        v = v_max * rng.uniform(0, 1) * np.array([np.cos(va), np.sin(va)])
        C = c0 + v * 0.02 * np.arange(N + 1)[:, None]
        assert mpc.far_mask(np.zeros(2), C[None], np.array([r]))[0]


def test_beyond_the_filter_reach_every_row_holds_on_the_box():
    rng = np.random.default_rng(6)
    l = 0.05
    for _ in range(500):
        k, R, W, vm = rng.uniform(0.2, 3), rng.uniform(0.1, 1), rng.uniform(0, 2), rng.uniform(0, 2)
        rho = nb.filter_reach(k, R, W, vm, l)
        d = (rho - 2 * l) * rng.uniform(1, 3) * np.array([1.0, 0.0])
        cv = vm * rng.uniform(0, 1) * np.array([np.cos(rng.uniform(0, 7)), np.sin(rng.uniform(0, 7))])
        a = 2 * d
        b = 2 * d @ cv - k * (d @ d - R * R)
        assert b <= -np.linalg.norm(a) * (W + nb.ROW_MARGIN) + 1e-12


def _scene(rng, R, spread):
    poses = np.column_stack([rng.uniform(0, spread, (R, 2)), rng.uniform(-np.pi, np.pi, R)])
    vel = np.column_stack([rng.uniform(-0.3, 0.3, R), rng.uniform(-3, 3, R)])
    return poses, vel


@pytest.mark.parametrize("R", [2, 5, 30])
def test_neighbour_rows_equal_all_pair_rows(R):
    """Per robot, the MPC rows (mpc_prepare) and the look-ahead filter's decision from the
    neighbours equal those from all pairs, at random states dense and sparse."""
    rng = np.random.default_rng(R)
    l, N, dt, t = 0.05, 3, 0.02, 1.3
    mpc = CBFMPC(dt=dt, horizon=N, u_max=0.25, state_lo=np.array([-2.0, -2.0]),
                 state_hi=np.array([30.0, 30.0]), gamma=0.1)
    cfg = mpc.config
    cc0, cv = np.array([[2.0, 2.0], [5.0, 1.0]]), np.array([[0.1, 0.0], [0.0, -0.1]])
    M = 2 + R - 1
    mpc_r = np.full((R, R), 0.35) + 0.01 * rng.random((R, R))
    filt_rr = np.full((R, R), 0.27)
    reach = K.Reach(0.1, cfg.step, dt, N, float(mpc_r.max()), True, 1.0, 0.27,
                    math.hypot(0.3, l * 3.0))
    kdt = dt * np.arange(N + 1)
    others = np.array([[j for j in range(R) if j != i] for i in range(R)], np.int64).reshape(R, R - 1)
    circ_r = np.array([0.6, 0.5])
    culled = 0
    for spread in (1.5, 6.0, 25.0):
        poses, vel = _scene(rng, R, spread)
        bufs = lambda: K.Predictions(np.empty((R, M, N + 1, 2)), np.empty((R, M, 2)),  # noqa: E731
                                     np.empty((R, M, 2)), np.empty((R, 2)), np.empty((R, 2)))
        full, near = bufs(), bufs()
        K.constant_velocity_predictions(poses, vel, l, t, kdt, cc0, cv, others, full)
        radii = np.column_stack([np.tile(circ_r, (R, 1)), mpc_r[~np.eye(R, dtype=bool)].reshape(R, R - 1)])
        r2 = np.column_stack([np.tile(circ_r ** 2, (R, 1)),
                              (filt_rr ** 2)[~np.eye(R, dtype=bool)].reshape(R, R - 1)])
        ns = K.Neighbours(np.zeros((R, max(R - 1, 1)), np.int64), np.zeros(R, np.int64),
                          np.zeros(R, np.int64), radii.copy(), r2.copy())
        K.neighbour_predictions(poses, vel, l, t, kdt, cc0, cv, reach, (mpc_r, filt_rr ** 2), near, ns)
        for i in range(R):
            n = ns.n_discs[i]
            got = _rows(cfg, near.lp[i], near.centres[i, :n], ns.radii[i, :n])
            ref = _rows(cfg, full.lp[i], full.centres[i], radii[i])
            assert got[0] == ref[0] and got[1] == ref[1]  # code, rows
            for a, b in zip(got[2:], ref[2:], strict=True):
                np.testing.assert_array_equal(a, b)
            fg = _filter(poses[i], l, t, near.fc0[i, :n], near.fv[i, :n], ns.r2[i, :n])
            fr = _filter(poses[i], l, t, full.fc0[i], full.fv[i], r2[i])
            if 2 * M <= KERNEL_TOLS[3]:  # the all-pairs set is small enough to enumerate
                assert fg[0] == fr[0]
                np.testing.assert_array_equal(fg[1], fr[1])
            assert not set(ns.nbr[i, : ns.counts[i]]) - set(others[i])
            culled += ns.counts[i] < R - 1
    assert culled  # the sparse layouts leave some pairs out


def _rows(cfg, p0, centres, radii):
    N, n = cfg.horizon, 2 * cfg.horizon
    rows = len(radii) * N + n
    out = K.MPCBuffers(np.zeros((rows, n)), np.zeros(rows), np.zeros(rows), np.zeros(n),
                       np.zeros(n), np.zeros((N + 1, 2)))
    pts = p0 + np.outer(np.arange(N + 1), [0.004, 0.003])
    inp = K.MPCInputs(p0.copy(), pts, np.tile([0.2, 0.15], (N, 1)), np.zeros((N, 2)), False)
    code, m, n_used = K.mpc_prepare(cfg, inp, K.Discs(np.ascontiguousarray(centres),
                                                      np.ascontiguousarray(radii)), out)
    return code, m, n_used, out.A[:m], out.lo[:m], out.up[:m], out.g, out.U


def _filter(pose, l, t, c0, v, r2):
    M = len(r2)
    qp = QPTables(np.array([-0.3, -l * 3.0]), np.array([0.3, l * 3.0]), True, KERNEL_TOLS)
    work = filter_work(M)
    work.out[:] = 0.0  # not written on a skip
    codes = lookahead_filter((pose[0], pose[1], math.cos(pose[2]), math.sin(pose[2])), l, t,
                             0.02, MovingDiscs(np.ascontiguousarray(c0), np.ascontiguousarray(v),
                                               np.ascontiguousarray(r2), 1.0),
                             np.array([0.25, 0.1]), qp, work)
    return codes, work.out.copy()

"""The look-ahead filter on the rows that may matter (``lookahead_filter_near``) decides
every step as the filter on every row does, bit for bit, and the rows it leaves out hold
on its ball (``docs/derivations.md``, "Neighbour reach")."""

from __future__ import annotations

import math

import numpy as np

from cbfrrt.control.mobile.filter_kernel import (
    MovingDiscs,
    filter_work,
    lookahead_filter,
    lookahead_filter_near,
    lookahead_rows,
    near_discs,
    near_work,
)
from cbfrrt.control.mobile.neighbours import ROW_MARGIN
from cbfrrt.planning.cbf.qp_kernel import QP_CLOSED, QP_FALLBACK
from cbfrrt.planning.compiled_steer import KERNEL_TOLS
from cbfrrt.planning.kernel_data import QPTables

L, DT = 0.05, 0.02


def _qp(v_max=2.1, w_max=6.0):
    return QPTables(np.array([-v_max, -L * w_max]), np.array([v_max, L * w_max]), True,
                    KERNEL_TOLS)


def _case(rng, M, spread):
    """A random state: ``M`` discs (clustered, duplicated, some at the point), pose, input."""
    c0 = rng.uniform(-spread, spread, (M, 2))
    v = rng.uniform(-0.3, 0.3, (M, 2)) * (rng.random((M, 1)) < 0.7)
    r2 = rng.uniform(0.2, 0.6, M) ** 2
    if M > 3 and rng.random() < 0.3:
        c0[1], v[1], r2[1] = c0[0], v[0], r2[0]  # a duplicated disc
    yaw = rng.uniform(-math.pi, math.pi)
    pose = (rng.uniform(-1, 1), rng.uniform(-1, 1), math.cos(yaw), math.sin(yaw))
    if rng.random() < 0.2:  # a disc centred on the look-ahead point
        c0[-1] = (pose[0] + L * pose[2], pose[1] + L * pose[3])
        v[-1] = 0.0
    w_ref = rng.uniform(-0.3, 0.3, 2) * (rng.random() < 0.9)  # some exactly zero
    t = rng.uniform(0.0, 2.0)
    return MovingDiscs(c0, v, r2, float(rng.choice([0.5, 1.0, 3.0]))), pose, w_ref, t


def test_near_filter_decides_as_every_row_bit_for_bit():
    rng = np.random.default_rng(7)
    used_near = 0
    for trial in range(1500):
        M = int(rng.integers(1, 25))  # 2M <= 48: the full filter never gives up for size
        discs, pose, w_ref, t = _case(rng, M, float(rng.choice([1.0, 3.0, 8.0])))
        qp = _qp()
        wf, wn = filter_work(M), filter_work(M)
        full = lookahead_filter(pose, L, t, DT, discs, w_ref, qp, wf)
        c1, c2, m = lookahead_filter_near(pose, L, t, DT, discs, w_ref, qp, wn, near_work(M))
        assert (c1, c2) == full, trial
        if QP_CLOSED in full:
            assert wn.out.tobytes() == wf.out.tobytes(), trial
        used_near += m < M
    assert used_near > 300  # the subset is what decides most of these draws


def test_left_out_rows_hold_on_the_ball():
    rng = np.random.default_rng(3)
    for _ in range(500):
        M = int(rng.integers(1, 40))
        discs, pose, w_ref, t = _case(rng, M, 6.0)
        w_s = 2.0 * math.hypot(*w_ref) + 0.05
        near = near_work(M)
        n = near_discs(pose, L, t, discs, w_s, near)
        kept = {tuple(near.c0[q]) + tuple(near.v[q]) + (near.r2[q],) for q in range(n)}
        A, b, h = np.empty((M, 2)), np.empty(M), np.empty(M)
        lookahead_rows(pose, L, t, discs, A, b, h)
        ang = rng.uniform(0, 2 * math.pi, 64)
        rad = w_s * np.sqrt(rng.random(64))
        W = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
        for j in range(M):
            if tuple(discs.c0[j]) + tuple(discs.v[j]) + (discs.r2[j],) in kept:
                continue
            na = np.linalg.norm(A[j])
            assert np.all(W @ A[j] - b[j] >= na * ROW_MARGIN * (1 - 1e-9))


def test_degenerate_inputs_fall_back_to_every_row():
    M = 4
    discs = MovingDiscs(np.zeros((M, 2)), np.full((M, 2), np.nan), np.full(M, 0.25), 1.0)
    pose = (3.0, 0.0, 1.0, 0.0)
    for w_ref in (np.array([np.nan, 0.0]), np.zeros(2), np.array([0.2, 0.0])):
        wf, wn = filter_work(M), filter_work(M)
        full = lookahead_filter(pose, L, 0.0, DT, discs, w_ref, _qp(), wf)
        c1, c2, m = lookahead_filter_near(pose, L, 0.0, DT, discs, w_ref, _qp(), wn,
                                          near_work(M))
        assert (c1, c2) == full and m == M  # NaN rows are kept: nothing is left out
        assert full[0] == QP_FALLBACK


def test_dense_crowd_keeps_few_rows():
    """60 discs 1 m apart about a robot moving at 0.26 m/s: the rows of the ball are those
    of the few nearest discs, where the box of the wheels would keep nearly all."""
    g = np.arange(-4, 4, 1.0) + 0.5
    c0 = np.array([(x, y) for x in g for y in g if (x, y) != (0.5, 0.5)])[:60]
    M = len(c0)
    discs = MovingDiscs(c0, np.zeros((M, 2)), np.full(M, 0.4 ** 2), 1.0)
    n = near_discs((0.0, 0.0, 1.0, 0.0), L, 0.0, discs, 2 * 0.26 + 0.05, near_work(M))
    assert n <= 12

"""The mobile loop's per-period bookkeeping kernels (cbfrrt.control.mobile.bookkeeping)
equal their numpy references, flag every robot whose exact test passes (screens never
miss), and keep the stall window of the per-robot deques they replaced."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from cbfrrt.control.mobile import bookkeeping as bk


@pytest.mark.parametrize("R", [1, 7])
def test_near_goals_equals_reference_and_never_misses(R):
    rng = np.random.default_rng(R)
    goal_xy, radius = rng.uniform(-1, 1, (R, 2)), rng.uniform(0.0, 0.5, R)
    r2 = bk.screen2(radius)
    for _ in range(200):
        poses = np.column_stack([goal_xy + rng.normal(0, 0.4, (R, 2)), np.zeros(R)])
        if R > 1:  # exactly on the rim, and a degenerate zero radius at its centre
            poses[0, :2] = goal_xy[0] + [radius[0], 0.0]
        out = np.zeros(R, np.bool_)
        n = bk.near_goals(poses, goal_xy, r2, out)
        np.testing.assert_array_equal(out, bk.near_goals_reference(poses, goal_xy, r2))
        assert n == out.sum()
        exact = [math.hypot(poses[i, 0] - goal_xy[i, 0], poses[i, 1] - goal_xy[i, 1]) <= radius[i]
                 for i in range(R)]
        assert all(out[i] for i in range(R) if exact[i])
    assert not bk.near_goals(poses, goal_xy, np.full(R, -1.0), out)  # screened out


@pytest.mark.parametrize("window", [1, 5])
def test_book_positions_equals_reference_and_the_deques(window):
    """Random walks, some robots standing still, windows restarted at random (a replan):
    the kernel, the reference and a deque per robot (the old bookkeeping, exact test)
    agree: every exactly stalled robot is flagged, and the oldest position is the deque's."""
    R, dist = 6, 0.05
    rng = np.random.default_rng(window)
    ring, ref = bk.stall_ring(window, R), bk.stall_ring(window, R)
    past = [collections.deque() for _ in range(R)]
    xy = rng.uniform(-1, 1, (R, 2))
    d2 = bk.screen2(dist)
    for s in range(60):
        xy[2:] += rng.normal(0, 0.03, (R - 2, 2))  # robots 0 and 1 stand still
        poses = np.column_stack([xy, np.zeros(R)])
        out = np.zeros(R, np.bool_)
        n = bk.book_positions(poses, ring, d2, out)
        np.testing.assert_array_equal(out, bk.book_positions_reference(poses, ref, d2))
        np.testing.assert_array_equal(ring.pos, ref.pos)
        assert n == out.sum()
        for i in range(R):
            past[i].append(tuple(xy[i]))
            if len(past[i]) > window:
                past[i].popleft()
            full = len(past[i]) >= window
            assert (ring.filled[i] >= window) == full
            if full:
                x0, y0 = past[i][0]
                assert tuple(ring.pos[(ring.row[0] + 1) % window, i]) == (x0, y0)
                if math.hypot(xy[i, 0] - x0, xy[i, 1] - y0) < dist:
                    assert out[i]
        assert out[0] == (s + 1 >= window)  # robot 0 stands still, its window never restarts
        if s % 13 == 12:  # a replan restarts robot 1's window
            ring.filled[1] = ref.filled[1] = 0
            past[1].clear()

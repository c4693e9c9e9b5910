"""Compiled (numba) per-period bookkeeping of the mobile closed loop, every robot in one
call: which robots may have reached their goal (:func:`near_goals`) and the positions
bounded waiting remembers with which robots may be stalled (:func:`book_positions`).

Both are *screens*: they flag every robot whose exact test (``math.hypot`` against the
goal radius or the stall distance, in :class:`cbfrrt.control.mobile.controllers.MobileControl`
and :class:`cbfrrt.control.mobile.replan.Replanner`) could pass, compared in squared
distances with a relative margin of :data:`SCREEN`, so the exact tests, and hence the
decisions, are those of a loop over every robot, while the usual period (no robot near
its goal or stalled) costs one call.  Numpy references: :func:`near_goals_reference`,
:func:`book_positions_reference` (``tests/control/test_bookkeeping.py``).  Pure computation.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

SCREEN = 1e-9  # relative margin of the screens over the exact tests' thresholds


def screen2(threshold) -> np.ndarray | float:
    """The squared screen radius of an exact test ``distance <= threshold``."""
    return (np.asarray(threshold, float) * (1.0 + SCREEN) + 1e-12) ** 2


class StallRing(NamedTuple):
    """Every robot's positions over the last ``window`` periods."""

    pos: np.ndarray  # (window, R, 2): period s's positions at row s % window
    filled: np.ndarray  # (R,) int64: the latest rows that are the robot's own (<= window)
    row: np.ndarray  # (1,) int64: the row written last


def stall_ring(window: int, R: int) -> StallRing:
    return StallRing(np.zeros((window, R, 2)), np.zeros(R, np.int64), np.full(1, -1, np.int64))


@njit(cache=True)
def near_goals(poses, goal_xy, goal_r2, out):
    """``out[i]``: robot ``i`` at ``poses[i, :2]`` is within ``sqrt(goal_r2[i])`` of
    ``goal_xy[i]``; returns how many are."""
    n = 0
    for i in range(poses.shape[0]):
        dx, dy = poses[i, 0] - goal_xy[i, 0], poses[i, 1] - goal_xy[i, 1]
        out[i] = dx * dx + dy * dy <= goal_r2[i]
        n += out[i]
    return n


@njit(cache=True)
def book_positions(poses, ring, dist2, out):
    """Book every robot's position of this period in ``ring``; ``out[i]``: its window is
    full and it is within ``sqrt(dist2)`` of where it was at the window's start (the
    oldest row); returns how many are."""
    W = ring.pos.shape[0]
    row = (ring.row[0] + 1) % W
    ring.row[0] = row
    first = (row + 1) % W
    n = 0
    for i in range(poses.shape[0]):
        ring.pos[row, i, 0], ring.pos[row, i, 1] = poses[i, 0], poses[i, 1]
        if ring.filled[i] < W:
            ring.filled[i] += 1
        dx, dy = poses[i, 0] - ring.pos[first, i, 0], poses[i, 1] - ring.pos[first, i, 1]
        out[i] = ring.filled[i] >= W and dx * dx + dy * dy < dist2
        n += out[i]
    return n


def near_goals_reference(poses, goal_xy, goal_r2) -> np.ndarray:
    """:func:`near_goals` in numpy: the flags ``(R,)``."""
    d = np.asarray(poses, float)[:, :2] - goal_xy
    return (d ** 2).sum(axis=1) <= goal_r2


def book_positions_reference(poses, ring: StallRing, dist2) -> np.ndarray:
    """:func:`book_positions` in numpy: books into ``ring``, returns the flags ``(R,)``."""
    W = len(ring.pos)
    ring.row[0] = (ring.row[0] + 1) % W
    ring.pos[ring.row[0]] = np.asarray(poses, float)[:, :2]
    np.minimum(ring.filled + 1, W, out=ring.filled)
    d = ring.pos[ring.row[0]] - ring.pos[(ring.row[0] + 1) % W]
    return (ring.filled >= W) & ((d ** 2).sum(axis=1) < dist2)


def warm_up() -> None:
    """Compile (or load from the cache) now, outside any timed loop."""
    poses, flags = np.zeros((2, 3)), np.zeros(2, np.bool_)
    near_goals(poses, np.zeros((2, 2)), np.ones(2), flags)
    book_positions(poses, stall_ring(3, 2), 1.0, flags)

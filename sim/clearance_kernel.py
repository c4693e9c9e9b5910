"""Compiled (numba) screen of the clearance queries of :class:`sim.scene.MobileScene`.

A pair's signed distance is at least ``|c_1 - c_2|_xy - rbound_1 - rbound_2`` (each geom
lies in its bounding sphere about its centre).  :func:`pair_lower_bounds` computes these
bounds for every chassis-obstacle and chassis-chassis pair and sorts each robot's
obstacles by them, so that ``MobileScene.min_clearances`` calls ``mj_geomDistance`` only
on the pairs that can still be the closest.  Only the screening is compiled: every
distance reported is MuJoCo's.  Pure computation, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def pair_lower_bounds(xpos, chassis, rb_r, obst, rb_o, rr_i, rr_k, lb_o, order_o, lb_rr,
                      order_rr):
    """Bounds ``lb_o (R, M)`` with ``order_o`` each row's indices by increasing bound, and
    ``lb_rr (P,)`` for the robot pairs ``(rr_i[p], rr_k[p])`` with ``order_rr``."""
    R, M = chassis.shape[0], obst.shape[0]
    for i in range(R):
        px, py = xpos[chassis[i], 0], xpos[chassis[i], 1]
        for j in range(M):
            ox, oy = xpos[obst[j], 0], xpos[obst[j], 1]
            lb_o[i, j] = math.hypot(px - ox, py - oy) - rb_r[i] - rb_o[j]
        order_o[i, :] = np.argsort(lb_o[i])
    for p in range(rr_i.shape[0]):
        a, b = chassis[rr_i[p]], chassis[rr_k[p]]
        lb_rr[p] = (math.hypot(xpos[a, 0] - xpos[b, 0], xpos[a, 1] - xpos[b, 1])
                    - rb_r[rr_i[p]] - rb_r[rr_k[p]])
    order_rr[:] = np.argsort(lb_rr)


def warm_up() -> None:
    """Compile (or load from the cache) now, outside any timed loop."""
    x = np.zeros((3, 3))
    x[1, 0], x[2, 0] = 1.0, 2.0
    one, two = np.array([0]), np.array([1, 2])
    pair_lower_bounds(x, two, np.ones(2), one, np.ones(1), one, np.array([1]),
                      np.empty((2, 1)), np.empty((2, 1), np.int64), np.empty(1),
                      np.empty(1, np.int64))

"""Broad phase of the many-robot closed loop (numba): which robots are near which.

:func:`neighbours_within` bins points into a uniform grid (counting sort, cells at least
the query radius, at most ``~2 sqrt(R)`` per axis) and lists, per point, every other
point within the radius, in increasing index: the same order as the all-pairs lists,
so rows built from them come in the same order.  :func:`nearest_first` visits the
other points ring by ring of cells, so that an exact nearest-figure search can stop when
the ring's distance bound exceeds the best figure found (``sim.mobile.clearance_kernel``).
Cost ~``R (1 + neighbours)`` for roughly even densities, instead of ``R^2``.

The reach radii say which pairs can matter (``docs/derivations.md``, "Neighbour reach"):

* :func:`mpc_reach`: beyond it, a disc passes the CBF-MPC's exact far-disc test
  (:meth:`cbfrrt.control.mobile.mpc.CBFMPC.far_mask`) at every step of the horizon, so
  its rows would be excluded anyway;
* :func:`filter_reach`: beyond it, a disc's execution-filter row holds for every input of
  the box with a margin, so it cannot be active.

:func:`neighbours_reference` is the numpy reference (every pair).  Pure computation.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SLACK_M = 1e-6  # [m] added to every reach: covers the rounding of the distances compared
ROW_MARGIN = 1e-3  # [m/s] a culled filter row holds by at least this over the input box


@njit(cache=True)
def mpc_reach(gamma, s, N, dt, r_max, v_max):
    """Distance between look-ahead points beyond which the far-disc test holds at every
    step ``k < N`` (``s`` the longest step, ``r_max`` the largest disc radius, ``v_max``
    the fastest disc [m/s]): ``D*(w, e_{N-1}) + (N - 1)(s + v_max dt)`` with
    ``w = s + v_max dt``, ``e_k = 2 s (k + 1)``; inf when ``gamma`` is not positive."""
    if not gamma > 0.0:
        return math.inf
    w = (s + v_max * dt) * (1.0 + 1e-9)
    e = 2.0 * s * N
    dstar = (w + math.sqrt((1.0 - gamma) * w * w + gamma * gamma * r_max * r_max
                           + gamma * e * e)) / gamma
    return dstar + (N - 1) * (s + v_max * dt) * (1.0 + 1e-9) + SLACK_M


@njit(cache=True)
def filter_reach(k, r_max, w_max, v_max, l):
    """Distance between look-ahead points beyond which every execution-filter row of the
    other robot holds over the whole input box (``|w| <= w_max``) by ``ROW_MARGIN``:
    ``k (d^2 - R^2) >= 2 d (v_max + w_max + margin)`` for ``d >= D_f``, plus ``2 l`` (the
    filtered point and the disc centre are within ``l`` of the look-ahead points)."""
    if not k > 0.0:
        return math.inf
    V = v_max + w_max + ROW_MARGIN
    return (V + math.sqrt(V * V + k * k * r_max * r_max)) / k + 2.0 * l + SLACK_M


@njit(cache=True)
def grid(xy, cell):
    """``(x0, y0, h, nx, ny, start, items)``: cells of side ``h >= cell``, the points of
    cell ``c`` are ``items[start[c]:start[c + 1]]`` (increasing index)."""
    R = xy.shape[0]
    x0, y0, x1, y1 = math.inf, math.inf, -math.inf, -math.inf
    for i in range(R):
        x0, x1 = min(x0, xy[i, 0]), max(x1, xy[i, 0])
        y0, y1 = min(y0, xy[i, 1]), max(y1, xy[i, 1])
    cap = 2 * int(math.sqrt(R)) + 1
    h = max(cell, (x1 - x0) / cap, (y1 - y0) / cap, 1e-9)
    if not math.isfinite(h):  # an infinite radius (or bad input): one cell
        h, x0, y0 = math.inf, 0.0, 0.0
    nx = 1 if h == math.inf else min(int((x1 - x0) / h) + 1, cap + 1)
    ny = 1 if h == math.inf else min(int((y1 - y0) / h) + 1, cap + 1)
    cid = np.empty(R, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for i in range(R):
        cx = 0 if h == math.inf else min(int((xy[i, 0] - x0) / h), nx - 1)
        cy = 0 if h == math.inf else min(int((xy[i, 1] - y0) / h), ny - 1)
        cid[i] = cx * ny + cy
        start[cid[i] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    items = np.empty(R, np.int64)
    for i in range(R):
        items[fill[cid[i]]] = i
        fill[cid[i]] += 1
    return x0, y0, h, nx, ny, start, items


@njit(cache=True)
def _cell_of(x, x0, h, n):
    return 0 if h == math.inf else min(max(int((x - x0) / h), 0), n - 1)


@njit(cache=True)
def cell_of(g, x, y):
    """The cell ``(cx, cy)`` of the point ``(x, y)`` in :func:`grid` ``g``."""
    x0, y0, h, nx, ny = g[0], g[1], g[2], g[3], g[4]
    return _cell_of(x, x0, h, nx), _cell_of(y, y0, h, ny)


@njit(cache=True)
def ring_points(g, cx, cy, ring, out):
    """The points of the cells at Chebyshev distance ``ring`` from cell ``(cx, cy)`` of
    :func:`grid` ``g`` into ``out``; returns how many.  Each is at least ``(ring - 1) h``
    from any point of cell ``(cx, cy)`` (``h = g[2]``); none once ``ring > max(nx, ny)``."""
    nx, ny, start, items = g[3], g[4], g[5], g[6]
    n = 0
    for gx in range(cx - ring, cx + ring + 1):
        if gx < 0 or gx >= nx:
            continue
        edge_x = gx == cx - ring or gx == cx + ring
        for gy in range(cy - ring, cy + ring + 1):
            if gy < 0 or gy >= ny or not (edge_x or gy == cy - ring or gy == cy + ring):
                continue
            c = gx * ny + gy
            for q in range(start[c], start[c + 1]):
                out[n] = items[q]
                n += 1
    return n


@njit(cache=True)
def neighbours_within(xy, rho, nbr, counts):
    """Per point ``i`` of ``xy (R, 2)``: the other points within ``rho`` (squared
    distances compared), in increasing index, into ``nbr[i, :counts[i]]`` (``nbr (R, R-1)``
    or wider)."""
    R = xy.shape[0]
    x0, y0, h, nx, ny, start, items = grid(xy, rho)
    span = 1 if h == math.inf else int(math.ceil(rho / h))
    r2 = rho * rho
    for i in range(R):
        cx, cy = _cell_of(xy[i, 0], x0, h, nx), _cell_of(xy[i, 1], y0, h, ny)
        n = 0
        for gx in range(max(cx - span, 0), min(cx + span, nx - 1) + 1):
            for gy in range(max(cy - span, 0), min(cy + span, ny - 1) + 1):
                c = gx * ny + gy
                for q in range(start[c], start[c + 1]):
                    j = items[q]
                    if j == i:
                        continue
                    dx, dy = xy[j, 0] - xy[i, 0], xy[j, 1] - xy[i, 1]
                    if dx * dx + dy * dy <= r2:
                        # insertion in increasing index
                        p = n
                        while p > 0 and nbr[i, p - 1] > j:
                            nbr[i, p] = nbr[i, p - 1]
                            p -= 1
                        nbr[i, p] = j
                        n += 1
        counts[i] = n


@njit(cache=True)
def nearest_first(xy, cell, i, ring_out, bound_out):
    """Every other point of ``xy`` by rings of :func:`grid` cells (side ``>= cell``) about
    point ``i`` (:func:`ring_points`): ``ring_out[q]`` the q-th point visited,
    ``bound_out[q]`` a lower bound on the distance from ``i`` of every point visited at or
    after ``q``; returns how many."""
    g = grid(xy, cell)
    cx, cy = cell_of(g, xy[i, 0], xy[i, 1])
    buf = np.empty(xy.shape[0], np.int64)
    n = 0
    for ring in range(max(g[3], g[4]) + 1):
        inner = 0.0 if ring == 0 else (ring - 1) * g[2]
        for q in range(ring_points(g, cx, cy, ring, buf)):
            if buf[q] != i:
                ring_out[n], bound_out[n] = buf[q], inner
                n += 1
    return n


def neighbours_reference(xy, rho) -> list[np.ndarray]:
    """:func:`neighbours_within` by brute force: per point, the other points within
    ``rho``, in increasing index."""
    xy = np.asarray(xy, float)
    d2 = ((xy[:, None] - xy[None]) ** 2).sum(-1)
    near = d2 <= rho * rho
    np.fill_diagonal(near, False)
    return [np.flatnonzero(row) for row in near]


def warm_up() -> None:
    """Compile (or load from the cache) now, outside any timed loop."""
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]])
    neighbours_within(xy, 2.0, np.empty((3, 2), np.int64), np.empty(3, np.int64))
    nearest_first(xy, 1.0, 0, np.empty(2, np.int64), np.empty(2))
    mpc_reach(0.1, 0.03, 3, 0.02, 0.4, 1.0)
    filter_reach(1.0, 0.3, 0.5, 0.5, 0.05)

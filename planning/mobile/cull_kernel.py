r"""Culling for the planar edge kernel: which discs a chunk of an edge must see.

An edge is integrated in chunks: a chunk starts at a sub-node (its *anchor* ``a``, time
``t_a``) and lasts while the robot stays within ``delta`` of ``a`` and ``t <= t_a +
t_chunk``.  For each disc :func:`cull_scan` bounds, over the chunk, its distance to the
robot from below, ``s_j = dist(a, B_j) - delta`` (``B_j``: the box the disc's centre stays
in during the chunk's time window: a circle's swept segment, a path's bucket boxes,
:func:`cbfrrt.planning.mobile.obstacles.path_buckets`), and its speed ``V_j`` from above.
A disc whose row, at every input of norm at most ``U``, keeps a slack of ``eps`` (row
normalised) is left out; ``U_j``, the largest such ``U`` (``docs/derivations.md``,
"Culling"):

* single integrator (``k``; row ``2 d.u >= 2 d.v_o - k h``, ``|a| = 2|d|``):
  :math:`U_j = k (s^2 - R^2) / (2 s) - V_j - \varepsilon`;
* unicycle at speed ``v`` (``k1, k2``; input ``omega``, ``|a| <= 2 v |d|``):
  :math:`U_j = (k_1 (s^2 - R^2) / (2 s) - k_2 (v + V_j) - \varepsilon v) / v`.

A disc is kept when ``U_j < u_thresh``; the chunk's certified norm is the smallest ``U_j``
of the left-out ones.  The edge kernel keeps a sub-step's culled answer only when the
norms of ``u_ref`` and of the answer are within it (the left-out rows then hold with
slack at both, so every exact form takes the decision it takes with all rows), and
otherwise solves that sub-step again with every row: the tree is the one without culling.

:func:`cull_scan_reference` is the numpy reference (``tests/planning/test_cull_kernel.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def disc_cap(kind, s, r2, speed, gains, v, eps):
    """``U_j`` of a disc at distance at least ``s``, radius squared ``r2``, speed at most
    ``speed`` (``-inf`` when ``s <= 0``)."""
    if not s > 0.0:
        return -math.inf
    reach = (s * s - r2) / (2.0 * s)
    if kind == 1:
        return (gains[0] * reach - gains[1] * (v + speed) - eps * v) / v
    return gains[0] * reach - speed - eps


@njit(cache=True, inline="always")
def _box_gap(ax, ay, xmin, xmax, ymin, ymax):
    gx = max(xmin - ax, 0.0, ax - xmax)
    gy = max(ymin - ay, 0.0, ay - ymax)
    return math.sqrt(gx * gx + gy * gy)


@njit(cache=True)
def _bucket(t, tau, nb):
    b = math.floor(t / tau)
    return int(min(max(b, 0.0), nb - 1.0))


@njit(cache=True)
def cull_scan(kind, v, discs, ax, ay, ta, tb):
    """The discs a chunk anchored at ``(ax, ay)`` over ``[ta, tb]`` keeps, into
    ``discs.cull.cand`` in index order (circles ``j``, then paths ``M + q``); returns
    their number and the certified norm (``inf``: nothing left out)."""
    cull = discs.cull
    delta, tau, u_thresh, eps = cull.par[0], cull.par[2], cull.par[3], cull.par[4]
    gains, cand = discs.gains, cull.cand
    M = discs.cv_c.shape[0]
    P = discs.p_r2.shape[0]
    n, cap = 0, math.inf
    for j in range(M):
        cx, cy = discs.cv_c[j, 0], discs.cv_c[j, 1]
        vx, vy = discs.cv_v[j, 0], discs.cv_v[j, 1]
        x0, x1 = cx + vx * ta, cx + vx * tb
        y0, y1 = cy + vy * ta, cy + vy * tb
        s = _box_gap(ax, ay, min(x0, x1), max(x0, x1), min(y0, y1), max(y0, y1)) - delta
        u = disc_cap(kind, s, discs.cv_r2[j], cull.cv_speed[j], gains, v, eps)
        if u < u_thresh:
            cand[n] = j
            n += 1
        elif u < cap:
            cap = u
    for q in range(P):
        lo, hi = cull.p_boff[q], cull.p_boff[q + 1]
        nb = hi - lo
        b0, b1 = _bucket(ta, tau, nb), _bucket(tb, tau, nb)
        xmin = ymin = math.inf
        xmax = ymax = -math.inf
        speed = 0.0
        for bb in range(lo + b0, lo + b1 + 1):
            box = cull.p_box[bb]
            xmin, xmax = min(xmin, box[0]), max(xmax, box[1])
            ymin, ymax = min(ymin, box[2]), max(ymax, box[3])
            speed = max(speed, cull.p_vmax[bb])
        s = _box_gap(ax, ay, xmin, xmax, ymin, ymax) - delta
        u = disc_cap(kind, s, discs.p_r2[q], speed, gains, v, eps)
        if u < u_thresh:
            cand[n] = M + q
            n += 1
        elif u < cap:
            cap = u
    return n, cap


def cull_scan_reference(kind: int, v: float, discs, ax: float, ay: float, ta: float, tb: float):
    """:func:`cull_scan` in numpy: ``(kept indices, certified norm)``."""
    cull = discs.cull
    delta, tau, u_thresh, eps = cull.par[0], cull.par[2], cull.par[3], cull.par[4]
    c0, c1 = discs.cv_c + discs.cv_v * ta, discs.cv_c + discs.cv_v * tb
    boxes = [np.stack([np.minimum(c0[:, 0], c1[:, 0]), np.maximum(c0[:, 0], c1[:, 0]),
                       np.minimum(c0[:, 1], c1[:, 1]), np.maximum(c0[:, 1], c1[:, 1])], axis=1)]
    speeds = [cull.cv_speed]
    for q in range(len(discs.p_r2)):
        lo, hi = cull.p_boff[q], cull.p_boff[q + 1]
        b = np.clip(np.floor(np.array([ta, tb]) / tau), 0, hi - lo - 1).astype(int) + lo
        sel = cull.p_box[b[0]: b[1] + 1]
        boxes.append(np.array([[sel[:, 0].min(), sel[:, 1].max(), sel[:, 2].min(),
                                sel[:, 3].max()]]))
        speeds.append(np.array([cull.p_vmax[b[0]: b[1] + 1].max()]))
    box = np.concatenate(boxes).reshape(-1, 4)
    speed = np.concatenate(speeds)
    r2 = np.concatenate([discs.cv_r2, discs.p_r2])
    gx = np.maximum.reduce([box[:, 0] - ax, np.zeros(len(box)), ax - box[:, 1]])
    gy = np.maximum.reduce([box[:, 2] - ay, np.zeros(len(box)), ay - box[:, 3]])
    s = np.sqrt(gx * gx + gy * gy) - delta
    u = np.array([disc_cap.py_func(kind, si, ri, vi, discs.gains, v, eps)
                  for si, ri, vi in zip(s, r2, speed, strict=True)])
    kept = np.flatnonzero(u < u_thresh)
    rest = u[u >= u_thresh]
    return kept, (float(rest.min()) if len(rest) else math.inf)

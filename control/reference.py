"""Path geometry shared by the mobile and the arm runs: lengths, distances to a polyline and
the reference extended from a plan's end to the goal centre."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

BLOCK = 16  # segments per bounding ball of distance_to_polyline's pruning


def path_length(x: np.ndarray) -> float:
    """Length of the polyline ``(K, n)`` (in the units of its columns)."""
    if len(x) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(x, axis=0), axis=1)))


def distance_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Euclidean distance of each point ``(T, n)`` to the polyline ``(K, n)``: the compiled
    :func:`_polyline_distances` (exact, the reference's arithmetic per segment; blocks of
    segments whose bounding ball is farther than the best so far are skipped, the search
    starting at the previous point's nearest block: ~``T (K / BLOCK + BLOCK)`` for a
    trajectory that follows its path, not ``T K``)."""
    points = np.ascontiguousarray(points, float)
    poly = np.ascontiguousarray(poly, float)
    if len(poly) < 2:
        return np.linalg.norm(points - poly[0], axis=1)
    out = np.empty(len(points))
    _polyline_distances(points, poly, BLOCK, out)
    return out


@njit(cache=True)
def _segment_d2(p, a, b):
    """Squared distance of ``p`` to the segment ``[a, b]`` (the reference's arithmetic)."""
    n = p.shape[0]
    L2 = 0.0
    dot = 0.0
    for i in range(n):
        ab = b[i] - a[i]
        L2 += ab * ab
        dot += (p[i] - a[i]) * ab
    u = min(max(dot / max(L2, 1e-18), 0.0), 1.0)
    d2 = 0.0
    for i in range(n):
        d = p[i] - (a[i] + u * (b[i] - a[i]))
        d2 += d * d
    return d2


@njit(cache=True)
def _polyline_distances(points, poly, block, out):
    """:func:`distance_to_polyline` into ``out``."""
    K, n = poly.shape
    S = K - 1
    nb = (S + block - 1) // block
    centre = np.zeros((nb, n))
    rad = np.zeros(nb)
    for q in range(nb):  # each block's ball: the box centre, the farthest knot
        lo, hi = q * block, min((q + 1) * block, S)
        for i in range(n):
            mn, mx = poly[lo, i], poly[lo, i]
            for k in range(lo, hi + 1):
                mn, mx = min(mn, poly[k, i]), max(mx, poly[k, i])
            centre[q, i] = 0.5 * (mn + mx)
        for k in range(lo, hi + 1):
            r2 = 0.0
            for i in range(n):
                r2 += (poly[k, i] - centre[q, i]) ** 2
            rad[q] = max(rad[q], math.sqrt(r2))
    seed = 0
    for t in range(points.shape[0]):
        p = points[t]
        best = math.inf
        s0 = seed
        for step in range(nb):
            q = (s0 + step) % nb
            c2 = 0.0
            for i in range(n):
                c2 += (p[i] - centre[q, i]) ** 2
            lb = math.sqrt(c2) - rad[q]
            if lb > 0.0 and lb * lb * (1.0 - 1e-12) > best:  # the whole block is farther
                continue
            for j in range(q * block, min((q + 1) * block, S)):
                d2 = _segment_d2(p, poly[j], poly[j + 1])
                if d2 < best:
                    best, seed = d2, q
        out[t] = math.sqrt(best)


def distance_to_polyline_reference(points: np.ndarray, poly: np.ndarray,
                                   chunk: int = 256) -> np.ndarray:
    """The numpy reference of :func:`distance_to_polyline`: every point to every segment."""
    if len(poly) < 2:
        return np.linalg.norm(points - poly[0], axis=1)
    a, ab = poly[:-1], np.diff(poly, axis=0)
    L2 = np.maximum(np.einsum("ki,ki->k", ab, ab), 1e-18)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        P = points[s : s + chunk, None, :]
        u = np.clip(np.einsum("tki,ki->tk", P - a, ab) / L2, 0.0, 1.0)
        d = P - (a + u[..., None] * ab)
        out[s : s + chunk] = np.sqrt(np.einsum("tki,tki->tk", d, d).min(axis=1))
    return out


def mean_speed(t: np.ndarray, x: np.ndarray) -> float:
    """Mean planar speed of a time-stamped path (first two columns)."""
    return path_length(x[:, :2]) / float(t[-1] - t[0])


def goal_gap(x: np.ndarray, goal: np.ndarray, dims) -> float:
    """Distance from the path's last state to ``goal`` over the columns ``dims``."""
    return float(np.linalg.norm(goal - x[-1, dims]))


def extend_to_goal(t: np.ndarray, x: np.ndarray, goal: np.ndarray, dims, speed: float):
    """``(t, x)`` with one more knot: the last state with ``x[dims] = goal``, reached
    at ``speed`` along the straight segment (the tracker then settles at the goal
    centre rather than on the goal region's rim)."""
    end = x[-1].copy()
    end[dims] = goal
    return np.append(t, t[-1] + goal_gap(x, goal, dims) / speed), np.vstack([x, end])


def heading_towards(x_end: np.ndarray, goal: np.ndarray) -> float:
    """The heading of the segment from pose ``x_end = (x, y, yaw)`` to ``goal``, within
    pi of ``yaw``: a unicycle reference that moves along its own heading."""
    d = goal - x_end[:2]
    turn = math.remainder(math.atan2(d[1], d[0]) - x_end[2], 2.0 * math.pi)
    return float(x_end[2] + turn)

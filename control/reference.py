"""Path geometry shared by the mobile and the arm runs: lengths, distances to a polyline and
the reference extended from a plan's end to the goal centre."""

from __future__ import annotations

import math

import numpy as np


def path_length(x: np.ndarray) -> float:
    """Length of the polyline ``(K, n)`` (in the units of its columns)."""
    if len(x) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(x, axis=0), axis=1)))


def distance_to_polyline(points: np.ndarray, poly: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Euclidean distance of each point ``(T, n)`` to the polyline ``(K, n)``."""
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

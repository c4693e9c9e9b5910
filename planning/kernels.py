"""Compiled (numba) inner loops of the safety filter for disc barriers.

:func:`disc_interval_1d` is :meth:`planning.barriers.DiscBarrier.rows_py` over
:class:`~planning.obstacles.ConstantVelocityDiscs`, projected on a unit heading, followed
by :meth:`planning.safety_filter.SafetyFilter.solve_1d`: the same floating-point
operations in the same order (no ``fastmath``), so the answers are bit for bit those of
the list path (``tests/test_filter_kernel.py``).  It is what
:class:`control.tracking.UnicycleSafetyFilter` runs every control period for every robot;
in Python the rows and the interval cost ~8 us for eight circles, compiled ~1 us.

Pure computation, no I/O.  ``cache=True`` keeps the compiled code in ``__pycache__``.
"""

from __future__ import annotations

import math

from numba import njit

SKIPPED = 0  # w already satisfies every row (and the box)
SOLVED = 1  # w projected onto the feasible interval
INFEASIBLE = 2  # the rows leave no admissible w


@njit(cache=True)
def disc_interval_1d(px, py, ex, ey, t, centers, velocities, r2, k, w, w_min, w_max,
                     feas_tol, point_tol):
    """Filter ``w`` for the rows ``(a_j . e) w >= b_j`` of the disc barrier at ``(p, t)``.

    Row ``j`` (:class:`~planning.barriers.DiscBarrier`): ``d = p - c_j(t)``,
    ``a_j = 2 d``, ``b_j = 2 d . c_j' - k h_j``, ``h_j = |d|^2 - R_j^2``.  Returns
    ``(code, w_filtered)``: :data:`SKIPPED`, :data:`SOLVED` (projection onto the interval)
    or :data:`INFEASIBLE` (``w`` clipped to the box).
    """
    M = centers.shape[0]
    in_box = w_min <= w <= w_max
    skip = in_box
    lo, hi = w_min, w_max
    for j in range(M):
        vx, vy = velocities[j, 0], velocities[j, 1]
        dx, dy = px - (centers[j, 0] + vx * t), py - (centers[j, 1] + vy * t)
        h = (dx * dx + dy * dy) - r2[j]
        a = (2.0 * dx) * ex + (2.0 * dy) * ey
        b = 2.0 * (dx * vx + dy * vy) - k * h
        if skip and not b - a * w <= feas_tol:
            skip = False
        if a >= 1e-12:
            q = b / a
            if q > lo:
                lo = q
        elif a <= -1e-12:
            q = b / a
            if q < hi:
                hi = q
        elif b > 0:
            lo = math.inf
    if skip:
        return SKIPPED, w
    if lo > hi + point_tol * (1.0 + abs(hi)):
        return INFEASIBLE, min(max(w, w_min), w_max)
    if lo <= hi:
        return SOLVED, min(max(w, lo), hi)
    return SOLVED, 0.5 * (lo + hi)


def warm_up() -> None:
    """Compile (or load from the cache) the kernels now, outside any timed loop."""
    import numpy as np

    z = np.zeros((1, 2))
    disc_interval_1d(1.0, 1.0, 1.0, 0.0, 0.0, z, z, np.array([0.25]), 1.0, 0.1, -1.0, 1.0,
                     1e-10, 1e-12)

"""Compiled (numba) execution filters of the mobile robots.

:func:`disc_interval_1d` is the rows of :class:`cbfrrt.planning.mobile.barriers.DiscBarrier`
over constant-velocity discs, projected on a unit heading, followed by the one-input
:meth:`cbfrrt.planning.cbf.safety_filter.SafetyFilter.solve`: the same floating-point
operations in the same order (no ``fastmath``), so the answers are bit for bit those of
the numpy path (``tests/control/test_filter_kernel.py``).  It is what
:class:`cbfrrt.control.mobile.tracking.UnicycleSafetyFilter` runs every control period for
every robot.  :func:`lookahead_filter` is the two-input filter on the look-ahead point.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from cbfrrt.control.mobile.neighbours import ROW_MARGIN
from cbfrrt.planning.cbf.qp_kernel import (
    INFEASIBLE,
    QP_CLOSED,
    QP_FALLBACK,
    QP_SKIP,
    SKIPPED,
    SOLVED,
    qp_exact,
    tighten,
)
from cbfrrt.planning.kernel_data import QPTables

NEAR_SLACK = 0.05  # [m/s] the ball of lookahead_filter_near: |w| <= 2 |w_ref| + this


class MovingDiscs(NamedTuple):
    """The execution filters' discs: constant-velocity discs (centres at ``t = 0``,
    velocities, squared radii, as :class:`DiscTables`' ``cv_*``) and the barrier's gain
    ``k``.  One robot's slice of :class:`cbfrrt.control.mobile.mpc_kernel.FilterDiscs`."""

    c0: np.ndarray
    v: np.ndarray
    r2: np.ndarray
    k: float


class FilterWork(NamedTuple):
    """Buffers of :func:`lookahead_filter`: its ``2M`` rows ``A``, ``b`` and barrier values
    ``h``, the copies ``Aw``, ``bw`` that :func:`qp_exact` compacts, its scratch ``cons``
    (``2M + 4`` rows of 4) and ``viol``, and the answer ``out``."""

    A: np.ndarray
    b: np.ndarray
    h: np.ndarray
    Aw: np.ndarray
    bw: np.ndarray
    cons: np.ndarray
    viol: np.ndarray
    out: np.ndarray


@njit(cache=True)
def disc_interval_1d(px, py, ex, ey, t, discs, w, w_min, w_max, feas_tol, point_tol):
    """Filter ``w`` for the rows ``(a_j . e) w >= b_j`` of the disc barrier at ``(p, t)``.

    Row ``j`` (:class:`~cbfrrt.planning.mobile.barriers.DiscBarrier`, ``discs`` a
    :class:`MovingDiscs`): ``d = p - c_j(t)``, ``a_j = 2 d``, ``b_j = 2 d . c_j' - k h_j``,
    ``h_j = |d|^2 - R_j^2``.  Returns ``(code, w_filtered)``: :data:`SKIPPED`,
    :data:`SOLVED` (projection onto the interval) or :data:`INFEASIBLE` (``w`` clipped to
    the box).
    """
    centers, velocities, r2, k = discs.c0, discs.v, discs.r2, discs.k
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
        if skip and not b - a * w <= feas_tol * abs(a):
            skip = False
        lo, hi = tighten(a, b, lo, hi)
    if skip:
        return SKIPPED, w
    if lo > hi + point_tol * (1.0 + abs(hi)):
        return INFEASIBLE, min(max(w, w_min), w_max)
    if lo <= hi:
        return SOLVED, min(max(w, lo), hi)
    return SOLVED, 0.5 * (lo + hi)


def filter_work(M: int) -> FilterWork:
    """:class:`FilterWork` for ``M`` discs."""
    return FilterWork(np.empty((2 * M, 2)), np.empty(2 * M), np.empty(2 * M),
                      np.empty((2 * M, 2)), np.empty(2 * M), np.empty((2 * M + 4, 4)),
                      np.empty(2 * M), np.empty(2))


def warm_up() -> None:
    """Compile (or load from the cache) the kernels now, outside any timed loop."""
    z = np.zeros((1, 2))
    discs = MovingDiscs(z, z, np.array([0.25]), 1.0)
    disc_interval_1d(1.0, 1.0, 1.0, 0.0, 0.0, discs, 0.1, -1.0, 1.0, 1e-10, 1e-12)
    qp = QPTables(-np.ones(2), np.ones(2), True, np.array([1e-10, 1e-12, 1e-12, 48.0, 1e-12]))
    lookahead_filter((1.0, 1.0, 1.0, 0.0), 0.1, 0.0, 0.02, discs, np.array([0.5, 0.1]), qp,
                     filter_work(1))
    lookahead_filter_near((1.0, 1.0, 1.0, 0.0), 0.1, 0.0, 0.02, discs, np.array([0.5, 0.1]),
                          qp, filter_work(1), near_work(1))


@njit(cache=True)
def lookahead_rows(pose, l, t, discs, A, b, h):
    """Rows of the disc barrier (``discs`` a :class:`MovingDiscs`) at the look-ahead point
    ``p_l = p + l e(psi)``, ``pose = (x, y, cos psi, sin psi)``, in the inputs
    ``w = (v, l omega)``: ``p_l' = R(psi) w``, so row ``j`` is ``(R(psi)^T a_j) w >= b_j``
    with ``d = p_l - c_j(t)``, ``a_j = 2 d``, ``b_j = 2 d . c_j' - k h_j``,
    ``h_j = |d|^2 - R_j^2`` (into ``A (M, 2)``, ``b``, ``h``).  The arithmetic of
    :class:`cbfrrt.control.mobile.lookahead_filter.LookaheadSafetyFilter`'s reference."""
    x, y, c, s = pose
    centers, velocities, r2, k = discs.c0, discs.v, discs.r2, discs.k
    px, py = x + l * c, y + l * s
    for j in range(centers.shape[0]):
        vx, vy = velocities[j, 0], velocities[j, 1]
        dx, dy = px - (centers[j, 0] + vx * t), py - (centers[j, 1] + vy * t)
        hj = (dx * dx + dy * dy) - r2[j]
        a0, a1 = 2.0 * dx, 2.0 * dy
        A[j, 0] = a0 * c + a1 * s
        A[j, 1] = -a0 * s + a1 * c
        b[j] = 2.0 * (dx * vx + dy * vy) - k * hj
        h[j] = hj


@njit(cache=True)
def turned_rows(A, b, h, M, theta):
    """Rows ``M..2M-1``: rows ``0..M-1`` at the heading turned by ``theta``
    (``a^T R(psi + theta) = (a^T R(psi)) R(theta)``), same ``b`` and ``h``."""
    ct, st = math.cos(theta), math.sin(theta)
    for j in range(M):
        a0, a1 = A[j, 0], A[j, 1]
        A[M + j, 0] = a0 * ct + a1 * st
        A[M + j, 1] = -a0 * st + a1 * ct
        b[M + j], h[M + j] = b[j], h[j]


@njit(cache=True)
def _exact_on_copy(w_ref, m, qp, work):
    """:func:`qp_exact` on a copy (``work.Aw``, ``work.bw``) of ``work``'s first ``m`` rows."""
    A, b, Aw, bw = work.A, work.b, work.Aw, work.bw
    for j in range(m):
        Aw[j, 0], Aw[j, 1], bw[j] = A[j, 0], A[j, 1], b[j]
    code, _ = qp_exact(w_ref, Aw, bw, m, qp.u_min, qp.u_max, True, qp.tols, work.cons,
                       work.viol, work.out)
    return code


@njit(cache=True)
def lookahead_filter(pose, l, t, dt, discs, w_ref, qp, work):
    """The look-ahead point filter's exact forms, in two passes
    (:class:`cbfrrt.control.mobile.lookahead_filter.LookaheadSafetyFilter`): :func:`lookahead_rows`
    into ``work.A[:M]``, ``work.b[:M]``, ``work.h[:M]`` and :func:`qp_exact` on a copy
    (the box ``qp.u_min``, ``qp.u_max`` and ``qp.tols`` of the :class:`QPTables`
    ``qp``; always with the closed forms); then, when ``dt > 0`` and the answer turns
    (``theta = omega dt != 0``), the same rows at the heading turned by ``theta`` as well
    (:func:`turned_rows`, ``A[M:2M]``) and :func:`qp_exact` on all ``2M``.  Returns
    ``(code1, code2)``: ``QP_SKIP`` (``w_ref`` feasible), ``QP_CLOSED`` (the minimiser in
    ``work.out``) or ``QP_FALLBACK`` (undecided: the caller solves from there);
    ``code2 = -1``: no second pass (``code1`` undecided, or no turn).  ``pose``:
    ``(x, y, cos psi, sin psi)``; ``discs``: :class:`MovingDiscs`; ``work``:
    :class:`FilterWork` for ``M`` discs (:func:`filter_work`)."""
    M = discs.c0.shape[0]
    lookahead_rows(pose, l, t, discs, work.A, work.b, work.h)
    code1 = _exact_on_copy(w_ref, M, qp, work)
    if code1 == QP_FALLBACK or not dt > 0.0:
        return code1, -1
    w1 = w_ref[1] if code1 == QP_SKIP else work.out[1]
    theta = w1 / l * dt
    if theta == 0.0:
        return code1, -1
    turned_rows(work.A, work.b, work.h, M, theta)
    return code1, _exact_on_copy(w_ref, 2 * M, qp, work)


def near_work(M: int) -> MovingDiscs:
    """Buffers of :func:`lookahead_filter_near`'s disc subset, for ``M`` discs."""
    return MovingDiscs(np.empty((M, 2)), np.empty((M, 2)), np.empty(M), 0.0)


@njit(cache=True)
def near_discs(pose, l, t, discs, w_s, near):
    """The discs of ``discs`` whose row (:func:`lookahead_rows`) may fail somewhere on the
    ball ``|w| <= w_s``, in order, into the buffers ``near`` (:func:`near_work`); returns
    how many.  A disc left out has ``b_j + |a_j| (w_s + ROW_MARGIN) <= 0``: its row holds
    on the ball by ``ROW_MARGIN`` after normalising, at either heading of
    :func:`turned_rows` (a rotation keeps ``|a_j|`` and ``b_j``).  NaN rows are kept."""
    x, y, c, s = pose
    centers, velocities, r2, k = discs.c0, discs.v, discs.r2, discs.k
    px, py = x + l * c, y + l * s
    n = 0
    for j in range(centers.shape[0]):
        vx, vy = velocities[j, 0], velocities[j, 1]
        dx, dy = px - (centers[j, 0] + vx * t), py - (centers[j, 1] + vy * t)
        hj = (dx * dx + dy * dy) - r2[j]
        bj = 2.0 * (dx * vx + dy * vy) - k * hj
        if bj + 2.0 * math.sqrt(dx * dx + dy * dy) * (w_s + ROW_MARGIN) <= 0.0:
            continue
        near.c0[n, 0], near.c0[n, 1] = centers[j, 0], centers[j, 1]
        near.v[n, 0], near.v[n, 1] = vx, vy
        near.r2[n] = r2[j]
        n += 1
    return n


@njit(cache=True)
def _decided_in(code, out, w_s):
    """The exact forms decided, and a closed-form answer lies in the ball ``|w| <= w_s``."""
    return code == QP_SKIP or (code == QP_CLOSED and math.hypot(out[0], out[1]) <= w_s)


@njit(cache=True)
def lookahead_filter_near(pose, l, t, dt, discs, w_ref, qp, work, near):
    """:func:`lookahead_filter` on the discs whose rows may matter, the same codes and
    answers bit for bit (``docs/derivations.md``, "Neighbour reach").  The ball
    ``|w| <= w_s = 2 |w_ref| + NEAR_SLACK`` holds ``w_ref`` and, when braking to ``w = 0``
    is admissible, the minimiser; :func:`near_discs` keeps the rows that may fail on it.
    Both passes run on those rows; when a pass is undecided or its answer leaves the ball,
    :func:`lookahead_filter` runs on every disc instead.  Returns ``(code1, code2, m)``,
    ``m`` the discs whose rows are in ``work`` (``near``: :func:`near_work` buffers)."""
    M = discs.c0.shape[0]
    w_s = 2.0 * math.hypot(w_ref[0], w_ref[1]) + NEAR_SLACK
    n = near_discs(pose, l, t, discs, w_s, near) if math.isfinite(w_s) else M
    if n < M:
        nd = MovingDiscs(near.c0[:n], near.v[:n], near.r2[:n], discs.k)
        lookahead_rows(pose, l, t, nd, work.A, work.b, work.h)
        code1 = _exact_on_copy(w_ref, n, qp, work)
        if _decided_in(code1, work.out, w_s):
            w1 = w_ref[1] if code1 == QP_SKIP else work.out[1]
            theta = w1 / l * dt
            if not dt > 0.0 or theta == 0.0:
                return code1, -1, n
            turned_rows(work.A, work.b, work.h, n, theta)
            code2 = _exact_on_copy(w_ref, 2 * n, qp, work)
            if _decided_in(code2, work.out, w_s):
                return code1, code2, n
    code1, code2 = lookahead_filter(pose, l, t, dt, discs, w_ref, qp, work)
    return code1, code2, M

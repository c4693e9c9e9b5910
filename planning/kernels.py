"""Compiled (numba) inner loops: the planner's SafeSteer edges and the chassis filter.

:func:`edge_planar` and :func:`edge_arm` integrate one planner edge per call (rows, the
exact QP forms of :func:`qp_exact`, step, goal test, truncation).  They take a few bundles
(:class:`ModelTables`, :class:`DiscTables`, :class:`BoxTables`, :class:`CapsuleTables`,
:class:`QPTables`, :class:`EdgeQuery`, :class:`EdgeWork`), each built by the object that
owns its data; the Python side that composes them and solves the QPs the kernels hand
back is :mod:`cbfrrt.planning.compiled_steer`.

:func:`disc_interval_1d` is the rows of :class:`cbfrrt.planning.barriers.DiscBarrier` over
:class:`~cbfrrt.planning.obstacles.ConstantVelocityDiscs`, projected on a unit heading, followed
by the one-input :meth:`cbfrrt.planning.safety_filter.SafetyFilter.solve`: the same
floating-point operations in the same order (no ``fastmath``), so the answers are bit for
bit those of the numpy path (``tests/test_filter_kernel.py``).  It is what
:class:`cbfrrt.control.tracking.UnicycleSafetyFilter` runs every control period for every robot;
in Python the rows and the interval cost ~8 us for eight circles, compiled ~1 us.

Pure computation, no I/O.  ``cache=True`` keeps the compiled code in ``__pycache__``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

SKIPPED = 0  # w already satisfies every row (and the box)
SOLVED = 1  # w projected onto the feasible interval
INFEASIBLE = 2  # the rows leave no admissible w


@njit(cache=True, inline="always")
def _tighten(a, b, lo, hi):
    """The interval ``[lo, hi]`` after the row ``a w >= b`` (``lo = inf``: no ``w`` left;
    only a row with ``a = 0`` holds or fails by the sign of ``b`` alone: ``b / a`` does
    not depend on the row's scale)."""
    if a > 0.0:
        q = b / a
        if q > lo:
            lo = q
    elif a < 0.0:
        q = b / a
        if q < hi:
            hi = q
    elif b > 0:
        lo = math.inf
    return lo, hi


class MovingDiscs(NamedTuple):
    """The execution filters' discs: constant-velocity discs (centres at ``t = 0``,
    velocities, squared radii, as :class:`DiscTables`' ``cv_*``) and the barrier's gain
    ``k``.  One robot's slice of :class:`cbfrrt.control.mpc_kernel.FilterDiscs`."""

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

    Row ``j`` (:class:`~cbfrrt.planning.barriers.DiscBarrier`, ``discs`` a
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
        lo, hi = _tighten(a, b, lo, hi)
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


# =========================================================================== SafeSteer edges
#
# One call integrates the sub-steps of one SafeSteer edge (paper Alg. 3): the CBF rows at
# (x_k, t_k), the QP by its exact forms, the step, the goal test and the truncation rule
# (§7.4).  The numpy reference is ``SteeringCBFRRT`` with ``compiled=False``
# (``Barrier.rows_batch``, ``SafetyFilter.solve``, ``model.step``); the
# operations follow it term by term (no ``fastmath``), so trees agree to round-off
# (``tests/test_steer_kernel.py``).  Where the exact forms cannot decide a QP the call
# returns FALLBACK with the rows and ``u_ref`` in its buffers; Python solves that QP
# (:meth:`cbfrrt.planning.safety_filter.SafetyFilter.solve`) and resumes the edge with the answer.

EDGE_DONE = 0  # all n_sub sub-steps integrated
EDGE_GOAL = 1  # a sub-node entered the goal ball: the edge ends there
EDGE_INFEASIBLE = 2  # the 1-D interval is empty at sub-step k: the edge is cut there
EDGE_FALLBACK = 3  # the exact forms do not decide the QP at sub-step k: Python solves it
EDGE_UNSAFE = 4  # a barrier turned negative at sub-node k + 1: the edge is cut at k

QP_SKIP = 0
QP_CLOSED = 1
QP_INFEASIBLE = 2
QP_FALLBACK = 3

# counters: calls, skipped, closed forms, infeasible, last-solution state (0 unchanged,
# 1 ``last_u`` holds the latest closed-form answer, 2 cleared by an infeasible interval)
C_CALLS, C_SKIP, C_CLOSED, C_INFEAS, C_LAST = 0, 1, 2, 3, 4


# --------------------------------------------------------------------------- kernel data
#
# What the edge kernels read, as a few bundles (numba takes a NamedTuple of arrays and
# scalars as one typed argument).  Each object that owns the data builds its bundle: the
# model (:meth:`~cbfrrt.planning.dynamics.SingleIntegrator.kernel_data`), every barrier the
# kernels cover (``Barrier.kernel_data``), the planner (:class:`EdgeQuery`) and the safety
# filter's bounds (:class:`QPTables`); :mod:`cbfrrt.planning.compiled_steer` composes them.
# The edge kernels unpack ModelTables, QPTables, EdgeQuery and EdgeWork by position at
# their top: a new field goes at the end, and into those unpackings.


class ModelTables(NamedTuple):
    """A planning model: ``kind`` 0 single integrator (``par = (v_ref,)``), 1 constant-speed
    unicycle (``par = (v, heading_gain, omega_max)``)."""

    kind: int
    par: np.ndarray


class DiscTables(NamedTuple):
    """A disc barrier: constant-velocity discs (centres, velocities, squared radii), then
    time-stamped path discs (times, positions, per-path offsets into them, squared radii);
    ``gains``: ``(k,)`` (single integrator) or ``(k1, k2)`` (unicycle ECBF)."""

    cv_c: np.ndarray
    cv_v: np.ndarray
    cv_r2: np.ndarray
    p_t: np.ndarray
    p_x: np.ndarray
    p_off: np.ndarray
    p_r2: np.ndarray
    gains: np.ndarray
    n_rows: int


class BoxTables(NamedTuple):
    """State bounds ``lo <= x <= hi``; ``gains``: ``(k,)`` or ``(k1, k2)`` (unicycle ECBF);
    ``present``: False for a stack without bounds (no rows)."""

    lo: np.ndarray
    hi: np.ndarray
    gains: np.ndarray
    present: bool
    n_rows: int


class ChainTables(NamedTuple):
    """The forward pass of an arm (``BatchedCapsuleKinematics``) for its planned columns:
    joint parents, joint ``q`` indices, axis-aligned placements ``M'_j``, each capsule
    point's joint slot and local position, each planned column's joint slot, the support
    mask (point, column)."""

    parent: np.ndarray
    qidx: np.ndarray
    Mj: np.ndarray
    pt_slot: np.ndarray
    local: np.ndarray
    colslot: np.ndarray
    supp: np.ndarray


class CapsuleTables(NamedTuple):
    """A capsule-sphere barrier: the full configuration (``q``, scratch: the planned joints
    ``dofs`` are written into it), the chain, sphere centres, activation thresholds and
    radius sums squared ``(L, S)``, the gain ``k``, and the forward pass's scratch
    (joint poses ``T``, points ``pts``, point Jacobians ``J``)."""

    q: np.ndarray
    dofs: np.ndarray
    chain: ChainTables
    centers: np.ndarray
    act1: np.ndarray
    act2: np.ndarray
    rsum2: np.ndarray
    k: float
    T: np.ndarray
    pts: np.ndarray
    J: np.ndarray
    n_rows: int


class QPTables(NamedTuple):
    """The safety filter as the exact forms read it: input bounds, ``closed_form`` and the
    tolerances (``compiled_steer.KERNEL_TOLS``)."""

    u_min: np.ndarray
    u_max: np.ndarray
    closed: bool
    tols: np.ndarray


class EdgeQuery(NamedTuple):
    """One edge: sub-steps, their length, the start time, the steering parameter, the goal
    (its first components) and the goal radius squared."""

    n_sub: int
    dt: float
    t0: float
    steer: np.ndarray
    goal: np.ndarray
    r_goal2: float


class EdgeWork(NamedTuple):
    """Buffers of one edge: states ``X``, rows ``A``, ``b``, the reference ``u_ref``, the
    QP's scratch ``cons`` and ``viol``, its answer ``out``, the latest closed-form answer
    ``last_u``, the counters (``C_*``), every row's ``h`` at this and the previous sub-node
    (``hb``, ``hp``) and the solver's answer to resume with (``u_given``)."""

    X: np.ndarray
    A: np.ndarray
    b: np.ndarray
    u_ref: np.ndarray
    cons: np.ndarray
    viol: np.ndarray
    out: np.ndarray
    last_u: np.ndarray
    counters: np.ndarray
    hb: np.ndarray
    hp: np.ndarray
    u_given: np.ndarray


@njit(cache=True)
def _kkt_2d(u0, u1, A, b, m, lo0, lo1, hi0, hi1, kkt_tol, cons, out):
    """:meth:`cbfrrt.planning.safety_filter.SafetyFilter._kkt_2d` on ``m`` rows; True if found."""
    if not (math.isfinite(u0) and math.isfinite(u1)):
        return False
    for i in range(m):
        a0, a1, bj = A[i, 0], A[i, 1], b[i]
        norm = math.sqrt(a0 * a0 + a1 * a1)
        if not norm > 1e-12:
            return False
        d = bj / norm
        if not math.isfinite(d):
            return False
        cons[i, 0], cons[i, 1], cons[i, 2] = a0 / norm, a1 / norm, d
    n = m + 4
    cons[m, 0], cons[m, 1], cons[m, 2] = 1.0, 0.0, lo0
    cons[m + 1, 0], cons[m + 1, 1], cons[m + 1, 2] = -1.0, 0.0, -hi0
    cons[m + 2, 0], cons[m + 2, 1], cons[m + 2, 2] = 0.0, 1.0, lo1
    cons[m + 3, 0], cons[m + 3, 1], cons[m + 3, 2] = 0.0, -1.0, -hi1
    for i in range(n):
        c0, c1, d = cons[i, 0], cons[i, 1], cons[i, 2]
        v = d - (c0 * u0 + c1 * u1)
        if v > 0.0:
            p0, p1 = u0 + v * c0, u1 + v * c1
            if _kkt_feasible(p0, p1, cons, n, kkt_tol):
                out[0], out[1] = p0, p1
                return True
    for i in range(n):
        ci0, ci1, di = cons[i, 0], cons[i, 1], cons[i, 2]
        for j in range(i + 1, n):
            cj0, cj1, dj = cons[j, 0], cons[j, 1], cons[j, 2]
            det = ci0 * cj1 - ci1 * cj0
            if abs(det) <= 1e-9:
                continue
            p0 = (di * cj1 - ci1 * dj) / det
            p1 = (ci0 * dj - di * cj0) / det
            g0, g1 = 2.0 * (p0 - u0), 2.0 * (p1 - u1)
            lam_i = (g0 * cj1 - cj0 * g1) / det
            lam_j = (ci0 * g1 - g0 * ci1) / det
            scale = kkt_tol * (1.0 + abs(g0) + abs(g1))
            if lam_i >= -scale and lam_j >= -scale and _kkt_feasible(p0, p1, cons, n, kkt_tol):
                out[0], out[1] = p0, p1
                return True
    return False


@njit(cache=True)
def _kkt_feasible(p0, p1, cons, n, kkt_tol):
    if not (math.isfinite(p0) and math.isfinite(p1)):
        return False
    for i in range(n):
        t0, t1 = cons[i, 0] * p0, cons[i, 1] * p1
        d = cons[i, 2]
        if not t0 + t1 >= d - kkt_tol * (1.0 + abs(d) + abs(t0) + abs(t1)):
            return False
    return True


@njit(cache=True)
def _kkt_pairs(u, A, b, m, u_min, u_max, kkt_tol, cons, out):
    """:meth:`cbfrrt.planning.safety_filter.SafetyFilter._kkt_pairs` (three or more inputs) on
    ``m`` rows; True if found.  ``cons`` (``m + 2n`` rows): unit normals, ``d``, residual."""
    n = u.shape[0]
    for k in range(n):
        if not math.isfinite(u[k]):
            return False
    for i in range(m):
        sq = 0.0
        for k in range(n):
            sq += A[i, k] * A[i, k]
        norm = math.sqrt(sq)
        if not norm > 1e-12:
            return False
        d = b[i] / norm
        if not math.isfinite(d):
            return False
        for k in range(n):
            cons[i, k] = A[i, k] / norm
        cons[i, n] = d
    for k in range(n):
        lo, hi = m + 2 * k, m + 2 * k + 1
        for kk in range(n):
            cons[lo, kk] = 0.0
            cons[hi, kk] = 0.0
        cons[lo, k], cons[lo, n] = 1.0, u_min[k]
        cons[hi, k], cons[hi, n] = -1.0, -u_max[k]
    nc = m + 2 * n
    for i in range(nc):
        s = 0.0
        for k in range(n):
            s += cons[i, k] * u[k]
        cons[i, n + 1] = cons[i, n] - s
    for i in range(nc):
        r = cons[i, n + 1]
        if r > 0.0:
            for k in range(n):
                out[k] = u[k] + r * cons[i, k]
            if _kkt_feasible_nd(out, cons, nc, n, kkt_tol):
                return True
    bound = 2.0 * math.sqrt(n)
    for i in range(nc):
        ri = cons[i, n + 1]
        for j in range(i + 1, nc):
            rj = cons[j, n + 1]
            g = 0.0
            for k in range(n):
                g += cons[i, k] * cons[j, k]
            det = 1.0 - g * g
            if det <= 1e-9:
                continue
            li = (ri - g * rj) / det
            lj = (rj - g * ri) / det
            pre = -kkt_tol * (1.0 + bound * (abs(li) + abs(lj)))
            if 2.0 * li < pre or 2.0 * lj < pre:
                continue
            s_abs = 0.0
            for k in range(n):
                out[k] = u[k] + li * cons[i, k] + lj * cons[j, k]
                s_abs += abs(2.0 * (out[k] - u[k]))
            scale = kkt_tol * (1.0 + s_abs)
            if (2.0 * li >= -scale and 2.0 * lj >= -scale
                    and _kkt_feasible_nd(out, cons, nc, n, kkt_tol)):
                return True
    return False


@njit(cache=True)
def _kkt_feasible_nd(p, cons, nc, n, kkt_tol):
    for k in range(n):
        if not math.isfinite(p[k]):
            return False
    for i in range(nc):
        s = 0.0
        sa = 0.0
        for k in range(n):
            t = cons[i, k] * p[k]
            s += t
            sa += abs(t)
        d = cons[i, n]
        if not s >= d - kkt_tol * (1.0 + abs(d) + sa):
            return False
    return True


@njit(cache=True, inline="always")
def _unit_row(A, b, j, n):
    """Row ``j`` scaled to a unit normal (as :func:`cbfrrt.planning.safety_filter._unit_row`):
    ``|a| = max|a_i| sqrt(sum (a_i / max|a_i|)^2)`` (no under- or overflow); rows with
    ``a = 0`` or a non-finite ``max|a_i|`` unchanged.  Every tolerance after it is on the
    normalised row, so a row's scale does not change the decision."""
    amax = 0.0
    for i in range(n):
        x = abs(A[j, i])
        if x > amax:
            amax = x
    if not (amax > 0.0 and amax < math.inf):
        return
    sq = 0.0
    for i in range(n):
        q = A[j, i] / amax
        sq += q * q
    norm = amax * math.sqrt(sq)
    for i in range(n):
        A[j, i] = A[j, i] / norm
    b[j] = b[j] / norm


@njit(cache=True)
def _interval_exact(u, A, b, m, u_min, u_max, tols, out):
    """One input with ``closed``: the interval of :func:`qp_exact` (SKIP, CLOSED or
    INFEASIBLE, always decided)."""
    w, w_min, w_max = u[0], u_min[0], u_max[0]
    skip = w_min <= w <= w_max
    if skip:
        for j in range(m):
            if not b[j] - A[j, 0] * w <= tols[0] * abs(A[j, 0]):
                skip = False
                break
    if skip:
        return QP_SKIP
    lo, hi = w_min, w_max
    for j in range(m):
        lo, hi = _tighten(A[j, 0], b[j], lo, hi)
    if lo > hi + tols[4] * (1.0 + abs(hi)):
        out[0] = min(max(w, w_min), w_max)
        return QP_INFEASIBLE
    out[0] = min(max(w, lo), hi) if lo <= hi else 0.5 * (lo + hi)
    return QP_CLOSED


@njit(cache=True)
def _compact_rows(A, b, m, n):
    """Drop the rows that can never be active (``a = 0``, ``b <= 0``), scale the others to
    unit normals (:func:`_unit_row`), in place; the number kept."""
    r = 0
    for j in range(m):
        keep = b[j] > 0.0
        if not keep:
            for i in range(n):
                if A[j, i] != 0.0:
                    keep = True
                    break
        if keep:
            if r != j:
                for i in range(n):
                    A[r, i] = A[j, i]
                b[r] = b[j]
            _unit_row(A, b, r, n)
            r += 1
    return r


@njit(cache=True)
def _violations(u, A, b, m, viol):
    """``viol[j] = b_j - a_j u`` and their maximum (NaN: a NaN row, the rest not filled)."""
    n = u.shape[0]
    vmax = -math.inf
    for j in range(m):
        s = 0.0
        for i in range(n):
            s += A[j, i] * u[i]
        v = b[j] - s
        if v != v:
            return v
        viol[j] = v
        if v > vmax:
            vmax = v
    return vmax


@njit(cache=True)
def _projection_exact(u, A, b, m, u_min, u_max, proj_tol, viol, out):
    """The projection onto the most violated row into ``out``; True if it is feasible
    (every row within ``proj_tol (1 + |b_j|)``, the box exactly)."""
    n = u.shape[0]
    best, jb, sq_j = -math.inf, -1, 0.0
    for j in range(m):
        v = viol[j]
        if v <= 0.0:
            continue
        sq = 0.0
        for i in range(n):
            sq += A[j, i] * A[j, i]
        score = v / math.sqrt(sq if sq > 1e-300 else 1e-300)
        if score > best:
            best, jb, sq_j = score, j, sq
    if not (jb >= 0 and sq_j > 1e-24):
        return False
    c = viol[jb] / sq_j
    for i in range(n):
        out[i] = u[i] + c * A[jb, i]
    tol = proj_tol * (1.0 + abs(b[jb]))
    for i in range(n):
        if not (u_min[i] <= out[i] <= u_max[i]):
            return False
    for j in range(m):
        s = 0.0
        for i in range(n):
            s += A[j, i] * out[i]
        if not s >= b[j] - tol:
            return False
    return True


@njit(cache=True)
def qp_exact(u, A, b, m, u_min, u_max, closed, tols, cons, viol, out):
    """The safety filter's decision for ``A[:m] u >= b[:m]`` and the box, without a solver.

    :meth:`cbfrrt.planning.safety_filter.SafetyFilter.solve` step by step: one input with
    ``closed``: the interval (:func:`_interval_exact`: SKIP, CLOSED or INFEASIBLE, always
    decided); otherwise the rows that can never be active (``a = 0``, ``b <= 0``) are
    dropped (``A``, ``b`` and ``m`` compacted in place, :func:`_compact_rows`; returned),
    then the skip test, and with ``closed`` the projection onto the most violated row
    (:func:`_projection_exact`) and, for at most ``tols[3]`` rows, the enumeration of
    active sets of one or two constraints (rows or box faces).  Anything else: FALLBACK.
    Kept rows are scaled to unit normals in place (:func:`_unit_row`) before any test.
    ``cons``: ``m + 2 n`` rows of ``n + 2`` (at least 3) columns.
    ``tols``: FEAS_TOL, PROJ_TOL, KKT_TOL, KKT_2D_MAX_ROWS, POINT_TOL.
    Returns ``(code, m)``; ``out`` holds the answer of CLOSED and INFEASIBLE.
    """
    n = u.shape[0]
    if n == 1 and closed:
        return _interval_exact(u, A, b, m, u_min, u_max, tols, out), m
    in_box = True
    for i in range(n):
        if not (u_min[i] <= u[i] <= u_max[i]):
            in_box = False
    m = _compact_rows(A, b, m, n)
    vmax = _violations(u, A, b, m, viol)
    if vmax != vmax:
        return QP_FALLBACK, m
    if in_box and (m == 0 or vmax <= tols[0]):
        return QP_SKIP, m
    if not (closed and in_box):
        return QP_FALLBACK, m
    if _projection_exact(u, A, b, m, u_min, u_max, tols[1], viol, out):
        return QP_CLOSED, m
    if m <= tols[3]:
        if n == 2:
            found = _kkt_2d(u[0], u[1], A, b, m, u_min[0], u_min[1], u_max[0], u_max[1],
                            tols[2], cons, out)
        else:
            found = _kkt_pairs(u, A, b, m, u_min, u_max, tols[2], cons, out)
        if found:
            return QP_CLOSED, m
    return QP_FALLBACK, m


@njit(cache=True)
def lookahead_rows(pose, l, t, discs, A, b, h):
    """Rows of the disc barrier (``discs`` a :class:`MovingDiscs`) at the look-ahead point
    ``p_l = p + l e(psi)``, ``pose = (x, y, cos psi, sin psi)``, in the inputs
    ``w = (v, l omega)``: ``p_l' = R(psi) w``, so row ``j`` is ``(R(psi)^T a_j) w >= b_j``
    with ``d = p_l - c_j(t)``, ``a_j = 2 d``, ``b_j = 2 d . c_j' - k h_j``,
    ``h_j = |d|^2 - R_j^2`` (into ``A (M, 2)``, ``b``, ``h``).  The arithmetic of
    :class:`cbfrrt.control.lookahead_filter.LookaheadSafetyFilter`'s reference."""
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
    (:class:`cbfrrt.control.lookahead_filter.LookaheadSafetyFilter`): :func:`lookahead_rows`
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


@njit(cache=True)
def _path_state(t, pt, px, lo, hi):
    """Centre and velocity at ``t`` of a disc on the polyline ``pt[lo:hi]``, ``px[lo:hi]``:
    ``np.interp`` per coordinate and the segment slope (``PathDiscs.state_batch``)."""
    n = hi - lo
    vx = vy = 0.0
    if n == 1 or t < pt[lo]:
        return px[lo, 0], px[lo, 1], vx, vy
    if t > pt[hi - 1]:
        return px[hi - 1, 0], px[hi - 1, 1], vx, vy
    # j: the last sample with pt[j] <= t (searchsorted side="right" - 1)
    a, c = lo, hi
    while c - a > 1:
        mid = (a + c) // 2
        if pt[mid] <= t:
            a = mid
        else:
            c = mid
    j = a
    if j == hi - 1:
        return px[j, 0], px[j, 1], vx, vy
    dt = pt[j + 1] - pt[j]
    sx = (px[j + 1, 0] - px[j, 0]) / dt
    sy = (px[j + 1, 1] - px[j, 1]) / dt
    if pt[j] == t:
        return px[j, 0], px[j, 1], sx, sy
    cx = sx * (t - pt[j]) + px[j, 0]
    if cx != cx:
        cx = sx * (t - pt[j + 1]) + px[j + 1, 0]
        if cx != cx and px[j, 0] == px[j + 1, 0]:
            cx = px[j, 0]
    cy = sy * (t - pt[j]) + px[j, 1]
    if cy != cy:
        cy = sy * (t - pt[j + 1]) + px[j + 1, 1]
        if cy != cy and px[j, 1] == px[j + 1, 1]:
            cy = px[j, 1]
    return cx, cy, sx, sy


@njit(cache=True, inline="always")
def _disc_row(kind, j, dx, dy, vx, vy, r2, gains, head, A, b, hb):
    """Row ``j`` of a disc at offset ``d = p - c(t)`` moving at ``(vx, vy)``; its ``h``
    into ``hb[j]``.  ``gains``: the disc barrier's; ``head``: ``(ex, ey, c, s, g)`` of the
    unicycle (``v e``, ``cos th``, ``sin th``, ``2 v``)."""
    h = (dx * dx + dy * dy) - r2
    hb[j] = h
    if kind == 1:
        ex, ey, c, s, g = head
        k1, k2 = gains[0], gains[1]
        wx, wy = ex - vx, ey - vy
        hd = 2.0 * (dx * wx + dy * wy)
        drift2 = 2.0 * (wx * wx + wy * wy)
        A[j, 0] = g * (dx * -s + dy * c)
        b[j] = -(drift2 + k2 * hd + k1 * h)
    else:
        kk = gains[0]
        A[j, 0] = 2.0 * dx
        A[j, 1] = 2.0 * dy
        b[j] = 2.0 * (dx * vx + dy * vy) - kk * h


@njit(cache=True, inline="always")
def _box_rows(kind, m, px, py, v, c, s, box, A, b, hb):
    """The four rows of the state bounds from row ``m``: ``BoxBarrier`` (``kind`` 0) or
    ``UnicycleBoxECBF`` (``kind`` 1, speed ``v``, heading ``(c, s)``)."""
    lx, ly, hx, hy = box.lo[0], box.lo[1], box.hi[0], box.hi[1]
    hb[m], hb[m + 1], hb[m + 2], hb[m + 3] = px - lx, py - ly, hx - px, hy - py
    if kind == 1:
        bk1, bk2 = box.gains[0], box.gains[1]
        cv, sv = v * c, v * s
        A[m, 0], A[m + 1, 0], A[m + 2, 0], A[m + 3, 0] = -sv, cv, sv, -cv
        b[m] = -(bk2 * cv + bk1 * (px - lx))
        b[m + 1] = -(bk2 * sv + bk1 * (py - ly))
        b[m + 2] = -(bk2 * -cv + bk1 * (hx - px))
        b[m + 3] = -(bk2 * -sv + bk1 * (hy - py))
    else:
        nk = -box.gains[0]
        A[m, 0], A[m, 1] = 1.0, 0.0
        A[m + 1, 0], A[m + 1, 1] = 0.0, 1.0
        A[m + 2, 0], A[m + 2, 1] = -1.0, -0.0
        A[m + 3, 0], A[m + 3, 1] = -0.0, -1.0
        b[m] = nk * (px - lx)
        b[m + 1] = nk * (py - ly)
        b[m + 2] = nk * (hx - px)
        b[m + 3] = nk * (hy - py)


@njit(cache=True, inline="always")
def planar_rows(model, x, t, discs, box, A, b, hb):
    """Rows of the disc barrier (constant-velocity discs, then path discs) and the state
    bounds at ``(x, t)``: ``DiscBarrier`` + ``BoxBarrier`` (``model.kind`` 0, single
    integrator) or ``UnicycleDiscECBF`` + ``UnicycleBoxECBF`` (``model.kind`` 1), and their
    ``h`` (``hb``, the order of ``Barrier.values``).  Returns the row count."""
    kind = model.kind
    px, py = x[0], x[1]
    M = discs.cv_c.shape[0]
    P = discs.p_r2.shape[0]
    v = c = s = 0.0
    head = (0.0, 0.0, 0.0, 0.0, 0.0)
    if kind == 1:
        v = model.par[0]
        c, s = math.cos(x[2]), math.sin(x[2])
        head = (v * c, v * s, c, s, 2.0 * v)
    cv_c, cv_v, gains = discs.cv_c, discs.cv_v, discs.gains
    for j in range(M):
        vx, vy = cv_v[j, 0], cv_v[j, 1]
        _disc_row(kind, j, px - (cv_c[j, 0] + vx * t), py - (cv_c[j, 1] + vy * t), vx, vy,
                  discs.cv_r2[j], gains, head, A, b, hb)
    for q in range(P):
        cx, cy, vx, vy = _path_state(t, discs.p_t, discs.p_x, discs.p_off[q],
                                     discs.p_off[q + 1])
        _disc_row(kind, M + q, px - cx, py - cy, vx, vy, discs.p_r2[q], gains, head, A, b, hb)
    m = M + P
    if box.present:
        _box_rows(kind, m, px, py, v, c, s, box, A, b, hb)
        m += 4
    return m


@njit(cache=True)
def _omega_ref(th, steer, gain, omega_max):
    e = ((steer - th) + math.pi) % (2.0 * math.pi) - math.pi
    return min(omega_max, max(-omega_max, gain * e))


@njit(cache=True)
def _unicycle_step(x, om, dt, v, out):
    half = 0.5 * om * dt
    y = math.pi * (half / math.pi)
    if y == 0.0:
        y = 2.220446049250313e-16
    chord = v * dt * (math.sin(y) / y)
    mid = x[2] + half
    out[0] = x[0] + chord * math.cos(mid)
    out[1] = x[1] + chord * math.sin(mid)
    out[2] = x[2] + om * dt


@njit(cache=True)
def _goal_hit(x, goal, r_goal2):
    dg = 0.0
    for i in range(goal.shape[0]):
        e = x[i] - goal[i]
        dg += e * e
    return dg <= r_goal2


@njit(cache=True, inline="always")
def _settle(code, u_ref, out, counters, last_u):
    """After :func:`qp_exact`: a decided answer is counted (:func:`_record`) and, when
    ``u_ref`` already holds, copied into ``out``."""
    if code != QP_FALLBACK:
        _record(code, counters, out, last_u)
        if code == QP_SKIP:
            for i in range(u_ref.shape[0]):
                out[i] = u_ref[i]


@njit(cache=True)
def _record(code, counters, out, last_u):
    counters[C_CALLS] += 1
    if code == QP_SKIP:
        counters[C_SKIP] += 1
    elif code == QP_CLOSED:
        counters[C_CLOSED] += 1
        for i in range(last_u.shape[0]):
            last_u[i] = out[i]
        counters[C_LAST] = 1
    elif code == QP_INFEASIBLE:
        counters[C_INFEAS] += 1
        counters[C_LAST] = 2


@njit(cache=True)
def _crossed(hb, hp, m, first):
    """Whether some row's ``h`` went from ``>= 0`` (``hp``, the previous sub-node) to
    ``< 0`` (``hb``, this one); ``hp`` becomes ``hb``.  ``first``: the edge's first node
    (its parent vertex, already in the tree): nothing to compare with.  A row already
    negative before (an unsafe start that the CBF drives back) may stay negative."""
    crossed = False
    for j in range(m):
        h = hb[j]
        if h < 0.0 and not first and not hp[j] < 0.0:
            crossed = True
        hp[j] = h
    return crossed


@njit(cache=True)
def edge_planar(model, discs, box, qp, edge, work, k, use_given):
    """Sub-steps ``k .. edge.n_sub - 1`` of one edge of a planar robot; ``work.X[k]`` is
    the state.

    ``model.kind`` 0: single integrator in the plane, ``u_ref = v_ref * steer``;
    ``model.kind`` 1: constant-speed unicycle, ``omega_ref = sat(gain * wrap(steer[0] -
    th))`` (:class:`ModelTables`).  ``use_given``: the first sub-step applies
    ``work.u_given`` (the solver's answer to the QP the previous call handed back).
    Returns ``(code, k, m)``: EDGE_* and the sub-step reached (``X[:k + 1]`` are the edge's
    states); for FALLBACK the ``m`` rows of that sub-step are ``A[:m]``, ``b[:m]`` and its
    reference ``u_ref``.

    Every sub-node's rows give its ``h`` (``hb``; ``hp`` the previous sub-node's, kept
    across calls): a sub-node where some ``h`` turns negative is not accepted, the edge
    ends before it (UNSAFE).  The sampled step can overshoot: the unicycle's exponential
    CBF holds in continuous time only, and a path disc's velocity changes inside a
    sub-step; the single integrator among constant-velocity discs and bounds cannot
    (``h`` convex: ``h(x + dt u, t + dt) >= (1 - k dt) h``) but for round-off.
    """
    # Every array out of its bundle once, here, not in the loop (measured: taking them
    # out every sub-step cost ~0.1 us of ~0.5 us).
    X, A, b, u_ref, cons, viol, out, last_u, counters, hb, hp, u_given = work
    u_min, u_max, closed, tols = qp
    n_sub, dt, t0, steer, goal, r_goal2 = edge
    kind, par = model
    n_u = u_min.shape[0]
    hit = False
    while True:
        x = X[k]
        if use_given:
            use_given = False
            for i in range(n_u):
                out[i] = u_given[i]
        else:
            t = t0 + dt * k
            if kind == 1:
                u_ref[0] = _omega_ref(x[2], steer[0], par[1], par[2])
            else:
                for i in range(n_u):
                    u_ref[i] = par[0] * steer[i]
            m = planar_rows(model, x, t, discs, box, A, b, hb)
            if _crossed(hb, hp, m, k == 0):
                return EDGE_UNSAFE, k - 1, 0
            if hit:
                return EDGE_GOAL, k, 0
            if k >= n_sub:
                return EDGE_DONE, k, 0
            code, m = qp_exact(u_ref, A, b, m, u_min, u_max, closed, tols, cons, viol, out)
            _settle(code, u_ref, out, counters, last_u)
            if code == QP_FALLBACK:
                return EDGE_FALLBACK, k, m
            if code == QP_INFEASIBLE:
                return EDGE_INFEASIBLE, k, m
        if kind == 1:
            _unicycle_step(x, out[0], dt, par[0], X[k + 1])
        else:
            for i in range(X.shape[1]):
                X[k + 1, i] = x[i] + dt * out[i]
        k += 1
        hit = _goal_hit(X[k], goal, r_goal2)


@njit(cache=True, inline="always")
def _forward(x, caps):
    """Joint poses ``caps.T``, capsule points ``caps.pts`` and their Jacobians ``caps.J``
    over the planned joints at ``x``."""
    ch, q, T, pts, J = caps.chain, caps.q, caps.T, caps.pts, caps.J
    parent, qidx, Mj, local, colslot, supp = (ch.parent, ch.qidx, ch.Mj, ch.local,
                                              ch.colslot, ch.supp)
    n_u = x.shape[0]
    for a in range(n_u):
        q[caps.dofs[a]] = x[a]
    for j in range(parent.shape[0]):
        c, s = math.cos(q[qidx[j]]), math.sin(q[qidx[j]])
        p = parent[j]
        for r in range(3):  # L = M'_j Rz(q_j), into T[j]
            m0, m1 = Mj[j, r, 0], Mj[j, r, 1]
            T[j, r, 0] = m0 * c + m1 * s
            T[j, r, 1] = m0 * -s + m1 * c
            T[j, r, 2], T[j, r, 3] = Mj[j, r, 2], Mj[j, r, 3]
        if p >= 0:  # T_j = T_p L (the last row of both is e_4)
            for cc in range(4):
                l0, l1, l2 = T[j, 0, cc], T[j, 1, cc], T[j, 2, cc]
                for r in range(3):
                    v = T[p, r, 0] * l0 + T[p, r, 1] * l1 + T[p, r, 2] * l2
                    if cc == 3:
                        v += T[p, r, 3]
                    T[j, r, cc] = v
    for r in range(ch.pt_slot.shape[0]):
        sl = ch.pt_slot[r]
        for i in range(3):
            pts[r, i] = (T[sl, i, 0] * local[r, 0] + T[sl, i, 1] * local[r, 1]
                         + T[sl, i, 2] * local[r, 2] + T[sl, i, 3])
        for a in range(n_u):
            if supp[r, a] == 0.0:
                J[r, 0, a] = J[r, 1, a] = J[r, 2, a] = 0.0
                continue
            sl = colslot[a]
            wx, wy, wz = T[sl, 0, 2], T[sl, 1, 2], T[sl, 2, 2]
            vx, vy, vz = pts[r, 0] - T[sl, 0, 3], pts[r, 1] - T[sl, 1, 3], pts[r, 2] - T[sl, 2, 3]
            J[r, 0, a] = wy * vz - wz * vy
            J[r, 1, a] = wz * vx - wx * vz
            J[r, 2, a] = wx * vy - wy * vx


@njit(cache=True)
def arm_rows(x, caps, box, A, b, hb):
    """Rows of ``CapsuleSphereBarrier`` (capsule-major, inactive rows ``A = 0``,
    ``b = -1e30``) then ``BoxBarrier`` over the planned joints ``x``, and every row's
    ``h`` (``hb``, active or not); returns the count.

    The forward pass (:func:`_forward`) is the one of
    :class:`cbfrrt.planning.arm_barriers.BatchedCapsuleKinematics`, whose tables come from the
    Pinocchio model (joint placements, axes, parents): ``T_j = T_parent (M'_j Rz(q_j))``,
    points ``T_slot p_local``, Jacobian columns ``w x (p - o)`` on the supporting joints.
    """
    n_u = x.shape[0]
    _forward(x, caps)
    pts, J, centers, rsum2 = caps.pts, caps.J, caps.centers, caps.rsum2
    act1, act2 = caps.act1, caps.act2
    L, S = act1.shape[0], act1.shape[1]
    m = 0
    nk = -caps.k
    for j in range(L):
        i0, i1 = 2 * j, 2 * j + 1
        p0x, p0y, p0z = pts[i0, 0], pts[i0, 1], pts[i0, 2]
        ex, ey, ez = pts[i1, 0] - p0x, pts[i1, 1] - p0y, pts[i1, 2] - p0z
        ee = ex * ex + ey * ey + ez * ez
        if ee < 1e-300:
            ee = 1e-300
        for i in range(S):
            wx, wy, wz = centers[i, 0] - p0x, centers[i, 1] - p0y, centers[i, 2] - p0z
            s_raw = (wx * ex + wy * ey + wz * ez) / ee
            s = 0.0 if s_raw < 0.0 else (1.0 if s_raw > 1.0 else s_raw)
            dx, dy, dz = s * ex - wx, s * ey - wy, s * ez - wz
            dist2 = dx * dx + dy * dy + dz * dz
            hb[m] = dist2 - rsum2[j, i]
            if dist2 < (act1[j, i] if s_raw == s else act2[j, i]):
                e1x, e1y, e1z = s * dx, s * dy, s * dz
                e0x, e0y, e0z = dx - e1x, dy - e1y, dz - e1z
                for a in range(n_u):
                    A[m, a] = 2.0 * (e0x * J[i0, 0, a] + e0y * J[i0, 1, a] + e0z * J[i0, 2, a]
                                     + e1x * J[i1, 0, a] + e1y * J[i1, 1, a]
                                     + e1z * J[i1, 2, a])
                b[m] = hb[m] * nk
            else:
                for a in range(n_u):
                    A[m, a] = 0.0
                b[m] = -1e30
            m += 1
    nbk = -box.gains[0]
    box_lo, box_hi = box.lo, box.hi
    for i in range(n_u):
        for a in range(n_u):
            A[m + i, a] = 1.0 if a == i else 0.0
            A[m + n_u + i, a] = -1.0 if a == i else -0.0
        hb[m + i] = x[i] - box_lo[i]
        hb[m + n_u + i] = box_hi[i] - x[i]
        b[m + i] = nbk * hb[m + i]
        b[m + n_u + i] = nbk * hb[m + n_u + i]
    return m + 2 * n_u


@njit(cache=True)
def edge_arm(model, caps, box, qp, edge, work, k, use_given):
    """:func:`edge_planar` for a joint-space single integrator ``q' = u`` among spheres
    (capsule-sphere rows with activation, joint limits: :func:`arm_rows`),
    ``u_ref = v_ref * steer``.

    The capsule-sphere ``h`` is not convex in ``q``: an Euler sub-step can overshoot
    (baxter-7dof seed 15: 20 sub-nodes down to ``h = -2.6e-4``), so the edge ends before
    a sub-node where some ``h`` turns negative (UNSAFE), as in :func:`edge_planar`."""
    X, A, b, u_ref, cons, viol, out, last_u, counters, hb, hp, u_given = work
    u_min, u_max, closed, tols = qp
    n_sub, dt, t0, steer, goal, r_goal2 = edge
    speed = model.par[0]
    n_u = u_min.shape[0]
    hit = False
    while True:
        x = X[k]
        if use_given:
            use_given = False
            for i in range(n_u):
                out[i] = u_given[i]
        else:
            for i in range(n_u):
                u_ref[i] = speed * steer[i]
            m = arm_rows(x, caps, box, A, b, hb)
            if _crossed(hb, hp, m, k == 0):
                return EDGE_UNSAFE, k - 1, 0
            if hit:
                return EDGE_GOAL, k, 0
            if k >= n_sub:
                return EDGE_DONE, k, 0
            code, m = qp_exact(u_ref, A, b, m, u_min, u_max, closed, tols, cons, viol, out)
            _settle(code, u_ref, out, counters, last_u)
            if code == QP_FALLBACK:
                return EDGE_FALLBACK, k, m
            if code == QP_INFEASIBLE:
                return EDGE_INFEASIBLE, k, m
        for i in range(n_u):
            X[k + 1, i] = x[i] + dt * out[i]
        k += 1
        hit = _goal_hit(X[k], goal, r_goal2)


@njit(cache=True)
def _tight_set(C, lo, up, lb, ub, x, tol, rows, upper_side):
    """The bounds, then rows of ``C``, within ``tol`` of a side at ``x``, in index order,
    into ``rows`` (their indices, bounds first) and ``upper_side``; their number, or -1
    when more than ``n`` are tight (degenerate)."""
    n, m = x.shape[0], C.shape[0]
    k = 0
    for i in range(n + m):
        if i < n:
            r, lower, upper = x[i], lb[i], ub[i]
        else:
            r = 0.0
            for j in range(n):
                r += C[i - n, j] * x[j]
            lower, upper = lo[i - n], up[i - n]
        if r >= upper - tol or r <= lower + tol:
            if k == n:
                return -1  # more tight rows than inputs: degenerate
            rows[k] = i
            upper_side[k] = r >= upper - tol
            k += 1
    return k


@njit(cache=True)
def _eliminate(K, sol):
    """Solve ``K[:, :-1] sol = K[:, -1]`` in place, Gaussian elimination with partial
    pivoting in index order; False on an exactly zero pivot."""
    d = K.shape[0]
    for c in range(d):  # elimination with partial pivoting
        p = c
        for r in range(c + 1, d):
            if abs(K[r, c]) > abs(K[p, c]):
                p = r
        if K[p, c] == 0.0:
            return False
        if p != c:
            for j in range(d + 1):
                K[c, j], K[p, j] = K[p, j], K[c, j]
        for r in range(c + 1, d):
            f = K[r, c] / K[c, c]
            if f != 0.0:
                for j in range(c, d + 1):
                    K[r, j] -= f * K[c, j]
    for c in range(d - 1, -1, -1):
        acc = K[c, d]
        for j in range(c + 1, d):
            acc -= K[c, j] * sol[j]
        sol[c] = acc / K[c, c]
    return True


@njit(cache=True)
def _primal_ok(C, lo, up, lb, ub, sol, tol):
    """Whether ``sol[:n]`` is finite and within ``tol`` of every bound and row."""
    n, m = lb.shape[0], C.shape[0]
    for j in range(n):
        if not math.isfinite(sol[j]):
            return False
        if sol[j] > ub[j] + tol or sol[j] < lb[j] - tol:
            return False
    for i in range(m):
        r = 0.0
        for j in range(n):
            r += C[i, j] * sol[j]
        if r > up[i] + tol or r < lo[i] - tol:
            return False
    return True


@njit(cache=True)
def polish_active_set(H, g, C, lo, up, lb, ub, x, tol, z):
    """Compiled :func:`cbfrrt.planning.safety_filter.polish` (the numpy reference, which
    takes the same decisions with the same operations): writes the minimiser on the
    active set of ``x`` (the bounds and rows within ``tol`` of a side, more than ``n``:
    False) into ``z`` and returns True, or returns False when it fails the KKT test to
    ``tol`` (multipliers ``>= -tol``, every bound and row within ``tol``) or the
    elimination meets an exactly zero pivot.  The answer is exact for the active set
    found, within ``tol`` (an absolute tolerance: see ``polish``).  Gaussian elimination
    with partial pivoting, in index order, so the answer depends only on the inputs."""
    n, m = g.shape[0], C.shape[0]
    rows = np.empty(n + m, np.int64)
    upper_side = np.empty(n + m, np.bool_)
    k = _tight_set(C, lo, up, lb, ub, x, tol, rows, upper_side)
    if k < 0:
        return False
    d = n + k
    K = np.zeros((d, d + 1))
    for i in range(n):
        for j in range(n):
            K[i, j] = H[i, j]
        K[i, d] = -g[i]
    for a in range(k):
        i = rows[a]
        for j in range(n):
            v = (1.0 if j == i else 0.0) if i < n else C[i - n, j]
            K[n + a, j] = v
            K[j, n + a] = v
        if i < n:
            K[n + a, d] = ub[i] if upper_side[a] else lb[i]
        else:
            K[n + a, d] = up[i - n] if upper_side[a] else lo[i - n]
    sol = np.empty(d)
    if not _eliminate(K, sol):
        return False
    for a in range(k):
        mu = sol[n + a] if upper_side[a] else -sol[n + a]
        if not mu >= -tol:
            return False
    if not _primal_ok(C, lo, up, lb, ub, sol, tol):
        return False
    for j in range(n):
        z[j] = sol[j]
    return True

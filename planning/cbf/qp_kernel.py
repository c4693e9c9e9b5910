"""Compiled (numba) exact forms of the safety filter's small QPs, and the active-set polish.

:func:`qp_exact` decides ``min |u - u_ref|^2 s.t. A u >= b, u_min <= u <= u_max`` by its
closed forms (skip, 1-D interval, projection, the KKT pairs); where they do not decide it
returns :data:`QP_FALLBACK` and Python calls the solver.  :func:`polish_active_set`
refines a solver's answer on its active set.  The numpy reference is
:class:`cbfrrt.planning.cbf.safety_filter.SafetyFilter`; the operations follow it term by
term (no ``fastmath``).  Pure computation, no I/O; ``cache=True`` keeps the compiled code
in ``__pycache__``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SKIPPED = 0  # w already satisfies every row (and the box)


SOLVED = 1  # w projected onto the feasible interval


INFEASIBLE = 2  # the rows leave no admissible w


@njit(cache=True, inline="always")
def tighten(a, b, lo, hi):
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


QP_SKIP = 0


QP_CLOSED = 1


QP_INFEASIBLE = 2


QP_FALLBACK = 3


@njit(cache=True)
def _kkt_2d(u0, u1, A, b, m, lo0, lo1, hi0, hi1, kkt_tol, cons, out):
    """:meth:`cbfrrt.planning.cbf.safety_filter.SafetyFilter.kkt_2d` on ``m`` rows; True if found."""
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
def kkt_pairs(u, A, b, m, u_min, u_max, kkt_tol, cons, out):
    """:meth:`cbfrrt.planning.cbf.safety_filter.SafetyFilter.kkt_pairs` (three or more inputs) on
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
def unit_row(A, b, j, n):
    """Row ``j`` scaled to a unit normal (as :func:`cbfrrt.planning.cbf.safety_filter._unit_row`):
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
        lo, hi = tighten(A[j, 0], b[j], lo, hi)
    if lo > hi + tols[4] * (1.0 + abs(hi)):
        out[0] = min(max(w, w_min), w_max)
        return QP_INFEASIBLE
    out[0] = min(max(w, lo), hi) if lo <= hi else 0.5 * (lo + hi)
    return QP_CLOSED


@njit(cache=True)
def _compact_rows(A, b, m, n):
    """Drop the rows that can never be active (``a = 0``, ``b <= 0``), scale the others to
    unit normals (:func:`unit_row`), in place; the number kept."""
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
            unit_row(A, b, r, n)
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

    :meth:`cbfrrt.planning.cbf.safety_filter.SafetyFilter.solve` step by step: one input with
    ``closed``: the interval (:func:`_interval_exact`: SKIP, CLOSED or INFEASIBLE, always
    decided); otherwise the rows that can never be active (``a = 0``, ``b <= 0``) are
    dropped (``A``, ``b`` and ``m`` compacted in place, :func:`_compact_rows`; returned),
    then the skip test, and with ``closed`` the projection onto the most violated row
    (:func:`_projection_exact`) and, for at most ``tols[3]`` rows, the enumeration of
    active sets of one or two constraints (rows or box faces).  Anything else: FALLBACK.
    Kept rows are scaled to unit normals in place (:func:`unit_row`) before any test.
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
            found = kkt_pairs(u, A, b, m, u_min, u_max, tols[2], cons, out)
        if found:
            return QP_CLOSED, m
    return QP_FALLBACK, m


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
    """Compiled :func:`cbfrrt.planning.cbf.safety_filter.polish` (the numpy reference, which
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

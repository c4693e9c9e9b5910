"""Compiled dense QP solver for the CBF-MPC's small QPs (numba): a dual active-set method.

``min 1/2 z^T H z + g^T z`` subject to ``lo <= C z <= up`` (``up >= INF_ROW``: one-sided)
and the box ``lb <= z <= ub``, ``H`` positive definite (its inverse given).  The MPC's
problems have ``2N = 6`` variables and a few rows; a general solver's set-up costs more
than the whole solve (ProxSuite ~100 us a call in the closed loop, this ~2-5 us).

The method is Goldfarb and Idnani's (Math. Programming 27, 1983): start from the
unconstrained minimiser ``-H^{-1} g`` (dual feasible), add the most violated constraint,
step along the primal direction ``z = H^{-1} n_p - H^{-1} N r`` and the dual direction
``r = (N^T H^{-1} N)^{-1} N^T H^{-1} n_p`` (``N`` the active normals), dropping an active
constraint whose multiplier reaches zero first (a partial step); when ``z = 0`` the new
normal lies in the span of the active ones and, with no multiplier to drop, the problem
is infeasible.  Each iteration solves the small ``k x k`` system afresh (Cholesky, ``k <=
n``): no factor updates to drift.  Plain loops in index order, no ``fastmath``: the same
inputs give the same bits.  The answer then goes through the active-set polish
(:func:`cbfrrt.planning.cbf.qp_kernel.polish_active_set`), as ProxSuite's does, so the
accepted answer is the exact minimiser on the active set whichever solver found it.

The references it is tested against are ProxSuite and DAQP
(``tests/control/test_mpc_qp.py``).  Pure computation, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

QP_SOLVED = 0
QP_INFEASIBLE = 1
QP_NOT_CONVERGED = 2  # iteration limit, or active normals numerically dependent

INF_BOUND = 1e20  # a row bound at or beyond this is absent (ProxQP's infinity)
VIOLATION_TOL = 1e-12  # a constraint violated by less than this counts as satisfied
ZERO_STEP = 1e-12  # |z^T n_p| below this times |n_p^T H^{-1} n_p|: n_p is in the span


@njit(cache=True)
def _constraints(C, lo, up, lb, ub, Nm, bv):
    """The inequalities ``Nm[j] . z >= bv[j]``: box lower, box upper, then each row's finite
    sides; returns their number."""
    n, m = lb.shape[0], C.shape[0]
    nc = 0
    for i in range(n):
        for q in range(n):
            Nm[nc, q] = 0.0
            Nm[nc + 1, q] = 0.0
        Nm[nc, i], bv[nc] = 1.0, lb[i]
        Nm[nc + 1, i], bv[nc + 1] = -1.0, -ub[i]
        nc += 2
    for r in range(m):
        if lo[r] > -INF_BOUND:
            for q in range(n):
                Nm[nc, q] = C[r, q]
            bv[nc] = lo[r]
            nc += 1
        if up[r] < INF_BOUND:
            for q in range(n):
                Nm[nc, q] = -C[r, q]
            bv[nc] = -up[r]
            nc += 1
    return nc


@njit(cache=True)
def _directions(Hinv, Nm, active, k, p, W, Mk, v, r, z):
    """``v = H^{-1} n_p``, the dual direction ``r (k,)`` and primal direction ``z (n,)``;
    False when ``N^T H^{-1} N`` is not numerically positive definite."""
    n = v.shape[0]
    for a in range(n):
        acc = 0.0
        for q in range(n):
            acc += Hinv[a, q] * Nm[p, q]
        v[a] = acc
    for c in range(k):
        j = active[c]
        for a in range(n):
            acc = 0.0
            for q in range(n):
                acc += Hinv[a, q] * Nm[j, q]
            W[a, c] = acc
    # Mk = N^T W (k x k) and the right-hand side N^T v, then Cholesky in place
    for c in range(k):
        j = active[c]
        for d in range(k):
            acc = 0.0
            for q in range(n):
                acc += Nm[j, q] * W[q, d]
            Mk[c, d] = acc
        acc = 0.0
        for q in range(n):
            acc += Nm[j, q] * v[q]
        r[c] = acc
    for c in range(k):
        s = Mk[c, c]
        for e in range(c):
            s -= Mk[c, e] * Mk[c, e]
        if not s > 1e-14 * (1.0 + abs(Mk[c, c])):
            return False
        Mk[c, c] = math.sqrt(s)
        for d in range(c + 1, k):
            s2 = Mk[d, c]
            for e in range(c):
                s2 -= Mk[d, e] * Mk[c, e]
            Mk[d, c] = s2 / Mk[c, c]
    for c in range(k):  # forward, then backward substitution
        s = r[c]
        for e in range(c):
            s -= Mk[c, e] * r[e]
        r[c] = s / Mk[c, c]
    for c in range(k - 1, -1, -1):
        s = r[c]
        for e in range(c + 1, k):
            s -= Mk[e, c] * r[e]
        r[c] = s / Mk[c, c]
    for a in range(n):
        acc = v[a]
        for c in range(k):
            acc -= W[a, c] * r[c]
        z[a] = acc
    return True


@njit(cache=True)
def _residual(Nm, bv, j, x):
    s = 0.0
    for q in range(x.shape[0]):
        s += Nm[j, q] * x[q]
    return s - bv[j]


@njit(cache=True)
def _drop(active, lam, k, c, in_act):
    """Remove active constraint number ``c`` (order kept); returns the new count."""
    in_act[active[c]] = False
    for e in range(c, k - 1):
        active[e] = active[e + 1]
        lam[e] = lam[e + 1]
    return k - 1


@njit(cache=True)
def dual_active_set(Hinv, g, C, lo, up, lb, ub, max_iter, x):
    """Solve the QP of the module docstring into ``x (n,)``; returns :data:`QP_SOLVED`,
    :data:`QP_INFEASIBLE` or :data:`QP_NOT_CONVERGED` (``max_iter`` adds and drops)."""
    n, m = g.shape[0], C.shape[0]
    nc_max = 2 * n + 2 * m
    Nm, bv = np.empty((nc_max, n)), np.empty(nc_max)
    nc = _constraints(C, lo, up, lb, ub, Nm, bv)
    in_act = np.zeros(nc, np.bool_)
    active, lam = np.empty(n, np.int64), np.empty(n)
    W, Mk = np.empty((n, n)), np.empty((n, n))
    v, r, z = np.empty(n), np.empty(n), np.empty(n)
    for a in range(n):
        acc = 0.0
        for q in range(n):
            acc += Hinv[a, q] * g[q]
        x[a] = -acc
    k = 0
    it = 0
    while True:
        p, worst = -1, -VIOLATION_TOL
        for j in range(nc):
            if not in_act[j]:
                s = _residual(Nm, bv, j, x)
                if s < worst:
                    p, worst = j, s
        if p < 0:
            return QP_SOLVED
        lam_p = 0.0
        while True:  # steps until p is active (full step) or the problem is infeasible
            it += 1
            if it > max_iter or not _directions(Hinv, Nm, active, k, p, W, Mk, v, r, z):
                return QP_NOT_CONVERGED
            t1, drop = math.inf, -1
            for c in range(k):
                if r[c] > 0.0 and lam[c] / r[c] < t1:
                    t1, drop = lam[c] / r[c], c
            zn, vn = 0.0, 0.0
            for q in range(n):
                zn += z[q] * Nm[p, q]
                vn += v[q] * Nm[p, q]
            if zn <= ZERO_STEP * vn:  # n_p in the span of the active normals
                if drop < 0:
                    return QP_INFEASIBLE
                for c in range(k):
                    lam[c] -= t1 * r[c]
                lam_p += t1
                k = _drop(active, lam, k, drop, in_act)
                continue
            t2 = -_residual(Nm, bv, p, x) / zn
            t = min(t1, t2)
            for q in range(n):
                x[q] += t * z[q]
            for c in range(k):
                lam[c] -= t * r[c]
            lam_p += t
            if t2 <= t1:
                if k == n:  # cannot happen for independent normals: z would be 0
                    return QP_NOT_CONVERGED
                active[k], lam[k] = p, lam_p
                in_act[p] = True
                k += 1
                break
            k = _drop(active, lam, k, drop, in_act)

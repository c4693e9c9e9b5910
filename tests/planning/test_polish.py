"""The active-set polish: the numpy reference (:func:`cbfrrt.planning.cbf.safety_filter.polish`)
and the compiled kernel (:func:`cbfrrt.planning.cbf.qp_kernel.polish_active_set`) take the same
decision and return the same bits, degenerate QPs included (duplicate, scaled and negated
rows, near-parallel rows, thin slabs, degenerate vertices, QPs infeasible by less than the
tolerance).  Seeded generators: each instance is built around a point ``x`` that is a KKT
point of a chosen active set (``g = -H x + A_S' y``, ``y >= 0``), then made degenerate."""

from __future__ import annotations

import numpy as np
import pytest

from cbfrrt.planning.cbf.qp_kernel import polish_active_set
from cbfrrt.planning.cbf.safety_filter import polish

TOL = 1e-6  # the safety filter's polish tolerance at its default eps (max(1e3 eps, 1e-7))
BIG = 1e20  # an absent upper side, as the filter passes it
KINDS = ("generic", "duplicate", "near_parallel", "thin_slab", "vertex", "infeasible")


def _kkt_instance(rng, n, m):
    """A QP whose minimiser is ``x``: rows ``S`` tight at ``x`` with multipliers ``y >= 0``,
    the others slack (some by less than the tolerance)."""
    L = rng.normal(size=(n, n))
    H = 2.0 * np.eye(n) if rng.random() < 0.5 else L @ L.T + 0.5 * np.eye(n)
    C = rng.normal(size=(m, n))
    x = rng.uniform(-1.0, 1.0, size=n)
    r = C @ x
    S = rng.choice(m, size=int(rng.integers(0, min(n, m) + 1)), replace=False)
    slack = np.where(rng.random(m) < 0.3, rng.uniform(0.0, 2.0 * TOL, m), rng.uniform(0.1, 1.0, m))
    slack[S] = 0.0
    lo, up = r - slack, np.full(m, BIG)
    y = np.zeros(m)
    y[S] = rng.uniform(0.0, 2.0, len(S))
    g = C.T @ y - H @ x  # stationarity: H x + g = C' y, y >= 0 on lower sides
    lb, ub = -2.0 * np.ones(n), 2.0 * np.ones(n)
    return H, g, C, lo, up, lb, ub, x


def _degenerate(rng, kind, n, m):
    H, g, C, lo, up, lb, ub, x = _kkt_instance(rng, n, m)
    r = C @ x
    if kind == "duplicate":  # row 0 again, scaled, maybe negated (then as an upper side)
        s = rng.choice([1.0, 2.0, 0.5, -1.0, -3.0])
        row, val = s * C[0], s * r[0]
        lo_new, up_new = (val, BIG) if s > 0 else (-BIG, val)
        C, lo, up = np.vstack([C, row]), np.append(lo, lo_new), np.append(up, up_new)
    elif kind == "near_parallel":  # row 0 turned by about 1e-9 .. 1e-6
        row = C[0] + rng.normal(scale=10.0 ** rng.uniform(-9, -6), size=n)
        C, lo, up = np.vstack([C, row]), np.append(lo, row @ x), np.append(up, BIG)
    elif kind == "thin_slab":  # lo <= c x <= lo + w, w below and around the tolerance
        j = int(rng.integers(m))
        up[j] = lo[j] + rng.uniform(0.0, 3.0 * TOL)
    elif kind == "vertex":  # a row through x that combines the others: n + 1 tight rows
        w = rng.normal(size=m)
        row = w @ C
        C, lo, up = np.vstack([C, row]), np.append(lo, row @ x), np.append(up, BIG)
        lo[:m] = np.minimum(lo[:m], r)  # every base row tight at x
        lo[: min(n, m)] = r[: min(n, m)]
    elif kind == "infeasible":  # row 0 >= r0 and (a copy of it) <= r0 - e, e < the tolerance
        e = rng.uniform(1e-8, 0.9 * TOL)
        s = rng.choice([1.0, 2.0])
        C = np.vstack([C, s * C[0]])
        lo, up = np.append(lo, -BIG), np.append(up, s * (r[0] - e))
        lo[0] = r[0]
    if rng.random() < 0.5:
        x = x + rng.normal(scale=10.0 ** rng.uniform(-12, -7), size=n)  # a solver's last bits
    return H, g, C, lo, up, lb, ub, x


def _both(H, g, C, lo, up, lb, ub, x, tol=TOL):
    z = np.empty(len(g))
    ok = polish_active_set(H, g, C, lo, up, lb, ub, x, tol, z)
    return ok, z, polish(H, g, C, lo, up, lb, ub, x, tol)


@pytest.mark.parametrize("kind", KINDS)
def test_reference_decides_as_the_kernel(kind):
    """On 300 instances of each kind the reference accepts exactly where the kernel does,
    with the same bits; both outcomes occur (the instances are not all trivial)."""
    rng = np.random.default_rng(KINDS.index(kind))
    accepted = refused = 0
    for _ in range(300):
        n = int(rng.integers(2, 5))
        inst = _degenerate(rng, kind, n, int(rng.integers(1, n + 3)))
        ok, z, ref = _both(*inst)
        assert ok == (ref is not None), f"{kind}: kernel {ok}, reference {ref}"
        if ok:
            assert np.array_equal(z, ref), f"{kind}: {z} != {ref}"
            accepted += 1
        else:
            refused += 1
    if kind == "infeasible":  # duplicate rows, both tight: a singular system, refused
        assert accepted == 0, accepted
    else:
        assert accepted >= 20 and refused >= 20, (kind, accepted, refused)


def test_a_duplicate_row_infeasible_by_less_than_tol_is_refused():
    """``z0 >= 1`` and ``2 z0 <= 2 - 2.4e-7`` (the same row, scaled: infeasible by 1.2e-7),
    both tight at ``x``: the KKT matrix is singular, its elimination meets an exactly zero
    pivot, and both refuse.  (On the ``infeasible`` instances above the former reference,
    LAPACK's LU, found round-off pivots and accepted 15 of 300, violating a row by up to
    9e-7; the kernel refuses them all.)"""
    H, g = 2.0 * np.eye(2), np.array([-2.0, 0.0])
    C = np.array([[1.0, 0.0], [2.0, 0.0]])
    lo, up = np.array([1.0, -BIG]), np.array([BIG, 2.0 - 2.4e-7])
    lb, ub = -5.0 * np.ones(2), 5.0 * np.ones(2)
    ok, _, ref = _both(H, g, C, lo, up, lb, ub, np.array([1.0 - 0.6e-7, 0.0]))
    assert not ok and ref is None


def test_the_answer_is_the_kkt_point_of_its_active_set_within_tol():
    """On generic instances the polished answer is the constructed minimiser, within the
    tolerance (rows with slack below it are forced to equality), not exactly."""
    rng = np.random.default_rng(11)
    worst, accepted = 0.0, 0
    for _ in range(200):
        H, g, C, lo, up, lb, ub, x = _kkt_instance(rng, 3, 4)
        z = polish(H, g, C, lo, up, lb, ub, x, TOL)
        if z is not None:  # refused: more than n tight rows, or a wrong-signed forced one
            accepted += 1
            worst = max(worst, float(np.max(np.abs(z - x))))
    assert accepted >= 150, accepted
    assert worst < 10 * TOL, worst

"""Compiled (numba) clearance kernels of :class:`cbfrrt.sim.mobile.scene.MobileScene`.  Pure computation.

:func:`planar_clearances` is what the closed loop reports for mobile robots
(:class:`cbfrrt.sim.monitors.MobileMonitor`): per robot, the smallest *planar signed distance*
between its chassis footprint and any obstacle's, and any other robot's.  A footprint is
the vertical projection of a MuJoCo cylinder geom, posed as MuJoCo has it (``geom_xpos``,
``geom_xmat``, ``geom_size``), never a planner's barrier.  Why planar: MuJoCo's
``mj_geomDistance`` of two overlapping cylinders is the smallest separating translation in
3-D, for a chassis deep inside a tall cylinder the vertical one (push it through the
floor), so it under-reports how deep a planar robot is in an obstacle.

The figure of a pair of geoms ``a``, ``b`` (centre offset ``D``, horizontal unit ``u``):

- footprint signed distance ``sd = max_u  D.u - rho_a(u) - rho_b(u)``, where
  ``rho(u) = r |u x n| + h |u.n|`` is the support of a cylinder (radius ``r``,
  half-height ``h``, axis ``n``) about its centre; the footprint is an ellipse plus a
  segment, a disc when the axis is vertical.  Negative: the depth of the overlap in the
  plane (the shortest horizontal translation that separates the footprints);
- upright pairs (every obstacle, a chassis not tilted): ``sd = |D|_xy - r_a - r_b``;
- a pair that does not overlap in height (``|z_a - z_b| >= zeta_a + zeta_b``, ``zeta`` the
  half vertical extent) is not in contact: its figure is ``hypot(max(sd, 0), gap_z) >= 0``,
  the 3-D distance of the two upright cylinders (a lower bound when tilted).

For a chassis whose height lies within the obstacle's (always so here: 0.3 m obstacles), the
footprint distance of separated geoms *is* the 3-D distance, so the figure equals
``mj_geomDistance`` there (``tests/sim/test_clearance.py``).  The maximum over ``u`` is exact
(to ~1e-12 m) for upright pairs, and for tilted ones wherever the search window is provably
concave (:func:`footprint_distance`); otherwise (a chassis tipped far over, or two robots
whose centres nearly coincide) it is the best of a cell-wise search: a lower bound, so a
clearance is never over-reported.  Every figure is at most MuJoCo's 3-D distance, so the
contact screen (``MobileScene.contact_screen_m``) stays valid on it.

:func:`pair_lower_bounds` screens the 3-D queries of ``MobileScene.min_clearances``: a
pair's distance is at least ``|c_1 - c_2|_xy - rbound_1 - rbound_2`` (each geom lies in its
bounding sphere); it sorts each robot's obstacles by these bounds so that only pairs that
can still be the closest are measured with ``mj_geomDistance``.

The numpy reference of :func:`planar_clearances`, every pair by brute force, is
:func:`cbfrrt.sim.monitors.planar_clearances_reference`; the tests compare the two.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from cbfrrt.control.mobile.neighbours import cell_of, grid, ring_points

FLAT = 1e-12  # [m] bounds this close: the centre-line value is the footprint distance
REFINE = 60  # golden-section steps (the bracket shrinks by 0.618**60 ~ 3e-13)
CELLS = 16  # cells of the search window where it is not provably concave
_GOLD = (math.sqrt(5.0) - 1.0) / 2.0


@njit(cache=True)
def _support(ux, uy, s):
    """Support of a cylinder's footprint about its centre in the horizontal unit ``u``
    (``sqrt(1 - (u.n)^2) = |u x n|``, which keeps its precision near ``u = n``); ``s``:
    :func:`_shape`.  An exactly vertical axis (``n = (0, 0, +-1)``) gives ``r`` itself:
    the general formula's value there bit for bit (``hypot(1, 0) = 1``, ``h 0 = 0``),
    without its ``hypot``."""
    if s[6]:
        return s[3]
    return s[3] * math.hypot(s[2], ux * s[1] - uy * s[0]) + s[4] * abs(ux * s[0] + uy * s[1])


@njit(cache=True)
def _gap(phi, dx, dy, ga, gb):
    """Separation of the two footprints along the horizontal direction at angle ``phi``;
    ``ga``, ``gb``: :func:`_shape` of each cylinder."""
    ux, uy = math.cos(phi), math.sin(phi)
    return ux * dx + uy * dy - _support(ux, uy, ga) - _support(ux, uy, gb)


@njit(cache=True)
def _shape(xmat, size, g):
    """``(nx, ny, nz, r, h, tilt, vertical)``: the axis, radius, half-height, ``|n_xy|``
    (the sine of the tilt) of cylinder geom ``g``, and whether the axis is exactly
    vertical with a finite half-height (:func:`_support`'s shortcut)."""
    nx, ny, nz = xmat[g, 2], xmat[g, 5], xmat[g, 8]
    vertical = nx == 0.0 and ny == 0.0 and abs(nz) == 1.0 and math.isfinite(size[g, 1])
    return nx, ny, nz, size[g, 0], size[g, 1], math.hypot(nx, ny), vertical


@njit(cache=True)
def _min_support(s):
    """Smallest horizontal support of a footprint (concave in ``u.n``: at an end)."""
    return min(s[3], s[3] * abs(s[2]) + s[4] * s[5])


@njit(cache=True)
def _bend(s):
    """Bound on ``-rho''`` (``rho`` minus the smallest radius of curvature ``r cos^2``)."""
    return s[3] * s[5] * s[5] + s[4] * s[5]


@njit(cache=True)
def _golden(lo, hi, dx, dy, ga, gb):
    """Largest ``_gap`` a golden-section search finds on ``[lo, hi]`` (the maximum when the
    function is unimodal there)."""
    c, d = hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo)
    fc, fd = _gap(c, dx, dy, ga, gb), _gap(d, dx, dy, ga, gb)
    best = max(fc, fd)
    for _ in range(REFINE):
        if fc >= fd:
            hi, d, fd = d, c, fc
            c = hi - _GOLD * (hi - lo)
            fc = _gap(c, dx, dy, ga, gb)
        else:
            lo, c, fc = c, d, fd
            d = lo + _GOLD * (hi - lo)
            fd = _gap(d, dx, dy, ga, gb)
        best = max(best, fc, fd)
    return best


@njit(cache=True)
def footprint_distance(xpos, xmat, size, a, b):
    """Planar signed distance [m] between the footprints of cylinder geoms ``a`` and ``b``.

    The centre line gives ``lo <= sd``, the smallest supports ``sd <= hi``; equal bounds
    (upright pairs) end here.  Otherwise the maximiser lies where ``|D| cos(phi - phi_D) -
    min rho_a - min rho_b >= lo``, a window of half-width ``w`` about the centre line, on
    which the separation is concave when ``|D| cos w`` exceeds the bends of both supports:
    one golden-section search; else the best of :data:`CELLS` searches.
    """
    dx, dy = xpos[b, 0] - xpos[a, 0], xpos[b, 1] - xpos[a, 1]
    ga, gb = _shape(xmat, size, a), _shape(xmat, size, b)
    dist, phi0 = math.hypot(dx, dy), math.atan2(dy, dx)
    lo = _gap(phi0, dx, dy, ga, gb)
    slack = lo - dist + _min_support(ga) + _min_support(gb)  # lo - hi <= 0
    if -slack <= FLAT:
        return lo
    w = math.pi if -slack >= 2.0 * dist else 2.0 * math.asin(math.sqrt(-slack / (2.0 * dist)))
    w = min(math.pi, w * (1.0 + 1e-9) + 1e-12)
    if w < 0.5 * math.pi and dist * math.cos(w) >= _bend(ga) + _bend(gb):
        return max(lo, _golden(phi0 - w, phi0 + w, dx, dy, ga, gb))
    best, cell = lo, 2.0 * w / CELLS
    for k in range(CELLS):
        start = phi0 - w + k * cell
        best = max(best, _golden(start, start + cell, dx, dy, ga, gb))
    return best


@njit(cache=True)
def _vertical_gap(xpos, xmat, size, a, b):
    """``|z_a - z_b|`` minus both half vertical extents (negative: they overlap in height)."""
    return abs(xpos[a, 2] - xpos[b, 2]) - _half_height(xmat, size, a) - _half_height(xmat, size, b)


@njit(cache=True)
def _half_height(xmat, size, g):
    """Half the vertical extent of cylinder geom ``g`` (its support along z)."""
    return size[g, 0] * math.hypot(xmat[g, 2], xmat[g, 5]) + size[g, 1] * abs(xmat[g, 8])


@njit(cache=True)
def _with_height(sd, gz):
    """The figure: ``sd`` for a pair that overlaps in height, else their 3-D gap."""
    return sd if gz < 0.0 else math.hypot(max(sd, 0.0), gz)


@njit(cache=True)
def pair_clearance(xpos, xmat, size, a, b):
    """The figure of geoms ``a``, ``b`` (module docstring) [m]."""
    return _with_height(footprint_distance(xpos, xmat, size, a, b),
                        _vertical_gap(xpos, xmat, size, a, b))


@njit(cache=True)
def _pair_bound(xpos, xmat, size, a, b):
    """A lower bound on :func:`pair_clearance`: the centre-line separation."""
    dx, dy = xpos[b, 0] - xpos[a, 0], xpos[b, 1] - xpos[a, 1]
    sd = _gap(math.atan2(dy, dx), dx, dy, _shape(xmat, size, a), _shape(xmat, size, b))
    return _with_height(sd, _vertical_gap(xpos, xmat, size, a, b))


@njit(cache=True)
def _cheap_bound(xpos, size, a, b):
    """A lower bound on :func:`pair_clearance` without trigonometry: the centre distance
    less both largest supports ``hypot(r, h)`` (``sd >= |D| - rho_a(u_D) - rho_b(u_D)``,
    ``rho <= hypot(r, h)`` by Cauchy-Schwarz, and the figure is ``>= sd``), lowered by
    :data:`BOUND_SLACK` of the distance for the rounding of either side."""
    d = math.hypot(xpos[b, 0] - xpos[a, 0], xpos[b, 1] - xpos[a, 1])
    lo = d - math.hypot(size[a, 0], size[a, 1]) - math.hypot(size[b, 0], size[b, 1])
    return lo - BOUND_SLACK * (1.0 + d)


BOUND_SLACK = 1e-9  # relative rounding margin of _cheap_bound
CACHED = 8  # robot pairs remembered per robot within one call (more: measured again)


@njit(cache=True)
def planar_clearances(xpos, xmat, size, chassis, obst, to_obst, to_robot):
    """Per robot the smallest :func:`pair_clearance` to any obstacle (``to_obst (R,)``) and
    to any other robot (``to_robot (R,)``); ``inf`` where there is none.  Obstacles are
    measured by increasing lower bound until the bound reaches the smallest figure so
    far; other robots ring by ring of a uniform grid of the chassis centres
    (``cbfrrt.control.mobile.neighbours``) until the ring's distance, less the two
    footprints' largest supports ``hypot(r, h)``, reaches it, each ring's robots by
    increasing lower bound likewise.  A pair measured from its first robot is remembered
    for its second (up to :data:`CACHED` a robot), so most pairs are measured once.
    Exactly the minima over every pair (each robot pair measured in increasing index
    order, as the reference, and a minimum does not depend on the order), at a cost
    ~linear in the robots for an even density."""
    R, M = chassis.shape[0], obst.shape[0]
    bound = np.empty(M)
    for i in range(R):
        a = chassis[i]
        for j in range(M):
            bound[j] = _cheap_bound(xpos, size, a, obst[j])
        best = math.inf
        for j in np.argsort(bound):
            if not bound[j] < best:  # sorted: no later obstacle can be nearer
                break
            if _pair_bound(xpos, xmat, size, a, obst[j]) < best:  # else it cannot be nearer
                best = min(best, pair_clearance(xpos, xmat, size, a, obst[j]))
        to_obst[i] = best
    to_robot[:] = math.inf
    if R < 2:
        return
    _robot_clearances(xpos, xmat, size, chassis, to_robot)


@njit(cache=True)
def _robot_clearances(xpos, xmat, size, chassis, to_robot):
    """:func:`planar_clearances`' robot part (``R >= 2``)."""
    R = chassis.shape[0]
    xy = np.empty((R, 2))
    rb = np.empty(R)
    for i in range(R):
        xy[i, 0], xy[i, 1] = xpos[chassis[i], 0], xpos[chassis[i], 1]
        rb[i] = math.hypot(size[chassis[i], 0], size[chassis[i], 1])
    rb_max = rb.max()
    g = grid(xy, 4.0 * rb_max)
    buf, cand, cb = np.empty(R, np.int64), np.empty(R, np.int64), np.empty(R)
    seen_k, seen_v = np.empty((R, CACHED), np.int64), np.empty((R, CACHED))
    n_seen = np.zeros(R, np.int64)
    for i in range(R):
        cx, cy = cell_of(g, xy[i, 0], xy[i, 1])
        best = math.inf
        for ring in range(max(g[3], g[4]) + 1):
            inner = 0.0 if ring == 0 else (ring - 1) * g[2]
            if inner - rb[i] - rb_max >= best:
                break
            m = 0
            for q in range(ring_points(g, cx, cy, ring, buf)):
                k = buf[q]
                if k != i:
                    cand[m] = k
                    cb[m] = _cheap_bound(xpos, size, chassis[i], chassis[k])
                    m += 1
            for o in np.argsort(cb[:m]):
                if not cb[o] < best:  # sorted: no later robot of the ring can be nearer
                    break
                k = cand[o]
                c = math.nan
                for s in range(n_seen[i]):
                    if seen_k[i, s] == k:
                        c = seen_v[i, s]
                        break
                lo, hi = chassis[min(i, k)], chassis[max(i, k)]
                if c != c:  # not measured yet
                    if not _pair_bound(xpos, xmat, size, lo, hi) < best:
                        continue  # it cannot be nearer
                    c = pair_clearance(xpos, xmat, size, lo, hi)
                    if k > i and n_seen[k] < CACHED:
                        seen_k[k, n_seen[k]], seen_v[k, n_seen[k]] = i, c
                        n_seen[k] += 1
                best = min(best, c)
        to_robot[i] = best


@njit(cache=True)
def pair_lower_bounds(xpos, chassis, rb_r, obst, rb_o, rr_i, rr_k, lb_o, order_o, lb_rr,
                      order_rr):
    """Bounds ``lb_o (R, M)`` with ``order_o`` each row's indices by increasing bound, and
    ``lb_rr (P,)`` for the robot pairs ``(rr_i[p], rr_k[p])`` with ``order_rr``."""
    R, M = chassis.shape[0], obst.shape[0]
    for i in range(R):
        px, py = xpos[chassis[i], 0], xpos[chassis[i], 1]
        for j in range(M):
            ox, oy = xpos[obst[j], 0], xpos[obst[j], 1]
            lb_o[i, j] = math.hypot(px - ox, py - oy) - rb_r[i] - rb_o[j]
        order_o[i, :] = np.argsort(lb_o[i])
    for p in range(rr_i.shape[0]):
        a, b = chassis[rr_i[p]], chassis[rr_k[p]]
        lb_rr[p] = (math.hypot(xpos[a, 0] - xpos[b, 0], xpos[a, 1] - xpos[b, 1])
                    - rb_r[rr_i[p]] - rb_r[rr_k[p]])
    order_rr[:] = np.argsort(lb_rr)


def warm_up() -> None:
    """Compile (or load from the cache) now, outside any timed loop."""
    x = np.zeros((3, 3))
    x[1, 0], x[2, 0] = 1.0, 2.0
    one, two = np.array([0]), np.array([1, 2])
    pair_lower_bounds(x, two, np.ones(2), one, np.ones(1), one, np.array([1]),
                      np.empty((2, 1)), np.empty((2, 1), np.int64), np.empty(1),
                      np.empty(1, np.int64))
    tilted = np.tile(np.eye(3).ravel(), (3, 1))
    tilted[1, [2, 8]] = 0.1, math.sqrt(0.99)
    planar_clearances(x, tilted, np.ones((3, 3)), two, one, np.empty(2), np.empty(2))

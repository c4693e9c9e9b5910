"""The compiled SafeSteer edge of the planar robots (single integrator, constant-speed
unicycle) among moving discs, time-stamped paths and a box.

:func:`edge_planar` integrates one planner edge per call (rows, the exact QP forms of
:func:`cbfrrt.planning.cbf.qp_kernel.qp_exact`, step, goal test, truncation).  The numpy
reference is ``SteeringCBFRRT`` with ``compiled=False``; trees agree to round-off
(``tests/planning/test_steer_kernel.py``).
"""

from __future__ import annotations

import math

from numba import njit

from cbfrrt.planning.cbf.qp_kernel import QP_CLOSED, QP_FALLBACK, QP_INFEASIBLE, QP_SKIP, qp_exact
from cbfrrt.planning.mobile.cull_kernel import cull_scan
from cbfrrt.planning.steer_kernel import (
    EDGE_DONE,
    EDGE_FALLBACK,
    EDGE_GOAL,
    EDGE_INFEASIBLE,
    EDGE_UNSAFE,
    crossed,
    goal_hit,
    settle,
)


@njit(cache=True)
def path_index(t, pt, lo, hi, guess):
    """The last sample ``j`` of ``pt[lo:hi]`` with ``pt[j] <= t`` (``searchsorted(...,
    side="right") - 1``), for ``pt[lo] <= t``, searched from ``guess`` (e.g. the index of the
    previous query): galloping forward from it where ``pt[guess] <= t``, bisecting below it
    otherwise.  The times increase strictly, so every ``guess`` gives the same ``j``."""
    a, c = lo, hi
    if lo <= guess < hi:
        if pt[guess] <= t:
            a, step = guess, 1
            while a + step < hi and pt[a + step] <= t:
                a += step
                step *= 2
            c = min(a + step, hi)
        else:
            c = guess
    # Invariant: pt[a] <= t, and c == hi or pt[c] > t.
    while c - a > 1:
        mid = (a + c) // 2
        if pt[mid] <= t:
            a = mid
        else:
            c = mid
    return a


@njit(cache=True)
def path_state(t, pt, px, lo, hi, guess=-1):
    """Centre and velocity at ``t`` of a disc on the polyline ``pt[lo:hi]``, ``px[lo:hi]``:
    ``np.interp`` per coordinate and the segment slope (``PathDiscs.state_batch``), and the
    segment index found (:func:`path_index` from ``guess``; the nearer end outside the
    samples)."""
    n = hi - lo
    vx = vy = 0.0
    if n == 1 or t < pt[lo]:
        return px[lo, 0], px[lo, 1], vx, vy, lo
    if t > pt[hi - 1]:
        return px[hi - 1, 0], px[hi - 1, 1], vx, vy, hi - 1
    j = path_index(t, pt, lo, hi, guess)
    if j == hi - 1:
        return px[j, 0], px[j, 1], vx, vy, j
    dt = pt[j + 1] - pt[j]
    sx = (px[j + 1, 0] - px[j, 0]) / dt
    sy = (px[j + 1, 1] - px[j, 1]) / dt
    if pt[j] == t:
        return px[j, 0], px[j, 1], sx, sy, j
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
    return cx, cy, sx, sy, j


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
    cv_c, cv_v, gains, at = discs.cv_c, discs.cv_v, discs.gains, discs.p_at
    for j in range(M):
        vx, vy = cv_v[j, 0], cv_v[j, 1]
        _disc_row(kind, j, px - (cv_c[j, 0] + vx * t), py - (cv_c[j, 1] + vy * t), vx, vy,
                  discs.cv_r2[j], gains, head, A, b, hb)
    for q in range(P):
        cx, cy, vx, vy, at[q] = path_state(t, discs.p_t, discs.p_x, discs.p_off[q],
                                            discs.p_off[q + 1], at[q])
        _disc_row(kind, M + q, px - cx, py - cy, vx, vy, discs.p_r2[q], gains, head, A, b, hb)
    m = M + P
    if box.present:
        _box_rows(kind, m, px, py, v, c, s, box, A, b, hb)
        m += 4
    return m


@njit(cache=True)
def near_rows(model, x, t, discs, box, A, b, hb):
    """:func:`planar_rows` for the discs the chunk keeps (``discs.cull.cand``, in index
    order) and the bounds: the same rows, without the left-out ones.  Returns the count."""
    kind = model.kind
    px, py = x[0], x[1]
    cull = discs.cull
    M = discs.cv_c.shape[0]
    v = c = s = 0.0
    head = (0.0, 0.0, 0.0, 0.0, 0.0)
    if kind == 1:
        v = model.par[0]
        c, s = math.cos(x[2]), math.sin(x[2])
        head = (v * c, v * s, c, s, 2.0 * v)
    gains, at = discs.gains, discs.p_at
    n = cull.state[0]
    for r in range(n):
        j = cull.cand[r]
        if j < M:
            vx, vy = discs.cv_v[j, 0], discs.cv_v[j, 1]
            _disc_row(kind, r, px - (discs.cv_c[j, 0] + vx * t), py - (discs.cv_c[j, 1] + vy * t),
                      vx, vy, discs.cv_r2[j], gains, head, A, b, hb)
        else:
            q = j - M
            cx, cy, vx, vy, at[q] = path_state(t, discs.p_t, discs.p_x, discs.p_off[q],
                                                discs.p_off[q + 1], at[q])
            _disc_row(kind, r, px - cx, py - cy, vx, vy, discs.p_r2[q], gains, head, A, b, hb)
    m = n
    if box.present:
        _box_rows(kind, m, px, py, v, c, s, box, A, b, hb)
        m += 4
    return m


@njit(cache=True)
def _chunk(model, x, t, k, discs, hp):
    """Start a new chunk at ``(x, t)`` unless sub-step ``k`` is still inside the current
    one (within ``delta`` of its anchor, ``t <= t_a + t_chunk``; ``k == 0``: a new edge).
    A disc the new chunk keeps and the previous one left out was beyond its reach at the
    sub-node before: its previous ``h`` is positive (``hp = 1``)."""
    cull = discs.cull
    st, fs = cull.state, cull.fstate
    delta, t_chunk = cull.par[0], cull.par[1]
    dx, dy = x[0] - fs[0], x[1] - fs[1]
    if k > 0 and dx * dx + dy * dy <= delta * delta and t <= fs[2] + t_chunk:
        return
    v = model.par[0] if model.kind == 1 else 0.0
    n, cap = cull_scan(model.kind, v, discs, x[0], x[1], t, t + t_chunk)
    st[0] = n
    st[1] += 1
    st[2] += 1
    st[4] += n
    fs[0], fs[1], fs[2], fs[3] = x[0], x[1], t, cap
    for r in range(n):
        j = cull.cand[r]
        if cull.mark[j] != st[1] - 1:
            hp[j] = 1.0
        cull.mark[j] = st[1]


@njit(cache=True)
def _crossed_near(hb, hp, m, discs, first):
    """:func:`crossed` on the rows of :func:`near_rows`, each compared with the previous
    ``h`` of its own disc (``hp`` is indexed as the rows of :func:`planar_rows`)."""
    cull = discs.cull
    n = cull.state[0]
    off = discs.cv_c.shape[0] + discs.p_r2.shape[0] - n
    crossed = False
    for r in range(m):
        j = cull.cand[r] if r < n else r + off
        h = hb[r]
        if h < 0.0 and not first and not hp[j] < 0.0:
            crossed = True
        hp[j] = h
    return crossed


@njit(cache=True)
def _certified(code, u_ref, out, cap):
    """Whether a culled sub-step's decision stands: decided (skip or closed form) with the
    norms of ``u_ref`` and of the answer within the chunk's certified norm ``cap``."""
    if code != QP_SKIP and code != QP_CLOSED:
        return False
    a = c = 0.0
    for i in range(u_ref.shape[0]):
        a += u_ref[i] * u_ref[i]
        c += out[i] * out[i]
    if code == QP_SKIP:
        c = 0.0
    return math.sqrt(max(a, c)) <= cap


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

    With ``discs.cull.on`` each sub-step sees only the discs its chunk keeps
    (:mod:`cbfrrt.planning.mobile.cull_kernel`) and solves again with every row where the
    culled answer is not certified: the same decisions as without culling.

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
    cull = discs.cull.on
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
            if cull:
                _chunk(model, x, t, k, discs, hp)
                m = near_rows(model, x, t, discs, box, A, b, hb)
                cut = _crossed_near(hb, hp, m, discs, k == 0)
            else:
                m = planar_rows(model, x, t, discs, box, A, b, hb)
                cut = crossed(hb, hp, m, k == 0)
            if cut:
                return EDGE_UNSAFE, k - 1, 0
            if hit:
                return EDGE_GOAL, k, 0
            if k >= n_sub:
                return EDGE_DONE, k, 0
            code, m = qp_exact(u_ref, A, b, m, u_min, u_max, closed, tols, cons, viol, out)
            if cull and not _certified(code, u_ref, out, discs.cull.fstate[3]):
                # Not certified: this sub-step's QP again with every row (hb: scratch).
                discs.cull.state[3] += 1
                m = planar_rows(model, x, t, discs, box, A, b, hb)
                code, m = qp_exact(u_ref, A, b, m, u_min, u_max, closed, tols, cons, viol, out)
            settle(code, u_ref, out, counters, last_u)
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
        hit = goal_hit(X[k], goal, r_goal2)

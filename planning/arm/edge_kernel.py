"""The compiled SafeSteer edge of an arm in joint space: forward kinematics of the capsule
chain, the capsule-sphere rows and the joint box (paper §7-8).

:func:`edge_arm` integrates one edge per call; the numpy reference is
:class:`cbfrrt.planning.arm.barriers.CapsuleSphereBarrier` with ``compiled=False``.
"""

from __future__ import annotations

import math

from numba import njit

from cbfrrt.planning.cbf.qp_kernel import QP_FALLBACK, QP_INFEASIBLE, qp_exact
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
    """:func:`arm_rows_at` at ``t = 0`` (the spheres at ``caps.centers``: static ones, or
    centres a caller measured)."""
    return arm_rows_at(x, 0.0, caps, box, A, b, hb)


@njit(cache=True)
def arm_rows_at(x, t, caps, box, A, b, hb):
    """Rows of ``CapsuleSphereBarrier`` (capsule-major, inactive rows ``A = 0``,
    ``b = -1e30``) then ``BoxBarrier`` over the planned joints ``x`` at time ``t``, and
    every row's ``h`` (``hb``, active or not); returns the count.

    Moving spheres (``caps.moving``) are at ``c + v t`` and their rows take the ``dh/dt``
    term, ``b = -k h + 2 d . v`` (docs/derivations.md, "Moving spheres"); without them
    the centres and ``b = -k h`` are the static ones, bit for bit.

    The forward pass (:func:`_forward`) is the one of
    :class:`cbfrrt.planning.arm.barriers.BatchedCapsuleKinematics`, whose tables come from the
    Pinocchio model (joint placements, axes, parents): ``T_j = T_parent (M'_j Rz(q_j))``,
    points ``T_slot p_local``, Jacobian columns ``w x (p - o)`` on the supporting joints.
    """
    n_u = x.shape[0]
    _forward(x, caps)
    pts, J, centers, rsum2 = caps.pts, caps.J, caps.centers, caps.rsum2
    act1, act2 = caps.act1, caps.act2
    L, S = act1.shape[0], act1.shape[1]
    moving, vel = caps.moving, caps.vel
    if moving:
        centers = caps.ct
        for i in range(S):
            for a in range(3):
                centers[i, a] = caps.centers[i, a] + vel[i, a] * t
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
                if moving:
                    b[m] += 2.0 * (dx * vel[i, 0] + dy * vel[i, 1] + dz * vel[i, 2])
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
    (capsule-sphere rows with activation, joint limits: :func:`arm_rows_at`),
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
            m = arm_rows_at(x, t0 + dt * k, caps, box, A, b, hb)
            if crossed(hb, hp, m, k == 0):
                return EDGE_UNSAFE, k - 1, 0
            if hit:
                return EDGE_GOAL, k, 0
            if k >= n_sub:
                return EDGE_DONE, k, 0
            code, m = qp_exact(u_ref, A, b, m, u_min, u_max, closed, tols, cons, viol, out)
            settle(code, u_ref, out, counters, last_u)
            if code == QP_FALLBACK:
                return EDGE_FALLBACK, k, m
            if code == QP_INFEASIBLE:
                return EDGE_INFEASIBLE, k, m
        for i in range(n_u):
            X[k + 1, i] = x[i] + dt * out[i]
        k += 1
        hit = goal_hit(X[k], goal, r_goal2)

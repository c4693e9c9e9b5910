"""The compiled (numba) step of the arm's closed-loop CBF-QP filter (:mod:`cbfrrt.control.arm.filter`).

:func:`arm_filter_step` does in one call what the filter's numpy reference
(:meth:`cbfrrt.control.arm.filter.ArmCBFFilter.rows_reference` and
:class:`~cbfrrt.planning.cbf.safety_filter.SafetyFilter`) does every control step: the
capsule-sphere and joint-limit rows at the measured configuration
(:func:`cbfrrt.planning.arm.edge_kernel.arm_rows`, the planner's compiled rows), the moving
spheres' term ``2 d . c'`` added to every active capsule row, the acceleration rows
around the previous command, the reference (feedforward velocity and proportional
correction, clipped into the admissible box) and the exact QP forms
(:func:`cbfrrt.planning.cbf.qp_kernel.qp_exact`).  Where those do not decide, Python
hands the compacted rows to the solver.  Derivation: ``docs/derivations.md``, "Arm
closed-loop filter".
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from cbfrrt.planning.arm.edge_kernel import arm_rows
from cbfrrt.planning.cbf.qp_kernel import qp_exact
from cbfrrt.planning.kernel_data import BoxTables, CapsuleTables, QPTables

INACTIVE_B = -1e30  # an excluded capsule row's right-hand side (planning.arm.barriers)


class ArmFilterTables(NamedTuple):
    """What the step reads: the capsule-sphere tables (``caps.centers`` and ``caps.q``
    are overwritten every step with the measured sphere centres and configuration), the
    joint limits, the spheres' estimated velocities ``(S, 3)`` (written every step), the
    proportional gain ``kp`` [1/s], the largest change of the command per step ``du``
    (acceleration bound times the control period) ``(n,)``, and the QP's velocity box and
    tolerances."""

    caps: CapsuleTables
    box: BoxTables
    v_obs: np.ndarray
    kp: float
    du: np.ndarray
    qp: QPTables


class ArmFilterWork(NamedTuple):
    """Buffers: the planned joints ``x``; the rows ``A``, ``b`` (capsule rows, joint
    limits, then the ``2n`` acceleration rows) and the barrier values ``h`` of the
    capsule and joint-limit rows; the copies ``Aw``, ``bw`` that :func:`qp_exact`
    compacts, its scratch ``cons`` and ``viol``; the reference ``u_ref``, the admissible
    box of this step ``lo``, ``hi``, the previous command ``u_prev``, the answer ``out``,
    the previous measured centres ``c_prev`` and ``clock = (t_prev, measured before)``."""

    x: np.ndarray
    A: np.ndarray
    b: np.ndarray
    h: np.ndarray
    Aw: np.ndarray
    bw: np.ndarray
    cons: np.ndarray
    viol: np.ndarray
    u_ref: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    u_prev: np.ndarray
    out: np.ndarray
    c_prev: np.ndarray
    clock: np.ndarray


def filter_work(n_rows: int, n: int, n_spheres: int) -> ArmFilterWork:
    """Buffers for ``n_rows`` barrier rows (capsule and joint limits), ``n`` inputs and
    ``n_spheres`` spheres."""
    m = n_rows + 2 * n
    return ArmFilterWork(np.zeros(n), np.zeros((m, n)), np.zeros(m), np.zeros(n_rows),
                         np.zeros((m, n)), np.zeros(m), np.zeros((m + 2 * n, n + 2)),
                         np.zeros(m), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
                         np.zeros(n), np.zeros((n_spheres, 3)), np.zeros(2))


@njit(cache=True)
def estimate_velocities(t, centers, tab, work):
    """The spheres' velocities ``tab.v_obs`` by the backward difference of this and the
    previous measurement (zero at the first, or when the clock has not moved); the
    measured centres into ``tab.caps.centers`` and ``work.c_prev``."""
    clock, c_prev, v, c = work.clock, work.c_prev, tab.v_obs, tab.caps.centers
    fresh = clock[1] != 0.0 and t > clock[0]
    dt = t - clock[0]
    for i in range(centers.shape[0]):
        for a in range(3):
            v[i, a] = (centers[i, a] - c_prev[i, a]) / dt if fresh else 0.0
            c_prev[i, a] = c[i, a] = centers[i, a]
    clock[0], clock[1] = t, 1.0


@njit(cache=True)
def moving_terms(caps, v_obs, b):
    """Add ``2 d . c'_i`` to every active capsule row ``j S + i`` of ``b`` (``d``: the
    closest axis point minus the centre, from the points of the last forward pass
    ``caps.pts``; an inactive row, ``b = -1e30``, unchanged)."""
    pts, centers = caps.pts, caps.centers
    L, S = caps.act1.shape[0], caps.act1.shape[1]
    for j in range(L):
        i0, i1 = 2 * j, 2 * j + 1
        p0x, p0y, p0z = pts[i0, 0], pts[i0, 1], pts[i0, 2]
        ex, ey, ez = pts[i1, 0] - p0x, pts[i1, 1] - p0y, pts[i1, 2] - p0z
        ee = ex * ex + ey * ey + ez * ez
        if ee < 1e-300:
            ee = 1e-300
        for i in range(S):
            r = j * S + i
            if b[r] == INACTIVE_B:
                continue
            wx, wy, wz = centers[i, 0] - p0x, centers[i, 1] - p0y, centers[i, 2] - p0z
            s = (wx * ex + wy * ey + wz * ez) / ee
            s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
            dx, dy, dz = s * ex - wx, s * ey - wy, s * ez - wz
            b[r] += 2.0 * (dx * v_obs[i, 0] + dy * v_obs[i, 1] + dz * v_obs[i, 2])


@njit(cache=True)
def arm_filter_step(t, q, centers, q_ref, v_ref, tab, work):
    """One control step of the filter (module docstring) at time ``t``, the measured full
    configuration ``q`` and sphere centres ``(S, 3)``, towards the reference ``q_ref``,
    ``v_ref`` (planned joints).

    Returns ``(code, m, mc)``: :func:`qp_exact`'s code, the number of rows in ``A``, ``b``
    (``work.h`` holds the first ``m - 2n``) and the number of compacted rows it left in
    ``Aw``, ``bw``.  ``out`` holds the answer of ``QP_CLOSED``; ``u_ref`` the reference."""
    estimate_velocities(t, centers, tab, work)
    caps, x, A, b = tab.caps, work.x, work.A, work.b
    n = x.shape[0]
    for i in range(q.shape[0]):
        caps.q[i] = q[i]
    for a in range(n):
        x[a] = q[caps.dofs[a]]
    m = arm_rows(x, caps, tab.box, A, b, work.h)
    moving_terms(caps, tab.v_obs, b)
    u_min, u_max = tab.qp.u_min, tab.qp.u_max
    lo, hi, u_prev, u_ref = work.lo, work.hi, work.u_prev, work.u_ref
    for a in range(n):
        lo[a] = max(u_min[a], u_prev[a] - tab.du[a])
        hi[a] = min(u_max[a], u_prev[a] + tab.du[a])
        if lo[a] > hi[a]:  # a previous command outside the velocity box: back towards it
            lo[a] = hi[a] = u_min[a] if u_prev[a] < u_min[a] else u_max[a]
        w = v_ref[a] + tab.kp * (q_ref[a] - x[a])
        u_ref[a] = min(max(w, lo[a]), hi[a])
        for c in range(n):  # u_a >= lo_a and -u_a >= -hi_a
            A[m + a, c] = 1.0 if c == a else 0.0
            A[m + n + a, c] = -1.0 if c == a else -0.0
        b[m + a] = lo[a]
        b[m + n + a] = -hi[a]
    m += 2 * n
    for r in range(m):
        for c in range(n):
            work.Aw[r, c] = A[r, c]
        work.bw[r] = b[r]
    qp = tab.qp
    code, mc = qp_exact(u_ref, work.Aw, work.bw, m, u_min, u_max, qp.closed, qp.tols,
                        work.cons, work.viol, work.out)
    return code, m, mc

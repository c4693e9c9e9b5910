"""CBF filter of a unicycle's ``(v, omega)`` through its look-ahead point (both inputs).

The chassis filter (:class:`cbfrrt.control.mobile.tracking.UnicycleSafetyFilter`) constrains only ``v``:
a circle that approaches across the robot's heading leaves it no escape.  The look-ahead
point ``p_l = p + l e(psi)`` is fully actuated, ``p_l' = R(psi) [v, l omega]``, so a
first-order barrier on ``p_l`` with every disc grown by ``l`` (the chassis centre lies
within ``l`` of ``p_l``) keeps the chassis out of the original discs with both inputs
free.  When no admissible input keeps every row, the answer violates them least,
weighted towards the nearest discs (:meth:`LookaheadSafetyFilter.recover`).
Derivation: ``docs/derivations.md``, "Look-ahead point filter".
"""

from __future__ import annotations

import math

import numpy as np

from cbfrrt.control.mobile.filter_kernel import MovingDiscs, filter_work, lookahead_filter, turned_rows
from cbfrrt.control.mobile.tracking import constant_velocity_disc_arrays
from cbfrrt.planning.cbf.barriers import Barrier
from cbfrrt.planning.cbf.qp_kernel import QP_FALLBACK, QP_SKIP
from cbfrrt.planning.cbf.safety_filter import (
    RECOVER_WEIGHT,
    FilterResult,
    QPStatus,
    SafetyFilter,
    least_violation,
)
from cbfrrt.planning.compiled_steer import KERNEL_TOLS
from cbfrrt.planning.kernel_data import QPTables

RECOVER_GAP = 0.01  # [m] rows nearer their boundary than this get the full recovery weight


class LookaheadSafetyFilter:
    """``argmin (v - v_ref)^2 + l^2 (omega - omega_ref)^2`` (the look-ahead velocity's
    distance) subject to ``barrier``'s rows at ``p_l`` and the input box.

    ``barrier``: a relative-degree-1 barrier over a 2-D point (e.g.
    :class:`cbfrrt.planning.mobile.barriers.DiscBarrier` of discs ``r_obs + r_robot + margin + l``).
    Solved by :class:`~cbfrrt.planning.cbf.safety_filter.SafetyFilter` in the variables
    ``w = (v, l omega)``, whose rows are ``a^T R(psi) w >= b``; a disc barrier over
    constant-velocity discs by the compiled exact forms first
    (:func:`cbfrrt.control.mobile.filter_kernel.lookahead_filter`, :meth:`filter_discs`).

    ``dt``: the period over which a command is held.  The heading turns by
    ``theta = omega dt`` meanwhile and ``p_l`` moves along ``R(psi + phi) w``,
    ``0 <= phi <= theta``.  With ``dt`` a second pass imposes the rows at the heading
    ``psi + theta_1`` the first pass's answer turns to as well, so that they hold at the
    end of the period too, not only at its start (at the final answer's own end heading
    within ``|a| |w| |theta - theta_1|``).

    ``barrier`` is the default; :meth:`filter` and :meth:`apply` (the
    :class:`~cbfrrt.planning.cbf.safety_filter.CBFFilter` interface) take the obstacles of a
    call as an argument, and the filter keeps no obstacles between calls.

    ``disc_kernel = "lookahead"``: the batched CBF-MPC step may run the compiled form
    (:meth:`filter_discs`, :meth:`record_compiled`) instead of :meth:`apply`
    (:class:`cbfrrt.control.mobile.tracking.UnicycleSafetyFilter` says more).
    """

    disc_kernel = "lookahead"

    def __init__(self, barrier: Barrier, lookahead: float, v_max: float, omega_max: float,
                 backend: str = "proxsuite", dt: float | None = None):
        self.barrier = barrier
        self.l = float(lookahead)
        self.v_max, self.omega_max = float(v_max), float(omega_max)
        self.dt = float(dt) if dt else 0.0
        self.lo = np.array([-self.v_max, -self.l * self.omega_max])
        self.hi = np.array([self.v_max, self.l * self.omega_max])
        self.qp = SafetyFilter(self.lo, self.hi, backend=backend, closed_form=True)
        self.last: FilterResult | None = None
        self.recovered = 0  # calls without an admissible command, answered by recover()
        self._buf_m = -1

    def reference(self, v: float, omega: float) -> np.ndarray:
        """``w_ref = (v, l omega)`` with ``v`` and ``omega`` clipped to their bounds."""
        return np.array([min(max(float(v), -self.v_max), self.v_max),
                         self.l * min(max(float(omega), -self.omega_max), self.omega_max)])

    def filter(self, t: float, pose, v: float, omega: float,
               barrier: Barrier | None = None) -> tuple[float, float, QPStatus]:
        """Filtered ``(v, omega)`` and the status (INFEASIBLE: the :meth:`recover` answer)."""
        bar = self.barrier if barrier is None else barrier
        arrays = constant_velocity_disc_arrays(bar)
        if arrays is not None:
            return self.filter_discs(t, pose, v, omega, *arrays)
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        c, s, l = math.cos(yaw), math.sin(yaw), self.l
        p_l = np.array([x + l * c, y + l * s])
        A_pt, b = bar.rows(p_l, t)
        A = np.column_stack([A_pt[:, 0] * c + A_pt[:, 1] * s, -A_pt[:, 0] * s + A_pt[:, 1] * c])
        return self.decide(self.reference(v, omega), A, b, bar.values(p_l, t))

    def apply(self, t: float, state, u_ref, barrier: Barrier) -> tuple[np.ndarray, QPStatus]:
        """:class:`~cbfrrt.planning.cbf.safety_filter.CBFFilter`: :meth:`filter` of
        ``u_ref = (v, omega)`` at the pose ``state`` among ``barrier``'s obstacles."""
        v, w, status = self.filter(t, state, u_ref[0], u_ref[1], barrier)
        return np.array([v, w]), status

    def filter_discs(self, t: float, pose, v: float, omega: float, centers, velocities, r2,
                     k: float) -> tuple[float, float, QPStatus]:
        """:meth:`filter` for the :class:`~cbfrrt.planning.mobile.barriers.DiscBarrier` of gain ``k`` over
        constant-velocity discs given as arrays (``centers`` at ``t = 0``,
        ``velocities``, squared radii ``r2``): rows and exact forms compiled."""
        M = len(r2)
        if M != self._buf_m:
            self._work = filter_work(M)
            self._qp = QPTables(self.lo, self.hi, True, KERNEL_TOLS)
            self._buf_m = M
        yaw = float(pose[2])
        w_ref = self.reference(v, omega)
        work = self._work
        pose4 = (float(pose[0]), float(pose[1]), math.cos(yaw), math.sin(yaw))
        code1, code2 = lookahead_filter(pose4, self.l, float(t), self.dt,
                                            MovingDiscs(centers, velocities, r2, float(k)),
                                            w_ref, self._qp, work)
        return self.record_compiled(code1, code2, M, w_ref, work.out, work.A, work.b, work.h)

    def record_compiled(self, code1: int, code2: int, M: int, w_ref, out, A, b,
                        h) -> tuple[float, float, QPStatus]:
        """The command from :func:`cbfrrt.control.mobile.filter_kernel.lookahead_filter`'s codes (``out`` its
        answer; ``A``, ``b``, ``h`` its ``2M`` rows and barrier values, solved here from
        where the exact forms did not decide)."""
        if code1 == QP_FALLBACK:
            return self.decide(w_ref, A[:M], b[:M], h[:M])
        res = self.qp.exact_result(code1, w_ref if code1 == QP_SKIP else out)
        if code2 == QP_FALLBACK:
            res, u = self._once(w_ref, A[: 2 * M], b[: 2 * M], h[: 2 * M])
            return self._command(res, u)
        if code2 != -1:
            res = self.qp.exact_result(code2, w_ref if code2 == QP_SKIP else out)
        # _command of an exact answer (always admissible), inlined: called per robot-step
        self.last = res
        u0, u1 = res.u.tolist()
        return u0, u1 / self.l, res.status

    def decide(self, w_ref, A, b, h) -> tuple[float, float, QPStatus]:
        """Filter ``w_ref`` through the rows ``A w >= b`` (barrier values ``h``), then, with
        ``dt``, through them at the heading the answer turns to as well."""
        res, u = self._once(w_ref, A, b, h)
        theta = 0.0 if u is None else float(u[1]) / self.l * self.dt
        if theta != 0.0:
            M = len(b)
            A2, b2, h2 = np.empty((2 * M, 2)), np.empty(2 * M), np.empty(2 * M)
            A2[:M], b2[:M], h2[:M] = A, b, h
            turned_rows(A2, b2, h2, M, theta)
            res, u = self._once(w_ref, A2, b2, h2)
        return self._command(res, u)

    def _once(self, w_ref, A, b, h):
        """One QP: its result and the answer (:meth:`recover`'s when infeasible; ``None``:
        nothing recovered)."""
        res = self.qp.solve(w_ref, A, b)
        if res.status.ok:
            return res, res.u
        return res, self.recover(w_ref, A, b, h)

    def _command(self, res: FilterResult, u) -> tuple[float, float, QPStatus]:
        self.last = res
        if u is None:
            return 0.0, 0.0, res.status  # brake
        if not res.status.ok:
            self.recovered += 1
        return float(u[0]), float(u[1]) / self.l, res.status

    def recover(self, w_ref, A, b, h) -> np.ndarray | None:
        """No admissible input keeps every row: :func:`~cbfrrt.planning.cbf.safety_filter.least_violation`
        with row ``j`` weighted ``RECOVER_WEIGHT min(1, RECOVER_GAP / g_j)^2``, ``g_j =
        h_j / |a_j|`` the first-order distance to its boundary.  The nearest discs decide;
        a far disc whose conservative rate limit conflicts with them gives way (its
        barrier has room to lose over a control period).  ``None``: brake."""
        A = np.asarray(A, float)
        norm = np.sqrt(np.einsum("mi,mi->m", A, A))
        gap = np.divide(np.asarray(h, float), norm, out=np.zeros(len(norm)), where=norm > 0)
        w = RECOVER_WEIGHT * (RECOVER_GAP / np.maximum(gap, RECOVER_GAP)) ** 2
        return least_violation(w_ref, A, b, self.lo, self.hi, w)

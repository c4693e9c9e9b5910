r"""The arm's closed-loop CBF-QP safety filter on joint velocities.

Every control step, from the measured configuration ``q`` and the measured sphere
centres ``c_i`` (their velocities ``c'_i`` estimated here from successive measurements:
the filter is given no velocity), :class:`ArmCBFFilter` returns

.. math::
    \min_u \|u - u_{ref}\|^2 \;\text{s.t.}\;
    \nabla_q h_{ij} u \ge -k h_{ij} + 2 d_{ij}^\top c'_i,\quad
    \pm u \ge -k (\text{joint-limit } h),\quad
    |u - u_{prev}| \le a_{max} \Delta t,\quad |u| \le u_{max}

over the planned joints, with the capsule-sphere barriers ``h_ij = |d_ij|^2 -
(R_i + r_j + margin)^2`` of :class:`cbfrrt.planning.arm.barriers.CapsuleSphereBarrier`
(every pair active) and ``u_ref = v_ref + k_p (q_ref - q)`` clipped into the box that
the velocity and acceleration bounds leave.  The exact forms decide most steps; the
rest go to :class:`~cbfrrt.planning.cbf.safety_filter.SafetyFilter`'s solver, and a step
that no admissible command keeps safe is answered by the command that violates the
barrier rows least (:func:`~cbfrrt.planning.cbf.safety_filter.least_violation`, the
acceleration and velocity bounds held), counted.  ``compiled=True`` runs the rows and
the exact forms in one numba call (:func:`cbfrrt.control.arm.filter_kernel.arm_filter_step`);
``compiled=False`` is the numpy reference (:meth:`ArmCBFFilter.rows_reference`,
:meth:`SafetyFilter.solve`).  Derivation: ``docs/derivations.md``, "Arm closed-loop filter".
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numba
import numpy as np

from cbfrrt.control.arm.filter_kernel import ArmFilterTables, arm_filter_step, filter_work
from cbfrrt.planning.arm.barriers import BatchedCapsuleKinematics, CapsuleSphereBarrier, segment_closest
from cbfrrt.planning.arm.kinematics import ArmKinematics
from cbfrrt.planning.cbf.barriers import BoxBarrier
from cbfrrt.planning.cbf.qp_kernel import QP_CLOSED, QP_FALLBACK, QP_SKIP
from cbfrrt.planning.cbf.safety_filter import RECOVER_WEIGHT, QPStatus, SafetyFilter, least_violation
from cbfrrt.planning.compiled_steer import KERNEL_TOLS
from cbfrrt.planning.geometry import Sphere
from cbfrrt.planning.kernel_data import QPTables

ALL_PAIRS_M = 1e6  # activation threshold [m] that keeps every capsule-sphere row in the QP
RECOVER_GAP = 0.01  # rows nearer their boundary than this (first order, rad) get full weight


@dataclass(frozen=True)
class ArmFilterConfig:
    """The filter's numbers.

    Attributes:
        k: CBF gain of the capsule-sphere and joint-limit rows [1/s].
        margin: clearance added to every capsule-sphere radius sum [m].
        kp: proportional gain of the reference [1/s].
        u_max: joint speed bound [rad/s] (per planned joint, or one for all).
        a_max: joint acceleration bound [rad/s^2]: the command changes by at most
            ``a_max dt`` per control step.
        dt: control period [s].
    """

    k: float
    margin: float
    kp: float
    u_max: float | tuple[float, ...]
    a_max: float | tuple[float, ...]
    dt: float


@dataclass
class ArmFilterStats:
    """Counts over the steps: ``active`` (the command differs from the reference),
    ``infeasible`` (no admissible command keeps every row), ``recovered`` (of those, the
    least-violating command; the rest brake), ``solver_calls`` (steps the exact forms did
    not decide) and the filter's time per step [s]."""

    steps: int = 0
    active: int = 0
    infeasible: int = 0
    recovered: int = 0
    solver_calls: int = 0
    time_s: float = 0.0
    max_time_s: float = 0.0
    status: list = field(default_factory=list)  # per step: 0 skipped, 1 solved, 2 infeasible

    def as_dict(self) -> dict:
        return {"steps": self.steps, "active_steps": self.active,
                "infeasible_steps": self.infeasible, "recovered_steps": self.recovered,
                "solver_calls": self.solver_calls, "solve_time_s": self.time_s,
                "mean_step_time_us": 1e6 * self.time_s / self.steps if self.steps else None,
                "max_step_time_us": 1e6 * self.max_time_s}


class ArmCBFFilter:
    """The closed-loop filter of one arm (module docstring).

    Args:
        kin: the arm's kinematics (its Pinocchio model and capsules).
        radii: the radius of every sphere the loop measures [m] (from the simulator's
            geometry), in the order of the centres given to :meth:`step`.
        lower, upper: joint limits of the planned joints [rad].
        active_dofs: the planned joints (indices into the full configuration).
        q_fixed: a full configuration (the joints not planned take the measured values
            at every step).
        config: :class:`ArmFilterConfig`.
        compiled: the numba step (default) or the numpy reference.
        backend: the solver for the steps the exact forms leave undecided.
    """

    def __init__(self, kin: ArmKinematics, radii, lower, upper, active_dofs, q_fixed,
                 config: ArmFilterConfig, compiled: bool = True, backend: str = "proxsuite"):
        radii = np.asarray(radii, float).reshape(-1)
        dofs = np.asarray(active_dofs, int)
        n = len(dofs)
        if n < 2:
            raise ValueError("the arm filter needs at least two planned joints")
        self.cfg, self.compiled, self.n = config, bool(compiled), n
        spheres = [Sphere(np.zeros(3), r) for r in radii]
        self.barrier = CapsuleSphereBarrier(kin, spheres, config.k, ALL_PAIRS_M, ALL_PAIRS_M,
                                            active_dofs=dofs, q_fixed=q_fixed,
                                            margin=config.margin)
        self.limits = BoxBarrier(lower, upper, config.k)
        self._batched = BatchedCapsuleKinematics(kin)
        self.n_spheres = len(radii)
        self.u_max = np.broadcast_to(np.asarray(config.u_max, float), (n,)).copy()
        self.du = np.broadcast_to(np.asarray(config.a_max, float), (n,)) * float(config.dt)
        self.qp = SafetyFilter(-self.u_max, self.u_max, backend=backend, closed_form=True)
        self.labels = list(self.barrier.labels) + list(self.limits.labels)
        self.n_rows = len(self.labels)
        self.velocities = np.zeros((self.n_spheres, 3))  # the latest estimate [m/s]
        self.tables = ArmFilterTables(self.barrier.kernel_data(), self.limits.kernel_data(),
                                      self.velocities, float(config.kp),
                                      np.ascontiguousarray(self.du),
                                      QPTables(-self.u_max, self.u_max.copy(), True, KERNEL_TOLS))
        self.work = filter_work(self.n_rows, n, self.n_spheres)
        # The compiled overload for exactly these argument types (compiled or loaded from
        # numba's cache now): calling it skips the dispatcher's typing of the bundles.
        z = np.zeros(n)
        sample = (0.0, self.barrier.q_fixed.copy(), np.zeros((self.n_spheres, 3)), z, z,
                  self.tables, self.work)
        self._entry = arm_filter_step.compile(tuple(numba.typeof(a) for a in sample))
        self._entry(*sample)  # the first call links the code: not a control step's cost
        self.work.clock[:] = 0.0
        self.work.u_prev[:] = 0.0
        self.h = self.work.h  # every row's barrier value at the latest step
        self.stats = ArmFilterStats()
        self.last_status = QPStatus.SKIPPED  # the latest step's

    # ------------------------------------------------------------------ the step
    def estimate_velocities(self, t: float, centers) -> np.ndarray:
        """The numpy reference of :func:`cbfrrt.control.arm.filter_kernel.estimate_velocities`:
        the spheres' velocities from this and the previous measurement (backward
        difference; zero at the first), the centres kept for the rows."""
        c = np.asarray(centers, float).reshape(self.n_spheres, 3)
        w = self.work
        if w.clock[1] != 0.0 and t > w.clock[0]:
            self.velocities[:] = (c - w.c_prev) / (t - w.clock[0])
        else:
            self.velocities[:] = 0.0
        w.c_prev[:] = self.tables.caps.centers[:] = c
        w.clock[:] = (t, 1.0)
        return self.velocities

    def step(self, t: float, q, centers, q_ref, v_ref) -> np.ndarray:
        """The filtered command ``(n,)`` [rad/s] at time ``t`` for the measured full
        configuration ``q`` and sphere centres ``(S, 3)``, towards the reference
        ``q_ref``, ``v_ref`` (planned joints)."""
        t0 = time.perf_counter()
        if self.compiled:
            u, status = self._compiled(float(t), q, centers, q_ref, v_ref)
        else:
            self.estimate_velocities(t, centers)
            u, status = self._reference(np.asarray(q, float), np.asarray(q_ref, float),
                                        np.asarray(v_ref, float))
        self._book(u, status, time.perf_counter() - t0)
        return u

    def apply(self, t: float, state, u_ref, barrier) -> tuple[np.ndarray, QPStatus]:
        """:class:`~cbfrrt.planning.cbf.safety_filter.CBFFilter`: the step at the measured
        full configuration ``state`` with the reference velocity ``u_ref`` (no position
        correction) among the spheres of ``barrier`` (a
        :class:`~cbfrrt.planning.arm.barriers.CapsuleSphereBarrier` over the filter's
        spheres, its ``centers`` the measured ones: positions only)."""
        q = np.asarray(state, float)
        c = np.ascontiguousarray(barrier.centers, float)
        if c.shape != (self.n_spheres, 3):
            raise ValueError(f"barrier has {len(c)} spheres, the filter {self.n_spheres}")
        u = self.step(t, q, c, q[self.barrier.active_dofs], np.asarray(u_ref, float))
        return u, self.last_status

    def _compiled(self, t, q, centers, q_ref, v_ref):
        """The numba step; its arguments must be float64 C arrays (``q`` full, ``centers``
        ``(S, 3)``, ``q_ref``, ``v_ref`` over the planned joints)."""
        w = self.work
        code, m, mc = self._entry(t, q, centers, q_ref, v_ref, self.tables, w)
        if code == QP_SKIP or code == QP_CLOSED:
            res = self.qp.exact_result(code, w.u_ref if code == QP_SKIP else w.out)
        elif code == QP_FALLBACK:
            self.stats.solver_calls += 1
            res = self.qp.solve_undecided(w.u_ref.copy(), w.Aw[:mc], w.bw[:mc])
        else:
            raise RuntimeError(f"arm filter: unexpected exact-form code {code}")
        return self._settle(res, w.u_ref.copy(), w.A[: m - 2 * self.n], w.b[: m - 2 * self.n])

    def _reference(self, q, q_ref, v_ref):
        A, b, h = self.rows_reference(q)
        self.work.h[:] = h
        lo, hi, u_ref = self.reference_box(q, q_ref, v_ref)
        n = self.n
        eye = np.eye(n)
        A_all = np.concatenate([A, eye, -eye])
        b_all = np.concatenate([b, lo, -hi])
        self.work.A[:], self.work.b[:] = A_all, b_all  # as the compiled step leaves them
        closed = self.qp.stats.closed_form
        res = self.qp.solve(u_ref, A_all, b_all)
        if res.status is not QPStatus.SKIPPED and self.qp.stats.closed_form == closed:
            self.stats.solver_calls += 1  # neither skipped nor a closed form: the solver
        return self._settle(res, u_ref, A, b)

    def _settle(self, res, u_ref, A, b):
        """The command from the QP's result: its answer, or the least-violating one."""
        w = self.work
        if res.status.ok:
            return np.array(res.u, float), res.status
        norm = np.sqrt(np.einsum("mi,mi->m", A, A))
        gap = np.divide(self.h, norm, out=np.zeros(len(norm)), where=norm > 0)
        weights = RECOVER_WEIGHT * (RECOVER_GAP / np.maximum(gap, RECOVER_GAP)) ** 2
        u = least_violation(u_ref, A, b, w.lo, w.hi, weights)
        if u is None:
            return np.clip(np.zeros(self.n), w.lo, w.hi), res.status  # brake
        self.stats.recovered += 1
        return u, res.status

    def _book(self, u, status: QPStatus, dt: float) -> None:
        self.last_status = status
        st = self.stats
        st.steps += 1
        self.work.u_prev[:] = u
        if status is QPStatus.SKIPPED:
            st.status.append(0)
        elif status.ok:
            st.active += 1
            st.status.append(1)
        else:
            st.active += 1
            st.infeasible += 1
            st.status.append(2)
        st.time_s += dt
        st.max_time_s = max(st.max_time_s, dt)

    # ------------------------------------------------------------------ numpy reference
    def reference_box(self, q, q_ref, v_ref):
        """The admissible box of this step (velocity bound and acceleration bound around
        the previous command) and the reference clipped into it; writes ``lo``, ``hi``,
        ``u_ref`` of the work buffers."""
        w = self.work
        x = np.asarray(q, float)[self.barrier.active_dofs]
        lo = np.maximum(-self.u_max, w.u_prev - self.du)
        hi = np.minimum(self.u_max, w.u_prev + self.du)
        swap = lo > hi
        lo[swap] = hi[swap] = np.where(w.u_prev < -self.u_max, -self.u_max, self.u_max)[swap]
        u_ref = np.minimum(np.maximum(v_ref + self.cfg.kp * (q_ref - x), lo), hi)
        w.lo[:], w.hi[:], w.u_ref[:] = lo, hi, u_ref
        return lo, hi, u_ref

    def rows_reference(self, q):
        """The capsule-sphere rows (with the moving spheres' term) and the joint-limit rows
        at the measured full configuration ``q`` and the centres and velocities of the
        latest :meth:`step`, with numpy: ``A (m, n)``, ``b (m,)``, ``h (m,)``."""
        bar = self.barrier
        q = np.asarray(q, float)
        bar.q_fixed[:] = q
        bar.centers = self.tables.caps.centers.copy()
        x = q[bar.active_dofs][None]
        A, b = bar.rows_batch(x)
        h = bar.values_batch(x)[0]
        if self.n_spheres:
            P, _ = self._batched.forward(q[None], jacobians=False)
            _, _, d = segment_closest(P, bar.centers)
            term = 2.0 * np.einsum("lsa,sa->ls", d[0], self.velocities).reshape(-1)
            b = b[0] + np.where(b[0] == -1e30, 0.0, term)
        else:
            b = b[0]
        Al, bl = self.limits.rows(x[0], 0.0)
        hl = self.limits.values(x[0], 0.0)
        return (np.concatenate([A[0], Al]), np.concatenate([b, bl]),
                np.concatenate([h, hl]))

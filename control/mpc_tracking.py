"""Tracking a planned path with CBF-MPC on the look-ahead point, one robot or all at once.

:class:`MPCTracker` is one robot's controller (reference sampling, time governor,
:class:`cbfrrt.control.mpc.CBFMPC`, inverse near-identity map); :class:`BatchedMPCStep` runs
every robot's tracker and chassis filter of a control step through two compiled calls
(:mod:`cbfrrt.control.mpc_kernel`).  Pure computation: no I/O, no MuJoCo.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from cbfrrt.control import mpc_kernel as _mk
from cbfrrt.control.lookahead_filter import LookaheadSafetyFilter
from cbfrrt.control.mpc import CBFMPC, SHORTCUT_TOL
from cbfrrt.control.mpc_kernel import sample_reference
from cbfrrt.control.tracking import PathReference, TimeGovernor
from cbfrrt.planning.compiled_steer import KERNEL_TOLS
from cbfrrt.planning.safety_filter import FEAS_TOL, POINT_TOL


@dataclass
class MPCTracker:
    """CBF-MPC on the look-ahead point, reference on governed time (module docstring)."""

    ref: PathReference
    mpc: CBFMPC
    lookahead: float
    governed: bool = False  # reference on TimeGovernor time instead of the simulation time
    e_max: float = 0.3

    def __post_init__(self):
        self.dt = self.mpc.dt
        self.clock = TimeGovernor(self.dt, self.e_max)
        self._path = self.ref.planar_arrays()

    def reference(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference sub-nodes ``(N+1, 2)`` at ``tau + k dt`` and their inputs ``(N, 2)``."""
        N = self.mpc.N
        pts, uref = np.empty((N + 1, 2)), np.empty((N, 2))
        sample_reference(*self._path, float(tau), self.dt, pts, uref)
        return pts, uref

    def command(self, t: float, pose, centres, radii):
        """``(v, omega, MPCResult)`` for the discs' predicted centres ``(M, N+1, 2)`` (of the
        look-ahead point's disc set) and radii ``(M,)``."""
        x, y, yaw = pose
        l = self.lookahead
        c, s = math.cos(yaw), math.sin(yaw)
        px, py = x + l * c, y + l * s
        pts, uref = self.reference(self.clock.tau if self.governed else t)
        self.clock.advance(math.hypot(pts[0, 0] - px, pts[0, 1] - py))
        res = self.mpc.solve_centres(np.array([px, py]), t, pts, uref, centres, radii)
        u1, u2 = res.u0.tolist()
        # unicycle_from_point_velocity, inlined
        return c * u1 + s * u2, (-s * u1 + c * u2) / l, res


class BatchedMPCStep:
    """Every robot's :meth:`MPCTracker.command` and safety filter (``filter_discs`` of
    :class:`~cbfrrt.control.tracking.UnicycleSafetyFilter` or
    :class:`~cbfrrt.control.lookahead_filter.LookaheadSafetyFilter`, the same for every robot) of
    one control step, in two compiled calls (:func:`cbfrrt.control.mpc_kernel.mpc_prepare_batch`,
    then :func:`~cbfrrt.control.mpc_kernel.command_batch` or
    :func:`~cbfrrt.control.mpc_kernel.lookahead_command_batch`) around each robot's
    :meth:`~cbfrrt.control.mpc.CBFMPC.finish` (solver, fallback, statistics): the same numbers as
    the per-robot calls, bit for bit (the closed loop's ``batched=False`` runs those), with
    one Python call per step instead of a dozen per robot.  Only for constant-velocity robot prediction
    (robots decide simultaneously); ``"horizon"`` prediction decides in priority order and
    takes the per-robot path.

    ``solve_time_s`` of each robot's result is its share of the first compiled call plus
    its own :meth:`~cbfrrt.control.mpc.CBFMPC.finish`.
    """

    def __init__(self, ctrls, M: int):
        R = len(ctrls)
        self.R = R
        self.idx = [i for i, (tr, _) in enumerate(ctrls) if tr is not None]
        self.active = np.array([tr is not None for tr, _ in ctrls])
        self.ctrls = ctrls
        tr0 = ctrls[self.idx[0]][0]
        m0, k0 = tr0.mpc, tr0.mpc.kernel_constants()
        self.m0, self.k0, self.lookahead = m0, k0, tr0.lookahead
        N, n = m0.N, m0.n_var
        self.Gx, self.Gu, self.Hinv = (np.zeros((R, n, n)) for _ in range(3))
        self.ub, self.reach = np.ones((R, n)), np.ones((R, n))
        self.step_s = np.zeros(R)
        K = max(len(ctrls[i][0].ref.t) for i in self.idx)
        self.path_t, self.path_x = np.zeros((R, K)), np.zeros((R, K, 2))
        self.path_dx, self.path_n = np.zeros((R, K - 1, 2)), np.full(R, 2, np.int64)
        self.v_max, self.w_max = np.ones(R), np.ones(R)
        for i in self.idx:
            tr, filt = ctrls[i]
            m, kc = tr.mpc, tr.mpc.kernel_constants()
            same = (m.N == N and m.dt == m0.dt and m.gamma == m0.gamma
                    and tr.lookahead == self.lookahead
                    and kc.bounded == k0.bounded and np.array_equal(kc.lo, k0.lo)
                    and np.array_equal(kc.hi, k0.hi)
                    and (m.exclude_far, m.drop_inactive, m.shortcut)
                    == (m0.exclude_far, m0.drop_inactive, m0.shortcut))
            if not same:
                raise ValueError("batched MPC needs the same horizon, dt, gamma, look-ahead, "
                                 "bounds and flags for every robot")
            self.Gx[i], self.Gu[i], self.Hinv[i] = kc.Gx, kc.Gu, kc.Hinv
            self.ub[i], self.reach[i], self.step_s[i] = kc.ub, kc.reach, kc.step
            t_, x_, dx_ = tr.ref.planar_arrays()
            k_ = len(t_)
            self.path_t[i, :k_], self.path_x[i, :k_], self.path_dx[i, : k_ - 1] = t_, x_, dx_
            self.path_n[i] = k_
            self.v_max[i], self.w_max[i] = filt.v_max, filt.omega_max
        rows = M * N + n
        self.p0, self.pts, self.uref = np.zeros((R, 2)), np.zeros((R, N + 1, 2)), np.zeros((R, N, 2))
        self.err, self.codes = np.zeros(R), np.zeros(R, np.int64)
        self.ms, self.n_used = np.zeros(R, np.int64), np.zeros(R, np.int64)
        self.A, self.lo, self.up = np.zeros((R, rows, n)), np.zeros((R, rows)), np.zeros((R, rows))
        self.g, self.U = np.zeros((R, n)), np.zeros((R, n))
        self.Xbar, self.prev = np.zeros((R, N + 1, 2)), np.zeros((R, N, 2))
        self.warm = np.zeros(R, bool)
        self.taus = np.zeros(R)
        self.U0 = np.zeros((R, 2))
        self.fcodes, self.v_out, self.w_out = np.zeros(R, np.int64), np.zeros(R), np.zeros(R)
        kinds = {type(ctrls[i][1]) for i in self.idx}
        if len(kinds) != 1:
            raise ValueError("batched MPC needs the same kind of safety filter for every robot")
        self.lookahead_filter = kinds == {LookaheadSafetyFilter}
        if self.lookahead_filter:
            self._lookahead_buffers(M)

    def _lookahead_buffers(self, M: int) -> None:
        """Buffers of :func:`cbfrrt.control.mpc_kernel.lookahead_command_batch` (``2M`` rows: both
        passes) and its control period, the same for every robot."""
        R = self.R
        self.W_ref, self.W_out = np.zeros((R, 2)), np.zeros((R, 2))
        self.M = M
        self.fA, self.fb = np.zeros((R, 2 * M, 2)), np.zeros((R, 2 * M))
        self.fh, self.Aw = np.zeros((R, 2 * M)), np.zeros((2 * M, 2))
        self.bw, self.viol = np.zeros(2 * M), np.zeros(2 * M)
        self.cons = np.zeros((2 * M + 4, 4))
        self.lcodes = np.zeros((R, 2), np.int64)
        dts = {self.ctrls[i][1].dt for i in self.idx}
        if len(dts) != 1:
            raise ValueError("batched MPC needs the same filter period for every robot")
        self.filter_dt = dts.pop()

    def set_reference(self, i: int, tracker: MPCTracker) -> None:
        """Robot ``i`` follows ``tracker`` (same controller, a new reference: a replan)."""
        t_, x_, dx_ = tracker.ref.planar_arrays()
        k_, K = len(t_), self.path_t.shape[1]
        if k_ > K:  # widen the padded path arrays
            grow = k_ - K
            self.path_t = np.pad(self.path_t, ((0, 0), (0, grow)))
            self.path_x = np.pad(self.path_x, ((0, 0), (0, grow), (0, 0)))
            self.path_dx = np.pad(self.path_dx, ((0, 0), (0, grow), (0, 0)))
        self.path_t[i], self.path_x[i], self.path_dx[i] = 0.0, 0.0, 0.0
        self.path_t[i, :k_], self.path_x[i, :k_], self.path_dx[i, : k_ - 1] = t_, x_, dx_
        self.path_n[i] = k_
        self.ctrls[i] = (tracker, self.ctrls[i][1])

    def step(self, t: float, poses, centres, radii, fc0, fv, r2, k):
        """``[(v, omega, filter status, MPCResult) or None per robot]`` at time ``t``.

        ``poses (R, 3)``; ``centres (R, M, N+1, 2)``, ``radii (R, M)``: each robot's MPC
        discs; ``fc0``, ``fv (R, M, 2)``, ``r2 (R, M)``, ``k (R,)``: its filter's discs.
        """
        ctrls, m0, k0 = self.ctrls, self.m0, self.k0
        for i in self.idx:
            tr = ctrls[i][0]
            self.taus[i] = tr.clock.tau if tr.governed else t
            w = tr.mpc.warm_start_ok(t)
            self.warm[i] = w
            if w:
                self.prev[i] = tr.mpc.previous_solution
        t0 = time.perf_counter()
        _mk.mpc_prepare_batch(
            self.active, poses, self.lookahead, self.taus, m0.dt,
            self.path_t, self.path_x, self.path_dx, self.path_n, centres, radii, self.prev,
            self.warm, self.Gx, self.Gu, self.Hinv, self.ub, m0.gamma, self.step_s,
            k0.bounded, k0.lo, k0.hi, self.reach, k0.S,
            m0.exclude_far, m0.drop_inactive, m0.shortcut, SHORTCUT_TOL, self.p0, self.pts,
            self.uref, self.err, self.codes, self.ms, self.n_used, self.A, self.lo, self.up,
            self.g, self.U, self.Xbar)
        share = (time.perf_counter() - t0) / len(self.idx)
        err, codes, ms, n_used = self.err.tolist(), self.codes.tolist(), self.ms.tolist(), \
            self.n_used.tolist()
        results = [None] * self.R
        for i in self.idx:
            tr = ctrls[i][0]
            tr.clock.advance(err[i])
            res = tr.mpc.finish(codes[i], ms[i], n_used[i], self.p0[i], t, self.uref[i],
                                centres[i], radii[i], bool(self.warm[i]), self.g[i],
                                self.U[i].copy(), self.A[i], self.lo[i], self.up[i],
                                time.perf_counter() - share)
            self.U0[i] = res.u0
            results[i] = res
        if self.lookahead_filter:
            return self._lookahead_commands(t, poses, fc0, fv, r2, k, results)
        _mk.command_batch(self.active, poses, self.U0, self.lookahead, t,
                          fc0, fv, r2, k, self.v_max, self.w_max, FEAS_TOL, POINT_TOL,
                          self.fcodes, self.v_out, self.w_out)
        fcodes, v_out, w_out = self.fcodes.tolist(), self.v_out.tolist(), self.w_out.tolist()
        out = [None] * self.R
        n_rows = r2.shape[1]
        for i in self.idx:
            filt = ctrls[i][1]
            v, w, status = filt.record_compiled(fcodes[i], v_out[i], n_rows, w_out[i])
            out[i] = (v, w, status, results[i])
        return out

    def _lookahead_commands(self, t, poses, fc0, fv, r2, k, results):
        _mk.lookahead_command_batch(self.active, poses, self.U0, self.lookahead, t,
                                    self.filter_dt, fc0, fv, r2, k, self.v_max, self.w_max,
                                    KERNEL_TOLS, self.lcodes, self.W_ref, self.W_out, self.fA,
                                    self.fb, self.fh, self.Aw, self.bw, self.cons, self.viol)
        codes = self.lcodes.tolist()
        out = [None] * self.R
        for i in self.idx:
            filt = self.ctrls[i][1]
            v, w, status = filt.record_compiled(codes[i][0], codes[i][1], self.M,
                                                self.W_ref[i].copy(), self.W_out[i].copy(),
                                                self.fA[i], self.fb[i], self.fh[i])
            out[i] = (v, w, status, results[i])
        return out

"""Tracking a planned path with CBF-MPC on the look-ahead point, one robot or all at once.

:class:`MPCTracker` is one robot's controller (reference sampling, time governor,
:class:`cbfrrt.control.mobile.mpc.CBFMPC`, inverse near-identity map); :class:`BatchedMPCStep` runs
every robot's tracker and chassis filter of a control step through two compiled calls
(:mod:`cbfrrt.control.mobile.mpc_kernel`).  Pure computation: no I/O, no MuJoCo.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from cbfrrt.control.mobile import mpc_kernel as _mk
from cbfrrt.control.mobile.mpc import (
    COMPILED_MAX_ITER,
    FALLBACKS,
    CBFMPC,
    MPCResult,
    MPCStatus,
)
from cbfrrt.control.mobile.mpc_kernel import sample_reference
from cbfrrt.control.mobile.tracking import PathReference, TimeGovernor
from cbfrrt.planning.cbf.safety_filter import FEAS_TOL, POINT_TOL
from cbfrrt.planning.compiled_steer import KERNEL_TOLS

MPC_STATUS = tuple(MPCStatus)  # BatchedMPCStep.status: an index into this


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
    :class:`~cbfrrt.control.mobile.tracking.UnicycleSafetyFilter` or
    :class:`~cbfrrt.control.mobile.lookahead_filter.LookaheadSafetyFilter`, the same for every robot) of
    one control step, in two compiled calls (:func:`cbfrrt.control.mobile.mpc_kernel.mpc_prepare_batch`,
    then :func:`~cbfrrt.control.mobile.mpc_kernel.command_batch` or
    :func:`~cbfrrt.control.mobile.mpc_kernel.lookahead_command_batch`) around each robot's
    :meth:`~cbfrrt.control.mobile.mpc.CBFMPC.finish` (solver, fallback, statistics): the same numbers as
    the per-robot calls, bit for bit (the closed loop's ``batched=False`` runs those), with
    one Python call per step instead of a dozen per robot.  Only for constant-velocity robot prediction
    (robots decide simultaneously); ``"horizon"`` prediction decides in priority order and
    takes the per-robot path.

    ``solve_time_s`` of each robot's result is its share of the first compiled call plus
    its own :meth:`~cbfrrt.control.mobile.mpc.CBFMPC.finish`.
    """

    def __init__(self, ctrls, M: int):
        R = len(ctrls)
        self.R = R
        self.idx = [i for i, (tr, _) in enumerate(ctrls) if tr is not None]
        active = np.array([tr is not None for tr, _ in ctrls])
        self.ctrls = ctrls
        tr0 = ctrls[self.idx[0]][0]
        self.m0, self.lookahead = tr0.mpc, tr0.lookahead
        self.stack = self._stack(R)
        N, n = self.N, self.m0.n_var
        K = max(len(ctrls[i][0].ref.t) for i in self.idx)
        self.paths = _mk.Paths(np.zeros((R, K)), np.zeros((R, K, 2)), np.zeros((R, K - 1, 2)),
                               np.full(R, 2, np.int64))
        self.v_max, self.w_max = np.ones(R), np.ones(R)
        for i in self.idx:
            tr, filt = ctrls[i]
            self._set_path(i, tr)
            self.v_max[i], self.w_max[i] = filt.v_max, filt.omega_max
        rows = M * N + n
        self.robots = _mk.Robots(active, np.zeros((R, 3)), self.lookahead, np.zeros(R),
                                 np.zeros((R, N, 2)), np.zeros(R, bool))
        self.out = _mk.BatchBuffers(
            np.zeros((R, 2)), np.zeros((R, N + 1, 2)), np.zeros((R, N, 2)), np.zeros(R),
            np.zeros(R, np.int64), np.zeros(R, np.int64), np.zeros(R, np.int64),
            _mk.MPCBuffers(np.zeros((R, rows, n)), np.zeros((R, rows)), np.zeros((R, rows)),
                           np.zeros((R, n)), np.zeros((R, n)), np.zeros((R, N + 1, 2))),
            np.zeros((R, N + 1, 2)))
        self.cmd_out = _mk.CommandBuffers(np.zeros(R, np.int64), np.zeros(R), np.zeros(R))
        kinds = {getattr(ctrls[i][1], "disc_kernel", None) for i in self.idx}
        if len(kinds) != 1 or None in kinds:
            raise ValueError("batched MPC needs the same compiled safety filter "
                             "(disc_kernel) for every robot")
        self.lookahead_filter = kinds == {"lookahead"}
        if self.lookahead_filter:
            self._lookahead_buffers(M)
        self._state(R)

    @property
    def N(self) -> int:
        """The horizon: every robot's MPC's (:attr:`cbfrrt.control.mobile.mpc.CBFMPC.config`)."""
        return self.m0.N

    def _stack(self, R: int) -> _mk.MPCStack:
        """Every robot's MPC configuration (:class:`cbfrrt.control.mobile.mpc_kernel.MPCStack`),
        checked to share the horizon, step, decay, look-ahead, bounds and flags."""
        c0, n = self.m0.config, self.m0.n_var
        Gx, Gu, Hinv = (np.zeros((R, n, n)) for _ in range(3))
        ub, reach, step = np.ones((R, n)), np.ones((R, n)), np.zeros(R)
        for i in self.idx:
            tr = self.ctrls[i][0]
            c = tr.mpc.config
            same = (c.horizon == c0.horizon and c.dt == c0.dt and c.gamma == c0.gamma
                    and tr.lookahead == self.lookahead
                    and c.bounded == c0.bounded and np.array_equal(c.lo, c0.lo)
                    and np.array_equal(c.hi, c0.hi)
                    and (c.exclude_far, c.drop_inactive, c.shortcut)
                    == (c0.exclude_far, c0.drop_inactive, c0.shortcut))
            if not same:
                raise ValueError("batched MPC needs the same horizon, dt, gamma, look-ahead, "
                                 "bounds and flags for every robot")
            Gx[i], Gu[i], Hinv[i] = c.Gx, c.Gu, c.Hinv
            ub[i], reach[i], step[i] = c.ub, c.reach, c.step
        return _mk.MPCStack(c0, Gx, Gu, Hinv, ub, reach, step)

    def _lookahead_buffers(self, M: int) -> None:
        """Buffers of :func:`cbfrrt.control.mobile.mpc_kernel.lookahead_command_batch` (``2M`` rows: both
        passes) and its control period, the same for every robot."""
        R = self.R
        self.M = M
        self.la_out = _mk.LookaheadBuffers(
            np.zeros((R, 2), np.int64), np.zeros((R, 2)), np.zeros((R, 2)),
            np.zeros((R, 2 * M, 2)), np.zeros((R, 2 * M)), np.zeros((R, 2 * M)),
            np.zeros((2 * M, 2)), np.zeros(2 * M), np.zeros((2 * M + 4, 4)), np.zeros(2 * M))
        dts = {self.ctrls[i][1].dt for i in self.idx}
        if len(dts) != 1:
            raise ValueError("batched MPC needs the same filter period for every robot")
        self.filter_dt = dts.pop()

    def _set_path(self, i: int, tracker: MPCTracker) -> None:
        """Robot ``i``'s row of :attr:`paths`: ``tracker``'s reference, padded."""
        t_, x_, dx_ = tracker.ref.planar_arrays()
        k_ = len(t_)
        P = self.paths
        P.t[i, :k_], P.x[i, :k_], P.dx[i, : k_ - 1] = t_, x_, dx_
        P.n[i] = k_

    def set_reference(self, i: int, tracker: MPCTracker) -> None:
        """Robot ``i`` follows ``tracker`` (same controller, a new reference: a replan)."""
        k_, P = len(tracker.ref.planar_arrays()[0]), self.paths
        grow = k_ - P.t.shape[1]
        if grow > 0:  # widen the padded path arrays
            self.paths = P = P._replace(t=np.pad(P.t, ((0, 0), (0, grow))),
                                        x=np.pad(P.x, ((0, 0), (0, grow), (0, 0))),
                                        dx=np.pad(P.dx, ((0, 0), (0, grow), (0, 0))))
        P.t[i], P.x[i], P.dx[i] = 0.0, 0.0, 0.0
        self._set_path(i, tracker)
        self.ctrls[i] = (tracker, self.ctrls[i][1])
        s = self.state  # the new tracker's clock; the MPC (the same) keeps its linearisation
        s.tau[i], s.governed[i], s.e_max[i] = tracker.clock.tau, tracker.governed, \
            tracker.clock.e_max

    def _state(self, R: int) -> None:
        """The per-robot state and results the batch owns during a run
        (:class:`cbfrrt.control.mobile.mpc_kernel.BatchState`) and the compiled solve's
        settings (:class:`~cbfrrt.control.mobile.mpc_kernel.SolveStack`), read from each
        robot's tracker and MPC; :meth:`sync` hands the state back to them."""
        N, n = self.N, self.m0.n_var
        H, lb = np.zeros((R, n, n)), np.zeros((R, n))
        self.state = _mk.BatchState(np.zeros((R, N, 2)), np.full(R, np.nan), np.zeros(R),
                                    np.zeros(R, bool), np.ones(R), np.zeros((R, 2)),
                                    np.zeros((R, N + 1, 2)),
                                    np.zeros((R, len(_mk.BATCH_STATS)), np.int64))
        backends = {self.ctrls[i][0].mpc.backend_name for i in self.idx}
        tols = {self.ctrls[i][0].mpc.polish_tol for i in self.idx}
        if len(backends) != 1 or len(tols) != 1:
            raise ValueError("batched MPC needs the same backend and tolerance for every robot")
        for i in self.idx:
            tr = self.ctrls[i][0]
            H[i], lb[i] = tr.mpc.H, -self.stack.ub[i]
            self._load(i, tr)
        self.solve = _mk.SolveStack(H, lb, backends == {"compiled"}, tols.pop(),
                                    COMPILED_MAX_ITER)
        self.robots = self.robots._replace(prev_U=self.state.prev_U)
        self.solve_s = np.zeros(R)
        self.status = np.zeros(R, np.int64)  # MPC_STATUS index of each robot's step
        self.fallback = np.zeros(R, np.int64)  # FALLBACKS index
        self.finished: dict[int, MPCResult] = {}  # this step's results made by Python

    def _load(self, i: int, tr: MPCTracker) -> None:
        """Robot ``i``'s clock and linearisation from its tracker and MPC into :attr:`state`."""
        s = self.state
        s.tau[i], s.governed[i], s.e_max[i] = tr.clock.tau, tr.governed, tr.clock.e_max
        prev = tr.mpc.previous_solution
        s.prev_t[i] = np.nan if prev is None else tr.mpc.previous_time
        if prev is not None:
            s.prev_U[i] = prev

    def sync(self) -> None:
        """Hand the state the batch keeps back to each robot's objects: its clock, its MPC's
        previous solution and the statistics counted in the kernel (then zeroed here)."""
        s = self.state
        for i in self.idx:
            tr = self.ctrls[i][0]
            tr.clock.tau = float(s.tau[i])
            if np.isnan(s.prev_t[i]):
                tr.mpc.reset()
            else:
                tr.mpc.set_previous_solution(s.prev_U[i].copy(), float(s.prev_t[i]))
            st = tr.mpc.stats
            for name, v in zip(_mk.BATCH_STATS, s.stats[i].tolist(), strict=True):
                setattr(st, name, getattr(st, name) + v)
        s.stats[:] = 0

    def result(self, i: int) -> MPCResult:
        """Robot ``i``'s :class:`~cbfrrt.control.mobile.mpc.MPCResult` of the last step
        (made on request from the arrays for a step the kernel finished)."""
        if i in self.finished:
            return self.finished[i]
        s, q = self.state, self.out
        return MPCResult(u0=s.U0[i].copy(), U=s.prev_U[i].copy(), X_pred=s.X_pred[i].copy(),
                         status=MPCStatus.SOLVED, solve_time_s=float(self.solve_s[i]),
                         n_constraints=int(q.ms[i]), fallback_used="none",
                         solver="unconstrained" if q.codes[i] == _mk.SHORTCUT
                         else self.m0.backend_name, n_discs=self.M_all,
                         n_discs_used=int(q.n_used[i]),
                         linearised_about="previous" if self.robots.warm[i] else "reference")

    def step(self, t: float, poses, discs: _mk.DiscSets, fd: _mk.FilterDiscs, all_pairs=None):
        """``[(v, omega, filter status) or None per robot]`` at time ``t``; the MPC's
        inputs, predictions, statuses and solve times in :attr:`state`, :attr:`status`,
        :attr:`fallback` and :attr:`solve_s` (:meth:`result`: one robot's result).

        ``poses (R, 3)``; ``discs``: each robot's MPC discs; ``fd``: its filter's discs.
        ``all_pairs``: when those are only the neighbours that can matter
        (:func:`cbfrrt.control.mobile.mpc_kernel.neighbour_predictions`), a function of no
        argument that returns every robot's discs against every other robot, ``(DiscSets,
        FilterDiscs)``: what the MPC's fallback (its own safety filter) sees, so that its
        answers are those of all pairs.
        """
        out, state = self.out, self.state
        rb = self.robots = self.robots._replace(poses=poses)
        self.M_all = discs.centres.shape[1]
        t0 = time.perf_counter()
        _mk.mpc_step_batch(t, self.stack, self.solve, self.paths, rb, discs, out, state)
        self.solve_s[:] = (time.perf_counter() - t0) / len(self.idx)
        self.status[:] = 0
        self.fallback[:] = 0
        self.finished = {}
        codes = out.codes
        rest = np.flatnonzero(rb.active & (codes != _mk.SHORTCUT) & (codes != _mk.SOLVED_QP))
        for i in rest.tolist():
            self._finish(i, t, discs, all_pairs)
        cmd = _mk.Commands(rb.active, poses, state.U0, self.lookahead, self.v_max, self.w_max)
        if self.lookahead_filter:
            return self._lookahead_commands(t, cmd, fd)
        _mk.command_batch(cmd, t, fd, FEAS_TOL, POINT_TOL, self.cmd_out)
        fcodes, v_out, w_out = (self.cmd_out.codes.tolist(), self.cmd_out.v.tolist(),
                                self.cmd_out.w.tolist())
        res = [None] * self.R
        n_rows = fd.r2.shape[1]
        for i in self.idx:
            res[i] = self.ctrls[i][1].record_compiled(fcodes[i], v_out[i], n_rows, w_out[i])
        return res

    def _finish(self, i: int, t: float, discs: _mk.DiscSets, all_pairs) -> None:
        """Robot ``i``'s step that the kernel left to Python (a QP for ProxSuite or DAQP, a
        failed compiled solve, an infeasible step): :meth:`CBFMPC.finish`, its result
        written into the arrays."""
        t_call = time.perf_counter()
        q, rb, s, M_all = self.out.qp, self.robots, self.state, self.M_all
        out = self.out
        tr = self.ctrls[i][0]
        inp = _mk.MPCInputs(out.p0[i], out.pts[i], out.uref[i], s.prev_U[i].copy(),
                            bool(rb.warm[i]))
        bufs = _mk.MPCBuffers(q.A[i], q.lo[i], q.up[i], q.g[i], q.U[i].copy(), q.Xbar[i])
        nd = int(discs.n[i])
        everyone = None
        if all_pairs is not None and nd < M_all:
            def everyone():
                d = all_pairs()[0]
                return _mk.Discs(d.centres[i], d.radii[i])
        res = tr.mpc.finish(int(out.codes[i]), int(out.ms[i]), int(out.n_used[i]), inp, t,
                            _mk.Discs(discs.centres[i, :nd], discs.radii[i, :nd]), bufs,
                            t_call, everyone, M_all)
        res.solve_time_s += self.solve_s[i]
        self.solve_s[i] = res.solve_time_s
        if res.status is MPCStatus.SOLVED:
            s.prev_U[i], s.prev_t[i] = res.U, t
        else:
            s.prev_t[i] = np.nan
        s.U0[i], s.X_pred[i] = res.u0, res.X_pred
        self.status[i] = MPC_STATUS.index(res.status)
        self.fallback[i] = FALLBACKS.index(res.fallback_used)
        self.finished[i] = res

    def _lookahead_commands(self, t, cmd, fd):
        """The look-ahead point filters; a robot they leave undecided is solved from its
        own rows (its neighbours': the rows left out hold on the whole box, and the
        solver's reduction drops such rows first, ``SafetyFilter.reduce``)."""
        lo = self.la_out
        _mk.lookahead_command_batch(cmd, t, self.filter_dt, fd, KERNEL_TOLS, lo)
        codes, n_rows = lo.codes.tolist(), fd.n.tolist()
        out = [None] * self.R
        for i in self.idx:
            filt = self.ctrls[i][1]
            out[i] = filt.record_compiled(codes[i][0], codes[i][1], n_rows[i],
                                          lo.W_ref[i].copy(), lo.W_out[i].copy(),
                                          lo.A[i], lo.b[i], lo.h[i])
        return out

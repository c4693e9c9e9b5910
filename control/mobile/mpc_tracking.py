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
from cbfrrt.control.mobile.mpc import CBFMPC
from cbfrrt.control.mobile.mpc_kernel import sample_reference
from cbfrrt.control.mobile.tracking import PathReference, TimeGovernor
from cbfrrt.planning.cbf.safety_filter import FEAS_TOL, POINT_TOL
from cbfrrt.planning.compiled_steer import KERNEL_TOLS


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
        self.U0 = np.zeros((R, 2))
        self.cmd_out = _mk.CommandBuffers(np.zeros(R, np.int64), np.zeros(R), np.zeros(R))
        kinds = {getattr(ctrls[i][1], "disc_kernel", None) for i in self.idx}
        if len(kinds) != 1 or None in kinds:
            raise ValueError("batched MPC needs the same compiled safety filter "
                             "(disc_kernel) for every robot")
        self.lookahead_filter = kinds == {"lookahead"}
        if self.lookahead_filter:
            self._lookahead_buffers(M)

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

    def step(self, t: float, poses, discs: _mk.DiscSets, fd: _mk.FilterDiscs, all_pairs=None):
        """``[(v, omega, filter status, MPCResult) or None per robot]`` at time ``t``.

        ``poses (R, 3)``; ``discs``: each robot's MPC discs; ``fd``: its filter's discs.
        ``all_pairs``: when those are only the neighbours that can matter
        (:func:`cbfrrt.control.mobile.mpc_kernel.neighbour_predictions`), a function of no
        argument that returns every robot's discs against every other robot, ``(DiscSets,
        FilterDiscs)``: what the MPC's fallback (its own safety filter) sees, so that its
        answers are those of all pairs.
        """
        ctrls, out = self.ctrls, self.out
        rb = self.robots = self.robots._replace(poses=poses)
        for i in self.idx:
            tr = ctrls[i][0]
            rb.taus[i] = tr.clock.tau if tr.governed else t
            w = tr.mpc.warm_start_ok(t)
            rb.warm[i] = w
            if w:
                rb.prev_U[i] = tr.mpc.previous_solution
        t0 = time.perf_counter()
        _mk.mpc_prepare_batch(self.stack, self.paths, rb, discs, out)
        share = (time.perf_counter() - t0) / len(self.idx)
        err, codes, ms, n_used, n_d = (out.err.tolist(), out.codes.tolist(), out.ms.tolist(),
                                       out.n_used.tolist(), discs.n.tolist())
        q = out.qp
        M_all = discs.centres.shape[1]
        results = [None] * self.R
        warm = rb.warm.tolist()
        for i in self.idx:
            tr = ctrls[i][0]
            tr.clock.advance(err[i])
            if codes[i] == _mk.SHORTCUT:
                res = tr.mpc.shortcut(out.p0[i], q.U[i].copy(), t, ms[i], n_used[i], M_all,
                                      warm[i], time.perf_counter() - share,
                                      out.X_pred[i].copy())
                self.U0[i] = res.u0
                results[i] = res
                continue
            inp = _mk.MPCInputs(out.p0[i], out.pts[i], out.uref[i], rb.prev_U[i],
                                bool(rb.warm[i]))
            bufs = _mk.MPCBuffers(q.A[i], q.lo[i], q.up[i], q.g[i], q.U[i].copy(), q.Xbar[i])
            nd = n_d[i]
            everyone = None
            if all_pairs is not None and nd < M_all:
                def everyone(i=i):
                    d = all_pairs()[0]
                    return _mk.Discs(d.centres[i], d.radii[i])
            res = tr.mpc.finish(codes[i], ms[i], n_used[i], inp, t,
                                _mk.Discs(discs.centres[i, :nd], discs.radii[i, :nd]), bufs,
                                time.perf_counter() - share, everyone, M_all)
            self.U0[i] = res.u0
            results[i] = res
        cmd = _mk.Commands(rb.active, poses, self.U0, self.lookahead, self.v_max, self.w_max)
        if self.lookahead_filter:
            return self._lookahead_commands(t, cmd, fd, results)
        _mk.command_batch(cmd, t, fd, FEAS_TOL, POINT_TOL, self.cmd_out)
        fcodes, v_out, w_out = (self.cmd_out.codes.tolist(), self.cmd_out.v.tolist(),
                                self.cmd_out.w.tolist())
        out = [None] * self.R
        n_rows = fd.r2.shape[1]
        for i in self.idx:
            filt = ctrls[i][1]
            v, w, status = filt.record_compiled(fcodes[i], v_out[i], n_rows, w_out[i])
            out[i] = (v, w, status, results[i])
        return out

    def _lookahead_commands(self, t, cmd, fd, results):
        """The look-ahead point filters; a robot they leave undecided is solved from its
        own rows (its neighbours': the rows left out hold on the whole box, and the
        solver's reduction drops such rows first, ``SafetyFilter.reduce``)."""
        lo = self.la_out
        _mk.lookahead_command_batch(cmd, t, self.filter_dt, fd, KERNEL_TOLS, lo)
        codes, n_rows = lo.codes.tolist(), fd.n.tolist()
        out = [None] * self.R
        for i in self.idx:
            filt = self.ctrls[i][1]
            v, w, status = filt.record_compiled(codes[i][0], codes[i][1], n_rows[i],
                                                lo.W_ref[i].copy(), lo.W_out[i].copy(),
                                                lo.A[i], lo.b[i], lo.h[i])
            out[i] = (v, w, status, results[i])
        return out

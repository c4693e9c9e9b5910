"""A mobile run's controllers, computing only: per robot a tracker (plain, Kanayama or
CBF-MPC on the look-ahead point) behind a CBF safety filter (:func:`make_controllers`),
and :class:`MobileControl`, which turns the measured poses of each control period into
every robot's filtered ``(v, omega)``, checks the goals and triggers bounded waiting
(:class:`cbfrrt.control.mobile.replan.Replanner`). The closed loop that owns MuJoCo is
:mod:`cbfrrt.sim.mobile.loop`.
"""

from __future__ import annotations

import math

import numpy as np

from cbfrrt.control.mobile import bookkeeping as _bk
from cbfrrt.control.mobile.lookahead_filter import LookaheadSafetyFilter
from cbfrrt.control.mobile.mpc import CBFMPC
from cbfrrt.control.mobile.mpc_steps import MPCSteps
from cbfrrt.control.mobile.mpc_tracking import MPCTracker
from cbfrrt.control.mobile.tracking import PathReference, PointTracker, UnicycleSafetyFilter, UnicycleTracker
from cbfrrt.control.reference import extend_to_goal, goal_gap, heading_towards, mean_speed
from cbfrrt.planning.cbf.safety_filter import QPStatus
from cbfrrt.planning.mobile.barriers import DiscBarrier
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs


def control_period(sim) -> tuple[int, float]:
    """Physics steps per control period and the period [s] (``sim``: the scenario's)."""
    n_phys = max(1, round(sim.control_dt / sim.physics_dt))
    return n_phys, n_phys * sim.physics_dt


def mpc_box(robot, spec, lookahead: float, u_max: float | None) -> float:
    """Per-axis bound on the look-ahead point velocity [m/s].

    ``u_max`` when given; else the robot's ``u_max`` lowered to the largest box the wheels
    follow without saturating: with ``v = e.u`` and ``omega = n.u / l`` a wheel rim moves at
    ``|v| + |omega| b / 2 <= |u| sqrt(1 + (b / 2l)^2)``, and ``|u| <= sqrt(2) a`` on the box.
    """
    if u_max is not None:
        return float(u_max)
    c = math.sqrt(1.0 + (spec.track / (2.0 * lookahead)) ** 2)
    return float(min(robot.u_max, spec.max_speed / (math.sqrt(2.0) * c)))


def make_controllers(scn, plans, scene, dt_ctrl):
    """A tracker and a safety filter per robot (``None`` tracker: no plan, stays put);
    ``scene.robots``: the robots' :class:`cbfrrt.sim.mobile.scene.DiffDriveSpec` (wheel limits)."""
    l = scn.sim.lookahead
    lo = np.array([scn.bounds[0], scn.bounds[2]])
    hi = np.array([scn.bounds[1], scn.bounds[3]])
    m = scn.sim.mpc
    ctrls = []
    for i, p in enumerate(plans):
        spec = scene.robots[i]
        mpc = None
        if p.result.success and scn.sim.tracker == "mpc":
            mpc = CBFMPC(dt=dt_ctrl, horizon=m.horizon, u_max=mpc_box(p.spec, spec, l, m.u_max),
                         state_lo=lo, state_hi=hi, Q=m.Q, R=m.R, P=m.P, gamma=m.gamma,
                         backend=m.backend)
        tracker = make_tracker(scn, p, dt_ctrl, mpc) if p.result.success else None
        r = p.spec.radius + scn.sim.safety_margin
        w_max = spec.max_omega if scn.sim.omega_max is None else min(spec.max_omega,
                                                                      scn.sim.omega_max)
        if scn.sim.filter_point == "lookahead":
            discs = ConstantVelocityDiscs.from_circles(scn.circles(), inflate=r + l)
            filt = LookaheadSafetyFilter(DiscBarrier(discs, scn.sim.filter_k), l,
                                         v_max=spec.max_speed, omega_max=w_max, dt=dt_ctrl)
        else:
            discs = ConstantVelocityDiscs.from_circles(scn.circles(), inflate=r)
            filt = UnicycleSafetyFilter(DiscBarrier(discs, scn.sim.filter_k),
                                        v_max=spec.max_speed, omega_max=w_max)
        ctrls.append((tracker, filt))
    return ctrls


def make_tracker(scn, p, dt_ctrl: float, mpc: CBFMPC | None = None):
    """The tracker of plan ``p`` (``mpc``: CBF-MPC tracking with that controller), its
    reference time at the plan's start (a replan starts at the time it was made)."""
    ref = PathReference(*reference_to_goal(p))
    if mpc is not None:
        tracker = MPCTracker(ref, mpc, scn.sim.lookahead,
                             governed=scn.sim.mpc.reference_time == "governed")
    elif p.spec.kind == "unicycle":
        tracker = UnicycleTracker(ref, dt_ctrl)
    else:
        tracker = PointTracker(ref, scn.sim.lookahead, dt_ctrl, e_max=scn.sim.governor_e_max)
    tracker.clock.tau = float(ref.t[0])
    return tracker


def reference_to_goal(p) -> tuple[np.ndarray, np.ndarray]:
    """The planned path, extended by a straight segment from its last sub-node (already in
    the goal region) to the goal centre, at the plan's mean speed: the tracker then settles
    inside the goal region instead of on its rim. A unicycle's reference heads along the
    segment (Kanayama's law cannot follow a reference moving sideways to its heading)."""
    t, x = p.result.path_t, p.result.path_x
    goal = np.array(p.spec.goal, float)
    if goal_gap(x, goal, slice(0, 2)) < 1e-9 or len(t) < 2:
        return t, x
    t, x = extend_to_goal(t, x, goal, slice(0, 2), max(mean_speed(t, x), 1e-3))
    if x.shape[1] == 3:
        x[-1, 2] = heading_towards(x[-2], goal)
    return t, x


class MobileControl:
    """Every robot's tracker and safety filter, the goal checks and bounded waiting: what
    :class:`cbfrrt.sim.mobile.loop.MobileLoop` asks each control period, given the measured
    poses (``pl``) and time."""

    def __init__(self, scn, plans, ctrls, dt: float, replanner, batched: bool = True):
        """``ctrls``: :func:`make_controllers`' pairs (perhaps perturbed); ``replanner``: a
        :class:`~cbfrrt.control.mobile.replan.Replanner` of ``plans``; ``batched=False`` runs the
        constant-velocity CBF-MPC one robot at a time (the batched step's reference)."""
        self.scn, self.dt, self.ctrls = scn, dt, ctrls
        self.plans = list(plans)  # a replan replaces its robot's entry here, not the caller's
        self.replanner = replanner
        self.planned = np.array([p.result.success for p in plans])
        t_plan_end = max(p.result.path_t[-1] for p in plans if p.result.success)
        # A robot held near the end still gets one whole stall window (bounded waiting).
        t_max = t_plan_end + scn.sim.extra_time_s + (scn.sim.replan_after_s
                                                     if scn.sim.max_replans else 0.0)
        self.n_steps = int(np.ceil(t_max / self.dt))
        R = self.R = len(plans)
        self._cmd = np.zeros((self.n_steps + 1, R, 2))  # row k - 1: period k's commands sent
        self._v, self._w = np.zeros(R), np.zeros(R)  # the per-robot path's commands
        self.filter_active, self.filter_infeasible = [0] * R, [0] * R
        self.reached, self.t_reached = [False] * R, [math.nan] * R
        self.waiting = [i for i in range(R) if self.planned[i]]  # planned, not at the goal
        self.goals = [(float(r.goal[0]), float(r.goal[1]), float(r.goal_radius))
                      for r in scn.robots]
        # The goal test's screen (bookkeeping.near_goals): only robots within a hair of
        # their goal run the exact test.
        self._goal_xy = np.array([g[:2] for g in self.goals], float).reshape(R, 2)
        self._goal_r2 = _bk.screen2([g[2] for g in self.goals]).reshape(R)
        self._near = np.zeros(R, np.bool_)
        # Decision order within a step: priority order (matters for "horizon" prediction).
        self.order = sorted(range(R), key=lambda i: (self.plans[i].priority, i))
        self.mpc = (MPCSteps(scn, self.plans, self.ctrls, self.dt, self.n_steps + 1, batched)
                    if scn.sim.tracker == "mpc" else None)

    def command(self, k: int, t: float, poses, velocities, send_all) -> None:
        """Control period ``k`` at time ``t``: every robot's filtered command, handed to
        ``send_all(v, omega)`` (arrays of every robot), which returns the ``(R, 2)`` actually
        sent (logged); ``poses``: the measured ``(R, 3)``; ``velocities``: the measured
        ``(R, 2)`` ``(v, omega)`` (read by the CBF-MPC only). Robots without a plan stay
        put (zero command)."""
        mpc = self.mpc
        if mpc is not None:
            mpc.predict(t, poses, velocities)
            if mpc.batch is not None:
                v, w, statuses = mpc.batch_commands(k)
                active, infeasible, solved = self.filter_active, self.filter_infeasible, QPStatus.SOLVED
                for i, status in statuses:  # the counts of _count, inlined
                    if status is solved:
                        active[i] += 1
                    elif not status.ok:
                        infeasible[i] += 1
                self._log(k, send_all(v, w))
                mpc.end_step()
                return
        pl = [tuple(p) for p in np.asarray(poses).tolist()]
        v, w = self._v, self._w
        v[:], w[:] = 0.0, 0.0
        for i in self.order:
            tracker, filt = self.ctrls[i]
            if tracker is None:  # no plan: stays at its start
                continue
            if mpc is not None:
                v[i], w[i], status = mpc.command(k, i, t, pl[i], tracker, filt)
            else:
                vi, wi = tracker.command(t, pl[i])
                v[i], w[i], status = filt.filter(t, pl[i], vi, wi)
            self._count(i, status)
        self._log(k, send_all(v, w))
        if mpc is not None:
            mpc.end_step()

    def _count(self, i: int, status) -> None:
        if status is QPStatus.SOLVED:
            self.filter_active[i] += 1
        elif not status.ok:
            self.filter_infeasible[i] += 1

    def _log(self, k: int, sent) -> None:
        if k > len(self._cmd):
            self._cmd = np.concatenate([self._cmd, np.zeros_like(self._cmd)])
        self._cmd[k - 1] = sent

    def after_step(self, k: int, t: float, poses) -> bool:
        """The goals reached and the replans due after period ``k`` (``poses (R, 3)``);
        True: every robot with a plan is at its goal."""
        poses = np.ascontiguousarray(poses, float)
        near = (np.flatnonzero(self._near).tolist()
                if _bk.near_goals(poses, self._goal_xy, self._goal_r2, self._near) else ())
        for i in near:  # the exact test
            x, y = float(poses[i, 0]), float(poses[i, 1])
            gx, gy, gr = self.goals[i]
            if not self.reached[i] and math.hypot(x - gx, y - gy) <= gr:
                self.reached[i] = True
                self._goal_r2[i] = -1.0  # screened out from now on
                self.t_reached[i] = t
                if i in self.waiting:
                    self.waiting.remove(i)
        if self.replanner.enabled:
            due = self.replanner.due(poses, self.waiting)
            if due:
                pl = [tuple(p) for p in poses.tolist()]
                for i in due:
                    newp = self.replanner.replan(i, t, pl, self.plans)
                    if newp is not None:
                        self._follow(k, i, t, newp)
        return not self.waiting

    def _follow(self, k: int, i: int, t: float, newp) -> None:
        """Robot ``i`` follows the replan ``newp`` from now on; the run grows to its end."""
        scn = self.scn
        self.plans[i] = newp
        old, filt = self.ctrls[i]
        self.ctrls[i] = (make_tracker(scn, newp, self.dt, old.mpc if self.mpc else None), filt)
        if self.mpc is not None and self.mpc.batch is not None:
            self.mpc.batch.set_reference(i, self.ctrls[i][0])
        t_end = newp.result.path_t[-1] + scn.sim.extra_time_s + scn.sim.replan_after_s
        grow = k + 1 + int(np.ceil((t_end - t) / self.dt)) - (self.n_steps + 1)
        if grow > 0:
            self.n_steps += grow
            if self.mpc is not None:
                self.mpc.grow(grow)

    def commands(self, n: int) -> np.ndarray:
        """The wheel commands ``(n, R, 2)`` (the last row, after the final step, zero)."""
        cmd = np.zeros((n, self.R, 2))
        if n > 1:
            cmd[: n - 1] = self._cmd[: n - 1]
        return cmd

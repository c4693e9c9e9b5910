"""Closed-loop execution of mobile plans in MuJoCo (:func:`cbfrrt.sim.loop.run`), with
clearances (planar, from MuJoCo's geoms) and contacts measured by MuJoCo
(:class:`cbfrrt.sim.monitors.MobileMonitor`).

Every control period each robot's tracker (``sim.tracker``: ``"plain"``, or ``"mpc"``,
CBF-MPC on the look-ahead point, :class:`MPCSteps`) computes ``(v, omega)`` and a CBF
safety filter (``sim.filter_point``: on the chassis centre or the look-ahead point; gain
``sim.filter_k``, radii ``+ sim.safety_margin``; the circles, and with CBF-MPC the other
robots) filters it. A robot without a plan
stays at its start; the others run and see it.
"""

from __future__ import annotations

import collections
import math

import mujoco
import numpy as np

from cbfrrt.control import mpc_kernel as _mk
from cbfrrt.control.lookahead_filter import LookaheadSafetyFilter
from cbfrrt.control.mpc import CBFMPC, MPCStatus, horizon_discs, predicted_discs
from cbfrrt.control.mpc_kernel import constant_velocity_predictions
from cbfrrt.control.mpc_tracking import BatchedMPCStep, MPCTracker
from cbfrrt.control.reference import (
    distance_to_polyline,
    extend_to_goal,
    goal_gap,
    heading_towards,
    mean_speed,
)
from cbfrrt.control.tracking import PathReference, PointTracker, UnicycleSafetyFilter, UnicycleTracker
from cbfrrt.experiments.artifacts import video as _video
from cbfrrt.experiments.errors import RunFailed
from cbfrrt.experiments.runs.mobile import replan, with_result
from cbfrrt.planning import kernels as _fk
from cbfrrt.planning.barriers import DiscBarrier
from cbfrrt.planning.obstacles import ConstantVelocityDiscs, DiscUnion
from cbfrrt.planning.safety_filter import QPStatus
from cbfrrt.sim import clearance_kernel as _ck
from cbfrrt.sim import loop
from cbfrrt.sim.monitors import MOBILE_CLEARANCE_MEASURE, MobileMonitor
from cbfrrt.sim.scene import DiffDriveSpec, build_mobile_scene

# Visual geoms of the robot that the chassis covers from above (assets/diffdrive): the top
# camera never sees them, and each costs ~90 us a frame with the software rasteriser.
UNDER_CHASSIS = ("wheel_visual", "caster_front_visual", "caster_back_visual")
NEAR_M = 1.0  # [m] chassis gap within which another robot can be what holds a robot


def build_scene(scn):
    specs = [DiffDriveSpec(r.name, r.radius, tuple(r.start), r.start_yaw if r.kind == "unicycle"
                           else initial_heading(r), rgba=_video.robot_rgba(i),
                           max_speed=max(2.1, 1.3 * r.speed) if r.kind == "unicycle" else None)
             for i, r in enumerate(scn.robots)]
    goals = [(r.goal, r.goal_radius) for r in scn.robots]
    scene = build_mobile_scene(specs, scn.circles(), tuple(scn.bounds), goals,
                               physics_dt=scn.sim.physics_dt)
    hide_under_chassis(scene.render_model)
    return scene


def hide_under_chassis(model) -> list[int]:
    """Make those geoms transparent (MuJoCo skips alpha-0 geoms); returns their ids."""
    ids = [i for i in range(model.ngeom)
           if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or "").endswith(UNDER_CHASSIS)]
    model.geom_rgba[ids, 3] = 0.0
    return ids


def initial_heading(robot) -> float:
    """Point robots have no heading: the diff-drive robot starts facing its goal."""
    return float(np.arctan2(robot.goal[1] - robot.start[1], robot.goal[0] - robot.start[0]))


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
    """A tracker and a safety filter per robot (``None`` tracker: no plan, stays put)."""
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


def stats_ms(times_s: np.ndarray) -> dict | None:
    x = np.asarray(times_s, float)
    x = x[np.isfinite(x)] * 1e3
    if not x.size:
        return None
    return {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max()), "mean": float(x.mean()), "n": int(x.size)}


class RobotDiscs:
    """Other robots as discs for robot ``i``'s MPC (look-ahead points) and filter (chassis)."""

    def __init__(self, scn, plans):
        r = np.array([p.spec.radius for p in plans])
        self.R = len(plans)
        l = scn.sim.lookahead
        self.mpc_r = r[:, None] + r[None, :] + 2 * l + scn.sim.mpc.robot_margin
        self.filt_r = r[:, None] + r[None, :] + scn.sim.safety_margin
        self.others = [np.array([j for j in range(self.R) if j != i], int) for i in range(self.R)]

    def mpc(self, i, t, dt, lp, lpv, fresh, stale):
        """The other robots along their latest MPC predictions ("horizon" prediction; the
        constant-velocity one is an array, ``cbfrrt.control.mpc_kernel.constant_velocity_predictions``).

        ``fresh[j]``: j's prediction from this step (at t), ``stale[j]``: from t - dt; a
        robot with neither is predicted at constant velocity.
        """
        o = self.others[i]
        if not len(o):
            return predicted_discs(lp[o], lpv[o], self.mpc_r[i, o], t0=t)
        parts = []
        for group, t0, ext in ((fresh, t, 0), (stale, t - dt, 1)):
            js = [j for j in o if group.get(j) is not None]
            if js:
                parts.append(horizon_discs(t0, np.array([group[j] for j in js]), dt,
                                           self.mpc_r[i, js], extend=ext))
        done = {j for j in o if fresh.get(j) is not None or stale.get(j) is not None}
        cv = [j for j in o if j not in done]
        if cv:
            parts.append(predicted_discs(lp[cv], lpv[cv], self.mpc_r[i, cv], t0=t))
        return DiscUnion(parts)


class Replanner:
    """Bounded waiting (``sim.replan_after_s``, ``sim.stall_distance``, ``sim.max_replans``).

    A robot held in place by a moving circle that has come over its reference, or by
    another robot that is held itself, would wait for ever on a reference that has become
    unsafe.  A robot still on its way is *stalled* when it is within ``stall_distance`` of
    where it was ``replan_after_s`` ago.  A stalled robot is planned again from where it
    stands, at the current time (:func:`cbfrrt.experiments.runs.mobile.replan`), unless a robot on its
    way within ``NEAR_M`` of it is still moving (it is waiting for that one to pass) or is
    stalled too and goes first (robots holding each other take turns, the lower-priority
    one first).  Robots at their goal or without a plan never move on, so they are no
    reason to wait.  A CBF-MPC robot replans only when another robot is within ``NEAR_M``:
    its MPC predicts the circles' motion and goes on once they have passed, and a replan
    can turn it on the spot beside them.  Robots that never stall run exactly as without
    it.
    """

    def __init__(self, scn, plans, seed: int, dt_ctrl: float):
        self.scn, self.seed = scn, int(seed)
        self.window = max(1, round(scn.sim.replan_after_s / dt_ctrl))  # control periods
        self.dist = scn.sim.stall_distance
        self.left = [scn.sim.max_replans] * len(plans)
        self.past = [collections.deque() for _ in plans]  # positions over the last window
        self.radii = [p.spec.radius for p in plans]
        # Another robot as a disc for a replan: its radius plus the separation the tracker
        # keeps from it (CBF-MPC: both look-ahead offsets and the robot margin).
        sim = scn.sim
        extra = (2 * sim.lookahead + sim.mpc.robot_margin if sim.tracker == "mpc"
                 else sim.safety_margin)
        self.disc_r = [r + extra for r in self.radii]
        self.rank = [p.priority for p in plans]
        self.events: list[dict] = []
        self.followed = [[p.result.path_x[:, :2]] if p.result.success else [] for p in plans]
        self.enabled = scn.sim.max_replans > 0
        self.robots_only = sim.tracker == "mpc"  # CBF-MPC: only robot-robot holds replan

    def _is_stalled(self, i: int, pl) -> bool:
        past = self.past[i]
        if len(past) < self.window:
            return False
        x0, y0 = past[0]
        return math.hypot(pl[i][0] - x0, pl[i][1] - y0) < self.dist

    def _near(self, i: int, pl, among) -> list[int]:
        """Robots in ``among`` (other than ``i``) whose chassis is within ``NEAR_M`` of i's."""
        x, y, r = pl[i][0], pl[i][1], self.radii[i]
        return [j for j in among if j != i
                and math.hypot(x - pl[j][0], y - pl[j][1]) - r - self.radii[j] <= NEAR_M]

    def _gives_way_to(self, i: int, pl, waiting) -> bool:
        """Whether stalled robot ``i`` should keep waiting: a robot near it is moving (it
        is passing), or a stalled one near it goes first (of robots holding each other,
        the one that replanned fewer times, then the lower-priority one, replans; so they
        take turns)."""
        first = (-self.left[i], -self.rank[i])
        return any(not self._is_stalled(j, pl)
                   or (self.left[j] > 0 and (-self.left[j], -self.rank[j]) < first)
                   for j in self._near(i, pl, waiting))

    def due(self, pl, waiting) -> list[int]:
        """Robots to plan again now (called once per control period with the poses ``pl``)."""
        for i, past in enumerate(self.past):
            past.append((pl[i][0], pl[i][1]))
            if len(past) > self.window:
                past.popleft()
        out = []
        for i in waiting:
            if self.left[i] <= 0 or not self._is_stalled(i, pl):
                continue
            if self.robots_only and not self._near(i, pl, range(len(pl))):
                continue  # the MPC predicts the circles: it goes on once they have passed
            if not self._gives_way_to(i, pl, waiting):
                out.append(i)
                self.past[i].clear()  # the new plan gets a whole window to move
        return out

    def replan(self, i: int, t: float, pl, plans):
        """A new plan for robot ``i`` from its pose at time ``t``, or ``None`` if none was found."""
        p = plans[i]
        x0 = list(pl[i]) if p.spec.kind == "unicycle" else list(pl[i][:2])
        o = [j for j in range(len(plans)) if j != i]
        attempt = self.scn.sim.max_replans - self.left[i]
        self.left[i] -= 1
        res = replan(self.scn, p, x0, t, [pl[j][:2] for j in o], [self.disc_r[j] for j in o],
                     self.seed, attempt)
        self.events.append({"robot": p.spec.name, "t_s": float(t), "success": bool(res.success),
                            "plan_time_s": res.stats.plan_time_s, "tree_nodes": len(res.tree),
                            "stop_reason": res.stats.stop_reason})
        if not res.success:
            return None
        self.followed[i].append(res.path_x[:, :2])
        return with_result(p, res)


class MPCSteps:
    """The CBF-MPC side of a control period for every robot: predicted discs as arrays
    (one compiled call per step: the circles, then the other robots), the MPC solves
    (batched, or one ``MPCTracker.command`` per robot), the safety filter, and the
    counters and logs of the summary.

    Each MPC moves its robot's look-ahead point ``p_l = p + l e(yaw)`` along the plan
    (extended to the goal centre) sampled at the control period, ``ref_k = path(tau + k
    dt)``, ``tau`` the simulation time (``mpc.reference_time = "sim"``) or the governed
    time. Discs: the circles at their predicted positions, radius ``r_obs + r + l +
    mpc.margin``; every other robot's look-ahead point, radius ``r_i + r_j + 2 l +
    mpc.robot_margin`` (the chassis centre is within ``l`` of it), predicted at constant
    velocity (robots decide simultaneously) or along its latest MPC prediction
    (``"horizon"``: robots decide in priority order, seeing this step's prediction of the
    robots before them and last step's, extended by one sample, of the others). The MPC
    output becomes ``(v, omega)`` by the near-identity map, then the safety filter
    (``sim.filter_point``: the chassis or the look-ahead point).
    """

    FALLBACKS = ("safety_filter", "recover", "brake")

    def __init__(self, scn, plans, ctrls, dt_ctrl: float, n_rows: int, batched: bool):
        R, m = len(plans), scn.sim.mpc
        N = next(tr.mpc.N for tr, _ in ctrls if tr is not None)  # the MPCs' (CBFMPC.config)
        self.dt, self.l, self.N = dt_ctrl, scn.sim.lookahead, N
        self.horizon = np.full((n_rows, R, N + 1, 2), np.nan)
        self.solve_s = np.full((n_rows, R), np.nan)
        self.infeasible, self.not_conv = np.zeros(R, int), np.zeros(R, int)
        self.fallback = {f: np.zeros(R, int) for f in self.FALLBACKS}
        self.rdiscs = rd = RobotDiscs(scn, plans)
        circ = self.circ = ConstantVelocityDiscs.from_circles(scn.circles())
        Mc = self.Mc = len(circ.radii)
        self.kdt = dt_ctrl * np.arange(N + 1)
        self.others = np.array(rd.others, dtype=np.int64).reshape(R, R - 1)
        self.pred_C = np.empty((R, Mc + R - 1, N + 1, 2))
        self.pred_fc0, self.pred_fv = np.empty((R, Mc + R - 1, 2)), np.empty((R, Mc + R - 1, 2))
        self.lp, self.lpv = np.empty((R, 2)), np.empty((R, 2))
        self.pred = _mk.Predictions(self.pred_C, self.pred_fc0, self.pred_fv, self.lp, self.lpv)
        self.mpc_radii = [np.concatenate([circ.radii + p.spec.radius + self.l + m.margin,
                                          rd.mpc_r[i, rd.others[i]]]) for i, p in enumerate(plans)]
        self.cv_pred = m.robot_prediction == "constant-velocity"
        if not self.cv_pred:  # "horizon" prediction: disc sets per step (RobotDiscs.mpc)
            self.mpc_circles = [ConstantVelocityDiscs(circ.centers, circ.velocities, r[:Mc])
                                for r in self.mpc_radii]
        self._filters(ctrls, scn.sim.filter_point)
        self.batch = (BatchedMPCStep(ctrls, Mc + R - 1)
                      if self.cv_pred and batched and all(self.plain_filter) else None)
        self.radii_arr = np.array(self.mpc_radii)
        self.stale: dict[int, np.ndarray | None] = {}
        self.fresh: dict[int, np.ndarray | None] = {}

    def _filters(self, ctrls, filter_point: str) -> None:
        """The safety filters see their circles (make_controllers) and the other robots'
        chassis (radii r_i + r_j + sim.safety_margin, plus l for a look-ahead point
        filter) at constant measured velocity."""
        circ, rd = self.circ, self.rdiscs
        self.filt_circles = [filt.barrier.discs for _, filt in ctrls]
        for c in self.filt_circles:  # the same circles as the predictions'
            if not (np.array_equal(c.centers, circ.centers)
                    and np.array_equal(c.velocities, circ.velocities)):
                raise RuntimeError("safety filter circles differ from the scenario's")
        self.filt_rr = rd.filt_r + (self.l if filter_point == "lookahead" else 0.0)
        self.filt_r2 = [np.concatenate([filt.barrier.squared_radii,
                                        self.filt_rr[i, rd.others[i]] ** 2])
                        for i, (_, filt) in enumerate(ctrls)]
        self.k_filt = [filt.barrier.k for _, filt in ctrls]
        # A filter other than the plain one (e.g. robustness.NoisyFilter) is called through
        # its `filter` with the barrier swapped in, per robot.
        self.plain_filter = [type(filt) in (UnicycleSafetyFilter, LookaheadSafetyFilter)
                             for _, filt in ctrls]
        self.r2_arr, self.k_arr = np.array(self.filt_r2), np.array(self.k_filt)

    def predict(self, scene, t: float, pl) -> None:
        """The discs every robot's MPC and filter see this step (and the batched solves)."""
        R = len(pl)
        poses = np.array(pl).reshape(R, 3)
        constant_velocity_predictions(
            poses, np.array(scene.robot_velocity_list()).reshape(R, 2), self.l, t, self.kdt,
            self.circ.centers, self.circ.velocities, self.others, self.pred)
        self.fresh = {}
        if self.batch is not None:
            self.stepped = self.batch.step(t, poses, self.pred_C, self.radii_arr, self.pred_fc0,
                                           self.pred_fv, self.r2_arr, self.k_arr)

    def command(self, k: int, i: int, t: float, pose, tracker, filt):
        """Robot ``i``'s filtered ``(v, omega, filter status)`` for control period ``k``."""
        if self.batch is not None:
            v, w, status, res = self.stepped[i]
        else:
            if self.cv_pred:
                centres, radii = self.pred_C[i], self.mpc_radii[i]
            else:
                discs = DiscUnion([self.mpc_circles[i], self.rdiscs.mpc(
                    i, t, self.dt, self.lp, self.lpv, self.fresh, self.stale)])
                centres, radii = tracker.mpc.predicted_centres(discs, t)
            v, w, res = tracker.command(t, pose, centres, radii)
        self._count(k, i, res)
        if self.batch is None:
            v, w, status = self._filter(i, t, pose, v, w, filt)
        return v, w, status

    def _count(self, k: int, i: int, res) -> None:
        self.solve_s[k - 1, i] = res.solve_time_s
        self.horizon[k - 1, i] = res.X_pred
        self.fresh[i] = res.X_pred
        if res.status is MPCStatus.INFEASIBLE:
            self.infeasible[i] += 1
        elif res.status is MPCStatus.NOT_CONVERGED:
            self.not_conv[i] += 1
        if res.fallback_used in self.fallback:
            self.fallback[res.fallback_used][i] += 1

    def _filter(self, i: int, t: float, pose, v: float, w: float, filt):
        if self.plain_filter[i]:
            return filt.filter_discs(t, pose, v, w, self.pred_fc0[i], self.pred_fv[i],
                                     self.filt_r2[i], self.k_filt[i])
        o, Mc = self.rdiscs.others[i], self.Mc
        filt.barrier = DiscBarrier(DiscUnion([self.filt_circles[i], ConstantVelocityDiscs(
            self.pred_fc0[i, Mc:], self.pred_fv[i, Mc:], self.filt_rr[i, o])]),
            self.k_filt[i])
        return filt.filter(t, pose, v, w)

    def end_step(self) -> None:
        self.stale = self.fresh

    def grow(self, rows: int) -> None:
        self.horizon = np.concatenate([self.horizon, np.full((rows, *self.horizon.shape[1:]),
                                                             np.nan)])
        self.solve_s = np.concatenate([self.solve_s, np.full((rows, self.solve_s.shape[1]),
                                                             np.nan)])

    def robot_summary(self, i: int, n: int, tracker) -> dict:
        return {"solve_time_ms": stats_ms(self.solve_s[:n, i]),
                "infeasible": int(self.infeasible[i]), "not_converged": int(self.not_conv[i]),
                **{f"fallback_{f}": int(self.fallback[f][i]) for f in self.FALLBACKS},
                "stats": tracker.mpc.stats.as_dict() if tracker else None}

    def summary(self, n: int, robot_prediction: str) -> dict:
        fb = {f"fallback_{f}": int(self.fallback[f].sum()) for f in self.FALLBACKS}
        return {"horizon": self.N, "dt_s": self.dt, "robot_prediction": robot_prediction,
                "solve_time_ms": stats_ms(self.solve_s[:n]),
                "infeasible": int(self.infeasible.sum()), "not_converged": int(self.not_conv.sum()),
                **fb, "fallbacks": sum(fb.values())}


class MobileControl:
    """Every robot's tracker and safety filter, the goal checks and bounded waiting: the
    :class:`cbfrrt.sim.loop.Controller` of a mobile run."""

    def __init__(self, scn, plans, scene, monitor, seed: int, perturbation=None,
                 batched: bool = True):
        self.scn, self.scene, self.monitor = scn, scene, monitor
        self.n_phys = max(1, round(scn.sim.control_dt / scn.sim.physics_dt))
        self.dt = self.n_phys * scn.sim.physics_dt
        ctrls = make_controllers(scn, plans, scene, self.dt)
        self.ctrls = perturbation.controllers(ctrls) if perturbation is not None else ctrls
        self.plans = list(plans)  # a replan replaces its robot's entry here, not the caller's
        self.replanner = Replanner(scn, self.plans, seed, self.dt)
        self.planned = np.array([p.result.success for p in plans])
        if not self.planned.any():
            raise RunFailed("no robot has a plan to execute")
        t_plan_end = max(p.result.path_t[-1] for p in plans if p.result.success)
        # A robot held near the end still gets one whole stall window (bounded waiting).
        t_max = t_plan_end + scn.sim.extra_time_s + (scn.sim.replan_after_s
                                                     if scn.sim.max_replans else 0.0)
        self.n_steps = int(np.ceil(t_max / self.dt))
        R = self.R = scene.n_robots
        self.cmd: list = []
        self.filter_active, self.filter_infeasible = [0] * R, [0] * R
        self.reached, self.t_reached = [False] * R, [math.nan] * R
        self.waiting = [i for i in range(R) if self.planned[i]]  # planned, not at the goal
        self.goals = [(float(r.goal[0]), float(r.goal[1]), float(r.goal_radius))
                      for r in scn.robots]
        # Decision order within a step: priority order (matters for "horizon" prediction).
        self.order = sorted(range(R), key=lambda i: (self.plans[i].priority, i))
        self.mpc = (MPCSteps(scn, self.plans, self.ctrls, self.dt, self.n_steps + 1, batched)
                    if scn.sim.tracker == "mpc" else None)

    def advance(self) -> str | None:
        self.scene.step(self.n_phys)
        return self.scene.check_unstable(after_step=True)

    def command(self, k: int) -> None:
        scene, pl, mpc = self.scene, self.monitor.pose, self.mpc
        t = scene.data.time
        if mpc is not None:
            mpc.predict(scene, t, pl)
        row = [(0.0, 0.0)] * self.R
        self.cmd.append(row)
        for i in self.order:
            tracker, filt = self.ctrls[i]
            if tracker is None:  # no plan: stays at its start
                row[i] = scene.set_unicycle_command(i, 0.0, 0.0)
                continue
            if mpc is not None:
                v, w, status = mpc.command(k, i, t, pl[i], tracker, filt)
            else:
                v, w = tracker.command(t, pl[i])
                v, w, status = filt.filter(t, pl[i], v, w)
            if status is QPStatus.SOLVED:
                self.filter_active[i] += 1
            elif not status.ok:
                self.filter_infeasible[i] += 1
            row[i] = scene.set_unicycle_command(i, v, w)
        if mpc is not None:
            mpc.end_step()

    def after_step(self, k: int) -> bool:
        pl, t = self.monitor.pose, self.scene.data.time
        for i, ((x, y, _), (gx, gy, gr)) in enumerate(zip(pl, self.goals, strict=True)):
            if not self.reached[i] and math.hypot(x - gx, y - gy) <= gr:
                self.reached[i] = True
                self.t_reached[i] = t
                if i in self.waiting:
                    self.waiting.remove(i)
        if self.replanner.enabled:
            for i in self.replanner.due(pl, self.waiting):
                newp = self.replanner.replan(i, t, pl, self.plans)
                if newp is not None:
                    self._follow(k, i, newp)
        return not self.waiting

    def _follow(self, k: int, i: int, newp) -> None:
        """Robot ``i`` follows the replan ``newp`` from now on; the run grows to its end."""
        scn = self.scn
        self.plans[i] = newp
        old, filt = self.ctrls[i]
        self.ctrls[i] = (make_tracker(scn, newp, self.dt, old.mpc if self.mpc else None), filt)
        if self.mpc is not None and self.mpc.batch is not None:
            self.mpc.batch.set_reference(i, self.ctrls[i][0])
        t_end = newp.result.path_t[-1] + scn.sim.extra_time_s + scn.sim.replan_after_s
        grow = k + 1 + int(np.ceil((t_end - self.scene.data.time) / self.dt)) - (self.n_steps + 1)
        if grow > 0:
            self.n_steps += grow
            if self.mpc is not None:
                self.mpc.grow(grow)

    def commands(self, n: int) -> np.ndarray:
        """The wheel commands ``(n, R, 2)`` (the last row, after the final step, zero)."""
        cmd = np.zeros((n, self.R, 2))
        if n > 1:
            cmd[: n - 1] = np.array(self.cmd[: n - 1], float).reshape(n - 1, self.R, 2)
        return cmd


class VideoFrames:
    """Frames of a mobile run (a :mod:`cbfrrt.sim.loop` observer): the plans, the trails so far,
    the MPC predictions and every robot's outline and heading."""

    def __init__(self, video, control: MobileControl, plans):
        self.video, self.control = video, control
        self.static = _video.static_overlays(plans)
        self.radii = [r.radius for r in control.scn.robots]
        self.xy = np.zeros((control.n_steps + 1, control.R, 2))

    def __call__(self, k: int) -> None:
        pl = self.control.monitor.pose
        if k >= len(self.xy):
            self.xy = np.concatenate([self.xy, np.zeros((k + 1 - len(self.xy), *self.xy.shape[1:]))])
        self.xy[k] = [p[:2] for p in pl]
        if k == 0:
            return
        mpc = self.control.mpc
        extra = _video.horizons(mpc.horizon[k - 1]) if mpc is not None else []
        self.video.capture(self.control.scene.render_data(),
                           self.static + _video.trails(self.xy[: k + 1]) + extra
                           + _video.robot_marks(pl, self.radii))


def execute_mobile(scn, plans, od, opts, log, perturbation=None, batched: bool = True) -> dict:
    """Run the closed loop; returns ``summary`` additions, the trajectory and barrier logs.

    ``perturbation`` (:class:`cbfrrt.experiments.bench.robustness.Perturbation`): what the plan did
    not know (the scenario, the scene's physics, the filters); ``batched=False`` runs the
    constant-velocity CBF-MPC one robot at a time (the reference of the batched step).
    """
    if perturbation is not None:
        scn = perturbation.scenario(scn)
    scene = build_scene(scn)
    if perturbation is not None:
        perturbation.scene(scene)
    scene.reset()
    monitor = MobileMonitor(scene)
    control = MobileControl(scn, plans, scene, monitor, scn.seed if opts.seed is None
                            else opts.seed, perturbation, batched)
    video = frames = None
    if opts.video:
        video = _video.open_video(od.path("video.mp4"), scene.render_model,
                                  width=scn.sim.video_width, height=scn.sim.video_height,
                                  clock=True)
        frames = VideoFrames(video, control, plans)
    _fk.warm_up()  # JIT compilation (or the cache load) stays out of the timed loop
    _mk.warm_up()
    _ck.warm_up()
    try:
        res = loop.run(control.advance, control, [monitor], [frames] if frames else [])
    except BaseException as err:
        _video.close_video(video, err)
        raise
    render_s = res.observer_time_s + _video.close_video(video)
    traj = _trajectory(scn, scene, control, res)
    od.write_npz("trajectory.npz", **traj)
    result = _result(scn, plans, control, monitor, res, traj, render_s)
    _log_summary(opts, log, result["summary"], control.R, scene.n_obstacles)
    if res.unstable:
        # Written files stay: the caller publishes them, then we report the failure.
        result["summary"]["reached_goal"] = False
        log(opts, f"simulation unstable: {res.unstable}")
    return result


def _trajectory(scn, scene, control: MobileControl, res) -> dict:
    n = res.steps + 1
    tr = res.trajectory
    traj = {
        "t": tr["t"], "robot_xy": tr["robot_xy"], "robot_yaw": tr["robot_yaw"],
        "robot_radius": np.array([r.radius for r in scn.robots]),
        "robot_names": np.array([r.name for r in scn.robots]),
        "obstacle_xy": scene.obstacle_xy_at(tr["t"]),
        "obstacle_radius": np.array([o.radius for o in scn.obstacles]),
        "command": control.commands(n), "clearance_obstacles": tr["clearance_obstacles"],
        "clearance_robots": tr["clearance_robots"],
    }
    if control.mpc is not None:
        # Row k: the prediction made at t[k] (the last row, after the final step, is NaN).
        traj["mpc_horizon"] = control.mpc.horizon[:n]
        traj["mpc_solve_time_s"] = control.mpc.solve_s[:n]
    return traj


def tracking_error(followed, traj) -> tuple[float, float]:
    """Max and RMS distance of the executed chassis centre from the planned paths it
    followed (``followed[i]``: robot ``i``'s plan and replans; the nearest counts)."""
    e = np.concatenate([np.min([distance_to_polyline(traj["robot_xy"][:, i], x) for x in xs],
                               axis=0)
                        for i, xs in enumerate(followed) if xs])
    return float(e.max()), float(np.sqrt(np.mean(e ** 2)))


def _barrier_logs(plans, traj) -> tuple[dict, dict]:
    """Every robot's circle barriers along its executed motion (the recording's)."""
    labels = {p.spec.name: p.circle_barrier.labels for p in plans}
    values = {}
    xy, yaw, t = traj["robot_xy"], traj["robot_yaw"], traj["t"]
    for i, p in enumerate(plans):
        X = np.column_stack([xy[:, i], yaw[:, i]]) if p.spec.kind == "unicycle" else xy[:, i]
        values[p.spec.name] = p.circle_barrier.values_batch(X, t)
    return labels, values


def _result(scn, plans, control: MobileControl, monitor, res, traj, render_s) -> dict:
    n, R, M = res.steps + 1, control.R, len(scn.obstacles)
    clr_o, clr_r = traj["clearance_obstacles"], traj["clearance_robots"]
    err_max, err_rms = tracking_error(control.replanner.followed, traj)
    sim_time, wall = float(traj["t"][n - 1]), res.wall_time_s
    reached = np.array(control.reached, bool)
    summary = {
        "executed": True,
        "tracker": scn.sim.tracker,
        "reached_goal": bool(reached.all()),
        "robots_planned": int(control.planned.sum()),
        "robots_reached_goal": int(reached.sum()),
        "min_clearance_m": float(np.min(clr_o)) if M else None,
        "min_robot_clearance_m": float(np.min(clr_r)) if R > 1 else None,
        "clearance_measure": dict(MOBILE_CLEARANCE_MEASURE),  # what the figures above are
        "collisions": int(monitor.contact_steps_obstacles),
        "robot_collisions": int(monitor.contact_steps_robots),
        "tracking_error_m": {"max": err_max, "rms": err_rms},
        "sim_time_s": sim_time,
        "wall_time_s": wall,
        "render_time_s": render_s,
        "realtime_factor": sim_time / wall if wall > 0 else None,
        "unstable": res.unstable,
        "replans": control.replanner.events,
        "robots_exec": [_robot_result(i, p, control, traj, n, M) for i, p in enumerate(plans)],
    }
    if control.mpc is not None:
        summary["mpc"] = control.mpc.summary(n, scn.sim.mpc.robot_prediction)
    labels, values = _barrier_logs(plans, traj)
    return {"summary": summary, "trajectory": traj, "barrier_labels": labels,
            "barrier_values": values}


def _robot_result(i: int, p, control: MobileControl, traj, n: int, M: int) -> dict:
    clr_o, clr_r = traj["clearance_obstacles"][:, i], traj["clearance_robots"][:, i]
    t_reached = control.t_reached[i]
    e = {"name": p.spec.name, "priority": p.priority, "reached_goal": bool(control.reached[i]),
         "time_to_goal_s": None if np.isnan(t_reached) else float(t_reached),
         "min_clearance_m": float(np.min(clr_o)) if M else None,
         "min_robot_clearance_m": float(np.min(clr_r)) if control.R > 1 else None,
         # steps with a planar clearance <= 0 (footprints touching or overlapping)
         "collision_steps": int((clr_o <= 0).sum()), "robot_collision_steps": int((clr_r <= 0).sum()),
         "filter_active_steps": int(control.filter_active[i]),
         # steps without an admissible command: braked, or the look-ahead point filter's
         # least violation (filter_recovered_steps)
         "filter_infeasible_steps": int(control.filter_infeasible[i]),
         "filter_recovered_steps": int(getattr(control.ctrls[i][1], "recovered", 0)),
         "replans": sum(ev["robot"] == p.spec.name for ev in control.replanner.events)}
    if control.mpc is not None:
        e["mpc"] = control.mpc.robot_summary(i, n, control.ctrls[i][0])
    return e


def _log_summary(opts, log, summary: dict, R: int, M: int) -> None:
    mpc_msg = ""
    if summary.get("mpc") and summary["mpc"]["solve_time_ms"]:
        ms = summary["mpc"]["solve_time_ms"]
        mpc_msg = (f", MPC median {ms['median']:.3f} ms p99 {ms['p99']:.3f} ms, "
                   f"{summary['mpc']['infeasible']} infeasible, "
                   f"{summary['mpc']['fallbacks']} fallbacks")
    rc = summary["min_robot_clearance_m"]
    log(opts, f"executed {summary['sim_time_s']:.1f} s in MuJoCo ({summary['realtime_factor']:.0f}x "
              f"real time), reached goal: {summary['reached_goal']} "
              f"({summary['robots_reached_goal']}/{R}), min planar clearance "
              f"{summary['min_clearance_m'] if M else float('nan'):.3f} m"
              + (f", robot-robot {rc:.3f} m" if rc is not None else "")
              + f", {summary['collisions']} collision steps"
              + (f", {summary['robot_collisions']} robot-robot" if R > 1 else "") + mpc_msg)

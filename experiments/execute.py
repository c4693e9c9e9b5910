"""Closed-loop execution of mobile plans in MuJoCo, with independent clearance checks.

Every control period each robot's tracker computes ``(v, omega)``, the CBF safety
filter (same barrier classes as the planner, obstacles at their current positions)
filters it, and the command goes to the wheels.  After each control period the true
clearance between every robot's chassis geom and every obstacle / other robot is
measured with ``mujoco.mj_geomDistance``: this never uses a barrier value.

Trackers (``sim.tracker``):

* ``"plain"``: :class:`~control.tracking.PointTracker` / ``UnicycleTracker``; the safety
  filter sees the circles only (no robot-robot barriers, paper Figs. 4-6).
* ``"mpc"`` (single-integrator robots): :class:`control.mpc_tracking.MPCTracker`, one
  :class:`control.mpc.CBFMPC` per robot on its look-ahead point ``p_l = p + l e(yaw)``.
  The reference is the planned path (extended to the goal centre) resampled at the
  control period: ``ref_k = path(tau + k dt)``, ``uref_k = (ref_{k+1} - ref_k) / dt``,
  ``k = 0..N``, with ``tau`` the simulation time (``mpc.reference_time = "sim"``, the
  paper's time-indexed sub-nodes) or the governed time of :class:`TimeGovernor`.
  Discs: the circles at their predicted positions (exact, they move at constant
  velocity), radius ``r_obs + r + l + mpc.margin``; every other robot's look-ahead point,
  radius ``r_i + r_j + 2 l + mpc.robot_margin`` (the chassis centre is within ``l`` of
  the look-ahead point, so these keep the bodies apart), predicted either at constant velocity from
  its measured look-ahead point velocity (``"constant-velocity"``: all robots decide
  simultaneously from the state at the start of the step) or along its own latest MPC
  prediction (``"horizon"``: robots decide in priority order, so a robot sees this step's
  prediction of the robots before it and last step's, extended by one sample, of the
  robots after it).  The MPC output, a look-ahead point velocity, becomes ``(v, omega)``
  by the near-identity map (``control.lookahead``); then the chassis-centre safety filter
  (circles and the other robots' chassis at constant measured velocity, radii
  ``+ sim.safety_margin``) is the last line of defence.  MPC infeasible / not-converged
  steps and its fallbacks (``control.mpc``: safety filter, else the least-violating input,
  else brake) are counted, every
  solve is timed.  With constant-velocity prediction every robot's MPC step and chassis
  filter of a control period run through :class:`control.mpc_tracking.BatchedMPCStep`
  (bit for bit the per-robot calls, which ``BATCHED = False`` restores).

A robot without a plan stays at its start (zero command) and is reported; the others run.
"""

from __future__ import annotations

import collections
import math
import time

import numpy as np

from control import mpc_kernel as _mk
from control.mpc import CBFMPC, MPCStatus, horizon_discs, predicted_discs
from control.mpc_kernel import constant_velocity_predictions
from control.mpc_tracking import BatchedMPCStep, MPCTracker
from control.tracking import (
    PathReference,
    PointTracker,
    UnicycleSafetyFilter,
    UnicycleTracker,
)
from experiments import colours as _colours
from experiments.errors import RendererUnavailable, RunFailed
from planning import kernels as _fk
from planning.barriers import DiscBarrier
from planning.obstacles import ConstantVelocityDiscs, DiscUnion
from planning.safety_filter import QPStatus
from sim import clearance_kernel as _ck

# Video colours: those of plot.png and the recording (experiments.colours).
ROBOT_RGBA = [_colours.rgba(_colours.robot_hex(i)) for i in range(6)]
HORIZON_RGBA = (1.0, 1.0, 1.0, 1.0)
HEADING_RGBA = (1.0, 1.0, 1.0, 1.0)
OUTLINE_RGBA = (0.1, 0.1, 0.1, 1.0)
PATH_TOLERANCE = 0.005  # [m] planned paths drawn simplified (0.3 px at 640 px over 10.8 m)
# CBF-MPC with constant-velocity prediction: all robots' steps through BatchedMPCStep
# (False: one MPCTracker.command per robot, the reference it is tested against).
BATCHED = True


def build_scene(scn):
    from sim.scene import DiffDriveSpec, build_mobile_scene

    specs = [DiffDriveSpec(r.name, r.radius, tuple(r.start), r.start_yaw if r.kind == "unicycle"
                           else _initial_heading(r), rgba=ROBOT_RGBA[i % len(ROBOT_RGBA)],
                           max_speed=max(2.1, 1.3 * r.speed) if r.kind == "unicycle" else None)
             for i, r in enumerate(scn.robots)]
    goals = [(r.goal, r.goal_radius) for r in scn.robots]
    scene = build_mobile_scene(specs, scn.circles(), tuple(scn.bounds), goals,
                               physics_dt=scn.sim.physics_dt)
    hide_under_chassis(scene.render_model)
    return scene


# Visual geoms of the robot that the chassis covers from above (assets/diffdrive): the top
# camera never sees them, and each costs ~90 us a frame with the software rasteriser.
UNDER_CHASSIS = ("wheel_visual", "caster_front_visual", "caster_back_visual")


def hide_under_chassis(model) -> list[int]:
    """Make those geoms transparent (MuJoCo skips alpha-0 geoms); returns their ids."""
    import mujoco

    ids = [i for i in range(model.ngeom)
           if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or "").endswith(UNDER_CHASSIS)]
    model.geom_rgba[ids, 3] = 0.0
    return ids


def _initial_heading(robot) -> float:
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
        discs = ConstantVelocityDiscs.from_circles(
            scn.circles(), inflate=p.spec.radius + scn.sim.safety_margin)
        k = scn.planner.k if p.spec.kind != "unicycle" else scn.planner.k1
        filt = UnicycleSafetyFilter(DiscBarrier(discs, k), v_max=spec.max_speed,
                                    omega_max=spec.max_omega)
        ctrls.append((tracker, filt))
    return ctrls


def make_tracker(scn, p, dt_ctrl: float, mpc: CBFMPC | None = None):
    """The tracker of plan ``p`` (``mpc``: CBF-MPC tracking with that controller), its
    reference time at the plan's start (a replan starts at the time it was made)."""
    ref = PathReference(*_reference_to_goal(p))
    if mpc is not None:
        tracker = MPCTracker(ref, mpc, scn.sim.lookahead,
                             governed=scn.sim.mpc.reference_time == "governed")
    elif p.spec.kind == "unicycle":
        tracker = UnicycleTracker(ref, dt_ctrl)
    else:
        tracker = PointTracker(ref, scn.sim.lookahead, dt_ctrl, e_max=scn.sim.governor_e_max)
    tracker.clock.tau = float(ref.t[0])
    return tracker


def _reference_to_goal(p) -> tuple[np.ndarray, np.ndarray]:
    """The planned path, extended by a straight segment from its last sub-node (already in
    the goal region) to the goal centre, at the plan's mean speed: the tracker then settles
    inside the goal region instead of on its rim."""
    t, x = p.result.path_t, p.result.path_x
    goal = np.array(p.spec.goal, float)
    gap = float(np.linalg.norm(goal - x[-1, :2]))
    if gap < 1e-9 or len(t) < 2:
        return t, x
    speed = max(path_speed(t, x), 1e-3)
    end = x[-1].copy()
    end[:2] = goal
    if len(end) == 3:
        # A unicycle's reference heads along the segment (turning by less than pi): a
        # reference moving sideways to its own heading is one Kanayama's law cannot follow.
        d = goal - x[-1, :2]
        turn = math.remainder(math.atan2(d[1], d[0]) - x[-1, 2], 2.0 * math.pi)
        end[2] = x[-1, 2] + turn
    return np.append(t, t[-1] + gap / speed), np.vstack([x, end])


def path_speed(t, x) -> float:
    return float(np.sum(np.linalg.norm(np.diff(x[:, :2], axis=0), axis=1)) / (t[-1] - t[0]))


def _stats_ms(times_s: np.ndarray) -> dict | None:
    x = np.asarray(times_s, float)
    x = x[np.isfinite(x)] * 1e3
    if not x.size:
        return None
    return {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max()), "mean": float(x.mean()), "n": int(x.size)}


class _RobotDiscs:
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
        constant-velocity one is an array, ``control.mpc_kernel.constant_velocity_predictions``).

        ``fresh[j]``: j's prediction from this step (at t), ``stale[j]``: from t - dt; a
        robot with neither is predicted at constant velocity.
        """
        o = self.others[i]
        if not len(o):
            return predicted_discs(lp[o], lpv[o], self.mpc_r[i, o], t0=t)
        parts, cv = [], []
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


NEAR_M = 1.0  # [m] chassis gap within which another robot can be what holds a robot


class _Replanner:
    """Bounded waiting (``sim.replan_after_s``, ``sim.stall_distance``, ``sim.max_replans``).

    A robot held in place by a moving circle that has come over its reference, or by
    another robot that is held itself, would wait for ever on a reference that has become
    unsafe.  A robot still on its way is *stalled* when it is within ``stall_distance`` of
    where it was ``replan_after_s`` ago.  A stalled robot is planned again from where it
    stands, at the current time (:func:`experiments.mobile.replan`), unless a robot on its
    way within ``NEAR_M`` of it is still moving (it is waiting for that one to pass) or is
    stalled too and goes first (robots holding each other take turns, the lower-priority
    one first).  Robots at their goal or without a plan never move on, so they are no
    reason to wait.  Robots that never stall run exactly as without it.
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

    def _is_stalled(self, i: int, pl) -> bool:
        past = self.past[i]
        if len(past) < self.window:
            return False
        x0, y0 = past[0]
        return math.hypot(pl[i][0] - x0, pl[i][1] - y0) < self.dist

    def _gives_way_to(self, i: int, pl, waiting) -> bool:
        """Whether stalled robot ``i`` should keep waiting: a robot near it is moving (it
        is passing), or a stalled one near it goes first (of robots holding each other,
        the one that replanned fewer times, then the lower-priority one, replans; so they
        take turns)."""
        x, y, r = pl[i][0], pl[i][1], self.radii[i]
        first = (-self.left[i], -self.rank[i])
        for j in waiting:
            if j == i or math.hypot(x - pl[j][0], y - pl[j][1]) - r - self.radii[j] > NEAR_M:
                continue
            if not self._is_stalled(j, pl) or (self.left[j] > 0
                                               and (-self.left[j], -self.rank[j]) < first):
                return True
        return False

    def due(self, pl, waiting) -> list[int]:
        """Robots to plan again now (called once per control period with the poses ``pl``)."""
        for i, past in enumerate(self.past):
            past.append((pl[i][0], pl[i][1]))
            if len(past) > self.window:
                past.popleft()
        out = []
        for i in waiting:
            if self.left[i] > 0 and self._is_stalled(i, pl) and not self._gives_way_to(
                    i, pl, waiting):
                out.append(i)
                self.past[i].clear()  # the new plan gets a whole window to move
        return out

    def replan(self, i: int, t: float, pl, plans):
        """A new plan for robot ``i`` from its pose at time ``t``, or ``None`` if none was found."""
        from experiments.mobile import replan, with_result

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


def execute_mobile(scn, plans, od, opts, log) -> dict:
    """Run the closed loop; returns ``summary`` additions, the trajectory and barrier logs."""
    scene = build_scene(scn)
    scene.reset()
    n_phys = max(1, round(scn.sim.control_dt / scn.sim.physics_dt))
    dt_ctrl = n_phys * scn.sim.physics_dt
    ctrls = make_controllers(scn, plans, scene, dt_ctrl)
    plans = list(plans)  # a replan replaces its robot's entry here, not the caller's
    replanner = _Replanner(scn, plans, scn.seed if opts.seed is None else opts.seed, dt_ctrl)
    use_mpc = scn.sim.tracker == "mpc"
    planned = np.array([p.result.success for p in plans])
    if not planned.any():
        raise RunFailed("no robot has a plan to execute")
    t_plan_end = max(p.result.path_t[-1] for p in plans if p.result.success)
    # A robot held near the end still gets one whole stall window (bounded waiting).
    t_max = t_plan_end + scn.sim.extra_time_s + (scn.sim.replan_after_s
                                                 if scn.sim.max_replans else 0.0)
    n_steps = int(np.ceil(t_max / dt_ctrl))
    R, M = scene.n_robots, scene.n_obstacles
    T = n_steps + 1
    # Per-step logs as Python lists (cheaper than array writes), arrays after the loop.
    t_list, pose_list, clr_list, cmd_list = [], [], [], []
    xy = np.zeros((T, R, 2)) if opts.video else None  # the video trail, during the loop
    contacts_o = contacts_r = 0
    # Python lists, not arrays: updated every control period (arrays after the loop).
    filter_active = [0] * R
    filter_braked = [0] * R
    reached_list = [False] * R
    t_reached_list = [math.nan] * R
    waiting = [i for i in range(R) if planned[i]]  # planned robots not yet at their goal
    goals = np.array([r.goal for r in scn.robots])
    goal_r = np.array([r.goal_radius for r in scn.robots])
    l = scn.sim.lookahead
    # Decision order within a step: priority order (matters for "horizon" prediction).
    order = sorted(range(R), key=lambda i: (plans[i].priority, i))
    if use_mpc:
        N = scn.sim.mpc.horizon
        horizon = np.full((T, R, N + 1, 2), np.nan)
        solve_s = np.full((T, R), np.nan)
        infeasible = np.zeros(R, int)
        not_conv = np.zeros(R, int)
        fb_filter = np.zeros(R, int)
        fb_recover = np.zeros(R, int)
        fb_brake = np.zeros(R, int)
        rdiscs = _RobotDiscs(scn, plans)
        # Predicted discs as arrays, filled for every robot by one compiled call per step
        # (control.mpc_kernel.constant_velocity_predictions): the circles, then the other
        # robots.  No disc-set objects per step.
        circ = ConstantVelocityDiscs.from_circles(scn.circles())
        Mc = len(circ.radii)
        kdt = dt_ctrl * np.arange(N + 1)
        others = np.array(rdiscs.others, dtype=np.int64).reshape(R, R - 1)
        pred_C = np.empty((R, Mc + R - 1, N + 1, 2))
        pred_fc0, pred_fv = np.empty((R, Mc + R - 1, 2)), np.empty((R, Mc + R - 1, 2))
        lp, lpv = np.empty((R, 2)), np.empty((R, 2))
        mpc_radii = [np.concatenate([circ.radii + p.spec.radius + l + scn.sim.mpc.margin,
                                     rdiscs.mpc_r[i, rdiscs.others[i]]])
                     for i, p in enumerate(plans)]
        cv_pred = scn.sim.mpc.robot_prediction == "constant-velocity"
        if not cv_pred:  # "horizon" prediction: disc sets per step (rdiscs.mpc)
            mpc_circles = [ConstantVelocityDiscs(circ.centers, circ.velocities, r[:Mc])
                           for r in mpc_radii]
        # The chassis filters see their circles (make_controllers) and the other robots'
        # chassis (radii r_i + r_j + sim.safety_margin) at constant measured velocity.
        filt_circles = [filt.barrier.discs for _, filt in ctrls]
        for c in filt_circles:  # the same circles as the predictions'
            if not (np.array_equal(c.centers, circ.centers)
                    and np.array_equal(c.velocities, circ.velocities)):
                raise RuntimeError("chassis filter circles differ from the scenario's")
        filt_r2 = [np.concatenate([filt.barrier.squared_radii,
                                   rdiscs.filt_r[i, rdiscs.others[i]] ** 2])
                   for i, (_, filt) in enumerate(ctrls)]
        k_filt = [filt.barrier.k for _, filt in ctrls]
        # A filter other than the plain one (e.g. robustness.NoisyFilter) is called through
        # its `filter` with the barrier swapped in, per robot.
        plain_filter = [type(filt) is UnicycleSafetyFilter for _, filt in ctrls]
        batch = (BatchedMPCStep(ctrls, Mc + R - 1)
                 if cv_pred and BATCHED and all(plain_filter) else None)
        radii_arr, r2_arr, k_arr = np.array(mpc_radii), np.array(filt_r2), np.array(k_filt)
        stale: dict[int, np.ndarray | None] = {}
    else:
        batch = None

    video = None
    render_s = 0.0
    if opts.video:
        video = _open_video(od, scene, scn, plans)
        static = _static_overlays(plans)
        robot_r = [r.radius for r in scn.robots]

    screen = scene.contact_screen_m
    goal_list = [(float(g[0]), float(g[1]), float(r_)) for g, r_ in zip(goals, goal_r, strict=True)]

    def record(k):
        """Log the state after step k (Python floats: this runs every control period)."""
        nonlocal contacts_o, contacts_r
        pl = scene.robot_pose_list()
        t_list.append(scene.data.time)
        pose_list.append(pl)
        if video is not None:  # the trail drawn into the frames
            xy[k] = [p[:2] for p in pl]
        # The scene rests with positions and contacts of the current state (MobileScene.step).
        to_obst, to_robot = scene.min_clearances()
        clr_list.append(to_obst + to_robot)
        # Contacts need a chassis within the screen distance of something (see
        # MobileScene.contact_screen_m); otherwise there is none to count.
        if min(to_obst + to_robot) <= screen:
            co, cr = scene.count_robot_contacts()
            contacts_o += co > 0
            contacts_r += cr > 0
        return pl

    _fk.warm_up()  # JIT compilation (or the cache load) stays out of the timed loop
    _mk.warm_up()
    _ck.warm_up()
    wall0 = time.perf_counter()
    unstable = None
    pl = record(0)
    last = 0
    try:
        k = 0
        while k + 1 < T:  # T grows when a replan ends later than the plans did
            k += 1
            t = scene.data.time
            if use_mpc:
                poses_arr = np.array(pl).reshape(R, 3)
                constant_velocity_predictions(
                    poses_arr, np.array(scene.robot_velocity_list()).reshape(R, 2),
                    l, t, kdt, circ.centers, circ.velocities, others, pred_C, pred_fc0, pred_fv,
                    lp, lpv)
                fresh: dict[int, np.ndarray | None] = {}
                if batch is not None:
                    stepped = batch.step(t, poses_arr, pred_C, radii_arr, pred_fc0, pred_fv,
                                         r2_arr, k_arr)
            cmd_row = [(0.0, 0.0)] * R
            cmd_list.append(cmd_row)
            for i in order:
                tracker, filt = ctrls[i]
                if tracker is None:  # no plan: stays at its start
                    cmd_row[i] = scene.set_unicycle_command(i, 0.0, 0.0)
                    continue
                if use_mpc:
                    if batch is not None:
                        v, w, status, res = stepped[i]
                    else:
                        if cv_pred:
                            centres, radii = pred_C[i], mpc_radii[i]
                        else:
                            discs = DiscUnion([mpc_circles[i],
                                               rdiscs.mpc(i, t, dt_ctrl, lp, lpv, fresh, stale)])
                            centres, radii = tracker.mpc.predicted_centres(discs, t)
                        v, w, res = tracker.command(t, pl[i], centres, radii)
                    solve_s[k - 1, i] = res.solve_time_s
                    horizon[k - 1, i] = res.X_pred
                    fresh[i] = res.X_pred
                    if res.status is MPCStatus.INFEASIBLE:
                        infeasible[i] += 1
                    elif res.status is MPCStatus.NOT_CONVERGED:
                        not_conv[i] += 1
                    if res.fallback_used == "safety_filter":
                        fb_filter[i] += 1
                    elif res.fallback_used == "recover":
                        fb_recover[i] += 1
                    elif res.fallback_used == "brake":
                        fb_brake[i] += 1
                    if batch is None:
                        if plain_filter[i]:
                            v, w, status = filt.filter_discs(t, pl[i], v, w, pred_fc0[i],
                                                             pred_fv[i], filt_r2[i], k_filt[i])
                        else:
                            o = rdiscs.others[i]
                            filt.barrier = DiscBarrier(DiscUnion([filt_circles[i], ConstantVelocityDiscs(
                                pred_fc0[i, Mc:], pred_fv[i, Mc:], rdiscs.filt_r[i, o])]), k_filt[i])
                            v, w, status = filt.filter(t, pl[i], v, w)
                else:
                    v, w = tracker.command(t, pl[i])
                    v, w, status = filt.filter(t, pl[i], v, w)
                if status is QPStatus.SOLVED:
                    filter_active[i] += 1
                elif not status.ok:
                    filter_braked[i] += 1
                cmd_row[i] = scene.set_unicycle_command(i, v, w)
            if use_mpc:
                stale = fresh
            scene.step(n_phys)
            unstable = scene.check_unstable(after_step=True)
            if unstable:  # MuJoCo has reset the state: not logged
                break
            pl = record(k)
            last = k
            for i, ((x, y, _), (gx, gy, gr)) in enumerate(zip(pl, goal_list, strict=True)):
                if not reached_list[i] and math.hypot(x - gx, y - gy) <= gr:
                    reached_list[i] = True
                    t_reached_list[i] = scene.data.time
                    if i in waiting:
                        waiting.remove(i)
            if replanner.enabled:
                for i in replanner.due(pl, waiting):
                    newp = replanner.replan(i, scene.data.time, pl, plans)
                    if newp is None:
                        continue
                    plans[i] = newp
                    old_tr, filt = ctrls[i]
                    ctrls[i] = (make_tracker(scn, newp, dt_ctrl, old_tr.mpc if use_mpc else None),
                                filt)
                    if batch is not None:
                        batch.set_reference(i, ctrls[i][0])
                    t_end = newp.result.path_t[-1] + scn.sim.extra_time_s + scn.sim.replan_after_s
                    grow = k + 1 + int(np.ceil((t_end - scene.data.time) / dt_ctrl)) - T
                    if grow > 0:
                        T += grow
                        if xy is not None:
                            xy = np.concatenate([xy, np.zeros((grow, R, 2))])
                        if use_mpc:
                            horizon = np.concatenate([horizon, np.full((grow, *horizon.shape[1:]),
                                                                       np.nan)])
                            solve_s = np.concatenate([solve_s, np.full((grow, R), np.nan)])
            if video is not None:
                r0 = time.perf_counter()
                extra = _horizons(horizon[k - 1]) if use_mpc else []
                video.capture(scene.render_data(), static + _trails(xy[: k + 1]) + extra
                              + robot_marks(pl, robot_r))
                render_s += time.perf_counter() - r0
            if not waiting:
                break
    except BaseException:
        if video is not None:
            video.__exit__(*__import__("sys").exc_info())
        raise
    wall = time.perf_counter() - wall0 - render_s
    if video is not None:
        r0 = time.perf_counter()
        video.__exit__(None, None, None)
        render_s += time.perf_counter() - r0
    n = last + 1
    reached, t_reached = np.array(reached_list, bool), np.array(t_reached_list, float)
    t_log = np.array(t_list[:n])
    poses_log = np.array(pose_list[:n], float).reshape(n, R, 3)
    xy, yaw = poses_log[:, :, :2], poses_log[:, :, 2]
    clr = np.array(clr_list[:n], float).reshape(n, 2 * R)
    clr_o, clr_r = clr[:, :R], clr[:, R:]
    cmd = np.zeros((n, R, 2))
    if n > 1:
        cmd[: n - 1] = np.array(cmd_list[: n - 1], float).reshape(n - 1, R, 2)
    obs = scene.obstacle_xy_at(t_log)
    traj = {
        "t": t_log[:n], "robot_xy": xy[:n], "robot_yaw": yaw[:n],
        "robot_radius": np.array([r.radius for r in scn.robots]),
        "robot_names": np.array([r.name for r in scn.robots]),
        "obstacle_xy": obs[:n], "obstacle_radius": np.array([o.radius for o in scn.obstacles]),
        "command": cmd[:n], "clearance_obstacles": clr_o[:n], "clearance_robots": clr_r[:n],
    }
    if use_mpc:
        # Row k: the prediction made at t[k] (the last row, after the final step, is NaN).
        traj["mpc_horizon"] = horizon[:n]
        traj["mpc_solve_time_s"] = solve_s[:n]
    od.write_npz("trajectory.npz", **traj)
    err_max, err_rms = _tracking_error(replanner.followed, traj)
    labels, values = {}, {}
    for p in plans:
        labels[p.spec.name] = p.circle_barrier.labels
    for i, p in enumerate(plans):
        X = np.column_stack([xy[:n, i], yaw[:n, i]]) if p.spec.kind == "unicycle" else xy[:n, i]
        values[p.spec.name] = p.circle_barrier.values_batch(X, t_log[:n])
    sim_time = float(t_log[n - 1])
    coll_o = (clr_o[:n] <= 0).sum(axis=0)
    coll_r = (clr_r[:n] <= 0).sum(axis=0)
    summary = {
        "executed": True,
        "tracker": scn.sim.tracker,
        "reached_goal": bool(reached.all()),
        "robots_planned": int(planned.sum()),
        "robots_reached_goal": int(reached.sum()),
        "min_clearance_m": float(np.min(clr_o[:n])) if M else None,
        "min_robot_clearance_m": float(np.min(clr_r[:n])) if R > 1 else None,
        "collisions": int(contacts_o),
        "robot_collisions": int(contacts_r),
        "tracking_error_m": {"max": err_max, "rms": err_rms},
        "sim_time_s": sim_time,
        "wall_time_s": wall,
        "render_time_s": render_s,
        "realtime_factor": sim_time / wall if wall > 0 else None,
        "unstable": unstable,
        "replans": replanner.events,
    }
    per_robot = []
    for i, p in enumerate(plans):
        e = {"name": p.spec.name, "priority": p.priority, "reached_goal": bool(reached[i]),
             "time_to_goal_s": None if np.isnan(t_reached[i]) else float(t_reached[i]),
             "min_clearance_m": float(np.min(clr_o[:n, i])) if M else None,
             "min_robot_clearance_m": float(np.min(clr_r[:n, i])) if R > 1 else None,
             # steps with mj_geomDistance <= 0 (touching or penetrating), this robot
             "collision_steps": int(coll_o[i]), "robot_collision_steps": int(coll_r[i]),
             "filter_active_steps": int(filter_active[i]),
             "filter_brake_steps": int(filter_braked[i]),
             "replans": sum(e["robot"] == p.spec.name for e in replanner.events)}
        if use_mpc:
            e["mpc"] = {"solve_time_ms": _stats_ms(solve_s[:n, i]),
                        "infeasible": int(infeasible[i]), "not_converged": int(not_conv[i]),
                        "fallback_safety_filter": int(fb_filter[i]),
                        "fallback_recover": int(fb_recover[i]),
                        "fallback_brake": int(fb_brake[i]),
                        "stats": ctrls[i][0].mpc.stats.as_dict() if ctrls[i][0] else None}
        per_robot.append(e)
    summary["robots_exec"] = per_robot
    if use_mpc:
        summary["mpc"] = {
            "horizon": scn.sim.mpc.horizon, "dt_s": dt_ctrl,
            "robot_prediction": scn.sim.mpc.robot_prediction,
            "solve_time_ms": _stats_ms(solve_s[:n]),
            "infeasible": int(infeasible.sum()), "not_converged": int(not_conv.sum()),
            "fallback_safety_filter": int(fb_filter.sum()),
            "fallback_recover": int(fb_recover.sum()), "fallback_brake": int(fb_brake.sum()),
            "fallbacks": int(fb_filter.sum() + fb_recover.sum() + fb_brake.sum()),
        }
    mpc_msg = ""
    if use_mpc and summary["mpc"]["solve_time_ms"]:
        ms = summary["mpc"]["solve_time_ms"]
        mpc_msg = (f", MPC median {ms['median']:.3f} ms p99 {ms['p99']:.3f} ms, "
                   f"{summary['mpc']['infeasible']} infeasible, "
                   f"{summary['mpc']['fallbacks']} fallbacks")
    rc = summary["min_robot_clearance_m"]
    log(opts, f"executed {sim_time:.1f} s in MuJoCo ({summary['realtime_factor']:.0f}x real time"
              f"), reached goal: {summary['reached_goal']} ({int(reached.sum())}/{R}), min "
              f"clearance {summary['min_clearance_m'] if M else float('nan'):.3f} m"
              + (f", robot-robot {rc:.3f} m" if rc is not None else "")
              + f", {summary['collisions']} collision steps"
              + (f", {summary['robot_collisions']} robot-robot" if R > 1 else "") + mpc_msg)
    result = {"summary": summary, "trajectory": traj, "barrier_labels": labels,
              "barrier_values": values}
    if unstable:
        # Written files stay: the caller publishes them, then we report the failure.
        summary["reached_goal"] = False
        log(opts, f"simulation unstable: {unstable}")
    return result


def distance_to_polyline(points: np.ndarray, poly: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Euclidean distance of each point ``(T, 2)`` to the polyline ``(K, 2)``."""
    a, b = poly[:-1], poly[1:]
    if len(a) == 0:
        return np.linalg.norm(points - poly[0], axis=1)
    ab = b - a
    L2 = np.maximum(np.einsum("ki,ki->k", ab, ab), 1e-18)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        P = points[s : s + chunk, None, :]
        u = np.clip(np.einsum("tki,ki->tk", P - a, ab) / L2, 0.0, 1.0)
        d = P - (a + u[..., None] * ab)
        out[s : s + chunk] = np.sqrt(np.einsum("tki,tki->tk", d, d).min(axis=1))
    return out


def _tracking_error(followed, traj) -> tuple[float, float]:
    """Max and RMS distance of the executed chassis centre from the planned paths it
    followed (``followed[i]``: robot ``i``'s plan and replans; the nearest counts)."""
    e = np.concatenate([np.min([distance_to_polyline(traj["robot_xy"][:, i], x) for x in xs],
                               axis=0)
                        for i, xs in enumerate(followed) if xs])
    return float(e.max()), float(np.sqrt(np.mean(e ** 2)))


def _open_video(od, scene, scn, plans):
    from sim.video import RenderingUnavailable, VideoWriter, ensure_gl

    try:
        ensure_gl()
        video = VideoWriter(od.path("video.mp4"), scene.render_model, width=scn.sim.video_width,
                            height=scn.sim.video_height, clock=True)
        video.__enter__()
    except RenderingUnavailable as err:
        raise RendererUnavailable(f"no OpenGL backend for the video ({err}); "
                                  "use --no-video or set MUJOCO_GL") from None
    return video


def _static_overlays(plans, trees: bool | None = None):
    """Planned paths (robot colours) and, by default for one robot only, the tree edges
    (four trees hide the paths), each edge as at most 3 segments, the paths simplified to
    within ``PATH_TOLERANCE``: a line costs ~15 us a frame (sim.video)."""
    from sim.video import Polyline, Segments

    trees = len(plans) == 1 if trees is None else trees
    out = []
    for i, p in enumerate(plans):
        edges = p.result.tree.edge_states
        if edges and trees:
            pts = [e[np.unique(np.linspace(0, len(e) - 1, 4).round().astype(int)), :2]
                   for e in edges]
            starts = np.concatenate([q[:-1] for q in pts])
            ends = np.concatenate([q[1:] for q in pts])
            out.append(Segments(starts, ends, rgba=_colours.rgba(_colours.TREE_HEX, 0.6),
                                width=1.0, max_segments=300))
        if p.result.success:
            out.append(Polyline(p.result.path_x[:, :2], rgba=ROBOT_RGBA[i % len(ROBOT_RGBA)],
                                width=3.0, z=0.012, max_segments=100, tolerance=PATH_TOLERANCE))
    return out


def _trails(xy_so_far):
    """Executed trails in plot.png's executed colours (red for a lone robot)."""
    from sim.video import Polyline

    n = xy_so_far.shape[1]
    return [Polyline(xy_so_far[:, i], rgba=_colours.rgba(_colours.executed_hex(i, n)),
                     width=2.0, z=0.015, max_segments=60 if n == 1 else 40) for i in range(n)]


def _horizons(X):
    """Every robot's current MPC prediction ``(R, N+1, 2)`` (NaN rows: none)."""
    from sim.video import Polyline

    return [Polyline(X[i], rgba=HORIZON_RGBA, width=4.0, z=0.02)
            for i in range(len(X)) if np.all(np.isfinite(X[i]))]


def robot_marks(poses, radii, width: float = 3.0):
    """Per robot a white mark from its centre to its rim along its heading and a dark
    outline (8 segments) round its chassis, drawn above it (the chassis top is at 1.05
    radius: assets/diffdrive)."""
    from sim.video import Polyline

    out = []
    ring = np.linspace(0.0, 2.0 * np.pi, 9)
    for (x, y, yaw), r in zip(poses, radii, strict=True):
        z = 1.2 * r + 0.01
        out.append(Polyline(np.column_stack([x + r * np.cos(ring), y + r * np.sin(ring),
                                             np.full(9, z)]), rgba=OUTLINE_RGBA, width=1.5))
        out.append(Polyline(np.array([[x, y, z], [x + r * math.cos(yaw), y + r * math.sin(yaw), z]]),
                            rgba=HEADING_RGBA, width=width))
    return out

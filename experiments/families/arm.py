"""Arms among spheres: the joint-space plan (:func:`cbfrrt.experiments.arm.plan.plan_arm`), executed
with the arm's position servos (:func:`cbfrrt.sim.arm.scene.execute_arm`).

The servos lag a moving reference: for ``tau = kp (q_ref - q) - kv q' - damping q'`` a
ramp of speed ``v`` is followed with a steady lag of ``v (kv + damping) / kp``. The
reference is therefore the planned path on a slower clock, ``t_exec = s * t_plan``, with
the smallest ``s >= 1`` that keeps every joint's steady lag within
:data:`TRACKING_LAG_RAD`; the geometric path is unchanged. The path is extended to the goal
centre when that straight segment is collision-free (:func:`reference_to_goal`). The video
plays the execution back ``s`` times faster, on the plan's clock. When a sphere the planner
knows moves, the plan is only valid on the simulation's clock: ``s = 1`` is forced
(:func:`execution_scale`; the scenario chooses a speed whose lag its margin covers).

The MuJoCo scene holds every sphere of the file (:meth:`ArmScenario.scene_spheres`: the
ones the planner is not told about too, moving by their motions on the simulation
clock); the planner sees the known ones only (:func:`cbfrrt.experiments.arm.plan.plan_arm`).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from cbfrrt.control.arm.filter import ArmCBFFilter, ArmFilterConfig
from cbfrrt.control.arm.replan import StallWatch
from cbfrrt.control.reference import distance_to_polyline, extend_to_goal, goal_gap, path_length
from cbfrrt.experiments.arm.plan import ArmPlan, path_segments, plan_arm
from cbfrrt.experiments.arm.schema import ArmScenario
from cbfrrt.experiments.artifacts.video import close_video, open_video
from cbfrrt.experiments.errors import InputError, RunFailed
from cbfrrt.experiments.families.base import Family, RunOptions, log, planner_stats
from cbfrrt.planning.arm.barriers import capsule_clearances
from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim.arm.loop import PathReference, execute_arm_cbf
from cbfrrt.sim.arm.model import reach_bound, robot_kinematics, robot_model
from cbfrrt.sim.arm.scene import CAMERA, build_arm_scene, execute_arm, update_spheres
from cbfrrt.sim.monitors import ARM_CLEARANCE_MEASURE
from cbfrrt.sim.video import Polyline

TRACKING_LAG_RAD = 0.05  # steady servo lag allowed per joint when choosing the time scale
SETTLE_S = 1.0  # simulated time after the reference ends [s]
# The CBF controller (sim.controller = "cbf", docs/design.md "Arm closed loop"):
CBF_MARGIN_M = 0.01  # clearance the filter adds to every capsule-sphere radius sum [m]
CBF_KP = 3.0  # proportional gain of the reference [1/s]
ACCEL_LAG_RAD = 0.01  # servo lag allowed under the acceleration bound, per joint [rad]
# Bounded waiting under the CBF loop (control/arm/replan.py): replan when the reference is
# STALL_AHEAD_RAD ahead and the arm came less than STALL_RAD nearer the path's end over
# STALL_WINDOW_S.
STALL_WINDOW_S, STALL_RAD, STALL_AHEAD_RAD, MAX_REPLANS = 1.0, 0.05, 0.2, 3
VIDEO_WIDTH, VIDEO_HEIGHT, VIDEO_FPS = 480, 360, 30.0
PLAN_CLEARANCE_MEASURE = {  # the summary's planned clearance figures (planning geometry)
    "min_capsule_clearance_m": "smallest capsule-sphere surface distance at the planned "
                               "path's sub-nodes (m), from the planner's geometry, not MuJoCo",
    "ik.min_clearance_m": "capsule-sphere surface distance of the IK goal (m; with an "
                          "ee_goal), from the planner's geometry, not MuJoCo",
}


# ---------------------------------------------------------------------------- checks
def validate(scn: ArmScenario) -> None:
    """The scenario against its robot model: joint names and limits, the start's and the
    goal's clearance, the reach of an ``ee_goal`` (raises ValueError)."""
    arm = robot_model(scn.robot)
    names, active = arm.joint_names, scn.active_names
    unknown = [n for n in active if n not in names]
    if unknown:
        raise ValueError(f"active_joints: unknown joint(s) {unknown}; {scn.robot} has {list(names)}")
    for n in scn.fixed:
        if n not in names:
            raise ValueError(f"fixed: unknown joint {n!r}; {scn.robot} has {list(names)}")
        if n in active:
            raise ValueError(f"fixed: joint {n!r} is also in active_joints")
    missing = [n for n in names if n not in active and n not in scn.fixed]
    if missing:
        raise ValueError(f"fixed: no angle for the inactive joint(s) {missing}")
    lo, hi = arm.lower, arm.upper
    for n, v in scn.fixed.items():
        j = names.index(n)
        if not lo[j] <= v <= hi[j]:
            raise ValueError(f"fixed.{n} = {v} is outside the joint limits [{lo[j]}, {hi[j]}]")
    spheres = scn.spheres()
    _check_start_all(scn, arm)
    checks = [("start", scn.start)] + ([("goal", scn.goal)] if scn.goal is not None else [])
    checks += [("ik.seed", scn.ik.seed)] if scn.ik.seed is not None else []
    for what, vals in checks:
        _check_angles(scn, arm, what, vals)
        if what != "ik.seed" and spheres:
            _check_clearance(scn, arm, what, vals, spheres)
    if scn.ee_goal is not None:
        _check_ee_goal(scn, spheres)


def _check_angles(scn, arm, what: str, vals) -> None:
    active, names = scn.active_names, arm.joint_names
    if len(vals) != len(active):
        raise ValueError(f"{what} has {len(vals)} angles but there are {len(active)} active "
                         f"joints {active}")
    for v, j in zip(vals, [names.index(n) for n in active], strict=True):
        if not arm.lower[j] <= v <= arm.upper[j]:
            raise ValueError(f"{what}: {names[j]} = {v} is outside the joint limits "
                             f"[{arm.lower[j]}, {arm.upper[j]}]")


def _check_clearance(scn, arm, what: str, vals, spheres) -> None:
    g = capsule_clearances(robot_kinematics(scn.robot), spheres, scn.full_q(vals))
    j, i = np.unravel_index(int(np.argmin(g)), g.shape)
    if g[j, i] < 0:
        raise ValueError(f"{what} collides: capsule {arm.capsules[j].name} overlaps "
                         f"obstacles[{i}] (clearance {g[j, i]:.4f} m < 0)")


def _check_start_all(scn, arm) -> None:
    """The start against every sphere of the file at ``t = 0`` (the unknown ones where
    their motion has them then), named by its index in the file."""
    spheres, motions = scn.scene_spheres()
    if not spheres:
        return
    at0 = [Sphere(s.center + (m.offset(0.0) if m is not None else 0.0), s.radius)
           for s, m in zip(spheres, motions, strict=True)]
    g = capsule_clearances(robot_kinematics(scn.robot), at0, scn.full_q(scn.start))
    j, i = np.unravel_index(int(np.argmin(g)), g.shape)
    if g[j, i] < 0:
        kind = "" if scn.obstacles[i].known else " (known = false)"
        raise ValueError(f"start collides at t = 0: capsule {arm.capsules[j].name} overlaps "
                         f"obstacles[{i}]{kind} (clearance {g[j, i]:.4f} m < 0)")


def _check_ee_goal(scn, spheres) -> None:
    shoulder, reach = reach_bound(scn.robot)
    dist = float(np.linalg.norm(np.array(scn.ee_goal) - shoulder))
    if dist > reach:
        raise ValueError(f"ee_goal {scn.ee_goal} is {dist:.3f} m from the shoulder, beyond the "
                         f"arm's reach ({reach:.3f} m)")
    for i, s in enumerate(spheres):
        if np.linalg.norm(np.array(scn.ee_goal) - s.center) < s.radius:
            raise ValueError(f"ee_goal {scn.ee_goal} lies inside obstacles[{i}]")


# ---------------------------------------------------------------------------- figures
def servo_lag_constants(arm) -> np.ndarray:
    """``(kv + damping) / kp`` [s] of each joint's position actuator (arm's q order)."""
    m = arm.mj_model
    out = np.zeros(arm.nq)
    for j, name in enumerate(arm.joint_names):
        jid = m.joint(name).id
        acts = [a for a in range(m.nu) if m.actuator_trnid[a, 0] == jid]
        if not acts:
            raise ValueError(f"{arm.name}: joint {name} has no actuator")
        a = acts[0]
        kp, kv = float(m.actuator_gainprm[a, 0]), -float(m.actuator_biasprm[a, 2])
        out[j] = (kv + float(m.dof_damping[m.jnt_dofadr[jid]])) / kp
    return out


def time_scale(arm, path_t: np.ndarray, path_q: np.ndarray,
               lag: float = TRACKING_LAG_RAD) -> float:
    """Smallest ``s >= 1`` with ``max |dq_j/dt| * lag_constant_j / s <= lag`` (module doc)."""
    if len(path_t) < 2:
        return 1.0
    dt = np.diff(path_t)
    ok = dt > 0
    speed = np.abs(np.diff(path_q, axis=0)[ok] / dt[ok, None]).max(axis=0)
    return float(max(1.0, np.max(speed * servo_lag_constants(arm)) / lag))


def execution_scale(plan, arm, path_t: np.ndarray, path_q: np.ndarray) -> float:
    """:func:`time_scale`, or 1 when a sphere the planner knows moves: the plan is valid
    only on the simulation's clock then (the moving scenarios choose a planner speed
    whose servo lag stays within :data:`TRACKING_LAG_RAD`, and a margin for it)."""
    if any(s.moving for s in plan.spheres):
        return 1.0
    return time_scale(arm, path_t, path_q)


def reference_to_goal(plan, step: float = 0.01):
    """The planned path, extended by a straight joint-space segment from its last
    sub-node (inside the goal ball) to the goal centre at the planner's speed, when the
    capsule clearance stays positive along it (sampled every ``step`` rad); else the
    path as planned. Returns ``(t, q, extended)``."""
    t, q = plan.path_t, plan.path_q
    dofs = plan.active_dofs
    goal = plan.q_goal[dofs]
    gap = goal_gap(q, goal, dofs)
    if gap < 1e-9 or len(t) < 1:
        return t, q, False
    speed = plan.scenario.planner.speed
    s = np.linspace(0.0, 1.0, max(2, int(np.ceil(gap / step)) + 1))
    X = q[-1, dofs] + s[:, None] * (goal - q[-1, dofs])
    T = t[-1] + s * gap / speed  # when the extension is there (moving spheres)
    if plan.spheres and plan.capsule_barrier.clearance_batch(X, T).min() <= 0:
        return t, q, False
    return (*extend_to_goal(t, q, goal, dofs, speed), True)


def plan_summary(plan) -> dict:
    r = plan.result
    scn = plan.scenario
    out = {
        "scenario": scn.name,
        "seed": plan.seed,
        "robot": scn.robot,
        "success": r.success,
        **planner_stats(r),
        "joint_names": list(scn.joint_names),
        "active_joints": scn.active_names,
        "q_start": plan.q_start,
        "q_goal": plan.q_goal,
        "goal_radius": scn.goal_radius,
        "path_nodes": len(r.path_t),
        "path_duration_s": float(r.path_t[-1] - r.path_t[0]) if r.success else None,
        "path_length": path_length(plan.path_q) if r.success else None,
        "path_length_unit": "rad",
        "min_barrier": None,
        "min_barrier_label": None,
        "min_capsule_barrier": None,
        "min_capsule_barrier_label": None,
        "active_barriers": [],
        "min_capsule_clearance_m": plan.min_clearance if r.success else None,
        "clearance_measure": dict(PLAN_CLEARANCE_MEASURE),  # what the clearance figures are
    }
    if r.success and plan.active.any():
        v = np.where(plan.active, plan.values, np.inf)
        j = int(np.argmin(v.min(axis=0)))
        out["min_barrier"] = float(v.min())
        out["min_barrier_label"] = plan.labels[j]
        caps = plan.capsule_barrier.n_rows
        vc = v[:, :caps]
        if np.isfinite(vc).any():
            out["min_capsule_barrier"] = float(vc.min())
            out["min_capsule_barrier_label"] = plan.labels[int(np.argmin(vc.min(axis=0)))]
        out["active_barriers"] = [plan.labels[j] for j in range(caps) if plan.active[:, j].any()]
    if plan.ik is not None:
        ik = plan.ik
        out["ik"] = {"position_error": ik.position_error,
                     "orientation_error": ik.orientation_error, "converged": ik.converged,
                     "iterations": ik.iterations, "min_clearance_m": ik.min_clearance,
                     "ee_goal": list(scn.ee_goal)}
    return out


# ---------------------------------------------------------------------------- execution
def acceleration_bound(arm, path_q, lag: float = ACCEL_LAG_RAD) -> np.ndarray:
    """Per joint, the acceleration ``a`` whose servo lag ``M_jj a / kp_j`` stays within
    ``lag`` at every configuration of ``path_q`` (``M_jj``: the diagonal of MuJoCo's
    mass matrix, armature included): ``lag kp_j / max M_jj`` [rad/s^2]."""
    m = arm.mj_model
    d = mujoco.MjData(m)
    jids = [m.joint(n).id for n in arm.joint_names]
    acts = [[a for a in range(m.nu) if m.actuator_trnid[a, 0] == j][0] for j in jids]
    kp = np.array([float(m.actuator_gainprm[a, 0]) for a in acts])
    dof = np.array([m.jnt_dofadr[j] for j in jids])
    qadr = np.array([m.jnt_qposadr[j] for j in jids])
    inertia = np.zeros(len(jids))
    full = np.zeros((m.nv, m.nv))
    for q in np.asarray(path_q, float):
        d.qpos[qadr] = q
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, full)
        inertia = np.maximum(inertia, full[dof, dof])
    return lag * kp / inertia


@dataclass(frozen=True, eq=False)
class FilterFactory:
    """The closed loop's filter factory: ``radii -> ArmCBFFilter`` (the radii of the
    scene's obstacle geoms, as MuJoCo has them) for ``dofs`` of ``arm`` with ``config``;
    DAQP for the steps the exact forms leave (deterministic)."""

    arm: object
    dofs: tuple[int, ...]
    q_start: np.ndarray
    config: ArmFilterConfig

    def __call__(self, radii) -> ArmCBFFilter:
        dofs = list(self.dofs)
        return ArmCBFFilter(self.arm.kinematics(), radii, self.arm.lower[dofs],
                            self.arm.upper[dofs], dofs, self.q_start, self.config,
                            backend="daqp")


def cbf_filter(plan: ArmPlan, arm, scene) -> FilterFactory:
    """The filter of ``plan``'s CBF loop: the planner's gain ``k`` and speed bound,
    :data:`CBF_MARGIN_M`, :data:`CBF_KP`, the acceleration bound of
    :func:`acceleration_bound` along the plan."""
    scn, dofs = plan.scenario, plan.active_dofs
    a_max = acceleration_bound(arm, plan.path_q)[dofs]
    cfg = ArmFilterConfig(k=scn.planner.k, margin=CBF_MARGIN_M, kp=CBF_KP,
                          u_max=scn.planner.u_max, a_max=tuple(a_max.tolist()),
                          dt=scn.sim.control_dt)
    return FilterFactory(arm, tuple(dofs), plan.q_start, cfg)


def stall_watch(scn: ArmScenario) -> StallWatch:
    """Bounded waiting's watch (:data:`STALL_WINDOW_S` ... :data:`MAX_REPLANS`)."""
    return StallWatch(max(1, round(STALL_WINDOW_S / scn.sim.control_dt)), STALL_RAD,
                      STALL_AHEAD_RAD, MAX_REPLANS)


def replanner(plan: ArmPlan, arm):
    """The loop's ``replan(q, centers, radii, attempt)``: the plan's scenario from the
    measured configuration to the plan's joint goal among the spheres as MuJoCo has them
    now, seed ``seed + 1 + attempt``; the new path time-scaled as the first (``(t, q)``),
    or ``None`` without a path. A sphere the planner knows keeps the velocity the plan
    assumed (world frame, from its measured centre, on the new plan's clock, which starts
    now; under a robustness level too: the planner knows the nominal motion only); one it
    is not told about is static at its measured centre (no velocity is read from the file
    for it).
    The scene's obstacle geoms are the file's spheres in file order (any further geom,
    one the file does not have, is taken as static too)."""
    scn, dofs = plan.scenario, plan.active_dofs
    velocities = known_velocities(scn)

    def replan(q, centers, radii, attempt: int):
        data = scn.model_dump()
        data.update(start=np.asarray(q, float)[dofs].tolist(),
                    goal=plan.q_goal[dofs].tolist(), ee_goal=None, ee_goal_quat=None,
                    obstacles=[{"center": [float(x) for x in c], "radius": float(r),
                                "velocity": velocities[i] if i < len(velocities) else [0.0] * 3}
                               for i, (c, r) in enumerate(zip(centers, radii, strict=True))])
        try:
            again = plan_arm(ArmScenario.model_validate(data), plan.seed + 1 + attempt)
        except (InputError, RunFailed, ValueError):
            return None
        if not again.success:
            return None
        t, path, _ = reference_to_goal(again)
        s = execution_scale(again, arm, t, path)
        return t[0] + s * (t - t[0]), path

    return replan


def known_velocities(scn: ArmScenario) -> list[list[float]]:
    """Per obstacle of the file, its constant velocity in the world frame [m/s] when the
    planner knows it, else zero (what a replan may assume of it)."""
    known = iter(scn.spheres())
    return [[float(x) for x in next(known).velocity] if o.known else [0.0, 0.0, 0.0]
            for o in scn.obstacles]


def move_obstacles(scene):
    """How the obstacle spheres move in the CBF loop (``(data, t)``: their motions on the
    simulation clock, :func:`cbfrrt.sim.arm.scene.update_spheres`), or ``None``: all
    static."""
    if not scene.moving:
        return None
    return lambda d, t: update_spheres(scene, d, t)


def execute(plan: ArmPlan, arm, od, opts: RunOptions, perturbation=None) -> dict:
    """Time-scale the plan, run it with the position servos or the CBF loop, write
    ``trajectory.npz`` (and ``video.mp4``); returns the summary additions and the
    trajectory. The scene holds every sphere of the scenario executed (``perturbation``'s,
    :class:`cbfrrt.experiments.bench.robustness.Perturbation`, or the plan's), moving by
    its motion."""
    scn = plan.scenario
    world = perturbation.scenario(scn) if perturbation is not None else scn
    spheres, motions = world.scene_spheres()
    path_t, path_q, extended = reference_to_goal(plan)
    scale = execution_scale(plan, arm, path_t, path_q)
    ref_t = path_t[0] + scale * (path_t - path_t[0])
    segs = path_segments(plan, arm)
    view = np.concatenate([segs.reshape(-1, 3)] + [
        s.center + s.radius * np.array([[1.0, 1, 1], [-1, -1, -1]]) for s in spheres])
    scene = build_arm_scene(arm, spheres, visual=opts.video, view_points=view, motions=motions)
    log(opts, f"executing in MuJoCo: reference slowed {scale:.1f}x (servo lag <= "
              f"{TRACKING_LAG_RAD} rad), {ref_t[-1] - ref_t[0] + SETTLE_S:.1f} s simulated")
    video = open_video(od.path("video.mp4"), scene.mj_model, width=VIDEO_WIDTH,
                       height=VIDEO_HEIGHT, fps=VIDEO_FPS, camera=CAMERA) if opts.video else None
    frames = _frames(video, plan, arm, scale) if video else None
    make = cbf_filter(plan, arm, scene) if scn.sim.controller == "cbf" else None
    try:
        if make is not None:
            ex = execute_arm_cbf(scene, PathReference(ref_t, path_q), make,
                                 plan.active_dofs, scn.sim.physics_dt, scn.sim.control_dt,
                                 settle_s=SETTLE_S, move_obstacles=move_obstacles(scene),
                                 on_step=frames, stall=stall_watch(scn),
                                 replan=replanner(plan, arm))
        else:
            ex = execute_arm(arm, spheres, ref_t, path_q, scn.sim.physics_dt,
                             scn.sim.control_dt, settle_s=SETTLE_S, scene=scene, on_step=frames)
    except BaseException as err:
        close_video(video, err)
        if isinstance(err, RuntimeError):
            raise RunFailed(f"{scn.name}: {err}") from None
        raise
    render_s = ex["callback_time_s"] + close_video(video)
    traj = _trajectory(plan, arm, ex, scale, (spheres, motions))
    od.write_npz("trajectory.npz", **traj)
    summary = _execution_summary(plan, arm, ex, path_q, scale, extended, render_s, spheres)
    if make is not None:
        summary.update(_filter_summary(ex, make))
    if video is not None:
        summary["video"] = {"frames": video.frames_written, "fps": VIDEO_FPS,
                            "width": VIDEO_WIDTH, "height": VIDEO_HEIGHT, "camera": CAMERA,
                            "speedup": scale}
    log(opts, f"executed {summary['sim_time_s']:.1f} s in MuJoCo ({summary['realtime_factor']:.0f}x "
              f"real time), reached goal: {summary['reached_goal']} (final error "
              f"{summary['final_joint_error_rad']:.3f} rad), min 3-D clearance "
              f"{ex['link_clearance'].min():.3f} m, {summary['collisions']} contact steps, "
              f"tracking error max {summary['tracking_error_rad']['max']:.3f} rad, path "
              f"deviation max {summary['path_deviation_rad']['max']:.3f} rad")
    return {"summary": summary, "trajectory": traj}


def _filter_summary(ex: dict, make) -> dict:
    """The CBF loop's figures, named as the mobile filter's where they mean the same."""
    st = ex["filter"].as_dict()
    return {
        "controller": "cbf",
        "filter_steps": st["steps"],
        "filter_active_steps": st["active_steps"],  # the command differs from the reference
        # no admissible command: the least-violating one (filter_recovered_steps) or braking
        "filter_infeasible_steps": st["infeasible_steps"],
        "filter_recovered_steps": st["recovered_steps"],
        "filter_solver_calls": st["solver_calls"],  # steps the exact forms left to DAQP
        "filter_solve_time_s": st["solve_time_s"],
        "filter_step_time_us": {"mean": st["mean_step_time_us"], "max": st["max_step_time_us"]},
        "servo_error_rad": ex["servo_error_rad"],  # largest |q_cmd - q|
        "replans": sum(e["planned"] for e in ex["replans"]),  # bounded waiting: new paths
        "replan_events": ex["replans"],  # every stall: its time, whether a path was found
        "cbf": {"margin_m": CBF_MARGIN_M, "kp": CBF_KP,
                "a_max_rad_s2": list(make.config.a_max), "accel_lag_rad": ACCEL_LAG_RAD},
    }


def _frames(video, plan: ArmPlan, arm, scale: float):
    """The observer that writes the frames due (the video runs on the plan's clock)."""
    kin = arm.kinematics()
    ee_path = np.array([kin.ee_position(q) for q in plan.path_q])
    overlays = [Polyline(ee_path, rgba=(0.1, 0.8, 0.25, 1.0), width=3.0, max_segments=300)]

    def on_step(d):
        due = video.frames_due(d.time / scale)
        if due:
            video.add_frame(d, overlays, repeat=due)

    return on_step


def sphere_track(spheres, motions, t) -> np.ndarray:
    """Every sphere's centre at every time of ``t``: ``(T, S, 3)`` [m], world (the
    motions are pure functions of the simulation time, as the scene moves them)."""
    out = np.repeat(np.array([s.center for s in spheres], float).reshape(1, -1, 3),
                    len(t), axis=0)
    for i, m in enumerate(motions):
        if m is not None:
            out[:, i] += np.array([m.offset(float(x)) for x in t]).reshape(-1, 3)
    return out


def _trajectory(plan: ArmPlan, arm, ex: dict, scale: float, world) -> dict:
    """``trajectory.npz``'s arrays; ``world = (spheres, motions)`` of the scene. With a
    moving sphere also ``obstacle_track`` (:func:`sphere_track` at ``t``); with one the
    planner is not told about, ``obstacle_known``."""
    spheres, motions = world
    extra = {k: ex[k] for k in ("filter_t", "filter_u", "filter_u_ref", "filter_h",
                                "filter_status") if k in ex}
    if extra:
        extra["filter_labels"] = np.array(ex["filter_labels"])
    if any(m is not None for m in motions):
        extra["obstacle_track"] = sphere_track(spheres, motions, ex["t"])
    if not all(o.known for o in plan.scenario.obstacles):
        extra["obstacle_known"] = np.array([o.known for o in plan.scenario.obstacles])
    return {**extra,
        "t": ex["t"],
        "qpos": ex["qpos"],
        "qref": ex["qref"],
        "obstacle_xyz": np.array([s.center for s in spheres], float).reshape(-1, 3),
        "obstacle_radius": np.array([s.radius for s in spheres], float),
        "link_clearance": ex["link_clearance"],
        "link_names": np.array([c.name for c in arm.capsules]),
        "contacts": ex["contacts"],
        "link_segments": ex["segments"],
        "ee_xyz": ex["ee"],
        "joint_names": np.array(plan.scenario.joint_names),
        "time_scale": np.array(scale),
    }


def _execution_summary(plan: ArmPlan, arm, ex: dict, path_q, scale: float, extended: bool,
                       render_s: float, spheres) -> dict:
    dofs, scn = plan.active_dofs, plan.scenario
    err = ex["qpos"] - ex["qref"]
    err_n = np.linalg.norm(err[:, dofs], axis=1)
    dev = distance_to_polyline(ex["qpos"][:, dofs], path_q[:, dofs])
    final_err = float(np.linalg.norm(ex["qpos"][-1, dofs] - plan.q_goal[dofs]))
    clr, contacts, t = ex["link_clearance"], ex["contacts"], ex["t"]
    sim_time, wall = float(t[-1] - t[0]), ex["wall_time_s"]
    summary = {
        "executed": True,
        "reached_goal": bool(final_err <= scn.goal_radius),
        "final_joint_error_rad": final_err,
        "min_clearance_m": float(clr.min()) if spheres else None,
        "min_clearance_link": (str(arm.capsules[int(np.argmin(clr.min(axis=0)))].name)
                               if spheres else None),
        "clearance_measure": {**PLAN_CLEARANCE_MEASURE, **ARM_CLEARANCE_MEASURE},
        "collisions": int((contacts > 0).sum()),
        "contacts_total": int(contacts.sum()),
        "tracking_error_rad": {"max": float(err_n.max()), "rms": float(np.sqrt(np.mean(
            err_n ** 2))), "max_per_joint": np.abs(err).max(axis=0)},
        "path_deviation_rad": {"max": float(dev.max()), "rms": float(np.sqrt(np.mean(
            dev ** 2)))},
        "time_scale": scale,
        "reference_extended_to_goal": extended,
        "tracking_lag_bound_rad": TRACKING_LAG_RAD,
        "sim_time_s": sim_time,
        "wall_time_s": wall,
        "render_time_s": render_s,
        "realtime_factor": sim_time / wall if wall > 0 else None,
    }
    return summary


# ---------------------------------------------------------------------------- family
class ArmFamily(Family):
    type = "arm"
    schema = ArmScenario
    joint_space = True
    perturbable = True  # the sphere-speed level only (bench.robustness.ARM_KINDS)

    def validate(self, scn: ArmScenario) -> None:
        validate(scn)

    def make_plan(self, scn: ArmScenario, seed: int, opts: RunOptions) -> ArmPlan:
        """Raises InputError (exit 2) for an unreachable or colliding IK goal, RunFailed
        (exit 1) when the IK does not converge."""
        arm = robot_model(scn.robot)
        if scn.ee_goal is not None:
            log(opts, f"{scn.name}: solving IK for the end-effector goal {list(scn.ee_goal)}")
        plan = plan_arm(scn, seed)
        if plan.ik is not None:
            log(opts, f"IK: converged in {plan.ik.iterations} iterations, position error "
                      f"{plan.ik.position_error * 1e3:.2f} mm, clearance "
                      f"{plan.ik.min_clearance:.3f} m")
        st = plan.result.stats
        log(opts, f"{arm.name}: {'path found' if plan.success else 'NO PATH'} in "
                  f"{st.plan_time_s * 1e3:.0f} ms, {len(plan.result.tree)} vertices, "
                  f"{st.qp_solves} QP solves ({st.stop_reason})")
        if plan.success:
            s = plan_summary(plan)
            log(opts, f"path: {len(plan.path_t)} sub-nodes, {s['path_length']:.2f} rad, "
                      f"min capsule clearance {plan.min_clearance:.3f} m, min active barrier "
                      f"{s['min_barrier']:.4g} ({s['min_barrier_label']})")
        return plan

    def summary(self, plan: ArmPlan) -> dict:
        return plan_summary(plan)

    def executable(self, plan: ArmPlan) -> bool:
        return plan.success

    def plan_figures(self, plan: ArmPlan) -> dict:
        r, st = plan.result, plan.result.stats
        return {
            "success": r.success,
            "plan_time_s": st.plan_time_s,
            "tree_nodes": len(r.tree),
            "iterations": st.iterations,
            "qp_solves": st.qp_solves,
            "qp_time_s": st.qp_time_s,
            "qp_infeasible": st.qp_infeasible,
            "qp_not_converged": st.qp_not_converged,
            "edges_truncated": st.edges_truncated,
            "substeps": int(st.substeps),
            "kernel_time_s": st.kernel_time_s,
            "path_length": (float(np.linalg.norm(np.diff(r.path_x, axis=0), axis=1).sum())
                            if r.success else None),
            "min_barrier": float(plan.values.min()) if r.success and plan.values.size else None,
            "min_clearance": plan.min_clearance if r.success else None,
            "start_safe": True,
            "stop_reasons": [st.stop_reason],
        }

    def execute(self, plan: ArmPlan, od, opts: RunOptions, perturbation=None) -> dict:
        """``perturbation``: the sphere-speed level (the scene's spheres move as its
        scenario says; the plan is the nominal one)."""
        return execute(plan, robot_model(plan.scenario.robot), od, opts, perturbation)

    def add_execution(self, summary: dict, plan: ArmPlan, executed: dict) -> None:
        ex = executed["summary"]
        summary.update(ex)
        summary["success"] = bool(ex["reached_goal"] and ex["collisions"] == 0)

    def write_plan_files(self, od, plan: ArmPlan) -> None:
        scn, r = plan.scenario, plan.result
        od.write_npz(
            "path.npz",
            robot0=(np.column_stack([plan.path_t, plan.path_q]) if r.success
                    else np.zeros((0, 1 + len(scn.joint_names)))),
            obstacle_xyz=np.array([s.center for s in plan.spheres], float).reshape(-1, 3),
            obstacle_radius=np.array([s.radius for s in plan.spheres], float),
            joint_names=np.array(scn.joint_names),
            active_joints=np.array(scn.active_names),
            q_start=plan.q_start,
            q_goal=plan.q_goal,
            barrier_labels=np.array(plan.labels),
            barrier_values=plan.values,
            barrier_active=plan.active,
            capsule_clearance=plan.clearance,
        )
        od.write_npz("tree.npz", **{f"robot0_{k}": v for k, v in r.tree.as_arrays().items()})

    def plot(self, path, plan: ArmPlan, executed: dict | None, title: str) -> None:
        from cbfrrt.experiments.arm.plots import plot_arm  # matplotlib: only when drawing

        plot_arm(path, plan, executed["trajectory"] if executed else None, title=title)

    def record(self, path, plan: ArmPlan, executed: dict | None) -> None:
        from cbfrrt.experiments.arm.recording import record_arm  # rerun: only when recording

        record_arm(path, plan, robot_model(plan.scenario.robot), executed)

    def failure(self, plan: ArmPlan, summary: dict) -> str | None:
        if not plan.success:
            return f"no path within the budget ({plan.result.stats.stop_reason})"
        if not summary["success"]:
            return "the executed motion did not reach the goal without contact"
        return None

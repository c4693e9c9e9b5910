"""``cbfrrt run <arm scenario>``: plan in joint space, execute in MuJoCo, write the outputs.

Same conventions as :func:`experiments.run.run_mobile`: progress lines on stderr, one
atomic output folder, exit codes from :mod:`experiments.errors` (0 success; 1 no path
within the budget, IK not converged, goal not reached or a contact when executed, the
files still written; 2 bad input; 3 no OpenGL backend for the video).

Execution time-scales the plan. The arm's position servos lag a moving reference: for
``tau = kp (q_ref - q) - kv q' - damping q'`` a ramp of speed ``v`` is followed with a
steady lag of ``v (kv + damping) / kp`` (0.25 s for the planar arm's shoulder: at the
planned 4 rad/s that is 1 rad; measured 0.69 rad). The reference is therefore the
planned path on a slower clock, ``t_exec = s * t_plan``, with the smallest ``s >= 1``
that keeps every joint's steady lag within :data:`TRACKING_LAG_RAD` (the planned
joint speeds are read off the path). The geometric path is unchanged; the summary
gives ``time_scale``, the tracking error against the time-scaled reference and the
deviation from the reference polyline. The planned path is extended to the goal centre
when that straight segment is collision-free (:func:`reference_to_goal`, as the mobile
runs do), so the servos settle inside the goal ball rather than on its rim. The video
plays the execution back ``time_scale`` times faster, i.e. on the plan's clock
(``video.speedup``).
"""

from __future__ import annotations

import re
import time

import numpy as np

from experiments.errors import EXIT_FAILED, EXIT_OK, RendererUnavailable
from experiments.outputs import (
    atomic_output_dir,
    check_destination,
    recording_write_errors,
    versions,
)
from experiments.run import RunOptions, default_out, log, planner_stats

TRACKING_LAG_RAD = 0.05  # steady servo lag allowed per joint when choosing the time scale
SETTLE_S = 1.0  # simulated time after the reference ends [s]
VIDEO_WIDTH, VIDEO_HEIGHT, VIDEO_FPS = 480, 360, 30.0
CSPACE_GRID = 200  # C-space obstacle image resolution for the 2-link arm


# ---------------------------------------------------------------------------- figures
def joint_path_length(path_q: np.ndarray) -> float:
    """Length of the joint-space polyline [rad]."""
    if len(path_q) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(path_q, axis=0), axis=1)))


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


def reference_to_goal(plan, step: float = 0.01):
    """The planned path, extended by a straight joint-space segment from its last
    sub-node (inside the goal ball) to the goal centre at the planner's speed, when the
    capsule clearance stays positive along it (sampled every ``step`` rad); else the
    path as planned. Returns ``(t, q, extended)``: the servos then settle at the goal
    centre instead of on the rim of the goal ball."""
    t, q = plan.path_t, plan.path_q
    dofs = plan.active_dofs
    gap = float(np.linalg.norm(plan.q_goal[dofs] - q[-1, dofs]))
    if gap < 1e-9 or len(t) < 1:
        return t, q, False
    s = np.linspace(0.0, 1.0, max(2, int(np.ceil(gap / step)) + 1))
    X = q[-1, dofs] + s[:, None] * (plan.q_goal[dofs] - q[-1, dofs])
    if plan.spheres and plan.capsule_barrier.clearance_batch(X).min() <= 0:
        return t, q, False
    end = q[-1].copy()
    end[dofs] = plan.q_goal[dofs]
    speed = plan.scenario.planner.speed
    return np.append(t, t[-1] + gap / speed), np.vstack([q, end]), True


def distance_to_polyline_nd(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Euclidean distance of each point ``(T, n)`` to the polyline ``(K, n)``."""
    if len(poly) < 2:
        return np.linalg.norm(points - poly[0], axis=1)
    a, ab = poly[:-1], np.diff(poly, axis=0)
    L2 = np.maximum(np.einsum("ki,ki->k", ab, ab), 1e-18)
    out = np.empty(len(points))
    for s in range(0, len(points), 256):
        P = points[s : s + 256, None, :]
        u = np.clip(np.einsum("tki,ki->tk", P - a, ab) / L2, 0.0, 1.0)
        d = P - (a + u[..., None] * ab)
        out[s : s + 256] = np.sqrt(np.einsum("tki,tki->tk", d, d).min(axis=1))
    return out


def path_segments(plan, arm) -> np.ndarray:
    """Capsule axis endpoints along the planned path: ``(K, L, 2, 3)`` (world)."""
    from planning.arm_barriers import BatchedCapsuleKinematics

    if not len(plan.path_q):
        return np.zeros((0, len(arm.capsules), 2, 3))
    P, _ = BatchedCapsuleKinematics(arm.kinematics()).forward(plan.path_q, jacobians=False)
    return np.asarray(P)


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
        "path_length": joint_path_length(plan.path_q) if r.success else None,
        "path_length_unit": "rad",
        "min_barrier": None,
        "min_barrier_label": None,
        "min_capsule_barrier": None,
        "min_capsule_barrier_label": None,
        "active_barriers": [],
        "min_capsule_clearance_m": plan.min_clearance if r.success else None,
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


# ---------------------------------------------------------------------------- run
def run_arm(scn, opts: RunOptions) -> int:
    """Plan ``scn`` (an :class:`~experiments.arm_scenario.ArmScenario`), execute unless
    ``opts.plan_only``, write the outputs; returns the exit code (module docstring).

    Raises InputError (exit 2) for an unreachable or colliding IK goal, RunFailed
    (exit 1) when the IK does not converge, RendererUnavailable (exit 3).
    """
    from experiments.arm import plan_arm
    from experiments.arm_plots import plot_arm
    from experiments.arm_scenario import robot_model

    seed = scn.seed if opts.seed is None else opts.seed
    out = check_destination(opts.out or default_out(scn.name, seed), "run")
    t_wall = time.perf_counter()
    arm = robot_model(scn.robot)
    if scn.ee_goal is not None:
        log(opts, f"{scn.name}: solving IK for the end-effector goal {list(scn.ee_goal)}")
    plan = plan_arm(scn, seed)
    if plan.ik is not None:
        log(opts, f"IK: converged in {plan.ik.iterations} iterations, position error "
                  f"{plan.ik.position_error * 1e3:.2f} mm, clearance {plan.ik.min_clearance:.3f} m")
    st = plan.result.stats
    log(opts, f"{arm.name}: {'path found' if plan.success else 'NO PATH'} in "
              f"{st.plan_time_s * 1e3:.0f} ms, {len(plan.result.tree)} vertices, "
              f"{st.qp_solves} QP solves ({st.stop_reason})")
    summary = plan_summary(plan)
    if plan.success:
        log(opts, f"path: {len(plan.path_t)} sub-nodes, {summary['path_length']:.2f} rad, "
                  f"min capsule clearance {plan.min_clearance:.3f} m, min active barrier "
                  f"{summary['min_barrier']:.4g} ({summary['min_barrier_label']})")
    executed = None
    with atomic_output_dir(out, "run") as od:
        if not opts.plan_only and plan.success:
            executed = execute(plan, arm, od, opts)
            summary.update(executed["summary"])
            summary["success"] = bool(executed["summary"]["reached_goal"]
                                      and executed["summary"]["collisions"] == 0)
        else:
            summary["executed"] = False
        _write_plan_files(od, plan)
        plot_arm(od.path("plot.png"), plan, executed["trajectory"] if executed else None,
                 title=f"{scn.name}, seed {seed}")
        if opts.recording:
            with recording_write_errors(od.path("recording.rrd")):
                _write_recording(od, plan, arm, executed)
        summary["wall_time_total_s"] = time.perf_counter() - t_wall
        summary["versions"] = versions()
        summary["artifacts"] = dict(od.artifacts) | {"summary": "summary.json"}
        od.write_json("summary.json", summary)
    log(opts, f"wrote {out}/ ({', '.join(sorted(summary['artifacts'].values()))})")
    if not plan.success:
        log(opts, f"run failed: no path within the budget ({st.stop_reason})")
        return EXIT_FAILED
    if not summary["success"]:
        log(opts, "run failed: the executed motion did not reach the goal without contact")
        return EXIT_FAILED
    return EXIT_OK


def execute(plan, arm, od, opts) -> dict:
    """Time-scale the plan, run it with the position servos, write ``trajectory.npz``
    (and ``video.mp4``); returns the summary additions and the trajectory."""
    from sim.arm_sim import CAMERA, build_arm_scene, execute_arm

    scn = plan.scenario
    path_t, path_q, extended = reference_to_goal(plan)
    scale = time_scale(arm, path_t, path_q)
    ref_t = path_t[0] + scale * (path_t - path_t[0])
    segs = path_segments(plan, arm)
    view = np.concatenate([segs.reshape(-1, 3)] + [
        s.center + s.radius * np.array([[1.0, 1, 1], [-1, -1, -1]]) for s in plan.spheres])
    scene = build_arm_scene(arm, plan.spheres, visual=opts.video, view_points=view)
    log(opts, f"executing in MuJoCo: reference slowed {scale:.1f}x (servo lag <= "
              f"{TRACKING_LAG_RAD} rad), {ref_t[-1] - ref_t[0] + SETTLE_S:.1f} s simulated")
    video = None
    on_step = None
    if opts.video:
        from sim.video import Polyline, RenderingUnavailable, VideoWriter, ensure_gl

        kin = arm.kinematics()
        ee_path = np.array([kin.ee_position(q) for q in plan.path_q])
        overlays = [Polyline(ee_path, rgba=(0.1, 0.8, 0.25, 1.0), width=3.0, max_segments=300)]
        try:
            ensure_gl()
            video = VideoWriter(od.path("video.mp4"), scene.mj_model, width=VIDEO_WIDTH,
                                height=VIDEO_HEIGHT, fps=VIDEO_FPS, camera=CAMERA)
            video.__enter__()
        except RenderingUnavailable as err:
            raise RendererUnavailable(f"no OpenGL backend for the video ({err}); "
                                      "use --no-video or set MUJOCO_GL") from None

        def on_step(d):
            due = video.frames_due(d.time / scale)
            if due:
                video.add_frame(d, overlays, repeat=due)

    try:
        ex = execute_arm(arm, plan.spheres, ref_t, path_q, scn.sim.physics_dt,
                         scn.sim.control_dt, settle_s=SETTLE_S, scene=scene, on_step=on_step)
    except RuntimeError as err:
        if video is not None:
            video.__exit__(RuntimeError, err, None)
        from experiments.errors import RunFailed

        raise RunFailed(f"{scn.name}: {err}") from None
    except BaseException:
        if video is not None:
            video.__exit__(*__import__("sys").exc_info())
        raise
    render_s = ex["callback_time_s"]
    if video is not None:
        r0 = time.perf_counter()
        video.__exit__(None, None, None)
        render_s += time.perf_counter() - r0
    dofs = plan.active_dofs
    t = ex["t"]
    err = ex["qpos"] - ex["qref"]
    err_n = np.linalg.norm(err[:, dofs], axis=1)
    dev = distance_to_polyline_nd(ex["qpos"][:, dofs], path_q[:, dofs])
    final_err = float(np.linalg.norm(ex["qpos"][-1, dofs] - plan.q_goal[dofs]))
    clr = ex["link_clearance"]
    contacts = ex["contacts"]
    sim_time = float(t[-1] - t[0])
    wall = ex["wall_time_s"]
    spheres = plan.spheres
    traj = {
        "t": t,
        "qpos": ex["qpos"],
        "qref": ex["qref"],
        "obstacle_xyz": np.array([s.center for s in spheres], float).reshape(-1, 3),
        "obstacle_radius": np.array([s.radius for s in spheres], float),
        "link_clearance": clr,
        "link_names": np.array([c.name for c in arm.capsules]),
        "contacts": contacts,
        "link_segments": ex["segments"],
        "ee_xyz": ex["ee"],
        "joint_names": np.array(scn.joint_names),
        "time_scale": np.array(scale),
    }
    od.write_npz("trajectory.npz", **traj)
    summary = {
        "executed": True,
        "reached_goal": bool(final_err <= scn.goal_radius),
        "final_joint_error_rad": final_err,
        "min_clearance_m": float(clr.min()) if spheres else None,
        "min_clearance_link": (str(arm.capsules[int(np.argmin(clr.min(axis=0)))].name)
                               if spheres else None),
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
    if video is not None:
        summary["video"] = {"frames": video.frames_written, "fps": VIDEO_FPS,
                            "width": VIDEO_WIDTH, "height": VIDEO_HEIGHT, "camera": CAMERA,
                            "speedup": scale}
    log(opts, f"executed {sim_time:.1f} s in MuJoCo ({summary['realtime_factor']:.0f}x real "
              f"time), reached goal: {summary['reached_goal']} (final error {final_err:.3f} "
              f"rad), min clearance {clr.min():.3f} m, {summary['collisions']} contact steps, "
              f"tracking error max {err_n.max():.3f} rad, path deviation max {dev.max():.3f} rad")
    return {"summary": summary, "trajectory": traj}


def _write_plan_files(od, plan) -> None:
    scn = plan.scenario
    r = plan.result
    nq = len(scn.joint_names)
    od.write_npz(
        "path.npz",
        robot0=(np.column_stack([plan.path_t, plan.path_q]) if r.success
                else np.zeros((0, 1 + nq))),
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


def entity_name(label: str) -> str:
    """A barrier label as a Rerun entity path: ``link|sphere0`` -> ``link/sphere0``."""
    return re.sub(r"[^A-Za-z0-9_/\-]", "_", label.replace("|", "/").replace(">=", "_ge_")
                  .replace("<=", "_le_"))


def _write_recording(od, plan, arm, executed) -> None:
    from experiments.arm_recording import ArmRecorder

    scn = plan.scenario
    rec = ArmRecorder(od.path("recording.rrd"), f"{scn.name} seed {plan.seed}",
                      recording_id=f"{scn.name}-seed-{plan.seed}")
    try:
        rec.record(plan, arm, executed["trajectory"] if executed else None,
                   cspace=arm.name == "two-link-arm")
    finally:
        rec.close()

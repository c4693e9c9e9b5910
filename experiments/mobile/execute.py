"""Closed-loop execution of mobile plans: the wiring from a scenario to the scene
(:func:`build_scene`), the controllers (:mod:`cbfrrt.control.mobile.controllers`, bounded
waiting :mod:`cbfrrt.control.mobile.replan`), the MuJoCo loop (:func:`cbfrrt.sim.mobile.loop.run_mobile`,
clearances and contacts from :class:`cbfrrt.sim.monitors.MobileMonitor`), and from its
result to the trajectory, the summary and the files.

Every control period each robot's tracker (``sim.tracker``: ``"plain"``, or ``"mpc"``,
CBF-MPC on the look-ahead point, :class:`cbfrrt.control.mobile.mpc_steps.MPCSteps`) computes
``(v, omega)`` and a CBF safety filter (``sim.filter_point``: on the chassis centre or
the look-ahead point; gain ``sim.filter_k``, radii ``+ sim.safety_margin``; the circles,
and with CBF-MPC the other robots) filters it. A robot without a plan stays at its start;
the others run and see it.
"""

from __future__ import annotations

import numpy as np

from cbfrrt.control.mobile.controllers import MobileControl, control_period, make_controllers
from cbfrrt.control.mobile.replan import Replanner
from cbfrrt.control.reference import distance_to_polyline
from cbfrrt.experiments.artifacts import video as _video
from cbfrrt.experiments.errors import RunFailed
from cbfrrt.experiments.mobile.plan import replan, with_result
from cbfrrt.sim.mobile.loop import MobileFrames, hide_under_chassis, run_mobile
from cbfrrt.sim.mobile.scene import DiffDriveSpec, build_mobile_scene
from cbfrrt.sim.monitors import MOBILE_CLEARANCE_MEASURE, MobileMonitor

# make_controllers and hide_under_chassis are read from here too (tests/experiments/test_sweep.py,
# tests/sim/test_video.py); they live in cbfrrt.control.mobile.controllers and cbfrrt.sim.mobile.loop.


def build_scene(scn):
    """The scenario's MuJoCo scene (robots in their colours, circles, goals), with the
    geoms the top camera cannot see hidden in the rendering model."""
    specs = [DiffDriveSpec(r.name, r.radius, tuple(r.start), r.start_yaw if r.kind == "unicycle"
                           else initial_heading(r), rgba=_video.robot_rgba(i),
                           max_speed=max(2.1, 1.3 * r.speed) if r.kind == "unicycle" else None,
                           model=r.model)
             for i, r in enumerate(scn.robots)]
    goals = [(r.goal, r.goal_radius) for r in scn.robots]
    scene = build_mobile_scene(specs, scn.circles(), tuple(scn.bounds), goals,
                               physics_dt=scn.sim.physics_dt)
    hide_under_chassis(scene.render_model)
    return scene


def initial_heading(robot) -> float:
    """Point robots have no heading: the diff-drive robot starts facing its goal."""
    return float(np.arctan2(robot.goal[1] - robot.start[1], robot.goal[0] - robot.start[0]))


def make_control(scn, plans, scene, seed: int, perturbation=None,
                 batched: bool = True) -> tuple[MobileControl, int]:
    """The run's controller (trackers, filters, perhaps perturbed, and bounded waiting
    that replans with ``seed``) and the physics steps per control period."""
    n_phys, dt = control_period(scn.sim)
    ctrls = make_controllers(scn, plans, scene, dt)
    if perturbation is not None:
        ctrls = perturbation.controllers(ctrls)
    if not any(p.result.success for p in plans):
        raise RunFailed("no robot has a plan to execute")

    seed = int(seed)

    def plan_again(p, x0, t, others_xy, others_r, attempt):
        return replan(scn, p, x0, t, others_xy, others_r, seed, attempt)

    replanner = Replanner(scn, plans, dt, plan_again, with_result)
    return MobileControl(scn, plans, ctrls, dt, replanner, batched), n_phys


def frame_overlays(scn, plans, control: MobileControl):
    """What each video frame draws over the scene: the plans, the trails so far, the MPC
    predictions and every robot's outline and heading."""
    static = _video.static_overlays(plans)
    radii = [r.radius for r in scn.robots]

    def draw(k: int, pl, xy_so_far) -> list:
        mpc = control.mpc
        extra = _video.horizons(mpc.horizon[k - 1]) if mpc is not None else []
        return static + _video.trails(xy_so_far) + extra + _video.robot_marks(pl, radii)

    return draw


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
    control, n_phys = make_control(scn, plans, scene, scn.seed if opts.seed is None
                                   else opts.seed, perturbation, batched)
    video, observers = None, []
    if opts.video:
        video = _video.open_video(od.path("video.mp4"), scene.render_model,
                                  width=scn.sim.video_width, height=scn.sim.video_height,
                                  clock=True)
        observers = [MobileFrames(video, scene, monitor, control.n_steps + 1,
                                  frame_overlays(scn, plans, control))]
    try:
        res = run_mobile(scene, monitor, control, n_phys, observers)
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

"""``cbfrrt run``: plan (and execute) a scenario and write its results atomically."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from experiments.errors import EXIT_FAILED, EXIT_OK
from experiments.outputs import (
    atomic_output_dir,
    check_destination,
    recording_write_errors,
    versions,
)


@dataclass
class RunOptions:
    seed: int | None = None
    out: Path | None = None
    plan_only: bool = False
    video: bool = True
    recording: bool = True
    quiet: bool = False
    extra: dict = field(default_factory=dict)


def log(opts: RunOptions, msg: str) -> None:
    if not opts.quiet:
        print(msg, file=sys.stderr, flush=True)


def default_out(scenario_name: str, seed: int) -> Path:
    return Path("runs") / scenario_name / f"seed-{seed}"


def path_length(path_x: np.ndarray) -> float:
    if len(path_x) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(path_x[:, :2], axis=0), axis=1)))


def planner_stats(r) -> dict:
    """The planner's own figures for one :class:`planning.rrt.PlanResult` (summary keys)."""
    st = r.stats
    return {
        "plan_success": r.success,
        "stop_reason": st.stop_reason,
        "plan_time_s": st.plan_time_s,
        "iterations": st.iterations,
        "tree_nodes": len(r.tree),
        "tree_subnodes": r.tree.n_subnodes,
        "edges_truncated": st.edges_truncated,
        "qp_solves": st.qp_solves,
        "qp_skipped": st.qp_skipped,
        "qp_infeasible": st.qp_infeasible,
        "qp_not_converged": st.qp_not_converged,
        "qp_time_s": st.qp_time_s,
    }


def robot_plan_summary(p) -> dict:
    r = p.result
    if r.success:
        h = p.barrier.values_batch(r.path_x, r.path_t)
        min_h = float(h.min()) if h.size else None
        min_label = p.barrier.labels[int(np.argmin(h.min(axis=0)))] if h.size else None
    else:
        min_h = min_label = None
    return {
        "name": p.spec.name,
        "kind": p.spec.kind,
        "priority": p.priority,
        **planner_stats(r),
        "start_safe": p.start_safe,
        "path_nodes": len(r.path_t),
        "path_duration_s": float(r.path_t[-1] - r.path_t[0]) if r.success else None,
        "path_length": path_length(r.path_x) if r.success else None,
        "min_barrier": min_h,
        "min_barrier_label": min_label,
    }


def run_mobile(scn, opts: RunOptions) -> int:
    from experiments.mobile import plan_all, priority_order
    from experiments.plots import plot_mobile

    seed = scn.seed if opts.seed is None else opts.seed
    out = check_destination(opts.out or default_out(scn.name, seed), "run")
    t_wall = time.perf_counter()
    order = priority_order(scn, seed)
    if len(scn.robots) > 1:
        log(opts, "priority order: " + " > ".join(scn.robots[i].name for i in order))
    plans = plan_all(scn, seed, order)
    for p in plans:
        st = p.result.stats
        log(opts, f"{p.spec.name}: {'path found' if p.result.success else 'NO PATH'} in "
                  f"{st.plan_time_s * 1e3:.0f} ms, {len(p.result.tree)} vertices, "
                  f"{st.qp_solves} QP solves ({st.stop_reason})")
    all_planned = all(p.result.success for p in plans)
    any_planned = any(p.result.success for p in plans)
    robots = [robot_plan_summary(p) for p in plans]
    summary = {
        "scenario": scn.name,
        "seed": seed,
        "success": all_planned,
        "plan_success": all_planned,
        "priority_order": [scn.robots[i].name for i in order],
        "robots_without_plan": [p.spec.name for p in plans if not p.result.success],
        "plan_time_s": sum(r["plan_time_s"] for r in robots),
        "tree_nodes": sum(r["tree_nodes"] for r in robots),
        "qp_solves": sum(r["qp_solves"] for r in robots),
        "qp_infeasible": sum(r["qp_infeasible"] for r in robots),
        "path_length": (sum(r["path_length"] for r in robots) if all_planned else None),
        "min_barrier": (min(r["min_barrier"] for r in robots) if all_planned else None),
        "start_safe": all(r["start_safe"] for r in robots),
        "robots": robots,
    }
    executed = None
    with atomic_output_dir(out, "run") as od:
        if not opts.plan_only and any_planned:
            # Robots without a plan stay at their starts; the others run (and see them).
            from experiments.execute import execute_mobile

            executed = execute_mobile(scn, plans, od, opts, log)
            ex = executed["summary"]
            for entry, more in zip(robots, ex["robots_exec"], strict=True):
                entry.update(more)  # per robot: planning and execution figures together
            summary.update(ex)
            summary["success"] = bool(all_planned and ex["reached_goal"]
                                      and ex["collisions"] == 0 and ex["robot_collisions"] == 0)
        else:
            summary["executed"] = False
        _write_plan_files(od, scn, plans)
        plot_mobile(od.path("plot.png"), scn, plans,
                    executed["trajectory"] if executed else None,
                    title=f"{scn.name}, seed {seed}")
        if opts.recording:
            with recording_write_errors(od.path("recording.rrd")):
                _write_recording(od, scn, plans, seed, executed)
        summary["wall_time_total_s"] = time.perf_counter() - t_wall
        summary["versions"] = versions()
        summary["artifacts"] = dict(od.artifacts) | {"summary": "summary.json"}
        od.write_json("summary.json", summary)
    log(opts, f"wrote {out}/ ({', '.join(sorted(summary['artifacts'].values()))})")
    if not all_planned:
        log(opts, "run failed: no path within the budget for "
                  + ", ".join(p.spec.name for p in plans if not p.result.success))
        return EXIT_FAILED
    if summary.get("unstable"):
        log(opts, f"run failed: MuJoCo reported an unstable simulation ({summary['unstable']}); "
                  "the files hold the motion up to that step")
        return EXIT_FAILED
    if not summary["success"]:
        log(opts, "run failed: the executed motion did not reach every goal without collision"
                  + (f" ({summary['robot_collisions']} robot-robot contact steps)"
                     if summary.get("robot_collisions") else ""))
        return EXIT_FAILED
    return EXIT_OK


def _write_plan_files(od, scn, plans) -> None:
    circles = scn.circles()
    arrays = {}
    for i, p in enumerate(plans):
        r = p.result
        arrays[f"robot{i}"] = (np.column_stack([r.path_t, r.path_x]) if r.success
                               else np.zeros((0, 1 + len(p.x_init))))
    arrays["obstacle_xy"] = np.array([c.center for c in circles]).reshape(-1, 2)
    arrays["obstacle_radius"] = np.array([c.radius for c in circles])
    arrays["obstacle_velocity"] = np.array([c.velocity for c in circles]).reshape(-1, 2)
    arrays["robot_radius"] = np.array([p.spec.radius for p in plans])
    arrays["robot_names"] = np.array([p.spec.name for p in plans])
    od.write_npz("path.npz", **arrays)
    tree_arrays = {}
    for i, p in enumerate(plans):
        for k, v in p.result.tree.as_arrays().items():
            tree_arrays[f"robot{i}_{k}"] = v
    od.write_npz("tree.npz", **tree_arrays)


def _write_recording(od, scn, plans, seed, executed) -> None:
    from experiments.recording import Recorder

    rec = Recorder(od.path("recording.rrd"), f"{scn.name} seed {seed}",
                   recording_id=f"{scn.name}-seed-{seed}")
    try:
        circles = scn.circles()
        if circles:
            ends = [p.result.path_t[-1] for p in plans if p.result.success]
            rec.obstacles(np.array([c.center for c in circles]),
                          np.array([c.radius for c in circles]),
                          velocities=np.array([c.velocity for c in circles]),
                          path_times=np.arange(0.0, max(ends, default=0.0) + 0.05, 0.05))
        for p in plans:
            rec.start_goal(p.spec.name, p.x_init, np.array(p.spec.goal), p.spec.goal_radius)
            rec.tree(p.spec.name, p.result.tree)
            if p.result.success:
                r = p.result
                rec.plan(p.spec.name, r.path_t, r.path_x, len(r.tree),
                         p.barrier.labels, p.barrier.values_batch(r.path_x, r.path_t))
        if executed is not None:
            rec.execution([p.spec.name for p in plans], executed["trajectory"],
                          executed["barrier_labels"], executed["barrier_values"])
    finally:
        rec.close()

"""Mobile robots among circles: plans every robot in priority order
(:func:`cbfrrt.experiments.mobile.plan.plan_prioritised`), executes them together
(:func:`cbfrrt.experiments.mobile.execute.execute_mobile`), writes their figures and recording."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cbfrrt.control.reference import path_length
from cbfrrt.experiments.families.base import Family, RunOptions, log, planner_stats
from cbfrrt.experiments.mobile.execute import execute_mobile
from cbfrrt.experiments.mobile.plan import RobotPlan, plan_prioritised
from cbfrrt.experiments.mobile.schema import MobileScenario


@dataclass
class MobilePlans:
    scenario: MobileScenario
    seed: int
    order: list[int]  # the planning (priority) order
    robots: list[RobotPlan]  # in file order
    rounds: int = 1  # planning rounds (the adaptive order plans again after a failure)
    wall_s: float = 0.0  # [s] every round, every robot, with their barriers and checks


def robot_plan_summary(p: RobotPlan) -> dict:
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
        "path_length": path_length(r.path_x[:, :2]) if r.success else None,
        "min_barrier": min_h,
        "min_barrier_label": min_label,
    }


class MobileFamily(Family):
    type = "mobile"
    schema = MobileScenario
    perturbable = True

    def make_plan(self, scn, seed: int, opts: RunOptions) -> MobilePlans:
        def announce(order):
            names = [scn.robots[i].name for i in order]
            if len(names) > 8:  # a swarm: the head and the tail of the order, not 256 names
                names = [*names[:4], f"... ({len(names) - 6} more)", *names[-2:]]
            if len(scn.robots) > 1:
                log(opts, "priority order: " + " > ".join(names))

        t0 = time.perf_counter()
        plans, order, rounds = plan_prioritised(scn, seed, announce)
        wall = time.perf_counter() - t0
        for p in plans:
            st = p.result.stats
            log(opts, f"{p.spec.name}: {'path found' if p.result.success else 'NO PATH'} in "
                      f"{st.plan_time_s * 1e3:.0f} ms, {len(p.result.tree)} vertices, "
                      f"{st.qp_solves} QP solves ({st.stop_reason})")
        return MobilePlans(scn, seed, order, plans, rounds, wall)

    def summary(self, plan: MobilePlans) -> dict:
        scn, plans = plan.scenario, plan.robots
        all_planned = all(p.result.success for p in plans)
        robots = [robot_plan_summary(p) for p in plans]
        return {
            "scenario": scn.name,
            "seed": plan.seed,
            "success": all_planned,
            "plan_success": all_planned,
            "priority_order": [scn.robots[i].name for i in plan.order],
            "robots_without_plan": [p.spec.name for p in plans if not p.result.success],
            "plan_time_s": plan.wall_s,
            "plan_rounds": plan.rounds,
            "plan_time_last_round_s": sum(r["plan_time_s"] for r in robots),
            "tree_nodes": sum(r["tree_nodes"] for r in robots),
            "qp_solves": sum(r["qp_solves"] for r in robots),
            "qp_infeasible": sum(r["qp_infeasible"] for r in robots),
            "path_length": (sum(r["path_length"] for r in robots) if all_planned else None),
            "min_barrier": (min(r["min_barrier"] for r in robots) if all_planned else None),
            "start_safe": all(r["start_safe"] for r in robots),
            "robots": robots,
        }

    def executable(self, plan: MobilePlans) -> bool:
        # Robots without a plan stay at their starts; the others run (and see them).
        return any(p.result.success for p in plan.robots)

    def plan_figures(self, plan: MobilePlans) -> dict:
        plans = plan.robots
        robots = [robot_plan_summary(p) for p in plans]
        success = all(r["plan_success"] for r in robots)
        return {
            "success": success,
            "plan_time_s": plan.wall_s,
            "tree_nodes": sum(r["tree_nodes"] for r in robots),
            "iterations": sum(r["iterations"] for r in robots),
            "qp_solves": sum(r["qp_solves"] for r in robots),
            "qp_time_s": sum(r["qp_time_s"] for r in robots),
            "qp_infeasible": sum(r["qp_infeasible"] for r in robots),
            "qp_not_converged": sum(r["qp_not_converged"] for r in robots),
            "edges_truncated": sum(r["edges_truncated"] for r in robots),
            "substeps": sum(int(p.result.stats.substeps) for p in plans),
            "kernel_time_s": sum(p.result.stats.kernel_time_s for p in plans),
            "path_length": sum(r["path_length"] for r in robots) if success else None,
            "min_barrier": min(r["min_barrier"] for r in robots) if success else None,
            "start_safe": all(r["start_safe"] for r in robots),
            "stop_reasons": [r["stop_reason"] for r in robots],
        }

    def execute(self, plan: MobilePlans, od, opts: RunOptions, perturbation=None) -> dict:
        return execute_mobile(plan.scenario, plan.robots, od, opts, log, perturbation)

    def add_execution(self, summary: dict, plan: MobilePlans, executed: dict) -> None:
        ex = executed["summary"]
        for entry, more in zip(summary["robots"], ex["robots_exec"], strict=True):
            entry.update(more)  # per robot: planning and execution figures together
        summary.update(ex)
        summary["success"] = bool(summary["plan_success"] and ex["reached_goal"]
                                  and ex["collisions"] == 0 and ex["robot_collisions"] == 0)

    def write_plan_files(self, od, plan: MobilePlans) -> None:
        circles, plans = plan.scenario.circles(), plan.robots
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
        od.write_npz("tree.npz", **{f"robot{i}_{k}": v for i, p in enumerate(plans)
                                    for k, v in p.result.tree.as_arrays().items()})

    def plot(self, path, plan: MobilePlans, executed: dict | None, title: str) -> None:
        from cbfrrt.experiments.mobile.plots import plot_mobile  # matplotlib: only when drawing

        plot_mobile(path, plan.scenario, plan.robots,
                    executed["trajectory"] if executed else None, title=title)

    def record(self, path, plan: MobilePlans, executed: dict | None) -> None:
        from cbfrrt.experiments.mobile.recording import record_mobile

        record_mobile(path, plan.scenario, plan.robots, plan.seed, executed)

    def failure(self, plan: MobilePlans, summary: dict) -> str | None:
        if not summary["plan_success"]:
            return "no path within the budget for " + ", ".join(summary["robots_without_plan"])
        if summary.get("unstable"):
            return (f"MuJoCo reported an unstable simulation ({summary['unstable']}); "
                    "the files hold the motion up to that step")
        if not summary["success"]:
            return ("the executed motion did not reach every goal without collision"
                    + (f" ({summary['robot_collisions']} robot-robot contact steps)"
                       if summary.get("robot_collisions") else ""))
        return None

"""``cbfrrt bench``: plan scenarios over many seeds with several QP configurations.

For every scenario and every QP configuration the planner runs (plan only, no
execution) on seeds ``first_seed .. first_seed + seeds - 1``.  Configurations:

* ``proxsuite``: the scenario's planner with ``qp_backend = "proxsuite"``,
  ``closed_form = false`` (the baseline of the time ratios);
* ``closed-form``: ``qp_backend = "proxsuite"``, ``closed_form = true`` (exact
  closed-form answers where they apply, ProxQP for the rest);
* ``daqp``: ``qp_backend = "daqp"``, ``closed_form = false``.

A configuration's keys override ``--set`` for the same key.  Seeds are interleaved
(seed 0 with every configuration, then seed 1, ...) so that a change in machine load
during the run affects all configurations alike; the time ratios compare medians
measured in the same run on the same machine.

Statistics per scenario and configuration: success rate with a 95% Wilson interval;
median and 90th percentile (linear interpolation) of the plan time over *all* seeds
(a failed plan costs its whole budget); median tree size and QP solves; QP time share
``sum(qp_time_s) / sum(plan_time_s)``; median plan time / the baseline's median.

Scenario families: mobile (:func:`mobile_record`) and arm (:func:`arm_record`, the
joint-space CBF-RRT of :func:`experiments.arm.plan_arm`); another family needs a record
function of its own and an entry in :data:`RECORDERS`.

Baselines (``--baselines rrt,rrtconnect,kinodynamic``, :mod:`experiments.baselines`): OMPL
planners on the same scenes and seeds, interleaved with the configurations (seed 0 of
every planner, then seed 1, ...), with the same statistics and the ratio ``ours /
baseline`` of the median plan times and tree sizes, where ``ours`` is CBF-RRT in the
reference configuration.  A baseline that does not apply to a scenario (moving obstacles,
several robots, the wrong robot kind) is reported as skipped with the reason.

QP instances (on unless ``--no-qp-instances``): every call of ``SafetyFilter.solve``
during one CBF-RRT plan per scenario (first seed, reference configuration) is recorded
(``u_ref, A, b`` and the input box; the planner only calls it when ``u_ref`` violates a
row or the box), and each instance is solved again by ProxSuite, DAQP (both on the full
row set scaled to unit normals) and by the filter's exact closed forms where they apply
(one active row, one input, or the two-input active sets): agreement with DAQP and time
per solve.

Per CBF-RRT configuration the table gives the median over seeds of plan time / sub-steps
(all sub-steps of all edges, microseconds) and, in brackets, of the time inside the
compiled edge calls / sub-steps (without the Python loop around them and the QPs they
hand back).  "Compiled kernels": the edge kernels' compile
or cache-load time in the bench process (taken before the first plan), and the first
``cbfrrt run single-robot --plan-only`` in a fresh process with an empty numba cache, then
with the cache it wrote (:func:`first_run_costs`).

Plots (``--plots``, the default, with ``--out``): box plots of plan time and tree size per
scenario and planner (``plan_time.png``, ``tree_size.png``).
"""

from __future__ import annotations

import contextlib
import datetime
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from experiments.errors import EXIT_OK, InputError
from experiments.outputs import atomic_output_dir, check_destination, versions
from experiments.stats import wilson_interval

CONFIGS: dict[str, dict] = {
    "proxsuite": {"planner.qp_backend": "proxsuite", "planner.closed_form": False},
    "closed-form": {"planner.qp_backend": "proxsuite", "planner.closed_form": True},
    "daqp": {"planner.qp_backend": "daqp", "planner.closed_form": False},
}
BASELINE = "proxsuite"


# --------------------------------------------------------------------------- per-seed records


def mobile_record(scn, seed: int) -> dict:
    """Plan every robot of a mobile scenario once; one flat record (sums over robots)."""
    from experiments import mobile
    from experiments.run import robot_plan_summary

    order = mobile.priority_order(scn, seed) if hasattr(mobile, "priority_order") else None
    plans = mobile.plan_all(scn, seed, order)
    robots = [robot_plan_summary(p) for p in plans]
    success = all(r["plan_success"] for r in robots)
    return {
        "seed": seed,
        "success": success,
        "plan_time_s": sum(r["plan_time_s"] for r in robots),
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


def arm_record(scn, seed: int) -> dict:
    """Plan an arm scenario once (:func:`experiments.arm.plan_arm`); path length in joint space."""
    from experiments.arm import plan_arm

    plan = plan_arm(scn, seed)
    r, st = plan.result, plan.result.stats
    X = r.path_x
    length = float(np.linalg.norm(np.diff(X, axis=0), axis=1).sum()) if r.success else None
    return {
        "seed": seed,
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
        "path_length": length,
        "min_barrier": float(plan.values.min()) if r.success and plan.values.size else None,
        "min_clearance": plan.min_clearance if r.success else None,
        "start_safe": True,
        "stop_reasons": [st.stop_reason],
    }


def _quiet_opts():
    from experiments.run import RunOptions

    return RunOptions(video=False, recording=False, quiet=True)


def execute_record(scn, seed: int) -> dict:
    """Plan and execute one seed in MuJoCo (no video, no recording); executed figures.

    Clearances and contacts are MuJoCo's (``mj_geomDistance``), never a barrier value.
    """
    import tempfile

    from experiments.outputs import OutputDir

    with tempfile.TemporaryDirectory() as tmp:
        od = OutputDir(Path(tmp))
        if getattr(scn, "type", "mobile") == "arm":
            from experiments.arm import plan_arm
            from experiments.arm_run import execute
            from sim.arm_model import load_arm

            plan = plan_arm(scn, seed)
            if not plan.result.success:
                return {"executed": False}
            ex = execute(plan, load_arm(scn.robot), od, _quiet_opts())["summary"]
            mpc = None
            robot_clear = None
            robot_coll = 0
        else:
            from experiments import mobile
            from experiments.execute import execute_mobile

            plans = mobile.plan_all(scn, seed, mobile.priority_order(scn, seed))
            if not any(p.result.success for p in plans):
                return {"executed": False}
            ex = execute_mobile(scn, plans, od, _quiet_opts(), lambda *a: None)["summary"]
            mpc = (ex.get("mpc") or {}).get("solve_time_ms") or None
            robot_clear = ex.get("min_robot_clearance_m")
            robot_coll = ex.get("robot_collisions", 0)
    return {
        "executed": True,
        "reached_goal": bool(ex.get("reached_goal")),
        "collisions": int(ex.get("collisions") or 0) + int(robot_coll or 0),
        "min_clearance_m": ex.get("min_clearance_m"),
        "min_robot_clearance_m": robot_clear,
        "realtime_factor": ex.get("realtime_factor"),
        "mpc_solve_ms": mpc,
    }


def summarize_execution(records: list[dict]) -> dict | None:
    ex = [r for r in records if r.get("executed")]
    if not ex:
        return None
    clear = [r["min_clearance_m"] for r in ex if r["min_clearance_m"] is not None]
    rclear = [r["min_robot_clearance_m"] for r in ex if r["min_robot_clearance_m"] is not None]
    mpc = [r["mpc_solve_ms"] for r in ex if r["mpc_solve_ms"]]
    return {
        "n": len(ex),
        "reached_goal": sum(r["reached_goal"] for r in ex),
        "runs_with_collision": sum(r["collisions"] > 0 for r in ex),
        "min_clearance_m": min(clear) if clear else None,
        "min_robot_clearance_m": min(rclear) if rclear else None,
        "realtime_factor_median": float(np.median([r["realtime_factor"] for r in ex])),
        "mpc_solve_ms_median": float(np.median([m["median"] for m in mpc])) if mpc else None,
        "mpc_solve_ms_p99_max": float(max(m["p99"] for m in mpc)) if mpc else None,
    }


def format_execution(results: dict) -> str:
    head = ["scenario", "executed", "reached goal", "runs with a collision",
            "min clearance [m]", "min robot-robot [m]", "median RTF", "MPC median [ms]",
            "MPC p99 (worst run) [ms]"]
    rows = []
    for name, s in results.get("execution", {}).items():
        rows.append([name, s["n"], f"{s['reached_goal']}/{s['n']}", s["runs_with_collision"],
                     _fmt(s["min_clearance_m"], ".3f"), _fmt(s["min_robot_clearance_m"], ".3f"),
                     _fmt(s["realtime_factor_median"], ".0f"), _fmt(s["mpc_solve_ms_median"], ".3f"),
                     _fmt(s["mpc_solve_ms_p99_max"], ".3f")])
    return _md_table(head, rows)


RECORDERS: dict[str, Callable[[object, int], dict]] = {"mobile": mobile_record,
                                                        "arm": arm_record}


def cbf_plan(scn, seed: int):
    """One CBF-RRT plan of ``scn`` (any family), for the QP recording."""
    if getattr(scn, "type", "mobile") == "arm":
        from experiments.arm import plan_arm

        return plan_arm(scn, seed)
    from experiments import mobile

    return mobile.plan_all(scn, seed, mobile.priority_order(scn, seed))


def seed_records(scn, seeds: Iterable[int], progress=None) -> list[dict]:
    """One record per seed (see :func:`mobile_record`), ticking ``progress`` per plan."""
    kind = getattr(scn, "type", "mobile")
    if kind not in RECORDERS:
        raise InputError(f"{scn.name}: bench supports {', '.join(sorted(RECORDERS))} "
                         f"scenarios only, not {kind!r}")
    record = RECORDERS[kind]
    out = []
    for seed in seeds:
        out.append(record(scn, int(seed)))
        if progress is not None:
            progress.update(1)
    return out


# --------------------------------------------------------------------------- statistics


def summarize(records: list[dict]) -> dict:
    n = len(records)
    k = sum(bool(r["success"]) for r in records)
    lo, hi = wilson_interval(k, n)
    times = np.array([r["plan_time_s"] for r in records], float)
    ok_times = [r["plan_time_s"] for r in records if r["success"]]
    total_plan = float(times.sum())
    lengths = [r["path_length"] for r in records
               if r["success"] and r.get("path_length") is not None]
    return {
        "n": n,
        "successes": k,
        "success_rate": k / n if n else None,
        "success_ci95": [lo, hi],
        "plan_time_median_s": float(np.median(times)) if n else None,
        "plan_time_p90_s": float(np.percentile(times, 90)) if n else None,
        "plan_time_median_success_s": statistics.median(ok_times) if ok_times else None,
        "tree_nodes_median": float(np.median([r["tree_nodes"] for r in records])) if n else None,
        "qp_solves_median": float(np.median([r["qp_solves"] for r in records])) if n else None,
        "qp_time_share": (sum(r["qp_time_s"] for r in records) / total_plan
                          if total_plan > 0 else None),
        "qp_infeasible_total": sum(r["qp_infeasible"] for r in records),
        "qp_not_converged_total": sum(r.get("qp_not_converged", 0) for r in records),
        "path_length_median": (statistics.median(lengths) if lengths else None),
        "us_per_substep_median": (
            float(np.median([1e6 * r["plan_time_s"] / r["substeps"] for r in records
                             if r.get("substeps")]))
            if any(r.get("substeps") for r in records) else None),
        "kernel_us_per_substep_median": (
            float(np.median([1e6 * r["kernel_time_s"] / r["substeps"] for r in records
                             if r.get("substeps") and r.get("kernel_time_s")]))
            if any(r.get("substeps") and r.get("kernel_time_s") for r in records) else None),
    }


def machine_info() -> dict:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    return {"cpu_model": model, "cpu_count": os.cpu_count(), "cpu_usable": usable,
            "platform": platform.platform()}


# --------------------------------------------------------------------------- kernels

FIRST_RUN = ["run", "single-robot", "--plan-only", "--no-video", "--no-recording", "-q"]


def kernel_load_s() -> float:
    """Seconds to compile, or load from numba's cache, the planner's edge kernels in this
    process (:func:`planning.compiled_steer.warm_up`), before any timed plan."""
    from planning import compiled_steer

    t0 = time.perf_counter()
    compiled_steer.warm_up()
    return time.perf_counter() - t0


def substep_microbench(edges: int = 300, repeats: int = 5) -> dict:
    """Microseconds per sub-step of the single-integrator edge kernel alone on
    ``single-robot`` (8 circles and 4 bounds: 12 rows): ``edges`` edges of the scenario's
    ``n_sub`` from random safe states along random headings, each call timed; per edge the
    fastest of ``repeats`` passes (the VM is shared), then the median over edges."""
    from experiments import mobile, scenario
    from planning.compiled_steer import compile_steer
    from planning.safety_filter import SafetyFilter

    scn = scenario.load("single-robot")
    robot = scn.robots[0]
    bar = mobile.barrier_for(scn, robot, mobile.circle_discs(scn, robot))
    lo, hi = mobile.input_bounds(robot)
    qp = SafetyFilter(lo, hi, closed_form=True)
    opt = mobile.planner_options(scn, robot)
    ker = compile_steer(mobile.model_for(scn, robot), bar, qp, opt.n_sub)
    rng = np.random.default_rng(0)
    goal = np.array(robot.goal, float)
    (x_lo, x_hi, y_lo, y_hi) = scn.bounds
    starts = []
    while len(starts) < edges:
        x = rng.uniform([x_lo, y_lo], [x_hi, y_hi])
        if bar.values(x, 0.0).min() >= 0:
            th = rng.uniform(-np.pi, np.pi)
            starts.append((x, np.array([np.cos(th), np.sin(th)])))
    best = np.full(edges, np.inf)
    steps = np.zeros(edges)
    for _ in range(repeats):
        for i, (x, steer) in enumerate(starts):
            t0 = time.perf_counter()
            X, _, _ = ker.steer(x, 0.0, steer, goal, opt.goal_radius ** 2, opt.n_sub, opt.dt)
            best[i] = min(best[i], time.perf_counter() - t0)
            steps[i] = len(X) - 1
    ok = steps > 0
    return {"rows": bar.n_rows, "edges": int(ok.sum()), "n_sub": opt.n_sub,
            "us_per_substep_median": float(np.median(1e6 * best[ok] / steps[ok]))}


def first_run_costs() -> dict:
    """What a fresh install pays once: ``cbfrrt run single-robot --plan-only`` (no video,
    no recording) in a new process with an empty numba cache (``NUMBA_CACHE_DIR``; every
    kernel it uses compiles and is cached), then again with that cache (loaded); wall time
    of each process, and inside each the edge kernels' warm-up alone."""
    import subprocess
    import tempfile

    code = ("import sys, time; t0 = time.perf_counter(); "
            "from planning import compiled_steer; t1 = time.perf_counter(); "
            "compiled_steer.warm_up(); t2 = time.perf_counter(); "
            "from experiments.cli import main; rc = main(sys.argv[1:]); "
            "print(f'{t2 - t1} {time.perf_counter() - t0}'); raise SystemExit(rc)")
    out: dict = {"command": "cbfrrt " + " ".join(FIRST_RUN)}
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"))
        for key in ("fresh", "cached"):
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-c", code, *FIRST_RUN, "--out",
                                str(Path(tmp) / key)], env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if p.returncode != 0 or not p.stdout.split():
                out[key] = {"error": (p.stderr.strip().splitlines() or ["no output"])[-1]}
                continue
            kernels, inner = (float(v) for v in p.stdout.split()[-2:])
            out[key] = {"process_wall_s": wall, "run_s": inner, "edge_kernels_s": kernels}
    return out


def format_kernels(results: dict) -> str:
    k = results["kernels"]
    lines = [f"- edge kernels in this process before the first plan (compile, or load from "
             f"numba's cache): {k['load_s']:.2f} s"]
    if k.get("substep"):
        m = k["substep"]
        lines.append(f"- single-integrator sub-step, `single-robot` ({m['rows']} rows), kernel "
                     f"call with its Python wrapper, {m['edges']} edges of up to {m['n_sub']} "
                     f"sub-steps, fastest of 5 passes per edge: median "
                     f"{m['us_per_substep_median']:.2f} us per sub-step")
    for key, what in (("fresh", "fresh install, empty numba cache"),
                      ("cached", "second run, cache written by the first")):
        r = k["first_run"].get(key, {})
        if "error" in r:
            lines.append(f"- `{k['first_run']['command']}`, {what}: failed ({r['error']})")
        elif r:
            lines.append(f"- `{k['first_run']['command']}`, {what}: {r['process_wall_s']:.1f} s "
                         f"process wall time, of which edge kernels {r['edge_kernels_s']:.2f} s")
    return "\n".join(lines)


# --------------------------------------------------------------------------- QP instances

MAX_QP_INSTANCES = 3000  # per scenario; more are subsampled evenly (stated in the report)


@contextlib.contextmanager
def recording_qp():
    """Record ``(u_ref, A, b, u_min, u_max)`` of every QP the planner needs inside: the
    planner runs its numpy reference (``compiled=False``, which asks
    ``SafetyFilter.solve`` at every sub-step; the compiled edges answer most QPs
    themselves) and the calls whose ``u_ref`` satisfies every row and the box (returned
    unchanged, no QP) are left out."""
    from planning import rrt
    from planning import safety_filter as sf

    original, compile_steer = sf.SafetyFilter.solve, rrt.compile_steer
    recorded: list[tuple] = []

    def solve(self, u_ref, A, b):
        inst = (np.array(u_ref, float).reshape(-1), np.array(A, float).reshape(len(b), self.n),
                np.array(b, float).reshape(-1), self.u_min.copy(), self.u_max.copy())
        res = original(self, u_ref, A, b)
        if not (res.status is sf.QPStatus.SKIPPED and np.array_equal(res.u, inst[0])):
            recorded.append(inst)
        return res

    sf.SafetyFilter.solve = solve
    rrt.compile_steer = lambda *args, **kwargs: None
    try:
        yield recorded
    finally:
        sf.SafetyFilter.solve, rrt.compile_steer = original, compile_steer


def record_qp_instances(scn, seed: int) -> list[tuple]:
    """Every filter call of one CBF-RRT plan of ``scn`` with ``seed``."""
    with recording_qp() as rec:
        cbf_plan(scn, seed)
    return rec


def _timed(f, *a):
    t0 = time.perf_counter()
    out = f(*a)
    return out, time.perf_counter() - t0


def compare_qp_instances(instances: list[tuple], max_instances: int = MAX_QP_INSTANCES) -> dict:
    """Solve each recorded instance with ProxSuite, DAQP and the closed form; compare to DAQP.

    ProxSuite and DAQP get the full row set, rows scaled to unit normals and rows with a
    zero normal dropped (the feasible set is unchanged; the filter does the same), with
    the filter's settings (``eps = 1e-9``, ProxQP ``max_iter = 50``).  The closed form is
    :class:`~planning.safety_filter.SafetyFilter` with ``closed_form=True`` and no warm
    hint; it *applies* when it answers without a solver call (the one-active-row
    projection, the exact interval for one input, the active-set enumeration for two).
    Disagreement: ``max |u - u_daqp|`` (infinity norm) over the instances both solvers
    report solved.
    """
    from planning.safety_filter import BACKENDS, QPStatus, SafetyFilter

    total = len(instances)
    if total > max_instances:
        idx = np.linspace(0, total - 1, max_instances).round().astype(int)
        instances = [instances[i] for i in idx]
    solvers: dict[tuple, dict] = {}
    filters: dict[tuple, SafetyFilter] = {}
    times = {"proxsuite": [], "daqp": [], "closed-form": []}
    diffs = {"proxsuite": [], "closed-form": []}
    status_counts = {"proxsuite": {}, "daqp": {}}
    trivial = degenerate = 0
    rows = []
    for u_ref, A, b, lb, ub in instances:
        n = len(u_ref)
        norm = np.sqrt(np.einsum("mi,mi->m", A, A)) if len(b) else np.zeros(0)
        keep = norm > 1e-12
        if np.any(~keep & (b > 0)):
            degenerate += 1  # a zero row with b > 0: infeasible without a solve
            continue
        An = A[keep] / norm[keep, None]
        bn = b[keep] / norm[keep]
        if np.all(An @ u_ref >= bn) and np.all((u_ref >= lb) & (u_ref <= ub)):
            trivial += 1
            continue
        key = (n, tuple(lb), tuple(ub))
        if key not in solvers:
            solvers[key] = {name: BACKENDS[name](n, 1e-9, 50) for name in ("proxsuite", "daqp")}
            filters[key] = SafetyFilter(lb, ub, backend="daqp", closed_form=True)
        rows.append(len(bn))
        (u_d, st_d), t_d = _timed(solvers[key]["daqp"].solve, u_ref, An, bn, lb, ub)
        (u_p, st_p), t_p = _timed(solvers[key]["proxsuite"].solve, u_ref, An, bn, lb, ub)
        times["daqp"].append(t_d)
        times["proxsuite"].append(t_p)
        for name, st in (("daqp", st_d), ("proxsuite", st_p)):
            status_counts[name][st.value] = status_counts[name].get(st.value, 0) + 1
        if st_d is QPStatus.SOLVED and st_p is QPStatus.SOLVED:
            diffs["proxsuite"].append(float(np.max(np.abs(u_p - u_d))))
        f = filters[key]
        f._last_u = None  # no warm hint: each instance on its own
        before = (f.stats.closed_form, f.stats.solves)
        res, t_c = _timed(f.solve, u_ref, A, b)
        if f.stats.closed_form > before[0] and f.stats.solves == before[1]:
            times["closed-form"].append(t_c)
            if st_d is QPStatus.SOLVED and res.status is QPStatus.SOLVED:
                diffs["closed-form"].append(float(np.max(np.abs(res.u - u_d))))

    def med(x):
        return float(np.median(x)) if x else None

    solved = len(rows)
    return {
        "recorded": total,
        "compared": len(instances),
        "subsampled": total > max_instances,
        "trivial": trivial,
        "degenerate": degenerate,
        "solved_instances": solved,
        "rows_median": med(rows),
        "rows_max": int(max(rows)) if rows else None,
        "n_inputs": int(len(instances[0][0])) if instances else None,
        "status": status_counts,
        "backends": {
            name: {
                "instances": len(times[name]),
                "median_time_s": med(times[name]),
                "p90_time_s": float(np.percentile(times[name], 90)) if times[name] else None,
                "max_abs_diff_vs_daqp": (0.0 if name == "daqp" and times[name]
                                         else (max(diffs[name]) if diffs.get(name) else None)),
                "compared_with_daqp": (len(times[name]) if name == "daqp"
                                       else len(diffs[name])),
            }
            for name in ("proxsuite", "daqp", "closed-form")
        },
    }


# --------------------------------------------------------------------------- report


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _md_table(head: list[str], rows: list[list]) -> str:
    widths = [max(len(str(r[i])) for r in [head] + rows) for i in range(len(head))]

    def line(cells):
        return "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(head), sep] + [line(r) for r in rows])


def _entries(results: dict, name: str):
    """(label, kind, summary) of every planner run on scenario ``name``."""
    for cfg, entry in results["scenarios"][name].items():
        yield f"cbf-rrt {cfg}", "config", entry["summary"]
    for entry in results.get("baselines", {}).get(name, {}).values():
        if "summary" in entry:
            yield entry["label"], "baseline", entry["summary"]


def format_table(results: dict) -> str:
    base = results["baseline"]
    head = ["scenario", "planner", "success", "95% CI", "median plan [s]", "p90 plan [s]",
            "median nodes", "median path length", "median QP solves", "QP time share",
            "median us / sub-step (in kernel)", f"median time / {base}"]
    rows = []
    for name, by_cfg in results["scenarios"].items():
        base_med = by_cfg[base]["summary"]["plan_time_median_s"]
        for label, kind, s in _entries(results, name):
            ratio = (s["plan_time_median_s"] / base_med
                     if base_med and s["plan_time_median_s"] is not None else None)
            lo, hi = s["success_ci95"]
            rows.append([
                name, label, f"{s['successes']}/{s['n']} ({100 * s['success_rate']:.0f}%)",
                f"[{100 * lo:.0f}%, {100 * hi:.0f}%]",
                _fmt(s["plan_time_median_s"], ".3f"), _fmt(s["plan_time_p90_s"], ".3f"),
                _fmt(s["tree_nodes_median"], ".0f"), _fmt(s.get("path_length_median"), ".2f"),
                _fmt(s["qp_solves_median"], ".0f") if kind == "config" else "-",
                _fmt(s["qp_time_share"], ".1%") if kind == "config" else "-",
                (f"{_fmt(s.get('us_per_substep_median'), '.2f')} "
                 f"({_fmt(s.get('kernel_us_per_substep_median'), '.2f')})"
                 if kind == "config" else "-"),
                _fmt(ratio, ".2f"),
            ])
    return _md_table(head, rows)


def ratio_rows(results: dict) -> list[dict]:
    """Per scenario and baseline: ours (reference configuration) / baseline medians."""
    out = []
    base = results["baseline"]
    for name, by_planner in results.get("baselines", {}).items():
        by_cfg = results["scenarios"][name]
        ours = by_cfg[base]["summary"]
        for entry in by_planner.values():
            if "summary" not in entry:
                if entry.get("fits_kind", True):
                    out.append({"scenario": name, "baseline": entry["label"],
                                "skipped": entry["skipped"]})
                continue
            s = entry["summary"]
            t_b, n_b = s["plan_time_median_s"], s["tree_nodes_median"]
            out.append({
                "scenario": name, "baseline": entry["label"],
                "plan_time_ratio": (ours["plan_time_median_s"] / t_b) if t_b else None,
                "plan_time_ratio_by_config": {
                    c: (e["summary"]["plan_time_median_s"] / t_b) if t_b else None
                    for c, e in by_cfg.items()},
                "tree_nodes_ratio": (ours["tree_nodes_median"] / n_b) if n_b else None,
                "path_length_ratio": (
                    ours["path_length_median"] / s["path_length_median"]
                    if ours.get("path_length_median") and s.get("path_length_median") else None),
                "success_ours": ours["success_rate"], "success_baseline": s["success_rate"],
            })
    return out


def format_ratios(results: dict) -> str:
    base = results["baseline"]
    cfgs = results["configs"]
    head = (["scenario", "baseline"] + [f"plan time: cbf-rrt {c} / baseline" for c in cfgs]
            + [f"tree size: cbf-rrt {base} / baseline", "path length: ours / baseline",
               "success ours / baseline"])
    rows = []
    for r in results.get("ratios", []):
        if "skipped" in r:
            rows.append([r["scenario"], r["baseline"], f"skipped: {r['skipped']}"]
                        + [""] * (len(head) - 3))
            continue
        rows.append([r["scenario"], r["baseline"]]
                    + [_fmt(r["plan_time_ratio_by_config"][c], ".2f") for c in cfgs]
                    + [_fmt(r["tree_nodes_ratio"], ".2f"), _fmt(r["path_length_ratio"], ".2f"),
                       f"{100 * r['success_ours']:.0f}% / {100 * r['success_baseline']:.0f}%"])
    return _md_table(head, rows)


def format_qp(results: dict) -> str:
    head = ["scenario", "backend", "instances", "median time / solve [us]", "p90 [us]",
            "max abs(u - u_daqp)"]
    rows = []
    for name, q in results.get("qp_instances", {}).items():
        for backend, b in q["backends"].items():
            rows.append([name, backend, b["instances"],
                         _fmt(None if b["median_time_s"] is None else 1e6 * b["median_time_s"],
                              ".1f"),
                         _fmt(None if b["p90_time_s"] is None else 1e6 * b["p90_time_s"], ".1f"),
                         _fmt(b["max_abs_diff_vs_daqp"], ".1e")])
    notes = []
    for name, q in results.get("qp_instances", {}).items():
        notes.append(
            f"- {name}: {q['recorded']} filter calls recorded (seed {q['seed']}, "
            f"{q['config']}), {q['compared']} compared"
            + (" (evenly subsampled)" if q["subsampled"] else "")
            + f", {q['solved_instances']} need a solve (n_u = {q['n_inputs']}, median "
            f"{_fmt(q['rows_median'], '.0f')} rows, max {q['rows_max']}); statuses: "
            + "; ".join(f"{k} " + ", ".join(f"{s} {c}" for s, c in v.items())
                        for k, v in q["status"].items()))
    return "\n".join([_md_table(head, rows), ""] + notes)


def format_report(results: dict) -> str:
    from experiments.baselines import GUARANTEES, LABELS

    m, v = results["machine"], results["versions"]
    seeds = results["seeds"]
    pkgs = ", ".join(f"{k} {val}" for k, val in v.items())
    over = results["overrides"]
    lines = [
        f"# cbfrrt bench: {', '.join(results['scenarios'])}",
        "",
        f"- date: {results['date']}",
        f"- seeds {seeds['first']}..{seeds['first'] + seeds['count'] - 1} "
        f"({seeds['count']} per scenario and planner), plan only",
        f"- CPU: {m['cpu_model']}, {m['cpu_count']} cores ({m['cpu_usable']} usable); "
        f"{m['platform']}",
        f"- versions: {pkgs}",
        f"- overrides: {over if over else 'none'}",
        "- configurations: " + "; ".join(
            f"{c} = " + ", ".join(f"{k}={val}" for k, val in CONFIGS[c].items())
            for c in results["configs"]),
        "- plan times over all seeds (a failure costs its budget); p90 by linear "
        "interpolation; QP time share = sum(qp_time) / sum(plan_time); path length of "
        "the successful plans, unsimplified (plane for mobile robots, joint space for arms)",
    ]
    if results.get("baselines"):
        lines.append("- baselines (OMPL, same time budget, seeds via ompl.util.RNG.setSeed): "
                     + "; ".join(f"{LABELS[p]}: {GUARANTEES[p]}" for p in results["planners"]))
        lines.append(f"- cbf-rrt: {GUARANTEES['cbf-rrt']}")
    lines += ["", format_table(results), ""]
    if results.get("ratios"):
        lines += ["## Ratios (ours / baseline, medians; > 1: CBF-RRT takes longer)", "",
                  format_ratios(results), ""]
    if results.get("kernels"):
        lines += ["## Compiled kernels", "", format_kernels(results), ""]
    if results.get("execution"):
        lines += ["## Executed in MuJoCo (plans of the first configuration; clearance and "
                  "contacts from mj_geomDistance)", "", format_execution(results), ""]
    if results.get("qp_instances"):
        lines += ["## QP backends on the recorded instances", "", format_qp(results), ""]
    if results.get("plots"):
        lines += ["## Plots", ""] + [f"![{p}]({p})" for p in results["plots"]] + [""]
    return "\n".join(lines)


def write_plots(results: dict, out_dir: Path) -> list[str]:
    """Box plots of plan time and tree size, one panel per scenario, one box per planner."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["scenarios"])
    files = []
    for key, fname, ylabel, log in (("plan_time_s", "plan_time.png", "plan time [s]", True),
                                    ("tree_nodes", "tree_size.png", "tree size [nodes]", True)):
        fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names) + 0.6, 3.6),
                                 dpi=90, squeeze=False)
        for ax, name in zip(axes[0], names, strict=True):
            labels, data = [], []
            for cfg, entry in results["scenarios"][name].items():
                labels.append(f"cbf-rrt\n{cfg}")
                data.append([r[key] for r in entry["records"]])
            for entry in results.get("baselines", {}).get(name, {}).values():
                if "records" in entry:
                    labels.append(entry["label"].replace("ompl-", "ompl\n"))
                    data.append([r[key] for r in entry["records"]])
            data = [[max(float(x), 1e-6) for x in d] for d in data]
            ax.boxplot(data, showfliers=True)
            ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=7)
            if log:
                ax.set_yscale("log")
            ax.set_title(name, fontsize=9)
            ax.set_ylabel(ylabel, fontsize=8)
            ax.tick_params(axis="y", labelsize=7)
            ax.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        fig.savefig(out_dir / fname)
        plt.close(fig)
        files.append(fname)
    return files


# --------------------------------------------------------------------------- command


def parse_configs(text: str) -> list[str]:
    names = []
    for part in (text or "").split(","):
        part = part.strip()
        if not part:
            continue
        if part not in CONFIGS:
            raise InputError(f"--backends: unknown configuration {part!r}; "
                             f"choose from {', '.join(CONFIGS)}")
        if part not in names:
            names.append(part)
    if not names:
        raise InputError("--backends: no configuration given")
    return names


def run_bench(args) -> int:
    from tqdm import tqdm

    from experiments import baselines as bl
    from experiments import scenario

    configs = parse_configs(args.backends)
    planners = bl.parse_planners(getattr(args, "baselines", None))
    if planners and not bl.ompl_available():
        raise InputError("--baselines needs the ompl package: pip install .[baselines]")
    qp_check = getattr(args, "qp_instances", True)
    plots = getattr(args, "plots", True)
    overrides = scenario.parse_overrides(args.set)
    names = list(dict.fromkeys(args.scenarios))
    if not names:
        raise InputError("no scenario given")
    # Validate everything before the first plan.
    scns = {}
    for name in names:
        for cfg in configs:
            scn = scenario.load(name, {**overrides, **CONFIGS[cfg]})
            kind = getattr(scn, "type", "mobile")
            if kind not in RECORDERS:
                raise InputError(f"{name}: bench supports {', '.join(sorted(RECORDERS))} "
                                 f"scenarios only, not {kind!r}")
            scns[name, cfg] = scn
    if args.out:
        check_destination(args.out, "bench")
    baseline = BASELINE if BASELINE in configs else configs[0]
    skipped = {n: {p: bl.not_applicable(scns[n, baseline], p) for p in planners} for n in names}
    runs = {n: [p for p in planners if skipped[n][p] is None] for n in names}
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    records: dict[str, dict[str, list]] = {n: {c: [] for c in configs} for n in names}
    base_records: dict[str, dict[str, list]] = {n: {p: [] for p in runs[n]} for n in names}
    execute = bool(getattr(args, "execute", False))
    exec_records: dict[str, list] = {n: [] for n in names}
    total = sum(len(configs) + len(runs[n]) + execute for n in names) * args.seeds
    qp_results = {}
    kernels = {"load_s": kernel_load_s(), "first_run": first_run_costs(),
               "substep": substep_microbench()}
    with tqdm(total=total + (len(names) if qp_check else 0), file=sys.stderr, unit="plan",
              desc="bench", dynamic_ncols=True) as bar:
        for name in names:
            for seed in seeds:
                for cfg in configs:
                    bar.set_postfix_str(f"{name} {cfg} seed {seed}", refresh=False)
                    records[name][cfg] += seed_records(scns[name, cfg], [seed], bar)
                if execute:
                    bar.set_postfix_str(f"{name} execute seed {seed}", refresh=False)
                    exec_records[name].append(execute_record(scns[name, baseline], seed))
                    bar.update(1)
                for p in runs[name]:
                    bar.set_postfix_str(f"{name} {bl.LABELS[p]} seed {seed}", refresh=False)
                    base_records[name][p].append(bl.record(scns[name, baseline], p, seed))
                    bar.update(1)
            if qp_check:
                bar.set_postfix_str(f"{name} QP instances", refresh=False)
                inst = record_qp_instances(scns[name, baseline], args.first_seed)
                qp_results[name] = {"seed": args.first_seed, "config": baseline,
                                    **compare_qp_instances(inst)}
                bar.update(1)
    results = {
        "scenarios": {
            n: {c: {"summary": summarize(records[n][c]), "records": records[n][c]}
                for c in configs}
            for n in names
        },
        "configs": configs,
        "baseline": baseline,
        "planners": planners,
        "baselines": {
            n: {p: ({"label": bl.LABELS[p], "guarantee": bl.GUARANTEES[p],
                     "summary": summarize(base_records[n][p]), "records": base_records[n][p]}
                    if skipped[n][p] is None else
                    {"label": bl.LABELS[p], "skipped": skipped[n][p],
                     "fits_kind": bl.fits_kind(scns[n, baseline], p)})
                for p in planners}
            for n in names
        } if planners else {},
        "seeds": {"first": args.first_seed, "count": args.seeds},
        "overrides": overrides,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "kernels": kernels,
        "versions": {**versions(), **({"ompl": bl.ompl_version()} if planners else {})},
    }
    results["ratios"] = ratio_rows(results)
    if execute:
        results["execution"] = {n: summarize_execution(exec_records[n]) for n in names
                                if summarize_execution(exec_records[n])}
        results["execution_records"] = exec_records
    if qp_check:
        results["qp_instances"] = qp_results
    if args.out:
        out = Path(args.out)
        with atomic_output_dir(out, "bench") as od:
            if plots:
                results["plots"] = write_plots(results, od.staging)
                for f in results["plots"]:
                    od.path(f)
            report = format_report(results)
            od.write_json("results.json", results)
            od.path("results.md").write_text(report)
        written = ", ".join(["results.json", "results.md"] + results.get("plots", []))
        print(report, flush=True)
        print(f"wrote {out}/ ({written})", file=sys.stderr)
    else:
        print(format_report(results), flush=True)
    return EXIT_OK

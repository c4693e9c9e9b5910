"""``cbfrrt bench multi``: multi-robot scenarios planned (priorities) and executed in
MuJoCo over many seeds, without video; prints success, contacts, the smallest clearances
(planar signed distance between footprints), MPC solve times and fallbacks, the real-time factor. What it
measures: docs/performance.md.
"""

from __future__ import annotations

import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from cbfrrt.experiments.bench.report import check_outputs, publish_text, tee_stdout


def one(task):
    """Plan and execute ``(scenario, seed, overrides)``; the run's figures."""
    name, seed, overrides = task
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.families.base import RunOptions
    from cbfrrt.experiments.mobile.execute import execute_mobile
    from cbfrrt.experiments.mobile.plan import plan_prioritised
    from cbfrrt.experiments.outputs import OutputDir

    scn = scenario.load(name, overrides)
    t0 = time.perf_counter()
    plans, _, _ = plan_prioritised(scn, seed)
    plan_s = time.perf_counter() - t0
    planned = [p.result.success for p in plans]
    with tempfile.TemporaryDirectory() as tmp:
        res = execute_mobile(scn, plans, OutputDir(Path(tmp)),
                             RunOptions(video=False, recording=False, quiet=True),
                             lambda *a: None)
    s = res["summary"]
    solve = res["trajectory"].get("mpc_solve_time_s")
    solve = solve[np.isfinite(solve)] if solve is not None else np.zeros(0)
    m = s.get("mpc", {})
    return {
        "seed": seed, "planned": all(planned), "reached": s["reached_goal"],
        "collisions": s["collisions"], "robot_collisions": s["robot_collisions"],
        "min_clearance": s["min_clearance_m"], "min_robot_clearance": s["min_robot_clearance_m"],
        "infeasible": m.get("infeasible", 0), "not_converged": m.get("not_converged", 0),
        "fallbacks": m.get("fallbacks", 0), "sim_time": s["sim_time_s"],
        "wall_time": s["wall_time_s"], "rtf": s["realtime_factor"], "plan_time": plan_s,
        "solve_ms": (solve * 1e3).tolist(),
    }


def report(name, rows) -> dict:
    n = len(rows)
    ok = [r["planned"] and r["reached"] and r["collisions"] == 0 and r["robot_collisions"] == 0
          for r in rows]
    solve = np.concatenate([np.asarray(r["solve_ms"]) for r in rows]) if rows else np.zeros(0)
    out = {
        "scenario": name, "seeds": n, "success": int(sum(ok)),
        "planned": sum(r["planned"] for r in rows), "reached": sum(r["reached"] for r in rows),
        "runs_with_obstacle_contact": sum(r["collisions"] > 0 for r in rows),
        "runs_with_robot_contact": sum(r["robot_collisions"] > 0 for r in rows),
        "min_clearance_m": min(r["min_clearance"] for r in rows),
        "min_robot_clearance_m": min(r["min_robot_clearance"] for r in rows),
        "mpc_steps": int(solve.size),
        "mpc_solve_ms": ({"median": float(np.median(solve)), "p99": float(np.percentile(solve, 99)),
                          "max": float(solve.max())} if solve.size else None),
        "mpc_infeasible": sum(r["infeasible"] for r in rows),
        "mpc_not_converged": sum(r["not_converged"] for r in rows),
        "mpc_fallbacks": sum(r["fallbacks"] for r in rows),
        "runs_with_fallback": sum(r["fallbacks"] > 0 for r in rows),
        "realtime_factor_median": float(np.median([r["rtf"] for r in rows])),
        "realtime_factor_total": (sum(r["sim_time"] for r in rows)
                                  / sum(r["wall_time"] for r in rows)),
        "plan_time_median_s": float(np.median([r["plan_time"] for r in rows])),
        "failed_seeds": [r["seed"] for r, k in zip(rows, ok, strict=True) if not k],
    }
    print(f"\n== {name}: {n} seeds")
    print(f"success {out['success']}/{n} (planned {out['planned']}, reached {out['reached']}); "
          f"runs with robot-obstacle contact {out['runs_with_obstacle_contact']}, "
          f"robot-robot contact {out['runs_with_robot_contact']}")
    print(f"min clearance {out['min_clearance_m']:.4f} m to circles, "
          f"{out['min_robot_clearance_m']:.4f} m robot-robot (planar)")
    if out["mpc_solve_ms"]:
        ms = out["mpc_solve_ms"]
        print(f"MPC solve per robot-step [ms] over {out['mpc_steps']} steps: median "
              f"{ms['median']:.3f}  p99 {ms['p99']:.3f}  max {ms['max']:.3f}")
    print(f"MPC infeasible {out['mpc_infeasible']}, not converged {out['mpc_not_converged']}, "
          f"fallbacks {out['mpc_fallbacks']} (in {out['runs_with_fallback']} runs)")
    print(f"closed loop real-time factor: median {out['realtime_factor_median']:.1f}x, "
          f"overall {out['realtime_factor_total']:.1f}x; planning median "
          f"{out['plan_time_median_s']:.2f} s")
    if out["failed_seeds"]:
        print(f"failed seeds: {out['failed_seeds']}")
    return out


def run(args) -> int:
    """``cbfrrt bench multi [SCENARIO ...]``: every scenario over ``--seeds`` seeds."""
    from cbfrrt.experiments import scenario

    overrides = scenario.parse_overrides(args.set)
    for name in args.scenarios:
        scenario.load(name, overrides)  # bad input: exit 2 before the first run
    check_outputs(args)
    results = []
    with tee_stdout() as printed:
        for name in args.scenarios:
            t0 = time.perf_counter()
            tasks = [(name, s, overrides)
                     for s in range(args.first_seed, args.first_seed + args.seeds)]
            if args.jobs > 1:
                with ProcessPoolExecutor(args.jobs) as ex:
                    rows = list(ex.map(one, tasks))
            else:
                rows = [one(t) for t in tasks]
            results.append(report(name, rows))
            print(f"(wall time {time.perf_counter() - t0:.0f} s, {args.jobs} worker(s))")
    publish_text(args, printed.copy.getvalue(), results)
    return 0

"""``cbfrrt bench arm``: the arm scenarios planned over many seeds; success rate, the
planner's plan time (median, max), CPU time, the IK and scene build for an ``ee_goal``
(timed apart), iterations and the smallest capsule-sphere clearance."""

from __future__ import annotations

import time

import numpy as np

from cbfrrt.experiments.bench.report import check_outputs, publish_text, tee_stdout


def bench(names, seeds: int = 20, first_seed: int = 0, overrides: dict | None = None) -> list[dict]:
    """Success rate and plan times over seeds ``first_seed ..`` for each arm scenario.

    Plan time is the planner's own ``plan_time_s`` (wall clock); the IK and the scene
    build for an ``ee_goal`` are the rest of the call. One dict per scenario.
    """
    from cbfrrt.experiments.arm.plan import plan_arm
    from cbfrrt.experiments.scenario import load

    out = []
    for name in names:
        scn = load(name, overrides)
        times, cpu, iters, clear, ok, ik_s = [], [], [], [], [], []
        for s in range(first_seed, first_seed + seeds):
            c0, w0 = time.process_time(), time.perf_counter()
            plan = plan_arm(scn, s)
            cpu.append(time.process_time() - c0)
            st = plan.result.stats
            ik_s.append(time.perf_counter() - w0 - st.plan_time_s)
            times.append(st.plan_time_s)
            iters.append(st.iterations)
            ok.append(plan.success)
            if plan.success:
                clear.append(plan.min_clearance)
        out.append(dict(
            scenario=name, seeds=seeds, success_rate=float(np.mean(ok)),
            plan_s_median=float(np.median(times)), plan_s_max=float(np.max(times)),
            cpu_s_median=float(np.median(cpu)), other_s_median=float(np.median(ik_s)),
            iterations_median=float(np.median(iters)),
            min_clearance=float(min(clear)) if clear else float("nan"),
        ))
    return out


def run(args) -> int:
    """``cbfrrt bench arm [SCENARIO ...]``: one line per scenario."""
    from cbfrrt.experiments import families, scenario
    from cbfrrt.experiments.errors import InputError

    overrides = scenario.parse_overrides(args.set)
    for name in args.scenarios:
        if not families.family_for(scenario.load(name, overrides)).joint_space:
            raise InputError(f"{name}: not an arm scenario (cbfrrt bench arm plans arms)")
    check_outputs(args)
    rows = bench(args.scenarios, args.seeds, args.first_seed, overrides)
    with tee_stdout() as printed:
        print(f"{'scenario':14s} {'succ':>5s} {'med plan s':>10s} {'max plan s':>10s} "
              f"{'med cpu s':>9s} {'med IK+build s':>14s} {'med iters':>9s} {'min clear m':>11s}")
        for r in rows:
            print(f"{r['scenario']:14s} {r['success_rate']:5.2f} {r['plan_s_median']:10.3f} "
                  f"{r['plan_s_max']:10.3f} {r['cpu_s_median']:9.3f} {r['other_s_median']:14.3f} "
                  f"{r['iterations_median']:9.0f} {r['min_clearance']:11.4f}")
    publish_text(args, printed.copy.getvalue(), rows)
    return 0

"""``cbfrrt run``: one run skeleton for every robot family (:mod:`experiments.families`):
plan, execute unless ``--plan-only``, and write the results into one atomic folder."""

from __future__ import annotations

import time

from experiments import families
from experiments.errors import EXIT_FAILED, EXIT_OK
from experiments.families.base import RunOptions, default_out, log
from experiments.outputs import (
    atomic_output_dir,
    check_destination,
    recording_write_errors,
    versions,
)


def run(scn, opts: RunOptions) -> int:
    """Plan and execute ``scn``, write its outputs; returns the exit code (0 success, 1 a
    run that failed, the files still written)."""
    family = families.family_for(scn)
    seed = scn.seed if opts.seed is None else opts.seed
    out = check_destination(opts.out or default_out(scn.name, seed), "run")
    t_wall = time.perf_counter()
    plan = family.plan(scn, seed, opts)
    summary = family.summary(plan)
    executed = None
    with atomic_output_dir(out, "run") as od:
        if not opts.plan_only and family.executable(plan):
            executed = family.execute(plan, od, opts)
            family.add_execution(summary, plan, executed)
        else:
            summary["executed"] = False
        family.write_plan_files(od, plan)
        family.plot(od.path("plot.png"), plan, executed, title=f"{scn.name}, seed {seed}")
        if opts.recording:
            with recording_write_errors(od.path("recording.rrd")):
                family.record(od.path("recording.rrd"), plan, executed)
        summary["wall_time_total_s"] = time.perf_counter() - t_wall
        summary["versions"] = versions()
        summary["artifacts"] = dict(od.artifacts) | {"summary": "summary.json"}
        od.write_json("summary.json", summary)
    log(opts, f"wrote {out}/ ({', '.join(sorted(summary['artifacts'].values()))})")
    failure = family.failure(plan, summary)
    if failure is not None:
        log(opts, f"run failed: {failure}")
        return EXIT_FAILED
    return EXIT_OK


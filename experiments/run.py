"""``cbfrrt run``: one run skeleton for every robot family (:mod:`cbfrrt.experiments.families`):
plan, execute unless ``--plan-only``, and write the results into one atomic folder."""

from __future__ import annotations

import time

from cbfrrt.experiments import families
from cbfrrt.experiments.errors import EXIT_FAILED, EXIT_OK, mark_complete
from cbfrrt.experiments.families.base import RunOptions, check_options, default_out, log
from cbfrrt.experiments.outputs import (
    atomic_output_dir,
    check_destination,
    recording_write_errors,
    versions,
)


def totals_first(summary: dict) -> dict:
    """``summary`` with its per-item detail (values that are lists of dicts, e.g. the
    per-robot ``robots`` and ``robots_exec``) after every total: the keys and values are
    the same, a reader of a 64-robot run sees the totals on the first screen."""
    detail = {k: v for k, v in summary.items()
              if isinstance(v, list) and v and all(isinstance(e, dict) for e in v)}
    return {k: v for k, v in summary.items() if k not in detail} | detail


def run(scn, opts: RunOptions | None = None) -> int:
    """Plan and execute ``scn`` (from :func:`cbfrrt.experiments.scenario.load`), write its outputs;
    returns the exit code (0 success, 1 a run that failed, the files still written).
    ``opts.seed=None``: the scenario's own seed. Bad arguments: ``TypeError``/``ValueError``."""
    family = families.family_for(scn)
    opts = check_options(opts)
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
        od.write_json("summary.json", totals_first(summary))
        failure = family.failure(plan, summary)
    # published: from here a stop signal no longer changes the outcome (experiments.cli)
    code = mark_complete(EXIT_OK if failure is None else EXIT_FAILED)
    log(opts, f"wrote {out}/ ({', '.join(sorted(summary['artifacts'].values()))})")
    if failure is not None:
        log(opts, f"run failed: {failure}")
    return code

"""``cbfrrt sweep``: a parameter grid times the seeds, one job each, on a local pool or Ray.

``cbfrrt sweep SCENARIO --set planner.k=0.5,1,2 --set planner.sigma2=0.1,0.2 --seeds N``
expands every ``--set KEY=V1,V2,...`` into an axis (values parsed as TOML scalars; commas
inside ``[...]`` do not split) and runs the cartesian product of the axes times the seeds
``first_seed .. first_seed + N - 1``.  A job plans one ``(scenario, parameters, seed)``
(and with ``--execute`` runs it closed loop in MuJoCo, no video, no recording) and
returns a small flat record (:func:`run_job`).

Executors: a local :class:`concurrent.futures.ProcessPoolExecutor` (default,
``--workers`` processes, default ``os.cpu_count()``), or Ray tasks with ``--ray ADDRESS``
(``ray.init(address=ADDRESS)``) or ``--ray local`` (a local instance,
``ray.init(num_cpus=W, include_dashboard=False)``).  Ray is an optional extra
(``pip install .[ray]``); on a cluster every node needs this package installed.

Resume: a job is identified by the SHA-256 of its canonical description (the scenario's
name and file contents, the parameter overrides, the seed, whether it executes and the
robustness perturbation), so it is deterministic from those.  Every finished job is
written by the driver to ``DIR/jobs/<hash>.json`` (temporary file, then rename), and a
rerun of the same sweep skips the jobs whose file exists.  A job that crashed becomes a
record with an ``error`` string (never a traceback); its file is written too, but a
rerun tries it again.

Per grid point (and robustness level): success rate with its 95% Wilson interval, median
and 90th percentile of the plan time (over all seeds: a failure costs its budget), median
tree size, QP time share ``sum(qp_time) / sum(plan_time)``, and when executed the
goal-reached and collision-free rates, collision steps and the smallest clearance.
``DIR/results.json`` and ``DIR/results.md`` hold them; the table is printed.  Exit code 0,
1 when any job crashed, 2 for bad input (checked before the first job).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments import families, scenario
from experiments.bench.report import fmt, machine_info, md_table
from experiments.errors import EXIT_FAILED, EXIT_OK, InputError
from experiments.outputs import (
    incremental_output_dir,
    remove_stale_temporaries,
    write_json_atomic,
    write_text_atomic,
)
from experiments.stats import wilson_interval

RECORD_KEYS = ("success", "plan_time_s", "tree_nodes", "qp_solves", "qp_time_s", "path_length",
               "min_barrier")
EXEC_KEYS = ("min_clearance_m", "collisions", "reached_goal")
JOB_VERSION = 1  # bump when a record's meaning changes: old job files are then ignored


# --------------------------------------------------------------------------- the grid


def split_values(text: str) -> list[str]:
    """Split ``"0.5,1,[1, 2]"`` at the commas outside brackets and quotes."""
    parts, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def parse_axes(items: list[str] | None) -> list[tuple[str, list]]:
    """``["planner.k=0.5,1,2", ...]`` -> ``[("planner.k", [0.5, 1, 2]), ...]`` (file order)."""
    axes: dict[str, list] = {}
    for item in items or []:
        if "=" not in item:
            raise InputError(f"--set {item!r}: expected KEY=VALUE[,VALUE...]")
        key, value = item.split("=", 1)
        key = key.strip()
        if not key:
            raise InputError(f"--set {item!r}: empty key")
        values = [scenario.parse_value(v, f"--set {key}") for v in split_values(value)]
        if any(v == "" for v in values):
            raise InputError(f"--set {item!r}: empty value")
        if key in axes:
            raise InputError(f"--set {key} given twice")
        axes[key] = list(dict.fromkeys(_canon(v) for v in values))
        axes[key] = [json.loads(v) for v in axes[key]]
    return list(axes.items())


def expand_grid(axes: list[tuple[str, list]]) -> list[dict]:
    """Cartesian product of the axes, the last axis varying fastest; ``[{}]`` without axes."""
    keys = [k for k, _ in axes]
    return [dict(zip(keys, combo, strict=True))
            for combo in itertools.product(*(vals for _, vals in axes))]


def _canon(x) -> str:
    return json.dumps(x, sort_keys=True, separators=(",", ":"), allow_nan=True)


def scenario_identity(name: str) -> dict:
    """Name, resolved path and SHA-256 of the scenario file (edits make new jobs)."""
    path = scenario.resolve(name)
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as err:
        raise InputError(f"{path}: cannot read: {err}") from None
    return {"name": name, "path": str(path.resolve()), "sha256": digest}


def job_key(spec: dict) -> str:
    ident = {"v": JOB_VERSION, "scenario": spec["scenario"]["sha256"],
             "scenario_name": Path(spec["scenario"]["path"]).stem,
             "overrides": spec["overrides"], "seed": spec["seed"],
             "execute": spec["execute"], "perturbation": spec.get("perturbation")}
    return hashlib.sha256(_canon(ident).encode()).hexdigest()[:24]


# --------------------------------------------------------------------------- one job


def _err_line(err: BaseException) -> str:
    msg = " ".join(str(err).split())
    return f"{type(err).__name__}: {msg}" if msg else type(err).__name__


def run_job(spec: dict) -> dict:
    """Plan (and execute) one job; never raises: a crash is a record with ``error``."""
    t0 = time.perf_counter()
    rec = {"key": spec["key"], "seed": spec["seed"], "params": spec["params"],
           "level": spec.get("level"), "executed": False, "error": None}
    try:
        rec.update(_job_body(spec))
    except BaseException as err:  # noqa: BLE001 - a crash is data, not a traceback
        if isinstance(err, KeyboardInterrupt):
            raise
        rec["error"] = _err_line(err)
        rec["success"] = False
    rec["wall_time_s"] = time.perf_counter() - t0
    rec["worker_pid"] = os.getpid()
    return rec


def _job_body(spec: dict) -> dict:
    from experiments.families.base import RunOptions

    scn = scenario.load(spec["scenario"]["path"], spec["overrides"])
    seed = int(spec["seed"])
    family = families.family_for(scn)
    opts = RunOptions(seed=seed, plan_only=False, video=False, recording=False, quiet=True)
    plan = family.plan(scn, seed, opts)
    figures = family.plan_figures(plan)
    ok = bool(figures["success"])
    out = {
        "success": ok,
        "plan_success": ok,
        "plan_time_s": figures["plan_time_s"],
        **{k: int(figures[k]) for k in ("tree_nodes", "qp_solves")},
        "qp_time_s": figures["qp_time_s"],
        "qp_infeasible": int(figures["qp_infeasible"]),
        **{k: figures[k] for k in ("path_length", "min_barrier", "stop_reasons")},
    }
    if spec["execute"] and family.executable(plan):
        ex = _execute(family, plan, opts, spec.get("perturbation"))
        out.update(ex)
        out["executed"] = True
        out["success"] = bool(ok and ex["reached_goal"] and ex["collisions"] == 0
                              and not ex["robot_collisions"] and not ex["unstable"])
    return out


def _execute(family, plan, opts, perturbation: dict | None) -> dict:
    """Execute one plan (no video, no recording), with the robustness level if any."""
    from experiments.bench.robustness import Perturbation
    from experiments.errors import RunFailed
    from experiments.outputs import OutputDir

    level = Perturbation(perturbation, opts.seed) if perturbation else None
    with tempfile.TemporaryDirectory(prefix="cbfrrt-sweep-") as tmp:
        try:
            s = family.execute(plan, OutputDir(Path(tmp)), opts, level)["summary"]
        except RunFailed as err:  # an arm's simulation that MuJoCo reported unstable
            s = {"reached_goal": False, "collisions": 0, "unstable": str(err)}
    mpc = s.get("mpc") or {}
    return {
        "mpc_infeasible": int(mpc.get("infeasible") or 0),
        "mpc_fallbacks": int(mpc.get("fallbacks") or 0),
        "reached_goal": bool(s["reached_goal"]),
        "collisions": int(s["collisions"]),
        "robot_collisions": int(s.get("robot_collisions") or 0),
        "min_clearance_m": s.get("min_clearance_m"),
        "min_robot_clearance_m": s.get("min_robot_clearance_m"),
        "sim_time_s": s.get("sim_time_s"),
        "unstable": s.get("unstable"),
        "replans": len(s.get("replans") or []),
    }


# --------------------------------------------------------------------------- job files


_NUMBER = (int, float)
# the fields summarize() reads, with their types (None allowed where a run may lack them)
_RECORD_TYPES = {"success": (bool,), "plan_success": (bool,), "plan_time_s": _NUMBER,
                 "tree_nodes": (int,), "qp_solves": (int,), "qp_time_s": _NUMBER}
_OPTIONAL_TYPES = {"path_length": _NUMBER, "min_barrier": _NUMBER}
_EXEC_TYPES = {"reached_goal": (bool,), "collisions": (int,)}


def valid_record(rec) -> bool:
    """A finished job's record has every field the statistics read, of the right type."""
    if not isinstance(rec, dict) or rec.get("error"):
        return False
    checks = [(k, t, False) for k, t in _RECORD_TYPES.items()]
    checks += [(k, t, True) for k, t in _OPTIONAL_TYPES.items()]
    if rec.get("executed"):
        checks += [(k, t, False) for k, t in _EXEC_TYPES.items()]
        checks += [("min_clearance_m", _NUMBER, True), ("robot_collisions", (int,), True)]
    for key, types, optional in checks:
        v = rec.get(key)
        if v is None and optional:
            continue
        if isinstance(v, bool) and bool not in types:
            return False
        if not isinstance(v, types):
            return False
    return True


def load_finished(jobs_dir: Path, key: str) -> dict | None:
    """The stored record of a finished job, or ``None`` (missing, unreadable, crashed or
    incomplete: such a job runs again)."""
    f = jobs_dir / f"{key}.json"
    try:
        rec = json.loads(f.read_text())
    except (OSError, ValueError, RecursionError):
        return None
    if not valid_record(rec) or rec.get("key") != key:
        return None
    return rec


# --------------------------------------------------------------------------- executors


def run_local(specs: list[dict], workers: int, on_done) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    methods = mp.get_all_start_methods()
    ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
    if ctx.get_start_method() == "forkserver":
        ctx.set_forkserver_preload(["experiments.bench.sweep", "experiments.runs.mobile",
                                    "experiments.runs.execute"])
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)
    try:
        futures = {pool.submit(run_job, s): s for s in specs}
        for fut in as_completed(futures):
            spec = futures[fut]
            try:
                rec = fut.result()
            except Exception as err:  # a worker died (killed, out of memory)
                rec = _crash_record(spec, err)
            on_done(rec)
    except BaseException:  # a signal: drop the queued jobs (finished ones are on disk)
        pool.shutdown(wait=False, cancel_futures=True)
        _stop_workers()
        raise
    pool.shutdown()


def _worker_init() -> None:
    """Workers leave Ctrl-C to the driver (which stops them), and die on SIGTERM."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def _stop_workers(timeout: float = 5.0) -> None:
    """Terminate this process's worker processes (running jobs are lost, not recorded)."""
    import multiprocessing as mp

    children = mp.active_children()
    for p in children:
        p.terminate()
    deadline = time.monotonic() + timeout
    for p in children:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)


def run_ray(specs: list[dict], address: str, workers: int | None, on_done) -> None:
    try:
        import ray
    except ImportError:
        raise InputError("--ray needs Ray: pip install 'cbfrrt[ray]'") from None
    started = False
    try:
        if not ray.is_initialized():
            if address == "local":
                import logging

                # the local instance's one-line notice that token authentication is on
                logging.getLogger("ray._private.authentication.authentication_token_setup"
                                  ).setLevel(logging.ERROR)
                ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False,
                         log_to_driver=False, configure_logging=False)
            else:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
            started = True
    except Exception as err:
        raise InputError(f"--ray {address}: Ray could not start: {_err_line(err)}") from None
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_job)
        pending = {task.remote(s): s for s in specs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                spec = pending.pop(ref)
                try:
                    rec = ray.get(ref)
                except Exception as err:  # the task's worker died
                    rec = _crash_record(spec, err)
                on_done(rec)
    finally:
        if started:
            ray.shutdown()


def _crash_record(spec: dict, err: BaseException) -> dict:
    return {"key": spec["key"], "seed": spec["seed"], "params": spec["params"],
            "level": spec.get("level"), "executed": False, "success": False,
            "error": "worker died: " + _err_line(err)}


# --------------------------------------------------------------------------- statistics


def _median(xs):
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if len(xs) else None


MAX_LISTED = 20  # failed runs listed by seed in a summary


def _why(r: dict) -> str:
    """Why a finished run is not a success, in a word."""
    if not r.get("plan_success"):
        return "no plan"
    if r.get("unstable"):
        return "unstable"
    if r.get("collisions") or r.get("robot_collisions"):
        return "contact"
    return "missed goal"


def summarize(records: list[dict]) -> dict:
    """Statistics of one grid point (crashed jobs counted apart, not in the rates)."""
    done = [r for r in records if valid_record(r)]
    n = len(done)
    k = sum(bool(r["success"]) for r in done)
    lo, hi = wilson_interval(k, n)
    times = np.array([r["plan_time_s"] for r in done], float)
    total = float(times.sum())
    out = {
        "n": n,
        "errors": len(records) - n,
        "successes": k,
        "success_rate": k / n if n else None,
        "success_ci95": [lo, hi],
        "plan_success_rate": (sum(bool(r["plan_success"]) for r in done) / n) if n else None,
        "plan_time_median_s": _median(times),
        "plan_time_p90_s": float(np.percentile(times, 90)) if n else None,
        "tree_nodes_median": _median([r["tree_nodes"] for r in done]),
        "qp_solves_median": _median([r["qp_solves"] for r in done]),
        "qp_time_share": sum(r["qp_time_s"] for r in done) / total if total > 0 else None,
        "path_length_median": _median([r["path_length"] for r in done
                                       if r.get("path_length") is not None]),
    }
    ex = [r for r in done if r.get("executed")]
    if ex:
        m = len(ex)
        reached = sum(bool(r["reached_goal"]) for r in ex)
        free = sum(r["collisions"] == 0 and not r.get("robot_collisions") for r in ex)
        clear = [r["min_clearance_m"] for r in ex if r.get("min_clearance_m") is not None]
        robot_clear = [r["min_robot_clearance_m"] for r in ex
                       if r.get("min_robot_clearance_m") is not None]
        out.update({
            "executed": m,
            "reached_goal_rate": reached / m,
            "reached_goal_ci95": list(wilson_interval(reached, m)),
            "collision_free_rate": free / m,
            "collision_free_ci95": list(wilson_interval(free, m)),
            "runs_with_collision": m - free,
            "collision_steps_total": int(sum(r["collisions"] for r in ex)),
            "min_clearance_m": min(clear) if clear else None,
            "min_clearance_median_m": _median(clear),
            "min_robot_clearance_m": min(robot_clear) if robot_clear else None,
            "unstable": sum(bool(r.get("unstable")) for r in ex),
            "mpc_infeasible_steps": int(sum(r.get("mpc_infeasible") or 0 for r in ex)),
            "mpc_fallbacks": int(sum(r.get("mpc_fallbacks") or 0 for r in ex)),
            "runs_with_mpc_infeasible": sum(bool(r.get("mpc_infeasible")) for r in ex),
            "runs_with_replans": sum(bool(r.get("replans")) for r in ex),
        })
    out["failures"] = [{"seed": r.get("seed"), "why": _why(r)}
                       for r in done if not r["success"]][:MAX_LISTED]
    out["job_wall_time_s"] = float(sum(r.get("wall_time_s") or 0.0 for r in done))
    return out


# --------------------------------------------------------------------------- report


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def format_table(results: dict) -> str:
    keys = results["axes"]
    robust = results.get("robustness") is not None
    executed = any("executed" in p["summary"] for p in results["points"])
    head = ([*keys] + (["level"] if robust else [])
            + ["n", "success", "95% CI", "median plan [s]", "p90 plan [s]", "median nodes",
               "QP time share"])
    if executed:
        head += ["reached", "collision-free", "runs with collision", "collision steps",
                 "min clearance [m]"]
    head += ["errors"]
    rows = []
    for p in results["points"]:
        s = p["summary"]
        lo, hi = s["success_ci95"]
        row = [_canon(p["params"][k]) for k in keys] + ([p["level"]] if robust else [])
        row += [str(s["n"]),
                f"{s['successes']}/{s['n']} ({_pct(s['success_rate'])})",
                f"[{_pct(lo)}, {_pct(hi)}]",
                fmt(s["plan_time_median_s"], ".3f"), fmt(s["plan_time_p90_s"], ".3f"),
                fmt(s["tree_nodes_median"], ".0f"), fmt(s["qp_time_share"], ".1%")]
        if executed:
            row += [_pct(s.get("reached_goal_rate")), _pct(s.get("collision_free_rate")),
                    str(s.get("runs_with_collision", "-")),
                    str(s.get("collision_steps_total", "-")),
                    fmt(s.get("min_clearance_m"), ".3f")]
        row += [str(s["errors"])]
        rows.append(row)
    return md_table(head, rows)


def format_report(results: dict) -> str:
    m = results["machine"]
    seeds = results["seeds"]
    run = results["run"]
    lines = [
        f"# cbfrrt sweep: {results['scenario']['name']}",
        "",
        f"- seeds {seeds['first']}..{seeds['first'] + seeds['count'] - 1} per grid point; "
        + ("planned and executed in MuJoCo" if results["execute"] else "plan only"),
        "- grid: " + (", ".join(f"{k} in {_canon(v)}" for k, v in results["grid"].items())
                        or "none") + (f"; fixed: {_canon(results['fixed'])}"
                                      if results["fixed"] else ""),
        f"- jobs: {run['jobs']} ({run['ran']} ran, {run['skipped']} resumed from jobs/, "
        f"{run['errors']} crashed) on {run['executor']}, wall time {run['wall_time_s']:.1f} s",
        f"- CPU: {m['cpu_model']}, {m['cpu_count']} cores ({m['cpu_usable']} usable); "
        f"{m['platform']}",
        "- success = planned (and, executed, reached every goal without a collision); plan "
        "times over all seeds, p90 by linear interpolation; QP time share = "
        "sum(qp_time) / sum(plan_time); crashed jobs are counted under errors only",
    ]
    if results.get("robustness") is not None:
        from experiments.bench.robustness import DESCRIPTION

        lines.append(f"- robustness levels (one perturbation each, unknown to the planner): "
                     f"{DESCRIPTION}")
    lines += ["", format_table(results), ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- command


def build_specs(ident: dict, grid: list[dict], fixed: dict, seeds, execute: bool,
                levels: list[tuple[str, dict | None]]) -> list[dict]:
    specs = []
    for params in grid:
        for name, pert in levels:
            for seed in seeds:
                s = {"scenario": ident, "overrides": {**fixed, **params}, "params": params,
                     "seed": int(seed), "execute": execute, "level": name,
                     "perturbation": pert}
                s["key"] = job_key(s)
                specs.append(s)
    return specs


def run_sweep(args) -> int:
    axes = parse_axes(args.set)
    fixed = {k: v[0] for k, v in axes if len(v) == 1}
    axes = [(k, v) for k, v in axes if len(v) > 1]
    grid = expand_grid(axes)
    ident = scenario_identity(args.scenario)
    # Validate every grid point before the first job (bad input: exit 2, nothing written).
    for params in grid:
        scn = scenario.load(args.scenario, {**fixed, **params})
    levels: list[tuple[str, dict | None]] = [("-", None)]
    execute = bool(args.execute)
    robust = bool(args.robustness or args.levels)
    if robust:
        from experiments.bench.robustness import DEFAULT_LEVELS, check_perturbation, parse_levels

        if not families.family_for(scn).perturbable:
            raise InputError(f"{args.scenario}: robustness levels apply to mobile scenarios "
                             f"only, not {scn.type!r}")
        levels = parse_levels(args.levels) if args.levels else list(DEFAULT_LEVELS)
        execute = True
        for _, pert in levels:
            check_perturbation(scn, pert)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    specs = build_specs(ident, grid, fixed, seeds, execute, levels)
    out = Path(args.out) if args.out else Path("runs") / "sweep" / scn.name
    with incremental_output_dir(out, "sweep") as out:
        return _sweep_in(out, args, specs, grid, axes, fixed, levels, execute, robust, ident)


def _resume(specs: list[dict], jobs_dir: Path) -> tuple[dict, list[dict]]:
    """The records of the jobs finished earlier, and the jobs still to run (once each)."""
    records: dict[str, dict] = {}
    todo = []
    for s in specs:
        rec = load_finished(jobs_dir, s["key"])
        if rec is not None:
            records[s["key"]] = rec
        else:
            todo.append(s)
    return records, list({s["key"]: s for s in todo}.values())


def _points(specs: list[dict], records: dict, grid: list[dict], levels) -> list[dict]:
    """One summary per grid point and robustness level."""
    points = []
    for params in grid:
        for name, pert in levels:
            recs = [records[s["key"]] for s in specs
                    if s["params"] == params and s["level"] == name]
            points.append({"params": params, "level": name, "perturbation": pert,
                           "summary": summarize(recs), "jobs": [r["key"] for r in recs]})
    return points


def _sweep_in(out: Path, args, specs, grid, axes, fixed, levels, execute, robust, ident) -> int:
    from tqdm import tqdm

    from experiments.outputs import versions

    jobs_dir = out / "jobs"
    jobs_dir.mkdir(exist_ok=True)
    remove_stale_temporaries(out)
    remove_stale_temporaries(jobs_dir)

    records, todo = _resume(specs, jobs_dir)
    workers = args.workers or os.cpu_count() or 1
    executor = (f"Ray ({args.ray})" if args.ray else
                f"local process pool ({min(workers, len(todo))} workers)" if todo else
                "nothing to run")
    t0 = time.perf_counter()
    errors = 0
    with tqdm(total=len(specs), initial=len(specs) - len(todo), file=sys.stderr, unit="job",
              desc="sweep", dynamic_ncols=True, disable=args.quiet) as bar:
        def on_done(rec):
            nonlocal errors
            write_json_atomic(jobs_dir / f"{rec['key']}.json", rec)
            records[rec["key"]] = rec
            errors += bool(rec.get("error"))
            bar.update(1)
            if rec.get("error"):
                bar.write(f"cbfrrt: job {rec['key']} (seed {rec['seed']}, {rec['params']}, "
                          f"level {rec['level']}) crashed: {rec['error']}", file=sys.stderr)

        if todo:
            if args.ray:
                run_ray(todo, args.ray, args.workers, on_done)
            else:
                run_local(todo, min(workers, len(todo)), on_done)
    wall = time.perf_counter() - t0

    results = {
        "scenario": ident,
        "axes": [k for k, _ in axes],
        "grid": dict(axes),
        "fixed": fixed,
        "seeds": {"first": args.first_seed, "count": args.seeds},
        "execute": execute,
        "robustness": [n for n, _ in levels] if robust else None,
        "points": _points(specs, records, grid, levels),
        "run": {"jobs": len(specs), "ran": len(todo), "skipped": len(specs) - len(todo),
                "errors": errors, "executor": executor, "wall_time_s": wall},
        "machine": machine_info(),
        "versions": versions(),
    }
    report = format_report(results)
    write_json_atomic(out / "results.json", results)
    write_text_atomic(out / "results.md", report)
    print(report, flush=True)
    if not args.quiet:
        print(f"wrote {out}/ (results.json, results.md, jobs/: {len(specs)} jobs, "
              f"{len(todo)} ran)", file=sys.stderr)
    return EXIT_FAILED if errors else EXIT_OK


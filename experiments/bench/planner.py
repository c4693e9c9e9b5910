"""``cbfrrt bench planner``: CBF-RRT in several QP configurations (and OMPL baselines)
over many seeds, plan only, seeds interleaved so that machine load affects every planner
alike; success with its Wilson interval, plan-time median and p90, tree size, QP share,
time per sub-step, the ratios to the baselines, optionally the executed figures.

What each figure means: docs/performance.md ("How the benchmarks measure").
Every robot family plans through :mod:`cbfrrt.experiments.families` (its ``plan_figures``).
"""

from __future__ import annotations

import datetime
import os
import statistics
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cbfrrt.experiments import families
from cbfrrt.experiments.bench.kernels import (
    first_run_costs,
    format_kernels,
    kernel_load_s,
    substep_microbench,
)
from cbfrrt.experiments.bench.qp import REFERENCE, compare_qp_instances, format_qp, record_qp_instances
from cbfrrt.experiments.bench.report import (
    check_report,
    demote,
    fmt,
    machine_info,
    md_table,
    update_report,
)
from cbfrrt.experiments.errors import EXIT_OK, InputError
from cbfrrt.experiments.families.base import RunOptions
from cbfrrt.experiments.outputs import OutputDir, atomic_output_dir, check_destination, versions
from cbfrrt.experiments.stats import wilson_interval

CONFIGS: dict[str, dict] = {
    "proxsuite": REFERENCE,
    "closed-form": {"planner.qp_backend": "proxsuite", "planner.closed_form": True},
    "daqp": {"planner.qp_backend": "daqp", "planner.closed_form": False},
}
BASELINE = "proxsuite"


# --------------------------------------------------------------------------- per-seed records


def quiet_opts() -> RunOptions:
    return RunOptions(video=False, recording=False, quiet=True)


def plan_record(scn, seed: int) -> dict:
    """Plan a scenario once (every robot of a mobile one, in priority order); one flat
    record (:meth:`cbfrrt.experiments.families.base.Family.plan_figures`, sums over robots)."""
    family = families.family_for(scn)
    return {"seed": seed, **family.plan_figures(family.plan(scn, seed, quiet_opts()))}


def execute_record(scn, seed: int) -> dict:
    """Plan and execute one seed in MuJoCo (no video, no recording); executed figures.

    Clearances and contacts are MuJoCo's (planar signed distance between footprints), never a barrier value.
    """
    import tempfile

    family = families.family_for(scn)
    plan = family.plan(scn, seed, quiet_opts())
    if not family.executable(plan):
        return {"executed": False}
    with tempfile.TemporaryDirectory() as tmp:
        ex = family.execute(plan, OutputDir(Path(tmp)), quiet_opts())["summary"]
    return {
        "executed": True,
        "reached_goal": bool(ex.get("reached_goal")),
        "collisions": int(ex.get("collisions") or 0) + int(ex.get("robot_collisions") or 0),
        "min_clearance_m": ex.get("min_clearance_m"),
        "min_robot_clearance_m": ex.get("min_robot_clearance_m"),
        "realtime_factor": ex.get("realtime_factor"),
        "mpc_solve_ms": (ex.get("mpc") or {}).get("solve_time_ms") or None,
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
                     fmt(s["min_clearance_m"], ".3f"), fmt(s["min_robot_clearance_m"], ".3f"),
                     fmt(s["realtime_factor_median"], ".0f"), fmt(s["mpc_solve_ms_median"], ".3f"),
                     fmt(s["mpc_solve_ms_p99_max"], ".3f")])
    return md_table(head, rows)


def seed_records(scn, seeds: Iterable[int], progress=None) -> list[dict]:
    """One record per seed (see :func:`plan_record`), ticking ``progress`` per plan."""
    out = []
    for seed in seeds:
        out.append(plan_record(scn, int(seed)))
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

# --------------------------------------------------------------------------- report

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
                fmt(s["plan_time_median_s"], ".3f"), fmt(s["plan_time_p90_s"], ".3f"),
                fmt(s["tree_nodes_median"], ".0f"), fmt(s.get("path_length_median"), ".2f"),
                fmt(s["qp_solves_median"], ".0f") if kind == "config" else "-",
                fmt(s["qp_time_share"], ".1%") if kind == "config" else "-",
                (f"{fmt(s.get('us_per_substep_median'), '.2f')} "
                 f"({fmt(s.get('kernel_us_per_substep_median'), '.2f')})"
                 if kind == "config" else "-"),
                fmt(ratio, ".2f"),
            ])
    return md_table(head, rows)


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
                    + [fmt(r["plan_time_ratio_by_config"][c], ".2f") for c in cfgs]
                    + [fmt(r["tree_nodes_ratio"], ".2f"), fmt(r["path_length_ratio"], ".2f"),
                       f"{100 * r['success_ours']:.0f}% / {100 * r['success_baseline']:.0f}%"])
    return md_table(head, rows)


def format_report(results: dict, image_dir: str | None = None) -> str:
    """The Markdown report; plots linked from ``image_dir`` (default: beside it)."""
    from cbfrrt.experiments.bench.baselines import GUARANTEES, LABELS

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
                  "contacts from MuJoCo's geometry, planar)", "", format_execution(results), ""]
    if results.get("qp_instances"):
        lines += ["## QP backends on the recorded instances", "", format_qp(results), ""]
    if results.get("plots"):
        lines += ["## Plots", ""] + [f"![{p}]({image_dir}/{p})" if image_dir else f"![{p}]({p})"
                                    for p in results["plots"]] + [""]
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


@dataclass
class Setup:
    """Everything ``run_bench`` measures, validated before the first plan."""

    names: list[str]
    configs: list[str]
    planners: list[str]
    scns: dict  # (scenario name, configuration) -> loaded scenario
    baseline: str
    skipped: dict  # scenario -> baseline planner -> reason it does not apply, or None
    seeds: range
    overrides: dict
    execute: bool
    qp_check: bool

    def runs(self, name: str) -> list[str]:
        """The baseline planners that apply to scenario ``name``."""
        return [p for p in self.planners if self.skipped[name][p] is None]


def load_setup(args) -> Setup:
    """Parse and load every scenario and configuration (bad input: exit 2, before work)."""
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.bench import baselines as bl

    configs = parse_configs(args.backends)
    planners = bl.parse_planners(getattr(args, "baselines", None))
    if planners and not bl.ompl_available():
        raise InputError("--baselines needs the ompl package: pip install .[baselines]")
    overrides = scenario.parse_overrides(args.set)
    names = list(dict.fromkeys(args.scenarios))
    if not names:
        raise InputError("no scenario given")
    scns = {}
    for name in names:
        for cfg in configs:
            scns[name, cfg] = scenario.load(name, {**overrides, **CONFIGS[cfg]})
    if args.out:
        check_destination(args.out, "bench")
    check_report(getattr(args, "report", None))
    baseline = BASELINE if BASELINE in configs else configs[0]
    skipped = {n: {p: bl.not_applicable(scns[n, baseline], p) for p in planners} for n in names}
    return Setup(names, configs, planners, scns, baseline, skipped,
                 range(args.first_seed, args.first_seed + args.seeds), overrides,
                 bool(getattr(args, "execute", False)), getattr(args, "qp_instances", True))


def measure(setup: Setup) -> dict:
    """Plan (and execute) every scenario, seed and planner, seeds interleaved; the records."""
    from tqdm import tqdm

    from cbfrrt.experiments.bench import baselines as bl

    names, configs = setup.names, setup.configs
    records = {n: {c: [] for c in configs} for n in names}
    base_records = {n: {p: [] for p in setup.runs(n)} for n in names}
    exec_records: dict[str, list] = {n: [] for n in names}
    qp_results = {}
    total = sum(len(configs) + len(setup.runs(n)) + setup.execute for n in names)
    total = total * len(setup.seeds) + (len(names) if setup.qp_check else 0)
    with tqdm(total=total, file=sys.stderr, unit="plan", desc="bench",
              dynamic_ncols=True) as bar:
        for name in names:
            ref = setup.scns[name, setup.baseline]
            for seed in setup.seeds:
                for cfg in configs:
                    bar.set_postfix_str(f"{name} {cfg} seed {seed}", refresh=False)
                    records[name][cfg] += seed_records(setup.scns[name, cfg], [seed], bar)
                if setup.execute:
                    bar.set_postfix_str(f"{name} execute seed {seed}", refresh=False)
                    exec_records[name].append(execute_record(ref, seed))
                    bar.update(1)
                for p in setup.runs(name):
                    bar.set_postfix_str(f"{name} {bl.LABELS[p]} seed {seed}", refresh=False)
                    base_records[name][p].append(bl.record(ref, p, seed))
                    bar.update(1)
            if setup.qp_check:
                bar.set_postfix_str(f"{name} QP instances", refresh=False)
                first = setup.seeds.start
                qp_results[name] = {"seed": first, "config": setup.baseline,
                                    **compare_qp_instances(record_qp_instances(ref, first))}
                bar.update(1)
    return {"records": records, "baselines": base_records, "execution": exec_records,
            "qp": qp_results}


def _baseline_entries(setup: Setup, base_records: dict) -> dict:
    from cbfrrt.experiments.bench import baselines as bl

    if not setup.planners:
        return {}
    out = {}
    for n in setup.names:
        out[n] = {}
        for p in setup.planners:
            if setup.skipped[n][p] is None:
                out[n][p] = {"label": bl.LABELS[p], "guarantee": bl.GUARANTEES[p],
                             "summary": summarize(base_records[n][p]),
                             "records": base_records[n][p]}
            else:
                out[n][p] = {"label": bl.LABELS[p], "skipped": setup.skipped[n][p],
                             "fits_kind": bl.fits_kind(setup.scns[n, setup.baseline], p)}
    return out


def collect(setup: Setup, measured: dict, kernels: dict) -> dict:
    """The results (``results.json``): summaries, records, ratios, machine and versions."""
    from cbfrrt.experiments.bench import baselines as bl

    records = measured["records"]
    results = {
        "scenarios": {
            n: {c: {"summary": summarize(records[n][c]), "records": records[n][c]}
                for c in setup.configs}
            for n in setup.names
        },
        "configs": setup.configs,
        "baseline": setup.baseline,
        "planners": setup.planners,
        "baselines": _baseline_entries(setup, measured["baselines"]),
        "seeds": {"first": setup.seeds.start, "count": len(setup.seeds)},
        "overrides": setup.overrides,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "kernels": kernels,
        "versions": {**versions(), **({"ompl": bl.ompl_version()} if setup.planners else {})},
    }
    results["ratios"] = ratio_rows(results)
    if setup.execute:
        ex = measured["execution"]
        results["execution"] = {n: summarize_execution(ex[n]) for n in setup.names
                                if summarize_execution(ex[n])}
        results["execution_records"] = ex
    if setup.qp_check:
        results["qp_instances"] = measured["qp"]
    return results


def publish(results: dict, args) -> None:
    """Print the report; with ``--out`` write the folder, with ``--report`` its section."""
    report_path = getattr(args, "report", None)
    image_dir = None
    if args.out:
        out = Path(args.out)
        with atomic_output_dir(out, "bench") as od:
            if getattr(args, "plots", True):
                results["plots"] = write_plots(results, od.staging)
                for f in results["plots"]:
                    od.path(f)
            report = format_report(results)
            od.write_json("results.json", results)
            od.path("results.md").write_text(report)
        written = ", ".join(["results.json", "results.md"] + results.get("plots", []))
        print(report, flush=True)
        print(f"wrote {out}/ ({written})", file=sys.stderr)
        if report_path:
            image_dir = os.path.relpath(out, Path(report_path).parent)
    else:
        print(format_report(results), flush=True)
    update_report(report_path, args.command_line, demote(format_report(results, image_dir)))


def run_bench(args) -> int:
    """``cbfrrt bench planner``: see the module docstring."""
    setup = load_setup(args)
    kernels = {"load_s": kernel_load_s(), "first_run": first_run_costs(),
               "substep": substep_microbench()}
    publish(collect(setup, measure(setup), kernels), args)
    return EXIT_OK

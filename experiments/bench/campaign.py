"""``cbfrrt campaign``: the safety campaign, every campaign scenario planned and executed in
MuJoCo over many seeds plus the robustness levels, each as a resumable sweep, summarised
in one Markdown report (``docs/campaign.md``).

Each scenario is a :mod:`cbfrrt.experiments.bench.sweep` folder ``OUT/<scenario>`` (robustness:
``OUT/<scenario>-robustness``), so an interrupted campaign resumes where it stopped and
a larger ``--seeds`` only runs the new seeds. Success is planned, reached every goal and
no contact. Clearances are measured in MuJoCo, never the planner's barrier: for mobile
robots the planar signed distance between footprints, for arms ``mj_geomDistance`` in 3-D
(the report's *measure* column says which, from the runs' ``clearance_measure``).

Everything that can be checked is checked before the first run: the scenarios, the
number of jobs, the Ray address and that ``--report`` can be written.

Exit codes (:data:`EXIT_CODES`): 0 every run finished without a contact (runs that found
no path or missed a goal are results: counted and listed by seed in the report, not a
failure of the command); 1 a safety failure, i.e. a run with a contact (obstacle or
robot-robot, negative clearance or contact steps) or an unstable simulation, or a
crashed job, or a report that could not be written (the report is still written, and one
line says how many runs); 2 bad input, before any run; 128 + N stopped by signal N.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
import time
from pathlib import Path

from cbfrrt.experiments import families, scenario
from cbfrrt.experiments.errors import EXIT_FAILED, EXIT_OK, InputError, RunFailed, mark_complete
from cbfrrt.experiments.outputs import incremental_output_dir, write_text_atomic

SCENARIOS = ["single-robot", "unicycle", "unicycle-moving", "four-robots-mpc",
             "four-robots-moving", "swarm-16", "swarm-64", "two-link-arm", "baxter-4dof",
             "baxter-7dof", "two-link-arm-moving", "baxter-7dof-moving", "baxter-7dof-intruder"]
ROBUSTNESS = ["four-robots-moving"]
REPORT_TAG = "<!-- written by cbfrrt campaign; regenerate, do not edit -->"
COMMAND = "cbfrrt campaign --seeds 1000 --robustness-seeds 100"
EXIT_CODES = """\
exit codes:
  0    every run finished without a contact (runs without a path or that missed a goal
       are counted and listed in the report, not a failure)
  1    a safety failure: a run with a contact (obstacle or robot-robot) or an unstable
       simulation; or a crashed job; one line says how many (the report is written)
  2    bad input (scenarios, --seeds, --ray, a --report that cannot be written or is not
       an earlier campaign report), before any run
  130, 143, 129  stopped by SIGINT, SIGTERM, SIGHUP (finished jobs are kept: rerun)"""
PROBE_BYTES = 1 << 16  # written (then removed) beside the report before the work


def _names(text: str, mobile_only: bool = False) -> list[str]:
    """The scenarios named, each loaded (unknown or malformed: exit 2 before any job)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        if not families.family_for(scenario.load(n)).perturbable and mobile_only:
            raise InputError(f"--robustness-scenarios: {n} is not a mobile scenario "
                             "(the robustness levels perturb mobile robots)")
    return list(dict.fromkeys(names))


def _check_report(path: Path) -> None:
    """The report can be written, checked before the work: a UTF-8 name in an existing,
    writable folder with room for it, replacing nothing but an earlier campaign report."""
    text = str(path)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise InputError(f"--report {text!r}: the name is not valid UTF-8") from None
    if path.name in ("", ".", ".."):
        raise InputError(f"--report {text!r}: not a file name")
    if os.path.lexists(path):
        _check_earlier_report(path)
    parent = path.parent
    if not parent.is_dir():
        raise InputError(f"--report {path}: the folder {parent} does not exist")
    _probe_write(path)


def _check_earlier_report(path: Path) -> None:
    if path.is_symlink() or not path.is_file():
        raise InputError(f"--report {path}: exists and is not a file")
    try:
        first = path.read_text(encoding="utf-8").splitlines()[:1]
    except (OSError, UnicodeDecodeError):
        first = []
    if first != [REPORT_TAG]:
        raise InputError(f"--report {path}: exists and is not a cbfrrt campaign report; "
                         "cbfrrt does not replace it")
    if not os.access(path, os.W_OK):
        raise InputError(f"--report {path}: is read-only; cbfrrt does not replace it")


def _probe_write(path: Path) -> None:
    """Write (and remove) a file named as the report's temporary file will be."""
    probe = path.with_name(f".{path.name}.cbfrrt-{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY | os.O_CLOEXEC, 0o600)
    except OSError as err:
        raise InputError(f"--report {path}: cannot write in {path.parent}: "
                         f"{err.strerror or err}") from None
    try:
        left = memoryview(b"\n" * PROBE_BYTES)
        while left:  # a write may stop short (a file-size limit): the next one says why
            left = left[os.write(fd, left):]
        os.fsync(fd)
    except OSError as err:
        raise InputError(f"--report {path}: cannot write in {path.parent}: "
                         f"{err.strerror or err}") from None
    finally:
        os.close(fd)
        os.unlink(probe)


def _plan(args) -> list[tuple[str, str, int, bool]]:
    """``(scenario, folder, seeds, robustness)`` per sweep, each checked (exit 2)."""
    from cbfrrt.experiments.bench.robustness import default_levels
    from cbfrrt.experiments.bench.sweep import check_size

    names = _names(args.scenarios)
    robust = _names(args.robustness_scenarios, mobile_only=True)
    runs = [(n, n, args.seeds, False) for n in names]
    runs += [(n, f"{n}-robustness", args.robustness_seeds, True) for n in robust]
    for n, _, seeds, rob in runs:
        check_size(1, len(default_levels(scenario.load(n))) if rob else 1, seeds)
    return runs


def run_campaign(args) -> int:
    from cbfrrt.experiments.bench.sweep import ray_session, run_sweep

    runs = _plan(args)
    report = Path(args.report)
    _check_report(report)
    t0 = time.perf_counter()
    with ray_session(args.ray, args.workers), \
            incremental_output_dir(args.out, "campaign") as root:
        for name, folder, seeds, rob in runs:
            if not args.quiet:
                print(f"campaign: {folder}, {seeds} seeds", file=sys.stderr, flush=True)
            run_sweep(argparse.Namespace(
                scenario=name, set=None, seeds=seeds, first_seed=args.first_seed,
                out=str(root / folder), workers=args.workers, ray=args.ray, execute=True,
                robustness=rob, levels=None, quiet=args.quiet))
        results = {folder: json.loads((root / folder / "results.json").read_text())
                   for _, folder, _, _ in runs}
    text = format_report(results, args, time.perf_counter() - t0)
    write_text_atomic(report, text)
    verdict = safety_verdict(results)
    mark_complete(EXIT_FAILED if verdict else EXIT_OK)  # the report is complete
    print(text)
    if not args.quiet:
        print(f"wrote {report}", file=sys.stderr)
    if verdict:
        raise RunFailed(f"campaign: {verdict} (see {report})")
    return EXIT_OK


def safety_verdict(results: dict) -> str | None:
    """``"2 of 9100 runs had a contact, ..."``, or ``None`` when every run is safe."""
    runs = contact = unstable = crashed = 0
    for res in results.values():
        for p in res["points"]:
            s = p["summary"]
            runs += s["n"] + s["errors"]
            contact += s.get("runs_with_collision") or 0
            unstable += s.get("unstable") or 0
            crashed += s["errors"]
    if not (contact or unstable or crashed):
        return None
    parts = [f"{contact} of {runs} runs had a contact"]
    parts += [f"{unstable} an unstable simulation"] if unstable else []
    parts += [f"{crashed} crashed"] if crashed else []
    return ", ".join(parts)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _num(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _row(label: str, s: dict) -> str:
    lo, hi = s["success_ci95"]
    cells = [label, str(s["n"]), f"{s['successes']}/{s['n']} ({_pct(s['success_rate'])})",
             f"[{_pct(lo)}, {_pct(hi)}]", str(s.get("runs_with_collision", "-")),
             measure_label(s.get("clearance_measures")),
             _num(s.get("min_clearance_m"), ".4f"), _num(s.get("min_robot_clearance_m"), ".4f"),
             str(s.get("mpc_infeasible_steps", "-")), str(s.get("runs_with_mpc_infeasible", "-")),
             str(s.get("mpc_fallbacks", "-")), str(s.get("runs_with_replans", "-")),
             str(s.get("unstable", "-")), str(s["errors"]), _num(s.get("job_wall_time_s"), ".0f")]
    return "| " + " | ".join(cells) + " |"


def measure_label(measures) -> str:
    """``planar`` or ``3-D`` (both if the runs differ): what the clearance columns measure."""
    labels = {"planar" if "planar" in m.lower() else "3-D" for m in measures or []}
    return ", ".join(sorted(labels, reverse=True)) or "-"


HEAD = ("| scenario | runs | success | 95% CI | runs with contact | measure | "
        "min clearance [m] | min robot-robot [m] | MPC infeasible steps | "
        "runs with infeasible | fallbacks | runs replanned | unstable | crashed | "
        "compute [s] |\n|" + "---|" * 15)
CLEARANCE = ("Clearances are measured in MuJoCo over every run, never the planner's barrier, "
             "and *measure* says which: `planar` (mobile robots) is the planar signed "
             "distance between the robot's footprint and an obstacle's (negative: how deep "
             "they overlap in the plane), `3-D` is MuJoCo's `mj_geomDistance` between "
             "a link and an obstacle (negative: penetration depth; arms, and mobile runs "
             "resumed from records written before the planar measure); min robot-robot is "
             "the same measure between two robots.")


def format_report(results: dict, args, wall_s: float) -> str:
    from cbfrrt.experiments.bench.report import machine_info

    m = machine_info()
    lines = [REPORT_TAG, "", "# Safety campaign", "",
             f"Generated by `{_command(args)}` (README, \"Safety campaign\"). Seeds from "
             f"{args.first_seed}; every run planned with CBF-RRT and executed in MuJoCo "
             "(no video). Success = planned, reached every goal, no contact; the 95% "
             f"interval is Wilson's. {CLEARANCE} "
             "MPC columns count control steps whose CBF-MPC QP was infeasible and the "
             "fallback filter steps that replaced them (mobile CBF-MPC scenarios only). "
             "Runs replanned: runs in which bounded waiting planned a stalled robot again "
             "(README, \"Bounded waiting\"). Compute is the sum of the jobs' wall times. "
             "Every run that is not a success is listed by seed at the end "
             "(`cbfrrt run SCENARIO --seed N` replays it).", "",
             f"Machine: {m['cpu_model']}, {m['cpu_count']} cores; this invocation took "
             f"{wall_s:.0f} s (finished jobs are resumed, not rerun).", "", HEAD]
    robust = {}
    for folder, res in results.items():
        points = res["points"]
        if res.get("robustness") is not None:
            robust[folder] = points
            continue
        lines.append(_row(f"`{folder}`", points[0]["summary"]))
    for folder, points in robust.items():
        lines += ["", f"## Robustness: `{folder.removesuffix('-robustness')}`", "",
                  "One perturbation per level, unknown to the planner (README, \"Robustness\").",
                  "", HEAD.replace("| scenario |", "| level |", 1)]
        lines += [_row(f"`{p['level']}`", p["summary"]) for p in points]
    return "\n".join(lines + _failures(results)) + "\n"


def _failures(results: dict) -> list[str]:
    """The runs that are not a success, by scenario (and level) and seed."""
    rows = []
    for folder, res in results.items():
        for p in res["points"]:
            level = p.get("level")
            label = f"`{folder}`" + (f" `{level}`" if level not in (None, "-") else "")
            s = p["summary"]
            listed = s.get("failures") or []
            rows += [f"| {label} | {f['seed']} | {f['why']} |" for f in listed]
            more = s["n"] - s["successes"] - len(listed)
            if more > 0:
                rows.append(f"| {label} | ... | {more} more (the first {len(listed)} listed) |")
    if not rows:
        return ["", "## Runs that are not a success", "", "None."]
    return ["", "## Runs that are not a success", "", "| scenario | seed | why |",
            "|---|---|---|", *rows]


def _command(args) -> str:
    parts = ["cbfrrt campaign", f"--seeds {args.seeds}",
             f"--robustness-seeds {args.robustness_seeds}"]
    if args.scenarios != ",".join(SCENARIOS):
        parts.append(f"--scenarios {args.scenarios}")
    if args.robustness_scenarios != ",".join(ROBUSTNESS):
        parts.append(f"--robustness-scenarios '{args.robustness_scenarios}'")
    if args.first_seed:
        parts.append(f"--first-seed {args.first_seed}")
    return " ".join(parts)

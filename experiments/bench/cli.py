"""The parsers of ``cbfrrt bench <subcommand>``, ``cbfrrt sweep`` and ``cbfrrt campaign``.

Every bench subcommand takes the shared options of :func:`shared_options` (``--seeds``,
``--first-seed``, ``--out``, ``--set``, ``--jobs``, ``--report``); one that does not apply
to a subcommand is refused with the reason (exit 2). ``cbfrrt bench SCENARIO ...``, the
form from before the subcommands, runs ``cbfrrt bench planner SCENARIO ...``.
"""

from __future__ import annotations

import argparse
import shlex
from collections.abc import Callable
from dataclasses import dataclass, field

from cbfrrt.experiments.errors import mark_complete
from cbfrrt.experiments.families.base import MAX_SEED

SHARED = ("seeds", "first_seed", "out", "set", "jobs", "report")
SERIAL = "the runs are timed one at a time: parallel jobs would compete for the cores"
MAX_SEEDS = 1_000_000  # seeds per scenario (or grid point) of one command


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def nonneg_int(text: str) -> int:
    """argparse type: a seed, an integer in ``0 .. MAX_SEED``; else a usage error (exit 2)."""
    value = _whole(text)
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be in 0..{MAX_SEED}, got {value}")
    return value


def pos_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    value = _whole(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def seed_count(text: str) -> int:
    """argparse type: a number of seeds, ``1 .. MAX_SEEDS``."""
    value = pos_int(text)
    if value > MAX_SEEDS:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_SEEDS:,}, got {value:,}")
    return value


def nonempty(text: str) -> str:
    """argparse type: a value that is not empty (``--out ''`` is an error, not the default)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must not be empty")
    return text


def seed_range_error(first: int, count: int) -> str | None:
    """Why seeds ``first .. first + count - 1`` are refused (past ``MAX_SEED``), or None."""
    if first + count - 1 > MAX_SEED:
        return f"--first-seed {first} with {count} seeds goes past the largest seed, {MAX_SEED}"
    return None


@dataclass
class Sub:
    """One bench subcommand: its help, its own arguments, the shared options' defaults and
    the shared options that do not apply to it (with the reason)."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: str  # "module:function", imported when the subcommand runs
    defaults: dict = field(default_factory=dict)
    not_for: dict = field(default_factory=dict)
    notes: dict = field(default_factory=dict)  # help of a shared option that means more here
    needs: str = ""  # what its scenarios must be (a key of NEEDS), checked before any work


def shared_options(defaults: dict, not_for: dict, notes: dict) -> argparse.ArgumentParser:
    """The options every bench subcommand shares, as an argparse parent (built per
    subcommand so that each shows its own defaults)."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("shared options")

    def helped(dest: str, text: str) -> str:
        if dest in not_for:
            return f"not for this subcommand: {not_for[dest]}"
        return notes.get(dest, text).format(default=defaults.get(dest))

    g.add_argument("--seeds", type=seed_count, default=None,
                   help=helped("seeds", "seeds per scenario (default {default})"))
    g.add_argument("--first-seed", type=nonneg_int, default=None,
                   help=helped("first_seed", "first seed (default {default})"))
    g.add_argument("--out", type=nonempty, default=None,
                   help=helped("out", "folder for results.json and results.md (an earlier "
                                      "bench output is replaced, nothing else)"))
    g.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help=helped("set", "override a scenario field, e.g. --set planner.k=2 "
                                      "(repeatable)"))
    g.add_argument("--jobs", type=pos_int, default=None,
                   help=helped("jobs", "worker processes (default {default})"))
    g.add_argument("--report", type=nonempty, default=None, metavar="FILE.md",
                   help=helped("report", "also rewrite this command's section of a Markdown "
                                         "file, e.g. docs/performance.md"))
    return p


# --------------------------------------------------------------------------- subcommands


def _planner_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenarios", nargs="*", default=["single-robot", "unicycle"],
                   help="scenario names or .toml files (default: single-robot unicycle)")
    p.add_argument("--execute", action="store_true",
                   help="also execute each seed's plan in MuJoCo (first configuration): "
                        "reached goal, collisions, clearances, MPC solve times")
    p.add_argument("--backends", type=nonempty, default="proxsuite,closed-form",
                   help="comma-separated QP configurations to compare")
    p.add_argument("--baselines", default="", metavar="P1,P2,...",
                   help="OMPL baselines on the same scenes and seeds: rrt, rrtconnect, "
                        "kinodynamic, or all (needs pip install .[baselines])")
    p.add_argument("--qp-instances", action=argparse.BooleanOptionalAction, default=True,
                   help="re-solve the QP instances of one plan per scenario with every "
                        "backend (default: on)")
    p.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True,
                   help="box plots (PNG) of plan time and tree size in --out (default: on)")


def _qp_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenarios", nargs="*", default=["single-robot", "unicycle"],
                   help="scenario names or .toml files (default: single-robot unicycle)")
    p.add_argument("--max-instances", type=pos_int, default=3000,
                   help="instances compared per scenario; more are subsampled evenly")


def _mpc_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=pos_int, default=1500,
                   help="control steps per run (dt 0.02 s; default 1500)")


def _multi_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenarios", nargs="*", default=["four-robots-mpc", "four-robots-moving"],
                   help="scenarios (default: four-robots-mpc four-robots-moving)")


def _loop_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default="single-robot",
                   help="scenario name or .toml file (default: single-robot)")
    p.add_argument("--repeats", type=int, default=3, choices=range(1, 21), metavar="R",
                   help="runs of each seed's closed loop, replay and rendering (1-20, "
                        "default 3)")


def _scale_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default="swarm-16",
                   help="scenario with a [[robot_groups]] table, whose first group's count "
                        "is set to each N (default: swarm-16)")
    p.add_argument("--n", default="4,8,16,32,64", metavar="N1,N2,...",
                   help="robot counts (default 4,8,16,32,64)")
    p.add_argument("--plan-only", action="store_true", help="plan only: no closed loop")


def _arm_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenarios", nargs="*", default=["two-link-arm", "baxter-4dof", "baxter-7dof"],
                   help="arm scenarios (default: two-link-arm baxter-4dof baxter-7dof)")


def _revision_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenarios", nargs="*", default=["unicycle", "unicycle-moving", "single-robot"],
                   help="scenarios (default: unicycle unicycle-moving single-robot; the first "
                        "robot of each is planned)")
    p.add_argument("--baseline", default="31fe678",
                   help="git revision whose planning/ is 'before' ('none': skip; default "
                        "31fe678, the last commit before the fast paths)")
    p.add_argument("--with-reference", action="store_true",
                   help="also run compiled=False (the numpy reference; slow)")
    p.add_argument("--chunk", type=pos_int, default=5, help="seeds per turn (default 5)")


def _no_args(p: argparse.ArgumentParser) -> None:
    pass


NO_SEEDS = "it has no random seeds"
SUBCOMMANDS: dict[str, Sub] = {
    "planner": Sub("CBF-RRT (QP configurations, OMPL baselines) over many seeds, plan only",
                   _planner_args, "cbfrrt.experiments.bench.planner:run_bench",
                   {"seeds": 20, "first_seed": 0, "jobs": 1}, {"jobs": SERIAL}),
    "qp": Sub("the QP backends on the recorded QPs of CBF-RRT plans", _qp_args,
              "cbfrrt.experiments.bench.qp:run_qp", {"seeds": 1, "first_seed": 0, "jobs": 1},
              {"jobs": SERIAL}),
    "mpc": Sub("CBF-MPC solve times in closed loop on a point-robot model", _mpc_args,
               "cbfrrt.experiments.bench.mpc:run", {"jobs": 1},
               {"seeds": NO_SEEDS, "first_seed": NO_SEEDS, "jobs": SERIAL,
                "set": "it uses no scenario file"}),
    "multi": Sub("multi-robot scenarios planned and executed over many seeds", _multi_args,
                 "cbfrrt.experiments.bench.multi:run", {"seeds": 100, "first_seed": 0, "jobs": 1},
                 needs="multi"),
    "loop": Sub("closed-loop speed without rendering, the physics alone, video frame rate",
                _loop_args, "cbfrrt.experiments.bench.loop:run",
                {"seeds": 5, "first_seed": 0, "jobs": 1}, {"jobs": SERIAL}, needs="mobile"),
    "scale": Sub("one formation at a list of robot counts: plan time, closed loop and "
                 "physics alone, safety, deadlocks, fitted exponents", _scale_args,
                 "cbfrrt.experiments.bench.scale:run", {"seeds": 1, "first_seed": 0, "jobs": 1},
                 {"jobs": SERIAL}, needs="formation"),
    "arm": Sub("arm scenarios: success, plan times, IK time, clearance", _arm_args,
               "cbfrrt.experiments.bench.arm:run", {"seeds": 20, "first_seed": 0, "jobs": 1},
               {"jobs": SERIAL}, needs="arm"),
    "revision": Sub("the planner of a git revision against the working tree: times and "
                    "trees", _revision_args, "cbfrrt.experiments.bench.revision:run",
                    {"first_seed": 0, "jobs": 1}, {"jobs": SERIAL}, needs="mobile"),
    "pictures": Sub("regenerate the pictures of the outputs in docs/outputs.md (docs/outputs/)",
                    _no_args, "cbfrrt.experiments.bench.pictures:run",
                    {"jobs": 1, "out": "docs/outputs"},
                    {k: "it runs seed 0 of two fixed scenarios" for k in
                     ("seeds", "first_seed", "set", "report", "jobs")},
                    {"out": "folder of the pictures, PNG files replaced one by one "
                            "(default {default})"}),
}
SUBCOMMANDS["revision"].defaults["seeds"] = None  # per scenario: revision.SEEDS
# What a subcommand's scenarios must be: (the words of the error, the test).
NEEDS: dict[str, tuple[str, Callable]] = {
    "mobile": ("mobile robots", lambda scn: scn.type == "mobile"),
    "multi": ("two or more mobile robots",
              lambda scn: scn.type == "mobile" and len(scn.robots) >= 2),
    "arm": ("an arm scenario", lambda scn: scn.type == "arm"),
    "formation": ("a mobile scenario with [[robot_groups]]",
                  lambda scn: scn.type == "mobile" and bool(scn.robot_groups)),
}


def bench_parser(parser_class=argparse.ArgumentParser):
    """The parser of ``cbfrrt bench``'s own arguments; also the subparsers by name."""
    ap = parser_class(prog="cbfrrt bench", description="Benchmarks. Each subcommand "
                      "prints what it measured; --out keeps it, --report rewrites its "
                      "section of a Markdown file (docs/performance.md). `cbfrrt bench "
                      "SCENARIO ...` is `cbfrrt bench planner SCENARIO ...`.",
                      epilog="exit codes: as for cbfrrt (cbfrrt --help); 2 for bad input, "
                             "before any work")
    sub = ap.add_subparsers(dest="subcommand", metavar="SUBCOMMAND", required=True)
    subs = {}
    for name, spec in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=spec.help, description=spec.help,
                           parents=[shared_options(spec.defaults, spec.not_for, spec.notes)])
        spec.add_arguments(p)
        subs[name] = p
    return ap, subs


def resolve_shared(args, subs) -> None:
    """Fill in the subcommand's defaults; refuse a shared option that does not apply."""
    spec = SUBCOMMANDS[args.subcommand]
    for dest in SHARED:
        value = getattr(args, dest)
        if dest in spec.not_for and value is not None and not (dest == "jobs" and value == 1):
            flag = "--" + dest.replace("_", "-")
            subs[args.subcommand].error(f"{flag} does not apply: {spec.not_for[dest]}")
        if value is None:
            setattr(args, dest, spec.defaults.get(dest))
    if args.seeds is not None and args.first_seed is not None:
        if (why := seed_range_error(args.first_seed, args.seeds)) is not None:
            subs[args.subcommand].error(why)


def command_line(argv: list[str]) -> str:
    """``cbfrrt bench ...`` as typed, without ``--out`` and ``--report`` (the key of the
    command's section in a report)."""
    kept, skip = [], False
    for tok in argv:
        if skip:
            skip = False
            continue
        if tok in ("--out", "--report"):
            skip = True
            continue
        if tok.startswith(("--out=", "--report=")):
            continue
        kept.append(tok)
    return "cbfrrt bench " + shlex.join(kept)


class ParseBench(argparse.Action):
    """Parses everything after ``bench`` with :func:`bench_parser` into the namespace."""

    def __call__(self, parser, namespace, values, option_string=None):
        argv = list(values)
        legacy = bool(argv) and argv[0] not in SUBCOMMANDS and argv[0] not in ("-h", "--help")
        if legacy:
            argv = ["planner", *argv]
        ap, subs = bench_parser(type(parser))
        args = ap.parse_args(argv)
        resolve_shared(args, subs)
        args.command_line = command_line(argv)
        vars(namespace).update(vars(args))
        namespace.func = run_bench_command


def _kind(scn) -> str:
    if scn.type != "mobile":
        return f"is an {scn.type} scenario"
    n = len(scn.robots)
    return f"has {n} mobile robot{'s' if n != 1 else ''}"


def check_scenarios(args) -> None:
    """Each scenario is of the kind the subcommand needs (:data:`NEEDS`): else one line,
    exit 2, before any work."""
    need = SUBCOMMANDS[args.subcommand].needs
    if not need:
        return
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.errors import InputError

    what, fits = NEEDS[need]
    names = args.scenarios if hasattr(args, "scenarios") else [args.scenario]
    overrides = scenario.parse_overrides(args.set)
    for name in names:
        scn = scenario.load(name, overrides)
        if not fits(scn):
            raise InputError(f"cbfrrt bench {args.subcommand} needs {what}: {name} {_kind(scn)}")


def run_bench_command(args) -> int:
    import importlib

    check_scenarios(args)
    module, func = SUBCOMMANDS[args.subcommand].run.split(":")
    return getattr(importlib.import_module(module), func)(args)


# --------------------------------------------------------------------------- top level


def _run_sweep(args) -> int:
    from cbfrrt.experiments.bench.sweep import run_sweep

    _check_seed_range(args.first_seed, args.seeds, "sweep")
    return mark_complete(run_sweep(args))  # results written: a later signal keeps them


def _run_campaign(args) -> int:
    from cbfrrt.experiments.bench.campaign import run_campaign

    _check_seed_range(args.first_seed, max(args.seeds, args.robustness_seeds), "campaign")
    return run_campaign(args)


def _check_seed_range(first: int, count: int, command: str) -> None:
    from cbfrrt.experiments.errors import InputError

    if (why := seed_range_error(first, count)) is not None:
        raise InputError(f"cbfrrt {command}: {why}")


def add_commands(sub) -> None:
    """``bench``, ``sweep`` and ``campaign`` on the ``cbfrrt`` subparsers ``sub``."""
    b = sub.add_parser("bench", help="benchmarks: " + ", ".join(SUBCOMMANDS)
                       + " (cbfrrt bench --help)", add_help=False, prefix_chars="\0")
    # bench reads its own arguments (bench_parser), so that the form from before the
    # subcommands, `cbfrrt bench SCENARIO ...`, still reaches `bench planner`
    b.add_argument("argv", nargs="*", action=ParseBench, help=argparse.SUPPRESS)
    _add_sweep(sub)
    _add_campaign(sub)


def _add_sweep(sub) -> None:
    sw = sub.add_parser("sweep", help="a parameter grid times seeds, on a process pool or Ray")
    sw.add_argument("scenario", help="scenario name or path to a .toml file")
    sw.add_argument("--set", action="append", metavar="KEY=V1[,V2...]",
                    help="a grid axis (comma-separated values) or a fixed override (repeatable)")
    sw.add_argument("--seeds", type=seed_count, default=20,
                    help="seeds per grid point (default 20)")
    sw.add_argument("--first-seed", type=nonneg_int, default=0)
    sw.add_argument("--out", type=nonempty, default=None,
                    help="folder (default runs/sweep/<scenario>)")
    sw.add_argument("--jobs", "--workers", dest="workers", type=pos_int, default=None,
                    help="parallel workers (default: os.cpu_count())")
    sw.add_argument("--ray", type=nonempty, default=None, metavar="ADDRESS|local",
                    help="run the jobs as Ray tasks on a cluster, or on a local instance")
    sw.add_argument("--execute", action="store_true",
                    help="also execute each plan in MuJoCo (no video, no recording)")
    sw.add_argument("--robustness", action="store_true",
                    help="execute under the default perturbation levels (implies --execute)")
    sw.add_argument("--levels", type=nonempty, default=None, metavar="L1,L2,...",
                    help="robustness levels, e.g. nominal,mass-1.3,noise-0.05 (implies "
                         "--robustness)")
    sw.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sw.set_defaults(func=_run_sweep)


def _add_campaign(sub) -> None:
    from cbfrrt.experiments.bench.campaign import COMMAND, EXIT_CODES, ROBUSTNESS, SCENARIOS

    c = sub.add_parser("campaign", help="safety campaign: every campaign scenario executed "
                                        "over many seeds, the robustness levels, one report",
                       description=f"Regenerates docs/campaign.md: {COMMAND}",
                       epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("--scenarios", type=nonempty, default=",".join(SCENARIOS),
                   help="comma-separated scenarios (default: %(default)s)")
    c.add_argument("--robustness-scenarios", default=",".join(ROBUSTNESS),
                   help="executed under every robustness level, '' for none (default: "
                        "%(default)s)")
    c.add_argument("--seeds", type=seed_count, default=1000, help="seeds per scenario")
    c.add_argument("--robustness-seeds", type=seed_count, default=100,
                   help="seeds per robustness level")
    c.add_argument("--first-seed", type=nonneg_int, default=0)
    c.add_argument("--out", type=nonempty, default="runs/campaign",
                   help="folder of the sweeps (resumable)")
    c.add_argument("--report", type=nonempty, default="docs/campaign.md",
                   help="the Markdown report")
    c.add_argument("--jobs", "--workers", dest="workers", type=pos_int, default=None,
                   help="parallel workers (default: os.cpu_count())")
    c.add_argument("--ray", type=nonempty, default=None, metavar="ADDRESS|local",
                   help="run on Ray")
    c.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    c.set_defaults(func=_run_campaign)

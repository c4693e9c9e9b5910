"""Command line: ``cbfrrt run | list | bench | sweep``.

Exit codes: 0 success; 1 no path within the budget, or a failed run; 2 bad input
(malformed scenario, unknown name, unsafe start or goal, bad flags); 3 no OpenGL
backend for a requested video.  Errors are one line on stderr; set
``CBFRRT_DEBUG=1`` to see the traceback of an internal error.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from experiments.errors import EXIT_BAD_INPUT, EXIT_FAILED, CbfrrtError, InputError

DEFAULT_SCENARIO = "four-robots-moving"


def _parse_set(items: list[str]) -> dict:
    """``--set planner.k=2`` pairs; values parsed as TOML scalars."""
    import tomllib

    out = {}
    for item in items or []:
        if "=" not in item:
            raise InputError(f"--set {item!r}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value
    return out


def _cmd_run(args) -> int:
    from experiments import scenario
    from experiments.run import RunOptions, run_mobile

    scn = scenario.load(args.scenario, _parse_set(args.set))
    opts = RunOptions(seed=args.seed, out=Path(args.out) if args.out else None,
                      plan_only=args.plan_only, video=not args.no_video,
                      recording=not args.no_recording, quiet=args.quiet)
    if getattr(scn, "type", "mobile") == "arm":
        from experiments.arm_run import run_arm

        return run_arm(scn, opts)
    return run_mobile(scn, opts)


def _cmd_list(args) -> int:
    from experiments import scenario

    names = scenario.available()
    width = max(map(len, names), default=0)
    for name in names:
        scn = scenario.load(name)
        print(f"{name:{width}s}  {scn.description}")
    return 0


def _cmd_bench(args) -> int:
    from experiments.bench import run_bench

    return run_bench(args)


def _cmd_sweep(args) -> int:
    from experiments.sweep import run_sweep

    return run_sweep(args)


def _nonneg_int(text: str) -> int:
    """argparse type: an integer >= 0 (seeds); anything else is a usage error (exit 2)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _pos_int(text: str) -> int:
    value = _nonneg_int(text)
    if value == 0:
        raise argparse.ArgumentTypeError("must be >= 1, got 0")
    return value


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cbfrrt", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="plan (and execute) a scenario, write results")
    r.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=f"scenario name or path to a .toml file (default: {DEFAULT_SCENARIO})")
    r.add_argument("--seed", type=_nonneg_int, default=None, help="random seed (default: the file's)")
    r.add_argument("--out", default=None, help="output folder (default: runs/<scenario>/seed-<N>)")
    r.add_argument("--plan-only", action="store_true", help="plan, do not execute in MuJoCo")
    r.add_argument("--no-video", action="store_true", help="do not render video.mp4")
    r.add_argument("--no-recording", action="store_true", help="do not write recording.rrd")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario field, e.g. --set planner.k=2 (repeatable)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress messages")
    r.set_defaults(func=_cmd_run)

    ls = sub.add_parser("list", help="list the bundled scenarios")
    ls.set_defaults(func=_cmd_list)

    b = sub.add_parser("bench", help="benchmark planners over many seeds")
    b.add_argument("scenarios", nargs="*", default=["single-robot", "unicycle"])
    b.add_argument("--seeds", type=_pos_int, default=20, help="number of seeds per scenario")
    b.add_argument("--first-seed", type=_nonneg_int, default=0)
    b.add_argument("--out", default=None, help="folder for results.json and results.md")
    b.add_argument("--set", action="append", metavar="KEY=VALUE")
    b.add_argument("--execute", action="store_true",
                   help="also execute each seed's plan in MuJoCo (first configuration): "
                        "reached goal, collisions, clearances, MPC solve times")
    b.add_argument("--backends", default="proxsuite,closed-form",
                   help="comma-separated QP configurations to compare")
    b.add_argument("--baselines", default="", metavar="P1,P2,...",
                   help="OMPL baselines on the same scenes and seeds: rrt, rrtconnect, "
                        "kinodynamic, or all (needs pip install .[baselines])")
    b.add_argument("--qp-instances", action=argparse.BooleanOptionalAction, default=True,
                   help="re-solve the QP instances of one plan per scenario with every "
                        "backend (default: on)")
    b.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True,
                   help="box plots (PNG) of plan time and tree size in --out (default: on)")
    b.set_defaults(func=_cmd_bench)

    sw = sub.add_parser("sweep", help="a parameter grid times seeds, on a process pool or Ray")
    sw.add_argument("scenario", help="scenario name or path to a .toml file")
    sw.add_argument("--set", action="append", metavar="KEY=V1[,V2...]",
                    help="a grid axis (comma-separated values) or a fixed override (repeatable)")
    sw.add_argument("--seeds", type=_pos_int, default=20, help="seeds per grid point (default 20)")
    sw.add_argument("--first-seed", type=_nonneg_int, default=0)
    sw.add_argument("--out", default=None, help="folder (default runs/sweep/<scenario>)")
    sw.add_argument("--workers", type=_pos_int, default=None,
                    help="parallel workers (default: os.cpu_count())")
    sw.add_argument("--ray", default=None, metavar="ADDRESS|local",
                    help="run the jobs as Ray tasks on a cluster, or on a local instance")
    sw.add_argument("--execute", action="store_true",
                    help="also execute each plan in MuJoCo (no video, no recording)")
    sw.add_argument("--robustness", action="store_true",
                    help="execute under the default perturbation levels (implies --execute)")
    sw.add_argument("--levels", default=None, metavar="L1,L2,...",
                    help="robustness levels, e.g. nominal,mass-1.3,noise-0.05 (implies "
                         "--robustness)")
    sw.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sw.set_defaults(func=_cmd_sweep)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except CbfrrtError as err:
        print(f"cbfrrt: error: {err}", file=sys.stderr)
        return err.exit_code if err.exit_code else EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("cbfrrt: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # never a traceback for the user
        if os.environ.get("CBFRRT_DEBUG"):
            raise
        print(f"cbfrrt: internal error: {type(err).__name__}: {err} "
              "(set CBFRRT_DEBUG=1 for the traceback)", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())

"""Command line: ``cbfrrt run | list | bench | sweep | view``."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import warnings
from pathlib import Path

from experiments.bench.cli import add_commands, nonneg_int
from experiments.errors import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_SIGNAL_BASE,
    STOP_SIGNALS,
    CbfrrtError,
    Interrupted,
    RendererUnavailable,
)

DEFAULT_SCENARIO = "four-robots-moving"
DESCRIPTION = "CBF-RRT motion planning with CBF-MPC tracking, simulated in MuJoCo."
EXIT_CODES = """\
exit codes:
  0    success
  1    no path within the budget, a run that failed (contact, instability, IK), a crashed
       sweep job, or an output that could not be written (disk full, file-size limit)
  2    bad input: malformed scenario, unknown name, unsafe start or goal, bad flags, or an
       --out that would replace something that is not an earlier cbfrrt output
  3    a video was asked for and no OpenGL backend works (try MUJOCO_GL=egl or osmesa)
  4    cbfrrt view: no display to open the Rerun viewer on (DISPLAY, WAYLAND_DISPLAY unset)
  129  stopped by SIGHUP; 130 by SIGINT (Ctrl-C); 143 by SIGTERM (nothing half-written
       is left behind)

Errors are one line on stderr; CBFRRT_DEBUG=1 shows the traceback of an internal error."""
# MUJOCO_GL values mujoco accepts on Linux ("disable" turns rendering off)
GL_BACKENDS = ("egl", "osmesa", "glfw", "glx", "enable", "enabled", "on", "true", "1", "")
GL_DISABLED = ("disable", "disabled", "off", "false", "0")


def _cmd_run(args) -> int:
    from experiments import scenario
    from experiments.families.base import RunOptions
    from experiments.runs.run import run

    scn = scenario.load(args.scenario, scenario.parse_overrides(args.set))
    opts = RunOptions(seed=args.seed, out=Path(args.out) if args.out else None,
                      plan_only=args.plan_only, video=not args.no_video,
                      recording=not args.no_recording, quiet=args.quiet)
    return run(scn, opts)


def _cmd_list(args) -> int:
    from experiments import scenario

    names = scenario.available()
    width = max(map(len, names), default=0)
    for name in names:
        scn = scenario.load(name)
        print(f"{name:{width}s}  {scn.description}")
    return 0


def _cmd_view(args) -> int:
    from experiments.view import cmd_view

    return cmd_view(args)


def _version() -> str:
    from importlib import metadata

    try:
        return f"cbfrrt {metadata.version('cbfrrt')}"
    except metadata.PackageNotFoundError:
        return "cbfrrt (not installed)"


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (exit 2), pointing at ``--help`` instead of printing usage."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {_one_line(message)} "
                                  f"(see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="cbfrrt", description=DESCRIPTION, epilog=EXIT_CODES,
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", action="version", version=_version())
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="plan (and execute) a scenario, write results")
    r.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=f"scenario name or path to a .toml file (default: {DEFAULT_SCENARIO})")
    r.add_argument("--seed", type=nonneg_int, default=None, help="random seed (default: the file's)")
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

    add_commands(sub)  # bench, sweep, campaign

    v = sub.add_parser("view", help="open a run's recording.rrd in the Rerun viewer")
    v.add_argument("run_dir", help="a run folder (or a .rrd file)")
    v.set_defaults(func=_cmd_view)
    return ap


def _one_line(text) -> str:
    return " ".join(str(text).split())


def _needs_video(args) -> bool:
    return args.command == "run" and not (args.no_video or args.plan_only)


def _check_gl(args) -> None:
    """An unknown ``MUJOCO_GL`` stops a run that renders (exit 3, before any work); any
    other command runs with rendering disabled (mujoco refuses to import otherwise)."""
    value = os.environ.get("MUJOCO_GL")
    if value is None or value.lower().strip() in GL_BACKENDS + GL_DISABLED:
        return
    if _needs_video(args):
        raise RendererUnavailable(f"MUJOCO_GL={value!r} is not an OpenGL backend mujoco knows "
                             "(egl, osmesa, glfw, glx); set one or use --no-video")
    os.environ["MUJOCO_GL"] = "disable"


_received = STOP_SIGNALS  # the signal that stopped this process, once one has
_raised: list[bool] = []  # Interrupted has been raised (cleanup then runs undisturbed)
_NATIVE = (os.sep + "llvmlite" + os.sep,)  # code that C calls back into (numba's cache)


def _in_native_callback(frame) -> bool:
    """Whether Python code is running inside a C callback (an exception raised there is
    lost and can crash its caller: llvmlite's object cache segfaulted on one)."""
    while frame is not None:
        if any(part in frame.f_code.co_filename for part in _NATIVE):
            return True
        frame = frame.f_back
    return False


def _raise_when_safe(frame) -> None:
    if _raised:
        return
    if _in_native_callback(frame):
        signal.setitimer(signal.ITIMER_REAL, 0.02)  # SIGALRM: try again shortly
        return
    _raised.append(True)
    raise Interrupted(_received[0])


def _install_signal_handlers() -> None:
    """INT, TERM and HUP raise :class:`Interrupted` once (cleanup then runs undisturbed),
    outside C callbacks; SIGXFSZ is ignored so that a file-size limit is a failed write,
    not a killed process."""
    def handler(signum, frame):
        if not _received:
            _received.append(signum)
        _raise_when_safe(frame)

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)
    signal.signal(signal.SIGALRM, lambda signum, frame: _raise_when_safe(frame))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"cbfrrt: warning: {_one_line(message)}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    _install_signal_handlers()
    warnings.showwarning = _show_warning
    os.environ.setdefault("RUST_LOG", "off")  # Rerun's own log lines; errors still raise
    try:
        _check_gl(args)
        code = args.func(args)
        if _received:  # the Interrupted raised for it was swallowed somewhere
            raise Interrupted(_received[0])
        return code
    except CbfrrtError as err:
        print(f"cbfrrt: error: {_one_line(err)}", file=sys.stderr)
        return err.exit_code if err.exit_code else EXIT_BAD_INPUT
    except BaseException as err:
        if _received or isinstance(err, KeyboardInterrupt):
            # a signal may also surface as another exception (an import it cut short)
            signum = _received[0] if _received else signal.SIGINT
            print(f"cbfrrt: stopped by {signal.Signals(signum).name}", file=sys.stderr)
            return EXIT_SIGNAL_BASE + signum
        if not isinstance(err, Exception):
            raise  # SystemExit
        if isinstance(err, RecursionError):
            print("cbfrrt: error: input nested too deeply", file=sys.stderr)
            return EXIT_BAD_INPUT
        if os.environ.get("CBFRRT_DEBUG"):
            raise
        print(f"cbfrrt: internal error: {type(err).__name__}: {_one_line(err)} "
              "(set CBFRRT_DEBUG=1 for the traceback)", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())

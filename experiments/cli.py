"""Command line: ``cbfrrt run | list | bench | sweep | view``."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import warnings
from pathlib import Path

from cbfrrt.experiments.bench.cli import add_commands, nonempty, nonneg_int
from cbfrrt.experiments.errors import (
    COMPLETED,
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_SIGNAL_BASE,
    STOP_SIGNALS,
    CbfrrtError,
    Interrupted,
    RendererUnavailable,
)
from cbfrrt.sim.gl import gl_backend, has_display

DEFAULT_SCENARIO = "four-robots-moving"
DESCRIPTION = "CBF-RRT motion planning with CBF-MPC tracking, simulated in MuJoCo."
EXIT_CODES = """\
exit codes (every command; README "Exit codes" has the details):
  0    success (a stdout closed early, `cbfrrt list | head -1`, changes no exit code;
       nor does a stop signal that arrives once the output is complete)
  1    no path within the budget, a run that failed (contact, instability, IK), a crashed
       sweep job, a campaign run with contact, or an output that could not be written
  2    bad input: malformed scenario, unknown name, unsafe start or goal, bad flags, a
       scenario of the wrong kind for a bench, or an --out that would replace something
       that is not an earlier cbfrrt output
  3    a video was asked for and no OpenGL backend works (MUJOCO_GL unknown, or glfw/glx
       without a display: use MUJOCO_GL=egl or osmesa, or --no-video)
  4    cbfrrt view: no display to open the Rerun viewer on (DISPLAY, WAYLAND_DISPLAY unset)
  129  stopped by SIGHUP; 130 by SIGINT (Ctrl-C); 143 by SIGTERM: the first signal gives
       both the message and the code (nothing half-written is left behind)

Errors are one line on stderr; CBFRRT_DEBUG=1 shows the traceback of an internal error.
A bare scenario name (no '/', not ending in .toml) is a bundled scenario, even if a file
or folder of that name is in the current folder; give a path (./NAME.toml) for a file."""
RENDERING_BENCHES = ("loop", "pictures")  # bench subcommands that render frames


def _cmd_run(args) -> int:
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.families.base import RunOptions
    from cbfrrt.experiments.run import run

    scn = scenario.load(args.scenario, scenario.parse_overrides(args.set))
    opts = RunOptions(seed=args.seed, out=Path(args.out) if args.out else None,
                      plan_only=args.plan_only, video=not args.no_video,
                      recording=not args.no_recording, quiet=args.quiet)
    return run(scn, opts)


def _cmd_list(args) -> int:
    from cbfrrt.experiments import scenario

    names = scenario.available()
    width = max(map(len, names), default=0)
    for name in names:
        scn = scenario.load(name)
        print(f"{name:{width}s}  {scn.description}", flush=True)
    return 0


def _cmd_view(args) -> int:
    from cbfrrt.experiments.view import cmd_view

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
                   help="a bundled scenario's name (cbfrrt list), or a path to a .toml file "
                        "(with a '/' or ending in .toml; a bare name is always the bundled "
                        f"scenario) (default: {DEFAULT_SCENARIO})")
    r.add_argument("--seed", type=nonneg_int, default=None, help="random seed (default: the file's)")
    r.add_argument("--out", type=nonempty, default=None,
                   help="output folder (default: runs/<scenario>/seed-<N>)")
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


def _renders(args) -> bool:
    """Whether the command renders frames (a run's video, bench loop and pictures)."""
    if args.command == "run":
        return not (args.no_video or args.plan_only)
    return args.command == "bench" and args.subcommand in RENDERING_BENCHES


def _check_gl(args) -> None:
    """Set ``MUJOCO_GL`` before mujoco is imported. A command that renders nothing gets
    'disable' (no GL library, no context: nothing can abort at exit); one that renders
    gets the normalised backend ('disable': the renderer binds EGL or OSMesa itself), and
    an unknown one, or glfw without a display, stops it before any work (exit 3)."""
    value = os.environ.get("MUJOCO_GL")
    backend = gl_backend(value)
    if not _renders(args):
        os.environ["MUJOCO_GL"] = "disable"
        return
    if backend is None:
        raise RendererUnavailable(f"MUJOCO_GL={value!r} is not an OpenGL backend mujoco "
                                  "knows (egl, osmesa, glfw); set MUJOCO_GL=egl or use --no-video")
    if backend == "glfw" and not has_display():
        raise RendererUnavailable(f"MUJOCO_GL={value.strip()} needs a display (DISPLAY and "
                                  "WAYLAND_DISPLAY are unset); set MUJOCO_GL=egl or osmesa, "
                                  "or use --no-video")
    os.environ["MUJOCO_GL"] = backend


_received = STOP_SIGNALS  # the signal that stopped this process, once one has
_raised: list[bool] = []  # Interrupted has been raised (cleanup then runs undisturbed)
_late: list[int] = []  # signals that arrived once the output was complete (ignored)
_alarm: list[bool] = []  # an ITIMER_REAL of ours is (or was) pending
_NATIVE = (os.sep + "llvmlite" + os.sep,)  # code that C calls back into (numba's cache)
_STOPS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _in_native_callback(frame) -> bool:
    """Whether Python code is running inside a C callback (an exception raised there is
    lost and can crash its caller: llvmlite's object cache segfaulted on one)."""
    while frame is not None:
        if any(part in frame.f_code.co_filename for part in _NATIVE):
            return True
        frame = frame.f_back
    return False


def _raise_when_safe(frame) -> None:
    if _raised or COMPLETED:
        return
    if _in_native_callback(frame):
        signal.setitimer(signal.ITIMER_REAL, 0.02)  # SIGALRM: try again shortly
        _alarm.append(True)
        return
    _raised.append(True)
    raise Interrupted(_received[0])


def _handler(signum, frame) -> None:
    """The first stop signal raises :class:`Interrupted` (once); a later one changes
    nothing, so the message and the exit code both name the first; once the output is
    complete a signal is only noted."""
    if COMPLETED and not _received:
        _late.append(signum)
        return
    if not _received:
        _received.append(signum)
    _raise_when_safe(frame)


def _install_signal_handlers() -> dict:
    """INT, TERM and HUP: :func:`_handler`; SIGXFSZ is ignored so that a file-size limit
    is a failed write, not a killed process. Returns the handlers it replaced."""
    for state in (_received, _raised, _late, _alarm, COMPLETED):
        state.clear()  # a fresh start for each in-process call
    previous = {sig: signal.getsignal(sig) for sig in (*_STOPS, signal.SIGALRM, signal.SIGXFSZ)}
    for sig in _STOPS:
        signal.signal(sig, _handler)
    signal.signal(signal.SIGALRM, lambda signum, frame: _raise_when_safe(frame))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    return previous


def _settle_signals(previous: dict | None) -> None:
    """The outcome is decided: as a program, ignore later stop signals (Python restores
    the default action while it shuts down, and a signal then killed the process with a
    code that disagreed with the line printed); in-process, restore ``previous``."""
    if _alarm:
        signal.setitimer(signal.ITIMER_REAL, 0)
    if previous is None:
        for sig in (*_STOPS, signal.SIGALRM):
            signal.signal(sig, signal.SIG_IGN)
        return
    for sig, handler in previous.items():
        signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


class _QuietPipe:
    """A standard stream that outlives its reader (``cbfrrt list | head -1``): on EPIPE
    its file descriptor is pointed at /dev/null and the command carries on, its exit code
    unchanged (what was not read is dropped)."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._drop()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._drop()

    def _drop(self) -> None:
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, self._stream.fileno())
            os.close(null)
        except (OSError, ValueError):
            pass

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _guard_streams() -> None:
    """stdout and stderr as :class:`_QuietPipe`, with characters the locale's encoding
    lacks escaped (``LC_ALL=C``) instead of failing."""
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        encoding = (getattr(stream, "encoding", None) or "").lower().replace("-", "")
        if encoding != "utf8" and hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
        setattr(sys, name, _QuietPipe(stream))


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"cbfrrt: warning: {_one_line(message)}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """The ``cbfrrt`` command; ``argv=None``: the program (``sys.argv``, signals settled
    and the streams guarded for the rest of the process), else an in-process call."""
    program = argv is None
    if program:
        _guard_streams()
    ap = build_parser()
    args = ap.parse_args(argv)
    previous = _install_signal_handlers()
    warnings.showwarning = _show_warning
    os.environ.setdefault("RUST_LOG", "off")  # Rerun's own log lines; errors still raise
    try:
        code = _run(args)
    finally:
        _settle_signals(None if program else previous)
    if program:
        sys.stdout.flush()  # a closed pipe is met here, not at exit (a traceback then)
    return code


def _run(args) -> int:
    """The command, its errors and stop signals as one line and an exit code."""
    try:
        _check_gl(args)
        code = args.func(args)
        if _received and not COMPLETED:  # the Interrupted raised for it was swallowed
            raise Interrupted(_received[0])
    except BaseException as err:  # noqa: BLE001 - every exit is one line and a code
        code = _exit_code(err)
    if _late or (_received and COMPLETED):
        name = signal.Signals((_received or _late)[0]).name
        print(f"cbfrrt: {name}: the output was already complete and is kept (exit {code})",
              file=sys.stderr)
    return code


def _exit_code(err: BaseException) -> int:
    if COMPLETED and isinstance(err, KeyboardInterrupt):
        return COMPLETED[-1]  # the result is complete: a signal does not change it
    if isinstance(err, CbfrrtError):
        print(f"cbfrrt: error: {_one_line(err)}", file=sys.stderr)
        return err.exit_code if err.exit_code else EXIT_BAD_INPUT
    if _received or isinstance(err, KeyboardInterrupt):
        # a signal may also surface as another exception (an import it cut short)
        signum = _received[0] if _received else signal.SIGINT
        print(f"cbfrrt: stopped by {signal.Signals(signum).name}", file=sys.stderr)
        return EXIT_SIGNAL_BASE + signum
    if not isinstance(err, Exception):
        raise err  # SystemExit
    if isinstance(err, RecursionError):
        print("cbfrrt: error: input nested too deeply", file=sys.stderr)
        return EXIT_BAD_INPUT
    if os.environ.get("CBFRRT_DEBUG"):
        raise err
    print(f"cbfrrt: internal error: {type(err).__name__}: {_one_line(err)} "
          "(set CBFRRT_DEBUG=1 for the traceback)", file=sys.stderr)
    return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())

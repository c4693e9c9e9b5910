"""Errors that the CLI turns into one line on stderr and a documented exit code."""

from __future__ import annotations

import signal

EXIT_OK = 0
EXIT_FAILED = 1  # no path within the budget, a run that failed (instability, IK), a failed write
EXIT_BAD_INPUT = 2  # malformed scenario, unknown name, unsafe start/goal, bad flags or --out
EXIT_NO_RENDERER = 3  # a video was asked for and no OpenGL backend works
EXIT_SIGNAL_BASE = 128  # interrupted by signal N: exit 128 + N (INT 130, TERM 143, HUP 129)


class CbfrrtError(Exception):
    """An error with an exit code; its message is one line for the user."""

    exit_code = EXIT_FAILED


class InputError(CbfrrtError, ValueError):
    """Bad input (exit 2); from Python, a ``ValueError``."""

    exit_code = EXIT_BAD_INPUT


class ArgumentError(InputError):
    """A bad value passed to a public function (a ``ValueError``; exit 2 in the CLI)."""


class ArgumentTypeError(CbfrrtError, TypeError):
    """A value of the wrong type passed to a public function (a ``TypeError``; exit 2)."""

    exit_code = EXIT_BAD_INPUT


class RunFailed(CbfrrtError):
    exit_code = EXIT_FAILED


class OutputWriteError(CbfrrtError):
    """The output could not be written (disk full, file-size limit, read-only)."""

    exit_code = EXIT_FAILED


class RendererUnavailable(CbfrrtError):
    exit_code = EXIT_NO_RENDERER


class Interrupted(KeyboardInterrupt):
    """A signal (INT, TERM, HUP) asked the process to stop; cleanup runs as for Ctrl-C."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def exit_code(self) -> int:
        return EXIT_SIGNAL_BASE + self.signum


# Signals that asked this process to stop (appended by the CLI's handler). An Interrupted
# raised by the handler can be swallowed (inside a finaliser or a C callback), so long work
# also checks this at the points where stopping is safe (before publishing an output).
STOP_SIGNALS: list[int] = []


# The exit code of a command whose output is complete (published), once it is: a stop
# signal after that no longer changes the outcome (the CLI says so and exits with it).
COMPLETED: list[int] = []


def mark_complete(code: int) -> int:
    """Record that the command's output is complete and its exit code is ``code``."""
    COMPLETED.append(int(code))
    return int(code)


def check_stop() -> None:
    """Raise :class:`Interrupted` if a stop signal has arrived."""
    if STOP_SIGNALS:
        raise Interrupted(STOP_SIGNALS[0])


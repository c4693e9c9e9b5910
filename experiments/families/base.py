"""The interface of a robot family, and what every run shares (options, progress lines).

A family serves one scenario ``type``. :func:`cbfrrt.experiments.run.run` drives it through
the pipeline: validate (checks against the robot model) -> plan -> execute (the closed
loop of :mod:`cbfrrt.sim.loop`) -> summary and artifacts.
"""

from __future__ import annotations

import numbers
import os
import secrets
import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

from cbfrrt.experiments.errors import ArgumentError, ArgumentTypeError

MAX_SEED = 2**63 - 1  # TOML's largest integer: the same bound in files, flags and Python
_FLAGS = ("plan_only", "video", "recording", "quiet")


def check_seed(seed, name: str = "seed") -> int:
    """``seed`` as an ``int`` in ``0 .. MAX_SEED``; a bool, a float, a string or a number
    out of range is a ``TypeError``/``ValueError`` naming ``name``."""
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise ArgumentTypeError(f"{name} must be a whole number (int), got "
                                f"{type(seed).__name__} {seed!r}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise ArgumentError(f"{name} must be in 0..{MAX_SEED} (2**63 - 1), got {int(seed)}")
    return int(seed)


def draw_seed() -> int:
    """A seed from the OS, for ``seed=None``: used and recorded like a given one."""
    return secrets.randbits(63)


@dataclass
class RunOptions:
    """How a run is made. Checked on construction and again by every entry point (a field
    set afterwards): a wrong type is a ``TypeError``, a bad value a ``ValueError``."""

    seed: int | None = None  # None: the scenario file's seed (run) or one drawn (plan)
    out: Path | None = None
    plan_only: bool = False
    video: bool = True
    recording: bool = True
    quiet: bool = False
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> RunOptions:
        if self.seed is not None:
            self.seed = check_seed(self.seed, "RunOptions.seed")
        if self.out is not None:
            if not isinstance(self.out, (str, os.PathLike)) or isinstance(
                    os.fspath(self.out), bytes):
                raise ArgumentTypeError(f"RunOptions.out must be a path (str or os.PathLike), "
                                        f"got {type(self.out).__name__}")
            if not os.fspath(self.out).strip():
                raise ArgumentError("RunOptions.out must not be empty (None: the default)")
            self.out = Path(self.out)
        for name in _FLAGS:
            if not isinstance(getattr(self, name), bool):
                raise ArgumentTypeError(f"RunOptions.{name} must be True or False, got "
                                        f"{getattr(self, name)!r}")
        if not isinstance(self.extra, dict):
            raise ArgumentTypeError(f"RunOptions.extra must be a dict, got "
                                    f"{type(self.extra).__name__}")
        return self


def check_options(opts, name: str = "opts") -> RunOptions:
    """``opts`` checked (``None``: the defaults); anything but a RunOptions is a TypeError."""
    if opts is None:
        return RunOptions()
    if not isinstance(opts, RunOptions):
        raise ArgumentTypeError(f"{name} must be a RunOptions, got {type(opts).__name__}")
    return opts.check()


def log(opts: RunOptions, msg: str) -> None:
    """A progress line on stderr (unless ``opts.quiet``)."""
    if not opts.quiet:
        print(msg, file=sys.stderr, flush=True)


def default_out(scenario_name: str, seed: int) -> Path:
    return Path("runs") / scenario_name / f"seed-{seed}"


def planner_stats(r) -> dict:
    """The planner's own figures for one :class:`cbfrrt.planning.rrt.PlanResult` (summary keys)."""
    st = r.stats
    return {
        "plan_success": r.success,
        "stop_reason": st.stop_reason,
        "plan_time_s": st.plan_time_s,
        "iterations": st.iterations,
        "tree_nodes": len(r.tree),
        "tree_subnodes": r.tree.n_subnodes,
        "edges_truncated": st.edges_truncated,
        "qp_solves": st.qp_solves,
        "qp_skipped": st.qp_skipped,
        "qp_infeasible": st.qp_infeasible,
        "qp_not_converged": st.qp_not_converged,
        "qp_time_s": st.qp_time_s,
    }


class Family(ABC):
    """One robot family. ``plan`` returns the family's own plan object, which the other
    methods take back; ``execute`` returns ``{"summary": ..., "trajectory": ...}``."""

    type: str  # the scenario files' ``type``
    schema: type  # the pydantic model of its scenario files
    joint_space: bool = False  # plans one arm in joint space (else robots in the plane)
    perturbable: bool = False  # takes robustness levels (bench.robustness.Perturbation)

    def check_scenario(self, scn, name: str = "scn") -> None:
        """A TypeError unless ``scn`` is a scenario of this family (``scenario.load``)."""
        if not isinstance(scn, self.schema):
            raise ArgumentTypeError(f"{name} must be a {self.type} scenario (from "
                                    f"experiments.scenario.load), got {type(scn).__name__}")

    def validate(self, scn) -> None:  # noqa: B027  (a family may have nothing to check)
        """Checks that need the robot model; a problem raises ValueError (one line)."""

    def plan(self, scn, seed: int | None = None, opts: RunOptions | None = None):
        """Plan ``scn`` from ``seed``, with progress lines; the arguments are checked first
        (the scenario's type, the seed, the options). ``seed=None`` draws one from the OS,
        logs it and records it as the plan's seed."""
        self.check_scenario(scn)
        opts = check_options(opts)
        if seed is None:
            seed = draw_seed()
            log(opts, f"seed {seed} (drawn from the OS: seed=None)")
        return self.make_plan(scn, check_seed(seed), opts)

    @abstractmethod
    def make_plan(self, scn, seed: int, opts: RunOptions):
        """Plan ``scn`` from a checked ``seed`` and options (called by :meth:`plan`)."""

    @abstractmethod
    def summary(self, plan) -> dict:
        """The planning part of ``summary.json``."""

    @abstractmethod
    def executable(self, plan) -> bool:
        """Whether there is anything to execute."""

    @abstractmethod
    def plan_figures(self, plan) -> dict:
        """One flat record of the plan for the benchmarks (sums over robots)."""

    @abstractmethod
    def execute(self, plan, od, opts: RunOptions, perturbation=None) -> dict:
        """Run the plan in MuJoCo; writes ``trajectory.npz`` (and the video) into ``od``.
        ``perturbation``: a robustness level, for a ``perturbable`` family only."""

    @abstractmethod
    def add_execution(self, summary: dict, plan, executed: dict) -> None:
        """Merge the execution's figures into ``summary`` (and decide ``success``)."""

    @abstractmethod
    def write_plan_files(self, od, plan) -> None:
        """``path.npz`` and ``tree.npz``."""

    @abstractmethod
    def plot(self, path, plan, executed: dict | None, title: str) -> None:
        """``plot.png``."""

    @abstractmethod
    def record(self, path, plan, executed: dict | None) -> None:
        """The Rerun recording."""

    @abstractmethod
    def failure(self, plan, summary: dict) -> str | None:
        """Why the run failed (the ``run failed: ...`` line), or ``None``."""

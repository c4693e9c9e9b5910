"""The interface of a robot family, and what every run shares (options, progress lines).

A family serves one scenario ``type``. :func:`experiments.runs.run.run` drives it through
the pipeline: validate (checks against the robot model) -> plan -> execute (the closed
loop of :mod:`sim.loop`) -> summary and artifacts.
"""

from __future__ import annotations

import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class RunOptions:
    seed: int | None = None
    out: Path | None = None
    plan_only: bool = False
    video: bool = True
    recording: bool = True
    quiet: bool = False
    extra: dict = field(default_factory=dict)


def log(opts: RunOptions, msg: str) -> None:
    """A progress line on stderr (unless ``opts.quiet``)."""
    if not opts.quiet:
        print(msg, file=sys.stderr, flush=True)


def default_out(scenario_name: str, seed: int) -> Path:
    return Path("runs") / scenario_name / f"seed-{seed}"


def planner_stats(r) -> dict:
    """The planner's own figures for one :class:`planning.rrt.PlanResult` (summary keys)."""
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
    perturbable: bool = False  # takes robustness levels (:class:`experiments.bench.robustness.Perturbation`)

    def validate(self, scn) -> None:  # noqa: B027  (a family may have nothing to check)
        """Checks that need the robot model; a problem raises ValueError (one line)."""

    @abstractmethod
    def plan(self, scn, seed: int, opts: RunOptions):
        """Plan ``scn`` from ``seed``, with progress lines."""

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

"""The closed loop every robot family runs: command, step the physics, watch, repeat.

The loop owns no robot: the family's controller sets the commands of each control
period and decides when to stop, monitors log the state after every step (clearance,
contacts: see :mod:`cbfrrt.sim.monitors`), and observers passed in (e.g. a video's frame
capture) run after the monitors, timed apart. No file I/O, logging or drawing here.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol


class Controller(Protocol):
    n_steps: int  # control periods to run at most (may grow while running)

    def command(self, k: int) -> None:
        """Set the commands for control period ``k`` (1, 2, ...)."""

    def after_step(self, k: int) -> bool:
        """React to the state after period ``k`` (monitors have logged it); True stops."""


class Monitor(Protocol):
    def observe(self, k: int) -> None:
        """Log the state after period ``k`` (0: the initial state)."""

    def trajectory(self, n: int) -> dict:
        """The first ``n`` logged states as arrays."""


@dataclass
class LoopResult:
    steps: int  # the last logged period (the trajectory has ``steps + 1`` rows)
    unstable: str | None  # why the physics diverged (that step is not logged)
    trajectory: dict  # every monitor's arrays
    wall_time_s: float  # the loop without the observers
    observer_time_s: float


def run(advance: Callable[[], str | None], controller: Controller,
        monitors: Sequence[Monitor] = (),
        observers: Sequence[Callable[[int], None]] = ()) -> LoopResult:
    """Run ``controller`` in closed loop.

    ``advance()`` steps the physics one control period and returns why it became
    unstable, or ``None``. Monitors and observers see period 0 (the initial state) first.
    """
    wall0 = time.perf_counter()
    for m in monitors:
        m.observe(0)
    obs_s = _notify(observers, 0)
    k = last = 0
    unstable = None
    while k < controller.n_steps:
        k += 1
        controller.command(k)
        unstable = advance()
        if unstable:
            break
        last = k
        for m in monitors:
            m.observe(k)
        stop = controller.after_step(k)
        obs_s += _notify(observers, k)
        if stop:
            break
    wall = time.perf_counter() - wall0 - obs_s
    traj: dict = {}
    for m in monitors:
        traj.update(m.trajectory(last + 1))
    return LoopResult(last, unstable, traj, wall, obs_s)


def _notify(observers, k: int) -> float:
    """Call every observer with ``k``; returns the time they took [s]."""
    if not observers:
        return 0.0
    t0 = time.perf_counter()
    for o in observers:
        o(k)
    return time.perf_counter() - t0

"""How the simulation moves an obstacle sphere: its offset from the starting centre as a
pure function of the simulation time ``t`` [s] (world frame, metres).

The motion models are the simulation's data: the planner sees a known sphere's constant
velocity (:class:`cbfrrt.planning.geometry.Sphere`) and nothing of a sphere it is not told
about; :func:`cbfrrt.sim.arm.scene.update_spheres` places the mocap bodies from these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ConstantVelocity:
    """``offset(t) = velocity * t``."""

    velocity: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "velocity", np.asarray(self.velocity, float))

    def offset(self, t: float) -> np.ndarray:
        return self.velocity * t


@dataclass(frozen=True)
class Sinusoid:
    """``offset(t) = amplitude * sin(2 pi frequency t + phase)``: along one line about the
    file's centre (``amplitude`` a 3-vector [m], ``frequency`` [Hz], ``phase`` [rad])."""

    amplitude: np.ndarray
    frequency: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "amplitude", np.asarray(self.amplitude, float))

    def offset(self, t: float) -> np.ndarray:
        return self.amplitude * math.sin(2.0 * math.pi * self.frequency * t + self.phase)


def _fold(x: float, bound: float) -> float:
    """Reflect ``x`` into ``[-bound, bound]`` (a triangle wave: the walk bounces off the
    walls of the cube)."""
    return bound - abs((x + bound) % (4.0 * bound) - 2.0 * bound)


@dataclass(frozen=True)
class RandomWalk:
    """A seeded random walk, bounded to the cube ``|offset_i| <= bound``.

    Knots every ``interval`` seconds; each knot moves ``step`` metres in a direction drawn
    uniformly on the sphere, and the unbounded walk is reflected into the cube
    (:func:`_fold`); between knots the offset is linear in ``t``. Knots are drawn in blocks
    of :attr:`BLOCK`, block ``b`` from ``numpy.random.default_rng([seed, b])``, so the
    offset at ``t`` depends only on ``(seed, step, interval, bound, t)``, whatever was
    asked before (the knots drawn so far are kept, in ``_walk``).
    """

    step: float
    seed: int
    bound: float
    interval: float = 0.1
    _walk: list = field(default_factory=list, repr=False, compare=False)

    BLOCK = 1024

    def _knots(self, n: int) -> np.ndarray:
        """The unbounded walk's knots, at least ``n`` of them ``(n, 3)`` (knot 0: the
        origin)."""
        walk = self._walk
        if not walk:
            walk.append(np.zeros((1, 3)))
        while len(walk[0]) < n:
            b = (len(walk[0]) - 1) // self.BLOCK
            g = np.random.default_rng([self.seed, b]).standard_normal((self.BLOCK, 3))
            steps = self.step * g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)
            walk[0] = np.vstack([walk[0], walk[0][-1] + np.cumsum(steps, axis=0)])
        return walk[0]

    def offset(self, t: float) -> np.ndarray:
        s = max(float(t), 0.0) / self.interval
        i = int(math.floor(s))
        knots = self._knots(i + 2)
        a = s - i
        x, y, z = ((1.0 - a) * knots[i] + a * knots[i + 1]).tolist()
        b = self.bound
        return np.array([_fold(x, b), _fold(y, b), _fold(z, b)])

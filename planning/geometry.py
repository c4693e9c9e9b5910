"""Obstacle geometry shared by the planner, the controllers, the simulator and the checks.

Units are metres and seconds; positions are in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _vec(values, n: int, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have {n} components, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Circle:
    """A disc in the plane moving at constant velocity: ``c(t) = center + velocity * t``."""

    center: np.ndarray
    radius: float
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec(self.center, 2, "center"))
        object.__setattr__(self, "velocity", _vec(self.velocity, 2, "velocity"))
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be positive and finite, got {self.radius}")
        object.__setattr__(self, "radius", float(self.radius))

    def center_at(self, t: float) -> np.ndarray:
        """Centre at time ``t`` [s]."""
        return self.center + self.velocity * t

    @property
    def moving(self) -> bool:
        return bool(np.any(self.velocity != 0.0))


@dataclass(frozen=True)
class Sphere:
    """A ball in 3-D space (manipulator obstacles) moving at constant velocity:
    ``c(t) = center + velocity * t`` (default: static)."""

    center: np.ndarray
    radius: float
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec(self.center, 3, "center"))
        object.__setattr__(self, "velocity", _vec(self.velocity, 3, "velocity"))
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be positive and finite, got {self.radius}")
        object.__setattr__(self, "radius", float(self.radius))

    def center_at(self, t: float) -> np.ndarray:
        """Centre at time ``t`` [s]."""
        return self.center + self.velocity * t if self.moving else self.center

    @property
    def moving(self) -> bool:
        return bool(np.any(self.velocity != 0.0))

"""Moving discs as barrier sources: circles at constant velocity and time-stamped paths.

Every disc collection answers one question, vectorised over times: where are the
discs and how fast do they move at time ``t``.  The barriers in
:mod:`cbfrrt.planning.mobile.barriers` only talk to this interface, so a static circle, a circle
moving at constant velocity and a higher-priority robot's planned path are the
same thing to the planner and to the MPC.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from cbfrrt.planning.geometry import Circle
from cbfrrt.planning.mobile.edge_kernel import path_state


class DiscSet(Protocol):
    """``M`` discs whose centres move in the plane."""

    radii: np.ndarray  # (M,) [m]

    def state_batch(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centres ``(K, M, 2)`` and velocities ``(K, M, 2)`` at the ``K`` times [s]."""
        ...


class ConstantVelocityDiscs:
    """Discs ``c_j(t) = c_j + v_j t``; radii already include any inflation."""

    def __init__(self, centers: np.ndarray, velocities: np.ndarray, radii: np.ndarray):
        self.centers = np.asarray(centers, dtype=float).reshape(-1, 2)
        self.velocities = np.asarray(velocities, dtype=float).reshape(-1, 2)
        self.radii = np.asarray(radii, dtype=float).reshape(-1)
        if not (len(self.centers) == len(self.velocities) == len(self.radii)):
            raise ValueError("centers, velocities and radii must have the same length")
        self.static = not np.any(self.velocities)

    @classmethod
    def from_circles(cls, circles: Sequence[Circle], inflate: float = 0.0) -> ConstantVelocityDiscs:
        """Discs of the circles grown by ``inflate`` (the robot's radius)."""
        if not circles:
            return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        return cls(
            np.array([c.center for c in circles]),
            np.array([c.velocity for c in circles]),
            np.array([c.radius + inflate for c in circles]),
        )

    def __len__(self) -> int:
        return len(self.radii)

    def state_batch(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        times = np.asarray(times, dtype=float).reshape(-1, 1, 1)
        pos = self.centers[None] + self.velocities[None] * times
        vel = np.broadcast_to(self.velocities[None], pos.shape)
        return pos, vel


BUCKET_S = 0.25  # length [s] of the time buckets of PathDiscs.buckets
# PathDiscs.state_batch at up to this many times calls the edge kernel's path_state per
# path and time (~1.7 us) instead of numpy's interp per path (~29 us): a start's barrier
# values among 255 paths: 0.43 ms against 7.3 ms (measured, CPU time).
FEW_TIMES = 8


def path_buckets(t: np.ndarray, x: np.ndarray, tau: float = BUCKET_S):
    """Where the disc on the polyline ``(t, x)`` can be in each time bucket ``[b tau, (b +
    1) tau)`` (the first from ``-inf``, the last, holding ``t[-1]``, to ``+inf``): the
    bounding boxes ``(nb, 4)`` as ``(xmin, xmax, ymin, ymax)`` and the largest speeds
    ``(nb,)``.  Each segment's two ends go into every bucket its time span touches (the
    segment lies in their box); before ``t[0]`` and after ``t[-1]`` the disc rests."""
    t = np.asarray(t, float)
    x = np.asarray(x, float)[:, :2]
    nb = int(max(t[-1], 0.0) // tau) + 1
    bi = np.clip(np.floor(t / tau), 0, nb - 1).astype(np.int64)
    lo = np.full((nb, 2), np.inf)
    hi = np.full((nb, 2), -np.inf)
    vmax = np.zeros(nb)
    np.minimum.at(lo, bi, x)
    np.maximum.at(hi, bi, x)
    lo[: bi[0]] = x[0]
    hi[: bi[0]] = x[0]
    if len(t) > 1:
        a, c = bi[:-1], bi[1:]
        cnt = c - a + 1
        seg = np.repeat(np.arange(len(a)), cnt)
        b = a[seg] + np.arange(len(seg)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        for end in (x[:-1][seg], x[1:][seg]):
            np.minimum.at(lo, b, end)
            np.maximum.at(hi, b, end)
        speed = np.hypot(*(np.diff(x, axis=0) / np.diff(t)[:, None]).T)
        np.maximum.at(vmax, b, speed[seg])
    return np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1), vmax


class PathDiscs:
    """Discs that follow time-stamped polylines (planned paths of other robots).

    Between samples the centre is linearly interpolated, so its velocity is the
    piecewise-constant slope of the segment.  Before the first sample and after the
    last the disc rests at the end point (a robot waits at its start, then parks at
    its goal).  ``buckets``: each path's :func:`path_buckets` (e.g. kept from an earlier
    set with the same paths), which the planner's culling needs.
    """

    def __init__(self, paths: Sequence[tuple[np.ndarray, np.ndarray]], radii: Sequence[float],
                 buckets: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
                 checked: int = 0):
        """``checked``: the first ``checked`` paths are those of an earlier set (already
        checked; a planner's robots share their predecessors' paths)."""
        self.paths = [(np.asarray(t, float), np.asarray(x, float)[:, :2]) for t, x in paths]
        self.radii = np.asarray(radii, dtype=float).reshape(-1)
        if len(self.paths) != len(self.radii):
            raise ValueError("one radius per path")
        for t, x in self.paths[checked:]:
            if len(t) < 1 or len(t) != len(x) or np.any(np.diff(t) <= 0):
                raise ValueError("path times must be strictly increasing and match the states")
        self._buckets = list(buckets) if buckets is not None else None
        if self._buckets is not None and len(self._buckets) != len(self.paths):
            raise ValueError("one bucket table per path")

    @property
    def buckets(self) -> list[tuple[np.ndarray, np.ndarray]] | None:
        """Each path's :func:`path_buckets` as given, or ``None``: the planner culls only
        path sets built with them (the MPC's short-lived horizon discs skip the cost)."""
        return self._buckets

    def __len__(self) -> int:
        return len(self.radii)

    def state_batch(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        times = np.asarray(times, dtype=float).reshape(-1)
        k, m = len(times), len(self.paths)
        pos = np.empty((k, m, 2))
        vel = np.zeros((k, m, 2))
        if k <= FEW_TIMES:  # the compiled search (equal bit for bit): no numpy calls per path
            for j, (t, x) in enumerate(self.paths):
                for i in range(k):
                    pos[i, j, 0], pos[i, j, 1], vel[i, j, 0], vel[i, j, 1], _ = path_state(
                        times[i], t, x, 0, len(t))
            return pos, vel
        for j, (t, x) in enumerate(self.paths):
            pos[:, j, 0] = np.interp(times, t, x[:, 0])
            pos[:, j, 1] = np.interp(times, t, x[:, 1])
            if len(t) > 1:  # the slope of each time's segment, computed for those segments only
                seg = np.searchsorted(t, times, side="right") - 1
                s = seg[(seg >= 0) & (seg < len(t) - 1)]
                vel[(seg >= 0) & (seg < len(t) - 1), j] = (x[s + 1] - x[s]) / (t[s + 1] - t[s])[:, None]
        return pos, vel


class DiscUnion:
    """Several disc sets seen as one (circles plus other robots' paths)."""

    def __init__(self, parts: Sequence[DiscSet]):
        self.parts = [p for p in parts if len(p.radii)]
        self.radii = (
            np.concatenate([p.radii for p in self.parts]) if self.parts else np.zeros(0)
        )

    def __len__(self) -> int:
        return len(self.radii)

    def state_batch(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = len(np.asarray(times).reshape(-1))
        if not self.parts:
            return np.zeros((k, 0, 2)), np.zeros((k, 0, 2))
        states = [p.state_batch(times) for p in self.parts]
        return (
            np.concatenate([s[0] for s in states], axis=1),
            np.concatenate([s[1] for s in states], axis=1),
        )

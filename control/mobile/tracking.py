"""Tracking a time-stamped plan with a differential-drive robot, behind a CBF safety filter.

:class:`PointTracker` (single-integrator plans) steers the look-ahead point with
feed-forward through the near-identity map (:mod:`cbfrrt.control.mobile.lookahead`);
:class:`UnicycleTracker` (unicycle plans) is Kanayama et al.'s (1990) pose-error law in
``(v, omega)``. :class:`UnicycleSafetyFilter`, the last line of defence, applies the
planner's disc barrier to the chassis centre, with the planner's
:class:`~cbfrrt.planning.cbf.safety_filter.SafetyFilter` over ``(v, omega)``. The control laws and
why the filter acts on the centre: docs/derivations.md ("Tracking").
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from cbfrrt.control.mobile.filter_kernel import MovingDiscs, disc_interval_1d
from cbfrrt.planning.cbf.barriers import Barrier
from cbfrrt.planning.cbf.safety_filter import FEAS_TOL, POINT_TOL, FilterResult, QPStatus, SafetyFilter


class PathReference:
    """Piecewise-linear interpolation of a planned path ``(t_k, x_k)``; holds the end."""

    def __init__(self, t: np.ndarray, x: np.ndarray):
        self.t = np.asarray(t, float)
        self.x = np.asarray(x, float)
        if len(self.t) < 2:
            self.t = np.array([self.t[0], self.t[0] + 1.0])
            self.x = np.repeat(self.x[:1], 2, axis=0)
        self._dx = np.diff(self.x, axis=0) / np.diff(self.t)[:, None]
        self._tl = self.t.tolist()
        self._xl, self._dxl = self.x.tolist(), self._dx.tolist()

    def planar_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Knot times ``(K,)``, positions ``(K, 2)`` and segment rates ``(K-1, 2)`` of the
        first two components, contiguous (the compiled reference sampler's input)."""
        return (self.t, np.ascontiguousarray(self.x[:, :2]),
                np.ascontiguousarray(self._dx[:, :2]))

    @property
    def t_end(self) -> float:
        return float(self.t[-1])

    def segment(self, t: float) -> int:
        return min(max(bisect.bisect_right(self._tl, t) - 1, 0), len(self._dx) - 1)

    def state(self, t: float) -> np.ndarray:
        k = self.segment(t)
        tc = min(max(t, self._tl[0]), self._tl[-1])
        return self.x[k] + (tc - self._tl[k]) * self._dx[k]

    def rate(self, t: float) -> np.ndarray:
        """Planned state derivative (zero before the start and after the end)."""
        if t < self._tl[0] or t >= self._tl[-1]:
            return np.zeros(self.x.shape[1])
        return self._dx[self.segment(t)]

    def state_rate_list(self, t: float) -> tuple[list[float], list[float]]:
        """:meth:`state` and :meth:`rate` as Python floats (the same arithmetic, per
        component), with one segment search."""
        k = self.segment(t)
        tl = self._tl
        tc = min(max(t, tl[0]), tl[-1])
        h = tc - tl[k]
        dx = self._dxl[k]
        x = [xi + h * di for xi, di in zip(self._xl[k], dx, strict=True)]
        if t < tl[0] or t >= tl[-1]:
            return x, [0.0] * len(dx)
        return x, dx[:]

    def state_list(self, t: float) -> list[float]:
        return self.state_rate_list(t)[0]

    def rate_list(self, t: float) -> list[float]:
        return self.state_rate_list(t)[1]


class TimeGovernor:
    r"""Reference time :math:`\tau` that waits for the robot.

    :math:`\dot\tau = \mathrm{clip}(1 - e / e_{max}, 0, 1)` with ``e`` the position
    tracking error: when the safety filter holds the robot back (or physics lags the
    kinematic plan) the reference slows down instead of running away, which would
    otherwise pull the robot straight at the obstacle it is skirting.
    """

    def __init__(self, dt: float, e_max: float):
        self.dt, self.e_max, self.tau = float(dt), float(e_max), 0.0

    def advance(self, err: float) -> float:
        self.tau += self.dt * min(1.0, max(0.0, 1.0 - err / self.e_max))
        return self.tau


@dataclass
class PointTracker:
    """Look-ahead point tracking of a planned position path, on governed reference time."""

    ref: PathReference
    lookahead: float
    dt: float
    kp: float = 2.0
    e_max: float = 0.3

    def __post_init__(self):
        self.clock = TimeGovernor(self.dt, self.e_max)

    def command(self, t: float, pose) -> tuple[float, float]:
        # Python floats throughout: this runs every control period.
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        c, s, l = math.cos(yaw), math.sin(yaw), self.lookahead
        tau = self.clock.tau
        xr, dr = self.ref.state_rate_list(tau)
        rx, ry, dx, dy = xr[0], xr[1], dr[0], dr[1]
        ex, ey = rx - (x + l * c), ry - (y + l * s)
        err = math.hypot(ex, ey)
        scale = min(1.0, max(0.0, 1.0 - err / self.e_max))
        u1, u2 = scale * dx + self.kp * ex, scale * dy + self.kp * ey
        self.clock.advance(err)
        # unicycle_from_point_velocity, inlined
        return c * u1 + s * u2, (-s * u1 + c * u2) / l


@dataclass
class UnicycleTracker:
    """Kanayama tracking of a planned unicycle path ``(x, y, psi)``, on governed time."""

    ref: PathReference
    dt: float
    kx: float = 2.0
    ky: float = 4.0
    kpsi: float = 3.0
    e_max: float = 0.5

    def __post_init__(self):
        self.clock = TimeGovernor(self.dt, self.e_max)

    def command(self, t: float, pose) -> tuple[float, float]:
        tau = self.clock.tau
        xr, dr = self.ref.state_rate_list(tau)
        pose = [float(pose[0]), float(pose[1]), float(pose[2])]
        c, s = math.cos(pose[2]), math.sin(pose[2])
        ex = c * (xr[0] - pose[0]) + s * (xr[1] - pose[1])
        ey = -s * (xr[0] - pose[0]) + c * (xr[1] - pose[1])
        # The governor waits for a robot that lags (ex > 0) or strays (ey), never for one
        # that is ahead: a reference frozen behind the robot stalls Kanayama's law
        # (v = v_r cos + kx ex -> 0 with the reference behind and beside it).
        self.clock.advance(math.hypot(max(ex, 0.0), ey))
        v_r = math.hypot(dr[0], dr[1])
        w_r = dr[2]
        epsi = (xr[2] - pose[2] + math.pi) % (2.0 * math.pi) - math.pi  # wrap_angle
        v = v_r * math.cos(epsi) + self.kx * ex
        w = w_r + v_r * (self.ky * ey + self.kpsi * math.sin(epsi))
        return v, w


def constant_velocity_disc_arrays(barrier):
    """``(centers, velocities, squared radii, k)`` of a disc barrier over constant-velocity
    discs only (what the compiled filters take: ``kernel_kind == "discs"`` and its
    :class:`~cbfrrt.planning.kernel_data.DiscTables` without path discs), else ``None``."""
    if getattr(barrier, "kernel_kind", None) != "discs":
        return None
    tables = barrier.kernel_data()
    if tables is None or len(tables.p_r2) or len(tables.gains) != 1:
        return None
    return tables.cv_c, tables.cv_v, tables.cv_r2, float(tables.gains[0])


class UnicycleSafetyFilter:
    """CBF filter of ``(v, omega)`` for the chassis centre ``p`` of a unicycle.

    ``barrier`` is a relative-degree-1 barrier over a 2-D point moving as ``p' = u``
    (e.g. :class:`cbfrrt.planning.mobile.barriers.DiscBarrier` with discs of radius
    ``r_obs + r_robot``).  For the unicycle ``p' = v e(psi)``, so its rows ``a^T p' >= b``
    become ``(a . e) v >= b``: linear in ``v``, independent of ``omega``.  Braking
    (``v = 0``) satisfies every row of a static obstacle whenever ``h >= 0``, so the
    filter stays feasible among static circles; only an approaching obstacle can make
    it infeasible.  The look-ahead point is used for tracking only and adds no margin.

    As no row involves ``omega``, the QP
    ``min (v - v_ref)^2 + (omega - omega_ref)^2`` over the rows and the box separates:
    ``omega = clip(omega_ref)``, and ``v`` is the projection of ``v_ref`` onto the
    interval the rows leave in ``[-v_max, v_max]``, which
    :class:`~cbfrrt.planning.cbf.safety_filter.SafetyFilter` solves exactly for one input
    (``closed_form=True``: no solver call, the same statuses).

    ``barrier`` is the default; :meth:`filter` and :meth:`apply` (the
    :class:`~cbfrrt.planning.cbf.safety_filter.CBFFilter` interface) take the obstacles of a
    call as an argument, and the filter keeps no obstacles between calls.

    ``disc_kernel = "chassis"``: the batched CBF-MPC step
    (:class:`cbfrrt.control.mobile.mpc_steps.MPCSteps`) may run this filter's compiled
    form on constant-velocity discs (``filter_discs``, ``record_compiled``) instead of
    :meth:`apply`; a filter without the attribute (or ``None``) is called through
    :meth:`apply`.
    """

    disc_kernel = "chassis"

    def __init__(self, barrier: Barrier, v_max: float, omega_max: float,
                 backend: str = "proxsuite"):
        self.barrier = barrier
        self.v_max, self.omega_max = float(v_max), float(omega_max)
        self.qp = SafetyFilter([-self.v_max], [self.v_max], backend=backend, closed_form=True)
        self.last: FilterResult | None = None

    def _inputs(self, pose, v: float, omega: float):
        """``(x, y, cos yaw, sin yaw, v clipped, omega clipped)`` as Python floats."""
        yaw = float(pose[2])
        return (float(pose[0]), float(pose[1]), math.cos(yaw), math.sin(yaw),
                min(max(float(v), -self.v_max), self.v_max),
                min(max(float(omega), -self.omega_max), self.omega_max))

    def filter(self, t: float, pose, v: float, omega: float,
               barrier: Barrier | None = None) -> tuple[float, float, QPStatus]:
        """Filtered ``(v, omega)`` and the status."""
        bar = self.barrier if barrier is None else barrier
        arrays = constant_velocity_disc_arrays(bar)
        if arrays is not None:
            return self.filter_discs(t, pose, v, omega, *arrays)
        x, y, c, s, v_ref, w = self._inputs(pose, v, omega)
        A_pt, b = bar.rows(np.array([x, y]), t)
        a = A_pt[:, 0] * c + A_pt[:, 1] * s
        return self._finish(self.qp.solve(np.array([v_ref]), a[:, None], b), w)

    def apply(self, t: float, state, u_ref, barrier: Barrier) -> tuple[np.ndarray, QPStatus]:
        """:class:`~cbfrrt.planning.cbf.safety_filter.CBFFilter`: :meth:`filter` of
        ``u_ref = (v, omega)`` at the pose ``state`` among ``barrier``'s obstacles."""
        v, w, status = self.filter(t, state, u_ref[0], u_ref[1], barrier)
        return np.array([v, w]), status

    def filter_discs(self, t: float, pose, v: float, omega: float, centers, velocities, r2,
                     k: float) -> tuple[float, float, QPStatus]:
        """:meth:`filter` for the :class:`~cbfrrt.planning.mobile.barriers.DiscBarrier` of gain ``k`` over
        :class:`~cbfrrt.planning.mobile.obstacles.ConstantVelocityDiscs` given as arrays (``centers`` at
        ``t = 0``, ``velocities``, squared radii ``r2``), compiled: the same rows and
        interval bit for bit (:mod:`cbfrrt.control.mobile.filter_kernel`)."""
        x, y, c, s, v_ref, w = self._inputs(pose, v, omega)
        discs = MovingDiscs(centers, velocities, r2, float(k))
        code, u = disc_interval_1d(x, y, c, s, float(t), discs, v_ref, -self.v_max,
                                       self.v_max, FEAS_TOL, POINT_TOL)
        return self.record_compiled(code, u, len(r2), w)

    def record_compiled(self, code: int, u: float, n_rows: int,
                        w: float) -> tuple[float, float, QPStatus]:
        """:meth:`filter_discs`'s result and statistics from the compiled filter's ``code``
        and value ``u`` (:func:`cbfrrt.control.mobile.filter_kernel.disc_interval_1d`; ``w``
        already clipped)."""
        return self._finish(self.qp.interval_result(code, u, n_rows), w)

    def _finish(self, res: FilterResult, w: float) -> tuple[float, float, QPStatus]:
        self.last = res
        if not res.status.ok:  # no admissible command keeps the CBF condition: brake
            return 0.0, w, res.status
        return float(res.u[0]), w, res.status

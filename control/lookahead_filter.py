"""CBF filter of a unicycle's ``(v, omega)`` through its look-ahead point (both inputs).

The chassis filter (:class:`control.tracking.UnicycleSafetyFilter`) constrains only ``v``:
a circle that approaches across the robot's heading leaves it no escape.  The look-ahead
point ``p_l = p + l e(psi)`` is fully actuated, ``p_l' = R(psi) [v, l omega]``, so a
first-order barrier on ``p_l`` with every disc grown by ``l`` (the chassis centre lies
within ``l`` of ``p_l``) keeps the chassis out of the original discs with both inputs
free.  Derivation: ``docs/derivations.md``, "Look-ahead point filter".
"""

from __future__ import annotations

import math

import numpy as np

from planning.barriers import Barrier
from planning.safety_filter import FilterResult, QPStatus, SafetyFilter


class LookaheadSafetyFilter:
    """``argmin (v - v_ref)^2 + l^2 (omega - omega_ref)^2`` (the look-ahead velocity's
    distance) subject to ``barrier``'s rows at ``p_l`` and the input box.

    ``barrier``: a relative-degree-1 barrier over a 2-D point (e.g.
    :class:`planning.barriers.DiscBarrier` of discs ``r_obs + r_robot + margin + l``).
    Solved by :class:`~planning.safety_filter.SafetyFilter` in the variables
    ``w = (v, l omega)``, whose rows are ``a^T R(psi) w >= b``.
    """

    def __init__(self, barrier: Barrier, lookahead: float, v_max: float, omega_max: float,
                 backend: str = "proxsuite"):
        self.barrier = barrier
        self.l = float(lookahead)
        self.v_max, self.omega_max = float(v_max), float(omega_max)
        self.qp = SafetyFilter([-self.v_max, -self.l * self.omega_max],
                               [self.v_max, self.l * self.omega_max],
                               backend=backend, closed_form=True)
        self.last: FilterResult | None = None

    def filter(self, t: float, pose, v: float, omega: float) -> tuple[float, float, QPStatus]:
        """Filtered ``(v, omega)`` and the status; no admissible command: brake."""
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        c, s, l = math.cos(yaw), math.sin(yaw), self.l
        A_pt, b = self.barrier.rows(np.array([x + l * c, y + l * s]), t)
        A = np.column_stack([A_pt[:, 0] * c + A_pt[:, 1] * s, -A_pt[:, 0] * s + A_pt[:, 1] * c])
        w_ref = np.array([min(max(float(v), -self.v_max), self.v_max),
                          l * min(max(float(omega), -self.omega_max), self.omega_max)])
        res = self.qp.solve(w_ref, A, b)
        self.last = res
        if not res.status.ok:
            return 0.0, 0.0, res.status
        return float(res.u[0]), float(res.u[1]) / l, res.status

"""Bounded waiting in a mobile run, computing only: which stalled robots to plan again and
when (:class:`Replanner`). The planning itself is passed in (the application's wiring
calls the planner), so this module decides and books, and plans nothing.
"""

from __future__ import annotations

import math

import numpy as np

from cbfrrt.control.mobile import bookkeeping as _bk

NEAR_M = 1.0  # [m] chassis gap within which another robot can be what holds a robot


class Replanner:
    """Bounded waiting (``sim.replan_after_s``, ``sim.stall_distance``, ``sim.max_replans``).

    A robot held in place by a moving circle that has come over its reference, or by
    another robot that is held itself, would wait for ever on a reference that has become
    unsafe.  A robot still on its way is *stalled* when it is within ``stall_distance`` of
    where it was ``replan_after_s`` ago.  A stalled robot is planned again from where it
    stands, at the current time (``plan_again``), unless a robot on its
    way within ``NEAR_M`` of it is still moving (it is waiting for that one to pass) or is
    stalled too and goes first (robots holding each other take turns, the lower-priority
    one first).  Robots at their goal or without a plan never move on, so they are no
    reason to wait.  A CBF-MPC robot replans only when another robot is within ``NEAR_M``:
    its MPC predicts the circles' motion and goes on once they have passed, and a replan
    can turn it on the spot beside them.  Robots that never stall run exactly as without
    it.
    """

    def __init__(self, scn, plans, dt_ctrl: float, plan_again, adopt):
        """``plan_again(plan, x0, t, others_xy, others_r, attempt)``: a new plan result for
        ``plan``'s robot from ``x0`` at ``t`` (:func:`cbfrrt.experiments.mobile.plan.replan`
        with the run's seed); ``adopt(plan, result)``: ``plan`` following that result."""
        self.plan_again, self.adopt = plan_again, adopt
        self.max_replans = scn.sim.max_replans
        self.window = max(1, round(scn.sim.replan_after_s / dt_ctrl))  # control periods
        self.dist = scn.sim.stall_distance
        self.left = [scn.sim.max_replans] * len(plans)
        # Positions over the last window, every robot's at once (bookkeeping.StallRing):
        # a robot's window is full once the ring's latest ``window`` rows are its own.
        self._ring = _bk.stall_ring(self.window, len(plans))
        self._maybe = np.zeros(len(plans), np.bool_)
        self._dist2 = float(_bk.screen2(self.dist))
        self.radii = [p.spec.radius for p in plans]
        self._radii = np.array(self.radii, float)
        self._xy = np.zeros((len(plans), 2))  # this period's positions (due)
        # Another robot as a disc for a replan: its radius plus the separation the tracker
        # keeps from it (the scenario's SimSpec.robot_separation).
        sim = scn.sim
        extra = sim.robot_separation()
        self.disc_r = [r + extra for r in self.radii]
        self.rank = [p.priority for p in plans]
        self.events: list[dict] = []
        self.followed = [[p.result.path_x[:, :2]] if p.result.success else [] for p in plans]
        self.enabled = scn.sim.max_replans > 0
        self.robots_only = sim.tracker == "mpc"  # CBF-MPC: only robot-robot holds replan

    def _is_stalled(self, i: int, pl) -> bool:
        ring = self._ring
        if ring.filled[i] < self.window:
            return False
        x0, y0 = ring.pos[(int(ring.row[0]) + 1) % self.window, i].tolist()
        return math.hypot(pl[i][0] - x0, pl[i][1] - y0) < self.dist

    def _near(self, i: int, pl, among) -> list[int]:
        """Robots in ``among`` (other than ``i``) whose chassis is within ``NEAR_M`` of i's:
        a numpy screen over every robot (``self._xy``, this period's), then the exact
        test for the robots it flags, in ``among``'s order."""
        x, y, r = pl[i][0], pl[i][1], self.radii[i]
        d = self._xy - self._xy[i]
        lim = (NEAR_M + r + self._radii) * (1.0 + _bk.SCREEN) + 1e-12
        flagged = (d * d).sum(axis=1) <= lim * lim
        flagged[i] = False
        cand = (np.flatnonzero(flagged).tolist() if isinstance(among, range) and
                among == range(len(pl)) else [j for j in among if flagged[j]])
        return [j for j in cand
                if math.hypot(x - pl[j][0], y - pl[j][1]) - r - self.radii[j] <= NEAR_M]

    def _gives_way_to(self, i: int, pl, waiting) -> bool:
        """Whether stalled robot ``i`` should keep waiting: a robot near it is moving (it
        is passing), or a stalled one near it goes first (of robots holding each other,
        the one that replanned fewer times, then the lower-priority one, replans; so they
        take turns)."""
        first = (-self.left[i], -self.rank[i])
        return any(not self._is_stalled(j, pl)
                   or (self.left[j] > 0 and (-self.left[j], -self.rank[j]) < first)
                   for j in self._near(i, pl, waiting))

    def due(self, pl, waiting) -> list[int]:
        """Robots to plan again now (called once per control period with the poses ``pl``,
        ``(R, 3)`` or a list of poses). Every robot's position is booked in one compiled
        call (:func:`cbfrrt.control.mobile.bookkeeping.book_positions`), which also flags
        the robots that may be stalled; only those are looked at one by one, with the
        exact test (:meth:`_is_stalled`)."""
        poses = np.ascontiguousarray(pl, float)
        self._xy = poses[:, :2]
        if not _bk.book_positions(poses, self._ring, self._dist2, self._maybe) or not waiting:
            return []
        if not self._maybe[waiting].any():
            return []
        maybe = self._maybe.tolist()
        pl = [tuple(p) for p in poses.tolist()]
        out = []
        for i in waiting:
            if not maybe[i] or self.left[i] <= 0 or not self._is_stalled(i, pl):
                continue
            if self.robots_only and not self._near(i, pl, range(len(pl))):
                continue  # the MPC predicts the circles: it goes on once they have passed
            if not self._gives_way_to(i, pl, waiting):
                out.append(i)
                self._ring.filled[i] = 0  # the new plan gets a whole window to move
        return out

    def replan(self, i: int, t: float, pl, plans):
        """A new plan for robot ``i`` from its pose at time ``t``, or ``None`` if none was found."""
        p = plans[i]
        x0 = list(pl[i]) if p.spec.kind == "unicycle" else list(pl[i][:2])
        o = [j for j in range(len(plans)) if j != i]
        attempt = self.max_replans - self.left[i]
        self.left[i] -= 1
        res = self.plan_again(p, x0, t, [pl[j][:2] for j in o], [self.disc_r[j] for j in o],
                              attempt)
        self.events.append({"robot": p.spec.name, "t_s": float(t), "success": bool(res.success),
                            "plan_time_s": res.stats.plan_time_s, "tree_nodes": len(res.tree),
                            "stop_reason": res.stats.stop_reason})
        if not res.success:
            return None
        self.followed[i].append(res.path_x[:, :2])
        return self.adopt(p, res)

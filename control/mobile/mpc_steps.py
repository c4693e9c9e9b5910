"""The CBF-MPC side of a mobile run's control period, computing only: the other robots as
predicted discs (:class:`RobotDiscs`) and every robot's MPC solve, safety filter, counters
and logs (:class:`MPCSteps`). The closed loop (:mod:`cbfrrt.sim.mobile.loop`) passes in the
measured poses and velocities; nothing here reads MuJoCo.
"""

from __future__ import annotations

import math

import numpy as np

from cbfrrt.control.mobile import mpc_kernel as _mk
from cbfrrt.control.mobile.mpc import MPCStatus, horizon_discs, predicted_discs
from cbfrrt.control.mobile.mpc_kernel import constant_velocity_predictions
from cbfrrt.control.mobile.mpc_tracking import BatchedMPCStep
from cbfrrt.planning.mobile.barriers import DiscBarrier
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscUnion


def stats_ms(times_s: np.ndarray) -> dict | None:
    """Median, p99, max and mean of the finite times [ms] and their count; ``None`` if none."""
    x = np.asarray(times_s, float)
    x = x[np.isfinite(x)] * 1e3
    if not x.size:
        return None
    return {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max()), "mean": float(x.mean()), "n": int(x.size)}


class RobotDiscs:
    """Other robots as discs for robot ``i``'s MPC (look-ahead points) and filter (chassis)."""

    def __init__(self, scn, plans):
        r = np.array([p.spec.radius for p in plans])
        self.R = len(plans)
        l = scn.sim.lookahead
        self.mpc_r = r[:, None] + r[None, :] + 2 * l + scn.sim.mpc.robot_margin
        self.filt_r = r[:, None] + r[None, :] + scn.sim.safety_margin
        self.others = [np.array([j for j in range(self.R) if j != i], int) for i in range(self.R)]

    def mpc(self, i, t, dt, lp, lpv, fresh, stale):
        """The other robots along their latest MPC predictions ("horizon" prediction; the
        constant-velocity one is an array,
        ``cbfrrt.control.mobile.mpc_kernel.constant_velocity_predictions``).

        ``fresh[j]``: j's prediction from this step (at t), ``stale[j]``: from t - dt; a
        robot with neither is predicted at constant velocity.
        """
        o = self.others[i]
        if not len(o):
            return predicted_discs(lp[o], lpv[o], self.mpc_r[i, o], t0=t)
        parts = []
        for group, t0, ext in ((fresh, t, 0), (stale, t - dt, 1)):
            js = [j for j in o if group.get(j) is not None]
            if js:
                parts.append(horizon_discs(t0, np.array([group[j] for j in js]), dt,
                                           self.mpc_r[i, js], extend=ext))
        done = {j for j in o if fresh.get(j) is not None or stale.get(j) is not None}
        cv = [j for j in o if j not in done]
        if cv:
            parts.append(predicted_discs(lp[cv], lpv[cv], self.mpc_r[i, cv], t0=t))
        return DiscUnion(parts)


class MPCSteps:
    """The CBF-MPC side of a control period for every robot: predicted discs as arrays
    (one compiled call per step: the circles, then the other robots), the MPC solves
    (batched, or one ``MPCTracker.command`` per robot), the safety filter, and the
    counters and logs of the summary.

    Each MPC moves its robot's look-ahead point ``p_l = p + l e(yaw)`` along the plan
    (extended to the goal centre) sampled at the control period, ``ref_k = path(tau + k
    dt)``, ``tau`` the simulation time (``mpc.reference_time = "sim"``) or the governed
    time. Discs: the circles at their predicted positions, radius ``r_obs + r + l +
    mpc.margin``; every other robot's look-ahead point, radius ``r_i + r_j + 2 l +
    mpc.robot_margin`` (the chassis centre is within ``l`` of it), predicted at constant
    velocity (robots decide simultaneously) or along its latest MPC prediction
    (``"horizon"``: robots decide in priority order, seeing this step's prediction of the
    robots before them and last step's, extended by one sample, of the others). The MPC
    output becomes ``(v, omega)`` by the near-identity map, then the safety filter
    (``sim.filter_point``: the chassis or the look-ahead point).
    """

    FALLBACKS = ("safety_filter", "recover", "brake")

    def __init__(self, scn, plans, ctrls, dt_ctrl: float, n_rows: int, batched: bool):
        R, m = len(plans), scn.sim.mpc
        N = next(tr.mpc.N for tr, _ in ctrls if tr is not None)  # the MPCs' (CBFMPC.config)
        self.dt, self.l, self.N = dt_ctrl, scn.sim.lookahead, N
        self.horizon = np.full((n_rows, R, N + 1, 2), np.nan)
        self.solve_s = np.full((n_rows, R), np.nan)
        self.infeasible, self.not_conv = np.zeros(R, int), np.zeros(R, int)
        self.fallback = {f: np.zeros(R, int) for f in self.FALLBACKS}
        self.rdiscs = rd = RobotDiscs(scn, plans)
        circ = self.circ = ConstantVelocityDiscs.from_circles(scn.circles())
        Mc = self.Mc = len(circ.radii)
        self.kdt = dt_ctrl * np.arange(N + 1)
        self.others = np.array(rd.others, dtype=np.int64).reshape(R, R - 1)
        self.pred_C = np.empty((R, Mc + R - 1, N + 1, 2))
        self.pred_fc0, self.pred_fv = np.empty((R, Mc + R - 1, 2)), np.empty((R, Mc + R - 1, 2))
        self.lp, self.lpv = np.empty((R, 2)), np.empty((R, 2))
        self.pred = _mk.Predictions(self.pred_C, self.pred_fc0, self.pred_fv, self.lp, self.lpv)
        self.mpc_radii = [np.concatenate([circ.radii + p.spec.radius + self.l + m.margin,
                                          rd.mpc_r[i, rd.others[i]]]) for i, p in enumerate(plans)]
        self.cv_pred = m.robot_prediction == "constant-velocity"
        if not self.cv_pred:  # "horizon" prediction: disc sets per step (RobotDiscs.mpc)
            self.mpc_circles = [ConstantVelocityDiscs(circ.centers, circ.velocities, r[:Mc])
                                for r in self.mpc_radii]
        self._filters(ctrls, scn.sim.filter_point)
        self.batch = (BatchedMPCStep(ctrls, Mc + R - 1)
                      if self.cv_pred and batched and all(self.plain_filter) else None)
        self.radii_arr = np.array(self.mpc_radii)
        if self.batch is not None:
            self._neighbours(R)
        self.stale: dict[int, np.ndarray | None] = {}
        self.fresh: dict[int, np.ndarray | None] = {}

    def _filters(self, ctrls, filter_point: str) -> None:
        """The safety filters see their circles (make_controllers) and the other robots'
        chassis (radii r_i + r_j + sim.safety_margin, plus l for a look-ahead point
        filter) at constant measured velocity."""
        circ, rd = self.circ, self.rdiscs
        self.filt_circles = [filt.barrier.discs for _, filt in ctrls]
        for c in self.filt_circles:  # the same circles as the predictions'
            if not (np.array_equal(c.centers, circ.centers)
                    and np.array_equal(c.velocities, circ.velocities)):
                raise RuntimeError("safety filter circles differ from the scenario's")
        self.filt_rr = rd.filt_r + (self.l if filter_point == "lookahead" else 0.0)
        self.filt_r2 = [np.concatenate([filt.barrier.squared_radii,
                                        self.filt_rr[i, rd.others[i]] ** 2])
                        for i, (_, filt) in enumerate(ctrls)]
        self.k_filt = [filt.barrier.k for _, filt in ctrls]
        # A filter that declares no compiled disc kernel (`disc_kernel`, e.g.
        # robustness.NoisyFilter) is called through the CBFFilter interface (`apply`), the
        # circles and the other robots passed in.
        self.plain_filter = [getattr(filt, "disc_kernel", None) is not None
                             for _, filt in ctrls]
        self.r2_arr, self.k_arr = np.array(self.filt_r2), np.array(self.k_filt)

    def _neighbours(self, R: int) -> None:
        """The batched step's broad phase (:func:`neighbour_predictions`): the bounds of
        :class:`cbfrrt.control.mobile.mpc_kernel.Reach` from every robot's MPC and filter,
        the pairs' radii, and the buffers of the neighbours' discs."""
        b = self.batch
        c0 = b.m0.config
        off = ~np.eye(R, dtype=bool)
        rr_f = self.filt_rr[off] if R > 1 else np.zeros(1)
        w_f = max(math.hypot(b.v_max[i], self.l * b.w_max[i]) for i in b.idx)
        self.reach = _mk.Reach(c0.gamma, float(b.stack.step.max()), c0.dt, c0.horizon,
                               float(self.rdiscs.mpc_r[off].max()) if R > 1 else 0.0,
                               bool(c0.exclude_far), float(min(self.k_filt)),
                               float(rr_f.max()), float(w_f))
        self.pair_r = (self.rdiscs.mpc_r, self.filt_rr ** 2)
        self.nb = _mk.Neighbours(np.zeros((R, max(R - 1, 1)), np.int64), np.zeros(R, np.int64),
                                 np.zeros(R, np.int64), self.radii_arr.copy(),
                                 self.r2_arr.copy())
        self._all = None  # every pair's predictions, made when a fallback needs them

    def predict(self, t: float, pl, velocities) -> None:
        """The discs every robot's MPC and filter see this step (and the batched solves);
        ``pl``: the measured poses, ``velocities``: the measured ``(v, omega)`` of each robot."""
        R = len(pl)
        poses = np.array(pl).reshape(R, 3)
        vel = np.array(velocities).reshape(R, 2)
        self.fresh = {}
        if self.batch is None:
            constant_velocity_predictions(poses, vel, self.l, t, self.kdt, self.circ.centers,
                                          self.circ.velocities, self.others, self.pred)
            return
        _mk.neighbour_predictions(poses, vel, self.l, t, self.kdt, self.circ.centers,
                                  self.circ.velocities, self.reach, self.pair_r, self.pred,
                                  self.nb)
        nb = self.nb
        made = []

        def all_pairs():
            """Every robot against every other (constant_velocity_predictions), once a step."""
            if not made:
                if self._all is None:
                    self._all = _mk.Predictions(*(np.empty_like(a) for a in self.pred))
                constant_velocity_predictions(poses, vel, self.l, t, self.kdt,
                                              self.circ.centers, self.circ.velocities,
                                              self.others, self._all)
                full = np.full(R, self.radii_arr.shape[1], np.int64)
                a = self._all
                made.append((_mk.DiscSets(a.centres, self.radii_arr, full),
                             _mk.FilterDiscs(a.fc0, a.fv, self.r2_arr, self.k_arr, full)))
            return made[0]

        self.stepped = self.batch.step(
            t, poses, _mk.DiscSets(self.pred_C, nb.radii, nb.n_discs),
            _mk.FilterDiscs(self.pred_fc0, self.pred_fv, nb.r2, self.k_arr, nb.n_discs),
            all_pairs)

    def command(self, k: int, i: int, t: float, pose, tracker, filt):
        """Robot ``i``'s filtered ``(v, omega, filter status)`` for control period ``k``."""
        if self.batch is not None:
            v, w, status = self.stepped[i]
            res = self.batch.result(i)
        else:
            if self.cv_pred:
                centres, radii = self.pred_C[i], self.mpc_radii[i]
            else:
                discs = DiscUnion([self.mpc_circles[i], self.rdiscs.mpc(
                    i, t, self.dt, self.lp, self.lpv, self.fresh, self.stale)])
                centres, radii = tracker.mpc.predicted_centres(discs, t)
            v, w, res = tracker.command(t, pose, centres, radii)
        self._count(k, i, res)
        if self.batch is None:
            v, w, status = self._filter(i, t, pose, v, w, filt)
        return v, w, status

    def batch_commands(self, k: int):
        """The batched step's commands of period ``k``: ``v``, ``omega`` ``(R,)`` (zero for a
        robot without a plan) and ``[(i, filter status)]`` of the others; counted and logged
        as :meth:`command` does, from the batch's arrays (no result object per robot)."""
        R = len(self.stepped)
        v, w = np.zeros(R), np.zeros(R)
        done = [(i, st) for i, st in enumerate(self.stepped) if st is not None]
        if not done:
            return v, w, []
        b = self.batch
        idx = [i for i, _ in done]
        v[idx] = [st[0] for _, st in done]
        w[idx] = [st[1] for _, st in done]
        # the counters of _count, one array write each (no "horizon" prediction here)
        self.solve_s[k - 1, idx] = b.solve_s[idx]
        self.horizon[k - 1, idx] = b.state.X_pred[idx]
        for i, res in b.finished.items():  # the steps Python finished: perhaps a fallback
            if res.status is not MPCStatus.SOLVED or res.fallback_used != "none":
                self._count_status(i, res)
        return v, w, [(i, st[2]) for i, st in done]

    def _count(self, k: int, i: int, res) -> None:
        self.solve_s[k - 1, i] = res.solve_time_s
        self.horizon[k - 1, i] = res.X_pred
        self.fresh[i] = res.X_pred
        self._count_status(i, res)

    def _count_status(self, i: int, res) -> None:
        if res.status is MPCStatus.INFEASIBLE:
            self.infeasible[i] += 1
        elif res.status is MPCStatus.NOT_CONVERGED:
            self.not_conv[i] += 1
        if res.fallback_used in self.fallback:
            self.fallback[res.fallback_used][i] += 1

    def _filter(self, i: int, t: float, pose, v: float, w: float, filt):
        if self.plain_filter[i]:
            return filt.filter_discs(t, pose, v, w, self.pred_fc0[i], self.pred_fv[i],
                                     self.filt_r2[i], self.k_filt[i])
        o, Mc = self.rdiscs.others[i], self.Mc
        barrier = DiscBarrier(DiscUnion([self.filt_circles[i], ConstantVelocityDiscs(
            self.pred_fc0[i, Mc:], self.pred_fv[i, Mc:], self.filt_rr[i, o])]),
            self.k_filt[i])
        u, status = filt.apply(t, pose, (v, w), barrier)
        return float(u[0]), float(u[1]), status

    def end_step(self) -> None:
        self.stale = self.fresh

    def grow(self, rows: int) -> None:
        self.horizon = np.concatenate([self.horizon, np.full((rows, *self.horizon.shape[1:]),
                                                             np.nan)])
        self.solve_s = np.concatenate([self.solve_s, np.full((rows, self.solve_s.shape[1]),
                                                             np.nan)])

    def robot_summary(self, i: int, n: int, tracker) -> dict:
        if self.batch is not None:
            self.batch.sync()  # the statistics the batch counted into each MPC's
        return {"solve_time_ms": stats_ms(self.solve_s[:n, i]),
                "infeasible": int(self.infeasible[i]), "not_converged": int(self.not_conv[i]),
                **{f"fallback_{f}": int(self.fallback[f][i]) for f in self.FALLBACKS},
                "stats": tracker.mpc.stats.as_dict() if tracker else None}

    def summary(self, n: int, robot_prediction: str) -> dict:
        fb = {f"fallback_{f}": int(self.fallback[f].sum()) for f in self.FALLBACKS}
        return {"horizon": self.N, "dt_s": self.dt, "robot_prediction": robot_prediction,
                "solve_time_ms": stats_ms(self.solve_s[:n]),
                "infeasible": int(self.infeasible.sum()), "not_converged": int(self.not_conv.sum()),
                **fb, "fallbacks": sum(fb.values())}

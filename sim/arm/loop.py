"""The arm's CBF-controlled closed loop in MuJoCo (the other path, :func:`cbfrrt.sim.arm.scene.execute_arm`,
feeds the planned path to the position servos without looking at the obstacles).

Every control period :class:`CBFServo` measures the joint angles (``qpos``) and every
obstacle sphere's centre (``geom_xpos`` of the scene's obstacle geoms, radii from
``geom_size``): the spheres, known to the planner or not, moving or not, are seen only
through MuJoCo, and the filter (:class:`cbfrrt.control.arm.filter.ArmCBFFilter`) is built
here from those radii and given positions only, so it cannot read a velocity from a
scenario file.  The filtered joint velocity ``u`` drives the position servos on its
integral, ``q_cmd += u dt``, with the target led by ``tau u`` (``tau = (kv + damping) /
kp`` of each joint's servo), which removes the steady lag of a ramp
(``docs/design.md``, "Arm closed loop"). The obstacles move by ``move_obstacles(data, t)``
before every physics step (default: they stay).  Physics steps are split as in the
mobile loop (``mj_step2`` of the pending step, plain ``mj_step``s, ``mj_step1`` at the
new time), so what a control step measures, and the monitor logs, is the current state.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable

import mujoco
import numpy as np

from cbfrrt.sim import loop
from cbfrrt.sim.monitors import ArmMonitor


def servo_constants(m: mujoco.MjModel, joint_ids) -> tuple[np.ndarray, np.ndarray]:
    """Actuator ids and ``tau = (kv + damping) / kp`` [s] of each joint's position servo."""
    acts, tau = [], []
    for jid in joint_ids:
        a = [i for i in range(m.nu) if m.actuator_trnid[i, 0] == jid]
        if not a:
            raise ValueError(f"joint {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, jid)} "
                             "has no actuator")
        kp, kv = float(m.actuator_gainprm[a[0], 0]), -float(m.actuator_biasprm[a[0], 2])
        acts.append(a[0])
        tau.append((kv + float(m.dof_damping[m.jnt_dofadr[jid]])) / kp)
    return np.array(acts), np.array(tau)


class PathReference:
    """The time-indexed reference: a joint path ``(t (K,), q (K, nq))`` interpolated
    linearly (held at its ends), its velocity the slope of the segment at ``t``."""

    def __init__(self, t, q):
        self.t, self.q = np.asarray(t, float), np.asarray(q, float)
        self._times = self.t.tolist()
        dt = np.diff(self.t)
        self.slope = np.divide(np.diff(self.q, axis=0), dt[:, None],
                               out=np.zeros((len(dt), self.q.shape[1])), where=dt[:, None] > 0)

    def sample(self, times) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`at` at every time of ``times``: ``(Q (T, nq), V (T, nq))``."""
        times = np.asarray(times, float)
        i = np.searchsorted(self.t, times, side="right") - 1
        inside = (i >= 0) & (i < len(self.t) - 1)
        j = np.clip(i, 0, len(self.t) - 2) if len(self.t) > 1 else np.zeros_like(i)
        if len(self.t) > 1:
            Q = self.q[j] + (times - self.t[j])[:, None] * self.slope[j]
            V = self.slope[j].copy()
        else:
            Q, V = np.repeat(self.q[:1], len(times), 0), np.zeros((len(times), self.q.shape[1]))
        Q[~inside] = np.where((i < 0)[~inside, None], self.q[0], self.q[-1])
        V[~inside] = 0.0
        return Q, V

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(q_ref, v_ref)`` at ``t``, full configurations."""
        i = bisect.bisect_right(self._times, t) - 1
        if i < 0:
            return self.q[0].copy(), np.zeros(self.q.shape[1])
        if i >= len(self.t) - 1:
            return self.q[-1].copy(), np.zeros(self.q.shape[1])
        return self.q[i] + (t - self.t[i]) * self.slope[i], self.slope[i].copy()


class CBFServo:
    """A :class:`cbfrrt.sim.loop.Controller`: every period the filter's command at the
    measured state, integrated into the servo targets (module docstring).

    Args:
        scene: :class:`cbfrrt.sim.arm.scene.ArmScene`; ``d`` its data.
        make_filter: ``radii -> filter`` with ``step(t, q, centers, q_ref, v_ref) -> u``
            over ``dofs``, built from the radii of the scene's obstacle geoms.
        reference: :class:`PathReference` (full configurations).
        dofs: the filtered (planned) joints; the others hold their start.
        physics_dt, control_dt, settle_s: step sizes [s], time after the reference ends.
        move_obstacles: ``(data, t)`` sets the obstacles' poses for time ``t``.
        stall: a :class:`cbfrrt.control.arm.replan.StallWatch` (``stalled(x, x_ref,
            x_end)``, ``replanned()``), or ``None``: no replanning.
        replan: ``(q, centers, radii, attempt) -> (t, q_path) | None``: a new path from the
            measured configuration ``q`` among the spheres as measured now (times from 0;
            it starts at the current time), called when ``stall`` says so.
    """

    def __init__(self, scene, d: mujoco.MjData, make_filter, reference: PathReference,
                 dofs, physics_dt: float, control_dt: float, settle_s: float,
                 move_obstacles: Callable[[mujoco.MjData, float], None] | None = None,
                 stall=None, replan=None):
        m = scene.mj_model
        self.m, self.d, self.ref = m, d, reference
        jids = [m.joint(n).id for n in scene.joint_names]
        self.qadr = np.array([m.jnt_qposadr[j] for j in jids])
        self.act, self.tau = servo_constants(m, jids)
        self.obs = np.array([m.geom(g).id for g in scene.obstacle_geoms], int)
        self.filter_radii = m.geom_size[self.obs, 0].copy()
        self.filter = make_filter(self.filter_radii.copy())
        self.dofs = np.asarray(dofs, int)
        self.move = move_obstacles
        self.n_sub = max(1, int(round(control_dt / physics_dt)))
        self.period = self.n_sub * physics_dt
        self.settle_s, self.t0 = float(settle_s), float(reference.t[0])
        span = reference.t[-1] - reference.t[0] + settle_s
        self.n_steps = int(np.ceil(span / self.period))
        self.stall, self.replan = stall, replan
        self.replans: list[dict] = []  # {"t", "planned"}: every replan asked for
        self.q_cmd = reference.q[0].copy()
        self._table, self._table_k0 = None, 0  # the reference sampled per period
        self.logs: dict[str, list] = {k: [] for k in ("t", "u", "u_ref", "h", "status", "q_cmd")}
        d.qpos[self.qadr] = self.q_cmd
        d.ctrl[self.act] = self.q_cmd
        if self.move is not None:
            self.move(d, d.time)
        mujoco.mj_forward(m, d)

    def reference_at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(q_ref, v_ref)`` at the time of period ``k``'s state, ``k`` periods in (rows
        of a table sampled once per reference, :meth:`PathReference.sample`; read-only)."""
        j = k - self._table_k0
        if self._table is None or not 0 <= j < len(self._table[0]):
            ks = np.arange(k, max(k, self.n_steps) + 2)
            self._table, self._table_k0, j = self.ref.sample(self.t0 + ks * self.period), k, 0
        return self._table[0][j], self._table[1][j]

    def reference(self, k: int) -> np.ndarray:
        """The reference configuration at period ``k``'s state (the monitor's ``qref``)."""
        return self.reference_at(k)[0]

    def command(self, k: int) -> None:
        d, f = self.d, self.filter
        t = d.time
        q = d.qpos[self.qadr]
        q_ref, v_ref = self.reference_at(k - 1)
        dofs = self.dofs
        u = f.step(t, q, d.geom_xpos[self.obs], q_ref[dofs], v_ref[dofs])
        self.q_cmd[dofs] += u * self.period
        ctrl = self.q_cmd.copy()
        ctrl[dofs] += self.tau[dofs] * u
        d.ctrl[self.act] = ctrl
        log = self.logs
        log["t"].append(t)
        log["u"].append(u)
        log["u_ref"].append(f.work.u_ref.copy())
        log["h"].append(f.h.copy())
        log["status"].append(f.stats.status[-1])
        log["q_cmd"].append(self.q_cmd.copy())

    def advance(self) -> str | None:
        m, d = self.m, self.d
        move = self.move
        mujoco.mj_step2(m, d)
        for _ in range(self.n_sub - 1):
            if move is not None:
                move(d, d.time)
            mujoco.mj_step(m, d)
        if move is not None:
            move(d, d.time)
        mujoco.mj_step1(m, d)
        v = float(d.qpos @ d.qpos)  # NaN or inf when some coordinate is (cheaper than isfinite)
        if not math.isfinite(v):
            return f"simulation became unstable at t = {d.time:.3f} s"
        return None

    def after_step(self, k: int) -> bool:
        """Bounded waiting: a stalled arm is planned again from where it stands, among the
        spheres where MuJoCo has them now; the new path starts at this period."""
        if self.stall is None or self.replan is None:
            return False
        d, dofs = self.d, self.dofs
        q = d.qpos[self.qadr].copy()
        if not self.stall.stalled(q[dofs], self.reference_at(k)[0][dofs], self.ref.q[-1, dofs]):
            return False
        self.stall.replanned()
        got = self.replan(q, d.geom_xpos[self.obs].copy(), self.filter_radii.copy(),
                          len(self.replans))
        self.replans.append({"t": float(d.time), "planned": got is not None})
        if got is not None:
            t, path = np.asarray(got[0], float), np.asarray(got[1], float)
            start = self.t0 + k * self.period
            self.ref = PathReference(start + t - t[0], path)
            self._table = None
            self.n_steps = k + int(np.ceil((t[-1] - t[0] + self.settle_s) / self.period))
        return False

    def filter_log(self) -> dict:
        """The filter's record, one row per control step (at the measurement's time):
        ``filter_t``, command ``filter_u``, reference ``filter_u_ref``, every barrier
        value ``filter_h`` and the status ``filter_status`` (0 reference kept, 1 changed,
        2 infeasible)."""
        n, r = self.filter.n, self.filter.n_rows
        log = self.logs
        return {"filter_t": np.array(log["t"], float),
                "filter_u": np.array(log["u"], float).reshape(-1, n),
                "filter_u_ref": np.array(log["u_ref"], float).reshape(-1, n),
                "filter_h": np.array(log["h"], float).reshape(-1, r),
                "filter_status": np.array(log["status"], np.int64)}


def execute_arm_cbf(scene, reference: PathReference, make_filter, dofs, physics_dt: float,
                    control_dt: float, settle_s: float = 1.0,
                    move_obstacles: Callable[[mujoco.MjData, float], None] | None = None,
                    on_step: Callable[[mujoco.MjData], None] | None = None,
                    stall=None, replan=None) -> dict:
    """Run the CBF loop (:class:`CBFServo`) on ``scene`` and log it with
    :class:`cbfrrt.sim.monitors.ArmMonitor`; returns the monitor's arrays (as
    :func:`cbfrrt.sim.arm.scene.execute_arm`), the filter's record
    (:meth:`CBFServo.filter_log`), ``filter`` (its statistics object), ``filter_labels``
    (one per barrier row),
    ``servo_error_rad`` (largest ``|q_cmd - q|``, the servo target before its lead against
    the state it led to), ``replans`` (:attr:`CBFServo.replans`; ``stall``, ``replan``: as
    :class:`CBFServo`), ``wall_time_s`` and
    ``callback_time_s``."""
    m = scene.mj_model
    m.opt.timestep = float(physics_dt)
    d = mujoco.MjData(m)
    ctl = CBFServo(scene, d, make_filter, reference, dofs, physics_dt, control_dt, settle_s,
                   move_obstacles, stall, replan)
    monitor = ArmMonitor(scene, d, ctl.qadr, ctl.reference)
    res = loop.run(ctl.advance, ctl, [monitor], [lambda k: on_step(d)] if on_step else [])
    if res.unstable:
        raise RuntimeError(res.unstable)
    q_cmd = np.array(ctl.logs["q_cmd"][: res.steps], float).reshape(res.steps, -1)
    err = np.abs(q_cmd - res.trajectory["qpos"][1:]).max() if res.steps else 0.0
    return {**res.trajectory, **ctl.filter_log(), "filter": ctl.filter.stats,
            "filter_labels": list(ctl.filter.labels),
            "servo_error_rad": float(err), "replans": ctl.replans, "wall_time_s": res.wall_time_s,
            "callback_time_s": res.observer_time_s}

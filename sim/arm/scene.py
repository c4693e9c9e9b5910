"""MuJoCo scene for an arm among sphere obstacles, and closed-loop execution of a path.

The arm's MJCF file is attached (``dm_control.mjcf``, prefix ``<model name>/``) to a
world with one mocap body per obstacle sphere (mocap, so that mink's collision-pair
filter does not take the obstacles for the base link's parent; and so that the spheres
move on the simulation clock: :func:`update_spheres`, before every physics step, from
the motion models of :mod:`cbfrrt.sim.arm.motion`). :func:`execute_arm`
runs the position servos on the path in :func:`cbfrrt.sim.loop.run`, logged by
:class:`cbfrrt.sim.monitors.ArmMonitor`. ``build_arm_scene(..., visual=True)`` adds a skybox, a
visual-only floor and the camera ``"workspace"``, nothing that moves or collides.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim import loop
from cbfrrt.sim.arm.motion import ConstantVelocity
from cbfrrt.sim.monitors import ArmMonitor

_OBSTACLE_RGBA = (0.55, 0.55, 0.58, 0.6)
CAMERA = "workspace"
_FOVY = 45.0  # [deg] MuJoCo's default camera field of view
# Viewing direction (from the target towards the camera), per robot: the planar arm
# from above, tilted towards -y; Baxter from its front (-y), left (+x), above.
_VIEW_DIR = {"two-link-arm": (0.0, -0.35, 1.0), "baxter": (-0.25, -0.8, 1.0)}


@dataclass(frozen=True)
class MovingObstacle:
    """A sphere the simulation moves: its mocap body, its centre at ``t = 0`` before the
    motion's offset, and the motion (``offset(t) -> (3,)``, :mod:`cbfrrt.sim.arm.motion`)."""

    mocap: int
    center: np.ndarray
    motion: object


@dataclass(frozen=True)
class ArmScene:
    """A compiled arm-with-obstacles model and the names of its parts.

    Attributes:
        mj_model: the compiled scene.
        joint_names: the arm joints (prefixed), in the arm's ``q`` order.
        capsule_geoms: collision capsule geoms (prefixed), in the arm's capsule order.
        obstacle_geoms: one sphere geom per obstacle, in order.
        ee_site: the end-effector site (prefixed).
        moving: the spheres that move (:func:`update_spheres`), empty when all are static.
    """

    mj_model: mujoco.MjModel
    joint_names: tuple[str, ...]
    capsule_geoms: tuple[str, ...]
    obstacle_geoms: tuple[str, ...]
    ee_site: str
    moving: tuple[MovingObstacle, ...] = ()


def update_spheres(scene: ArmScene, data: mujoco.MjData, t: float) -> None:
    """Place every moving sphere's mocap body where its motion has it at time ``t`` [s]
    (call before each physics step with ``t = data.time``; the static ones stay put)."""
    for o in scene.moving:
        data.mocap_pos[o.mocap] = o.center + o.motion.offset(t)


def build_arm_scene(arm, spheres: Sequence[Sphere], visual: bool = False,
                    view_points: np.ndarray | None = None,
                    motions: Sequence | None = None) -> ArmScene:
    """Attach ``arm`` (a :class:`cbfrrt.sim.arm.model.ArmModel`) and add ``spheres`` (world frame).

    ``motions``: one motion model (:mod:`cbfrrt.sim.arm.motion`) or ``None`` (static) per
    sphere; default: each sphere's constant velocity (static when zero). The spheres'
    ``center`` is the position the motion's offset starts from.

    ``visual``: also a skybox, a visual-only floor and the camera :data:`CAMERA` framing
    ``view_points`` ((N, 3) world points [m]; default the arm at ``home`` and the
    spheres) from the robot's viewing direction (module docstring).
    """
    child = mjcf.from_path(str(arm.path))
    prefix = f"{child.model}/"
    scene = mjcf.RootElement(model=f"{arm.name}_scene")
    scene.compiler.angle = "radian"
    scene.compiler.autolimits = True
    scene.worldbody.add("light", pos=[0, 0, 10], dir=[0, 0, -1], directional=True)
    if visual:
        _add_visuals(scene, arm, spheres, view_points)
    scene.worldbody.attach(child)
    names = []
    for i, s in enumerate(spheres):
        body = scene.worldbody.add("body", name=f"obstacle{i}", mocap=True,
                                   pos=np.asarray(s.center, float).tolist())
        body.add("geom", name=f"obstacle{i}", type="sphere", size=[float(s.radius)],
                 rgba=_OBSTACLE_RGBA)
        names.append(f"obstacle{i}")
    model = mujoco.MjModel.from_xml_string(scene.to_xml_string(), scene.get_assets())
    if motions is None:
        motions = [ConstantVelocity(s.velocity) if s.moving else None for s in spheres]
    if len(motions) != len(spheres):
        raise ValueError(f"{len(motions)} motions for {len(spheres)} spheres")
    moving = tuple(
        MovingObstacle(int(model.body_mocapid[model.body(f"obstacle{i}").id]),
                       np.asarray(s.center, float), mo)
        for i, (s, mo) in enumerate(zip(spheres, motions, strict=True)) if mo is not None)
    return ArmScene(
        mj_model=model,
        joint_names=tuple(prefix + n for n in arm.joint_names),
        capsule_geoms=tuple(prefix + c.name for c in arm.capsules),
        obstacle_geoms=tuple(names),
        ee_site=prefix + (arm.ee_site or "ee"),
        moving=moving,
    )


def _look_at(pos: np.ndarray, target: np.ndarray) -> list[float]:
    """MuJoCo ``xyaxes`` of a camera at ``pos`` looking at ``target`` (world z up)."""
    f = target - pos
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    if abs(f @ up) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return [*x.tolist(), *y.tolist()]


def default_view_points(arm, spheres: Sequence[Sphere]) -> np.ndarray:
    """The arm's capsule endpoints at ``home`` and the spheres' bounding-box corners."""
    kin = arm.kinematics()
    p0, p1 = kin.segments(np.asarray(arm.home, float))
    pts = [p0, p1]
    for s in spheres:
        c = np.asarray(s.center, float)
        pts.append(c + s.radius * np.array([[1, 1, 1], [-1, -1, -1]], float))
    return np.concatenate(pts)


def _add_visuals(scene, arm, spheres, view_points) -> None:
    pts = default_view_points(arm, spheres) if view_points is None else np.asarray(
        view_points, float).reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    target = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 0.2)
    d = np.asarray(_VIEW_DIR.get(arm.name, (0.6, -1.0, 0.6)), float)
    d /= np.linalg.norm(d)
    dist = 0.85 * radius / np.sin(np.radians(_FOVY) / 2)
    pos = target + dist * d
    scene.worldbody.add("camera", name=CAMERA, pos=pos.tolist(), xyaxes=_look_at(pos, target),
                        fovy=_FOVY)
    floor_z = min(0.0, float(lo[2])) - 0.05
    size = 2.0 * radius + 1.0
    scene.asset.add("texture", name="skybox", type="skybox", builtin="gradient",
                    rgb1=[0.62, 0.72, 0.85], rgb2=[0.12, 0.14, 0.18], width=64, height=64)
    scene.asset.add("texture", name="floor", type="2d", builtin="checker",
                    rgb1=[0.5, 0.5, 0.48], rgb2=[0.4, 0.4, 0.38], width=256, height=256)
    scene.asset.add("material", name="floor", texture="floor",
                    texrepeat=[max(1.0, size / 0.5)] * 2, reflectance=0.0)
    scene.worldbody.add("geom", name="floor", type="plane", material="floor",
                        pos=[float(target[0]), float(target[1]), floor_z], size=[size, size, 0.1],
                        contype=0, conaffinity=0)
    g = scene.visual.get_children("global")
    g.offwidth, g.offheight = 1280, 960
    # Software (llvmpipe) rendering: no shadow maps, no multisampling (as sim.scene).
    scene.visual.quality.shadowsize = 0
    scene.visual.quality.offsamples = 0


def execute_arm(arm, spheres: Sequence[Sphere], path_t, path_q, physics_dt: float,
                control_dt: float, settle_s: float = 1.0, scene: ArmScene | None = None,
                on_step: Callable[[mujoco.MjData], None] | None = None) -> dict:
    """Track a joint-space path with the position servos in MuJoCo.

    Args:
        arm: :class:`cbfrrt.sim.arm.model.ArmModel`.
        spheres: obstacles (world frame).
        path_t: times ``(K,)`` [s]; path_q: full configurations ``(K, dof)`` [rad].
        physics_dt, control_dt: step sizes [s]; the servo targets are updated every
            ``control_dt`` to the path interpolated at that time (held after the end).
        settle_s: simulated time after the path's end.
        scene: a scene from :func:`build_arm_scene` with these ``spheres`` (e.g. one
            built with ``visual=True`` for a video); default: built here.
        on_step: called with the ``MjData`` after every control step (and once at the
            start), e.g. to capture video frames; its time is not counted in
            ``wall_time_s``.

    Returns:
        ``dict(t (T,), qpos (T, dof), qref (T, dof), link_clearance (T, L) [min over
        obstacles], contacts (T,) [arm-obstacle contacts], segments (T, L, 2, 3)
        [capsule axis endpoints, world], ee (T, 3) [end-effector site, world],
        wall_time_s, callback_time_s)``, sampled every control step.
    """
    if scene is None:
        scene = build_arm_scene(arm, spheres)
    m = scene.mj_model
    m.opt.timestep = float(physics_dt)
    d = mujoco.MjData(m)
    servo = JointServo(scene, d, path_t, path_q, physics_dt, control_dt, settle_s)
    monitor = ArmMonitor(scene, d, servo.qadr, servo.reference)
    res = loop.run(servo.advance, servo, [monitor],
                   [lambda k: on_step(d)] if on_step is not None else [])
    if res.unstable:
        raise RuntimeError(res.unstable)
    return {**res.trajectory, "wall_time_s": res.wall_time_s,
            "callback_time_s": res.observer_time_s}


class JointServo:
    """The position servos' targets: the path interpolated at each control step, held
    after its end, for ``settle_s`` more (a :class:`cbfrrt.sim.loop.Controller`)."""

    def __init__(self, scene: ArmScene, d: mujoco.MjData, path_t, path_q, physics_dt: float,
                 control_dt: float, settle_s: float):
        m = scene.mj_model
        self.m, self.d, self.scene = m, d, scene
        self.path_t = np.asarray(path_t, float)
        self.path_q = np.asarray(path_q, float)
        self.qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in scene.joint_names])
        self.act = np.array([[i for i in range(m.nu) if m.actuator_trnid[i, 0] == m.joint(n).id][0]
                             for n in scene.joint_names])
        self.physics_dt = physics_dt
        self.n_sub = max(1, int(round(control_dt / physics_dt)))
        t_end = self.path_t[-1] - self.path_t[0] + settle_s
        self.n_steps = int(np.ceil(t_end / (self.n_sub * physics_dt)))
        self._refs: dict[int, np.ndarray] = {}
        d.qpos[self.qadr] = self.path_q[0]
        d.ctrl[self.act] = self.path_q[0]
        update_spheres(scene, d, d.time)
        mujoco.mj_forward(m, d)

    def reference(self, c: int) -> np.ndarray:
        """The servo targets of control step ``c`` (the path at ``c`` control periods)."""
        if c not in self._refs:
            t = c * self.n_sub * self.physics_dt
            self._refs = {c: np.array([np.interp(self.path_t[0] + t, self.path_t, self.path_q[:, j])
                                       for j in range(self.path_q.shape[1])])}
        return self._refs[c]

    def command(self, k: int) -> None:
        self.d.ctrl[self.act] = self.reference(k - 1)

    def advance(self) -> str | None:
        for _ in range(self.n_sub):
            update_spheres(self.scene, self.d, self.d.time)
            mujoco.mj_step(self.m, self.d)
        if not np.all(np.isfinite(self.d.qpos)):
            return f"simulation became unstable at t = {self.d.time:.3f} s"
        return None

    def after_step(self, k: int) -> bool:
        return False

"""MuJoCo testbed for planar mobile robots among moving circular obstacles.

Assembled with ``dm_control.mjcf`` and compiled once: one differential-drive robot per
:class:`DiffDriveSpec` (``assets/diffdrive``, scaled to its radius, prefix ``robot{i}/``,
free joint), one mocap cylinder per :class:`cbfrrt.planning.geometry.Circle` (moved to
``circle.center_at(data.time)`` before every physics step), goal discs that do not collide,
a floor, a light and the top-down orthographic camera ``top``. Units: metres, seconds,
radians; poses are ``(x, y, yaw)`` in the world frame.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

from cbfrrt.control.mobile.lookahead import (
    saturate_wheel_speeds,
    unicycle_from_wheels,
    wheel_speeds,
)
from cbfrrt.planning.geometry import Circle
from cbfrrt.sim.assets import ASSETS_DIR
from cbfrrt.sim.mobile import clearance_kernel as _ck
from cbfrrt.sim.mobile import state_kernel as _sk
from cbfrrt.sim.mobile.light import light_mjcf

DIFFDRIVE_XML = ASSETS_DIR / "diffdrive" / "diffdrive.xml"

# Collision bits, as in diffdrive.xml: bit 0 = floor contact (wheels, casters), bit 1 =
# bodies (chassis, obstacles).  The floor accepts both, so a tipped chassis still lands on it.
_FLOOR_CONTYPE, _FLOOR_CONAFFINITY = 1, 3
_BODY_BITS = 2

_GROUP_VISUAL, _GROUP_COLLISION = 2, 3
_OBSTACLE_RGBA = (0.55, 0.55, 0.58, 1.0)
_GOAL_RGBA = (0.1, 0.75, 0.2, 0.35)
_BOUNDS_RGBA = (0.35, 0.35, 0.35, 1.0)
_FLOOR_RGBA = (0.93, 0.93, 0.93, 1.0)
_GRID_RGBA = (0.78, 0.78, 0.78, 1.0)
_GOAL_THICKNESS = 0.002  # [m] disc height; only drawn, never collides
OFFSCREEN_SIZE = (2560, 1600)  # offscreen framebuffer: the largest video the schema allows
_MIN_ASPECT = 4.0 / 3.0  # narrowest frame the top camera must fit the workspace into
_CAMERA_MARGIN = 1.08  # fraction of the workspace extent the top camera shows
_MAX_ORTHO_FOVY = 170.0  # [m] widest orthographic view (MuJoCo refuses fovy >= 180)
_WIDE_FOVY = 45.0  # [deg] the perspective top camera of a wider workspace


class SimulationUnstable(RuntimeError):
    """The physics state is no longer trustworthy (non-finite values or MuJoCo warnings)."""


@dataclass(frozen=True)
class _Reference:
    """Numbers of the reference robot, read from ``diffdrive.xml`` (the only place they live)."""

    radius: float  # chassis radius [m]
    wheel_radius: float  # [m]
    track: float  # distance between the wheel contact points [m]
    max_wheel_speed: float  # ctrlrange of the wheel motors [rad/s]
    kv: float  # velocity-servo gain [N m s/rad]
    max_torque: float  # motor force range [N m]
    wheel_damping: float  # [N m s/rad]
    wheel_armature: float  # [kg m^2]

    @property
    def max_speed(self) -> float:
        """Rim speed at the motor limit [m/s]."""
        return self.max_wheel_speed * self.wheel_radius


@functools.lru_cache(maxsize=1)
def reference_robot() -> _Reference:
    """Parse ``diffdrive.xml`` once and return its reference numbers."""
    model = mujoco.MjModel.from_xml_path(str(DIFFDRIVE_XML))
    chassis = model.geom("chassis")
    wheel = model.geom("left_wheel")
    left = model.body("left_wheel")
    right = model.body("right_wheel")
    motor = model.actuator("left_wheel")
    dof = model.joint("left_wheel").dofadr[0]
    return _Reference(
        radius=float(chassis.size[0]),
        wheel_radius=float(wheel.size[0]),
        track=float(left.pos[1] - right.pos[1]),
        max_wheel_speed=float(motor.ctrlrange[1]),
        kv=float(motor.gainprm[0]),
        max_torque=float(motor.forcerange[1]),
        wheel_damping=float(model.dof_damping[dof]),
        wheel_armature=float(model.dof_armature[dof]),
    )


@dataclass(frozen=True)
class DiffDriveSpec:
    """One differential-drive robot of the scene.

    ``radius`` [m] is the chassis (barrier) radius; the chassis, casters and masses scale with
    it from the reference robot (radius 0.1 m).  ``wheel_radius`` and ``track`` default to the
    reference proportions (0.3 and 1.4 times ``radius``); ``max_speed`` [m/s] is the wheel rim
    speed at the motor limit and defaults to the reference 2.1 m/s for every radius.
    """

    name: str
    radius: float
    start_xy: tuple[float, float]
    start_yaw: float = 0.0
    rgba: tuple[float, float, float, float] = (0.2, 0.45, 0.85, 1.0)
    wheel_radius: float | None = None
    track: float | None = None
    max_speed: float | None = None
    model: str = "wheeled"  # or "light" (cbfrrt.sim.mobile.light): the same limits

    def __post_init__(self) -> None:
        if self.model not in ("wheeled", "light"):
            raise ValueError(f'model must be "wheeled" or "light", got {self.model!r}')
        ref = reference_robot()
        scale = float(self.radius) / ref.radius
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be positive and finite, got {self.radius}")
        xy = tuple(float(c) for c in self.start_xy)
        if len(xy) != 2 or not all(math.isfinite(c) for c in xy):
            raise ValueError(f"start_xy must be two finite numbers, got {self.start_xy}")
        rgba = tuple(float(c) for c in self.rgba)
        if len(rgba) != 4:
            raise ValueError(f"rgba must have 4 components, got {self.rgba}")
        resolved = {
            "radius": float(self.radius),
            "start_xy": xy,
            "start_yaw": float(self.start_yaw),
            "rgba": rgba,
            "wheel_radius": ref.wheel_radius * scale
            if self.wheel_radius is None
            else float(self.wheel_radius),
            "track": ref.track * scale if self.track is None else float(self.track),
            "max_speed": ref.max_speed if self.max_speed is None else float(self.max_speed),
        }
        for key in ("wheel_radius", "track", "max_speed"):
            if not (math.isfinite(resolved[key]) and resolved[key] > 0):
                raise ValueError(f"{key} must be positive and finite, got {resolved[key]}")
        for key, value in resolved.items():
            object.__setattr__(self, key, value)

    @property
    def max_wheel_speed(self) -> float:
        """Wheel speed limit [rad/s]."""
        return self.max_speed / self.wheel_radius

    @property
    def max_omega(self) -> float:
        """Yaw rate [rad/s] when turning in place at the wheel limit."""
        return 2.0 * self.max_speed / self.track


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def _scale_attr(element, name: str, factor: float) -> None:
    value = getattr(element, name)
    if value is not None:
        setattr(element, name, np.asarray(value, dtype=float) * factor)


def _scale_body_contents(body, length: float, mass: float) -> None:
    """Scale the geoms, sites and inertial that belong to ``body`` itself (not its children)."""
    for child in body.all_children():
        if child.tag in ("geom", "site"):
            _scale_attr(child, "pos", length)
            _scale_attr(child, "size", length)
        elif child.tag == "inertial":
            _scale_attr(child, "pos", length)
            _scale_attr(child, "mass", mass)
            _scale_attr(child, "diaginertia", mass * length**2)


def _robot_mjcf(spec: DiffDriveSpec, index: int) -> mjcf.RootElement:
    """The reference robot scaled to ``spec``, without free joint and keyframes (see README)."""
    ref = reference_robot()
    robot = mjcf.from_path(str(DIFFDRIVE_XML))
    robot.model = f"robot{index}"
    # A free joint must sit on a top-level body: the scene puts it on the attachment frame.
    # The keyframe is dropped because the scene's qpos is longer than the robot's.
    robot.find("body", "base").freejoint.remove()
    for key in robot.find_all("key"):
        key.remove()

    s = spec.radius / ref.radius  # chassis length scale
    sw = spec.wheel_radius / ref.wheel_radius  # wheel length scale
    _scale_body_contents(robot.find("body", "base"), s, s**3)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        wheel = robot.find("body", f"{side}_wheel")
        _scale_body_contents(wheel, sw, sw**3)
        wheel.pos = [0.0, sign * spec.track / 2.0, spec.wheel_radius]
        # Drive sized to the robot: the servo's linear-equivalent gain kv / r^2 and its force
        # limit tau / r scale with the robot mass (s^3), so the time constants and the peak
        # acceleration do not depend on the size.
        joint = robot.find("joint", f"{side}_wheel")
        joint.damping = ref.wheel_damping * s**3 * sw**2
        joint.armature = ref.wheel_armature * s**3 * sw**2
        motor = robot.find("actuator", f"{side}_wheel")
        motor.kv = ref.kv * s**3 * sw**2
        torque = ref.max_torque * s**3 * sw
        motor.forcerange = [-torque, torque]
        motor.ctrlrange = [-spec.max_wheel_speed, spec.max_wheel_speed]
    robot.find("geom", "chassis_visual").rgba = list(spec.rgba)
    return robot


def _add_scene_defaults(root: mjcf.RootElement) -> None:
    visual = root.default.add("default", dclass="visual")
    visual.geom.set_attributes(contype=0, conaffinity=0, group=_GROUP_VISUAL, density=0)
    collision = root.default.add("default", dclass="collision")
    collision.geom.set_attributes(
        contype=_BODY_BITS, conaffinity=_BODY_BITS, group=_GROUP_COLLISION, density=0
    )


def _grid_cell(extent: float) -> float:
    """A round floor-grid cell [m] (1, 10, ...) giving about 4 to 40 cells across ``extent``."""
    return 10.0 ** math.floor(math.log10(max(extent, 1e-3) / 4.0))


def _grid_lines(lo: float, hi: float, cell: float) -> list[float]:
    """Multiples of ``cell`` strictly inside ``(lo, hi)`` (the outline draws the ends)."""
    k0, k1 = math.floor(lo / cell) + 1, math.ceil(hi / cell) - 1
    return [k * cell for k in range(k0, k1 + 1) if lo < k * cell < hi]


def _add_environment(root: mjcf.RootElement, bounds: tuple[float, float, float, float]) -> None:
    xmin, xmax, ymin, ymax = bounds
    cx, cy = (xmin + xmax) / 2.0, (ymin + ymax) / 2.0
    width, height = xmax - xmin, ymax - ymin
    extent = max(width, height)

    root.visual.quality.shadowsize = 0
    root.visual.quality.offsamples = 0
    offscreen = getattr(root.visual, "global")  # `global` is a Python keyword
    offscreen.offwidth, offscreen.offheight = OFFSCREEN_SIZE
    root.visual.headlight.ambient = [0.35, 0.35, 0.35]
    root.visual.headlight.diffuse = [0.3, 0.3, 0.3]
    root.visual.headlight.specular = [0.0, 0.0, 0.0]
    # Near/far planes are fractions of the extent; set it from the workspace, not the geoms.
    root.statistic.center = [cx, cy, 0.0]
    root.statistic.extent = math.hypot(width, height)

    cell = _grid_cell(extent)
    # An untextured floor with the grid as thin strips: a textured plane costs ~7 ms a
    # 640x640 frame with the software rasteriser, the strips ~0.3 ms.
    root.asset.add("material", name="floor", rgba=list(_FLOOR_RGBA), reflectance=0.0)
    # size[2] of a plane is its rendering grid spacing: a fine one costs ~10 ms a frame.
    half = [width / 2.0 + extent, height / 2.0 + extent, cell]
    root.worldbody.add(
        "geom", name="floor", type="plane", size=half, pos=[cx, cy, 0.0], material="floor",
        contype=_FLOOR_CONTYPE, conaffinity=_FLOOR_CONAFFINITY, condim=3,
    )  # fmt: skip
    root.worldbody.add(
        "light", name="sun", type="directional", pos=[cx, cy, 5.0], dir=[0.0, 0.0, -1.0],
        castshadow=False, diffuse=[0.35, 0.35, 0.35], specular=[0.0, 0.0, 0.0],
    )  # fmt: skip
    # Workspace outline: four thin non-colliding strips on the floor.
    t = 0.004 * extent
    for k, (px, py, sx, sy) in enumerate([
        (cx, ymin, width / 2 + t, t), (cx, ymax, width / 2 + t, t),
        (xmin, cy, t, height / 2 + t), (xmax, cy, t, height / 2 + t),
    ]):  # fmt: skip
        root.worldbody.add(
            "geom", name=f"bounds{k}", dclass="visual", type="box", size=[sx, sy, 0.001],
            pos=[px, py, 0.001], rgba=list(_BOUNDS_RGBA),
        )  # fmt: skip
    # Floor grid: lines every `cell` metres over the workspace, under its outline.
    w = 0.0015 * extent
    for k, x in enumerate(_grid_lines(xmin, xmax, cell)):
        root.worldbody.add("geom", name=f"grid_x{k}", dclass="visual", type="box",
                           size=[w, height / 2.0, 0.0005], pos=[x, cy, 0.0005],
                           rgba=list(_GRID_RGBA))  # fmt: skip
    for k, y in enumerate(_grid_lines(ymin, ymax, cell)):
        root.worldbody.add("geom", name=f"grid_y{k}", dclass="visual", type="box",
                           size=[width / 2.0, w, 0.0005], pos=[cx, y, 0.0005],
                           rgba=list(_GRID_RGBA))  # fmt: skip
    _add_top_camera(root, cx, cy, _CAMERA_MARGIN * max(height, width / _MIN_ASPECT), extent)


def _add_top_camera(root, cx: float, cy: float, visible: float, extent: float) -> None:
    """The camera ``top``, looking down on ``(cx, cy)`` and showing ``visible`` metres of
    height (the workspace fits a 4:3 frame or wider). Orthographic (fovy is that height),
    but MuJoCo caps fovy below 180: a wider workspace gets a perspective camera of
    ``_WIDE_FOVY`` degrees, placed where it shows the same (a flat floor looks the same)."""
    if visible <= _MAX_ORTHO_FOVY:
        root.worldbody.add(
            "camera", name="top", pos=[cx, cy, 2.0 * extent], quat=[1.0, 0.0, 0.0, 0.0],
            projection="orthographic", fovy=visible,
        )  # fmt: skip
        return
    height = visible / (2.0 * math.tan(math.radians(_WIDE_FOVY) / 2.0))
    root.worldbody.add("camera", name="top", pos=[cx, cy, height], quat=[1.0, 0.0, 0.0, 0.0],
                       projection="perspective", fovy=_WIDE_FOVY)  # fmt: skip


def build_mobile_scene(
    robots: Sequence[DiffDriveSpec],
    obstacles: Sequence[Circle],
    bounds: tuple[float, float, float, float],
    goals: Sequence[tuple[Sequence[float], float]] = (),
    physics_dt: float = 0.002,
    obstacle_height: float = 0.3,
) -> MobileScene:
    """Assemble and compile the scene.

    Args:
        robots: one spec per robot; robot ``i`` gets the name prefix ``robot{i}/``.
        obstacles: moving discs; obstacle ``j`` is the mocap body ``obstacle{j}``.
        bounds: workspace ``(xmin, xmax, ymin, ymax)`` [m], framed by the camera ``top``.
        goals: ``((x, y), radius)`` goal regions, drawn as discs, never colliding.
        physics_dt: MuJoCo time step [s].
        obstacle_height: obstacle cylinder height [m].
    """
    xmin, xmax, ymin, ymax = (float(b) for b in bounds)
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"bounds must be (xmin, xmax, ymin, ymax) with max > min, got {bounds}")
    if not physics_dt > 0:
        raise ValueError(f"physics_dt must be positive, got {physics_dt}")
    if not obstacle_height > 0:
        raise ValueError(f"obstacle_height must be positive, got {obstacle_height}")
    robots = tuple(robots)
    obstacles = tuple(obstacles)
    goals = tuple((np.asarray(xy, dtype=float).reshape(2), float(r)) for xy, r in goals)

    root = mjcf.RootElement(model="mobile_scene")
    root.option.timestep = physics_dt
    # Same as diffdrive.xml (README): implicit servo damping, rotation-invariant friction.
    root.option.integrator = "implicitfast"
    root.option.cone = "elliptic"
    _add_scene_defaults(root)
    _add_environment(root, (xmin, xmax, ymin, ymax))

    _add_bodies(root, robots, obstacles, goals, obstacle_height)
    xml, assets = root.to_xml_string(), root.get_assets()
    render_model = mujoco.MjModel.from_xml_string(xml, assets)
    return MobileScene(physics_model(xml, assets), robots, obstacles, (xmin, xmax, ymin, ymax),
                       goals, render_model=render_model)


def _add_bodies(root, robots, obstacles, goals, obstacle_height: float) -> None:
    """Goal discs (visual only), one mocap cylinder per obstacle, the robots' free bodies."""
    for k, (xy, radius) in enumerate(goals):
        root.worldbody.add(
            "geom", name=f"goal{k}", dclass="visual", type="cylinder",
            size=[radius, _GOAL_THICKNESS / 2.0], pos=[xy[0], xy[1], _GOAL_THICKNESS / 2.0],
            rgba=list(_GOAL_RGBA),
        )  # fmt: skip
    for j, circle in enumerate(obstacles):
        body = root.worldbody.add(
            "body", name=f"obstacle{j}", mocap=True, pos=[*circle.center_at(0.0), 0.0]
        )
        size = [circle.radius, obstacle_height / 2.0]
        pos = [0.0, 0.0, obstacle_height / 2.0]
        # One geom collides and is drawn: a plain cylinder has no simpler collision shape,
        # and every extra geom costs kinematics in every physics step.
        body.add("geom", name=f"obstacle{j}", dclass="collision", type="cylinder", size=size,
                 pos=pos, group=_GROUP_VISUAL, rgba=list(_OBSTACLE_RGBA))  # fmt: skip
    for i, spec in enumerate(robots):
        if spec.model == "light":  # planar joints on the body, absolute (x, y, yaw)
            root.worldbody.attach(light_mjcf(spec, i, reference_robot()))
            continue
        frame = root.worldbody.attach(_robot_mjcf(spec, i))
        frame.pos = [spec.start_xy[0], spec.start_xy[1], 0.0]
        frame.quat = _yaw_quat(spec.start_yaw)
        frame.add("freejoint")


def physics_model(xml: str, assets: dict | None = None) -> mujoco.MjModel:
    """The scene without its visual-only geoms (``contype = conaffinity = 0``): what is
    stepped.  They have no mass (``density = 0``) and never collide, so the motion is the
    same bit for bit (``tests/sim/test_sim_scene.py``), while every physics step skips their
    kinematics (~5 % of a step here); the full model is kept for rendering
    (:meth:`MobileScene.render_data`)."""
    spec = mujoco.MjSpec.from_string(xml, assets=assets or {})
    for geom in list(spec.geoms):
        if geom.contype == 0 and geom.conaffinity == 0:
            spec.delete(geom)
    return spec.compile()


class MobileScene:
    """A compiled mobile-robot scene and the queries the experiments need.

    ``step`` keeps every obstacle exactly on ``circle.center_at(data.time)`` at the start of
    each physics step.  The queries ``clearances`` and ``count_robot_contacts`` first recompute
    positions and contacts at the current ``(qpos, data.time)`` with ``mj_fwdPosition``; this
    does not change the trajectory.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        robots: Sequence[DiffDriveSpec],
        obstacles: Sequence[Circle],
        bounds: tuple[float, float, float, float],
        goals: Sequence[tuple[np.ndarray, float]] = (),
        render_model: mujoco.MjModel | None = None,
    ) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        # What videos draw: the full model (visual geoms too) posed like ``data``.
        self.render_model = model if render_model is None else render_model
        self._render_data = None
        self.robots = tuple(robots)
        self.obstacles = tuple(obstacles)
        self.bounds = tuple(bounds)
        self.goals = tuple(goals)
        self._index_robots(model)
        self._index_obstacles(model)
        self._index_pairs(model)
        xmin, xmax, ymin, ymax = self.bounds
        self._distmax = 10.0 * (math.hypot(xmax - xmin, ymax - ymin) + 1.0)
        self.reset()

    def _index_robots(self, m: mujoco.MjModel) -> None:
        """Addresses of every robot's free joint, wheel actuators and collision geoms."""
        self._qadr = np.empty(self.n_robots, dtype=int)
        self._vadr = np.empty(self.n_robots, dtype=int)
        self._act = np.empty((self.n_robots, 2), dtype=int)
        self.chassis_geom_ids = np.empty(self.n_robots, dtype=int)
        self._geom_robot = np.full(m.ngeom, -1, dtype=int)
        self._light = [r.model == "light" for r in self.robots]
        self._light_act = {}
        for i in range(self.n_robots):
            frame = m.body(f"robot{i}/").id
            if self._light[i]:  # slide x, slide y, hinge yaw: qpos/qvel (x, y, yaw)
                joint = m.joint(f"robot{i}/x").id
                self._qadr[i], self._vadr[i] = m.jnt_qposadr[joint], m.jnt_dofadr[joint]
                self._light_act[i] = tuple(m.actuator(f"robot{i}/{a}").id
                                           for a in ("x", "y", "yaw"))
                self._act[i] = self._light_act[i][:2]
            else:
                joint = m.body_jntadr[frame]
                if m.body_jntnum[frame] != 1 or m.jnt_type[joint] != mujoco.mjtJoint.mjJNT_FREE:
                    raise RuntimeError(f"robot{i}: expected one free joint on the attachment frame")
                self._qadr[i] = m.jnt_qposadr[joint]
                self._vadr[i] = m.jnt_dofadr[joint]
                self._act[i] = [m.actuator(f"robot{i}/{side}_wheel").id
                                for side in ("left", "right")]
            self.chassis_geom_ids[i] = m.geom(f"robot{i}/chassis").id
            in_robot = np.flatnonzero(m.body_rootid[m.geom_bodyid] == frame)
            collides = (m.geom_contype[in_robot] | m.geom_conaffinity[in_robot]) != 0
            self._geom_robot[in_robot[collides]] = i

    def _index_obstacles(self, m: mujoco.MjModel) -> None:
        """The obstacles' geoms and mocap bodies (moved every physics step)."""
        self.obstacle_geom_ids = np.array(
            [m.geom(f"obstacle{j}").id for j in range(self.n_obstacles)], dtype=int
        )
        self._geom_obstacle = np.zeros(m.ngeom, dtype=bool)
        self._geom_obstacle[self.obstacle_geom_ids] = True
        mocap = [m.body_mocapid[m.body(f"obstacle{j}").id] for j in range(self.n_obstacles)]
        if mocap != list(range(self.n_obstacles)):
            raise RuntimeError(f"obstacle mocap ids are not 0..M-1: {mocap}")
        # A view into data.mocap_pos: writing it moves the obstacles, with no per-body loop.
        self._mocap_xy = self.data.mocap_pos[: self.n_obstacles, :2]
        self._c0 = np.array([c.center_at(0.0) for c in self.obstacles]).reshape(-1, 2)
        self._vel = np.array([c.velocity for c in self.obstacles], dtype=float).reshape(-1, 2)
        self._moving = bool(np.any(self._vel != 0.0))
        self._tmp = np.empty_like(self._c0)
        self._dt = float(m.opt.timestep)

    def _index_pairs(self, m: mujoco.MjModel) -> None:
        """Geom pairs, buffers and live views of the per-step queries."""
        # Geom pairs of the clearance queries, and contact pair kinds (1 robot-obstacle,
        # 2 robot-robot, 0 anything else) for the contact count.
        R = self.n_robots
        self._ro_pairs = [(int(gi), int(gj)) for gi in self.chassis_geom_ids
                          for gj in self.obstacle_geom_ids]
        iu = np.triu_indices(R, 1)
        self._rr_index = iu
        self._rr_ik = list(zip(iu[0].tolist(), iu[1].tolist(), strict=True))
        cg = self.chassis_geom_ids.tolist()
        self._rr_pairs = [(cg[i], cg[k]) for i, k in self._rr_ik]
        rob, obst = self._geom_robot, self._geom_obstacle
        kind = np.zeros((m.ngeom, m.ngeom), np.int8)
        kind[(rob[:, None] >= 0) & obst[None, :]] = 1
        kind[obst[:, None] & (rob[None, :] >= 0)] = 1
        kind[(rob[:, None] >= 0) & (rob[None, :] >= 0) & (rob[:, None] != rob[None, :])] = 2
        self._pair_kind = kind
        self._qadr_list = self._qadr.tolist()
        self._vadr_list = self._vadr.tolist()
        self._geom_xpos = self.data.geom_xpos
        self._chassis_geoms = self.chassis_geom_ids.tolist()
        self._obst_geoms = self.obstacle_geom_ids.tolist()
        self._rbound_robot_arr = m.geom_rbound[self.chassis_geom_ids].copy()
        self._rbound_obst_arr = m.geom_rbound[self.obstacle_geom_ids].copy()
        M_ = self.n_obstacles
        self._lb_bufs = (np.empty((R, M_)), np.empty((R, M_), np.int64),
                         np.empty(len(self._rr_ik)), np.empty(len(self._rr_ik), np.int64))
        self._contact_screen = float(np.max(m.geom_margin, initial=0.0)) + 1e-3
        self._act_list = [tuple(a) for a in self._act.tolist()]
        self._wheel_geom = [(float(r.wheel_radius), float(r.track), float(r.max_wheel_speed))
                            for r in self.robots]
        self._ctrl = self.data.ctrl
        # Every robot's addresses and drive as arrays: the batched reads and writes
        # (sim.mobile.state_kernel), one compiled call per control period.
        act3 = np.full((R, 3), -1, np.int64)
        for i in range(R):
            act3[i, : 3 if self._light[i] else 2] = (self._light_act[i] if self._light[i]
                                                     else self._act[i])
        self.index = _sk.RobotIndex(self._qadr.astype(np.int64), self._vadr.astype(np.int64),
                                    np.array(self._light, bool).reshape(R), act3)
        self.wheels = _sk.Wheels(*(np.array(c, float).reshape(R)
                                   for c in zip(*self._wheel_geom, strict=True))) if R else \
            _sk.Wheels(np.zeros(0), np.zeros(0), np.zeros(0))
        # Live views into data (valid for its lifetime): the per-step stability check.
        self._warnings = self.data.warning.number
        self._qpos, self._qvel, self._qacc = self.data.qpos, self.data.qvel, self.data.qacc

    # ------------------------------------------------------------------ sizes and time
    @property
    def n_robots(self) -> int:
        return len(self.robots)

    @property
    def n_obstacles(self) -> int:
        return len(self.obstacles)

    @property
    def time(self) -> float:
        """Simulation time [s]."""
        return float(self.data.time)

    @property
    def physics_dt(self) -> float:
        return float(self.model.opt.timestep)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Robots at their start poses and at rest, obstacles at their ``t = 0`` centres."""
        mujoco.mj_resetData(self.model, self.data)
        self.place_obstacles(0.0)
        for i, spec in enumerate(self.robots):
            self._write_pose(i, spec.start_xy[0], spec.start_xy[1], spec.start_yaw)
        self._forward()

    def set_robot_pose(self, i: int, x: float, y: float, yaw: float) -> None:
        """Teleport robot ``i`` to ``(x, y, yaw)`` on the floor, at rest, and recompute."""
        self._write_pose(i, x, y, yaw)
        self._forward()

    def _forward(self) -> None:
        """Everything at the current state, then the first half of the next step (see step)."""
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_step1(self.model, self.data)

    def _write_pose(self, i: int, x: float, y: float, yaw: float) -> None:
        q, v = self._qadr[i], self._vadr[i]
        if self._light[i]:
            self.data.qpos[q : q + 3] = [x, y, yaw]
            self.data.qvel[v : v + 3] = 0.0
            self.data.ctrl[list(self._light_act[i])] = 0.0
            return
        self.data.qpos[q : q + 7] = [x, y, 0.0, *_yaw_quat(yaw)]
        self.data.qvel[v : v + 6] = 0.0
        self.data.ctrl[self._act[i]] = 0.0

    def place_obstacles(self, t: float) -> None:
        """The obstacles' mocap bodies to their centres ``c0 + v t`` (no forward pass)."""
        np.multiply(self._vel, t, out=self._tmp)
        np.add(self._c0, self._tmp, out=self._mocap_xy)

    # ------------------------------------------------------------------ commands
    def set_unicycle_command(self, i: int, v: float, omega: float) -> tuple[float, float]:
        """Command robot ``i`` to forward speed ``v`` [m/s] and yaw rate ``omega`` [rad/s].

        Converted to wheel speeds with :func:`cbfrrt.control.mobile.lookahead.wheel_speeds`; when a wheel
        would exceed its limit both are scaled by one factor, which keeps the curvature
        ``omega / v``.  Returns the ``(v, omega)`` actually sent.
        """
        r, b, w_max = self._wheel_geom[i]
        left, right = wheel_speeds(v, omega, r, b)
        left, right = saturate_wheel_speeds(left, right, w_max)
        ctrl = self._ctrl
        if self._light[i]:  # the same saturated command, as world velocity and yaw rate
            v_s, w_s = unicycle_from_wheels(left, right, r, b)
            yaw = float(self._qpos[self._qadr_list[i] + 2])
            ax, ay, aw = self._light_act[i]
            ctrl[ax], ctrl[ay], ctrl[aw] = v_s * math.cos(yaw), v_s * math.sin(yaw), w_s
            return v_s, w_s
        a_left, a_right = self._act_list[i]
        ctrl[a_left], ctrl[a_right] = left, right
        return unicycle_from_wheels(left, right, r, b)

    def set_unicycle_commands(self, v, omega) -> np.ndarray:
        """:meth:`set_unicycle_command` of every robot at once (``v``, ``omega`` of shape
        ``(R,)``), one compiled call with the same arithmetic
        (:func:`cbfrrt.sim.mobile.state_kernel.write_commands`); returns the ``(R, 2)`` sent."""
        sent = np.empty((self.n_robots, 2))
        _sk.write_commands(np.ascontiguousarray(v, float), np.ascontiguousarray(omega, float), self._qpos,
                           self.index, self.wheels, self._ctrl, sent)
        return sent

    def step(self, n_steps: int = 1) -> None:
        """Advance ``n_steps`` physics steps, moving the obstacles exactly before each one.

        Before every physics step the obstacle mocap positions are set to
        ``center_at(data.time)`` (computed from the time, so no drift accumulates).  The
        steps are split as MuJoCo allows (``mj_step1``: positions, velocities, contacts;
        ``mj_step2``: actuation, constraint forces, integration; together bit for bit one
        ``mj_step``, ``tests/sim/test_sim_scene.py``): the scene always rests after an
        ``mj_step1``, so positions and contacts are those of the current state (the
        clearance and contact queries need no recomputation) and the command set in
        between enters the pending step's actuation.  On return the obstacles sit at
        ``center_at(data.time)`` of the new time.
        """
        m, d = self.model, self.data
        if n_steps <= 0:
            return
        mujoco.mj_step2(m, d)  # the step whose first half ran at the end of the last call
        if not self._moving:
            if n_steps > 1:
                mujoco.mj_step(m, d, n_steps - 1)
        else:
            # Centres for the whole batch in one vectorised expression; the loop only
            # copies.  times[k] is data.time before step k (the last: after the batch) bit
            # for bit: MuJoCo adds the time step once per step, as the float sum here.
            # (np.add.accumulate adds in order, one term at a time: the same floats.)
            times = np.full(n_steps, self._dt)
            times[0] = d.time
            np.add.accumulate(times, out=times)
            centres = self._c0 + self._vel * times[:, None, None]
            xy, mj_step = self._mocap_xy, mujoco.mj_step
            for row in centres[:-1]:
                xy[...] = row
                mj_step(m, d)
            xy[...] = centres[-1]  # = center_at(data.time) of the new time
        mujoco.mj_step1(m, d)

    # ------------------------------------------------------------------ queries
    def joint_addresses(self, i: int) -> tuple[int, int]:
        """``(qpos, qvel)`` addresses of robot ``i``'s joints: its free joint (wheeled) or
        its ``x`` slide, followed by ``y`` and the yaw hinge (light)."""
        return int(self._qadr[i]), int(self._vadr[i])

    def robot_pose(self, i: int) -> tuple[float, float, float]:
        """``(x, y, yaw)`` of robot ``i``'s chassis centre (the wheel-axle midpoint)."""
        return self.robot_pose_list()[i]

    def robot_velocity(self, i: int) -> tuple[float, float]:
        """Measured ``(v [m/s], omega [rad/s])``: speed along the heading and world yaw rate."""
        return self.robot_velocity_list()[i]

    def robot_velocities(self, out: np.ndarray | None = None) -> np.ndarray:
        """``(R, 2)`` array of :meth:`robot_velocity` (into ``out`` when given), one
        compiled call (:func:`cbfrrt.sim.mobile.state_kernel.read_velocities`).

        The free joint's linear velocity is in the world frame, its angular velocity in the
        body frame; with ``R`` the body rotation (``mju_quat2Mat``'s formula),
        ``v = lin . R e_x`` and ``omega = (R omega_body)_z``.
        """
        out = np.empty((self.n_robots, 2)) if out is None else out
        _sk.read_velocities(self._qpos, self._qvel, self.index, out)
        return out

    def robot_velocity_list(self) -> list[tuple[float, float]]:
        """:meth:`robot_velocities` as Python floats."""
        return [tuple(p) for p in self.robot_velocities().tolist()]

    def robot_poses(self, out: np.ndarray | None = None) -> np.ndarray:
        """``(R, 3)`` array of :meth:`robot_pose` (into ``out`` when given), one compiled
        call (:func:`cbfrrt.sim.mobile.state_kernel.read_poses`): the free joint's yaw
        from its quaternion, the light model's hinge angle wrapped as that one."""
        out = np.empty((self.n_robots, 3)) if out is None else out
        _sk.read_poses(self._qpos, self.index, out)
        return out

    def robot_pose_list(self) -> list[tuple[float, float, float]]:
        """:meth:`robot_poses` as Python floats."""
        return [tuple(p) for p in self.robot_poses().tolist()]

    def obstacle_xy(self) -> np.ndarray:
        """``(M, 2)`` obstacle centres at ``data.time`` [m] (a copy)."""
        return self.obstacle_xy_at([self.data.time])[0]

    def obstacle_xy_at(self, times) -> np.ndarray:
        """``(T, M, 2)`` obstacle centres ``c0 + v t`` at the given times [m]."""
        return self._c0 + self._vel * np.asarray(times, float)[:, None, None]

    @property
    def contact_screen_m(self) -> float:
        """A chassis whose clearance to everything exceeds this has no contact [m].

        Only chassis geoms can touch obstacles or other robots (collision bits, module
        docstring), and MuJoCo makes a contact only below the pair's margin (the larger
        geom ``margin``); 1 mm more covers the round-off between ``mj_geomDistance`` and
        the contact pipeline.  ``tests/sim/test_sim_scene.py`` checks it on random poses.
        """
        return self._contact_screen

    def render_data(self) -> mujoco.MjData:
        """Data of :attr:`render_model` posed as the simulation now (for the renderer).

        Both models have the same bodies and joints (the physics model only lacks the
        visual geoms), so ``qpos``, the mocap poses and the time carry over.
        """
        if self.render_model is self.model:
            return self.data
        if self._render_data is None:
            self._render_data = mujoco.MjData(self.render_model)
        rd, d = self._render_data, self.data
        rd.time = d.time
        rd.qpos[:] = d.qpos
        rd.qvel[:] = d.qvel
        rd.mocap_pos[:] = d.mocap_pos
        rd.mocap_quat[:] = d.mocap_quat
        mujoco.mj_kinematics(self.render_model, rd)
        mujoco.mj_camlight(self.render_model, rd)
        return rd

    def sync(self) -> None:
        """Bring positions and contacts up to the current state.

        :meth:`step`, :meth:`reset` and :meth:`set_robot_pose` leave them current already;
        this is for callers that changed ``data`` themselves.
        """
        self._sync()

    def _sync(self) -> None:
        self.place_obstacles(self.data.time)
        self._forward()  # also the velocity stage the pending mj_step2 relies on

    def clearances(self, sync: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances [m] between chassis collision geoms, from ``mj_geomDistance``.

        Returns ``(robot_obstacle (R, M), robot_robot (R, R))``; negative is penetration and
        the diagonal of ``robot_robot`` is ``inf``.  The scene keeps positions current
        (:meth:`step`); ``sync=True`` recomputes them first, for callers that changed
        ``data`` themselves.
        """
        if sync:
            self._sync()
        m, d, dmax, dist = self.model, self.data, self._distmax, mujoco.mj_geomDistance
        R, M = self.n_robots, self.n_obstacles
        ro = np.array([dist(m, d, gi, gj, dmax, None) for gi, gj in self._ro_pairs])
        rr = np.full((R, R), np.inf)
        if self._rr_pairs:
            rr[self._rr_index] = [dist(m, d, gi, gj, dmax, None) for gi, gj in self._rr_pairs]
            rr.T[self._rr_index] = rr[self._rr_index]
        return ro.reshape(R, M), rr

    def min_clearances(self) -> tuple[list[float], list[float]]:
        """Per robot, the smallest :meth:`clearances` to any obstacle and to any other robot.

        Exactly the minima of :meth:`clearances` (``inf`` where there is nothing to measure
        against), with fewer ``mj_geomDistance`` calls: a pair's signed distance is at least
        ``|c_1 - c_2|_xy - rbound_1 - rbound_2`` (each geom lies in its bounding sphere about
        its centre), so after the pair of smallest bound only pairs whose bound is below the
        smallest distance measured so far are measured.  MuJoCo's 3-D measure, kept as the
        cross-check of the planar figures the closed loop logs (``cbfrrt.sim.monitors``).
        """
        m, d, dmax, dist = self.model, self.data, self._distmax, mujoco.mj_geomDistance
        R = self.n_robots
        lb_o, order_o, lb_rr, order_rr = self._lb_bufs
        _ck.pair_lower_bounds(self._geom_xpos, self.chassis_geom_ids, self._rbound_robot_arr,
                              self.obstacle_geom_ids, self._rbound_obst_arr, *self._rr_index,
                              lb_o, order_o, lb_rr, order_rr)
        cg = self._chassis_geoms
        to_obst = [math.inf] * R
        if self.n_obstacles:
            g_o = self._obst_geoms
            for i, (row, lbs) in enumerate(zip(order_o.tolist(), lb_o.tolist(), strict=True)):
                gi = cg[i]
                best = dist(m, d, gi, g_o[row[0]], dmax, None)
                for j in row[1:]:
                    if lbs[j] >= best:  # sorted: no later pair can be closer
                        break
                    c = dist(m, d, gi, g_o[j], dmax, None)
                    if c < best:
                        best = c
                to_obst[i] = best
        to_robot = [math.inf] * R
        if self._rr_ik:
            lbs, ik = lb_rr.tolist(), self._rr_ik
            for p in order_rr.tolist():
                i, k = ik[p]
                if lbs[p] >= to_robot[i] and lbs[p] >= to_robot[k]:
                    continue
                c = dist(m, d, cg[i], cg[k], dmax, None)
                if c < to_robot[i]:
                    to_robot[i] = c
                if c < to_robot[k]:
                    to_robot[k] = c
        return to_obst, to_robot

    def count_robot_contacts(self, sync: bool = False) -> tuple[int, int]:
        """``(robot-obstacle, robot-robot)`` numbers of active contacts; floor contacts excluded.

        Positions and contacts are current after :meth:`step`; ``sync`` as in
        :meth:`clearances`.
        """
        if sync:
            self._sync()
        d = self.data
        if d.ncon == 0:
            return 0, 0
        g = d.contact.geom
        kind = self._pair_kind[g[:, 0], g[:, 1]]
        return int(np.count_nonzero(kind == 1)), int(np.count_nonzero(kind == 2))

    def check_unstable(self, raise_error: bool = False, after_step: bool = False) -> str | None:
        """Why the simulation is unstable, or ``None`` when it looks fine.

        Checks for non-finite ``qpos``/``qvel``/``qacc`` and for nonzero ``data.warning``
        counters (MuJoCo resets a diverged state itself and only counts a warning).  With
        ``raise_error`` a problem raises :class:`SimulationUnstable` instead.

        ``after_step=True`` (the closed loop, straight after :meth:`step`) reads only the
        warning counters in the usual case: MuJoCo tests ``qacc`` in every physics step
        and :meth:`step` ends with ``mj_step1``, which tests the new ``qpos`` and ``qvel``;
        each finds non-finite (or huge) values, counts a ``BAD*`` warning and resets.
        Without it (state written from outside) the arrays are tested too: a finite sum of
        ``qpos``, ``qvel`` and ``qacc`` (a sum is finite only if every term is; an
        overflowing sum goes on to the element-wise test).
        """
        if not np.count_nonzero(self._warnings) and (after_step or math.isfinite(
                self._qpos.sum() + self._qvel.sum() + self._qacc.sum())):
            return None
        return self._unstable_reason(raise_error)

    def _unstable_reason(self, raise_error: bool) -> str | None:
        d = self.data
        reasons = []
        for field in ("qpos", "qvel", "qacc"):
            bad = np.flatnonzero(~np.isfinite(getattr(d, field)))
            if bad.size:
                reasons.append(f"non-finite {field} at indices {bad.tolist()}")
        counts = d.warning.number
        for w in np.flatnonzero(counts):
            name = mujoco.mjtWarning(int(w)).name
            info = int(d.warning.lastinfo[w])
            reasons.append(f"MuJoCo warning {name} x{int(counts[w])} (last info {info})")
        if not reasons:
            return None
        reason = f"t = {d.time:.4f} s: " + "; ".join(reasons)
        if raise_error:
            raise SimulationUnstable(reason)
        return reason

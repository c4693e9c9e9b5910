"""Arm scenario files (``type = "arm"``): CBF-RRT in joint space (paper §7-8).

Same conventions as :mod:`cbfrrt.experiments.mobile.schema` (unknown keys are errors, strict types, no
inf/nan, frozen). Angles in radians, lengths in metres, times in seconds. Obstacle
spheres are given in ``frame = "world"`` or ``"arm_base"`` (the arm's base body,
:data:`cbfrrt.sim.arm.model.ARM_BASE_BODY`); :meth:`ArmScenario.spheres` returns them in the
world frame. A sphere may move at a constant ``velocity`` (the planner plans in space-time
against it), and may be ``known = false``: the planner never sees it, and the simulation
moves it by its ``motion`` (:meth:`ArmScenario.scene_spheres`, models of
:mod:`cbfrrt.sim.arm.motion`). The schema checks the data; the checks against the robot
model (joint names and limits, collisions, reach) are
:func:`cbfrrt.experiments.families.arm.validate`'s.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from cbfrrt.experiments.schema_base import (
    Angle,
    Budget,
    Coord,
    Duration,
    Gain,
    Iterations,
    Margin,
    Mix,
    PhysicsSpec,
    ScenarioName,
    Seed,
    StrictModel,
    Variance,
    Velocity,
)
from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim.arm.model import arm_base_pose, robot_model
from cbfrrt.sim.arm.motion import ConstantVelocity, RandomWalk, Sinusoid

Vec3 = Annotated[list[Coord], Field(min_length=3, max_length=3)]
Vec4 = Annotated[list[Annotated[float, Field(ge=-1e3, le=1e3)]], Field(min_length=4, max_length=4)]
Joints = Annotated[list[Annotated[float, Field(ge=-1e3, le=1e3)]], Field(max_length=64)]  # [rad]
Radius = Annotated[float, Field(gt=0, le=1e3)]  # [m]
JointSpeed = Annotated[float, Field(gt=0, le=1e2)]  # [rad/s]
Threshold = Annotated[float, Field(gt=0, le=1e3)]  # [m]


Vel3 = Annotated[list[Velocity], Field(min_length=3, max_length=3)]  # [m/s]
Frequency = Annotated[float, Field(gt=0, le=1e2)]  # [Hz]
Step = Annotated[float, Field(gt=0, le=1e2)]  # [m]
Interval = Annotated[float, Field(ge=1e-3, le=1e3)]  # [s]

_MOTION_FIELDS = {"constant": set(), "sinusoid": {"amplitude", "frequency", "phase"},
                  "random-walk": {"step", "seed", "interval", "bound"}}
_MOTION_REQUIRED = {"constant": set(), "sinusoid": {"amplitude", "frequency"},
                    "random-walk": {"step", "seed"}}


class MotionSpec(StrictModel):
    """How the simulation moves a sphere the planner is not told about (``known = false``):
    ``"constant"`` at the sphere's ``velocity``; ``"sinusoid"``, centre + amplitude *
    sin(2 pi frequency t + phase); ``"random-walk"``, a walk seeded by ``seed`` that moves
    ``step`` metres every ``interval`` seconds in a random direction, reflected into the
    cube of half-width ``bound`` around the centre (world axes). Each kind takes only its
    own fields."""

    kind: Literal["constant", "sinusoid", "random-walk"]
    amplitude: Vec3 | None = None  # sinusoid: the displacement's amplitude, in the sphere's frame [m]
    frequency: Frequency | None = None  # sinusoid [Hz]
    phase: Angle = 0.0  # sinusoid [rad]
    step: Step | None = None  # random-walk: length of each step [m]
    seed: Seed | None = None  # random-walk: its generator's seed (the run's --seed does not change it)
    interval: Interval = 0.1  # random-walk: time between steps [s]
    bound: Step | None = None  # random-walk: half-width of the cube it stays in [m] (default 10 step)

    @model_validator(mode="after")
    def _fields(self):
        given = self.model_fields_set - {"kind"}
        extra = sorted(given - _MOTION_FIELDS[self.kind])
        if extra:
            raise ValueError(f"{extra[0]} is not a field of kind = {self.kind!r} (it takes "
                             f"{sorted(_MOTION_FIELDS[self.kind]) or 'none'})")
        missing = sorted(_MOTION_REQUIRED[self.kind] - given)
        if missing:
            raise ValueError(f"kind = {self.kind!r} needs {', '.join(missing)}")
        return self


class SphereSpec(StrictModel):
    """An obstacle sphere: static, or moving at a constant ``velocity``; with ``known =
    false`` the planner is not told about it and the simulation moves it by ``motion``."""

    center: Vec3  # its centre at t = 0 (a sinusoid's: the middle of its swing)
    radius: Radius
    frame: Literal["world", "arm_base"] = "world"
    velocity: Vel3 = [0.0, 0.0, 0.0]  # constant velocity, in the sphere's frame [m/s]
    known: bool = True  # false: the planner never sees this sphere
    motion: MotionSpec | None = None  # known = false only (default: constant velocity)

    @model_validator(mode="after")
    def _motion(self):
        if self.motion is None:
            return self
        if self.known:
            raise ValueError("motion: only for a sphere the planner is not told about "
                             "(known = false); a known sphere moves at its constant velocity")
        if self.motion.kind != "constant" and any(v != 0.0 for v in self.velocity):
            raise ValueError(f"velocity: a sphere with motion kind = {self.motion.kind!r} "
                             "takes no velocity")
        return self


class ArmPlannerSpec(StrictModel):
    """Steering CBF-RRT in joint space (see :class:`cbfrrt.planning.rrt.PlannerOptions`)."""

    k: Gain = 2.0  # CBF gain: grad_h . u >= -k h (also the joint-limit barriers)
    sigma2: Variance = 0.4  # variance of the Gaussian added to the goal direction
    speed: JointSpeed = 1.0  # |u_ref| [rad/s]
    n_sub: Annotated[int, Field(ge=1, le=100000)] = 30
    edge_duration: Duration = 0.3  # t_h [s]
    vertex_sampling: Literal["uniform", "mixed"] = "mixed"
    eta_vs: Mix = 3.0
    fewest_children_tie: Literal["newest", "oldest", "random"] = "newest"
    state_sampling: Literal["goal-biased", "mixed"] = "mixed"
    eta_ss: Mix = 3.0
    delta_1: Threshold = 5.0  # activation threshold, centre projects inside the link [m]
    delta_2: Threshold = 0.5  # activation threshold, centre projects beyond a link end [m]
    margin: Margin = 0.0  # extra clearance added to every capsule-sphere radius sum [m]
    max_iterations: Iterations = 5000
    max_time_s: Budget = 10.0
    qp_backend: Literal["proxsuite", "daqp"] = "proxsuite"
    closed_form: bool = True  # exact closed forms (false: ProxSuite for every QP that needs one)
    u_max: JointSpeed = 2.0  # |u_i| <= u_max [rad/s]

    @model_validator(mode="after")
    def _speeds(self):
        if self.speed > self.u_max:
            raise ValueError(
                f"planner.speed ({self.speed}) exceeds planner.u_max ({self.u_max}): "
                "u_ref would leave the input box"
            )
        return self


class IKSpec(StrictModel):
    """Inverse kinematics for ``ee_goal`` (mink, see :mod:`cbfrrt.planning.arm.ik`)."""

    position_tolerance: Annotated[float, Field(gt=0, le=1.0)] = 1e-3  # [m]
    orientation_tolerance: Annotated[float, Field(gt=0, le=math.pi)] = 1e-2  # [rad]
    max_iterations: Annotated[int, Field(ge=1, le=100000)] = 500
    min_clearance: Annotated[float, Field(ge=0, le=10.0)] = 0.02  # kept by the IK [m]
    seed: Joints | None = None  # IK seed (active joints); default: start
    solver: Literal["daqp", "proxqp"] = "daqp"


class ArmSimSpec(PhysicsSpec):
    """MuJoCo execution (closed loop with the position actuators)."""

    # "servo": the planned path fed to the position servos; "cbf": the closed-loop
    # CBF-QP filter on joint velocities (sim/arm/loop.py, control/arm/filter.py).
    controller: Literal["servo", "cbf"] = "servo"


class ArmScenario(StrictModel):
    """A manipulator among spheres (static, moving at constant velocity, or unknown to the
    planner), planned in joint space."""

    type: Literal["arm"]
    name: ScenarioName
    description: Annotated[str, Field(max_length=1000)] = ""
    seed: Seed = 0
    robot: Literal["two-link-arm", "baxter"]
    active_joints: list[str] | None = None  # default: all joints, in model order
    fixed: dict[str, Annotated[float, Field(ge=-1e3, le=1e3)]] = {}  # joint -> angle [rad]
    start: Joints  # active joints [rad]
    goal: Joints | None = None  # active joints [rad]
    ee_goal: Vec3 | None = None  # end-effector target, world frame [m]
    ee_goal_quat: Vec4 | None = None  # optional target orientation (w, x, y, z), world
    goal_radius: Annotated[float, Field(gt=0, le=100.0)] = 0.1  # goal ball radius [rad]
    obstacles: list[SphereSpec] = []
    planner: ArmPlannerSpec = ArmPlannerSpec()
    ik: IKSpec = IKSpec()
    sim: ArmSimSpec = ArmSimSpec()

    # ------------------------------------------------------------------ derived
    @property
    def joint_names(self) -> tuple[str, ...]:
        return robot_model(self.robot).joint_names

    @property
    def active_names(self) -> list[str]:
        return list(self.active_joints) if self.active_joints is not None else list(
            self.joint_names
        )

    @property
    def active_dofs(self) -> list[int]:
        names = self.joint_names
        return [names.index(n) for n in self.active_names]

    def full_q(self, active_values) -> np.ndarray:
        """Full configuration from active-joint angles (fixed joints from ``fixed``)."""
        names = self.joint_names
        q = np.array([self.fixed.get(n, 0.0) for n in names], float)
        q[self.active_dofs] = np.asarray(active_values, float)
        return q

    def _world(self, o: SphereSpec) -> tuple[np.ndarray, np.ndarray]:
        """The centre and the rotation to world axes of a sphere's frame."""
        c = np.array(o.center, float)
        if o.frame == "world":
            return c, np.eye(3)
        R, t = arm_base_pose(self.robot)
        return R @ c + t, np.asarray(R, float)

    def spheres(self) -> list[Sphere]:
        """The obstacles the planner knows (``known = true``), world frame, with their
        constant velocities."""
        out = []
        for o in self.obstacles:
            if o.known:
                c, R = self._world(o)
                v = np.array(o.velocity, float)
                out.append(Sphere(c, o.radius, R @ v if v.any() else np.zeros(3)))
        return out

    def scene_spheres(self) -> tuple[list[Sphere], list]:
        """Every obstacle, known or not, in file order, as the simulation has it: the
        spheres (world frame, centre at ``t = 0``) and their motions
        (:mod:`cbfrrt.sim.arm.motion`, ``None`` for a static one), for
        :func:`cbfrrt.sim.arm.scene.build_arm_scene`. Only the simulation reads the
        motions of the unknown ones."""
        spheres, motions = [], []
        for o in self.obstacles:
            c, R = self._world(o)
            v = R @ np.array(o.velocity, float)
            m = o.motion
            spheres.append(Sphere(c, o.radius))
            if m is None or m.kind == "constant":
                motions.append(ConstantVelocity(v) if v.any() else None)
            elif m.kind == "sinusoid":
                motions.append(Sinusoid(R @ np.array(m.amplitude, float), m.frequency, m.phase))
            else:
                motions.append(RandomWalk(m.step, m.seed, m.bound if m.bound is not None
                                          else 10.0 * m.step, m.interval))
        return spheres, motions

    # ------------------------------------------------------------------ checks
    @model_validator(mode="after")
    def _check(self):
        if self.active_joints is not None and (
                len(set(self.active_joints)) != len(self.active_joints) or not self.active_joints):
            raise ValueError(f"active_joints must be distinct and non-empty: {self.active_joints}")
        if self.active_joints is not None:
            for n in self.fixed:
                if n in self.active_joints:
                    raise ValueError(f"fixed: joint {n!r} is also in active_joints")
        if (self.goal is None) == (self.ee_goal is None):
            raise ValueError("give exactly one of goal (joint angles) and ee_goal (position)")
        if self.ee_goal_quat is not None:
            if self.ee_goal is None:
                raise ValueError("ee_goal_quat needs ee_goal")
            if math.hypot(*self.ee_goal_quat) < 1e-9:
                raise ValueError("ee_goal_quat must be a non-zero quaternion (w, x, y, z)")
        return self

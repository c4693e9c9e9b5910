"""Arm scenario files (``type = "arm"``): CBF-RRT in joint space (paper §7-8).

Same conventions as :mod:`experiments.scenario`: TOML validated with pydantic v2
(unknown keys are errors, strict types, no inf/nan, frozen), every problem reported as
one line naming the field. Angles in radians, lengths in metres, times in seconds.

Frames of the obstacle spheres: ``frame = "world"`` (the arm model's world frame) or
``"arm_base"`` (the arm's base frame: body ``left_arm_mount`` = the paper's ``{BL}``
for Baxter, body ``base`` = the world for the planar arm). :meth:`ArmScenario.spheres`
returns them in the world frame.

Validation that needs the robot (joint names, limits, capsule clearance of the start
and the joint-space goal, reach of an ``ee_goal``) loads the arm model once per robot
(cached).
"""

from __future__ import annotations

import functools
import math
from typing import Annotated, Literal

import numpy as np
import pinocchio as pin
from pydantic import Field, model_validator

from experiments.scenario import (
    Budget,
    Coord,
    Duration,
    Gain,
    Iterations,
    Margin,
    Mix,
    PhysicsSpec,
    ScenarioName,
    Variance,
    _Model,
)
from planning.arm_barriers import capsule_clearances
from planning.geometry import Sphere

Vec3 = Annotated[list[Coord], Field(min_length=3, max_length=3)]
Vec4 = Annotated[list[Annotated[float, Field(ge=-1e3, le=1e3)]], Field(min_length=4, max_length=4)]
Joints = Annotated[list[Annotated[float, Field(ge=-1e3, le=1e3)]], Field(max_length=64)]  # [rad]
Radius = Annotated[float, Field(gt=0, le=1e3)]  # [m]
JointSpeed = Annotated[float, Field(gt=0, le=1e2)]  # [rad/s]
Threshold = Annotated[float, Field(gt=0, le=1e3)]  # [m]

ARM_BASE_BODY = {"two-link-arm": "base", "baxter": "left_arm_mount"}




class SphereSpec(_Model):
    center: Vec3
    radius: Radius
    frame: Literal["world", "arm_base"] = "world"


class ArmPlannerSpec(_Model):
    """Steering CBF-RRT in joint space (see :class:`planning.rrt.PlannerOptions`)."""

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


class IKSpec(_Model):
    """Inverse kinematics for ``ee_goal`` (mink, see :mod:`planning.ik`)."""

    position_tolerance: Annotated[float, Field(gt=0, le=1.0)] = 1e-3  # [m]
    orientation_tolerance: Annotated[float, Field(gt=0, le=math.pi)] = 1e-2  # [rad]
    max_iterations: Annotated[int, Field(ge=1, le=100000)] = 500
    min_clearance: Annotated[float, Field(ge=0, le=10.0)] = 0.02  # kept by the IK [m]
    seed: Joints | None = None  # IK seed (active joints); default: start
    solver: Literal["daqp", "proxqp"] = "daqp"


class ArmSimSpec(PhysicsSpec):
    """MuJoCo execution (closed loop with the position actuators)."""


@functools.lru_cache(maxsize=4)
def robot_model(name: str):
    """The arm model (cached; the objects are read-only to callers)."""
    from sim.arm_model import load_arm

    return load_arm(name)


@functools.lru_cache(maxsize=4)
def _kinematics(name: str):
    return robot_model(name).kinematics()


def arm_base_pose(name: str) -> tuple[np.ndarray, np.ndarray]:
    """World rotation ``(3, 3)`` and position ``(3,)`` of the arm base frame."""
    arm = robot_model(name)
    model = arm.pin_model
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    pin.updateFramePlacements(model, data)
    fid = model.getFrameId(ARM_BASE_BODY[name], pin.FrameType.BODY)
    M = data.oMf[fid]
    return np.array(M.rotation), np.array(M.translation)


def reach_bound(name: str) -> tuple[np.ndarray, float]:
    """The first joint's origin (the shoulder, fixed in the world) and an upper bound of
    ``|ee - shoulder|``: the sum of distances between successive joint origins and
    from the last joint to the end effector (each constant: consecutive origins are
    fixed in one link)."""
    kin = _kinematics(name)
    model, data = kin.model, kin.model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    origins = [np.array(data.oMi[j].translation) for j in range(1, model.njoints)]
    ee = kin.ee_position(pin.neutral(model))
    pts = origins + [ee]
    return origins[0], float(sum(np.linalg.norm(b - a) for a, b in zip(pts, pts[1:], strict=False)))


class ArmScenario(_Model):
    """A manipulator among static spheres, planned in joint space."""

    type: Literal["arm"]
    name: ScenarioName
    description: Annotated[str, Field(max_length=1000)] = ""
    seed: Annotated[int, Field(ge=0)] = 0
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

    def spheres(self) -> list[Sphere]:
        """Obstacles in the world frame."""
        out = []
        R = t = None
        for o in self.obstacles:
            c = np.array(o.center, float)
            if o.frame == "arm_base":
                if R is None:
                    R, t = arm_base_pose(self.robot)
                c = R @ c + t
            out.append(Sphere(c, o.radius))
        return out

    # ------------------------------------------------------------------ checks
    @model_validator(mode="after")
    def _check(self):
        arm = robot_model(self.robot)
        names = arm.joint_names
        active = self.active_names
        unknown = [n for n in active if n not in names]
        if unknown:
            raise ValueError(
                f"active_joints: unknown joint(s) {unknown}; {self.robot} has {list(names)}"
            )
        if len(set(active)) != len(active) or not active:
            raise ValueError(f"active_joints must be distinct and non-empty: {active}")
        for n in self.fixed:
            if n not in names:
                raise ValueError(f"fixed: unknown joint {n!r}; {self.robot} has {list(names)}")
            if n in active:
                raise ValueError(f"fixed: joint {n!r} is also in active_joints")
        missing = [n for n in names if n not in active and n not in self.fixed]
        if missing:
            raise ValueError(f"fixed: no angle for the inactive joint(s) {missing}")
        lo, hi = arm.lower, arm.upper
        for n, v in self.fixed.items():
            j = names.index(n)
            if not lo[j] <= v <= hi[j]:
                raise ValueError(f"fixed.{n} = {v} is outside the joint limits [{lo[j]}, {hi[j]}]")
        dofs = [names.index(n) for n in active]
        if (self.goal is None) == (self.ee_goal is None):
            raise ValueError("give exactly one of goal (joint angles) and ee_goal (position)")
        if self.ee_goal_quat is not None:
            if self.ee_goal is None:
                raise ValueError("ee_goal_quat needs ee_goal")
            if math.hypot(*self.ee_goal_quat) < 1e-9:
                raise ValueError("ee_goal_quat must be a non-zero quaternion (w, x, y, z)")
        spheres = self.spheres()
        kin = _kinematics(self.robot)
        checks = [("start", self.start)]
        if self.goal is not None:
            checks.append(("goal", self.goal))
        if self.ik.seed is not None:
            checks.append(("ik.seed", self.ik.seed))
        for what, vals in checks:
            if len(vals) != len(active):
                raise ValueError(
                    f"{what} has {len(vals)} angles but there are {len(active)} active "
                    f"joints {active}"
                )
            for v, j in zip(vals, dofs, strict=True):
                if not lo[j] <= v <= hi[j]:
                    raise ValueError(
                        f"{what}: {names[j]} = {v} is outside the joint limits [{lo[j]}, {hi[j]}]"
                    )
            if what == "ik.seed" or not spheres:
                continue
            g = capsule_clearances(kin, spheres, self.full_q(vals))
            j, i = np.unravel_index(int(np.argmin(g)), g.shape)
            if g[j, i] < 0:
                raise ValueError(
                    f"{what} collides: capsule {arm.capsules[j].name} overlaps obstacles[{i}] "
                    f"(clearance {g[j, i]:.4f} m < 0)"
                )
        if self.ee_goal is not None:
            shoulder, reach = reach_bound(self.robot)
            dist = float(np.linalg.norm(np.array(self.ee_goal) - shoulder))
            if dist > reach:
                raise ValueError(
                    f"ee_goal {self.ee_goal} is {dist:.3f} m from the shoulder, beyond the "
                    f"arm's reach ({reach:.3f} m)"
                )
            for i, s in enumerate(spheres):
                if np.linalg.norm(np.array(self.ee_goal) - s.center) < s.radius:
                    raise ValueError(f"ee_goal {self.ee_goal} lies inside obstacles[{i}]")
        return self

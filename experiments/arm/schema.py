"""Arm scenario files (``type = "arm"``): CBF-RRT in joint space (paper §7-8).

Same conventions as :mod:`cbfrrt.experiments.mobile.schema` (unknown keys are errors, strict types, no
inf/nan, frozen). Angles in radians, lengths in metres, times in seconds. Obstacle
spheres are given in ``frame = "world"`` or ``"arm_base"`` (the arm's base body,
:data:`cbfrrt.sim.arm.model.ARM_BASE_BODY`); :meth:`ArmScenario.spheres` returns them in the
world frame. The schema checks the data; the checks against the robot model (joint
names and limits, collisions, reach) are :func:`cbfrrt.experiments.families.arm.validate`'s.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from cbfrrt.experiments.schema_base import (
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
)
from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim.arm.model import arm_base_pose, robot_model

Vec3 = Annotated[list[Coord], Field(min_length=3, max_length=3)]
Vec4 = Annotated[list[Annotated[float, Field(ge=-1e3, le=1e3)]], Field(min_length=4, max_length=4)]
Joints = Annotated[list[Annotated[float, Field(ge=-1e3, le=1e3)]], Field(max_length=64)]  # [rad]
Radius = Annotated[float, Field(gt=0, le=1e3)]  # [m]
JointSpeed = Annotated[float, Field(gt=0, le=1e2)]  # [rad/s]
Threshold = Annotated[float, Field(gt=0, le=1e3)]  # [m]


class SphereSpec(StrictModel):
    center: Vec3
    radius: Radius
    frame: Literal["world", "arm_base"] = "world"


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
    """A manipulator among static spheres, planned in joint space."""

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

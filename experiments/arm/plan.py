"""Wiring an arm scenario into the joint-space steering CBF-RRT (paper §7-8).

:func:`plan_arm` loads the arm, puts the obstacles in the world frame, turns an
``ee_goal`` into a joint-space goal with mink (:mod:`cbfrrt.planning.arm.ik`, on a MuJoCo scene
with the obstacle spheres), builds the barrier stack (capsule-sphere CBFs with the
paper's activation thresholds + joint-limit box CBFs, both with gain ``k``), the CBF-QP
safety filter and the planner, and plans. The planner state is the vector of the
active joints; the fixed joints are filled back in for the returned path. The planner
sees only the known spheres (:meth:`ArmScenario.spheres`), moving ones at their constant
velocities: every sub-node carries its time and its rows use the centres then
(space-time planning, paper §5.3); the unknown spheres are the simulation's alone.
Deterministic from the seed: one ``np.random.default_rng(seed)`` drives the planner,
the IK is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbfrrt.experiments.arm.schema import ArmScenario
from cbfrrt.experiments.errors import InputError, RunFailed
from cbfrrt.planning.arm.barriers import BatchedCapsuleKinematics, CapsuleSphereBarrier
from cbfrrt.planning.arm.ik import IKOptions, IKResult, UnreachableTargetError, solve_ee_ik
from cbfrrt.planning.cbf.barriers import BarrierStack, BoxBarrier
from cbfrrt.planning.cbf.safety_filter import SafetyFilter
from cbfrrt.planning.dynamics import SingleIntegrator
from cbfrrt.planning.geometry import Sphere
from cbfrrt.planning.rrt import PlannerOptions, PlanResult, SteeringCBFRRT
from cbfrrt.sim.arm.model import robot_model
from cbfrrt.sim.arm.scene import build_arm_scene


@dataclass
class ArmPlan:
    """A planned joint-space path with its barrier record.

    ``path_q`` holds full configurations (fixed joints filled in); ``values`` are the
    barrier values ``h`` of every row of ``barrier`` at each path sub-node, ``active``
    whether that row was in the QP there (capsule rows: paper §7.3 rule; joint limits:
    always), ``clearance`` the smallest capsule-sphere surface distance per sub-node
    (all at the sub-nodes' times). ``spheres`` are the planner's (the known ones).
    """

    scenario: ArmScenario
    seed: int
    result: PlanResult
    spheres: list[Sphere]
    active_dofs: list[int]
    q_start: np.ndarray  # full configuration [rad]
    q_goal: np.ndarray  # full configuration [rad] (from IK when ee_goal is given)
    ik: IKResult | None
    barrier: BarrierStack
    capsule_barrier: CapsuleSphereBarrier
    path_t: np.ndarray  # (K,)
    path_q: np.ndarray  # (K, dof)
    labels: list[str]
    values: np.ndarray  # (K, m)
    active: np.ndarray  # (K, m) bool
    clearance: np.ndarray  # (K,) [m]

    @property
    def success(self) -> bool:
        return self.result.success

    @property
    def min_clearance(self) -> float:
        return float(self.clearance.min()) if len(self.clearance) else float("nan")


def planner_options(scn: ArmScenario) -> PlannerOptions:
    return PlannerOptions.from_spec(scn.planner, goal_radius=scn.goal_radius)


def ik_goal(scn: ArmScenario, spheres: list[Sphere]) -> IKResult:
    """Joint-space goal for ``scn.ee_goal`` (mink, from ``ik.seed`` or the start)."""
    arm = robot_model(scn.robot)
    scene = build_arm_scene(arm, spheres)
    seed = scn.full_q(scn.ik.seed if scn.ik.seed is not None else scn.start)
    active = set(scn.active_names)
    prefix = scene.joint_names[0][: -len(arm.joint_names[0])]
    frozen = [prefix + n for n in arm.joint_names if n not in active]
    try:
        return solve_ee_ik(
            scene.mj_model, scene.joint_names, scn.ee_goal, seed,
            target_quat=scn.ee_goal_quat, ee_site=scene.ee_site,
            capsule_geoms=scene.capsule_geoms, obstacle_geoms=scene.obstacle_geoms,
            frozen_joints=frozen, options=IKOptions(
                position_tolerance=scn.ik.position_tolerance,
                orientation_tolerance=scn.ik.orientation_tolerance,
                max_iterations=scn.ik.max_iterations, min_clearance=scn.ik.min_clearance,
                solver=scn.ik.solver),
        )
    except UnreachableTargetError as err:
        raise InputError(f"{scn.name}: ee_goal: {err}") from None


def build_barrier(scn: ArmScenario, spheres, q_fixed) -> tuple[BarrierStack, CapsuleSphereBarrier]:
    arm = robot_model(scn.robot)
    dofs = scn.active_dofs
    p = scn.planner
    caps = CapsuleSphereBarrier(arm.kinematics(), spheres, p.k, p.delta_1, p.delta_2,
                                active_dofs=dofs, q_fixed=q_fixed, margin=p.margin)
    limits = BoxBarrier(arm.lower[dofs], arm.upper[dofs], p.k, names=scn.active_names)
    return BarrierStack([caps, limits]), caps


def plan_arm(scn: ArmScenario, seed: int) -> ArmPlan:
    """Plan ``scn`` with ``np.random.default_rng(seed)``; see the module docstring.

    Raises:
        InputError: the ``ee_goal`` is unreachable by construction, or its IK
            solution collides.
        RunFailed: the IK did not converge.
    """
    arm = robot_model(scn.robot)
    spheres = scn.spheres()
    dofs = scn.active_dofs
    q_start = scn.full_q(scn.start)
    ik = None
    if scn.ee_goal is not None:
        ik = ik_goal(scn, spheres)
        if not ik.converged:
            raise RunFailed(
                f"{scn.name}: IK for ee_goal did not converge in {ik.iterations} iterations "
                f"(position error {ik.position_error:.4f} m)"
            )
        q_goal = ik.q
    else:
        q_goal = scn.full_q(scn.goal)
    barrier, caps = build_barrier(scn, spheres, q_start)
    if spheres:
        g = caps.clearance_batch(q_goal[dofs][None])[0]
        if g.min() < 0:
            raise InputError(f"{scn.name}: the IK goal collides (clearance {g.min():.4f} m)")
    p = scn.planner
    n = len(dofs)
    qp = SafetyFilter(-p.u_max * np.ones(n), p.u_max * np.ones(n), backend=p.qp_backend,
                      closed_form=p.closed_form)
    planner = SteeringCBFRRT(SingleIntegrator(n, p.speed), barrier, qp, planner_options(scn),
                             goal_dims=n)
    result = planner.plan(q_start[dofs], q_goal[dofs], np.random.default_rng(seed))
    X = result.path_x
    if result.success:
        values = barrier.values_batch(X, result.path_t)
        T = result.path_t
        active = np.concatenate(
            [caps.active_batch(X, T), np.ones((len(X), barrier.n_rows - caps.n_rows), bool)],
            axis=1,
        )
        path_q = caps.full_q(X)
        clearance = (caps.clearance_batch(X, T).min(axis=1) if spheres
                     else np.full(len(X), np.inf))
    else:
        values = np.zeros((0, barrier.n_rows))
        active = np.zeros((0, barrier.n_rows), bool)
        path_q = np.zeros((0, arm.nq))
        clearance = np.zeros(0)
    return ArmPlan(
        scenario=scn, seed=seed, result=result, spheres=spheres, active_dofs=dofs,
        q_start=q_start, q_goal=q_goal, ik=ik, barrier=barrier, capsule_barrier=caps,
        path_t=result.path_t, path_q=path_q, labels=list(barrier.labels), values=values,
        active=active, clearance=clearance,
    )


def path_segments(plan: ArmPlan, arm) -> np.ndarray:
    """Capsule axis endpoints along the planned path: ``(K, L, 2, 3)`` (world)."""
    if not len(plan.path_q):
        return np.zeros((0, len(arm.capsules), 2, 3))
    P, _ = BatchedCapsuleKinematics(arm.kinematics()).forward(plan.path_q, jacobians=False)
    return np.asarray(P)

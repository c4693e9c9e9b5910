"""Joint-space goal from an end-effector target: differential IK with mink.

Iterates ``mink.solve_ik`` from a seed configuration on a MuJoCo model that the caller
builds (the arm plus its obstacle geoms, e.g. :func:`cbfrrt.sim.arm_sim.build_arm_scene`):

* ``mink.FrameTask`` on the end-effector site: position cost 1, orientation cost 1
  when a target orientation is given, else 0 (position only);
* ``mink.ConfigurationLimit``: joint limits;
* ``mink.CollisionAvoidanceLimit`` between the arm's capsule geoms and the obstacle
  geoms (keeps ``min_clearance`` between them once within ``detection_distance``);
* ``mink.DofFreezingTask`` as an equality constraint for joints held fixed.

Each iteration takes one full Gauss-Newton step (``dt = 1``, so the QP variable is
the joint displacement) with Levenberg-Marquardt ``damping``, which also keeps the
solution near the seed. Pure computation, no file I/O.

Errors: :class:`UnreachableTargetError` (a ``ValueError``) when the target is farther
from the shoulder than the arm's reach (no configuration can reach it, by
construction); a reachable-looking target that the iteration does not reach within
its budget returns ``converged=False``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mink
import mujoco
import numpy as np


class UnreachableTargetError(ValueError):
    """The target is beyond the arm's reach from its shoulder."""


@dataclass
class IKResult:
    q: np.ndarray  # joint angles, in ``joint_names`` order [rad]
    position_error: float  # |ee - target| [m]
    orientation_error: float  # angle between ee and target orientation [rad] (0 if none)
    converged: bool
    iterations: int
    min_clearance: float  # smallest capsule-obstacle distance at q [m] (inf if none)


def _qadr(model: mujoco.MjModel, joint_names: Sequence[str]) -> np.ndarray:
    return np.array([model.jnt_qposadr[model.joint(n).id] for n in joint_names], int)


def _dofadr(model: mujoco.MjModel, joint_names: Sequence[str]) -> list[int]:
    return [int(model.jnt_dofadr[model.joint(n).id]) for n in joint_names]


def reach(model: mujoco.MjModel, ee_site: str, q: np.ndarray | None = None):
    """Shoulder position and an upper bound of ``|ee - shoulder|`` for the site's chain.

    The hinge anchors of successive joints of the chain (root to site) keep constant
    distances (both are fixed in the link between them), so by the triangle inequality
    ``|ee - a_1| <= sum |a_{k+1} - a_k| + |ee - a_last|``; ``a_1`` (the root-most joint's
    anchor) does not move.
    """
    data = mujoco.MjData(model)
    if q is not None:
        data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    site = model.site(ee_site).id
    body = int(model.site_bodyid[site])
    joints = []
    while body > 0:
        n, adr = int(model.body_jntnum[body]), int(model.body_jntadr[body])
        joints = list(range(adr, adr + n)) + joints
        body = int(model.body_parentid[body])
    if not joints:
        raise ValueError(f"site {ee_site!r} is not moved by any joint")
    pts = [data.xanchor[j].copy() for j in joints] + [data.site_xpos[site].copy()]
    bound = sum(float(np.linalg.norm(b - a)) for a, b in zip(pts, pts[1:], strict=False))
    return pts[0], bound


def _quat_angle(q1: np.ndarray, q2: np.ndarray) -> float:
    dot = abs(float(np.dot(q1, q2)) / (np.linalg.norm(q1) * np.linalg.norm(q2)))
    return 2.0 * float(np.arccos(min(1.0, dot)))


def solve_ee_ik(
    model: mujoco.MjModel,
    joint_names: Sequence[str],
    target_pos,
    seed_q,
    *,
    target_quat=None,
    ee_site: str = "ee",
    capsule_geoms: Sequence[str] = (),
    obstacle_geoms: Sequence[str] = (),
    frozen_joints: Sequence[str] = (),
    position_tolerance: float = 1e-3,
    orientation_tolerance: float = 1e-2,
    max_iterations: int = 500,
    min_clearance: float = 0.02,
    detection_distance: float = 0.2,
    damping: float = 1e-3,
    solver: str = "daqp",
) -> IKResult:
    """Joint angles that put ``ee_site`` at ``target_pos`` (and ``target_quat``, wxyz).

    Args:
        model: MuJoCo model containing the arm (joints ``joint_names``) and the obstacle
            geoms; its joints other than ``joint_names`` (if any) stay at ``qpos0``.
        joint_names: the arm joints, in the order of ``seed_q`` and of the result.
        target_pos: world position [m].
        seed_q: starting configuration [rad], inside the joint limits.
        capsule_geoms, obstacle_geoms: geom names; every pair gets a collision limit.
        frozen_joints: joints held at their seed value.

    Raises:
        UnreachableTargetError: the target is beyond the arm's reach from the shoulder.
    """
    target_pos = np.asarray(target_pos, float).reshape(3)
    adr = _qadr(model, joint_names)
    q0 = model.qpos0.copy()
    q0[adr] = np.asarray(seed_q, float)
    shoulder, bound = reach(model, ee_site, q0)
    dist = float(np.linalg.norm(target_pos - shoulder))
    if dist > bound:
        raise UnreachableTargetError(
            f"target {target_pos.tolist()} is {dist:.3f} m from the shoulder, beyond the "
            f"arm's reach {bound:.3f} m"
        )

    cfg = mink.Configuration(model)
    cfg.update(q0)
    has_rot = target_quat is not None
    task = mink.FrameTask(ee_site, "site", position_cost=1.0,
                          orientation_cost=1.0 if has_rot else 0.0)
    if has_rot:
        wxyz = np.asarray(target_quat, float).reshape(4)
        wxyz = wxyz / np.linalg.norm(wxyz)
        rot = mink.SO3(wxyz)
    else:
        rot = mink.SO3.identity()
    task.set_target(mink.SE3.from_rotation_and_translation(rot, target_pos))
    limits: list = [mink.ConfigurationLimit(model)]
    if capsule_geoms and obstacle_geoms:
        limits.append(mink.CollisionAvoidanceLimit(
            model, [(list(capsule_geoms), list(obstacle_geoms))],
            minimum_distance_from_collisions=min_clearance,
            collision_detection_distance=detection_distance,
        ))
    constraints = []
    if frozen_joints:
        constraints.append(mink.DofFreezingTask(model, _dofadr(model, frozen_joints)))
    site = model.site(ee_site).id
    cap_ids = [model.geom(g).id for g in capsule_geoms]
    obs_ids = [model.geom(g).id for g in obstacle_geoms]

    def errors():
        pe = float(np.linalg.norm(cfg.data.site_xpos[site] - target_pos))
        oe = 0.0
        if has_rot:
            cur = np.empty(4)
            mujoco.mju_mat2Quat(cur, cfg.data.site_xmat[site])
            oe = _quat_angle(cur, wxyz)
        return pe, oe

    it = 0
    pe, oe = errors()
    converged = pe <= position_tolerance and oe <= orientation_tolerance
    while not converged and it < max_iterations:
        try:
            v = mink.solve_ik(cfg, [task], 1.0, solver, damping=damping, limits=limits,
                              constraints=constraints or None)
        except mink.NoSolutionFound:
            break
        cfg.integrate_inplace(v, 1.0)
        it += 1
        pe, oe = errors()
        converged = pe <= position_tolerance and oe <= orientation_tolerance
        if np.linalg.norm(v) < 1e-10:
            break
    q = cfg.q[adr].copy()
    clearance = float("inf")
    if cap_ids and obs_ids:
        ft = np.empty(6)
        clearance = min(
            float(mujoco.mj_geomDistance(model, cfg.data, a, b, 10.0, ft))
            for a in cap_ids for b in obs_ids
        )
    return IKResult(q, pe, oe, bool(converged), it, clearance)

"""Joint-space goal from an end-effector target: differential IK with mink.

Iterates ``mink.solve_ik`` from a seed configuration on a MuJoCo model that the caller
builds (the arm plus its obstacle geoms, e.g. :func:`cbfrrt.sim.arm.scene.build_arm_scene`):

* ``mink.FrameTask`` on the end-effector site: position cost 1, orientation cost 1
  when a target orientation is given, else 0 (position only);
* ``mink.ConfigurationLimit``: joint limits;
* ``mink.CollisionAvoidanceLimit`` between the arm's capsule geoms and the obstacle
  geoms (keeps ``min_clearance`` between them once within ``detection_distance``);
* ``mink.DofFreezingTask`` as an equality constraint for joints held fixed.

Each iteration takes one full Gauss-Newton step (``dt = 1``, so the QP variable is
the joint displacement) with Levenberg-Marquardt ``damping``, which also keeps the
solution near the seed. The tolerances, budget, clearance, damping and solver are the
fields of :class:`IKOptions`. Pure computation, no file I/O.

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


@dataclass(frozen=True)
class IKOptions:
    """Tolerances, budget and solver settings of :func:`solve_ee_ik`."""

    position_tolerance: float = 1e-3  # converged once |ee - target| <= this [m]
    orientation_tolerance: float = 1e-2  # and the orientation error <= this [rad]
    max_iterations: int = 500  # Gauss-Newton steps at most
    min_clearance: float = 0.02  # capsule-obstacle distance the collision limit keeps [m]
    detection_distance: float = 0.2  # pairs closer than this get a collision row [m]
    damping: float = 1e-3  # Levenberg-Marquardt damping of every step
    solver: str = "daqp"  # QP solver name passed to ``mink.solve_ik``


def _check_reach(model: mujoco.MjModel, ee_site: str, target_pos: np.ndarray, q0: np.ndarray):
    shoulder, bound = reach(model, ee_site, q0)
    dist = float(np.linalg.norm(target_pos - shoulder))
    if dist > bound:
        raise UnreachableTargetError(
            f"target {target_pos.tolist()} is {dist:.3f} m from the shoulder, beyond the "
            f"arm's reach {bound:.3f} m"
        )


def _frame_task(ee_site: str, target_pos: np.ndarray, target_quat):
    """The end-effector task and the unit target quaternion (wxyz; None: position only)."""
    has_rot = target_quat is not None
    task = mink.FrameTask(ee_site, "site", position_cost=1.0,
                          orientation_cost=1.0 if has_rot else 0.0)
    wxyz = None
    if has_rot:
        wxyz = np.asarray(target_quat, float).reshape(4)
        wxyz = wxyz / np.linalg.norm(wxyz)
        rot = mink.SO3(wxyz)
    else:
        rot = mink.SO3.identity()
    task.set_target(mink.SE3.from_rotation_and_translation(rot, target_pos))
    return task, wxyz


def _limits(model: mujoco.MjModel, capsule_geoms: Sequence[str], obstacle_geoms: Sequence[str],
            opts: IKOptions) -> list:
    limits: list = [mink.ConfigurationLimit(model)]
    if capsule_geoms and obstacle_geoms:
        limits.append(mink.CollisionAvoidanceLimit(
            model, [(list(capsule_geoms), list(obstacle_geoms))],
            minimum_distance_from_collisions=opts.min_clearance,
            collision_detection_distance=opts.detection_distance,
        ))
    return limits


def _errors(data: mujoco.MjData, site: int, target_pos: np.ndarray, wxyz) -> tuple[float, float]:
    """Position error [m] and orientation error [rad] (0 without a target orientation)."""
    pe = float(np.linalg.norm(data.site_xpos[site] - target_pos))
    oe = 0.0
    if wxyz is not None:
        cur = np.empty(4)
        mujoco.mju_mat2Quat(cur, data.site_xmat[site])
        oe = _quat_angle(cur, wxyz)
    return pe, oe


def _iterate(cfg: mink.Configuration, task, limits: list, constraints: list, errors,
             opts: IKOptions):
    """Gauss-Newton steps on ``cfg`` until converged, stalled or out of budget.

    Returns ``(position_error, orientation_error, converged, iterations)``.
    """
    def done(pe, oe):
        return pe <= opts.position_tolerance and oe <= opts.orientation_tolerance

    it = 0
    pe, oe = errors()
    converged = done(pe, oe)
    while not converged and it < opts.max_iterations:
        try:
            v = mink.solve_ik(cfg, [task], 1.0, opts.solver, damping=opts.damping, limits=limits,
                              constraints=constraints or None)
        except mink.NoSolutionFound:
            break
        cfg.integrate_inplace(v, 1.0)
        it += 1
        pe, oe = errors()
        converged = done(pe, oe)
        if np.linalg.norm(v) < 1e-10:
            break
    return pe, oe, converged, it


def _clearance(model: mujoco.MjModel, data: mujoco.MjData, cap_ids: list[int],
               obs_ids: list[int]) -> float:
    """Smallest capsule-obstacle distance [m] (inf without pairs)."""
    if not (cap_ids and obs_ids):
        return float("inf")
    ft = np.empty(6)
    return min(
        float(mujoco.mj_geomDistance(model, data, a, b, 10.0, ft))
        for a in cap_ids for b in obs_ids
    )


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
    options: IKOptions = IKOptions(),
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
        options: tolerances, iteration budget, clearance and solver (:class:`IKOptions`).

    Raises:
        UnreachableTargetError: the target is beyond the arm's reach from the shoulder.
    """
    target_pos = np.asarray(target_pos, float).reshape(3)
    adr = _qadr(model, joint_names)
    q0 = model.qpos0.copy()
    q0[adr] = np.asarray(seed_q, float)
    _check_reach(model, ee_site, target_pos, q0)

    cfg = mink.Configuration(model)
    cfg.update(q0)
    task, wxyz = _frame_task(ee_site, target_pos, target_quat)
    limits = _limits(model, capsule_geoms, obstacle_geoms, options)
    constraints = []
    if frozen_joints:
        constraints.append(mink.DofFreezingTask(model, _dofadr(model, frozen_joints)))
    site = model.site(ee_site).id
    cap_ids = [model.geom(g).id for g in capsule_geoms]
    obs_ids = [model.geom(g).id for g in obstacle_geoms]

    pe, oe, converged, it = _iterate(
        cfg, task, limits, constraints, lambda: _errors(cfg.data, site, target_pos, wxyz), options)
    q = cfg.q[adr].copy()
    clearance = _clearance(model, cfg.data, cap_ids, obs_ids)
    return IKResult(q, pe, oe, bool(converged), it, clearance)

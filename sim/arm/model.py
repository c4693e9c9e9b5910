"""The manipulator models (MJCF files under ``assets/``) and their loaded forms.

One MJCF file per arm is the single source of its numbers: MuJoCo compiles it for
simulation, Pinocchio parses the same file for the planner's kinematics, and the
collision capsules (segment endpoints and radii) are read back from MuJoCo's compiled
capsule geoms, so no length or radius is written twice.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from cbfrrt.planning.arm.kinematics import ArmKinematics, LinkCapsule
from cbfrrt.sim.assets import ASSETS_DIR

TWO_LINK_ARM_XML = ASSETS_DIR / "two_link_arm" / "two_link_arm.xml"
BAXTER_LEFT_ARM_XML = ASSETS_DIR / "baxter" / "baxter_left_arm.xml"

ARM_XML: dict[str, Path] = {
    "two-link-arm": TWO_LINK_ARM_XML,
    "baxter": BAXTER_LEFT_ARM_XML,
}

EE_SITE = "ee"


@dataclass(frozen=True)
class ArmModel:
    """An arm loaded from its MJCF file.

    Attributes:
        name: ``"two-link-arm"`` or ``"baxter"``.
        path: the MJCF file both models were built from.
        mj_model: compiled MuJoCo model of the arm alone (no obstacles, no floor).
        pin_model: Pinocchio model from ``pinocchio.buildModelFromMJCF(path)``.
        joint_names: joint names in ``q`` order (identical in both models).
        lower, upper: joint limits [rad], shape (nq,).
        home: the ``home`` keyframe configuration [rad], shape (nq,).
        capsules: collision capsules, endpoints in their body frames.
        capsule_geom_ids: MuJoCo geom id of each capsule, same order as ``capsules``.
            Ids are those of ``mj_model``; in a composed scene look the geoms up by
            ``capsule.name`` (plus any attach prefix) instead.
        ee_site: name of the end-effector site (also a Pinocchio frame), or ``None``.
    """

    name: str
    path: Path
    mj_model: mujoco.MjModel
    pin_model: pin.Model
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    home: np.ndarray
    capsules: tuple[LinkCapsule, ...]
    capsule_geom_ids: tuple[int, ...]
    ee_site: str | None

    @property
    def nq(self) -> int:
        return len(self.joint_names)

    def kinematics(self) -> ArmKinematics:
        """A fresh :class:`ArmKinematics` (own ``pin.Data``) for this arm."""
        return ArmKinematics(self.pin_model, self.capsules, ee_frame=self.ee_site or EE_SITE)


def collision_capsules(mj_model: mujoco.MjModel) -> tuple[list[LinkCapsule], list[int]]:
    """Capsule geoms that take part in contacts (``contype`` or ``conaffinity`` non-zero).

    A compiled capsule has its axis along the geom's local z, centred at ``geom_pos``
    with half-length ``geom_size[1]``. MuJoCo's ``fromto`` makes local +z point from the
    ``to`` point towards the ``from`` point (checked by the tests), so
    ``p0 = pos + half * z`` is the ``from`` point and ``p1`` the ``to`` point.
    """
    caps: list[LinkCapsule] = []
    ids: list[int] = []
    for g in range(mj_model.ngeom):
        if mj_model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
            continue
        if mj_model.geom_contype[g] == 0 and mj_model.geom_conaffinity[g] == 0:
            continue
        name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, g)
        body = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_BODY, mj_model.geom_bodyid[g])
        if not name or not body:
            raise ValueError(f"collision capsule geom {g} and its body must be named")
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, mj_model.geom_quat[g])
        axis = rot.reshape(3, 3)[:, 2]
        centre = mj_model.geom_pos[g]
        radius, half = mj_model.geom_size[g, :2]
        p0, p1 = centre + half * axis, centre - half * axis
        # Drop round-off of the compiled quaternion (e.g. 3e-16 off a planar arm's plane).
        p0[np.abs(p0) < 1e-12] = 0.0
        p1[np.abs(p1) < 1e-12] = 0.0
        caps.append(LinkCapsule(name, body, p0, p1, radius))
        ids.append(g)
    return caps, ids


def load_arm(name: str) -> ArmModel:
    """Load ``"two-link-arm"`` or ``"baxter"`` into MuJoCo and Pinocchio from one file."""
    try:
        path = ARM_XML[name]
    except KeyError:
        raise ValueError(f"unknown arm {name!r}; expected one of {sorted(ARM_XML)}") from None
    mj_model = mujoco.MjModel.from_xml_path(str(path))
    pin_model = pin.buildModelFromMJCF(str(path))

    mj_joints = tuple(
        mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(mj_model.njnt)
    )
    pin_joints = tuple(pin_model.names[1:])  # names[0] is "universe"
    if mj_joints != pin_joints or mj_model.nq != pin_model.nq:
        raise RuntimeError(
            f"{path.name}: MuJoCo joints {mj_joints} differ from Pinocchio joints {pin_joints}"
        )
    if not np.all(mj_model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE):
        raise RuntimeError(f"{path.name}: only hinge joints are supported")

    lower = mj_model.jnt_range[:, 0].copy()
    upper = mj_model.jnt_range[:, 1].copy()
    key = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_KEY, "home")
    home = mj_model.key_qpos[key].copy() if key >= 0 else mj_model.qpos0.copy()
    for arr in (lower, upper, home):
        arr.setflags(write=False)

    caps, ids = collision_capsules(mj_model)
    has_ee = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, EE_SITE) >= 0
    return ArmModel(
        name=name,
        path=path,
        mj_model=mj_model,
        pin_model=pin_model,
        joint_names=mj_joints,
        lower=lower,
        upper=upper,
        home=home,
        capsules=tuple(caps),
        capsule_geom_ids=tuple(ids),
        ee_site=EE_SITE if has_ee else None,
    )


# The arm's base frame per robot (the obstacles' ``frame = "arm_base"``): body
# ``left_arm_mount`` is the paper's {BL} for Baxter; the planar arm's base is the world.
ARM_BASE_BODY = {"two-link-arm": "base", "baxter": "left_arm_mount"}


@functools.lru_cache(maxsize=4)
def robot_model(name: str) -> ArmModel:
    """The arm model, loaded once per process (read-only to callers)."""
    return load_arm(name)


@functools.lru_cache(maxsize=4)
def robot_kinematics(name: str) -> ArmKinematics:
    return robot_model(name).kinematics()


def arm_base_pose(name: str) -> tuple[np.ndarray, np.ndarray]:
    """World rotation ``(3, 3)`` and position ``(3,)`` of the arm base frame."""
    model = robot_model(name).pin_model
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    pin.updateFramePlacements(model, data)
    M = data.oMf[model.getFrameId(ARM_BASE_BODY[name], pin.FrameType.BODY)]
    return np.array(M.rotation), np.array(M.translation)


def reach_bound(name: str) -> tuple[np.ndarray, float]:
    """The first joint's origin (the shoulder, fixed in the world) and an upper bound of
    ``|ee - shoulder|``: the sum of distances between successive joint origins and
    from the last joint to the end effector (each constant: consecutive origins are
    fixed in one link)."""
    kin = robot_kinematics(name)
    model, data = kin.model, kin.model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    origins = [np.array(data.oMi[j].translation) for j in range(1, model.njoints)]
    pts = origins + [kin.ee_position(pin.neutral(model))]
    return origins[0], float(sum(np.linalg.norm(b - a) for a, b in zip(pts, pts[1:], strict=False)))

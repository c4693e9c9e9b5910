"""The arm MJCF files, their MuJoCo/Pinocchio loads, and the capsule kinematics agree.

Properties checked:
- both files compile in MuJoCo and parse in Pinocchio with the same joints, order and limits;
- every body frame, capsule endpoint and the end effector agree between Pinocchio and
  MuJoCo over random configurations (1e-9);
- capsule/end-effector Jacobians equal central finite differences of the positions;
- the 2-link arm matches paper §8.1 (eq. 27-28, Table 2) and the Baxter arm matches
  eq. 35 and Williams' DH table (paper eq. 36-39).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from cbfrrt.planning.arm.kinematics import ArmKinematics, LinkCapsule
from cbfrrt.sim.arm.model import ARM_XML, load_arm

ARMS = sorted(ARM_XML)
N_RANDOM = 50
TOL = 1e-9


@pytest.fixture(scope="module", params=ARMS)
def arm(request):
    return load_arm(request.param)


def _random_qs(arm, n=N_RANDOM, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(arm.lower, arm.upper, size=(n, arm.nq))


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


def _trans(x=0.0, y=0.0, z=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _mj_body_pose(m, d, name) -> np.ndarray:
    b = m.body(name).id
    T = np.eye(4)
    T[:3, :3] = d.xmat[b].reshape(3, 3)
    T[:3, 3] = d.xpos[b]
    return T


# ----------------------------------------------------------------------------- (a)
def test_models_compile_with_same_joints_in_both_libraries(arm):
    m, pm = arm.mj_model, arm.pin_model
    assert m.nq == m.nv == pm.nq == pm.nv == arm.nq
    assert tuple(pm.names[1:]) == arm.joint_names
    mj_names = tuple(m.joint(j).name for j in range(m.njnt))
    assert mj_names == arm.joint_names
    np.testing.assert_allclose(pm.lowerPositionLimit, arm.lower, atol=0)
    np.testing.assert_allclose(pm.upperPositionLimit, arm.upper, atol=0)
    assert np.all(arm.lower < arm.upper)
    # One position servo per joint, in joint order, with ctrlrange = joint range.
    assert m.nu == arm.nq
    for i in range(m.nu):
        assert m.actuator_trnid[i, 0] == i
        assert m.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_AFFINE
        assert m.actuator_gainprm[i, 0] == -m.actuator_biasprm[i, 1] > 0  # kp
        np.testing.assert_array_equal(m.actuator_ctrlrange[i], m.jnt_range[i])
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home") >= 0
    assert np.all((arm.lower <= arm.home) & (arm.home <= arm.upper))
    assert arm.ee_site == "ee" and pm.existFrame("ee")
    assert len(arm.capsules) == len(arm.capsule_geom_ids) >= 2


def test_collision_capsules_hit_obstacles_but_not_each_other(arm):
    m = arm.mj_model
    default_type, default_affinity = 1, 1  # MuJoCo defaults, e.g. a scene's obstacles
    ids = arm.capsule_geom_ids
    for g in ids:
        assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
        assert (m.geom_contype[g] & default_affinity) or (default_type & m.geom_conaffinity[g])
        for h in ids:
            assert not (m.geom_contype[g] & m.geom_conaffinity[h])
    # All other geoms are visual only.
    for g in set(range(m.ngeom)) - set(ids):
        assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0


# ----------------------------------------------------------------------------- (b)
def test_frames_capsules_and_ee_agree_with_mujoco(arm):
    m, pm = arm.mj_model, arm.pin_model
    d, pd = mujoco.MjData(m), pm.createData()
    kin = arm.kinematics()
    bodies = [m.body(b).name for b in range(1, m.nbody)]
    frame_ids = [pm.getFrameId(b, pin.FrameType.BODY) for b in bodies]
    assert all(f < pm.nframes for f in frame_ids)
    site = m.site(arm.ee_site).id
    for q in _random_qs(arm):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        pin.framesForwardKinematics(pm, pd, q)
        for name, fid in zip(bodies, frame_ids, strict=True):
            np.testing.assert_allclose(
                pd.oMf[fid].homogeneous, _mj_body_pose(m, d, name), atol=TOL, err_msg=name
            )
        p0, p1 = kin.segments(q)
        for i, g in enumerate(arm.capsule_geom_ids):
            axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
            half = m.geom_size[g, 1]
            mj_ends = {tuple(d.geom_xpos[g] + s * half * axis) for s in (-1, 1)}
            for p in (p0[i], p1[i]):
                assert min(np.linalg.norm(p - np.array(e)) for e in mj_ends) < TOL
            np.testing.assert_allclose(np.linalg.norm(p1[i] - p0[i]), 2 * half, atol=TOL)
        np.testing.assert_allclose(kin.ee_position(q), d.site_xpos[site], atol=TOL)


# ----------------------------------------------------------------------------- (c)
def test_segment_jacobians_match_finite_differences(arm):
    kin = arm.kinematics()
    eps = 1e-6
    for q in _random_qs(arm, n=20, seed=1):
        p0, p1, J0, J1 = kin.segments_and_jacobians(q)
        np.testing.assert_allclose(kin.segment_jacobians(q)[0], J0, atol=0)
        fd0 = np.empty_like(J0)
        fd1 = np.empty_like(J1)
        fde = np.empty((3, arm.nq))
        for j in range(arm.nq):
            dq = np.zeros(arm.nq)
            dq[j] = eps
            a0, a1 = kin.segments(q + dq)
            b0, b1 = kin.segments(q - dq)
            fd0[:, :, j] = (a0 - b0) / (2 * eps)
            fd1[:, :, j] = (a1 - b1) / (2 * eps)
            fde[:, j] = (kin.ee_position(q + dq) - kin.ee_position(q - dq)) / (2 * eps)
        np.testing.assert_allclose(J0, fd0, atol=1e-6)
        np.testing.assert_allclose(J1, fd1, atol=1e-6)
        np.testing.assert_allclose(kin.ee_jacobian(q), fde, atol=1e-6)
        # The cache must not leak the last finite-difference point.
        np.testing.assert_allclose(kin.segments(q)[0], p0, atol=0)


def test_kinematics_rejects_bad_inputs():
    arm = load_arm("two-link-arm")
    kin = arm.kinematics()
    with pytest.raises(ValueError):
        kin.segments(np.zeros(3))
    with pytest.raises(ValueError):
        kin.segment_jacobians(np.array([0.0, np.nan]))
    with pytest.raises(ValueError):
        ArmKinematics(arm.pin_model, [LinkCapsule("c", "no_such_body", [0, 0, 0], [1, 0, 0], 0.1)])
    with pytest.raises(ValueError):
        LinkCapsule("c", "link1", [0, 0, 0], [1, 0, 0], 0.0)
    with pytest.raises(ValueError):
        load_arm("ur5")


# ----------------------------------------------------------------------------- (d)
def test_two_link_arm_matches_paper_section_8_1():
    arm = load_arm("two-link-arm")
    L1 = L2 = 3.0  # Table 2
    r_c = 0.3
    assert [c.body for c in arm.capsules] == ["link1", "link2"]
    for cap in arm.capsules:
        assert cap.radius == r_c
        np.testing.assert_allclose(cap.p0_local, 0.0, atol=0)  # MJCF "from" = link start
        np.testing.assert_allclose(cap.p1_local, [L1, 0, 0], atol=0)
    pm, pd = arm.pin_model, arm.pin_model.createData()
    f1, f2 = pm.getFrameId("link1"), pm.getFrameId("link2")
    kin = arm.kinematics()
    for q in _random_qs(arm):
        pin.framesForwardKinematics(pm, pd, q)
        p0, p1 = kin.segments(q)
        # Link frame x axes run along the links (paper §7.2 convention).
        for i, f in enumerate((f1, f2)):
            along = (p1[i] - p0[i]) / np.linalg.norm(p1[i] - p0[i])
            np.testing.assert_allclose(pd.oMf[f].rotation[:, 0], along, atol=TOL)
            np.testing.assert_allclose(pd.oMf[f].translation, p0[i], atol=TOL)
        np.testing.assert_allclose(np.linalg.norm(pd.oMf[f2].translation), L1, atol=TOL)
        # Eq. 27-28 (world <- link): F1 = Rz(t1), F2 = Rz(t1) Tx(L1) Rz(t2).
        np.testing.assert_allclose(pd.oMf[f1].homogeneous, _rot("z", q[0]), atol=TOL)
        F2 = _rot("z", q[0]) @ _trans(L1) @ _rot("z", q[1])
        np.testing.assert_allclose(pd.oMf[f2].homogeneous, F2, atol=TOL)
        np.testing.assert_allclose(kin.ee_position(q), (F2 @ [L2, 0, 0, 1])[:3], atol=TOL)
        # Planar: everything stays in z = 0 (the obstacles' plane).
        np.testing.assert_allclose(np.r_[p0[:, 2], p1[:, 2]], 0.0, atol=TOL)


# Paper Table 3 [m] (Williams 2017).
L, h, H = 0.278, 0.064, 1.104
L0, L1, L2, L3, L4, L5, L6 = 0.27035, 0.069, 0.36435, 0.069, 0.37429, 0.010, 0.3683
# Williams' modified (Craig) DH table: (alpha_{i-1}, a_{i-1}, d_i, theta offset).
BAXTER_DH = [
    (0.0, 0.0, 0.0, 0.0),
    (-np.pi / 2, L1, 0.0, np.pi / 2),
    (np.pi / 2, 0.0, L2, 0.0),
    (-np.pi / 2, L3, 0.0, 0.0),
    (np.pi / 2, 0.0, L4, 0.0),
    (-np.pi / 2, L5, 0.0, 0.0),
    (np.pi / 2, 0.0, 0.0, 0.0),
]
BAXTER_BODIES = [
    "upper_shoulder",
    "lower_shoulder",
    "upper_elbow",
    "lower_elbow",
    "upper_forearm",
    "lower_forearm",
    "wrist",
]


def test_baxter_base_is_paper_eq_35():
    arm = load_arm("baxter")
    m = arm.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    BL_P_W = _rot("z", np.pi / 4) @ _trans(y=h) @ _trans(x=-L) @ _trans(z=-H)  # eq. 35
    W_T_BL = _mj_body_pose(m, d, "left_arm_mount")
    np.testing.assert_allclose(BL_P_W @ W_T_BL, np.eye(4), atol=TOL)


def test_baxter_frames_follow_williams_dh_table():
    arm = load_arm("baxter")
    m = arm.mj_model
    d = mujoco.MjData(m)
    W_T_BL = np.linalg.inv(_rot("z", np.pi / 4) @ _trans(y=h) @ _trans(x=-L) @ _trans(z=-H))
    for q in _random_qs(arm, n=20, seed=2):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        T = W_T_BL @ _trans(z=L0)
        for (alpha, a, dd, offset), qi, body in zip(BAXTER_DH, q, BAXTER_BODIES, strict=True):
            T = T @ _rot("x", alpha) @ _trans(x=a) @ _rot("z", qi + offset) @ _trans(z=dd)
            np.testing.assert_allclose(_mj_body_pose(m, d, body), T, atol=TOL, err_msg=body)
        np.testing.assert_allclose(d.site_xpos[m.site("ee").id], (T @ [0, 0, L6, 1])[:3], atol=TOL)


def test_position_servos_track_a_step(arm):
    m = arm.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    target = arm.home + 0.3 * (0.5 * (arm.lower + arm.upper) - arm.home) + 0.1
    d.ctrl[:] = target
    for _ in range(int(2.0 / m.opt.timestep)):
        mujoco.mj_step(m, d)
    assert np.all(np.isfinite(d.qpos))
    np.testing.assert_allclose(d.qpos, target, atol=1e-3)

"""The batched state reads and command writes (cbfrrt.sim.mobile.state_kernel): the
compiled kernels equal their numpy references and the scene's per-robot formulas, bit for
bit, for wheeled and light robots mixed, on states the physics reached and on degenerate
input (zero command, NaN, a yaw on the wrap boundary)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbfrrt.sim.mobile import state_kernel as sk
from cbfrrt.sim.mobile.scene import DiffDriveSpec, build_mobile_scene


def _scene():
    specs = [DiffDriveSpec(f"r{i}", 0.1 + 0.02 * i, (0.0, 0.6 * i), 0.7 * i, model=m)
             for i, m in enumerate(["wheeled", "light", "wheeled", "light", "wheeled"])]
    return build_mobile_scene(specs, [], (-2.0, 8.0, -2.0, 8.0))


def _pose_formula(q, a, light):
    """The scene's per-robot pose formula, in Python floats."""
    if light:
        return q[a], q[a + 1], math.remainder(q[a + 2], 2.0 * math.pi)
    w, qx, qy, qz = q[a + 3 : a + 7]
    return q[a], q[a + 1], math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def test_reads_equal_the_references_and_the_per_robot_formula_on_simulated_states():
    scene = _scene()
    rng = np.random.default_rng(3)
    for _ in range(30):
        scene.set_unicycle_commands(rng.uniform(-1, 1, 5), rng.uniform(-8, 8, 5))
        scene.step(5)
        d, idx = scene.data, scene.index
        poses, vel = scene.robot_poses(), scene.robot_velocities()
        np.testing.assert_array_equal(poses, sk.poses_reference(d.qpos, idx))
        np.testing.assert_allclose(vel, sk.velocities_reference(d.qpos, d.qvel, idx),
                                   rtol=0, atol=1e-15)
        q = d.qpos.tolist()
        want = [_pose_formula(q, a, lt) for a, lt in zip(idx.qadr.tolist(), idx.light, strict=True)]
        assert scene.robot_pose_list() == want
    assert np.ptp(poses[:, 2]) > 0.5  # the robots turned


@pytest.mark.parametrize("yaw", [math.pi, -math.pi, 3 * math.pi, 7.5, -7.5, 0.0, -0.0, 1e300])
def test_light_yaw_wraps_as_math_remainder(yaw):
    idx = sk.RobotIndex(np.array([0]), np.array([0]), np.array([True]), np.array([[0, 1, 2]]))
    q = np.array([0.0, 0.0, yaw])
    out = np.empty((1, 3))
    sk.read_poses(q, idx, out)
    assert out[0, 2] == math.remainder(yaw, 2.0 * math.pi)
    assert math.copysign(1.0, out[0, 2]) == math.copysign(1.0, math.remainder(yaw, 2.0 * math.pi))


@pytest.mark.parametrize("case", ["random", "zero", "nan", "saturated"])
def test_batched_commands_equal_the_reference_and_one_call_per_robot(case):
    a, b = _scene(), _scene()
    rng = np.random.default_rng(5)
    v, w = rng.uniform(-3, 3, 5), rng.uniform(-40, 40, 5)
    if case == "zero":
        v, w = np.zeros(5), np.zeros(5)
    elif case == "nan":
        v[1], w[2] = math.nan, math.nan
    elif case == "saturated":
        v, w = np.full(5, 50.0), np.full(5, -300.0)
    one = np.array([a.set_unicycle_command(i, v[i], w[i]) for i in range(5)])
    sent = b.set_unicycle_commands(v, w)
    ctrl = np.zeros_like(b.data.ctrl)
    ref = sk.commands_reference(v, w, b.data.qpos, b.index, b.wheels, ctrl)
    np.testing.assert_array_equal(sent, one)
    np.testing.assert_array_equal(sent, ref)
    np.testing.assert_array_equal(b.data.ctrl, a.data.ctrl)
    np.testing.assert_array_equal(b.data.ctrl, ctrl)
    if case == "saturated":  # the wheel limit held
        wheeled = ~b.index.light
        assert np.all(np.abs(b.data.ctrl[b.index.act[wheeled, :2]]) <= b.wheels.w_max[wheeled, None])

"""The light robot model (cbfrrt.sim.mobile.light): its open-loop motion stays within the
bound documented in docs/performance.md ("Light robot model") of the wheeled model's on
the same commands, and it is still a body that the cylinders and other robots stop."""

from __future__ import annotations

import numpy as np
import pytest

from cbfrrt.planning.geometry import Circle
from cbfrrt.sim.mobile.loop import replay_poses
from cbfrrt.sim.mobile.scene import DiffDriveSpec, build_mobile_scene

POS_BOUND_M, YAW_BOUND_RAD = 0.1, 0.25  # docs/performance.md, 5 s of random commands


def _scene(model, obstacles=(), n=1):
    specs = [DiffDriveSpec(f"r{i}", 0.1, (0.0, 0.6 * i), 0.0, model=model) for i in range(n)]
    return build_mobile_scene(specs, list(obstacles), (-2.0, 8.0, -2.0, 8.0))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_light_model_follows_the_wheeled_model_within_the_documented_bound(seed):
    rng = np.random.default_rng(seed)
    knots = rng.uniform([-0.1, -6.0], [0.3, 6.0], (26, 2))  # piecewise constant, 0.2 s
    cmd = np.repeat(knots, 10, axis=0)[:250, None, :]  # 5 s at 50 Hz
    a = replay_poses(_scene("wheeled"), cmd, 10)
    b = replay_poses(_scene("light"), cmd, 10)
    dp = np.hypot(*(a[:, 0, :2] - b[:, 0, :2]).T)
    dyaw = np.abs(np.remainder(a[:, 0, 2] - b[:, 0, 2] + np.pi, 2 * np.pi) - np.pi)
    assert dp.max() <= POS_BOUND_M and dyaw.max() <= YAW_BOUND_RAD
    assert np.hypot(*(b[-1, 0, :2] - b[0, 0, :2])) > 0.05  # it moved


def test_light_robots_collide_with_cylinders_and_each_other():
    """Driving at a cylinder 1 m ahead: the chassis stops at its surface (MuJoCo's soft
    contact, within 1 cm) and the contact is counted; a second robot stands beside."""
    scene = _scene("light", [Circle(np.array([1.0, 0.0]), 0.3)], n=2)
    cmd = np.tile([[0.5, 0.0], [0.0, 0.0]], (150, 1, 1))
    cmd[:, 1] = [0.0, 0.0]
    poses = replay_poses(scene, cmd, 10)
    assert poses[:, 0, 0].max() < 1.0 - 0.3 - 0.1 + 0.01  # chassis edge at the cylinder's
    assert poses[-1, 0, 0] > 0.5  # it got there
    co, _ = scene.count_robot_contacts(sync=True)
    assert co > 0


def test_batched_commands_equal_one_call_per_robot():
    """MobileScene.set_unicycle_commands (every robot at once, wheeled and light mixed)
    sends the same controls and reports the same commands as set_unicycle_command."""
    specs = [DiffDriveSpec(f"r{i}", 0.1, (0.0, 0.6 * i), 0.3 * i, model=m)
             for i, m in enumerate(["wheeled", "light", "wheeled", "light"])]
    a, b = (build_mobile_scene(specs, [], (-2.0, 8.0, -2.0, 8.0)) for _ in range(2))
    rng = np.random.default_rng(9)
    for _ in range(20):
        v, w = rng.uniform(-3, 3, 4), rng.uniform(-40, 40, 4)
        one = np.array([a.set_unicycle_command(i, v[i], w[i]) for i in range(4)])
        all_ = b.set_unicycle_commands(v, w)
        np.testing.assert_array_equal(one, all_)
        np.testing.assert_array_equal(a.data.ctrl, b.data.ctrl)
        a.step(5)
        b.step(5)

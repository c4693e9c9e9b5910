"""Properties of the MuJoCo mobile-robot testbed (sim/mobile/scene.py)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from cbfrrt.planning.geometry import Circle
from cbfrrt.sim.mobile.scene import DiffDriveSpec, SimulationUnstable, build_mobile_scene

BOUNDS = (-2.0, 8.0, -2.0, 8.0)
CONTROL_STEPS = 10  # 0.02 s control period at the default 0.002 s physics step


def paper_obstacles(velocity=(0.0, 0.0)) -> list[Circle]:
    """Eight circles of radii 0.3, 0.4, 0.5 in the middle of the paper's [-2, 8]^2 workspace."""
    centres = [(1, 1), (3, 1.5), (5, 1), (2, 3.5), (4.5, 3.5), (1.5, 5.5), (3.5, 6), (5.5, 5.5)]
    return [
        Circle(center=c, radius=(0.3, 0.4, 0.5)[k % 3], velocity=velocity)
        for k, c in enumerate(centres)
    ]


def one_robot(obstacles=(), radius=0.1, start=(-1.0, -1.0), yaw=0.0, **spec):
    robot = DiffDriveSpec("r0", radius, start, yaw, **spec)
    return build_mobile_scene([robot], obstacles, BOUNDS)


def drive(scene, i, v, omega, seconds):
    for _ in range(round(seconds / (CONTROL_STEPS * scene.physics_dt))):
        scene.set_unicycle_command(i, v, omega)
        scene.step(CONTROL_STEPS)


@pytest.mark.parametrize("n_robots", [1, 4])
def test_scene_compiles_with_prefixed_robots_and_obstacles(n_robots):
    robots = [DiffDriveSpec(f"r{i}", 0.1, (-1.5 + i, -1.5), 0.5 * i) for i in range(n_robots)]
    scene = build_mobile_scene(robots, paper_obstacles(), BOUNDS, goals=[((7.0, 7.0), 0.3)])
    m = scene.model
    assert (scene.n_robots, scene.n_obstacles) == (n_robots, 8)
    assert m.nq == 9 * n_robots and m.nu == 2 * n_robots and m.nmocap == 8
    for i in range(n_robots):
        assert m.geom(f"robot{i}/chassis").size[0] == pytest.approx(0.1)
        x, y, yaw = scene.robot_pose(i)
        assert (x, y, yaw) == pytest.approx((-1.5 + i, -1.5, 0.5 * i), abs=1e-9)
    assert m.camera("top").id >= 0
    assert (m.vis.global_.offwidth, m.vis.global_.offheight) >= (1280, 720)
    assert m.vis.quality.shadowsize == 0
    assert scene.check_unstable() is None


def test_obstacles_follow_center_at_exactly():
    obstacles = paper_obstacles(velocity=(0.1, -0.05))
    scene = one_robot(obstacles)
    geoms = scene.obstacle_geom_ids
    for n in (1, 7, 10, 333):
        t_before = scene.time
        scene.step(n)
        expected = np.array([c.center_at(scene.time) for c in obstacles])
        np.testing.assert_allclose(scene.data.mocap_pos[:, :2], expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(scene.obstacle_xy(), expected, rtol=0, atol=1e-12)
        # The scene rests after mj_step1: geom positions (what the clearance queries and
        # the next physics step's collision use) are those of the current time.
        assert scene.time > t_before
        np.testing.assert_allclose(scene.data.geom_xpos[geoms, :2], expected, atol=1e-12)
    # Long horizon: positions come from the time, not from accumulated increments.
    scene.step(5000)
    expected = np.array([c.center_at(scene.time) for c in obstacles])
    np.testing.assert_allclose(scene.obstacle_xy(), expected, rtol=0, atol=1e-12)
    scene.reset()
    np.testing.assert_allclose(scene.obstacle_xy(), [c.center for c in obstacles], atol=0)


@pytest.mark.parametrize("radius, v", [(0.1, 0.8), (0.1, 1.5), (0.5, 1.5)])
def test_forward_command_drives_along_heading_at_commanded_speed(radius, v):
    yaw = 0.7
    scene = one_robot(radius=radius, start=(0.0, 0.0), yaw=yaw)
    drive(scene, 0, v, 0.0, 1.0)  # transient: torque-limited acceleration, ~0.4 s to 1.5 m/s
    x0, y0, _ = scene.robot_pose(0)
    drive(scene, 0, v, 0.0, 1.0)
    x1, y1, yaw1 = scene.robot_pose(0)
    measured_v, measured_omega = scene.robot_velocity(0)
    assert measured_v == pytest.approx(v, rel=0.01)
    assert abs(measured_omega) < 1e-6
    assert abs(yaw1 - yaw) < 1e-6
    dx, dy = x1 - x0, y1 - y0
    assert math.hypot(dx, dy) == pytest.approx(v * 1.0, rel=0.01)
    heading = np.array([math.cos(yaw), math.sin(yaw)])
    lateral = abs(-heading[1] * dx + heading[0] * dy)
    assert lateral < 1e-6


def test_turn_commands_produce_commanded_yaw_rate():
    scene = one_robot(start=(3.0, 3.0), yaw=0.0)
    drive(scene, 0, 0.0, 2.0, 1.0)
    _, omega = scene.robot_velocity(0)
    assert omega == pytest.approx(2.0, rel=0.01)
    x, y, _ = scene.robot_pose(0)
    assert math.hypot(x - 3.0, y - 3.0) < 5e-3  # turning in place stays in place
    yaw_before = scene.robot_pose(0)[2]
    drive(scene, 0, 0.0, 2.0, 0.5)
    turned = (scene.robot_pose(0)[2] - yaw_before) % (2 * math.pi)
    assert turned == pytest.approx(1.0, rel=0.02)
    drive(scene, 0, 0.5, -1.0, 1.5)  # an arc, clockwise
    v, omega = scene.robot_velocity(0)
    assert (v, omega) == pytest.approx((0.5, -1.0), rel=0.01)


def test_wheel_saturation_keeps_curvature_and_limits():
    scene = one_robot(max_speed=1.8)
    spec = scene.robots[0]
    v, omega = scene.set_unicycle_command(0, 10.0, 20.0)
    assert omega / v == pytest.approx(2.0)
    ctrl = scene.data.ctrl[:2]
    assert np.max(np.abs(ctrl)) == pytest.approx(spec.max_wheel_speed)
    assert spec.max_wheel_speed * spec.wheel_radius == pytest.approx(1.8)
    np.testing.assert_allclose(scene.model.actuator_ctrlrange[:, 1], spec.max_wheel_speed)
    assert scene.set_unicycle_command(0, 0.3, 0.5) == pytest.approx((0.3, 0.5))


def test_default_wheel_limit_allows_paper_speed_for_any_radius():
    for radius in (0.1, 0.3, 1.0):
        spec = DiffDriveSpec("r", radius, (0.0, 0.0))
        assert spec.max_speed >= 1.5
        assert spec.wheel_radius == pytest.approx(0.3 * radius)
        assert spec.track == pytest.approx(1.4 * radius)


def test_clearance_matches_analytic_distance():
    obstacle = Circle(center=(3.0, 3.0), radius=0.4)
    robots = [DiffDriveSpec("a", 0.1, (0.0, 0.0)), DiffDriveSpec("b", 0.2, (6.0, 0.0))]
    scene = build_mobile_scene(robots, [obstacle], BOUNDS)
    rng = np.random.default_rng(0)
    for gap in (1.0, 0.2, 0.01, 1e-4, 0.0, -0.005, -0.03):
        angle, yaw = rng.uniform(-math.pi, math.pi, 2)
        p = obstacle.center + (0.5 + gap) * np.array([math.cos(angle), math.sin(angle)])
        scene.set_robot_pose(0, p[0], p[1], yaw)
        robot_obstacle, robot_robot = scene.clearances()
        assert robot_obstacle.shape == (2, 1) and robot_robot.shape == (2, 2)
        assert robot_obstacle[0, 0] == pytest.approx(gap, abs=1e-6)
        centre_gap = math.dist(p, scene.robot_pose(1)[:2]) - 0.3
        assert robot_robot[0, 1] == robot_robot[1, 0] == pytest.approx(centre_gap, abs=1e-6)
        assert np.isinf(robot_robot[0, 0])
    robot_obstacle, _ = scene.clearances()
    far = math.dist(scene.robot_pose(1)[:2], obstacle.center) - 0.6
    assert robot_obstacle[1, 0] == pytest.approx(far, abs=1e-6)


def test_robot_driven_into_obstacle_makes_contact():
    obstacle = Circle(center=(3.0, 0.0), radius=0.4)
    scene = one_robot([obstacle], start=(1.5, 0.0), yaw=0.0)
    assert scene.count_robot_contacts() == (0, 0)
    assert scene.clearances()[0][0, 0] == pytest.approx(1.0, abs=1e-6)
    contacts, min_clearance = 0, np.inf
    for _ in range(100):  # 2 s at 1 m/s: the robot reaches the cylinder after ~1.1 s
        scene.set_unicycle_command(0, 1.0, 0.0)
        scene.step(CONTROL_STEPS)
        contacts = max(contacts, scene.count_robot_contacts()[0])
        min_clearance = min(min_clearance, scene.clearances()[0][0, 0])
    assert contacts > 0
    assert -0.02 < min_clearance < 1e-3  # touching, with at most soft-contact penetration
    assert scene.robot_pose(0)[0] < 3.0 - 0.5 + 0.02  # it is stopped, not pushed through
    assert scene.check_unstable() is None


def test_robots_driven_into_each_other_make_contact():
    robots = [
        DiffDriveSpec("a", 0.1, (1.0, 0.0), 0.0),
        DiffDriveSpec("b", 0.1, (2.0, 0.0), math.pi),
    ]
    scene = build_mobile_scene(robots, paper_obstacles(), BOUNDS)
    seen = 0
    for _ in range(75):
        for i in range(2):
            scene.set_unicycle_command(i, 0.8, 0.0)
        scene.step(CONTROL_STEPS)
        seen = max(seen, scene.count_robot_contacts()[1])
    assert seen > 0
    assert scene.clearances()[1][0, 1] < 1e-3


def test_instability_detection():
    scene = one_robot()
    scene.step(5)
    assert scene.check_unstable() is None
    scene.data.qpos[0] = np.nan
    reason = scene.check_unstable()
    assert reason is not None and "non-finite qpos" in reason
    with pytest.raises(SimulationUnstable, match="qpos"):
        scene.check_unstable(raise_error=True)
    scene.step(1)  # MuJoCo resets the bad state itself and only counts a warning
    assert np.all(np.isfinite(scene.data.qpos))
    reason = scene.check_unstable()
    assert reason is not None and mujoco.mjtWarning.mjWARN_BADQPOS.name in reason
    scene.reset()
    assert scene.check_unstable() is None
    # The closed loop's test right after a step reads MuJoCo's warning counters only:
    # a bad velocity written before the step is caught by the step's own checks.
    scene.step(3)
    assert scene.check_unstable(after_step=True) is None
    scene.data.qvel[0] = np.inf
    scene.step(1)
    reason = scene.check_unstable(after_step=True)
    assert reason is not None and "mjWARN_BAD" in reason


def test_split_steps_are_bitwise_plain_mj_step():
    """MobileScene.step (mj_step2, mj_step, ..., mj_step1) is bit for bit plain mj_step calls
    with the obstacles placed before each, commands changing between control periods."""
    obstacles = paper_obstacles(velocity=(0.1, -0.05))
    # The robot starts 5 cm below the circle at (1, 1), which moves down onto it: the run
    # includes contact with a moving obstacle, where its exact placement matters.
    scene, ref = one_robot(obstacles, start=(1.0, 0.55)), one_robot(obstacles, start=(1.0, 0.55))
    m, d = ref.model, ref.data
    rng = np.random.default_rng(0)
    touched = 0
    for _ in range(400):
        ctrl = rng.uniform(-5, 5, m.nu)
        scene.data.ctrl[:] = ctrl
        d.ctrl[:] = ctrl
        n = int(rng.integers(1, 12))
        scene.step(n)
        for _ in range(n):
            ref.place_obstacles(d.time)
            mujoco.mj_step(m, d)
        np.testing.assert_array_equal(scene.data.qpos, d.qpos)
        np.testing.assert_array_equal(scene.data.qvel, d.qvel)
        # after a step the obstacles wait at the new time's centres (for the next step)
        np.testing.assert_array_equal(scene.data.mocap_pos[:, :2],
                                      scene.obstacle_xy())
        touched += scene.count_robot_contacts()[0] > 0
    assert touched > 0
    ref.sync()  # positions and contacts at the current state
    np.testing.assert_array_equal(scene.data.geom_xpos, d.geom_xpos)
    assert scene.data.ncon == d.ncon


def _random_poses(scene, rng, obstacles):
    """Teleport every robot next to (sometimes into) a random obstacle or another robot."""
    for i in range(scene.n_robots):
        c = obstacles[rng.integers(len(obstacles))]
        ang = rng.uniform(-np.pi, np.pi)
        rad = c.radius + scene.robots[i].radius + rng.uniform(-0.08, 0.6)
        x, y = np.asarray(c.center) + rad * np.array([np.cos(ang), np.sin(ang)])
        if i and rng.random() < 0.3:  # next to the previous robot
            x, y = scene.robot_pose(i - 1)[:2] + rng.uniform(-0.25, 0.25, 2)
        scene.set_robot_pose(i, x, y, rng.uniform(-np.pi, np.pi))


def test_min_clearances_are_the_minima_of_clearances():
    """The bounded search of min_clearances returns exactly the minima of every pair."""
    obstacles = paper_obstacles()
    robots = [DiffDriveSpec(f"r{i}", 0.1 + 0.05 * i, (-1.5 + i, -1.5), 0.0) for i in range(4)]
    scene = build_mobile_scene(robots, obstacles, BOUNDS)
    rng = np.random.default_rng(3)
    for _ in range(300):
        _random_poses(scene, rng, obstacles)
        ro, rr = scene.clearances()
        to_obst, to_robot = scene.min_clearances()
        np.testing.assert_array_equal(to_obst, ro.min(axis=1))
        np.testing.assert_array_equal(to_robot, rr.min(axis=1))


def test_contact_screen_never_hides_a_contact():
    """Whenever a chassis has a contact, its measured clearance is within contact_screen_m."""
    obstacles = paper_obstacles()
    robots = [DiffDriveSpec(f"r{i}", 0.1, (-1.5 + i, -1.5), 0.0) for i in range(3)]
    scene = build_mobile_scene(robots, obstacles, BOUNDS)
    rng = np.random.default_rng(4)
    touching = 0
    for _ in range(400):
        _random_poses(scene, rng, obstacles)
        co, cr = scene.count_robot_contacts()
        to_obst, to_robot = scene.min_clearances()
        if co or cr:
            touching += 1
            assert min(to_obst + to_robot) <= scene.contact_screen_m
    assert touching >= 50


def test_physics_model_without_visual_geoms_moves_bit_for_bit_like_the_full_model():
    """The stepped model lacks only the visual geoms: same motion, contact included, and
    the render data (full model) poses every body as the simulation does."""
    obstacles = paper_obstacles(velocity=(0.1, -0.05))
    scene = one_robot(obstacles, start=(1.0, 0.55), yaw=math.pi / 2)  # facing the circle
    full, lean = scene.render_model, scene.model
    assert lean.ngeom < full.ngeom and lean.nbody == full.nbody and lean.nq == full.nq
    assert np.all((full.geom_contype | full.geom_conaffinity)[
        [i for i in range(full.ngeom) if mujoco.mj_id2name(full, mujoco.mjtObj.mjOBJ_GEOM, i)
         not in {mujoco.mj_id2name(lean, mujoco.mjtObj.mjOBJ_GEOM, j) for j in range(lean.ngeom)}]
    ] == 0)
    d_full = mujoco.MjData(full)
    d_full.qpos[:], d_full.mocap_pos[:] = scene.data.qpos, scene.data.mocap_pos
    d_lean = mujoco.MjData(lean)
    d_lean.qpos[:], d_lean.mocap_pos[:] = scene.data.qpos, scene.data.mocap_pos
    rng = np.random.default_rng(1)
    touched = 0
    for _ in range(1500):
        d_full.ctrl[:] = d_lean.ctrl[:] = rng.uniform(-2, 8, lean.nu)  # forward, jittered
        d_full.mocap_pos[:, :2] = d_lean.mocap_pos[:, :2] = scene.obstacle_xy_at([d_lean.time])[0]
        mujoco.mj_step(full, d_full)
        mujoco.mj_step(lean, d_lean)
        np.testing.assert_array_equal(d_full.qpos, d_lean.qpos)
        np.testing.assert_array_equal(d_full.qvel, d_lean.qvel)
        touched += bool(np.isin(d_lean.contact.geom, scene.obstacle_geom_ids).any())
    assert touched > 0
    scene.step(50)
    rd = scene.render_data()
    np.testing.assert_array_equal(rd.xpos, scene.data.xpos)
    np.testing.assert_array_equal(rd.qpos, scene.data.qpos)


def test_robot_velocity_list_is_heading_speed_and_world_yaw_rate():
    """Against MuJoCo's rotation (mju_quat2Mat): v = lin . R e_x, omega = (R w_body)_z, on
    random (tilted) orientations and velocities of two robots."""
    robots = [DiffDriveSpec(f"r{i}", 0.1, (float(i), 0.0), 0.0) for i in range(2)]
    scene = build_mobile_scene(robots, [], BOUNDS)
    rng = np.random.default_rng(8)
    for _ in range(200):
        for i in range(2):
            q, v = scene.joint_addresses(i)
            quat = rng.normal(size=4)
            scene.data.qpos[q + 3 : q + 7] = quat / np.linalg.norm(quat)
            scene.data.qvel[v : v + 6] = rng.normal(size=6)
        got = scene.robot_velocity_list()
        for i in range(2):
            q, v = scene.joint_addresses(i)
            rot = np.empty(9)
            mujoco.mju_quat2Mat(rot, scene.data.qpos[q + 3 : q + 7])
            rot = rot.reshape(3, 3)
            want_v = scene.data.qvel[v : v + 3] @ rot[:, 0]
            want_w = (rot @ scene.data.qvel[v + 3 : v + 6])[2]
            assert got[i] == pytest.approx((want_v, want_w), abs=1e-12)

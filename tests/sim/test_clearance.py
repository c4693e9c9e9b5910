"""The planar clearance of mobile robots (sim/mobile/clearance_kernel.py, sim/monitors.py): the
compiled kernel against its numpy reference, closed forms on degenerate input, agreement
with MuJoCo's mj_geomDistance where the two measures coincide, the depth of a chassis
deep inside a cylinder, and the summaries that say which measure each figure is."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfrrt.experiments.cli import main
from cbfrrt.planning.geometry import Circle
from cbfrrt.sim.mobile import clearance_kernel as ck
from cbfrrt.sim.mobile.scene import DiffDriveSpec, build_mobile_scene
from cbfrrt.sim.monitors import MobileMonitor, planar_clearances, planar_clearances_reference

BOUNDS = (-4.0, 8.0, -4.0, 8.0)


def _axes(tilt: float, azimuth: float, yaw: float = 0.0) -> np.ndarray:
    """Row-major rotation (as ``geom_xmat``): yaw about z, then a tilt towards ``azimuth``."""
    k = np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])  # tilt axis
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    tilt_m = np.eye(3) + math.sin(tilt) * K + (1.0 - math.cos(tilt)) * K @ K
    c, s = math.cos(yaw), math.sin(yaw)
    return (tilt_m @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])).ravel()


def _geoms(rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``xpos, xmat, size`` of cylinders given as ``(x, y, z, r, h, tilt, azimuth)``."""
    rows = np.asarray(rows, float).reshape(-1, 7)
    xmat = np.array([_axes(t, a) for t, a in rows[:, 5:7]])
    size = np.column_stack([rows[:, 3:5], np.zeros(len(rows))])
    return rows[:, :3].copy(), xmat, size


def _kernel(xpos, xmat, size, chassis, obst):
    R = len(chassis)
    to_obst, to_robot = np.empty(R), np.empty(R)
    ck.planar_clearances(xpos, xmat, size, np.asarray(chassis, np.int64),
                         np.asarray(obst, np.int64), to_obst, to_robot)
    return to_obst, to_robot


def _pair(a, b) -> float:
    xpos, xmat, size = _geoms([a, b])
    return ck.pair_clearance(xpos, xmat, size, 0, 1)


def _pair_reference(a, b) -> float:
    xpos, xmat, size = _geoms([a, b])
    return float(planar_clearances_reference(xpos, xmat, size, [0], [1])[0][0, 0])


# ---------------------------------------------------------------- kernel vs reference
@pytest.mark.parametrize("layout", ["even", "clustered", "one-far", "coincident"])
def test_grid_search_finds_every_robots_nearest_robot(layout):
    """Many robots (the grid's ring search): each robot's smallest robot clearance is the
    minimum over every pair, computed with the kernel's own pair figure, and agrees with
    the brute-force numpy reference."""
    rng = np.random.default_rng(len(layout))
    R = 30  # the grid's 1 m cells: a few robots a cell, several rings searched
    xy = rng.uniform(0, 8, (R, 2))
    if layout == "clustered":
        xy[: R // 2] = rng.normal(3, 0.3, (R // 2, 2))
    elif layout == "one-far":
        xy[0] = [200.0, -50.0]
    elif layout == "coincident":
        xy[1] = xy[0]
    tilt = np.where(np.arange(R) % 7 == 0, 0.05, 0.0)
    rows = np.column_stack([xy, np.full(R, 0.06), np.full(R, 0.1), np.full(R, 0.045), tilt,
                            rng.uniform(-np.pi, np.pi, R)])
    obst = [[5.0, 5.0, 0.15, 0.4, 0.15, 0.0, 0.0]]
    xpos, xmat, size = _geoms(np.vstack([rows, obst]))
    _, to_robot = _kernel(xpos, xmat, size, range(R), [R])
    brute = np.full(R, np.inf)
    for i in range(R):
        for k in range(i + 1, R):
            c = ck.pair_clearance(xpos, xmat, size, i, k)
            brute[i], brute[k] = min(brute[i], c), min(brute[k], c)
    np.testing.assert_array_equal(to_robot, brute)
    _, rr = planar_clearances_reference(xpos, xmat, size, list(range(R)), [R])
    np.testing.assert_allclose(to_robot, rr.min(axis=1), atol=1e-9)


@pytest.mark.parametrize("max_tilt", [0.0, 0.05, 0.6, math.pi / 2])
def test_kernel_equals_reference_on_random_scenes(max_tilt):
    """Upright, slightly tilted (the closed loop's), steeply tilted and tipped-over chassis
    among upright obstacles, some pairs apart in height: the same minima."""
    rng = np.random.default_rng(int(max_tilt * 100))
    R, M = 3, 4
    for _ in range(6):
        rows = np.column_stack([rng.uniform(-1, 1, (R + M, 2)), rng.uniform(0, 0.4, R + M),
                                rng.uniform(0, 0.6, R + M), rng.uniform(0, 0.2, R + M),
                                rng.uniform(0, max_tilt, R + M) * (np.arange(R + M) < R),
                                rng.uniform(-np.pi, np.pi, R + M)])
        xpos, xmat, size = _geoms(rows)
        to_obst, to_robot = _kernel(xpos, xmat, size, range(R), range(R, R + M))
        ro, rr = planar_clearances_reference(xpos, xmat, size, range(R), range(R, R + M))
        np.testing.assert_allclose(to_obst, ro.min(axis=1), rtol=0, atol=1e-9)
        np.testing.assert_allclose(to_robot, rr.min(axis=1), rtol=0, atol=1e-9)
        for i in range(R):  # every pair, not only the minima
            for j in range(R + M):
                ref = ro[i, j - R] if j >= R else rr[i, j]
                if j != i:
                    assert ck.pair_clearance(xpos, xmat, size, i, j) == pytest.approx(ref, abs=1e-9)


_cylinder = st.tuples(
    st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(0.0, 0.5),  # centre
    st.sampled_from([0.0, 0.1, 0.5]) | st.floats(0.0, 1.0),  # radius (zero included)
    st.sampled_from([0.0, 0.045]) | st.floats(0.0, 0.3),  # half-height (zero included)
    st.sampled_from([0.0, 1e-6, math.pi / 2]) | st.floats(0.0, math.pi / 2),  # tilt
    st.floats(-math.pi, math.pi))  # tilt azimuth


@settings(max_examples=75, deadline=None)  # generic pairs: also every pair of the random
@given(_cylinder, _cylinder, st.booleans())  # scenes above; the degenerate ones: closed forms below
def test_any_pair_equals_the_reference(a, b, coincident):
    if coincident:  # the same centre: no centre line to start from
        b = a[:3] + b[3:]
    assert _pair(a, b) == pytest.approx(_pair_reference(a, b), abs=1e-9)
    assert _pair(a, b) == pytest.approx(_pair(b, a), abs=1e-9)


# ---------------------------------------------------------------- closed forms
def test_degenerate_pairs_have_their_closed_forms():
    up = lambda x, y, r, h=0.05, z=0.1: (x, y, z, r, h, 0.0, 0.0)  # noqa: E731
    assert _pair(up(0, 0, 0.3), up(0, 0, 0.2)) == -0.5  # coincident centres
    assert _pair(up(0, 0, 0.3), up(0.3, 0.4, 0.2)) == pytest.approx(0.0, abs=1e-15)  # touching
    assert _pair(up(0, 0, 0.0), up(0.3, 0.4, 0.0)) == pytest.approx(0.5, abs=1e-15)  # segments
    assert _pair(up(0, 0, 0.0, 0.0), up(0.3, 0.4, 0.2, 0.0)) == pytest.approx(0.3)  # a point
    assert _pair(up(0, 0, 0.0), up(0, 0, 0.0)) == 0.0  # two coincident segments touch
    # Two tipped-over cylinders (rectangular footprints, half-widths r and h) on one centre,
    # aligned: the shortest separating translation is across the narrower side.
    flipped = (0.0, 0.0, 0.1, 0.3, 0.1, math.pi / 2, 0.4)
    assert _pair(flipped, flipped) == pytest.approx(-0.2, abs=1e-12)
    # Apart in height: the 3-D gap of the two upright cylinders, whatever the plane says.
    assert _pair(up(0, 0, 0.3, z=0.0), up(0, 0, 0.2, z=0.25)) == pytest.approx(0.15)
    assert _pair(up(0, 0, 0.3, z=0.0), up(0.8, 0, 0.2, z=0.1)) == pytest.approx(0.3)
    assert _pair(up(0, 0, 0.3, z=0.0), up(0, 0, 0.2, z=0.1)) == 0.0  # stacked, touching
    assert _pair(up(0, 0, 0.3, z=0.0), up(0, 0, 0.2, z=0.0999)) == -0.5  # overlapping


def test_no_obstacle_and_one_robot_read_inf():
    xpos, xmat, size = _geoms([(0, 0, 0.1, 0.1, 0.05, 0.0, 0.0)])
    to_obst, to_robot = _kernel(xpos, xmat, size, [0], [])
    assert np.isinf(to_obst).all() and np.isinf(to_robot).all()
    ro, rr = planar_clearances_reference(xpos, xmat, size, [0], [])
    assert ro.shape == (1, 0) and np.isinf(rr).all()


# ---------------------------------------------------------------- against MuJoCo
def _scene(n_robots=4):
    obstacles = [Circle(center=c, radius=r) for c, r in
                 (((0.0, 0.0), 2.5), ((4.0, 0.5), 0.5), ((2.0, 4.0), 0.4), ((5.0, 4.0), 0.3))]
    robots = [DiffDriveSpec(f"r{i}", 0.1 + 0.05 * i, (-3.0 + i, -3.5), 0.0)
              for i in range(n_robots)]
    return build_mobile_scene(robots, obstacles, BOUNDS)


def _pose(scene, i, x, y, yaw=0.0, tilt=0.0, azimuth=0.0, z=0.0) -> None:
    """Robot ``i`` at ``(x, y, z)``, yawed, then tilted towards ``azimuth``; recomputed."""
    m = scene.model  # robot i's free joint, on its attachment frame "robot{i}/"
    q = m.jnt_qposadr[m.body_jntadr[m.body(f"robot{i}/").id]]
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, _axes(tilt, azimuth, yaw))
    scene.data.qpos[q:q + 7] = [x, y, z, *quat]
    mujoco.mj_forward(scene.model, scene.data)


def _random_state(scene, rng, max_tilt) -> None:
    """Every robot beside (sometimes in) an obstacle or next to another robot, tilted."""
    for i in range(scene.n_robots):
        c = scene.obstacles[rng.integers(scene.n_obstacles)]
        ang = rng.uniform(-np.pi, np.pi)
        rad = c.radius + scene.robots[i].radius + rng.uniform(-0.05, 0.4)
        x, y = np.asarray(c.center) + rad * np.array([np.cos(ang), np.sin(ang)])
        if i and rng.random() < 0.4:
            x, y = np.array(scene.robot_pose(i - 1)[:2]) + rng.uniform(-0.4, 0.4, 2)
        _pose(scene, i, x, y, rng.uniform(-np.pi, np.pi), rng.uniform(0, max_tilt),
              rng.uniform(-np.pi, np.pi))


def _mj(scene, a, b) -> float:
    return mujoco.mj_geomDistance(scene.model, scene.data, int(a), int(b), 50.0, None)


@pytest.mark.parametrize("max_tilt", [0.0, math.radians(5)])
def test_planar_equals_mj_geomDistance_when_separated(max_tilt):
    """A chassis within the obstacles' height: apart from an obstacle, the footprint
    distance is the 3-D distance; two robots apart: equal upright, at most it tilted. The
    monitor's figures are the reference's minima on the same MuJoCo state."""
    scene = _scene()
    m, d = scene.model, scene.data
    measure = planar_clearances(scene)
    rng = np.random.default_rng(7)
    chassis, obst = scene.chassis_geom_ids, scene.obstacle_geom_ids
    seen = 0
    for k in range(15):
        _random_state(scene, rng, max_tilt)
        pairs = np.full((len(chassis), len(obst) + len(chassis)), np.inf)
        for i, a in enumerate(chassis):
            for j, b in enumerate(list(obst) + list(chassis)):
                if b == a:
                    continue
                planar, mj = ck.pair_clearance(d.geom_xpos, d.geom_xmat, m.geom_size, a, b), _mj(scene, a, b)
                pairs[i, j] = planar
                if mj > 1e-4:
                    seen += 1
                    if b in obst or max_tilt == 0.0:
                        assert planar == pytest.approx(mj, abs=1e-6)
                    assert planar <= mj + 1e-6
        to_obst, to_robot = measure()
        np.testing.assert_allclose(to_obst, pairs[:, :len(obst)].min(axis=1), rtol=0, atol=1e-9)
        np.testing.assert_allclose(to_robot, pairs[:, len(obst):].min(axis=1), rtol=0, atol=1e-9)
        if k % 5 == 0:  # the numpy reference is slow; the kernel equals it on every pair of
            # test_kernel_equals_reference_on_random_scenes, and here on these states
            ro, rr = planar_clearances_reference(d.geom_xpos, d.geom_xmat, m.geom_size, chassis,
                                                 obst)
            np.testing.assert_allclose(to_obst, ro.min(axis=1), rtol=0, atol=1e-9)
            np.testing.assert_allclose(to_robot, rr.min(axis=1), rtol=0, atol=1e-9)
    assert seen > 100


def test_chassis_deep_inside_a_cylinder_reports_the_planar_depth():
    """1.1 m deep in the plane: mj_geomDistance says -0.105 (push the chassis down through
    the floor, 3-D's smallest translation); the planar figure says -1.1."""
    scene = _scene(1)
    chassis, obst = scene.chassis_geom_ids[0], scene.obstacle_geom_ids[0]  # r 0.1, r 2.5
    scene.set_robot_pose(0, 1.5, 0.0, 0.3)
    assert _mj(scene, chassis, obst) == pytest.approx(-0.105, abs=1e-6)
    assert planar_clearances(scene)()[0] == [pytest.approx(-1.1, abs=1e-12)]
    # Leaning 3 degrees inwards about the wheel axle: the chassis centre (0.06 m up) moves
    # in, and the footprint reaches r cos + h sin along the lean.
    c, s = math.cos(math.radians(3)), math.sin(math.radians(3))
    _pose(scene, 0, 1.5, 0.0, tilt=math.radians(3), azimuth=math.pi)
    depth = (1.5 - 0.06 * s) - 2.5 - (0.1 * c + 0.045 * s)
    assert planar_clearances(scene)()[0][0] == pytest.approx(depth, abs=1e-12)


def test_objects_apart_in_height_are_not_in_contact():
    """A chassis lifted over a 0.3 m obstacle: its figure is the 3-D gap, MuJoCo's."""
    scene = _scene(1)
    chassis, obst = scene.chassis_geom_ids[0], scene.obstacle_geom_ids[0]
    for x, z in ((0.0, 0.4), (2.0, 0.5), (2.7, 0.5), (2.7, 0.3), (1.0, 0.29)):
        _pose(scene, 0, x, 0.0, z=z)
        figure = planar_clearances(scene)()[0][0]
        assert figure > 0 and figure == pytest.approx(_mj(scene, chassis, obst), abs=1e-6)


def test_contact_screen_holds_for_planar_figures():
    """Whenever a chassis has a contact, its planar figure is within contact_screen_m (so
    the monitor, which counts contacts only then, misses none)."""
    scene = _scene(3)
    measure = planar_clearances(scene)
    rng = np.random.default_rng(4)
    touching = 0
    for _ in range(300):
        _random_state(scene, rng, math.radians(3))
        co, cr = scene.count_robot_contacts()
        to_obst, to_robot = measure()
        if co or cr:
            touching += 1
            assert min(to_obst + to_robot) <= scene.contact_screen_m
    assert touching >= 30


def test_monitor_logs_the_planar_figures():
    scene = _scene(2)
    _pose(scene, 0, 1.5, 0.0)
    monitor = MobileMonitor(scene)
    monitor.observe(0)
    traj = monitor.trajectory(1)
    assert traj["clearance_obstacles"][0, 0] == pytest.approx(-1.1, abs=1e-12)
    assert traj["clearance_robots"].shape == (1, 2)
    with pytest.raises(ValueError, match="cylinder"):
        scene.model.geom_type[scene.obstacle_geom_ids[0]] = mujoco.mjtGeom.mjGEOM_BOX
        MobileMonitor(scene)


# ---------------------------------------------------------------- summaries
def test_arm_summary_states_its_3d_measure(tmp_path):
    out = tmp_path / "arm"
    assert main(["run", "two-link-arm", "--out", str(out), "-q", "--no-video",
                 "--no-recording"]) == 0
    s = json.loads((out / "summary.json").read_text())
    measure = s["clearance_measure"]
    assert "mj_geomDistance" in measure["min_clearance_m"]
    assert measure["min_clearance_m"].startswith("3-D signed distance")
    assert "not MuJoCo" in measure["min_capsule_clearance_m"]

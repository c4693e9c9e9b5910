"""Moving obstacle spheres in MuJoCo (sim/arm/motion.py, sim/arm/scene.py).

Properties checked:
- :func:`update_spheres` puts every moving sphere's mocap body at centre + offset(t)
  (constant velocity, sinusoid, random walk) and leaves the static ones where they are;
- the random walk is a pure function of ``t`` (the same whatever was asked before, in
  a fresh object), stays in its cube, moves continuously and is seeded;
- executing a plan moves the spheres on the simulation clock: the intruder of
  baxter-7dof-intruder swings in MuJoCo as its sinusoid says, while the arm moves.
"""

from __future__ import annotations

import mujoco
import numpy as np

from cbfrrt.experiments.arm.plan import plan_arm
from cbfrrt.experiments.scenario import load
from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim.arm.model import robot_model
from cbfrrt.sim.arm.motion import ConstantVelocity, RandomWalk, Sinusoid
from cbfrrt.sim.arm.scene import build_arm_scene, execute_arm, update_spheres


def test_update_spheres_places_each_kind():
    arm = robot_model("two-link-arm")
    spheres = [Sphere([5.0, 0.0, 0.0], 0.5), Sphere([0.0, 5.0, 0.0], 0.5, [0.1, -0.2, 0.0]),
               Sphere([-5.0, 0.0, 0.0], 0.5), Sphere([0.0, -5.0, 0.0], 0.5)]
    walk = RandomWalk(0.05, 4, 0.3)
    motions = [None, ConstantVelocity(np.array([0.1, -0.2, 0.0])),
               Sinusoid(np.array([0.0, 0.4, 0.0]), 0.5, 0.3), walk]
    scene = build_arm_scene(arm, spheres, motions=motions)
    assert len(scene.moving) == 3
    assert len(build_arm_scene(arm, spheres).moving) == 1  # default: the velocities
    m = scene.mj_model
    d = mujoco.MjData(m)
    mid = [m.body_mocapid[m.body(f"obstacle{i}").id] for i in range(4)]
    for t in (0.0, 0.7, 3.2):
        update_spheres(scene, d, t)
        np.testing.assert_array_equal(d.mocap_pos[mid[0]], spheres[0].center)
        np.testing.assert_allclose(d.mocap_pos[mid[1]], spheres[1].center_at(t), atol=1e-15)
        np.testing.assert_allclose(
            d.mocap_pos[mid[2]], spheres[2].center + [0.0, 0.4 * np.sin(np.pi * t + 0.3), 0.0],
            atol=1e-15)
        np.testing.assert_array_equal(d.mocap_pos[mid[3]], spheres[3].center + walk.offset(t))
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.geom_xpos[m.geom("obstacle2").id], d.mocap_pos[mid[2]])


def test_random_walk_is_pure_bounded_continuous_and_seeded():
    times = np.linspace(0.0, 400.0, 4001)  # past the first block of knots
    a = RandomWalk(0.05, 7, 0.2)
    forward = np.array([a.offset(t) for t in times])
    b = RandomWalk(0.05, 7, 0.2)
    backward = np.array([b.offset(t) for t in times[::-1]])[::-1]
    np.testing.assert_array_equal(forward, backward)
    assert np.abs(forward).max() <= 0.2 + 1e-12
    assert np.abs(forward).max() > 0.1  # it does wander
    np.testing.assert_array_equal(forward[0], np.zeros(3))
    # continuous: at most one step per knot interval, linear in between
    assert np.linalg.norm(np.diff(forward, axis=0), axis=1).max() <= 0.05 + 1e-12
    other = np.array([RandomWalk(0.05, 8, 0.2).offset(t) for t in times[:50]])
    assert not np.array_equal(other, forward[:50])


def test_intruder_moves_in_mujoco_while_the_arm_executes():
    scn = load("baxter-7dof-intruder", {"planner.max_time_s": 120.0})
    plan = plan_arm(scn, 0)
    assert plan.success and len(plan.spheres) == 3
    spheres, motions = scn.scene_spheres()
    arm = robot_model(scn.robot)
    scene = build_arm_scene(arm, spheres, motions=motions)
    gid = scene.mj_model.geom(scene.obstacle_geoms[3]).id
    seen = []
    out = execute_arm(arm, spheres, plan.path_t, plan.path_q, scn.sim.physics_dt,
                      scn.sim.control_dt, settle_s=2.0, scene=scene,
                      on_step=lambda d: seen.append((d.time, d.geom_xpos[gid].copy())))
    t = np.array([s[0] for s in seen])
    z = np.array([s[1][2] for s in seen])
    # after each step, the geoms are where update_spheres put them before that step
    dt = scn.sim.physics_dt
    expect = 0.9 + 0.3 * np.sin(2 * np.pi * 0.1 * np.maximum(t - dt, 0.0))
    np.testing.assert_allclose(z[1:], expect[1:], atol=1e-9)
    assert z.max() - z.min() > 0.2
    assert len(out["t"]) == len(t)

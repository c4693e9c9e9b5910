"""Arm scenarios, IK goals and joint-space CBF-RRT plans (experiments/arm*.py, planning/arm/ik.py).

Properties checked:
- the three arm scenario files validate, and their stated facts hold (start/goal free,
  the straight joint-space routes of two-link-arm and baxter-7dof collide, the
  baxter-4dof barrier is active along the path as in paper Fig. 24);
- plans succeed for a few seeds, are deterministic in the seed, start at the start,
  end in the goal ball, hold the fixed joints, and keep a positive capsule clearance
  at every sub-node (checked with ArmKinematics, independently of the barrier code);
- the IK goal satisfies the joint limits and puts the end effector on the target;
  unreachable targets raise, non-converging ones say so;
- bad arm scenario inputs raise InputError with a one-line message naming the field.
"""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

from cbfrrt.experiments.arm.plan import plan_arm
from cbfrrt.experiments.arm.schema import ArmScenario
from cbfrrt.experiments.errors import InputError, RunFailed
from cbfrrt.experiments.scenario import SCENARIO_DIR, load, parse
from cbfrrt.planning.arm.barriers import capsule_clearances, min_capsule_clearance
from cbfrrt.planning.arm.ik import IKOptions, UnreachableTargetError, solve_ee_ik
from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim.arm.model import robot_model
from cbfrrt.sim.arm.scene import build_arm_scene
from tests.helpers import arm_tree

ARM_SCENARIOS = ["two-link-arm", "baxter-4dof", "baxter-7dof"]
# Deterministic: the iteration budget, not the clock, bounds these runs.
NO_CLOCK = {"planner.max_time_s": 120.0}
SEEDS = {"two-link-arm": [0, 1, 2], "baxter-4dof": [0, 1, 2], "baxter-7dof": [0, 1]}


def _raw(name):
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


@pytest.fixture(scope="module")
def plans():
    out = {}
    for name, seeds in SEEDS.items():
        scn = load(name, NO_CLOCK)
        out[name] = [plan_arm(scn, s) for s in seeds]
    return out


@pytest.mark.parametrize("name", ARM_SCENARIOS)
def test_scenario_validates(name):
    scn = load(name)
    assert isinstance(scn, ArmScenario) and scn.type == "arm" and scn.name == name
    arm = robot_model(scn.robot)
    kin = arm.kinematics()
    spheres = scn.spheres()
    assert min_capsule_clearance(kin, spheres, scn.full_q(scn.start)) > 0
    if scn.goal is not None:
        assert min_capsule_clearance(kin, spheres, scn.full_q(scn.goal)) > 0


def _straight_min_clearance(scn, q0, q1, n=401):
    kin = robot_model(scn.robot).kinematics()
    spheres = scn.spheres()
    return min(min_capsule_clearance(kin, spheres, q0 + s * (q1 - q0))
               for s in np.linspace(0.0, 1.0, n))


def test_two_link_paper_numbers_and_straight_route_collides():
    scn = load("two-link-arm")
    assert scn.start == [2.0, 2.1] and scn.goal == [1.35, -0.3]
    assert [(o.center[:2], o.radius) for o in scn.obstacles] == [
        ([5.0, 0.0], 3.0), ([0.0, -5.0], 1.5), ([-3.75, 6.0], 2.5), ([6.0, 6.0], 2.0)]
    p = scn.planner
    assert (p.sigma2, p.k, p.edge_duration, p.eta_vs, p.eta_ss, p.delta_1, p.delta_2) == (
        0.4, 2.0, 0.3, 3.0, 3.0, 5.0, 0.5)
    assert [c.radius for c in robot_model("two-link-arm").capsules] == [0.3, 0.3]
    assert _straight_min_clearance(scn, scn.full_q(scn.start), scn.full_q(scn.goal)) < 0


def test_baxter_4dof_paper_numbers_and_obstacle_frame():
    scn = load("baxter-4dof")
    assert scn.active_names == ["s0", "s1", "e0", "e1"]
    np.testing.assert_allclose(scn.start, [0, -np.pi / 3, 0, 0])
    np.testing.assert_allclose(scn.goal, [-np.pi / 3, 0, 0, np.pi / 2])
    (sph,) = scn.spheres()
    # [0.75, 0.5, 0] in {BL} = W_T_BL applied (README of assets/baxter).
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    W_T_BL = np.array([[c, s, 0, 0.278], [-s, c, 0, -0.064], [0, 0, 1, 1.104]])
    np.testing.assert_allclose(sph.center, W_T_BL @ [0.75, 0.5, 0.0, 1.0], atol=1e-12)
    assert sph.radius == 0.5


def test_baxter_7dof_straight_route_to_ik_goal_collides(plans):
    plan = plans["baxter-7dof"][0]
    assert plan.ik is not None and plan.ik.converged
    assert _straight_min_clearance(plan.scenario, plan.q_start, plan.q_goal) < 0
    assert len(plan.scenario.obstacles) >= 3


@pytest.mark.parametrize("name", ARM_SCENARIOS)
def test_plans_succeed_with_positive_clearance_at_every_subnode(plans, name):
    for plan in plans[name]:
        scn = plan.scenario
        assert plan.success, plan.result.stats.stop_reason
        kin = robot_model(scn.robot).kinematics()
        Q = plan.path_q
        assert Q.shape == (len(plan.path_t), len(scn.joint_names))
        np.testing.assert_allclose(Q[0], plan.q_start)
        dofs = plan.active_dofs
        assert np.linalg.norm(Q[-1, dofs] - plan.q_goal[dofs]) <= scn.goal_radius + 1e-12
        fixed = [j for j in range(Q.shape[1]) if j not in dofs]
        assert np.all(Q[:, fixed] == plan.q_start[fixed])
        arm = robot_model(scn.robot)
        assert np.all(Q >= arm.lower - 1e-9) and np.all(Q <= arm.upper + 1e-9)
        clear = np.array([capsule_clearances(kin, plan.spheres, q).min() for q in Q])
        assert np.all(clear > 0), f"seed {plan.seed}: min clearance {clear.min()}"
        np.testing.assert_allclose(plan.clearance, clear, atol=1e-12)
        assert plan.values.shape == plan.active.shape == (len(Q), len(plan.labels))
        caps = plan.capsule_barrier.n_rows
        assert np.all(plan.values[:, :caps][plan.active[:, :caps]] > 0)


def test_baxter_4dof_barrier_is_active_on_the_way(plans):
    for plan in plans["baxter-4dof"]:
        caps = plan.capsule_barrier.n_rows
        act = plan.active[:, :caps]
        assert act.any(axis=0).all()  # every link-sphere barrier is active somewhere


def test_plan_is_deterministic_in_the_seed(plans):
    scn = load("baxter-4dof", NO_CLOCK)
    again = plan_arm(scn, SEEDS["baxter-4dof"][0])
    np.testing.assert_array_equal(again.path_q, plans["baxter-4dof"][0].path_q)
    other = plan_arm(scn, SEEDS["baxter-4dof"][1])
    assert not np.array_equal(other.path_q[:5], again.path_q[:5])


# --------------------------------------------------------------------------- IK
def test_ik_goal_within_limits_and_on_target(plans):
    plan = plans["baxter-7dof"][0]
    scn = plan.scenario
    arm = robot_model(scn.robot)
    q = plan.q_goal
    assert np.all(q >= arm.lower) and np.all(q <= arm.upper)
    ee = arm.kinematics().ee_position(q)  # Pinocchio, independent of MuJoCo/mink
    assert np.linalg.norm(ee - np.array(scn.ee_goal)) <= scn.ik.position_tolerance
    assert plan.ik.min_clearance >= scn.ik.min_clearance - 1e-6
    assert min_capsule_clearance(arm.kinematics(), plan.spheres, q) > 0


def test_ik_from_the_start_with_frozen_joints():
    arm = robot_model("baxter")
    scene = build_arm_scene(arm, [Sphere([1.5, 0.5, 0.3], 0.1)])
    seed = np.array([0.2, -0.5, 0.0, 1.0, 0.3, 0.9, -0.4])
    target = arm.kinematics().ee_position(np.array([-0.3, -0.2, 0.4, 1.2, 0.3, 0.9, -0.4]))
    frozen = scene.joint_names[4:]
    res = solve_ee_ik(scene.mj_model, scene.joint_names, target, seed, ee_site=scene.ee_site,
                      capsule_geoms=scene.capsule_geoms, obstacle_geoms=scene.obstacle_geoms,
                      frozen_joints=frozen)
    assert res.converged and res.position_error <= 1e-3
    np.testing.assert_allclose(res.q[4:], seed[4:], atol=1e-9)
    assert np.linalg.norm(arm.kinematics().ee_position(res.q) - target) <= 1e-3


def test_ik_unreachable_raises_and_nonconvergence_is_reported():
    arm = robot_model("two-link-arm")
    scene = build_arm_scene(arm, [])
    with pytest.raises(UnreachableTargetError, match="reach"):
        solve_ee_ik(scene.mj_model, scene.joint_names, [7.0, 0.0, 0.0], [0.1, 0.1],
                    ee_site=scene.ee_site)
    assert issubclass(UnreachableTargetError, ValueError)
    # Within the reach bound but off the arm's plane: no configuration reaches it.
    res = solve_ee_ik(scene.mj_model, scene.joint_names, [3.0, 0.0, 1.0], [0.1, 0.1],
                      ee_site=scene.ee_site, options=IKOptions(max_iterations=50))
    assert not res.converged and res.position_error > 0.9


# --------------------------------------------------------------------------- bad inputs
def _bad(name, mutate):
    data = copy.deepcopy(_raw(name))
    mutate(data)
    with pytest.raises(InputError) as exc:
        parse(data, f"{name}.toml")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(f"{name}.toml")
    return msg


def _set(path, value):
    def f(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
    return f


def test_bad_inputs_raise_one_line_input_errors():
    cases = [
        ("two-link-arm", _set(["start"], [2.0]), "start has 1 angles"),
        ("two-link-arm", _set(["start"], [2.0, 4.0]), "outside the joint limits"),
        ("two-link-arm", _set(["goal"], [0.0, 0.0]), "goal collides"),
        ("two-link-arm", _set(["start"], [0.0, 0.0]), "start collides"),
        ("two-link-arm", _set(["robot"], "ur5"), "robot"),
        ("two-link-arm", _set(["bogus"], 1), "unknown key"),
        ("two-link-arm", _set(["planner", "speed"], 9.0), "exceeds planner.u_max"),
        ("two-link-arm", _set(["ee_goal"], [3.0, 3.0, 0.0]), "exactly one of goal"),
        ("baxter-4dof", _set(["active_joints"], ["s0", "s1", "e0", "elbow"]), "unknown joint"),
        ("baxter-4dof", _set(["fixed"], {"w0": 0.0, "w1": 0.0}), "no angle for the inactive"),
        ("baxter-4dof", _set(["fixed"], {"w0": 0.0, "w1": 0.0, "w2": 0.0, "wx": 1.0}),
         "fixed: unknown joint"),
        ("baxter-4dof", _set(["fixed"], {"w0": 0.0, "w1": 9.0, "w2": 0.0}), "fixed.w1"),
        ("baxter-4dof", _set(["obstacles", 0, "frame"], "torso"), "frame"),
        ("baxter-4dof", _set(["obstacles", 0, "radius"], -0.5), "radius"),
        ("baxter-7dof", _set(["ee_goal"], [3.0, 0.0, 1.0]), "beyond the arm's reach"),
        ("baxter-7dof", _set(["ee_goal"], [0.914, -0.532, 1.13]), "inside obstacles[0]"),
        ("baxter-7dof", _set(["ee_goal_quat"], [0.0, 0.0, 0.0, 0.0]), "non-zero"),
        ("baxter-7dof", _set(["ik", "seed"], [0.0] * 6), "ik.seed has 6"),
    ]
    for name, mutate, expect in cases:
        msg = _bad(name, mutate)
        assert expect in msg, msg


def test_ik_that_does_not_converge_is_a_one_line_run_failure():
    data = copy.deepcopy(_raw("baxter-7dof"))
    del data["ik"]["seed"]  # from the start, far from the goal
    data["ik"]["max_iterations"] = 1
    scn = parse(data, "x.toml")
    with pytest.raises(RunFailed, match="did not converge") as exc:
        plan_arm(scn, 0)
    assert "\n" not in str(exc.value)


# --------------------------------------------------------------------------- MuJoCo
@pytest.mark.parametrize("name", ARM_SCENARIOS)
def test_mujoco_geom_distance_agrees_with_capsule_clearance(plans, name):
    """MuJoCo's mj_geomDistance (capsule geom vs sphere geom) = the barrier's geometry."""
    import mujoco

    from cbfrrt.sim.monitors import link_clearances

    plan = plans[name][0]
    arm = robot_model(plan.scenario.robot)
    scene = build_arm_scene(arm, plan.spheres)
    m = scene.mj_model
    d = mujoco.MjData(m)
    qadr = [m.jnt_qposadr[m.joint(n).id] for n in scene.joint_names]
    kin = arm.kinematics()
    for q in plan.path_q[:: max(1, len(plan.path_q) // 15)]:
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(link_clearances(scene, d),
                                   capsule_clearances(kin, plan.spheres, q), atol=1e-9)


def test_execute_arm_tracks_the_plan(plans):
    from cbfrrt.sim.arm.scene import execute_arm

    plan = plans["baxter-4dof"][0]
    scn = plan.scenario
    out = execute_arm(robot_model(scn.robot), plan.spheres, plan.path_t, plan.path_q,
                      scn.sim.physics_dt, scn.sim.control_dt)
    T = len(out["t"])
    assert out["qpos"].shape == out["qref"].shape == (T, 7)
    assert out["link_clearance"].shape == (T, 3) and out["contacts"].shape == (T,)
    assert np.all(np.isfinite(out["qpos"]))
    np.testing.assert_allclose(out["qpos"][-1], plan.path_q[-1], atol=1e-3)
    assert out["contacts"].sum() == 0 and out["link_clearance"].min() > 0


def test_compiled_and_reference_planner_grow_the_same_tree(plans):
    """The compiled edges (the default) and the numpy reference grow the same tree; the
    capsule rows differ by round-off only (summation order), far below 1e-9."""
    plan = plans["baxter-4dof"][0]
    paths = [arm_tree(plan.scenario, plan, compiled).path_x for compiled in (True, False)]
    assert paths[0].shape == paths[1].shape
    np.testing.assert_allclose(paths[0], paths[1], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(paths[0], plan.result.path_x)


def test_ik_with_orientation_target():
    import mujoco

    arm = robot_model("baxter")
    scene = build_arm_scene(arm, [])
    m = scene.mj_model
    d = mujoco.MjData(m)
    q_true = np.array([-0.2, -0.4, 0.3, 1.0, 0.2, 0.8, -0.3])
    qadr = [m.jnt_qposadr[m.joint(n).id] for n in scene.joint_names]
    d.qpos[qadr] = q_true
    mujoco.mj_kinematics(m, d)
    site = m.site(scene.ee_site).id
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, d.site_xmat[site])
    res = solve_ee_ik(m, scene.joint_names, d.site_xpos[site].copy(), q_true + 0.15,
                      target_quat=quat, ee_site=scene.ee_site)
    assert res.converged and res.position_error <= 1e-3 and res.orientation_error <= 1e-2
    assert np.all(res.q >= arm.lower) and np.all(res.q <= arm.upper)


def test_baxter_7dof_seed_15_no_subnode_below_zero():
    """The capsule-sphere ``h`` is not convex in ``q``, and explicit Euler sub-steps
    overshoot on this instance (20 of ~2405 tree sub-nodes would reach ``h = -2.6e-4``).
    A sub-node where some ``h`` turns negative is not accepted: the edge ends before it.
    Every sub-node of the tree (not only the path) is checked with the barrier's numpy
    values, independently of the kernel's own ``h``."""
    plan = plan_arm(load("baxter-7dof", NO_CLOCK), 15)
    res = plan.result
    assert res.success
    assert res.stats.edges_cut_unsafe >= 1  # the overshooting sub-steps were cut
    X = np.concatenate(res.tree.edge_states)
    T = np.concatenate(res.tree.edge_times)
    H = plan.barrier.values_batch(X, T)
    assert len(X) > 2000
    assert H.min() >= 0.0, (H.min(), int((H < 0).sum()))

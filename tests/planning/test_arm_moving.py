"""Arms among moving spheres: space-time planning (planning/arm/barriers.py, the compiled
arm rows, experiments/arm/plan.py) and the moving-sphere scenarios.

Properties checked:
- the time-varying capsule-sphere rows: ``dh/dt`` equals a central difference in ``t``,
  ``dh/dq`` one in ``q`` at that time, ``h_dot`` one along ``(q + tau u, t + tau)``, and
  the active rows are ``grad h . u >= -k h - dh/dt``;
- the compiled edges and the numpy reference grow the same tree among moving spheres;
- plans of the moving scenarios keep every tree sub-node clear of the spheres where they
  are at its time (checked with ArmKinematics and ``Sphere.center_at``, apart from the
  barrier), and their straight timed routes would not;
- a sphere with ``known = false`` is invisible to the planner: baxter-7dof-intruder
  plans exactly baxter-7dof's tree whatever the intruder's motion;
- bad moving-sphere fields are one-line input errors naming the field.
"""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

from cbfrrt.experiments.arm.plan import ik_goal, plan_arm, planner_options
from cbfrrt.experiments.errors import InputError
from cbfrrt.experiments.scenario import SCENARIO_DIR, load, parse
from cbfrrt.planning.arm.barriers import INACTIVE_B, CapsuleSphereBarrier, capsule_clearances
from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim.arm.model import load_arm, robot_kinematics
from tests.helpers import arm_tree, spheres_near

NO_CLOCK = {"planner.max_time_s": 120.0}  # the iteration budget, not the clock, bounds runs


def _moving(spheres, rng, speed):
    return [Sphere(s.center, s.radius, rng.normal(size=3) * speed) for s in spheres]


@pytest.mark.parametrize(("name", "dofs"), [("two-link-arm", None), ("baxter", None),
                                            ("baxter", [0, 1, 2, 3])])
def test_time_varying_rows_match_finite_differences(name, dofs):
    arm = load_arm(name)
    rng = np.random.default_rng(3)
    scale = max(c.length for c in arm.capsules)
    eps = 1e-6
    checked = 0
    for _ in range(6):
        q_fixed = rng.uniform(arm.lower, arm.upper)
        bar = CapsuleSphereBarrier(arm.kinematics(), _moving(spheres_near(arm, rng, 5), rng,
                                                              0.3 * scale),
                                   k=1.5, delta_1=2.0 * scale, delta_2=scale,
                                   active_dofs=dofs, q_fixed=q_fixed)
        assert bar.moving
        cols = list(range(arm.nq)) if dofs is None else dofs
        for x in rng.uniform(arm.lower, arm.upper, size=(5, arm.nq))[:, cols]:
            t = float(rng.uniform(0.0, 3.0))
            X, T = x[None], np.array([t])
            h = bar.values_batch(X, T)[0]
            dt_fd = (bar.values_batch(X, T + eps) - bar.values_batch(X, T - eps))[0] / (2 * eps)
            np.testing.assert_allclose(bar.time_derivative_batch(X, T)[0], dt_fd,
                                       rtol=1e-5, atol=1e-6 * scale ** 2)
            G = bar.grad_batch(X, T)[0]
            for a in range(len(x)):
                e = np.zeros(len(x))
                e[a] = eps
                fd = (bar.values_batch((x + e)[None], T) - bar.values_batch((x - e)[None], T))[0]
                np.testing.assert_allclose(G[:, a], fd / (2 * eps), rtol=1e-5,
                                           atol=1e-6 * scale ** 2)
            u = rng.normal(size=len(x))
            along = (bar.values_batch((x + eps * u)[None], T + eps)
                     - bar.values_batch((x - eps * u)[None], T - eps))[0] / (2 * eps)
            np.testing.assert_allclose(bar.h_dot(x, t, u), along, rtol=1e-5,
                                       atol=1e-6 * scale ** 2)
            A, b = bar.rows_batch(X, T)
            on = b[0] != INACTIVE_B
            np.testing.assert_allclose(A[0][on], G[on], rtol=0, atol=1e-12 * scale ** 2)
            np.testing.assert_allclose(
                b[0][on], (-1.5 * h - bar.time_derivative_batch(X, T)[0])[on],
                rtol=1e-12, atol=1e-12 * scale ** 2)
            checked += int(on.sum())
    assert checked > 0


def test_static_spheres_ignore_the_time():
    """Without velocities the rows are those of the static barrier at every time."""
    arm = load_arm("baxter")
    rng = np.random.default_rng(5)
    bar = CapsuleSphereBarrier(arm.kinematics(), spheres_near(arm, rng, 4), 2.0, 1.0, 0.5)
    assert not bar.moving
    X = rng.uniform(arm.lower, arm.upper, size=(8, arm.nq))
    A0, b0 = bar.rows_batch(X)
    A1, b1 = bar.rows_batch(X, np.linspace(0.0, 30.0, 8))
    np.testing.assert_array_equal(A0, A1)
    np.testing.assert_array_equal(b0, b1)


def test_compiled_and_reference_planner_grow_the_same_tree_among_moving_spheres():
    scn = load("two-link-arm-moving", NO_CLOCK)
    plan = plan_arm(scn, 0)
    assert any(s.moving for s in plan.spheres)
    fast, ref = arm_tree(scn, plan, True), arm_tree(scn, plan, False)
    assert fast.success and len(fast.tree) == len(ref.tree)
    np.testing.assert_allclose(fast.path_x, ref.path_x, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fast.path_t, ref.path_t)
    np.testing.assert_array_equal(fast.path_x, plan.result.path_x)


def _straight_clearance(scn, spheres, n=201):
    """Smallest clearance of the straight joint-space route at the planner's speed, with
    the spheres where they are at each time."""
    kin = robot_kinematics(scn.robot)
    q0 = scn.full_q(scn.start)
    q1 = scn.full_q(scn.goal) if scn.goal is not None else ik_goal(scn, spheres).q
    T = np.linalg.norm((q1 - q0)[scn.active_dofs]) / scn.planner.speed
    return min(capsule_clearances(kin, spheres, q0 + s * (q1 - q0), s * T).min()
               for s in np.linspace(0.0, 1.0, n))


@pytest.mark.parametrize(("name", "seeds"), [("two-link-arm-moving", [0, 1]),
                                             ("baxter-7dof-moving", [0])])
def test_moving_plans_stay_clear_in_space_time(name, seeds):
    scn = load(name, NO_CLOCK)
    spheres = scn.spheres()
    assert any(s.moving for s in spheres)
    assert _straight_clearance(scn, spheres) < 0  # the straight timed route collides
    kin = robot_kinematics(scn.robot)
    for seed in seeds:
        plan = plan_arm(scn, seed)
        assert plan.success
        tree = plan.result.tree
        X = np.concatenate(tree.edge_states)
        T = np.concatenate(tree.edge_times)
        Q = plan.capsule_barrier.full_q(X)
        g = min(capsule_clearances(kin, spheres, q, t).min() for q, t in zip(Q, T, strict=True))
        assert g > 0, (seed, g)
        # the path is timed: sub-node times rise by the planner's sub-step
        np.testing.assert_allclose(np.diff(plan.path_t), planner_options(scn).dt, rtol=1e-9)


def test_moving_scenarios_stated_facts():
    """What the files say: two-link-arm-moving's start is free at every time and its goal
    blocked while obstacles[0] falls through it; baxter-7dof-moving's moving sphere is
    clear of the start and of the static spheres at every time."""
    ts = np.linspace(0.0, 60.0, 601)
    scn = load("two-link-arm-moving")
    kin, sp = robot_kinematics(scn.robot), scn.spheres()
    start, goal = scn.full_q(scn.start), scn.full_q(scn.goal)
    assert min(capsule_clearances(kin, sp, start, t).min() for t in ts) > 0.3
    blocked = [t for t in ts if capsule_clearances(kin, sp, goal, t).min() < 0]
    assert 8.5 < min(blocked) < 9.5 and 17.0 < max(blocked) < 18.0
    scn = load("baxter-7dof-moving")
    kin, sp = robot_kinematics(scn.robot), scn.spheres()
    (mv,) = [s for s in sp if s.moving]
    assert min(capsule_clearances(kin, [mv], scn.full_q(scn.start), t).min() for t in ts) > 0.4
    for s in sp:
        if s is not mv:
            assert min(np.linalg.norm(mv.center_at(t) - s.center) for t in ts) > (
                mv.radius + s.radius + 0.03)


def _raw(name):
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


def test_unknown_sphere_is_invisible_to_the_planner():
    base = plan_arm(load("baxter-7dof", NO_CLOCK), 0)
    raw = _raw("baxter-7dof-intruder")
    raw["planner"]["max_time_s"] = 120.0
    intr = parse(raw, "intruder.toml")
    assert len(intr.obstacles) == 4 and len(intr.spheres()) == 3
    plans = [plan_arm(intr, 0)]
    other = copy.deepcopy(raw)
    other["obstacles"][3]["motion"] = {"kind": "random-walk", "step": 0.05, "seed": 9}
    plans.append(plan_arm(parse(other, "intruder2.toml"), 0))
    for p in plans:
        assert len(p.spheres) == 3
        np.testing.assert_array_equal(p.path_q, base.path_q)
        np.testing.assert_array_equal(p.path_t, base.path_t)
        assert len(p.result.tree) == len(base.result.tree)


def test_intruder_swing_clears_start_goal_and_cuts_the_plan():
    """The scenario's stated facts: the swing is clear of the start's and the goal's links
    and of the static spheres, and crosses the planned path."""
    scn = load("baxter-7dof-intruder", NO_CLOCK)
    spheres, motions = scn.scene_spheres()
    c, r, mo = spheres[3].center, spheres[3].radius, motions[3]
    swing = [Sphere(c + mo.offset(t), r) for t in np.linspace(0.0, 10.0, 101)]
    kin = robot_kinematics(scn.robot)
    plan = plan_arm(scn, 0)
    assert capsule_clearances(kin, swing, plan.q_start).min() > 0.1
    assert capsule_clearances(kin, swing, plan.q_goal).min() > 0.1
    for s in scn.spheres():
        assert min(np.linalg.norm(w.center - s.center) - w.radius - s.radius
                   for w in swing) > 0
    assert min(capsule_clearances(kin, swing, q).min() for q in plan.path_q) < 0


def test_bad_moving_sphere_fields_are_one_line_errors():
    sph = {"center": [1.0, -0.35, 0.9], "radius": 0.07}
    cases = [
        ({**sph, "velocity": [0.1, 0.0]}, "velocity"),
        ({**sph, "motion": {"kind": "constant"}}, "known = false"),
        ({**sph, "known": False, "motion": {"kind": "sinusoid", "amplitude": [0, 0, 0.1]}},
         "needs frequency"),
        ({**sph, "known": False, "motion": {"kind": "sinusoid", "amplitude": [0, 0, 0.1],
                                            "frequency": 1.0, "step": 0.1}},
         "step is not a field"),
        ({**sph, "known": False, "velocity": [0.1, 0, 0],
          "motion": {"kind": "random-walk", "step": 0.01, "seed": 1}}, "takes no velocity"),
        ({**sph, "known": False, "motion": {"kind": "orbit"}}, "motion.kind"),
        ({**sph, "known": False, "motion": {"kind": "random-walk", "step": -1.0, "seed": 1}},
         "motion.step"),
        ({**sph, "known": "no"}, "known"),
    ]
    for obs, expect in cases:
        raw = _raw("baxter-7dof")
        raw["obstacles"].append(obs)
        with pytest.raises(InputError) as exc:
            parse(raw, "x.toml")
        msg = str(exc.value)
        assert "\n" not in msg and msg.startswith("x.toml: obstacles[3]") and expect in msg, msg

"""The arm's CBF closed loop (sim/arm/loop.py): a sphere the planner was not told about,
on the planned path, static or moving, is avoided without contact (MuJoCo's
mj_geomDistance and contact list) where the bare servos hit it, and a stalled arm is
planned again and reaches the goal; the filter sees the spheres only through MuJoCo
(radii from the geoms, velocities estimated from geom_xpos); same run bit for bit in
fresh processes with different PYTHONHASHSEED."""

from __future__ import annotations

import inspect
import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from cbfrrt.experiments import scenario
from cbfrrt.experiments.arm.plan import plan_arm
from cbfrrt.experiments.families import arm as fam
from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim.arm import loop as arm_loop
from cbfrrt.sim.arm.loop import CBFServo, PathReference, execute_arm_cbf
from cbfrrt.sim.arm.model import robot_model
from cbfrrt.sim.arm.scene import build_arm_scene, execute_arm

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def baxter():
    """The baxter-7dof plan (seed 0), its time-scaled reference and an unseen sphere on
    the hand's planned route (clear of the arm at the start)."""
    plan = plan_arm(scenario.load("baxter-7dof"), 0)
    arm = robot_model("baxter")
    t, q, _ = fam.reference_to_goal(plan)
    s = fam.time_scale(arm, t, q)
    kin = arm.kinematics()
    p0, p1 = kin.segments(plan.path_q[len(plan.path_q) // 2])
    unseen = Sphere(0.5 * (p0[-1] + p1[-1]), 0.06)  # the hand's middle, half-way along
    return plan, arm, PathReference(t[0] + s * (t - t[0]), q), unseen


def _run_cbf(plan, arm, ref, spheres, move=None):
    scene = build_arm_scene(arm, spheres)
    scn = plan.scenario
    return execute_arm_cbf(scene, ref, fam.cbf_filter(plan, arm, scene), plan.active_dofs,
                           scn.sim.physics_dt, scn.sim.control_dt, settle_s=1.0,
                           move_obstacles=move)


def test_unseen_sphere_on_the_path_is_avoided(baxter):
    plan, arm, ref, unseen = baxter
    spheres = plan.spheres + [unseen]
    bare = execute_arm(arm, spheres, ref.t, ref.q, 0.002, 0.02, settle_s=1.0)
    assert bare["contacts"].sum() > 0  # the servos alone go through it
    ex = _run_cbf(plan, arm, ref, spheres)
    assert ex["contacts"].sum() == 0
    assert ex["link_clearance"].min() > 0.0
    assert ex["filter"].active > 0
    # The unseen sphere's rows are in the filter (capsule-major: last of each capsule).
    S = len(spheres)
    assert ex["filter_h"].shape[1] == 3 * S + 14
    assert ex["filter_h"][:, S - 1 :: S][:, :3].min() >= -1e-3


def test_stalled_arm_is_replanned_and_reaches_the_goal(baxter):
    """Held behind the unseen sphere, the arm is planned again from where it stands among
    the spheres as MuJoCo has them (bounded waiting), and reaches the goal, no contact."""
    plan, arm, ref, unseen = baxter
    scene = build_arm_scene(arm, plan.spheres + [unseen])
    scn = plan.scenario
    ex = execute_arm_cbf(scene, ref, fam.cbf_filter(plan, arm, scene), plan.active_dofs,
                         scn.sim.physics_dt, scn.sim.control_dt, settle_s=1.0,
                         stall=fam.stall_watch(scn), replan=fam.replanner(plan, arm))
    assert [e["planned"] for e in ex["replans"]][:1] == [True]
    assert np.linalg.norm(ex["qpos"][-1] - plan.q_goal) <= scn.goal_radius
    assert ex["contacts"].sum() == 0 and ex["link_clearance"].min() > 0.0


def test_moving_unseen_sphere_is_avoided(baxter):
    """The unseen sphere bobbing up and down across the hand's route (0.3 m at 1 rad/s,
    up to 0.3 m/s), moved in MuJoCo only: no contact, the goal reached (with replans)."""
    plan, arm, ref, unseen = baxter
    scene = build_arm_scene(arm, plan.spheres + [unseen])
    scn = plan.scenario
    body = scene.mj_model.body("obstacle3").mocapid[0]

    def move(data, t):
        data.mocap_pos[body] = unseen.center + [0.0, 0.0, 0.3 * np.sin(t)]

    ex = execute_arm_cbf(scene, ref, fam.cbf_filter(plan, arm, scene), plan.active_dofs,
                         scn.sim.physics_dt, scn.sim.control_dt, settle_s=1.0,
                         move_obstacles=move, stall=fam.stall_watch(scn),
                         replan=fam.replanner(plan, arm))
    assert ex["contacts"].sum() == 0 and ex["link_clearance"].min() > 0.0
    assert np.linalg.norm(ex["qpos"][-1] - plan.q_goal) <= scn.goal_radius
    assert ex["filter"].active > 100


def test_sphere_faster_than_the_arm_is_answered_by_least_violation(baxter):
    """A sphere flying at the forearm at 1 m/s (faster than the acceleration bound lets
    the arm get away): the steps without an admissible command are counted and answered
    by the least-violating command; still no contact."""
    plan, arm, ref, _ = baxter
    p0, p1 = arm.kinematics().segments(plan.path_q[0])
    start = 0.5 * (p0[1] + p1[1]) + [0.0, -1.0, 0.0]
    scene = build_arm_scene(arm, plan.spheres + [Sphere(start, 0.06)])
    body = scene.mj_model.body("obstacle3").mocapid[0]
    scn = plan.scenario

    def move(data, t):
        data.mocap_pos[body] = start + [0.0, min(t, 2.0), 0.0]

    ex = execute_arm_cbf(scene, ref, fam.cbf_filter(plan, arm, scene), plan.active_dofs,
                         scn.sim.physics_dt, scn.sim.control_dt, settle_s=1.0,
                         move_obstacles=move, stall=fam.stall_watch(scn),
                         replan=fam.replanner(plan, arm))
    st = ex["filter"]
    assert st.infeasible > 0 and st.recovered == st.infeasible
    assert int((ex["filter_status"] == 2).sum()) == st.infeasible
    assert ex["contacts"].sum() == 0 and ex["link_clearance"].min() > 0.0


def test_filter_is_given_mujoco_geometry_only(baxter):
    """The loop builds the filter from the obstacle geoms' radii and hands it positions
    only: a sphere moved by ``move_obstacles`` (a file could give it any velocity) is
    seen through ``geom_xpos``, its velocity the backward difference of those."""
    plan, arm, ref, unseen = baxter
    params = set(inspect.signature(execute_arm_cbf).parameters)
    assert not params & {"spheres", "obstacles", "velocities"}
    scene = build_arm_scene(arm, plan.spheres + [unseen])
    m = scene.mj_model
    m.opt.timestep = 0.002
    d = mujoco.MjData(m)
    got = {}

    def make(radii):
        got["radii"] = radii
        return fam.cbf_filter(plan, arm, scene)(radii)

    body = m.body("obstacle3").mocapid[0]
    c0 = d.mocap_pos[body].copy()

    def move(data, t):
        data.mocap_pos[body] = c0 + [0.0, 0.0, 0.3 * np.sin(3.0 * t)]

    ctl = CBFServo(scene, d, make, ref, plan.active_dofs, 0.002, 0.02, 0.0, move)
    obs = [m.geom(g).id for g in scene.obstacle_geoms]
    np.testing.assert_array_equal(got["radii"], m.geom_size[obs, 0])
    prev, fastest = None, 0.0
    for k in range(1, 30):
        pos = d.geom_xpos[obs].copy()
        ctl.command(k)
        if prev is not None:
            np.testing.assert_allclose(ctl.filter.velocities, (pos - prev) / 0.02, atol=1e-9)
        assert ctl.filter.velocities[:3].tolist() == [[0.0] * 3] * 3  # the static ones
        prev = pos
        fastest = max(fastest, abs(ctl.filter.velocities[3, 2]))
        assert ctl.advance() is None
    assert fastest > 0.8  # the sphere's speed peaks at 0.9 m/s


SCRIPT = r"""
import hashlib
import numpy as np
from cbfrrt.experiments import scenario
from cbfrrt.experiments.arm.plan import plan_arm
from cbfrrt.experiments.families import arm as fam
from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim.arm.loop import PathReference, execute_arm_cbf
from cbfrrt.sim.arm.model import robot_model
from cbfrrt.sim.arm.scene import build_arm_scene

plan = plan_arm(scenario.load("baxter-7dof"), 0)
arm = robot_model("baxter")
t, q, _ = fam.reference_to_goal(plan)
s = fam.time_scale(arm, t, q)
p0, p1 = arm.kinematics().segments(plan.path_q[len(plan.path_q) // 2])
mid = 0.5 * (p0[-1] + p1[-1])
scene = build_arm_scene(arm, plan.spheres + [Sphere(mid, 0.06)])
body = scene.mj_model.body("obstacle3").mocapid[0]

def move(data, t):
    data.mocap_pos[body] = mid + [0.0, 0.0, 0.4 * np.sin(1.5 * t)]

ex = execute_arm_cbf(scene, PathReference(t[0] + s * (t - t[0]), q),
                     fam.cbf_filter(plan, arm, scene), plan.active_dofs, 0.002, 0.02,
                     move_obstacles=move, stall=fam.stall_watch(plan.scenario),
                     replan=fam.replanner(plan, arm))
h = hashlib.sha256()
for k in sorted(ex):
    if isinstance(ex[k], np.ndarray):
        h.update(k.encode())
        h.update(np.ascontiguousarray(ex[k]).tobytes())
h.update(repr(ex["replans"]).encode())
print(len(ex["replans"]), ex["filter"].solver_calls, h.hexdigest())
"""


def test_cbf_run_is_bit_identical_across_hash_seeds():
    """The loop among a moving unseen sphere, with its solver steps and replans, in two
    fresh processes with different PYTHONHASHSEED: the same arrays, bit for bit."""
    out = []
    for seed in ("0", "777"):
        env = {**os.environ, "PYTHONHASHSEED": seed, "MUJOCO_GL": "egl"}
        r = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        out.append(r.stdout.split())
    assert out[0] == out[1]
    replans, solver_calls, _ = out[0]
    assert int(replans) > 0 and int(solver_calls) > 0  # the paths it is to cover


def test_path_reference_interpolates_and_holds():
    ref = PathReference([0.0, 1.0, 3.0], [[0.0, 0.0], [1.0, 2.0], [1.0, 0.0]])
    q, v = ref.at(0.5)
    np.testing.assert_allclose(q, [0.5, 1.0])
    np.testing.assert_allclose(v, [1.0, 2.0])
    q, v = ref.at(2.0)
    np.testing.assert_allclose(q, [1.0, 1.0])
    np.testing.assert_allclose(v, [0.0, -1.0])
    for t in (-1.0, 3.0, 9.0):
        assert not ref.at(t)[1].any()
    times = np.concatenate([[-1.0, 0.0, 1.0, 3.0, 9.0], np.random.default_rng(0).uniform(-1, 4, 50)])
    Q, V = ref.sample(times)
    for t, q, v in zip(times, Q, V, strict=True):  # bit for bit what at() gives
        assert np.array_equal(q, ref.at(t)[0]) and np.array_equal(v, ref.at(t)[1])
    assert arm_loop.servo_constants  # public: the lag constants the loop leads by

"""Four robots: prioritised planning, plain and CBF-MPC tracking in MuJoCo, plan failures."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from cbfrrt.experiments import scenario  # noqa: E402
from cbfrrt.experiments.errors import EXIT_FAILED  # noqa: E402
from cbfrrt.experiments.families.base import RunOptions  # noqa: E402
from cbfrrt.experiments.mobile.execute import execute_mobile  # noqa: E402
from cbfrrt.experiments.mobile.plan import plan_all, priority_order  # noqa: E402
from cbfrrt.experiments.outputs import OutputDir  # noqa: E402
from cbfrrt.experiments.run import run  # noqa: E402
from tests.helpers import ring_scenario  # noqa: E402

QUIET = RunOptions(video=False, recording=False, quiet=True)


def _execute(name, seed, tmp_path, **overrides):
    scn = scenario.load(name, overrides)
    plans = plan_all(scn, seed, priority_order(scn, seed))
    assert all(p.result.success for p in plans), f"{name} seed {seed}: no plan"
    out = tmp_path / f"{name}-{seed}"
    out.mkdir()
    return scn, plans, execute_mobile(scn, plans, OutputDir(out), QUIET, lambda *a: None)


@pytest.mark.parametrize("order_spec", ["file", "random", [2, 0, 3, 1]])
def test_priority_plans_keep_clearance_to_earlier_robots(order_spec):
    """Robot order[i]'s plan keeps |p_i(t) - p_j(t)| >= r_i + r_j (+ margin) against every
    robot planned before it, at equal times (its own barrier, h >= 0, on its sub-nodes)."""
    scn = scenario.load("four-robots", {"planner.priority_order": order_spec})
    seed = 1
    order = priority_order(scn, seed)
    assert sorted(order) == [0, 1, 2, 3]
    if isinstance(order_spec, list):
        assert order == order_spec
    assert priority_order(scn, seed) == order  # the seed fixes a random order
    plans = plan_all(scn, seed, order)
    assert all(p.result.success for p in plans)
    for rank, i in enumerate(order):
        p = plans[i]
        assert p.priority == rank
        h = p.barrier.values_batch(p.result.path_x, p.result.path_t)
        assert h.min() >= -1e-9
        for j in order[:rank]:
            q = plans[j].result
            # The earlier robot's planned position at robot i's sub-node times (it waits at
            # its start before and parks at its goal end after, as the planner assumed).
            qx = np.column_stack([np.interp(p.result.path_t, q.path_t, q.path_x[:, d])
                                  for d in (0, 1)])
            d = np.linalg.norm(p.result.path_x[:, :2] - qx, axis=1)
            need = p.spec.radius + plans[j].spec.radius + scn.planner.margin
            assert d.min() >= need - 1e-6, (i, j, d.min(), need)


def test_plain_tracking_reports_smallest_robot_clearance(tmp_path):
    scn, plans, res = _execute("four-robots", 0, tmp_path)
    s = res["summary"]
    assert s["tracker"] == "plain"
    assert "mpc" not in s
    clr = res["trajectory"]["clearance_robots"]
    assert np.isfinite(s["min_robot_clearance_m"])
    assert s["min_robot_clearance_m"] == pytest.approx(float(clr.min()))
    per = [r["min_robot_clearance_m"] for r in s["robots_exec"]]
    assert min(per) == pytest.approx(s["min_robot_clearance_m"])
    assert "robot_collisions" in s and "robot_collision_steps" in s["robots_exec"][0]


def test_mpc_keeps_apart_the_robots_that_plain_tracking_lets_touch(tmp_path):
    """Why the MPC layer is needed (paper Figs. 4-9): on seed 4 the same prioritised plans,
    tracked without robot-robot barriers, bring two robots into contact; CBF-MPC with
    robot-robot barriers keeps every pair apart (clearances from mj_geomDistance)."""
    _, plans_plain, plain = _execute("four-robots", 4, tmp_path)
    _, plans_mpc, mpc = _execute("four-robots-mpc", 4, tmp_path)
    for a, b in zip(plans_plain, plans_mpc, strict=True):  # the same plans
        np.testing.assert_array_equal(a.result.path_x, b.result.path_x)
    assert plain["summary"]["min_robot_clearance_m"] <= 0.0
    assert plain["summary"]["robot_collisions"] > 0
    assert mpc["summary"]["min_robot_clearance_m"] > 0.05
    assert mpc["summary"]["robot_collisions"] == 0 and mpc["summary"]["collisions"] == 0


@pytest.mark.parametrize(("name", "seed"), [("four-robots-mpc", 0), ("four-robots-mpc", 3),
                                            ("four-robots-moving", 0), ("four-robots-moving", 2)])
def test_mpc_tracking_is_collision_free(name, seed, tmp_path):
    scn, plans, res = _execute(name, seed, tmp_path)
    s = res["summary"]
    assert s["tracker"] == "mpc"
    assert s["collisions"] == 0 and s["robot_collisions"] == 0
    assert s["min_clearance_m"] > 0 and s["min_robot_clearance_m"] > 0
    for r in s["robots_exec"]:
        assert r["collision_steps"] == 0 and r["robot_collision_steps"] == 0
        m = r["mpc"]
        assert m["solve_time_ms"]["n"] > 0
        st = m["solve_time_ms"]
        assert st["median"] <= st["p99"] <= st["max"]
        assert m["fallback_safety_filter"] + m["fallback_brake"] == m["stats"][
            "fallback_safety_filter"] + m["stats"]["fallback_brake"]
    assert s["mpc"]["horizon"] == 3
    H = res["trajectory"]["mpc_horizon"]
    assert H.shape[1:] == (4, 4, 2)
    assert np.isfinite(H[0]).all()


def test_failed_plan_is_reported_and_the_others_run(tmp_path):
    """Robot 2 gets a one-iteration budget: it has no plan, stays at its start, is reported,
    and the other three are executed (and see it as a disc)."""
    scn = scenario.load("four-robots-mpc", {"robots": [
        *[r.model_dump() for r in scenario.load("four-robots-mpc").robots[:2]],
        scenario.load("four-robots-mpc").robots[2].model_dump() | {"max_iterations": 1},
        scenario.load("four-robots-mpc").robots[3].model_dump(),
    ]})
    out = tmp_path / "run"
    code = run(scn, RunOptions(seed=0, out=out, video=False, recording=False,
                               quiet=True))
    assert code == EXIT_FAILED
    s = json.loads((out / "summary.json").read_text())
    assert s["robots_without_plan"] == ["robot2"]
    assert s["executed"] and not s["success"] and not s["reached_goal"]
    rob = {r["name"]: r for r in s["robots"]}
    assert not rob["robot2"]["plan_success"] and not rob["robot2"]["reached_goal"]
    for name in ("robot0", "robot1", "robot3"):
        assert rob[name]["plan_success"] and rob[name]["reached_goal"]
    assert s["collisions"] == 0 and s["robot_collisions"] == 0
    traj = np.load(out / "trajectory.npz")
    np.testing.assert_allclose(traj["robot_xy"][-1, 2], scn.robots[2].start, atol=0.02)
    paths = np.load(out / "path.npz")
    assert [k for k in ("robot0", "robot1", "robot2", "robot3") if k in paths.files] == [
        "robot0", "robot1", "robot2", "robot3"]
    assert len(paths["robot2"]) == 0


def _batched_and_per_robot(scn, plans, tmp_path):
    """``plans`` executed twice: with the batched CBF-MPC step, then robot by robot."""
    runs = []
    for batched in (True, False):
        out = tmp_path / f"{batched}"
        out.mkdir()
        runs.append(execute_mobile(scn, plans, OutputDir(out), QUIET, lambda *a: None,
                                   batched=batched))
    return runs


@pytest.mark.parametrize(("name", "seed", "overrides"), [
    ("four-robots-moving", 1, {"sim.mpc.backend": "daqp"}),
    ("four-robots-mpc", 4, {"sim.mpc.backend": "daqp", "sim.mpc.reference_time": "governed"}),
    ("four-robots-moving", 1, {"sim.mpc.backend": "daqp", "sim.filter_point": "chassis"}),
    ("four-robots-moving", 1, {"sim.mpc.backend": "compiled"}),
])
def test_batched_mpc_step_equals_one_tracker_call_per_robot(name, seed, overrides, tmp_path):
    """BatchedMPCStep (two compiled calls per step for all robots) gives the per-robot path's
    run bit for bit: trajectory, commands, MPC predictions, statistics.  DAQP throughout:
    ProxSuite's last bits vary with heap alignment (docs/design.md, "Reproducibility")."""
    scn = scenario.load(name, overrides)
    plans = plan_all(scn, seed, priority_order(scn, seed))
    a, b = _batched_and_per_robot(scn, plans, tmp_path)
    for key in ("robot_xy", "robot_yaw", "command", "mpc_horizon", "clearance_robots"):
        np.testing.assert_array_equal(a["trajectory"][key], b["trajectory"][key], err_msg=key)
    for ra, rb in zip(a["summary"]["robots_exec"], b["summary"]["robots_exec"], strict=True):
        assert ra["mpc"]["stats"] == rb["mpc"]["stats"]
        for k in ("filter_active_steps", "filter_infeasible_steps", "filter_recovered_steps",
                  "reached_goal"):
            assert ra[k] == rb[k]
    assert a["summary"]["mpc"]["fallbacks"] == b["summary"]["mpc"]["fallbacks"]


def test_neighbour_culled_batched_step_equals_all_pairs_on_a_ring(tmp_path):
    """Six robots swapping across a ring (the batched step sees only the neighbours that
    can matter, the per-robot path every pair): the same run bit for bit."""
    scn = scenario.load(str(ring_scenario(tmp_path, 6, radius=3.0)), {"sim.mpc.backend": "daqp"})
    plans = plan_all(scn, 0, priority_order(scn, 0))
    a, b = _batched_and_per_robot(scn, plans, tmp_path)
    for key in ("robot_xy", "command", "mpc_horizon", "clearance_robots"):
        np.testing.assert_array_equal(a["trajectory"][key], b["trajectory"][key], err_msg=key)
    for ra, rb in zip(a["summary"]["robots_exec"], b["summary"]["robots_exec"], strict=True):
        assert ra["mpc"]["stats"] == rb["mpc"]["stats"]
        assert ra["filter_active_steps"] == rb["filter_active_steps"]


def test_horizon_prediction_runs_the_per_robot_path_collision_free(tmp_path):
    """``robot_prediction = "horizon"``: robots decide in priority order on the others' MPC
    predictions (the per-robot path, not the batched one)."""
    scn, plans, res = _execute("four-robots-mpc", 0, tmp_path,
                               **{"sim.mpc.robot_prediction": "horizon"})
    s = res["summary"]
    assert s["mpc"]["robot_prediction"] == "horizon"
    assert s["reached_goal"] and s["collisions"] == 0 and s["robot_collisions"] == 0
    assert s["min_robot_clearance_m"] > 0

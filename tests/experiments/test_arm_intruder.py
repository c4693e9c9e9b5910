"""``cbfrrt run baxter-7dof-intruder``: a sphere the planner is not told about, in MuJoCo only.

Properties checked (experiments/families/arm.py):
- the run (the CBF loop, as the file says) reaches the goal with no arm-obstacle contact;
- the planner never saw the intruder (path.npz has the three known spheres), MuJoCo had it
  (trajectory.npz: four spheres, ``obstacle_known``), it moved by its sinusoid on the
  simulation clock (``obstacle_track``), it came near the arm (its own clearance, from
  the logged capsule axes, is small and is the run's smallest) and the filter acted;
- the recording with the moving spheres passes ``rerun rrd verify``;
- a start that an unknown sphere overlaps at t = 0 is a one-line input error (exit 2).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from cbfrrt.experiments.cli import main  # noqa: E402
from cbfrrt.experiments.scenario import resolve  # noqa: E402
from cbfrrt.sim.arm.model import robot_model  # noqa: E402

NAME = "baxter-7dof-intruder"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("intruder") / "run"
    assert main(["run", NAME, "--no-video", "-q", "--out", str(out)]) == 0
    return out


def _capsule_sphere_clearance(segments, radii, centers, r):
    """Surface distance of every capsule to one sphere per time: ``(T, L)`` [m]."""
    a, b = segments[:, :, 0], segments[:, :, 1]
    ab = b - a
    s = np.einsum("tla,tla->tl", centers[:, None] - a, ab) / np.maximum(
        np.einsum("tla,tla->tl", ab, ab), 1e-12)
    p = a + np.clip(s, 0.0, 1.0)[..., None] * ab
    return np.linalg.norm(p - centers[:, None], axis=-1) - radii - r


def test_reaches_the_goal_without_contact(run):
    s = json.loads((run / "summary.json").read_text())
    assert s["success"] and s["reached_goal"] and s["collisions"] == 0
    assert s["controller"] == "cbf" and s["filter_active_steps"] > 0
    assert s["min_clearance_m"] > 0


def test_the_unknown_sphere_is_in_mujoco_only_and_came_near_the_arm(run):
    s = json.loads((run / "summary.json").read_text())
    with np.load(run / "path.npz") as p:
        assert p["obstacle_xyz"].shape == (3, 3)  # the planner's spheres: the known ones
    with np.load(run / "trajectory.npz") as z:
        assert z["obstacle_known"].tolist() == [True, True, True, False]
        track, t = z["obstacle_track"], z["t"]
        assert track.shape == (len(t), 4, 3)
        np.testing.assert_allclose(track[:, :3], np.broadcast_to(z["obstacle_xyz"][:3],
                                                                 (len(t), 3, 3)))
        np.testing.assert_allclose(track[:, 3, 2], 0.9 + 0.3 * np.sin(2 * np.pi * 0.1 * t),
                                   atol=1e-12)
        assert "hand_collision|sphere3" in list(z["filter_labels"])
        radii = np.array([c.radius for c in robot_model("baxter").capsules])
        g = _capsule_sphere_clearance(z["link_segments"], radii, track[:, 3],
                                      float(z["obstacle_radius"][3]))
    # the intruder came within 3 cm of the arm, never touched it, and MuJoCo's smallest
    # clearance of the run is the intruder's
    assert 0.0 < g.min() < 0.03
    assert g.min() == pytest.approx(s["min_clearance_m"], abs=1e-6)


def test_recording_with_moving_spheres_passes_rerun_verify(run):
    cand = Path(sys.executable).with_name("rerun")
    exe = str(cand) if cand.exists() else shutil.which("rerun")
    if exe is None:
        pytest.skip("rerun CLI not installed")
    res = subprocess.run([exe, "rrd", "verify", str(run / "recording.rrd")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


def test_unknown_sphere_on_the_start_is_exit_2(tmp_path, capsys):
    kin = robot_model("baxter").kinematics()
    text = resolve(NAME).read_text()
    start = [0.8, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0]
    hand = [float(x) for x in kin.ee_position(np.array(start))]
    text = text.replace("center = [1.0, -0.35, 0.9]", f"center = {hand}")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["run", str(path), "--plan-only", "-q", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "obstacles[3] (known = false)" in err and "t = 0" in err
    assert not (tmp_path / "x").exists()


def test_replan_keeps_known_velocities_and_never_reads_an_unknown_one():
    """A replan (bounded waiting) rebuilds the scenario from the measured spheres: a known
    sphere keeps its file velocity (world frame), an unknown one is static even when the
    file gives it a velocity; the rebuilt scenario validates and plans from ``q``."""
    from cbfrrt.experiments.arm.plan import plan_arm
    from cbfrrt.experiments.families.arm import known_velocities, replanner
    from cbfrrt.experiments.scenario import load

    moving = load("baxter-7dof-moving")
    assert known_velocities(moving)[3] == [0.1, 0.0, 0.0]
    scn = load(NAME)
    obs = list(scn.obstacles)
    obs[3] = obs[3].model_copy(update={"velocity": [0.0, 0.5, 0.0], "motion": None})
    fast = scn.model_copy(update={"obstacles": obs})
    assert known_velocities(fast) == [[0.0, 0.0, 0.0]] * 4
    plan = plan_arm(fast, 0)
    spheres, _ = fast.scene_spheres()
    got = replanner(plan, robot_model("baxter"))(
        plan.q_start, [s.center for s in spheres], [s.radius for s in spheres], 0)
    assert got is not None
    t, q = got
    np.testing.assert_allclose(q[0], plan.q_start)
    assert np.linalg.norm(q[-1] - plan.q_goal) < scn.goal_radius


def test_sweep_counts_an_arm_run_that_replanned(tmp_path):
    """Seed 1 replans once (bounded waiting behind the intruder); the sweep's job record
    counts it (the arm summary's ``replans`` is a count) instead of crashing the job."""
    out = tmp_path / "sweep"
    assert main(["sweep", NAME, "--first-seed", "1", "--seeds", "1", "--execute", "-q",
                 "--out", str(out)]) == 0
    point = json.loads((out / "results.json").read_text())["points"][0]
    assert point["summary"]["errors"] == 0 and point["summary"]["runs_with_replans"] == 1

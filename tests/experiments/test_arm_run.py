"""``cbfrrt run <arm scenario>`` end to end (experiments/families/arm.py).

Checked through ``cbfrrt.experiments.cli.main`` into temporary folders:
- two-link-arm and baxter-4dof run, execute and write every file (exit 0), with the
  documented summary keys and npz layouts;
- the executed motion has no arm-obstacle contact, a non-negative MuJoCo clearance,
  ends in the goal ball; its tracking error is reported;
- ``rerun rrd verify`` accepts the recordings; the video decodes with one frame per
  1/30 s of plan-clock time (the playback is sped up by ``time_scale``);
- ``--plan-only`` writes no trajectory or video; baxter-7dof plan-only reports the IK;
- no path within the budget: exit 1 with the files written; an unreachable ee_goal:
  exit 2, nothing written; no OpenGL backend for the video: exit 3, nothing written.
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

SUMMARY_KEYS = {"scenario", "seed", "success", "plan_success", "plan_time_s", "tree_nodes",
                "qp_solves", "qp_infeasible", "path_length", "min_barrier",
                "min_capsule_clearance_m", "executed", "versions", "artifacts"}
EXEC_KEYS = {"reached_goal", "min_clearance_m", "collisions", "tracking_error_rad",
             "sim_time_s", "wall_time_s", "realtime_factor", "time_scale"}


def _rerun() -> str | None:
    cand = Path(sys.executable).with_name("rerun")
    return str(cand) if cand.exists() else shutil.which("rerun")


def _run(tmp_path_factory, name, *flags):
    out = tmp_path_factory.mktemp(name) / "out"
    rc = main(["run", name, "-q", "--out", str(out), *flags])
    summary = json.loads((out / "summary.json").read_text()) if out.exists() else None
    return rc, out, summary


@pytest.fixture(scope="module")
def two_link(tmp_path_factory):
    return _run(tmp_path_factory, "two-link-arm")


@pytest.fixture(scope="module")
def baxter4(tmp_path_factory):
    return _run(tmp_path_factory, "baxter-4dof")


@pytest.fixture(params=["two_link", "baxter4"])
def executed(request):
    return request.getfixturevalue(request.param)


def test_executed_run_writes_every_file_with_the_schema(executed):
    rc, out, s = executed
    assert rc == 0
    files = {"summary.json", "path.npz", "tree.npz", "trajectory.npz", "plot.png",
             "video.mp4", "recording.rrd"}
    assert files <= {p.name for p in out.iterdir()}
    assert set(s["artifacts"].values()) == files
    assert SUMMARY_KEYS | EXEC_KEYS <= set(s)
    assert s["success"] and s["plan_success"] and s["executed"]
    assert "ik" not in s  # joint-space goal
    assert s["min_barrier"] > 0 and s["min_capsule_clearance_m"] > 0
    dof = len(s["joint_names"])
    with np.load(out / "path.npz") as z:
        K = len(z["robot0"])
        assert z["robot0"].shape == (K, 1 + dof) and K == s["path_nodes"]
        M = len(z["obstacle_radius"])
        assert z["obstacle_xyz"].shape == (M, 3) and M > 0
        assert list(z["joint_names"]) == s["joint_names"]
        assert np.all(np.diff(z["robot0"][:, 0]) > 0)
    with np.load(out / "tree.npz") as z:
        assert len(z["robot0_vertex_states"]) == s["tree_nodes"]
        assert z["robot0_vertex_states"].shape[1] == len(s["active_joints"])
        assert z["robot0_edge_offsets"][-1] == len(z["robot0_edge_states"])
    with np.load(out / "trajectory.npz") as z:
        T = len(z["t"])
        assert z["qpos"].shape == (T, dof)
        assert z["obstacle_xyz"].shape == (M, 3) and z["obstacle_radius"].shape == (M,)
        L = len(z["link_names"])
        assert z["link_clearance"].shape == (T, L) and L >= 2
        assert z["link_clearance"].min() == pytest.approx(s["min_clearance_m"])
    assert (out / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_executed_run_is_collision_free_and_reaches_the_goal(executed):
    _, _, s = executed
    assert s["collisions"] == 0 and s["contacts_total"] == 0
    assert s["min_clearance_m"] >= 0
    assert s["reached_goal"] and s["final_joint_error_rad"] <= s["goal_radius"]
    # Time-scaled reference: the servos stay close to it (reported, bounded loosely).
    assert s["time_scale"] >= 1.0
    assert 0 < s["tracking_error_rad"]["max"] < 0.15
    assert s["path_deviation_rad"]["max"] < 0.05
    assert s["realtime_factor"] > 1.0


def test_two_link_time_scale_keeps_the_servo_lag_small(two_link):
    _, _, s = two_link
    # 4 rad/s planned; (kv + damping) / kp = 0.25 s for the shoulder: 20x slower.
    assert s["time_scale"] == pytest.approx(20.0, rel=0.01)


@pytest.mark.skipif(_rerun() is None, reason="rerun binary not installed")
def test_recordings_pass_rerun_verify(two_link, baxter4):
    for _, out, _ in (two_link, baxter4):
        proc = subprocess.run([_rerun(), "rrd", "verify", str(out / "recording.rrd")],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr


def test_video_decodes_with_the_expected_frame_count(baxter4):
    import imageio

    _, out, s = baxter4
    reader = imageio.get_reader(out / "video.mp4", format="FFMPEG")
    frames = np.stack([f for f in reader])  # list(reader) trips on len() = inf
    reader.close()
    with np.load(out / "trajectory.npz") as z:
        t_end = float(z["t"][-1])
    expected = int(np.floor(t_end / s["time_scale"] * 30 + 1e-6)) + 1
    assert s["video"]["frames"] == expected
    assert abs(len(frames) - expected) <= 1
    assert frames.shape[1:] == (360, 480, 3)
    assert frames[len(frames) // 2].std() > 5.0
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5  # arm moved


def test_plan_only(tmp_path_factory):
    rc, out, s = _run(tmp_path_factory, "two-link-arm", "--plan-only", "--no-video", "--seed",
                      "1")
    assert rc == 0 and s["seed"] == 1 and s["plan_success"] and not s["executed"]
    names = {p.name for p in out.iterdir()}
    assert {"summary.json", "path.npz", "tree.npz", "plot.png", "recording.rrd"} <= names
    assert not {"trajectory.npz", "video.mp4"} & names
    assert "reached_goal" not in s


def test_baxter_7dof_plan_only_reports_the_ik(tmp_path_factory):
    rc, out, s = _run(tmp_path_factory, "baxter-7dof", "--plan-only", "--no-recording")
    assert rc == 0 and s["plan_success"]
    ik = s["ik"]
    assert ik["converged"] and ik["position_error"] <= 1e-3
    assert s["min_capsule_clearance_m"] > 0 and s["min_barrier"] > 0
    with np.load(out / "path.npz") as z:
        assert z["robot0"].shape[1] == 1 + 7
        np.testing.assert_allclose(z["q_goal"], s["q_goal"])


def test_no_path_within_budget_exits_1_with_files(tmp_path_factory):
    rc, out, s = _run(tmp_path_factory, "two-link-arm", "--set", "planner.max_iterations=1",
                      "--no-video", "--no-recording")
    assert rc == 1
    assert not s["success"] and not s["plan_success"] and not s["executed"]
    with np.load(out / "path.npz") as z:
        assert z["robot0"].shape == (0, 3)


def test_unreachable_ee_goal_exits_2_and_writes_nothing(tmp_path_factory, capsys):
    rc, out, s = _run(tmp_path_factory, "baxter-7dof", "--set", "ee_goal=[3.0, 3.0, 3.0]",
                      "--plan-only")
    assert rc == 2 and s is None and not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ee_goal" in err[0]


def test_no_renderer_exits_3_and_writes_nothing(tmp_path_factory, monkeypatch, capsys):
    from cbfrrt.sim import video

    def broken():
        raise video.RenderingUnavailable("no GL here (test)")

    monkeypatch.setattr(video, "ensure_gl", broken)
    rc, out, s = _run(tmp_path_factory, "baxter-4dof", "--no-recording")
    assert rc == 3 and s is None and not out.exists()
    assert "--no-video" in capsys.readouterr().err

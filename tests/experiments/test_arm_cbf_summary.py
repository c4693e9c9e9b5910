"""``cbfrrt run <arm> --set sim.controller=cbf``: the filter's figures in summary.json
(active, infeasible, recovered steps, solve time), its record in trajectory.npz, and a
bad controller name refused (exit 2)."""

from __future__ import annotations

import json

import numpy as np

from cbfrrt.experiments.cli import main

FILTER_KEYS = {"controller", "filter_steps", "filter_active_steps", "filter_infeasible_steps",
               "filter_recovered_steps", "filter_solver_calls", "filter_solve_time_s",
               "filter_step_time_us", "servo_error_rad", "replans", "replan_events", "cbf"}


def test_cbf_run_reports_the_filter(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "baxter-7dof", "--set", "sim.controller=cbf", "--no-video",
                 "--no-recording", "-q", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert FILTER_KEYS <= set(s)
    assert s["success"] and s["collisions"] == 0 and s["controller"] == "cbf"
    assert 0 < s["filter_active_steps"] <= s["filter_steps"]
    assert s["filter_recovered_steps"] <= s["filter_infeasible_steps"]
    assert s["filter_solve_time_s"] > 0 and s["replans"] == 0
    with np.load(out / "trajectory.npz") as z:
        n = s["filter_steps"]
        labels = list(z["filter_labels"])
        assert len(labels) == 3 * 3 + 14 and labels[0] == "upper_arm_collision|sphere0"
        assert z["filter_h"].shape == (n, len(labels)) and z["filter_t"].shape == (n,)
        assert z["filter_u"].shape == z["filter_u_ref"].shape == (n, 7)
        status = z["filter_status"]
        assert int((status > 0).sum()) == s["filter_active_steps"]
        assert int((status == 2).sum()) == s["filter_infeasible_steps"]
        assert z["filter_h"][:, :9].min() >= 0.0  # every capsule-sphere barrier held


def test_servo_run_has_no_filter_record(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "two-link-arm", "--no-video", "--no-recording", "-q", "--out",
                 str(out)]) == 0
    assert "filter_steps" not in json.loads((out / "summary.json").read_text())
    with np.load(out / "trajectory.npz") as z:
        assert not [k for k in z.files if k.startswith("filter")]


def test_unknown_controller_is_exit_2(tmp_path, capsys):
    assert main(["run", "two-link-arm", "--set", "sim.controller=pid", "--plan-only", "-q",
                 "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert "controller" in err and "\n" not in err

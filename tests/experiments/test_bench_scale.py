"""``cbfrrt bench scale``: a tiny formation at two robot counts writes its table, JSON and
figure; the fitted exponent is the slope in log-log; bad counts and a scenario without a
formation are one-line errors with exit 2, before any work."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cbfrrt.experiments.bench.scale import deadlocks, exponents
from cbfrrt.experiments.cli import main

TINY = """name = "tiny"
bounds = [-1.5, 1.5, -1.5, 1.5]
[[robot_groups]]
pattern = "antipodal-ring"
count = 2
center = [0.0, 0.0]
ring_radius = 0.5
[sim]
tracker = "mpc"
extra_time_s = 0.5
"""


def test_tiny_formation_writes_table_json_and_figure(tmp_path, capsys):
    scn = tmp_path / "tiny.toml"
    scn.write_text(TINY, encoding="utf-8")
    out, report = tmp_path / "out", tmp_path / "perf.md"
    rc = main(["bench", "scale", str(scn), "--n", "2,3", "--out", str(out), "--report", str(report)])
    printed = capsys.readouterr().out
    assert rc == 0
    assert {p.name for p in out.iterdir()} >= {"results.json", "results.md", "scale.png"}
    res = json.loads((out / "results.json").read_text(encoding="utf-8"))
    rows = res["per_n"]
    assert [r["n"] for r in rows] == [2, 3]
    for r in rows:
        assert r["reached"] == r["n"] and r["contacts"] == 0 and r["deadlocks"] == 0
        assert r["loop_rtf"] > 0 and r["physics_rtf"] > 0 and r["plan_s"] > 0
        assert r["control_us_per_robot_step"] >= 0 and r["min_robot_clearance_m"] > 0
    assert set(res["exponents"]) >= {"plan_s", "loop_wall_per_sim_s"}
    assert "| N " in printed and "exponents" in printed
    assert "cbfrrt bench scale" in report.read_text(encoding="utf-8")


def test_exponent_is_the_log_log_slope():
    table = [{"n": n, "plan_s": 0.01 * n ** 1.5, "loop_wall_per_sim_s": 2.0 * n,
              "physics_wall_per_sim_s": None, "control_us_per_robot_step": 0.0} for n in (4, 8, 16)]
    e = exponents(table)
    assert e["plan_s"] == pytest.approx(1.5) and e["loop_wall_per_sim_s"] == pytest.approx(1.0)
    assert "physics_wall_per_sim_s" not in e and "control_us_per_robot_step" not in e


def test_deadlock_is_a_robot_held_short_of_its_goal():
    class Sim:
        replan_after_s, stall_distance = 2.0, 0.1

    class Scn:
        sim = Sim()

    t = np.linspace(0, 10, 101)
    xy = np.zeros((101, 3, 2))
    xy[:, 1, 0] = t  # robot 1 keeps moving
    assert deadlocks(Scn(), {"t": t, "robot_xy": xy}, [True, False, False]) == 1


@pytest.mark.parametrize("argv, words", [
    (["--n", "4,2"], "--n '4,2'"),
    (["--n", "0"], "--n '0'"),
    (["--n", "a"], "--n 'a'"),
    (["single-robot"], "needs a mobile scenario with [[robot_groups]]"),
])
def test_bad_input_is_one_line_exit_2(argv, words, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["bench", "scale", *argv, "--out", str(out)])
    err = capsys.readouterr().err.strip().split("\n")
    assert rc == 2 and len(err) == 1 and words in err[0], err
    assert not out.exists()

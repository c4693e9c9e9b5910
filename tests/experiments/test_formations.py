"""Formations (``[[robot_groups]]``): every generated robot is a valid robot (inside the
bounds, start and goal clear of the obstacles and of the other robots), the swarm
scenarios load, and a bad count or an overlapping layout is one line with exit 2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbfrrt.experiments import scenario
from cbfrrt.experiments.cli import main
from cbfrrt.experiments.errors import InputError

BASE = """name = "g"
bounds = [-2.0, 8.0, -2.0, 8.0]
[[obstacles]]
center = [3.0, 3.0]
radius = 0.5
"""

GROUPS = {
    "antipodal-ring": 'pattern = "antipodal-ring"\ncenter = [3.0, 3.0]\nring_radius = 4.0\n',
    "grid-swap": 'pattern = "grid-swap"\ncenter = [3.0, 3.0]\nspacing = 1.5\n',
    "random": 'pattern = "random"\nregion = [-1.5, 7.5, -1.5, 7.5]\nseed = 3\n',
}


def write(tmp_path, group: str, count: int, extra: str = "", name: str = "g.toml"):
    p = tmp_path / name
    p.write_text(BASE + f"[[robot_groups]]\ncount = {count}\n{group}{extra}", encoding="utf-8")
    return p


def assert_valid(scn):
    """Every robot inside the bounds, starts and goals clear of the circles and of each
    other (body discs), and its goal away from its start."""
    xmin, xmax, ymin, ymax = scn.bounds
    r = np.array([x.radius for x in scn.robots])
    for what in ("start", "goal"):
        p = np.array([getattr(x, what) for x in scn.robots])
        assert np.all((p[:, 0] >= xmin) & (p[:, 0] <= xmax) & (p[:, 1] >= ymin) & (p[:, 1] <= ymax))
        d = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        assert np.all(d > r[:, None] + r[None]), what
        for o in scn.obstacles:
            assert np.all(np.hypot(*(p - o.center).T) > o.radius + r), what
    for x in scn.robots:
        assert math.dist(x.start, x.goal) > x.goal_radius


@pytest.mark.parametrize("pattern", sorted(GROUPS))
@pytest.mark.parametrize("count", [1, 2, 7, 16])
def test_every_generated_robot_is_valid(pattern, count, tmp_path):
    if pattern == "grid-swap" and count in (1, 7):  # a grid's centre robot would stay put
        pytest.skip("odd grids put a robot on the centre (tested below)")
    extra = 'radius = 0.15\nmodel = "light"\n'
    scn = scenario.load(write(tmp_path, GROUPS[pattern], count, extra))
    assert len(scn.robots) == count
    assert [x.name for x in scn.robots] == [f"robot{i}" for i in range(count)]
    assert all(x.radius == 0.15 and x.model == "light" for x in scn.robots)
    assert_valid(scn)


def test_ring_goals_are_antipodal(tmp_path):
    scn = scenario.load(write(tmp_path, GROUPS["antipodal-ring"], 8))
    for x in scn.robots:
        assert np.allclose(np.add(x.start, x.goal) / 2, [3.0, 3.0])
        assert math.isclose(math.dist(x.start, [3.0, 3.0]), 4.0)


def test_random_layout_depends_on_its_seed_only(tmp_path):
    a = scenario.load(write(tmp_path, GROUPS["random"], 16, name="a.toml"))
    b = scenario.load(write(tmp_path, GROUPS["random"], 16, name="b.toml"))
    c = scenario.load(write(tmp_path, GROUPS["random"].replace("seed = 3", "seed = 4"), 16,
                            name="c.toml"))
    assert [x.start for x in a.robots] == [x.start for x in b.robots]
    assert [x.start for x in a.robots] != [x.start for x in c.robots]


def test_groups_follow_hand_written_robots(tmp_path):
    p = tmp_path / "mixed.toml"
    p.write_text(BASE + '[[robots]]\nname = "solo"\nkind = "single-integrator"\n'
                 'start = [7.5, 7.5]\ngoal = [7.5, -1.5]\n[[robot_groups]]\nname = "r"\n'
                 "count = 4\n" + GROUPS["antipodal-ring"], encoding="utf-8")
    scn = scenario.load(p)
    assert [x.name for x in scn.robots] == ["solo", "r0", "r1", "r2", "r3"]


@pytest.mark.parametrize("name", ["swarm-16", "swarm-64", "swarm-256"])
def test_bundled_swarms_are_valid(name):
    scn = scenario.load(name)
    assert len(scn.robots) == int(name.split("-")[1])
    assert_valid(scn)


BAD = {
    "count zero": ("antipodal-ring", 0, "", "robot_groups[0].count"),
    "count too large": ("antipodal-ring", 5000, "", "robot_groups[0].count"),
    "ring overlaps": ("antipodal-ring", 200, "", "robot_groups[0].ring_radius"),
    "grid overlaps": ("grid-swap", 4, "radius = 0.8\n", "robot_groups[0].spacing"),
    "grid centre": ("grid-swap", 9, "", "robot_groups[0].count"),
    "region too full": ("random", 400, "radius = 0.3\n", "robot_groups[0].region"),
    "start on a circle": ("antipodal-ring", 4, "", "robot_groups[0] (robot"),
    "field of another pattern": ("antipodal-ring", 4, "spacing = 1.0\n", "spacing"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_group_is_one_line_exit_2(case, tmp_path, capsys):
    pattern, count, extra, field = BAD[case]
    group = GROUPS[pattern]
    if case == "start on a circle":
        group = group.replace("ring_radius = 4.0", "ring_radius = 0.3")
    p = write(tmp_path, group, count, extra)
    out = tmp_path / "out"
    rc = main(["run", str(p), "--plan-only", "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 2, cap.err
    lines = cap.err.strip("\n").split("\n")
    assert len(lines) == 1 and lines[0].startswith("cbfrrt: error: "), cap.err
    assert str(p) in lines[0] and field in lines[0], lines[0]
    assert "Traceback" not in cap.err and not out.exists()
    with pytest.raises(InputError):
        scenario.load(p)


def test_no_robots_at_all_is_an_error(tmp_path):
    p = tmp_path / "none.toml"
    p.write_text(BASE, encoding="utf-8")
    with pytest.raises(InputError, match="no robots"):
        scenario.load(p)


def test_overlapping_hand_written_starts_are_an_error(tmp_path):
    p = tmp_path / "two.toml"
    robot = '[[robots]]\nname = "{}"\nkind = "single-integrator"\nstart = [{}, 0.0]\ngoal = [{}, 6.0]\n'
    p.write_text(BASE + robot.format("a", 0.0, 0.0) + robot.format("b", 0.15, 1.0),
                 encoding="utf-8")
    with pytest.raises(InputError, match=r"robots\[0\] \(a\)\.start .* overlaps robots\[1\]"):
        scenario.load(p)


def test_adaptive_priority_moves_a_robot_without_plan_to_the_front(tmp_path, monkeypatch):
    """``priority_order = "adaptive"``: a robot that finds no plan is planned first in the
    next attempt; one that fails even first is given up on (each robot moves once)."""
    from types import SimpleNamespace

    from cbfrrt.experiments.mobile import plan as mobile_plan

    scn = scenario.load(write(tmp_path, GROUPS["antipodal-ring"], 4))
    scn = scn.model_copy(update={"planner": scn.planner.model_copy(
        update={"priority_order": "adaptive"})})
    calls = []

    def fake(s, seed, order, **_):  # robot 2 plans only when first; robot 3 never
        calls.append(list(order))
        ok = {i: i not in (2, 3) or (i == 2 and order[0] == 2) for i in order}
        return [SimpleNamespace(result=SimpleNamespace(success=ok[i])) for i in range(4)]

    monkeypatch.setattr(mobile_plan, "plan_all", fake)
    plans, order, attempts = mobile_plan.plan_prioritised(scn, 0)
    assert calls == [[0, 1, 2, 3], [2, 0, 1, 3], [3, 2, 0, 1]]
    assert attempts == 3 and order == [3, 2, 0, 1]
    assert [p.result.success for p in plans] == [True, True, False, False]
    file_scn = scn.model_copy(update={"planner": scn.planner.model_copy(
        update={"priority_order": "file"})})
    calls.clear()
    assert mobile_plan.plan_prioritised(file_scn, 0)[2] == 1 and calls == [[0, 1, 2, 3]]

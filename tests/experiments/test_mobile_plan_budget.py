"""``planner.adaptive_iterations``: with ``priority_order = "adaptive"``, a robot that has
not moved to the front plans with at most that many iterations, and one that fails within
them moves to the front, where it has its whole budget; and an adaptive round stops at
the first failing robot that has not moved, with the final plans of the whole rounds."""

from __future__ import annotations

import copy
import tomllib

from cbfrrt.experiments import scenario
from cbfrrt.experiments.mobile import plan as mobile_plan


def ring(count: int, planner: dict):
    data = tomllib.loads((scenario.SCENARIO_DIR / "swarm-16.toml").read_text(encoding="utf-8"))
    data = copy.deepcopy(data)
    data["robot_groups"][0]["count"] = count
    data["planner"].update(planner)
    return scenario.parse(data, f"ring-{count}")


def test_capped_robots_move_to_the_front_and_then_plan_with_their_whole_budget(monkeypatch):
    # One iteration never reaches a goal 9.2 m away: every attempt moves one more robot.
    scn = ring(3, {"adaptive_iterations": 1, "max_iterations": 2000})
    budgets = []
    orig = mobile_plan.plan_all

    def spy(*args, **kwargs):
        plans = orig(*args, **kwargs)
        budgets.append({i: p.result.stats.iterations for i, p in enumerate(plans) if p})
        return plans

    monkeypatch.setattr(mobile_plan, "plan_all", spy)
    plans, order, attempts = mobile_plan.plan_prioritised(scn, 0)
    assert attempts == 4 and len(budgets) == 4
    # A round stops at its first failing robot that has not moved (it moves next).
    assert budgets[0] == {0: 1}  # nobody moved yet: one iteration, then no more robots
    assert budgets[1][0] > 1 and budgets[1][1] == 1 and 2 not in budgets[1]  # robot 0 moved
    assert order == [2, 1, 0]
    assert all(p.result.success for p in plans)
    assert all(p.result.stats.iterations > 1 for p in plans)
    # The plans handed back are those of a whole round in the final order.
    again = orig(scn, 0, order)
    for a, b in zip(plans, again, strict=True):
        assert (a.result.path_x == b.result.path_x).all() and a.priority == b.priority


def test_without_the_cap_the_order_and_plans_are_the_old_ones():
    base = ring(3, {})
    capped = ring(3, {"adaptive_iterations": 5000})  # = max_iterations: no robot capped
    a, b = mobile_plan.plan_prioritised(base, 1), mobile_plan.plan_prioritised(capped, 1)
    assert a[1] == b[1] and a[2] == b[2]
    for pa, pb in zip(a[0], b[0], strict=True):
        assert (pa.result.path_x == pb.result.path_x).all()


def test_summary_plan_time_counts_every_round(monkeypatch):
    """``summary.json``'s ``plan_time_s`` is the wall time of the whole prioritised
    planning, the adaptive order's earlier rounds included, not the last round's robots
    alone (which would hide the rounds a swarm needs); ``plan_rounds`` says how many."""
    import time

    from cbfrrt.experiments.families import mobile as family
    from cbfrrt.experiments.families.base import RunOptions

    real = family.plan_prioritised

    def slow_rounds(scn, seed, on_order=None):
        time.sleep(0.2)  # an earlier round that found no plan
        plans, order, _ = real(scn, seed, on_order)
        return plans, order, 2

    monkeypatch.setattr(family, "plan_prioritised", slow_rounds)
    scn = scenario.load("four-robots")
    fam = family.MobileFamily()
    plans = fam.make_plan(scn, 0, RunOptions(quiet=True))
    s = fam.summary(plans)
    assert s["plan_rounds"] == 2
    assert s["plan_time_s"] >= 0.2 + s["plan_time_last_round_s"] - 1e-3
    assert fam.plan_figures(plans)["plan_time_s"] == s["plan_time_s"]

"""``cbfrrt bench scale``: one formation at a list of robot counts (the scenario's first
``[[robot_groups]]`` table, its ``count`` set to each N).

Per N and seed: the plan time (all robots, prioritised), then unless ``--plan-only`` the
closed loop without rendering and the physics alone on the same recorded commands, in the
same run (:func:`cbfrrt.experiments.bench.loop.closed_loop`); their real-time factors; the
control cost per robot and control step (loop wall time less the physics' wall time);
MPC infeasible steps; robots at their goals; contact steps; deadlocks (robots that did not
reach their goals and moved less than ``sim.stall_distance`` in the last
``sim.replan_after_s``); the smallest clearances. Then the exponent of each cost against N
(least squares of log cost on log N) and a log-log figure (``scale.png`` in ``--out``).
"""

from __future__ import annotations

import sys

import numpy as np

from cbfrrt.experiments.bench.report import (
    check_outputs,
    fmt,
    machine_info,
    md_table,
    tee_stdout,
    text_report,
    update_report,
)
from cbfrrt.experiments.errors import EXIT_OK, InputError, mark_complete

COSTS = (("plan_s", "plan time [s]"), ("loop_wall_per_sim_s", "closed loop [s wall / s sim]"),
         ("physics_wall_per_sim_s", "physics alone [s wall / s sim]"),
         ("control_us_per_robot_step", "control [us / robot / step]"))


def parse_counts(text: str) -> list[int]:
    """``--n 4,8,16``: robot counts, each 1..4096, strictly increasing."""
    try:
        ns = [int(x) for x in text.split(",")]
    except ValueError:
        raise InputError(f"--n {text!r}: expected comma-separated whole numbers, e.g. 4,8,16") from None
    if not ns or any(not 1 <= n <= 4096 for n in ns) or ns != sorted(set(ns)):
        raise InputError(f"--n {text!r}: expected increasing robot counts in 1..4096")
    return ns


def formation(name: str, count: int, overrides: dict):
    """The scenario ``name`` with its first group's ``count`` set (then ``overrides``)."""
    from cbfrrt.experiments import scenario

    path = scenario.resolve(name)
    data = scenario.read(path)
    groups = data.get("robot_groups")
    if not (isinstance(groups, list) and groups and isinstance(groups[0], dict)):
        raise InputError(f"{path}: cbfrrt bench scale needs a [[robot_groups]] table")
    groups[0]["count"] = count
    return scenario.parse(scenario.apply_overrides(data, overrides), f"{path} (count {count})")


def deadlocks(scn, traj, reached) -> int:
    """Robots that did not reach their goals and moved less than ``stall_distance`` over
    the last ``replan_after_s`` of the run (held by the others or by a circle)."""
    t, xy = np.asarray(traj["t"]), np.asarray(traj["robot_xy"])
    k = int(np.searchsorted(t, t[-1] - scn.sim.replan_after_s))
    moved = np.hypot(*(xy[-1] - xy[k]).T)
    return int(np.sum(~np.asarray(reached, bool) & (moved < scn.sim.stall_distance)))


def one_run(scn, seed: int, plan_only: bool) -> dict:
    """Plan (timed) and, unless ``plan_only``, execute and replay one seed."""
    import time

    from cbfrrt.experiments.bench.loop import closed_loop
    from cbfrrt.experiments.mobile.plan import plan_prioritised

    n = len(scn.robots)
    t0 = time.perf_counter()
    plans, _, _ = plan_prioritised(scn, seed)
    row = {"n": n, "seed": seed, "plan_s": time.perf_counter() - t0,
           "planned": sum(p.result.success for p in plans)}
    if plan_only or row["planned"] < n:
        return row
    runs, replays, _, res, _ = closed_loop(scn, plans, 1)
    s, traj = res["summary"], res["trajectory"]
    sim_t, wall = s["sim_time_s"], s["wall_time_s"]
    phys_wall = sim_t / replays[0]
    steps = max(1, round(sim_t / scn.sim.control_dt))
    reached = [r["reached_goal"] for r in s.get("robots_exec", [])] or [s["reached_goal"]] * n
    row.update({
        "sim_s": sim_t, "loop_rtf": runs[0], "physics_rtf": replays[0],
        "loop_over_physics": runs[0] / replays[0],
        "loop_wall_per_sim_s": wall / sim_t, "physics_wall_per_sim_s": phys_wall / sim_t,
        "control_us_per_robot_step": 1e6 * max(wall - phys_wall, 0.0) / (n * steps),
        "mpc_infeasible": (s.get("mpc") or {}).get("infeasible"),
        "reached": int(s["robots_reached_goal"]),
        "contacts": int(s["collisions"]) + int(s.get("robot_collisions", 0)),
        "deadlocks": deadlocks(scn, traj, reached),
        "min_clearance_m": s["min_clearance_m"], "min_robot_clearance_m": s["min_robot_clearance_m"],
    })
    return row


def per_n(rows: list[dict]) -> dict:
    """Medians of the costs and factors, sums of the counts, minima of the clearances."""
    out = {"n": rows[0]["n"], "seeds": len(rows), "planned": sum(r["planned"] for r in rows)}
    for key in ("plan_s", "loop_rtf", "physics_rtf", "loop_over_physics", "loop_wall_per_sim_s",
                "physics_wall_per_sim_s", "control_us_per_robot_step"):
        vals = [r[key] for r in rows if r.get(key) is not None]
        out[key] = float(np.median(vals)) if vals else None
    for key in ("mpc_infeasible", "reached", "contacts", "deadlocks"):
        vals = [r[key] for r in rows if r.get(key) is not None]
        out[key] = int(sum(vals)) if vals else None
    for key in ("min_clearance_m", "min_robot_clearance_m"):
        vals = [r[key] for r in rows if r.get(key) is not None]
        out[key] = float(min(vals)) if vals else None
    out["executed"] = sum("sim_s" in r for r in rows)
    return out


def exponents(table: list[dict]) -> dict:
    """Slope of log(cost) on log(N), least squares, per cost with two or more N."""
    out = {}
    for key, _ in COSTS:
        pts = [(r["n"], r[key]) for r in table if r.get(key) and r[key] > 0]
        if len(pts) >= 2 and len({n for n, _ in pts}) >= 2:
            x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            out[key] = float(np.polyfit(x, y, 1)[0])
    return out


def markdown(table: list[dict], slopes: dict) -> str:
    head = ["N", "seeds", "planned", "plan [s]", "loop RTF", "physics RTF", "loop/physics",
            "control [us/robot-step]", "MPC infeasible", "reached", "contacts", "deadlocks",
            "min clearance [m]", "min robot clearance [m]"]
    rows = [[r["n"], r["seeds"], f"{r['planned']}/{r['n'] * r['seeds']}", fmt(r["plan_s"], ".3f"),
             fmt(r["loop_rtf"], ".2f"),
             fmt(r["physics_rtf"], ".2f"), fmt(r["loop_over_physics"], ".2f"),
             fmt(r["control_us_per_robot_step"], ".1f"), fmt(r["mpc_infeasible"], "d"),
             "-" if r["reached"] is None else f"{r['reached']}/{r['n'] * r['executed']}",
             fmt(r["contacts"], "d"), fmt(r["deadlocks"], "d"),
             fmt(r["min_clearance_m"], ".3f"), fmt(r["min_robot_clearance_m"], ".3f")]
            for r in table]
    fit = ", ".join(f"{label}: N^{slopes[key]:.2f}" for key, label in COSTS if key in slopes)
    return md_table(head, rows) + f"\n\nexponents (least squares in log-log): {fit or '-'}\n"


def figure(table: list[dict], slopes: dict, path) -> None:
    """Each cost against N on log-log axes, with its fitted exponent."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(6.4, 4.4), constrained_layout=True)
    for key, label in COSTS:
        pts = [(r["n"], r[key]) for r in table if r.get(key) and r[key] > 0]
        if pts:
            exp = f" (N^{slopes[key]:.2f})" if key in slopes else ""
            ax.loglog(*zip(*pts, strict=True), "o-", label=label + exp)
    ns = [r["n"] for r in table]
    ax.set_xticks(ns, [str(n) for n in ns])
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax.set_xlabel("robots N")
    ax.set_ylabel("cost")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    """``cbfrrt bench scale [SCENARIO] [--n 4,8,16,32,64] [--plan-only]``."""
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.outputs import atomic_output_dir, versions
    from cbfrrt.planning.compiled_steer import warm_up

    counts = parse_counts(args.n)
    overrides = scenario.parse_overrides(args.set)
    scns = [formation(args.scenario, n, overrides) for n in counts]  # every N checked first
    check_outputs(args)
    warm_up()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    table = []
    for scn in scns:
        rows = [one_run(scn, seed, args.plan_only) for seed in seeds]
        table.append(per_n(rows))
        print(f"N = {len(scn.robots)}: plan {table[-1]['plan_s']:.3f} s", file=sys.stderr)
    slopes = exponents(table)
    m = machine_info()
    with tee_stdout() as printed:
        print(f"cbfrrt bench scale: {args.scenario}, seeds {seeds.start}..{seeds.stop - 1}, "
              f"{m['cpu_model']}, {m['cpu_count']} cores ({m['cpu_usable']} usable)")
        print(markdown(table, slopes))
    text = printed.copy.getvalue()
    md = text_report(args.command_line, text)
    if args.out:
        with atomic_output_dir(args.out, "bench") as od:
            od.write_json("results.json", {"command": args.command_line, "machine": m,
                                           "versions": versions(), "per_n": table,
                                           "exponents": slopes, "printed": text})
            od.path("results.md").write_text(md, encoding="utf-8")
            figure(table, slopes, od.path("scale.png"))
        print(f"wrote {args.out}/ (results.json, results.md, scale.png)", file=sys.stderr)
    update_report(args.report, args.command_line, md)
    return mark_complete(EXIT_OK)

"""Helpers shared by several test modules (imported as ``from tests.helpers import ...``).

Test modules import from here, never from each other.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cbfrrt.experiments import scenario
from cbfrrt.planning.cbf.qp_kernel import qp_exact
from cbfrrt.planning.compiled_steer import KERNEL_TOLS
from cbfrrt.planning.geometry import Sphere


def random_instance(rng, n: int, m: int):
    """A feasible filter QP ``min |u - u_ref|^2, A u >= b, lb <= u <= ub``: rows through
    or around a point ``u0`` inside the box.  Returns ``(u_ref, A, b, lb, ub)``."""
    U = rng.uniform(0.5, 5.0, n)
    lb, ub = -U, U.copy()
    u0 = rng.uniform(lb, ub)
    if rng.random() < 0.4:  # put the known feasible point on some bounds: bounds become active
        idx = rng.random(n) < 0.5
        u0[idx] = np.where(rng.random(idx.sum()) < 0.5, lb[idx], ub[idx])
    A = rng.standard_normal((m, n)) * rng.uniform(0.1, 10.0, (m, 1))
    slack = np.where(rng.random(m) < 0.5, 0.0, rng.exponential(1.0, m))
    # Rows through u0 keep a common direction w strictly inside them, so the feasible set
    # stays full-dimensional (not pinched to a point or a segment, where round-off decides).
    w = rng.standard_normal(n)
    w = np.where(u0 <= lb, np.abs(w), np.where(u0 >= ub, -np.abs(w), w))  # into the box
    flip = (slack == 0) & (A @ w < 0)
    A[flip] *= -1
    b = A @ u0 - slack
    u_ref = u0 + rng.standard_normal(n) * 3.0
    if rng.random() < 0.2:  # reference outside the box
        u_ref += np.sign(rng.standard_normal(n)) * 2 * U
    return u_ref, A, b, lb, ub


def qp_kernel(u, A, b, lb, ub, closed):
    """``qp_exact`` on one QP, with its work arrays: ``(code, answer, rows kept)``."""
    n, m = len(u), len(b)
    A2, b2 = np.zeros((max(m, 1), n)), np.zeros(max(m, 1))
    A2[:m], b2[:m] = A, b
    cons = np.zeros((max(m, 1) + 2 * n + 4, n + 3))
    out = np.zeros(n)
    code, m2 = qp_exact(np.array(u, float), A2, b2, m, lb, ub, closed, KERNEL_TOLS, cons,
                                np.zeros(max(m, 1)), out)
    return code, out, A2[:m2], b2[:m2]


def short_single_robot(folder: Path) -> Path:
    """``single-robot`` with its start 1.1 m from the goal, written to ``folder``: the same
    scene, robot and options, executed in a few seconds of simulated time (for tests of
    what a run does around its execution, not of the motion)."""
    text = (scenario.SCENARIO_DIR / "single-robot.toml").read_bytes().decode("utf-8")
    start = "\nstart = [-1.0, -1.0]\n"
    assert text.count(start) == 1, "single-robot.toml's start moved: update this helper"
    path = Path(folder) / "short-single-robot.toml"
    path.write_bytes(text.replace(start, "\nstart = [6.2, 6.2]\n").encode("utf-8"))
    return path


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (children, their children, ...), read from /proc."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def spheres_near(arm, rng, n=4):
    """Spheres scattered around the arm's links at a random configuration (some close,
    some far)."""
    kin = arm.kinematics()
    q = rng.uniform(arm.lower, arm.upper)
    p0, p1 = kin.segments(q)
    scale = 0.5 * max(c.length for c in arm.capsules)
    out = []
    for _ in range(n):
        j = rng.integers(len(p0))
        base = p0[j] + rng.uniform(-0.5, 1.5) * (p1[j] - p0[j])
        out.append(Sphere(base + rng.normal(size=3) * scale, rng.uniform(0.05, 0.3) * scale))
    return out


def ring_scenario(folder: Path, n: int, radius: float = 4.6, extra: str = "") -> Path:
    """``n`` single-integrator robots on a ring of ``radius`` about (3, 3), each going to
    the antipodal point, among ``four-robots-moving``'s moving circles with its planner
    and CBF-MPC settings (the many-robot tests' input); ``extra`` lines go into each
    robot's table.  Written to ``folder``; returns the file."""
    import math

    text = (scenario.SCENARIO_DIR / "four-robots-moving.toml").read_bytes().decode("utf-8")
    tail = text[text.index("[[obstacles]]"):]
    lines = [f'name = "ring-{n}"', "seed = 0", "bounds = [-2.0, 8.0, -2.0, 8.0]", ""]
    for i in range(n):
        a = 2 * math.pi * i / n + 0.1
        c, s = radius * math.cos(a), radius * math.sin(a)
        lines += ["[[robots]]", f'name = "r{i}"', 'kind = "single-integrator"',
                  f"start = [{3 + c:.4f}, {3 + s:.4f}]", f"goal = [{3 - c:.4f}, {3 - s:.4f}]",
                  extra]
    path = folder / f"ring-{n}.toml"
    path.write_text("\n".join(lines) + "\n" + tail)
    return path


def arm_tree(scn, plan, compiled: bool):
    """Plan ``plan``'s arm (an :class:`ArmPlan`) again with the compiled edge kernel or
    its numpy reference (``compiled``), same barrier, filter, options and seed; returns
    the :class:`PlanResult`."""
    import dataclasses

    from cbfrrt.experiments.arm.plan import build_barrier, planner_options
    from cbfrrt.planning.cbf.safety_filter import SafetyFilter
    from cbfrrt.planning.dynamics import SingleIntegrator
    from cbfrrt.planning.rrt import SteeringCBFRRT

    dofs = plan.active_dofs
    n = len(dofs)
    bar, _ = build_barrier(scn, plan.spheres, plan.q_start)
    qp = SafetyFilter(-scn.planner.u_max * np.ones(n), scn.planner.u_max * np.ones(n),
                      closed_form=scn.planner.closed_form)
    opt = dataclasses.replace(planner_options(scn), compiled=compiled)
    pl = SteeringCBFRRT(SingleIntegrator(n, scn.planner.speed), bar, qp, opt, goal_dims=n)
    assert (pl.kernel is not None) == compiled
    return pl.plan(plan.q_start[dofs], plan.q_goal[dofs], np.random.default_rng(plan.seed))

"""``cbfrrt bench mpc``: CBF-MPC (control/mobile/mpc.py) solve times in closed loop on the point
robot ``p_{k+1} = p_k + dt u_k`` (the paper's Part I numbers), one robot and then four
crossing among the circles of ``single-robot``; prints times, solve paths, fallbacks, the
smallest barrier value and clearance. What it measures: docs/performance.md.
"""

from __future__ import annotations

import platform
import time

import numpy as np

from cbfrrt.control.mobile.mpc import CBFMPC, predicted_discs
from cbfrrt.experiments.bench.report import check_outputs, publish_text, tee_stdout
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscUnion

DT = 0.02
N = 3
U_MAX = 5.0
V_REF = 0.5
GAMMA = 0.1
LO, HI = (-2.0, -2.0), (8.0, 8.0)
ROBOT_R = 0.1

# Centres and radii of experiments/scenarios/single-robot.toml (chosen there, not in the paper).
CIRCLES = np.array(
    [
        [1.5, 1.5, 0.5],
        [3.5, 1.0, 0.4],
        [1.0, 4.0, 0.4],
        [3.0, 3.2, 0.5],
        [5.0, 2.5, 0.3],
        [2.5, 5.5, 0.3],
        [4.5, 4.8, 0.5],
        [6.0, 4.0, 0.4],
    ]
)


def circle_discs() -> ConstantVelocityDiscs:
    return ConstantVelocityDiscs(
        CIRCLES[:, :2], np.zeros((len(CIRCLES), 2)), CIRCLES[:, 2] + ROBOT_R
    )


def line_reference(start, goal, t0):
    """Points at ``t0 + k dt`` on the segment start -> goal at V_REF, and their inputs."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    length = float(np.linalg.norm(goal - start))
    e = (goal - start) / length
    s = np.minimum(V_REF * (t0 + DT * np.arange(N + 1)), length)
    pts = start[None] + s[:, None] * e[None]
    return pts, np.diff(pts, axis=0) / DT


def make_mpc() -> CBFMPC:
    return CBFMPC(dt=DT, horizon=N, u_max=U_MAX, state_lo=LO, state_hi=HI, gamma=GAMMA)


def h_min(p, discs, t) -> float:
    pos, _ = discs.state_batch(np.array([t]))
    return float((((p[None] - pos[0]) ** 2).sum(axis=1) - discs.radii**2).min())


def timed_solve(mpc, cpu, *args):
    """``mpc.solve(*args)``, appending the calling thread's CPU time to ``cpu``."""
    c = time.thread_time()
    res = mpc.solve(*args)
    cpu.append(time.thread_time() - c)
    return res


def summary(name, times, cpu, mpcs, extra):
    t = np.asarray(times) * 1e3
    c = np.asarray(cpu) * 1e3
    st = [m.stats for m in mpcs]
    calls = sum(s.calls for s in st)
    print(f"\n== {name}")
    print(
        f"robot-steps {calls}: solve time per robot-step [ms] median {np.median(t):.3f}  "
        f"p99 {np.percentile(t, 99):.3f}  max {t.max():.3f}  mean {t.mean():.3f}"
    )
    print(
        f"  thread CPU time per robot-step [ms] median {np.median(c):.3f}  "
        f"p99 {np.percentile(c, 99):.3f}  max {c.max():.3f}  (wall minus CPU: preemption)"
    )
    tot = {k: sum(getattr(s, k) for s in st) for k in st[0].as_dict()}
    print(
        f"  unconstrained shortcut {tot['shortcut']}, QP solves {tot['qp_solves']}, "
        f"DAQP rescues {tot['daqp_rescues']}, infeasible {tot['infeasible']}, "
        f"not converged {tot['not_converged']}, fallback filter "
        f"{tot['fallback_safety_filter']}, recover {tot['fallback_recover']}, "
        f"brake {tot['fallback_brake']}"
    )
    print(f"  discs seen {tot['discs_seen']}, excluded as far {tot['discs_excluded']}")
    for line in extra:
        print("  " + line)


def run_single(steps: int):
    circles = circle_discs()
    start, goal = np.array([-1.0, -0.8]), np.array([7.0, 7.0])
    mpc = make_mpc()
    p = start.copy()
    times, cpu, hmin = [], [], np.inf
    for k in range(steps):
        t = k * DT
        res = timed_solve(mpc, cpu, p, t, *line_reference(start, goal, t), circles)
        times.append(res.solve_time_s)
        p = p + DT * res.u0
        hmin = min(hmin, h_min(p, circles, t + DT))
    clearance = (np.linalg.norm(p - CIRCLES[:, :2], axis=1) - CIRCLES[:, 2] - ROBOT_R).min()
    summary(
        "1 robot, 8 circles",
        times,
        cpu,
        [mpc],
        [
            f"min h over the run {hmin:.3e} (>= 0: safe at every step)",
            f"final distance to goal {np.linalg.norm(p - goal):.3f} m, final clearance "
            f"{clearance:.3f} m",
        ],
    )


def run_four(steps: int):
    circles = circle_discs()
    starts = np.array([[-1.0, -0.8], [7.0, -1.0], [7.0, 7.2], [-1.0, 7.0]])
    goals = np.array([[7.0, 7.0], [-1.0, 7.0], [-1.0, -1.0], [7.0, -1.0]])
    R = len(starts)
    mpcs = [make_mpc() for _ in range(R)]
    P, V = starts.copy(), np.zeros((R, 2))
    times, cpu, hmin, dmin = [], [], np.inf, np.inf
    for k in range(steps):
        t = k * DT
        U = np.zeros((R, 2))
        for i in range(R):
            others = [j for j in range(R) if j != i]
            robots = predicted_discs(P[others], V[others], np.full(R - 1, 2 * ROBOT_R), t0=t)
            discs = DiscUnion([circles, robots])
            ref = line_reference(starts[i], goals[i], t)
            res = timed_solve(mpcs[i], cpu, P[i], t, *ref, discs)
            times.append(res.solve_time_s)
            U[i] = res.u0
        P = P + DT * U
        V = U
        for i in range(R):
            hmin = min(hmin, h_min(P[i], circles, t + DT))
        d = np.linalg.norm(P[:, None] - P[None], axis=2) + np.eye(R) * 1e9
        dmin = min(dmin, float(d.min()))
    summary(
        "4 robots, 8 circles, others by constant-velocity prediction",
        times,
        cpu,
        mpcs,
        [
            f"min h to the circles over the run {hmin:.3e}",
            f"min robot-robot centre distance {dmin:.4f} m (sum of radii {2 * ROBOT_R} m)",
            "final distances to the goals [m] "
            + " ".join(f"{x:.3f}" for x in np.linalg.norm(P - goals, axis=1)),
        ],
    )


def run(args) -> int:
    """``cbfrrt bench mpc [--steps N]``: both runs, printed (and kept with ``--out``)."""
    check_outputs(args)
    with tee_stdout() as printed:
        print(
            f"CBF-MPC benchmark: N={N}, dt={DT} s, gamma={GAMMA}, u_max={U_MAX}, "
            f"python {platform.python_version()}, {platform.machine()}"
        )
        t0 = time.perf_counter()
        run_single(args.steps)
        run_four(args.steps)
        print(f"\n(total wall time {time.perf_counter() - t0:.1f} s)")
    publish_text(args, printed.copy.getvalue())
    return 0

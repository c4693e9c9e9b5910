"""``cbfrrt bench arm``: the arm scenarios planned over many seeds; success rate, the
planner's plan time (median, max), CPU time, the IK and scene build for an ``ee_goal``
(timed apart), iterations and the smallest capsule-sphere clearance. Then each scenario
executed under the CBF closed loop (``sim.controller = "cbf"``) and with the bare servos:
real-time factors (targets: >= 100x for the CBF loop), and the filter's cost per control
step, replayed on the inputs of ``baxter-7dof``'s closed loop (target: <= 20 us)."""

from __future__ import annotations

import time

import numpy as np

from cbfrrt.experiments.bench.report import check_outputs, publish_text, tee_stdout


def bench(names, seeds: int = 20, first_seed: int = 0, overrides: dict | None = None) -> list[dict]:
    """Success rate and plan times over seeds ``first_seed ..`` for each arm scenario.

    Plan time is the planner's own ``plan_time_s`` (wall clock); the IK and the scene
    build for an ``ee_goal`` are the rest of the call. One dict per scenario.
    """
    from cbfrrt.experiments.arm.plan import plan_arm
    from cbfrrt.experiments.scenario import load

    out = []
    for name in names:
        scn = load(name, overrides)
        times, cpu, iters, clear, ok, ik_s = [], [], [], [], [], []
        for s in range(first_seed, first_seed + seeds):
            c0, w0 = time.process_time(), time.perf_counter()
            plan = plan_arm(scn, s)
            cpu.append(time.process_time() - c0)
            st = plan.result.stats
            ik_s.append(time.perf_counter() - w0 - st.plan_time_s)
            times.append(st.plan_time_s)
            iters.append(st.iterations)
            ok.append(plan.success)
            if plan.success:
                clear.append(plan.min_clearance)
        out.append(dict(
            scenario=name, seeds=seeds, success_rate=float(np.mean(ok)),
            plan_s_median=float(np.median(times)), plan_s_max=float(np.max(times)),
            cpu_s_median=float(np.median(cpu)), other_s_median=float(np.median(ik_s)),
            iterations_median=float(np.median(iters)),
            min_clearance=float(min(clear)) if clear else float("nan"),
        ))
    return out


def _loop_inputs(name: str, seed: int, overrides: dict | None):
    """The plan of ``name`` at ``seed``, its arm, the time-scaled reference and the scene
    (what :func:`cbfrrt.experiments.families.arm.execute` runs), or ``None`` without a plan."""
    from cbfrrt.experiments.arm.plan import plan_arm
    from cbfrrt.experiments.families import arm as fam
    from cbfrrt.experiments.scenario import load
    from cbfrrt.sim.arm.loop import PathReference
    from cbfrrt.sim.arm.model import robot_model
    from cbfrrt.sim.arm.scene import build_arm_scene

    plan = plan_arm(load(name, overrides), seed)
    if not plan.success:
        return None
    arm = robot_model(plan.scenario.robot)
    t, q, _ = fam.reference_to_goal(plan)
    s = fam.time_scale(arm, t, q)
    return plan, arm, PathReference(t[0] + s * (t - t[0]), q), build_arm_scene(arm, plan.spheres)


class _Recorded:
    """A filter that keeps the inputs of every step (to replay them timed)."""

    def __init__(self, inner):
        self.inner, self.inputs = inner, []
        self.n, self.n_rows, self.labels = inner.n, inner.n_rows, inner.labels
        self.work, self.stats = inner.work, inner.stats

    @property
    def h(self):
        return self.inner.h

    def step(self, t, q, centers, q_ref, v_ref):
        self.inputs.append((float(t), np.array(q, float), np.array(centers, float),
                            np.array(q_ref, float), np.array(v_ref, float)))
        return self.inner.step(t, q, centers, q_ref, v_ref)


def closed_loop(names, seeds: int, first_seed: int, overrides: dict | None,
                repeats: int = 3) -> list[dict]:
    """Per scenario, over the seeds with a plan: the real-time factor (simulated over wall
    time of the loop, no rendering) of the CBF loop (with bounded waiting, as ``cbfrrt
    run``) and of the bare servos, each seed's
    fastest of ``repeats`` runs (median, min over seeds), the filter's in-loop time per
    step (mean, last run), its active and infeasible steps and the contact steps."""
    from cbfrrt.experiments.families import arm as fam
    from cbfrrt.sim.arm.loop import execute_arm_cbf
    from cbfrrt.sim.arm.scene import execute_arm

    out = []
    for name in names:
        cbf, servo, step_us, active, infeasible, contacts, steps = [], [], [], 0, 0, 0, 0
        for seed in range(first_seed, first_seed + seeds):
            got = _loop_inputs(name, seed, overrides)
            if got is None:
                continue
            plan, arm, ref, scene = got
            sim = plan.scenario.sim
            make = fam.cbf_filter(plan, arm, scene)
            fast_cbf = fast_servo = 0.0
            for _ in range(repeats):  # the fastest of the repeats (the VM is shared)
                ex = execute_arm_cbf(scene, ref, make, plan.active_dofs, sim.physics_dt,
                                     sim.control_dt, settle_s=fam.SETTLE_S,
                                     stall=fam.stall_watch(plan.scenario),
                                     replan=fam.replanner(plan, arm))
                bare = execute_arm(arm, plan.spheres, ref.t, ref.q, sim.physics_dt,
                                   sim.control_dt, settle_s=fam.SETTLE_S, scene=scene)
                fast_cbf = max(fast_cbf, ex["t"][-1] / ex["wall_time_s"])
                fast_servo = max(fast_servo, bare["t"][-1] / bare["wall_time_s"])
            cbf.append(fast_cbf)
            servo.append(fast_servo)
            st = ex["filter"]
            step_us.append(1e6 * st.time_s / st.steps)
            active, infeasible = active + st.active, infeasible + st.infeasible
            contacts += int((ex["contacts"] > 0).sum())
            steps += st.steps
        out.append(dict(scenario=name, runs=len(cbf),
                        rtf_cbf_median=float(np.median(cbf)) if cbf else float("nan"),
                        rtf_cbf_min=float(np.min(cbf)) if cbf else float("nan"),
                        rtf_servo_median=float(np.median(servo)) if servo else float("nan"),
                        filter_us_mean=float(np.mean(step_us)) if step_us else float("nan"),
                        steps=steps, active_steps=active, infeasible_steps=infeasible,
                        contact_steps=contacts))
    return out


def filter_cost(name: str = "baxter-7dof", seed: int = 0, repeats: int = 5,
                overrides: dict | None = None) -> dict:
    """Microseconds per control step of the compiled filter (its Python ``step`` with the
    kernel inside) on the inputs of ``name``'s CBF closed loop at ``seed``, every
    link-sphere pair in the QP: each step's inputs replayed in order into a fresh filter,
    ``repeats`` passes, each call timed, per step the fastest pass (the VM is shared);
    the median and mean over the steps, those the exact forms decided and those handed to
    the solver apart."""
    import time

    from cbfrrt.experiments.families import arm as fam
    from cbfrrt.sim.arm.loop import execute_arm_cbf

    plan, arm, ref, scene = _loop_inputs(name, seed, overrides)
    sim = plan.scenario.sim
    make = fam.cbf_filter(plan, arm, scene)
    rec = {}

    def recording(radii):
        rec["f"] = _Recorded(make(radii))
        rec["radii"] = radii
        return rec["f"]

    execute_arm_cbf(scene, ref, recording, plan.active_dofs, sim.physics_dt, sim.control_dt,
                    settle_s=fam.SETTLE_S)
    inputs = rec["f"].inputs
    best = np.full(len(inputs), np.inf)
    solver = np.zeros(len(inputs), bool)
    for _ in range(repeats):
        f = make(rec["radii"])
        for i, args in enumerate(inputs):
            calls = f.stats.solver_calls
            t0 = time.perf_counter()
            f.step(*args)
            best[i] = min(best[i], time.perf_counter() - t0)
            solver[i] = f.stats.solver_calls > calls
    us = 1e6 * best
    return {"scenario": name, "seed": seed, "steps": len(inputs), "rows": f.n_rows,
            "pairs": f.n_rows - 2 * f.n, "solver_steps": int(solver.sum()),
            "us_median": float(np.median(us)), "us_mean": float(np.mean(us)),
            "us_exact_median": float(np.median(us[~solver])),
            "us_solver_median": float(np.median(us[solver])) if solver.any() else None}


def format_closed_loop(loop: list[dict], cost: dict) -> str:
    lines = ["closed loop, real-time factor = simulated / wall time of the loop, no rendering, "
             "fastest of 3 runs per seed (target >= 100x for the CBF loop):",
             f"{'closed loop':14s} {'runs':>4s} {'rtf cbf med':>11s} {'rtf cbf min':>11s} "
             f"{'rtf servo med':>13s} {'filter us':>9s} {'active':>7s} {'infeas':>6s} "
             f"{'contact':>7s}"]
    for r in loop:
        lines.append(f"{r['scenario']:14s} {r['runs']:4d} {r['rtf_cbf_median']:11.0f} "
                     f"{r['rtf_cbf_min']:11.0f} {r['rtf_servo_median']:13.0f} "
                     f"{r['filter_us_mean']:9.1f} {r['active_steps']:7d} "
                     f"{r['infeasible_steps']:6d} {r['contact_steps']:7d}")
    c = cost
    solver = (f", {c['solver_steps']} left to the solver: median {c['us_solver_median']:.1f} us"
              if c["solver_steps"] else "")
    lines.append(f"filter cost per control step, {c['scenario']} seed {c['seed']} "
                 f"({c['pairs']} link-sphere pairs, {c['rows']} barrier rows + acceleration "
                 f"rows), compiled, fastest of 5 per step over {c['steps']} steps: median "
                 f"{c['us_median']:.1f} us, mean {c['us_mean']:.1f} us (target <= 20 us); "
                 f"decided by the exact forms: median {c['us_exact_median']:.1f} us{solver}")
    return "\n".join(lines)


def run(args) -> int:
    """``cbfrrt bench arm [SCENARIO ...]``: one line per scenario."""
    from cbfrrt.experiments import families, scenario
    from cbfrrt.experiments.errors import InputError

    overrides = scenario.parse_overrides(args.set)
    for name in args.scenarios:
        if not families.family_for(scenario.load(name, overrides)).joint_space:
            raise InputError(f"{name}: not an arm scenario (cbfrrt bench arm plans arms)")
    check_outputs(args)
    rows = bench(args.scenarios, args.seeds, args.first_seed, overrides)
    with tee_stdout() as printed:
        print(f"{'scenario':14s} {'succ':>5s} {'med plan s':>10s} {'max plan s':>10s} "
              f"{'med cpu s':>9s} {'med IK+build s':>14s} {'med iters':>9s} {'min clear m':>11s}")
        for r in rows:
            print(f"{r['scenario']:14s} {r['success_rate']:5.2f} {r['plan_s_median']:10.3f} "
                  f"{r['plan_s_max']:10.3f} {r['cpu_s_median']:9.3f} {r['other_s_median']:14.3f} "
                  f"{r['iterations_median']:9.0f} {r['min_clearance']:11.4f}")
        loop = closed_loop(args.scenarios, args.seeds, args.first_seed, overrides)
        cost = filter_cost(overrides=overrides if "baxter-7dof" in args.scenarios else None)
        print(format_closed_loop(loop, cost))
    publish_text(args, printed.copy.getvalue(), {"plans": rows, "closed_loop": loop,
                                                 "filter_cost": cost})
    return 0

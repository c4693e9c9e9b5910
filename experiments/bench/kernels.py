"""What the planner's compiled kernels cost: their load in this process, one sub-step of
the single-integrator edge, and the first ``cbfrrt run`` of a fresh install
(``cbfrrt bench planner`` reports all three)."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

FIRST_RUN = ["run", "single-robot", "--plan-only", "--no-video", "--no-recording", "-q"]


def kernel_load_s() -> float:
    """Seconds to compile, or load from numba's cache, the planner's edge kernels in this
    process (:func:`cbfrrt.planning.compiled_steer.warm_up`), before any timed plan."""
    from cbfrrt.planning import compiled_steer

    t0 = time.perf_counter()
    compiled_steer.warm_up()
    return time.perf_counter() - t0


def substep_microbench(edges: int = 300, repeats: int = 5) -> dict:
    """Microseconds per sub-step of the single-integrator edge kernel alone on
    ``single-robot`` (8 circles and 4 bounds: 12 rows): ``edges`` edges of the scenario's
    ``n_sub`` from random safe states along random headings, each call timed; per edge the
    fastest of ``repeats`` passes (the VM is shared), then the median over edges."""
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.mobile import plan as mobile
    from cbfrrt.planning.cbf.safety_filter import SafetyFilter
    from cbfrrt.planning.compiled_steer import compile_steer

    scn = scenario.load("single-robot")
    robot = scn.robots[0]
    bar = mobile.barrier_for(scn, robot, mobile.circle_discs(scn, robot))
    lo, hi = mobile.input_bounds(robot)
    qp = SafetyFilter(lo, hi, closed_form=True)
    opt = mobile.planner_options(scn, robot)
    ker = compile_steer(mobile.model_for(scn, robot), bar, qp, opt.n_sub)
    rng = np.random.default_rng(0)
    goal = np.array(robot.goal, float)
    (x_lo, x_hi, y_lo, y_hi) = scn.bounds
    starts = []
    while len(starts) < edges:
        x = rng.uniform([x_lo, y_lo], [x_hi, y_hi])
        if bar.values(x, 0.0).min() >= 0:
            th = rng.uniform(-np.pi, np.pi)
            starts.append((x, np.array([np.cos(th), np.sin(th)])))
    best = np.full(edges, np.inf)
    steps = np.zeros(edges)
    for _ in range(repeats):
        for i, (x, steer) in enumerate(starts):
            t0 = time.perf_counter()
            X, _, _ = ker.steer(x, 0.0, steer, goal, opt.goal_radius ** 2, opt.n_sub, opt.dt)
            best[i] = min(best[i], time.perf_counter() - t0)
            steps[i] = len(X) - 1
    ok = steps > 0
    return {"rows": bar.n_rows, "edges": int(ok.sum()), "n_sub": opt.n_sub,
            "us_per_substep_median": float(np.median(1e6 * best[ok] / steps[ok]))}


def first_run_costs() -> dict:
    """What a fresh install pays once: ``cbfrrt run single-robot --plan-only`` (no video,
    no recording) in a new process with an empty numba cache (``NUMBA_CACHE_DIR``; every
    kernel it uses compiles and is cached), then again with that cache (loaded); wall time
    of each process, and inside each the edge kernels' warm-up alone."""
    import subprocess
    import tempfile

    code = ("import sys, time; t0 = time.perf_counter(); "
            "from cbfrrt.planning import compiled_steer; t1 = time.perf_counter(); "
            "compiled_steer.warm_up(); t2 = time.perf_counter(); "
            "from cbfrrt.experiments.cli import main; rc = main(sys.argv[1:]); "
            "print(f'{t2 - t1} {time.perf_counter() - t0}'); raise SystemExit(rc)")
    out: dict = {"command": "cbfrrt " + " ".join(FIRST_RUN)}
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"))
        for key in ("fresh", "cached"):
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-c", code, *FIRST_RUN, "--out",
                                str(Path(tmp) / key)], env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if p.returncode != 0 or not p.stdout.split():
                out[key] = {"error": (p.stderr.strip().splitlines() or ["no output"])[-1]}
                continue
            kernels, inner = (float(v) for v in p.stdout.split()[-2:])
            out[key] = {"process_wall_s": wall, "run_s": inner, "edge_kernels_s": kernels}
    return out


def format_kernels(results: dict) -> str:
    k = results["kernels"]
    lines = [f"- edge kernels in this process before the first plan (compile, or load from "
             f"numba's cache): {k['load_s']:.2f} s"]
    if k.get("substep"):
        m = k["substep"]
        lines.append(f"- single-integrator sub-step, `single-robot` ({m['rows']} rows), kernel "
                     f"call with its Python wrapper, {m['edges']} edges of up to {m['n_sub']} "
                     f"sub-steps, fastest of 5 passes per edge: median "
                     f"{m['us_per_substep_median']:.2f} us per sub-step")
    for key, what in (("fresh", "fresh install, empty numba cache"),
                      ("cached", "second run, cache written by the first")):
        r = k["first_run"].get(key, {})
        if "error" in r:
            lines.append(f"- `{k['first_run']['command']}`, {what}: failed ({r['error']})")
        elif r:
            lines.append(f"- `{k['first_run']['command']}`, {what}: {r['process_wall_s']:.1f} s "
                         f"process wall time, of which edge kernels {r['edge_kernels_s']:.2f} s")
    return "\n".join(lines)


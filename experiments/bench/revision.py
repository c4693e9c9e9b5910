"""``cbfrrt bench revision``: the planner of a git revision (``--baseline REV``, its
``planning/`` in a worker process) against the working tree, seeds in chunks taking
turns; plan times and trees compared vertex by vertex (``identical``: same vertices,
parents and edges, bit for bit, up to the shorter tree). What it measures:
docs/performance.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

from cbfrrt.experiments.bench.report import check_outputs, publish_text, tee_stdout
from cbfrrt.experiments.errors import RunFailed

ROOT = Path(__file__).resolve().parents[2]
PLANNING_ENV = "CBFRRT_BASELINE_PLANNING"  # a worker's planning/ folder, if not the tree's
SEEDS = {"unicycle": 20, "unicycle-moving": 20, "single-robot": 100}


# --------------------------------------------------------------------------- worker


def _use_planning_from(folder: str) -> None:
    """Make ``folder`` (a revision's ``planning/``) the package ``cbfrrt.planning``, before
    anything imports the working tree's."""
    import importlib.util

    import cbfrrt

    if "cbfrrt.planning" in sys.modules:
        raise RuntimeError("cbfrrt.planning was imported before the baseline could replace it")
    spec = importlib.util.spec_from_file_location(
        "cbfrrt.planning", Path(folder) / "__init__.py", submodule_search_locations=[folder])
    module = importlib.util.module_from_spec(spec)
    sys.modules["cbfrrt.planning"] = module
    cbfrrt.planning = module
    spec.loader.exec_module(module)


def _worker(args) -> int:
    """Plan ``args.scenario`` for each seed; one JSON line per seed; trees to ``args.trees``."""
    if os.environ.get(PLANNING_ENV):
        _use_planning_from(os.environ[PLANNING_ENV])
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.mobile.plan import (
        barrier_for,
        circle_discs,
        initial_state,
        input_bounds,
        model_for,
        planner_options,
    )
    from cbfrrt.planning.cbf.safety_filter import SafetyFilter
    from cbfrrt.planning.rrt import SteeringCBFRRT

    over = scenario.parse_overrides(args.set)
    if args.closed_form:
        over["planner.closed_form"] = True
    scn = scenario.load(args.scenario, over)
    robot = scn.robots[0]
    trees = {}
    for seed in [int(s) for s in args.seeds.split(",")]:
        lo, hi = input_bounds(robot)
        qp = SafetyFilter(lo, hi, backend=scn.planner.qp_backend,
                          closed_form=scn.planner.closed_form)
        opts = planner_options(scn, robot)
        if not args.batch:
            opts = dataclasses.replace(opts, compiled=False)
        planner = SteeringCBFRRT(model_for(scn, robot),
                                 barrier_for(scn, robot, circle_discs(scn, robot)), qp, opts)
        # as experiments.runs.mobile.plan_all for one robot
        rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
        t = time.perf_counter()
        res = planner.plan(initial_state(robot), np.array(robot.goal), rng)
        wall = time.perf_counter() - t
        st = res.stats
        print(json.dumps({
            "seed": seed, "success": bool(res.success), "time_s": wall,
            "vertices": len(res.tree), "substeps": int(st.substeps),
            "qp_solves": int(st.qp_solves), "budget_hit": "budget" in st.stop_reason,
            "planning": sys.modules["cbfrrt.planning.rrt"].__file__,
        }), flush=True)
        for key, arr in res.tree.as_arrays().items():
            trees[f"{seed}/{key}"] = arr
    np.savez(args.trees, **trees)
    return 0


# --------------------------------------------------------------------------- driver


_OLD_IMPORT = re.compile(r"^(\s*)(from|import) planning\b(\.| import|)", re.M)


def _baseline_tree(rev: str, into: Path) -> Path:
    """``planning/`` of commit ``rev``, extracted under ``into`` with its imports in the
    ``cbfrrt`` namespace (older revisions import ``planning``); returns that folder."""
    from cbfrrt.experiments.errors import InputError

    p = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "planning"], capture_output=True)
    if p.returncode:
        raise InputError(f"--baseline {rev}: no planning/ at that git revision of {ROOT}")
    archive = p.stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    for f in (into / "planning").rglob("*.py"):  # a revision from before the namespace
        f.write_text(_OLD_IMPORT.sub(r"\1\2 cbfrrt.planning\3", f.read_text()))
    return into / "planning"


def _run_chunk(cfg: dict, scenario: str, seeds: list[int], tmp: Path, tag: str):
    key = f"{Path(scenario).stem}-{zlib.crc32(scenario.encode()):08x}"  # a path has '/'
    out = tmp / f"{key}-{cfg['name']}-{tag}.npz"
    cmd = [sys.executable, "-m", "cbfrrt.experiments.bench.revision", "--scenario", scenario,
           "--seeds", ",".join(map(str, seeds)), "--trees", str(out)]
    if cfg["closed_form"]:
        cmd.append("--closed-form")
    if not cfg["batch"]:
        cmd.append("--no-batch")
    for item in cfg.get("set", []):
        cmd += ["--set", item]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.pop(PLANNING_ENV, None)
    if cfg["path"]:
        env[PLANNING_ENV] = cfg["path"][0]
    # run from tmp: the first entry of the worker's path is its working folder, and the
    # revision's planning/ must come before the working tree's
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tmp)
    if p.returncode:
        raise RunFailed(f"bench revision: the {cfg['name']!r} worker failed on {scenario}: "
                        f"{_last_line(p.stderr) or f'exit code {p.returncode}'}")
    rows = [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]
    expect = str(ROOT) if not cfg["path"] else cfg["path"][0]
    assert all(r["planning"].startswith(expect) for r in rows), (cfg, rows[0]["planning"])
    data = np.load(out)
    trees = {s: {k.split("/", 1)[1]: data[k] for k in data.files if k.startswith(f"{s}/")}
             for s in seeds}
    return rows, trees


def _last_line(text: str) -> str:
    """The last non-blank line (a worker's exception, without its traceback)."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def _compare(t1: dict, t2: dict) -> tuple[bool, float]:
    """(identical up to the shorter tree's length, max |difference| of vertex states)."""
    n = min(len(t1["vertex_times"]), len(t2["vertex_times"]))
    v1, v2 = t1["vertex_states"][:n], t2["vertex_states"][:n]
    same = (np.array_equal(v1, v2) and np.array_equal(t1["vertex_parents"][:n],
                                                      t2["vertex_parents"][:n]))
    e = int(t1["edge_offsets"][n - 1]) if n > 1 else 0
    same = same and np.array_equal(t1["edge_states"][:e], t2["edge_states"][:e])
    n_cmp = min(n, 50)  # trees that diverge: how far apart are the first vertices
    diff = float(np.max(np.abs(v1[:n_cmp] - v2[:n_cmp]))) if n_cmp else 0.0
    return same, diff


def worker_main(argv=None) -> int:
    """The worker process: ``python -m experiments.bench.revision --scenario S --seeds
    1,2 --trees FILE [--closed-form] [--no-batch] [--set K=V ...]``."""
    ap = argparse.ArgumentParser(prog="cbfrrt.experiments.bench.revision (worker)")
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--seeds", required=True)
    ap.add_argument("--trees", required=True)
    ap.add_argument("--closed-form", action="store_true")
    ap.add_argument("--no-batch", dest="batch", action="store_false")
    ap.add_argument("--set", action="append")
    return _worker(ap.parse_args(argv))


def configurations(args, tmp: Path) -> list[dict]:
    """before (the revision, unless ``--baseline none``), after, after+cf, and ref."""
    cfgs = []
    if args.baseline != "none":
        (tmp / "baseline").mkdir()
        base = _baseline_tree(args.baseline, tmp / "baseline")
        cfgs.append({"name": "before", "path": [str(base)], "closed_form": False, "batch": True})
    cfgs.append({"name": "after", "path": [], "closed_form": False, "batch": True})
    cfgs.append({"name": "after+cf", "path": [], "closed_form": True, "batch": True})
    if args.with_reference:
        cfgs.append({"name": "ref", "path": [], "closed_form": False, "batch": False})
    for c in cfgs:
        c["set"] = args.set or []
    return cfgs


def print_scenario(scenario: str, seeds: list[int], cfgs, rows, trees) -> None:
    n = len(seeds)
    print(f"\n== {scenario}: {n} seeds")
    print(f"{'config':10s} {'median s':>9s} {'mean s':>8s} {'max s':>7s} {'success':>8s} "
          f"{'budget':>6s} {'vertices':>9s} {'ms/vertex':>9s} {'us/substep':>10s}")
    for c in cfgs:
        rr = rows[c["name"]]
        tt = np.array([r["time_s"] for r in rr])
        ver = np.array([r["vertices"] for r in rr])
        print(f"{c['name']:10s} {np.median(tt):9.3f} {tt.mean():8.3f} {tt.max():7.2f} "
              f"{sum(r['success'] for r in rr):4d}/{len(rr):<3d} "
              f"{sum(r['budget_hit'] for r in rr):6d} {np.median(ver):9.0f} "
              f"{1e3 * tt.sum() / ver.sum():9.3f} "
              f"{1e6 * tt.sum() / max(1, sum(r['substeps'] for r in rr)):10.3f}")
    ref = "before" if "before" in trees else "after"
    for c in cfgs:
        if c["name"] == ref:
            continue
        same, diffs = 0, []
        for s in seeds:
            ok, d = _compare(trees[ref][s], trees[c["name"]][s])
            same += ok
            diffs.append(d)
        print(f"trees {c['name']:9s} vs {ref}: identical on {same}/{n} seeds; "
              f"max |dx| over the first 50 vertices {max(diffs):.2e}")


def run(args) -> int:
    """``cbfrrt bench revision [SCENARIO ...]``: see the module docstring."""
    from cbfrrt.experiments import scenario as scenarios

    for name in args.scenarios:
        scenarios.load(name, scenarios.parse_overrides(args.set))
    # the workers run in a temporary folder: a scenario file goes to them by absolute path
    where = {n: n if scenarios.resolve(n).parent == scenarios.SCENARIO_DIR
             else str(scenarios.resolve(n).resolve()) for n in args.scenarios}
    check_outputs(args)
    tmp = Path(tempfile.mkdtemp(prefix="bench_revision_"))
    try:
        with tee_stdout() as printed:
            cfgs = configurations(args, tmp)
            print(f"machine: {os.cpu_count()} CPUs; python {sys.version.split()[0]}; "
                  f"baseline {args.baseline}; overrides {args.set or []}")
            for scenario in args.scenarios:
                n = args.seeds or SEEDS.get(scenario, 20)
                seeds = list(range(args.first_seed, args.first_seed + n))
                rows = {c["name"]: [] for c in cfgs}
                trees = {c["name"]: {} for c in cfgs}
                for i in range(0, n, args.chunk):
                    for c in cfgs:
                        r, t = _run_chunk(c, where[scenario], seeds[i : i + args.chunk],
                                          tmp, str(i))
                        rows[c["name"]] += r
                        trees[c["name"]].update(t)
                print_scenario(scenario, seeds, cfgs, rows, trees)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    publish_text(args, printed.copy.getvalue())
    return 0


if __name__ == "__main__":
    sys.exit(worker_main())

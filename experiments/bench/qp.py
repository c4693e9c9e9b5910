"""The QP backends on recorded planner instances: every ``SafetyFilter.solve`` call of one
CBF-RRT plan, solved again by ProxSuite, DAQP and the filter's exact closed forms
(``cbfrrt bench qp``, and ``cbfrrt bench planner`` unless ``--no-qp-instances``)."""

from __future__ import annotations

import contextlib
import time

import numpy as np

from cbfrrt.experiments import families
from cbfrrt.experiments.bench.report import fmt, md_table
from cbfrrt.experiments.families.base import RunOptions


def cbf_plan(scn, seed: int):
    """One CBF-RRT plan of ``scn`` (any family), for the QP recording."""
    return families.family_for(scn).plan(scn, seed, RunOptions(quiet=True))


REFERENCE = {"planner.qp_backend": "proxsuite", "planner.closed_form": False}  # the recording
MAX_QP_INSTANCES = 3000  # per scenario; more are subsampled evenly (stated in the report)


@contextlib.contextmanager
def recording_qp():
    """Record ``(u_ref, A, b, u_min, u_max)`` of every QP the planner needs inside: the
    planner runs its numpy reference (``compiled=False``, which asks
    ``SafetyFilter.solve`` at every sub-step; the compiled edges answer most QPs
    themselves) and the calls whose ``u_ref`` satisfies every row and the box (returned
    unchanged, no QP) are left out."""
    from cbfrrt.planning import rrt
    from cbfrrt.planning.cbf import safety_filter as sf

    original, compile_steer = sf.SafetyFilter.solve, rrt.compile_steer
    recorded: list[tuple] = []

    def solve(self, u_ref, A, b):
        inst = (np.array(u_ref, float).reshape(-1), np.array(A, float).reshape(len(b), self.n),
                np.array(b, float).reshape(-1), self.u_min.copy(), self.u_max.copy())
        res = original(self, u_ref, A, b)
        if not (res.status is sf.QPStatus.SKIPPED and np.array_equal(res.u, inst[0])):
            recorded.append(inst)
        return res

    sf.SafetyFilter.solve = solve
    rrt.compile_steer = lambda *args, **kwargs: None
    try:
        yield recorded
    finally:
        sf.SafetyFilter.solve, rrt.compile_steer = original, compile_steer


def record_qp_instances(scn, seed: int) -> list[tuple]:
    """Every filter call of one CBF-RRT plan of ``scn`` with ``seed``."""
    with recording_qp() as rec:
        cbf_plan(scn, seed)
    return rec


def _timed(f, *a):
    t0 = time.perf_counter()
    out = f(*a)
    return out, time.perf_counter() - t0


def compare_qp_instances(instances: list[tuple], max_instances: int = MAX_QP_INSTANCES) -> dict:
    """Solve each recorded instance with ProxSuite, DAQP and the closed form; compare to DAQP.

    ProxSuite and DAQP get the full row set, rows scaled to unit normals and rows with a
    zero normal dropped (the feasible set is unchanged; the filter does the same), with
    the filter's settings (``eps = 1e-9``, ProxQP ``max_iter = 50``).  The closed form is
    :class:`~cbfrrt.planning.cbf.safety_filter.SafetyFilter` with ``closed_form=True`` and no warm
    hint; it *applies* when it answers without a solver call (the one-active-row
    projection, the exact interval for one input, the active-set enumeration for two).
    Disagreement: ``max |u - u_daqp|`` (infinity norm) over the instances both solvers
    report solved.
    """
    total = len(instances)
    if total > max_instances:
        idx = np.linspace(0, total - 1, max_instances).round().astype(int)
        instances = [instances[i] for i in idx]
    tally = _Tally()
    for inst in instances:
        tally.add(*inst)
    n_inputs = int(len(instances[0][0])) if instances else None
    return {"recorded": total, "compared": len(instances), "subsampled": total > max_instances,
            **tally.summary(n_inputs)}


def _normalised(A: np.ndarray, b: np.ndarray):
    """Rows scaled to unit normals, zero rows dropped; ``None`` when a zero row has
    ``b > 0`` (infeasible without a solve)."""
    norm = np.sqrt(np.einsum("mi,mi->m", A, A)) if len(b) else np.zeros(0)
    keep = norm > 1e-12
    if np.any(~keep & (b > 0)):
        return None
    return A[keep] / norm[keep, None], b[keep] / norm[keep]


class _Tally:
    """Times, statuses and differences to DAQP of the instances solved so far."""

    def __init__(self):
        self.solvers: dict[tuple, dict] = {}
        self.filters: dict[tuple, object] = {}
        self.times = {"proxsuite": [], "daqp": [], "closed-form": []}
        self.diffs = {"proxsuite": [], "closed-form": []}
        self.status = {"proxsuite": {}, "daqp": {}}
        self.trivial = self.degenerate = 0
        self.rows: list[int] = []

    def _backends(self, n: int, lb, ub):
        from cbfrrt.planning.cbf.safety_filter import BACKENDS, SafetyFilter

        key = (n, tuple(lb), tuple(ub))
        if key not in self.solvers:
            self.solvers[key] = {name: BACKENDS[name](n, 1e-9, 50)
                                 for name in ("proxsuite", "daqp")}
            self.filters[key] = SafetyFilter(lb, ub, backend="daqp", closed_form=True)
        return self.solvers[key], self.filters[key]

    def add(self, u_ref, A, b, lb, ub) -> None:
        from cbfrrt.planning.cbf.safety_filter import QPStatus

        scaled = _normalised(A, b)
        if scaled is None:
            self.degenerate += 1
            return
        An, bn = scaled
        if np.all(An @ u_ref >= bn) and np.all((u_ref >= lb) & (u_ref <= ub)):
            self.trivial += 1
            return
        solvers, f = self._backends(len(u_ref), lb, ub)
        self.rows.append(len(bn))
        (u_d, st_d), t_d = _timed(solvers["daqp"].solve, u_ref, An, bn, lb, ub)
        (u_p, st_p), t_p = _timed(solvers["proxsuite"].solve, u_ref, An, bn, lb, ub)
        self.times["daqp"].append(t_d)
        self.times["proxsuite"].append(t_p)
        for name, st in (("daqp", st_d), ("proxsuite", st_p)):
            self.status[name][st.value] = self.status[name].get(st.value, 0) + 1
        if st_d is QPStatus.SOLVED and st_p is QPStatus.SOLVED:
            self.diffs["proxsuite"].append(float(np.max(np.abs(u_p - u_d))))
        f.set_last_solution(None)  # no warm hint: each instance on its own
        before = (f.stats.closed_form, f.stats.solves)
        res, t_c = _timed(f.solve, u_ref, A, b)
        if f.stats.closed_form > before[0] and f.stats.solves == before[1]:
            self.times["closed-form"].append(t_c)
            if st_d is QPStatus.SOLVED and res.status is QPStatus.SOLVED:
                self.diffs["closed-form"].append(float(np.max(np.abs(res.u - u_d))))

    def backend_summary(self, name: str) -> dict:
        times, diffs = self.times[name], self.diffs.get(name)
        return {
            "instances": len(times),
            "median_time_s": _median(times),
            "p90_time_s": float(np.percentile(times, 90)) if times else None,
            "max_abs_diff_vs_daqp": (0.0 if name == "daqp" and times
                                     else (max(diffs) if diffs else None)),
            "compared_with_daqp": len(times) if name == "daqp" else len(diffs),
        }

    def summary(self, n_inputs: int | None) -> dict:
        return {
            "trivial": self.trivial,
            "degenerate": self.degenerate,
            "solved_instances": len(self.rows),
            "rows_median": _median(self.rows),
            "rows_max": int(max(self.rows)) if self.rows else None,
            "n_inputs": n_inputs,
            "status": self.status,
            "backends": {name: self.backend_summary(name)
                         for name in ("proxsuite", "daqp", "closed-form")},
        }


def _median(x):
    return float(np.median(x)) if x else None


def format_qp(results: dict) -> str:
    head = ["scenario", "backend", "instances", "median time / solve [us]", "p90 [us]",
            "max abs(u - u_daqp)"]
    rows = []
    for name, q in results.get("qp_instances", {}).items():
        for backend, b in q["backends"].items():
            rows.append([name, backend, b["instances"],
                         fmt(None if b["median_time_s"] is None else 1e6 * b["median_time_s"],
                              ".1f"),
                         fmt(None if b["p90_time_s"] is None else 1e6 * b["p90_time_s"], ".1f"),
                         fmt(b["max_abs_diff_vs_daqp"], ".1e")])
    notes = []
    for name, q in results.get("qp_instances", {}).items():
        notes.append(
            f"- {name}: {q['recorded']} filter calls recorded (seed {q['seed']}, "
            f"{q['config']}), {q['compared']} compared"
            + (" (evenly subsampled)" if q["subsampled"] else "")
            + f", {q['solved_instances']} need a solve (n_u = {q['n_inputs']}, median "
            f"{fmt(q['rows_median'], '.0f')} rows, max {q['rows_max']}); statuses: "
            + "; ".join(f"{k} " + ", ".join(f"{s} {c}" for s, c in v.items())
                        for k, v in q["status"].items()))
    return "\n".join([md_table(head, rows), ""] + notes)



def run_qp(args) -> int:
    """``cbfrrt bench qp [SCENARIO ...]``: the recorded QPs of ``--seeds`` plans per
    scenario (reference configuration), solved again by every backend."""
    import sys

    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.bench.report import check_outputs, demote, update_report

    overrides = {**scenario.parse_overrides(args.set), **REFERENCE}
    scns = {name: scenario.load(name, overrides) for name in dict.fromkeys(args.scenarios)}
    check_outputs(args)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    label = str(seeds.start) if len(seeds) == 1 else f"{seeds.start}..{seeds.stop - 1}"
    results = {"qp_instances": {}}
    for name, scn in scns.items():
        print(f"bench qp: {name}, {len(seeds)} plan(s)", file=sys.stderr, flush=True)
        inst = [i for seed in seeds for i in record_qp_instances(scn, seed)]
        results["qp_instances"][name] = {"seed": label, "config": "proxsuite",
                                         **compare_qp_instances(inst, args.max_instances)}
    md = f"# cbfrrt bench qp\n\n{format_qp(results)}\n"
    print(md, flush=True)
    if args.out:
        from cbfrrt.experiments.outputs import atomic_output_dir

        with atomic_output_dir(args.out, "bench") as od:
            od.write_json("results.json", results)
            od.path("results.md").write_text(md)
    update_report(args.report, args.command_line, demote(md))
    return 0

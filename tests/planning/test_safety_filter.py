"""The CBF-QP safety filter: backends agree, answers satisfy KKT, shortcuts are exact.

Problem: ``min |u - u_ref|^2  s.t.  A u >= b,  lb <= u <= ub``.  Its KKT conditions,
with row multipliers ``lam`` and bound multipliers ``mu_lo``, ``mu_hi``:

* stationarity   ``2 (u - u_ref) = A^T lam + mu_lo - mu_hi``;
* dual feasibility ``lam, mu_lo, mu_hi >= 0``;
* complementary slackness ``lam_i (a_i u - b_i) = 0`` (and the same for the bounds);
* primal feasibility ``A u >= b``, ``lb <= u <= ub``.

The problem is strictly convex, so a point that satisfies KKT is *the* minimiser.
Multipliers are recovered by non-negative least squares over the active set;
a small residual certifies stationarity with ``lam >= 0`` and complementarity.

Instances: (a) 300 random ones (1-D, 2-D and 7-D inputs, 1-10 rows, some with active
bounds), (b) every QP the planner asked while planning the ``single-robot`` and
``unicycle`` scenarios (recorded by wrapping :meth:`SafetyFilter.solve`).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import nnls

from cbfrrt.experiments import scenario
from cbfrrt.experiments.mobile.plan import plan_all
from cbfrrt.planning import rrt
from cbfrrt.planning.cbf.safety_filter import BACKENDS, FEAS_TOL, QPStatus, SafetyFilter
from tests.helpers import qp_kernel, random_instance

DAQP, PROXQP = BACKENDS["daqp"], BACKENDS["proxsuite"]  # the solver backends themselves

AGREE = 1e-6  # backends agree to this (inf-norm, rows normalised)
KKT_TOL = 1e-6
ACTIVE_TOL = 1e-7


# --------------------------------------------------------------------------- helpers


def normalise(A, b):
    norm = np.linalg.norm(A, axis=1)
    keep = norm > 1e-12
    return A[keep] / norm[keep, None], b[keep] / norm[keep]


def kkt_residual(u, u_ref, A, b, lb, ub) -> dict:
    """Primal violation, stationarity residual and complementarity of ``u`` (rows normalised)."""
    An, bn = normalise(np.asarray(A, float), np.asarray(b, float))
    slack = An @ u - bn
    primal = max(float(np.max(-slack, initial=0.0)),
                 float(np.max(lb - u, initial=0.0)), float(np.max(u - ub, initial=0.0)))
    act = np.flatnonzero(slack <= ACTIVE_TOL)
    lo_act = np.flatnonzero(u - lb <= ACTIVE_TOL)
    hi_act = np.flatnonzero(ub - u <= ACTIVE_TOL)
    n = len(u)
    cols = [An[act].T, np.eye(n)[:, lo_act], -np.eye(n)[:, hi_act]]
    M = np.concatenate(cols, axis=1) if sum(c.shape[1] for c in cols) else np.zeros((n, 0))
    g = 2.0 * (u - u_ref)
    if M.shape[1]:
        z, res = nnls(M, g)
        lam = z[: len(act)]
        compl = float(np.max(np.abs(lam * slack[act]), initial=0.0))
    else:
        res, compl = float(np.linalg.norm(g)), 0.0
    return {"primal": primal, "stationarity": float(res) / (1.0 + np.linalg.norm(g)),
            "complementarity": compl}


def assert_kkt(u, u_ref, A, b, lb, ub, what=""):
    r = kkt_residual(u, u_ref, A, b, lb, ub)
    assert r["primal"] <= KKT_TOL, f"{what}: infeasible answer {r}"
    assert r["stationarity"] <= KKT_TOL, f"{what}: not stationary {r}"
    assert r["complementarity"] <= KKT_TOL, f"{what}: complementarity {r}"


def random_instances(seed=0, count=300):
    rng = np.random.default_rng(seed)
    dims = [1, 2, 7]
    return [random_instance(rng, dims[i % 3], int(rng.integers(1, 11))) for i in range(count)]


# --------------------------------------------------------------------------- (a) random instances


@pytest.fixture(scope="module")
def instances():
    return random_instances()


def test_random_instances_have_active_constraints(instances):
    """The generator is not trivial: most references are infeasible, bounds get active."""
    n_bound = n_row = n_infeasible_ref = 0
    for u_ref, A, b, lb, ub in instances:
        u, flag = DAQP(len(lb), 1e-9, 200).solve(u_ref, *normalise(A, b), lb, ub)
        assert flag is QPStatus.SOLVED
        n_bound += bool(np.any(np.isclose(u, lb) | np.isclose(u, ub)))
        n_row += bool(np.any(np.abs(A @ u - b) < 1e-7 * (1 + np.abs(b))))
        n_infeasible_ref += not SafetyFilter(lb, ub).feasible(u_ref, A, b)
    assert n_bound >= 50 and n_row >= 150 and n_infeasible_ref >= 200
    assert {len(i[3]) for i in instances} == {1, 2, 7}
    assert {len(i[2]) for i in instances} == set(range(1, 11))


def test_daqp_backend_satisfies_kkt(instances):
    daqp = {n: DAQP(n, 1e-9, 200) for n in (1, 2, 7)}
    for i, (u_ref, A, b, lb, ub) in enumerate(instances):
        n = len(lb)
        ud, sd = daqp[n].solve(u_ref, *normalise(A, b), lb, ub)
        assert sd is QPStatus.SOLVED, f"instance {i}: daqp {sd}"
        assert_kkt(ud, u_ref, A, b, lb, ub, f"instance {i} daqp")


def test_proxsuite_answers_are_feasible(instances):
    """A SOLVED ProxQP answer is feasible (never unsafe)."""
    prox = {n: PROXQP(n, 1e-9, 50) for n in (1, 2, 7)}
    for i, (u_ref, A, b, lb, ub) in enumerate(instances):
        up, sp = prox[len(lb)].solve(u_ref, *normalise(A, b), lb, ub)
        if sp is QPStatus.SOLVED:
            assert kkt_residual(up, u_ref, A, b, lb, ub)["primal"] <= 1e-9, f"instance {i}"


# Regression (found by these tests, fixed in 4a9d173): ProxQP 0.8 without
# check_duality_gap reported SOLVED with active rows still slack, off the minimiser by up to
# 5.6e-5 fresh and 1e-3 warm-started; in the planner up to 3.98 rad/s (unicycle).


def test_proxsuite_agrees_with_daqp_and_satisfies_kkt(instances):
    """ProxSuite and DAQP agree to 1e-6 and both satisfy KKT (ProxQP as the filter runs it)."""
    prox = {n: PROXQP(n, 1e-9, 50) for n in (1, 2, 7)}
    daqp = {n: DAQP(n, 1e-9, 200) for n in (1, 2, 7)}
    not_converged = 0
    for i, (u_ref, A, b, lb, ub) in enumerate(instances):
        n = len(lb)
        An, bn = normalise(A, b)
        ud, _ = daqp[n].solve(u_ref, An, bn, lb, ub)
        up, sp = prox[n].solve(u_ref, An, bn, lb, ub)
        if sp is QPStatus.NOT_CONVERGED:  # the filter then asks DAQP: not a wrong answer
            not_converged += 1
            continue
        assert_kkt(up, u_ref, A, b, lb, ub, f"instance {i} proxsuite")
        err = float(np.max(np.abs(up - ud)))
        assert err <= AGREE, f"instance {i}: backends differ by {err:.3g}"
    assert not_converged <= 6  # 2 of 300 at max_iter 50 (measured): rare, and handed to DAQP


# Regression (fixed in 4a9d173): SafetyFilter._closed_form had no "viol <= 0" guard and,
# for u_ref outside the box satisfying every row, returned a point on a row instead of
# clip(u_ref).


@pytest.mark.parametrize(("backend", "closed_form"), [
    ("daqp", False),
    ("proxsuite", False),
    ("daqp", True),
])
def test_filter_answers_are_kkt_optimal(instances, backend, closed_form):
    """The filter (with its exact shortcuts) returns the minimiser of the full problem."""
    _check_filter(instances, backend, closed_form)


def _in_box(inst):
    u_ref, _, _, lb, ub = inst
    return bool(np.all((u_ref >= lb) & (u_ref <= ub)))


def test_closed_form_filter_is_kkt_optimal_for_references_in_the_box(instances):
    """The planner's case (u_ref always inside the box): the closed-form filter is exact."""
    inside = [i for i in instances if _in_box(i)]
    assert len(inside) >= 50
    _check_filter(inside, "daqp", True)
    _check_filter(inside, "proxsuite", True)


def test_closed_form_reference_outside_the_box():
    f = SafetyFilter([-1.0, -1.0], [1.0, 1.0], closed_form=True)
    res = f.solve(np.array([3.0, 0.0]), np.array([[1.0, 0.0]]), np.array([0.5]))
    np.testing.assert_allclose(res.u, [1.0, 0.0])


def test_no_rows_reference_outside_the_box():
    """Regression (fixed in 4a9d173): no rows and u_ref outside the box raised ValueError."""
    res = SafetyFilter([-1.0], [1.0]).solve(np.array([3.0]), np.zeros((0, 1)), np.zeros(0))
    assert res.status is QPStatus.SKIPPED
    np.testing.assert_array_equal(res.u, [1.0])


def _check_filter(instances, backend, closed_form, tol=None):
    filters = {}
    for i, (u_ref, A, b, lb, ub) in enumerate(instances):
        key = (len(lb), tuple(lb), tuple(ub))
        f = filters.setdefault(key, SafetyFilter(lb, ub, backend=backend,
                                                 closed_form=closed_form))
        res = f.solve(u_ref, A, b)
        assert res.status.ok, f"instance {i}: {res.status}"
        ud, _ = DAQP(len(lb), 1e-9, 200).solve(u_ref, *normalise(A, b), lb, ub)
        if tol is None:
            assert_kkt(res.u, u_ref, A, b, lb, ub, f"instance {i}")
            assert np.max(np.abs(res.u - ud)) <= AGREE
        else:
            assert kkt_residual(res.u, u_ref, A, b, lb, ub)["primal"] <= 1e-9
            assert np.max(np.abs(res.u - ud)) <= tol, f"instance {i}"


def test_closed_form_matches_full_solve_to_1e9(instances):
    """Whenever the closed form triggers (u_ref in the box), its answer is DAQP's to 1e-9.

    (u_ref outside the box: see test_closed_form_reference_outside_the_box.)
    """
    triggered = 0
    extra = []
    rng = np.random.default_rng(7)
    for _ in range(200):  # one violated row, reference in the box: the usual planner case
        n = int(rng.choice([1, 2, 7]))
        lb, ub = -np.full(n, 5.0), np.full(n, 5.0)
        u_ref = rng.uniform(-1, 1, n)
        A = rng.standard_normal((int(rng.integers(1, 6)), n))
        b = A @ u_ref - rng.exponential(1.0, len(A))
        b[0] = A[0] @ u_ref + rng.uniform(0.01, 1.0)
        extra.append((u_ref, A, b, lb, ub))
    for u_ref, A, b, lb, ub in [i for i in instances if _in_box(i)] + extra:
        f = SafetyFilter(lb, ub, closed_form=True)
        res = f.solve(u_ref, A, b)
        if f.stats.closed_form:
            triggered += 1
            assert f.stats.solves == 0
            ud, sd = DAQP(len(lb), 1e-9, 200).solve(u_ref, *normalise(A, b), lb, ub)
            assert sd is QPStatus.SOLVED
            assert np.max(np.abs(res.u - ud)) <= 1e-9 * (1 + np.max(np.abs(ud)))
            g = SafetyFilter(lb, ub, closed_form=False, backend="daqp").solve(u_ref, A, b)
            assert np.max(np.abs(res.u - g.u)) <= 1e-9 * (1 + np.max(np.abs(ud)))
    assert triggered >= 150


def test_two_input_active_set_closed_form_is_exact():
    """Two inputs: the active-set enumeration (``_kkt_2d``) returns DAQP's minimiser to 1e-9,
    including vertex solutions (two active rows, or a row and a bound) and references
    outside the box; infeasible problems get ``None`` from it and INFEASIBLE from the filter."""
    rng = np.random.default_rng(11)
    n_vertex = n_single = n_none = 0
    for i in range(600):
        if i % 2:
            u_ref, A, b, lb, ub = random_instance(rng, 2, int(rng.integers(1, 9)))
        else:  # two rows through a vertex near u_ref's side, the usual planner geometry
            lb, ub = np.full(2, -4.0), np.full(2, 4.0)
            v = rng.uniform(-3, 3, 2)
            A = rng.standard_normal((int(rng.integers(2, 7)), 2)) * rng.uniform(0.1, 30, (1, 1))
            b = A @ v - np.r_[0.0, 0.0, rng.exponential(1.0, len(A) - 2)]
            u_ref = v - 2.0 * (A[0] / np.linalg.norm(A[0]) + A[1] / np.linalg.norm(A[1]))
        f = SafetyFilter(lb, ub, closed_form=True, backend="daqp")
        found = f.kkt_2d(u_ref.tolist(), A.tolist(), b.tolist())
        ud, sd = DAQP(2, 1e-9, 200).solve(u_ref, *normalise(A, b), lb, ub)
        assert sd is QPStatus.SOLVED
        if found is None:
            n_none += 1
            continue
        q, n_active = found
        assert n_active in (1, 2)
        assert np.max(np.abs(np.array(q) - ud)) <= 1e-9 * (1 + np.max(np.abs(ud))), i
        assert kkt_residual(np.array(q), u_ref, A, b, lb, ub)["primal"] <= 1e-9
        tight = np.sum(np.abs(A @ ud - b) <= 1e-9 * (1 + np.abs(b)))
        tight += np.sum(np.isclose(ud, lb) | np.isclose(ud, ub))
        n_vertex += tight >= 2
        n_single += tight == 1
    assert n_vertex >= 300 and n_single >= 50, (n_vertex, n_single, n_none)
    for u_ref, A, b in INFEASIBLE.values():
        f = SafetyFilter([-5, -5], [5, 5], closed_form=True)
        assert f.kkt_2d(list(u_ref), [list(r) for r in A], list(b)) is None


def test_two_input_closed_form_edge_cases():
    """Non-finite data never becomes a SOLVED answer, and a row's scale does not matter
    (regressions found in review: NaN / inf candidates passed the feasibility test, and
    the multiplier test depended on the row norm)."""
    f = SafetyFilter([-1.0, -1.0], [1.0, 1.0], closed_form=True)
    assert f.kkt_2d([-math.inf, 0.0], [], []) is None
    assert f.kkt_2d([0.5, 0.0], [[1.0, 1.0]], [math.inf]) is None
    assert f.kkt_2d([0.5, 0.0], [[math.nan, 1.0]], [0.0]) is None
    res = f.solve(np.array([0.5, 0.0]), np.array([[1.0, 1.0]]), np.array([math.inf]))
    assert res.status is QPStatus.INFEASIBLE
    for S in (1.0, 1e4, 1e8):
        d = 1e-12 * S
        A = np.array([[S, 0.0], [0.0, 1.0], [-1.0, 0.0]])
        b = np.array([-S * d, 0.5, d / 2])
        g = SafetyFilter([-5.0, -5.0], [5.0, 5.0], closed_form=True)
        r = g.solve(np.zeros(2), A, b)
        # u0 in [-d, -d/2] and u1 >= 0.5: the minimiser is (-d/2, 0.5) exactly
        assert r.status.ok
        np.testing.assert_allclose(r.u, [-d / 2, 0.5], rtol=1e-9, atol=2e-12)  # KKT_TOL


def test_wrong_row_shape_is_an_error():
    f = SafetyFilter([-1.0, -1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="shape"):
        f.solve(np.zeros(2), np.zeros((2, 3)), np.zeros(3))


# --------------------------------------------------------------------------- shortcuts, statuses


def test_feasible_reference_is_returned_unchanged():
    rng = np.random.default_rng(3)
    for backend in ("proxsuite", "daqp"):
        for closed_form in (False, True):
            f = SafetyFilter([-5, -5], [5, 5], backend=backend, closed_form=closed_form)
            for _ in range(50):
                u_ref = rng.uniform(-5, 5, 2)
                A = rng.standard_normal((4, 2))
                b = A @ u_ref - rng.exponential(1.0, 4)
                b[0] = A[0] @ u_ref  # exactly on a row still counts as feasible
                res = f.solve(u_ref, A, b)
                assert res.status is QPStatus.SKIPPED and res.n_rows == 0
                np.testing.assert_array_equal(res.u, u_ref)
            res = f.solve(np.array([1.0, 2.0]), np.zeros((0, 2)), np.zeros(0))
            assert res.status is QPStatus.SKIPPED
            np.testing.assert_array_equal(res.u, [1.0, 2.0])
            assert f.stats.skipped == f.stats.calls == 51 and f.stats.solves == 0


def test_reference_within_feasibility_tolerance_is_skipped():
    f = SafetyFilter([-1.0], [1.0])
    res = f.solve(np.array([0.5]), np.array([[1.0]]), np.array([0.5 + 0.5 * FEAS_TOL]))
    assert res.status is QPStatus.SKIPPED


INFEASIBLE = {
    # two contradicting rows: u0 >= 1 and u0 <= 0 (each one feasible in the box)
    "contradicting-rows": ([0.0, 0.0], [[1.0, 0.0], [-1.0, 0.0]], [1.0, 0.0]),
    # three half-planes, pairwise compatible, with no common point
    "triangle": ([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]], [1.0, 1.0, -1.0]),
    # one row impossible in the box |u_i| <= 5
    "row-outside-box": ([0.0, 0.0], [[1.0, 1.0]], [10.5]),
    # a zero row that asks for 0 >= 1
    "zero-row": ([0.0, 0.0], [[0.0, 0.0]], [1.0]),
}


@pytest.mark.parametrize("backend", ["proxsuite", "daqp"])
@pytest.mark.parametrize("closed_form", [False, True], ids=["qp", "closed-form"])
@pytest.mark.parametrize("case", sorted(INFEASIBLE))
def test_infeasible_is_reported(case, backend, closed_form):
    u_ref, A, b = (np.asarray(v, float) for v in INFEASIBLE[case])
    f = SafetyFilter([-5, -5], [5, 5], backend=backend, closed_form=closed_form)
    res = f.solve(u_ref, A, b)
    assert res.status is QPStatus.INFEASIBLE and not res.status.ok
    assert f.stats.infeasible == 1 and f.stats.not_converged == 0
    assert np.all(np.isfinite(res.u))
    # and the filter recovers on the next, feasible, problem
    res = f.solve(u_ref, A[:1] * 0 + [[1.0, 0.0]], np.array([1.0]))
    assert res.status is QPStatus.SOLVED
    np.testing.assert_allclose(res.u, [1.0, 0.0], atol=1e-8)


@pytest.mark.parametrize("backend", ["proxsuite", "daqp"])
@pytest.mark.parametrize("closed_form", [False, True], ids=["qp", "closed-form"])
def test_infeasible_is_reported_1d(backend, closed_form):
    """One input (the unicycle's omega): contradicting rows, and a row beyond the bound."""
    for A, b in (([[1.0], [-1.0]], [1.0, 0.0]), ([[2.0]], [4.5]), ([[0.0]], [1e-3])):
        f = SafetyFilter([-2.0], [2.0], backend=backend, closed_form=closed_form)
        res = f.solve(np.array([0.5]), np.array(A), np.array(b))
        assert res.status is QPStatus.INFEASIBLE, (A, b)
        assert f.stats.infeasible == 1


def test_stats_counters_add_up(instances):
    """calls = skipped + closed-form + solver calls + infeasible-without-solve, per status."""
    for backend, closed_form in (("proxsuite", False), ("proxsuite", True), ("daqp", False)):
        f = SafetyFilter(-np.ones(2) * 5, np.ones(2) * 5, backend=backend, closed_form=closed_form)
        rng = np.random.default_rng(11)
        counts = {s: 0 for s in QPStatus}
        early_infeasible = backend_infeasible = 0
        cases = [v for v in INFEASIBLE.values()]
        for i in range(300):
            if i % 25 == 0:
                u_ref, A, b = (np.asarray(v, float) for v in cases[(i // 25) % len(cases)])
            else:
                u_ref = rng.uniform(-6, 6, 2)
                A = rng.standard_normal((int(rng.integers(1, 6)), 2))
                b = A @ rng.uniform(-4, 4, 2) - rng.exponential(0.5, len(A))
            res = f.solve(u_ref, A, b)
            counts[res.status] += 1
            if res.status is QPStatus.INFEASIBLE:
                if res.n_rows == 0:
                    early_infeasible += 1
                else:
                    backend_infeasible += 1
        st = f.stats
        assert st.calls == 300 == sum(counts.values())
        assert st.skipped == counts[QPStatus.SKIPPED]
        assert st.infeasible == counts[QPStatus.INFEASIBLE] == early_infeasible + backend_infeasible
        assert st.not_converged == counts[QPStatus.NOT_CONVERGED]
        assert counts[QPStatus.SOLVED] == st.closed_form + st.solves - backend_infeasible \
            - st.not_converged
        assert st.calls == st.skipped + st.closed_form + st.solves + early_infeasible
        assert (st.closed_form > 0) == closed_form
        assert st.solves > 0 and st.solve_time_s > 0
        assert counts[QPStatus.SKIPPED] > 0 and counts[QPStatus.INFEASIBLE] >= 12
        assert set(st.as_dict()) == {"calls", "solves", "skipped", "infeasible",
                                     "not_converged", "closed_form", "solve_time_s",
                                     "polish_rejected"}
        assert st.polish_rejected == 0  # every solver answer passed the exact KKT polish


def test_bad_filter_arguments():
    with pytest.raises(ValueError):
        SafetyFilter([1.0], [0.0])
    with pytest.raises(ValueError):
        SafetyFilter([0.0], [1.0], backend="cvxopt")


# --------------------------------------------------------------------------- (b) planner instances


def record_planner_qps() -> dict[str, list]:
    """Every (u_min, u_max, u_ref, A, b, result) the planner asked for, on two scenarios."""
    calls: dict[str, list] = {}
    sink: list = []

    def recorder(orig):
        def wrapped(self, u_ref, A, b):
            res = orig(self, u_ref, A, b)
            if res.status is QPStatus.SKIPPED and np.array_equal(res.u, u_ref):
                return res  # u_ref feasible: the planner applies it without a QP
            sink.append((self.u_min.copy(), self.u_max.copy(), np.array(u_ref, float),
                         np.array(A, float).reshape(len(b), self.n), np.array(b, float), res))
            return res
        return wrapped

    with pytest.MonkeyPatch.context() as mp:
        # The numpy reference planner asks the filter at every sub-step (the compiled edges
        # only where their exact forms do not decide).
        mp.setattr(rrt, "compile_steer", lambda *args, **kwargs: None)
        mp.setattr(SafetyFilter, "solve", recorder(SafetyFilter.solve))
        for seed in (0, 1):
            plan_all(scenario.load("single-robot"), seed)
        calls["single-robot"], sink = sink, []
        plan_all(scenario.load("unicycle-paper-start", {"planner.max_iterations": 40}), 0)
        calls["unicycle-paper-start"] = sink
    return calls


@pytest.fixture(scope="module")
def recorded():
    return record_planner_qps()


def _sample(recs, k=400):
    pick = np.random.default_rng(0).choice(len(recs), size=min(len(recs), k), replace=False)
    return [recs[i] + (int(i),) for i in sorted(pick)]


@pytest.mark.parametrize("name", ["single-robot", "unicycle-paper-start"])
def test_planner_instances(recorded, name):
    """On the QPs of real runs: DAQP satisfies KKT, the planner's answers are feasible and
    near-optimal, the closed form is exact, and every INFEASIBLE really is infeasible."""
    recs = recorded[name]
    assert len(recs) >= 200
    n = len(recs[0][0])
    daqp = DAQP(n, 1e-9, 200)
    n_solved = n_infeasible = n_closed = 0
    for lb, ub, u_ref, A, b, res, i in _sample(recs):
        An, bn = normalise(A, b)
        ud, sd = daqp.solve(u_ref, An, bn, lb, ub)
        if res.status is QPStatus.INFEASIBLE:
            n_infeasible += 1
            impossible = np.any(np.maximum(An * lb, An * ub).sum(axis=1) < bn)
            assert impossible or sd is QPStatus.INFEASIBLE, f"call {i}: infeasible, daqp says {sd}"
            continue
        assert res.status.ok, f"call {i}: planner got {res.status}"
        assert sd is QPStatus.SOLVED
        n_solved += 1
        assert_kkt(ud, u_ref, A, b, lb, ub, f"{name} call {i} (daqp)")
        for backend in ("daqp", "proxsuite"):
            f = SafetyFilter(lb, ub, closed_form=True, backend=backend)
            r2 = f.solve(u_ref, A, b)
            assert r2.status.ok
            if f.stats.closed_form:
                n_closed += 1
                assert np.max(np.abs(r2.u - ud)) <= 1e-9 * (1 + np.max(np.abs(ud)))
        r3 = SafetyFilter(lb, ub, backend="daqp").solve(u_ref, A, b)
        assert_kkt(r3.u, u_ref, A, b, lb, ub, f"{name} call {i} (daqp filter)")
    assert n_solved >= 100 and n_closed >= 50
    if name == "unicycle-paper-start":
        assert n_infeasible >= 1  # the unicycle runs do hit infeasible QPs


# Regression (fixed in 4a9d173): warm-started ProxQP returned the previous x after 0
# iterations whenever it stayed primal feasible; after the filter's exact row dropping that
# stale x violated CBF rows (26 of 1512 unicycle answers, by up to 0.77 rad/s).


@pytest.mark.parametrize("name", ["single-robot", "unicycle-paper-start"])
def test_planner_answers_are_feasible(recorded, name):
    """Every answer the planner used satisfies every CBF row and bound (the safety claim)."""
    for lb, ub, u_ref, A, b, res in recorded[name]:
        if res.status.ok:
            assert kkt_residual(res.u, u_ref, A, b, lb, ub)["primal"] <= 1e-9


@pytest.mark.parametrize("name", ["single-robot", "unicycle-paper-start"])
def test_planner_instances_proxsuite_agrees_with_daqp(recorded, name):
    n = len(recorded[name][0][0])
    prox = PROXQP(n, 1e-9, 50)
    for lb, ub, u_ref, A, b, res, i in _sample(recorded[name]):
        if res.status.ok:
            assert_kkt(res.u, u_ref, A, b, lb, ub, f"{name} call {i} (planner answer)")
            An, bn = normalise(A, b)
            ud, _ = DAQP(n, 1e-9, 200).solve(u_ref, An, bn, lb, ub)
            up, sp = prox.solve(u_ref, An, bn, lb, ub)
            if sp is QPStatus.SOLVED:
                assert np.max(np.abs(up - ud)) <= AGREE, f"{name} call {i}"


# --------------------------------------------------------------------------- tolerances


@pytest.mark.parametrize("closed_form", [True, False])
def test_daqp_tolerance_is_passed(closed_form):
    """DAQP runs at the filter's ``eps``, not its default primal tolerance 1e-6, which
    lets through (a) ``u0 + u1 >= 1`` with ``u0 + u1 <= 1 - 2e-7`` (infeasible by 2e-7,
    1.4e-7 on the unit normals) as SOLVED at (0.5, 0.5), and (b) ``u0 >= 5e-7`` from
    ``u_ref = 0`` as ``u_ref`` itself, violating the row."""
    s = math.sqrt(0.5)
    A = np.array([[s, s], [-s, -s]])
    b = np.array([s, -s * (1.0 - 2e-7)])
    f = SafetyFilter(-np.ones(2), np.ones(2), backend="daqp", closed_form=closed_form)
    assert f.solve(np.zeros(2), A, b).status is QPStatus.INFEASIBLE
    u, st = DAQP(2, 1e-9, 50).solve(np.zeros(2), A, b, -np.ones(2), np.ones(2))
    assert st is QPStatus.INFEASIBLE
    res = SafetyFilter(-np.ones(2), np.ones(2), backend="daqp").solve(
        np.zeros(2), np.array([[1.0, 0.0]]), np.array([5e-7]))
    assert res.status is QPStatus.SOLVED and res.u[0] >= 5e-7 - 1e-15


def _scaled_cases():
    """(u_min, u_max, u_ref, A, b, row): instances whose row ``row`` has a normal of
    norm ~0.05 (as arm rows do), violated at ``u_ref``."""
    rng = np.random.default_rng(11)
    out = []
    for n in (1, 2, 3, 7):
        for _ in range(6):
            u_ref, A, b, lb, ub = random_instance(rng, n, 4)
            u_ref = np.clip(u_ref, lb, ub)
            A[0] *= 0.05 / np.linalg.norm(A[0])
            b[0] = A[0] @ u_ref + 0.01 * np.linalg.norm(A[0]) * rng.uniform(0.5, 2.0)
            out.append((lb, ub, u_ref, A, b))
    return out


@pytest.mark.parametrize("backend", ["proxsuite", "daqp"])
@pytest.mark.parametrize("closed_form", [True, False])
@pytest.mark.parametrize("scale", [1e-11, 1e6])
def test_row_scale_does_not_change_the_answer(backend, closed_form, scale):
    """The filter and the compiled exact forms decide on unit normals (or ``b / a`` in
    1-D), so a row scaled by 1e-11 (norm 5e-13) or by 1e6 gives the same status and
    answer (to round-off).  Absolute tolerances on the raw rows would take the first for
    a zero row, or skip it as satisfied while it is violated by O(1e-2) once normalised,
    and shrink the tolerance of the second."""
    for i, (lb, ub, u_ref, A, b) in enumerate(_scaled_cases()):
        ref = SafetyFilter(lb, ub, backend=backend, closed_form=closed_form).solve(
            u_ref.copy(), A.copy(), b.copy())
        A2, b2 = A.copy(), b.copy()
        A2[0] *= scale
        b2[0] *= scale
        got = SafetyFilter(lb, ub, backend=backend, closed_form=closed_form).solve(
            u_ref.copy(), A2, b2)
        assert got.status is ref.status, (i, got.status, ref.status)
        assert ref.status is not QPStatus.SKIPPED, i  # the row is violated at u_ref
        np.testing.assert_allclose(got.u, ref.u, rtol=0, atol=1e-9, err_msg=str(i))
        if ref.status is QPStatus.SOLVED:
            r = kkt_residual(got.u, u_ref, A, b, lb, ub)
            assert r["primal"] <= 1e-9, (i, r)
        code, out, _, _ = qp_kernel(u_ref, A, b, lb, ub, closed_form)
        code2, out2, _, _ = qp_kernel(u_ref, A2, b2, lb, ub, closed_form)
        assert code == code2, i
        np.testing.assert_allclose(out2, out, rtol=0, atol=1e-12, err_msg=str(i))


def test_solver_answers_do_not_depend_on_the_last_bits_of_the_iterates(monkeypatch):
    """ProxQP's iterates end anywhere within its tolerance, and their last bits follow heap
    alignment; the polished answer is the exact solve on the active set, so an iterate
    moved by 1e-10 gives the same bits, and ProxQP and DAQP agree to round-off."""
    rng = np.random.default_rng(3)

    class Noisy(PROXQP):  # ProxQP's answer moved by up to 1e-10
        def solve(self, *args):
            x, status = super().solve(*args)
            return x + rng.uniform(-1e-10, 1e-10, x.shape), status

    solved = 0
    for u_ref, A, b, lb, ub in random_instances(seed=7, count=200):
        plain = SafetyFilter(lb, ub).solve(u_ref, A, b)
        with monkeypatch.context() as m:
            m.setitem(BACKENDS, "proxsuite", Noisy)
            shaken = SafetyFilter(lb, ub)
        other = shaken.solve(u_ref, A, b)
        daqp = SafetyFilter(lb, ub, backend="daqp").solve(u_ref, A, b)
        if plain.status is QPStatus.SOLVED and plain.n_rows:
            np.testing.assert_allclose(plain.u, daqp.u, rtol=0, atol=1e-9)
            if shaken.stats.polish_rejected == 0:
                solved += 1
                assert np.array_equal(plain.u, other.u)
    # Rejected: degenerate vertices (more tight rows than inputs, which these instances
    # build on purpose), where the solver's own answer is kept and counted.
    assert solved >= 100

"""Every QP answer of the safety filter, on QPs recorded from real planning runs, against
the KKT conditions and an independent solver.

``min |u - u_ref|^2  s.t.  A u >= b,  lb <= u <= ub``: strictly convex, so a KKT point is
the minimiser.  Checked for every backend (proxsuite, daqp), both configurations
(``closed_form`` True / False) and the compiled exact forms
(:func:`cbfrrt.planning.cbf.qp_kernel.qp_exact`, where they decide):

* primal feasibility on the rows scaled to unit normals and on the bounds, within 1e-9;
* multipliers, recovered by non-negative least squares on the active set (constraints
  within 1e-7 of equality), that make ``2 (u - u_ref) = A^T lam + mu_lo - mu_hi`` hold:
  they exist (``lam, mu >= 0``) iff the residual vanishes;
* agreement with the least-distance solution of Lawson and Hanson (scipy's NNLS on
  ``[G^T; h^T] z = e_{n+1}``, ``z >= 0``; independent of the filter's code), which also
  decides feasibility (infeasible: its candidate violates a constraint by more than 1e-9).

Instances: every QP the numpy reference planner asked (``u_ref`` infeasible) in short
runs of ``single-robot`` (2 inputs), ``unicycle`` (1 input) and ``baxter-4dof`` (4
inputs), regenerated deterministically here.  :func:`test_kkt_check_catches_perturbed_answers`
shows the check fails on answers moved off the minimiser.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import nnls

from cbfrrt.experiments import scenario
from cbfrrt.experiments.arm.plan import plan_arm
from cbfrrt.experiments.mobile.plan import plan_all
from cbfrrt.planning import rrt
from cbfrrt.planning.cbf.qp_kernel import QP_CLOSED, QP_INFEASIBLE, QP_SKIP
from cbfrrt.planning.cbf.safety_filter import QPStatus, SafetyFilter
from tests.helpers import qp_kernel

PRIMAL_TOL = 1e-9  # unit-normal rows and bounds
# Solver answers are polished on their active set (SafetyFilter._polished): ProxQP alone
# stopped up to 1.0e-8 from the minimiser with active rows 1.2e-8 slack (baxter-4dof,
# closed_form=False); polished, every answer is exact to round-off.
ACTIVE_TOL = 1e-9  # a constraint this close to equality may carry a multiplier
STAT_TOL = 1e-9  # stationarity residual relative to 1 + |2 (u - u_ref)|
AGREE_TOL = 1e-9  # distance to the least-distance solution
PER_SCENARIO = 150


# --------------------------------------------------------------------------- recording

def _record(run) -> list:
    """``(lb, ub, u_ref, A, b)`` of every QP ``run()`` asks the filter whose ``u_ref``
    is not already feasible, with the numpy reference planner (no compiled edges): a
    sample of ``PER_SCENARIO`` and the (first 20) infeasible ones."""
    sink: list = []
    orig = SafetyFilter.solve

    def wrapped(self, u_ref, A, b):
        res = orig(self, u_ref, A, b)
        if not (res.status is QPStatus.SKIPPED and np.array_equal(res.u, u_ref)):
            sink.append((self.u_min.copy(), self.u_max.copy(), np.array(u_ref, float),
                         np.array(A, float).reshape(len(b), self.n), np.array(b, float),
                         res.status is QPStatus.INFEASIBLE))
        return res

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rrt, "compile_steer", lambda *args, **kwargs: None)
        mp.setattr(SafetyFilter, "solve", wrapped)
        run()
    pick = np.random.default_rng(0).permutation(len(sink))[:PER_SCENARIO]
    return [sink[i][:5] for i in sorted(pick)] + [r[:5] for r in sink if r[5]][:20]


@pytest.fixture(scope="module")
def recorded() -> dict[str, list]:
    return {
        "single-robot": _record(lambda: plan_all(
            scenario.load("single-robot", {"planner.max_iterations": 60}), 0)),
        "unicycle": _record(lambda: plan_all(
            scenario.load("unicycle", {"planner.max_iterations": 60}), 0)),
        "baxter-4dof": _record(lambda: plan_arm(
            scenario.load("baxter-4dof", {"planner.max_iterations": 40,
                                          "planner.max_time_s": 120.0}), 0)),
    }


# --------------------------------------------------------------------------- the checks

def constraints(A, b, lb, ub):
    """Rows with non-zero normals scaled to unit normals, then the bounds as rows:
    ``G u >= h``; and whether some zero row is impossible (``0 >= b > 0``)."""
    norm = np.linalg.norm(A, axis=1)
    nz = norm > 0
    n = A.shape[1]
    G = np.concatenate([A[nz] / norm[nz, None], np.eye(n), -np.eye(n)])
    h = np.concatenate([b[nz] / norm[nz], lb, -ub])
    return G, h, bool(np.any(~nz & (b > 0)))


def least_distance(u_ref, G, h):
    """Lawson-Hanson least-distance programming: ``min |x|`` s.t. ``G (u_ref + x) >= h``
    by NNLS; ``None`` when infeasible."""
    hh = h - G @ u_ref
    n = G.shape[1]
    E = np.concatenate([G.T, hh[None]], axis=0)
    f = np.zeros(n + 1)
    f[n] = 1.0
    z, _ = nnls(E, f, maxiter=50 * E.shape[1])
    r = E @ z - f
    if not abs(r[n]) > 1e-300:
        return None
    u = u_ref - r[:n] / r[n]
    # feasible constraints: the solution satisfies them; infeasible: r = 0 in exact
    # arithmetic, and whatever round-off leaves violates some constraint
    return u if float(np.min(G @ u - h)) >= -PRIMAL_TOL else None


def kkt(u, u_ref, G, h) -> dict:
    """Primal violation and the stationarity residual with non-negative multipliers."""
    slack = G @ u - h
    primal = float(max(0.0, -slack.min())) if len(slack) else 0.0
    act = np.flatnonzero(slack <= ACTIVE_TOL)
    g = 2.0 * (u - u_ref)
    if len(act):
        lam, res = nnls(G[act].T, g)
    else:
        lam, res = np.zeros(0), float(np.linalg.norm(g))
    return {"primal": primal, "stationarity": float(res) / (1.0 + float(np.linalg.norm(g))),
            "lam_min": float(lam.min()) if len(lam) else 0.0}


def check_answer(u, u_ref, G, h, u_star, what):
    r = kkt(u, u_ref, G, h)
    assert np.all(np.isfinite(u)), what
    assert r["primal"] <= PRIMAL_TOL, f"{what}: infeasible {r}"
    assert r["stationarity"] <= STAT_TOL, f"{what}: not stationary {r}"
    assert r["lam_min"] >= 0.0, what
    d = float(np.max(np.abs(u - u_star)))
    assert d <= AGREE_TOL * (1.0 + float(np.max(np.abs(u_star)))), f"{what}: {d:.3g} from LDP"


# --------------------------------------------------------------------------- tests

@pytest.mark.parametrize("name", ["single-robot", "unicycle", "baxter-4dof"])
def test_recorded_answers_satisfy_kkt(recorded, name):
    recs = recorded[name]
    assert len(recs) >= 50, len(recs)
    counts = {"solved": 0, "infeasible": 0, "kernel_closed": 0}
    for i, (lb, ub, u_ref, A, b) in enumerate(recs):
        G, h, impossible = constraints(A, b, lb, ub)
        u_star = None if impossible else least_distance(u_ref, G, h)
        for backend in ("proxsuite", "daqp"):
            for closed in (True, False):
                what = f"{name} #{i} {backend} closed_form={closed}"
                f = SafetyFilter(lb, ub, backend=backend, closed_form=closed)
                res = f.solve(u_ref.copy(), A.copy(), b.copy())
                assert f.stats.polish_rejected == 0, f"{what}: kept an unpolished answer"
                if u_star is None:
                    assert res.status is QPStatus.INFEASIBLE, f"{what}: {res.status}"
                    counts["infeasible"] += 1
                    continue
                assert res.status.ok, f"{what}: {res.status}"
                check_answer(res.u, u_ref, G, h, u_star, what)
                counts["solved"] += 1
        for closed in (True, False):
            code, out, _, _ = qp_kernel(u_ref, A, b, lb, ub, closed)
            if code == QP_CLOSED:
                assert u_star is not None, f"{name} #{i}: kernel answered an infeasible QP"
                check_answer(out, u_ref, G, h, u_star, f"{name} #{i} kernel closed={closed}")
                counts["kernel_closed"] += 1
            elif code == QP_INFEASIBLE:
                assert u_star is None, f"{name} #{i}: kernel says infeasible"
            elif code == QP_SKIP:
                check_answer(u_ref, u_ref, G, h, u_star, f"{name} #{i} kernel skip")
    assert counts["solved"] >= 100 and counts["kernel_closed"] >= 20, counts
    if name == "unicycle":
        assert counts["infeasible"] >= 1, counts  # the unicycle runs do cut edges


def test_kkt_check_catches_perturbed_answers(recorded):
    """The check fails on answers moved off the minimiser: outward across an active row
    (infeasible), inward into the feasible set (not stationary), or onto a point that
    satisfies the constraints but is not the projection (multiplier of the wrong sign)."""
    caught = {"outward": 0, "inward": 0, "interior": 0}
    n_tried = 0
    for name in ("single-robot", "baxter-4dof"):
        for lb, ub, u_ref, A, b in recorded[name][:40]:
            G, h, impossible = constraints(A, b, lb, ub)
            u = None if impossible else least_distance(u_ref, G, h)
            if u is None:
                continue
            slack = G @ u - h
            act = np.flatnonzero(slack <= ACTIVE_TOL)
            if not len(act):
                continue
            n_tried += 1
            normal = G[act[0]]
            for kind, step in (("outward", -1e-6), ("inward", 1e-6)):
                try:
                    check_answer(u + step * normal, u_ref, G, h, u, kind)
                except AssertionError:
                    caught[kind] += 1
            # u_ref pulled to a feasible point strictly between u and a far feasible point
            far = least_distance(u_ref + 10.0 * (u - u_ref), G, h)
            if far is not None and np.linalg.norm(far - u) > 1e-3:
                try:
                    check_answer(0.5 * (u + far), u_ref, G, h, u, "interior")
                except AssertionError:
                    caught["interior"] += 1
                else:
                    raise AssertionError("a non-optimal feasible point passed the check")
    assert n_tried >= 20
    assert caught["outward"] == n_tried and caught["inward"] == n_tried, (caught, n_tried)
    assert caught["interior"] >= 1, caught

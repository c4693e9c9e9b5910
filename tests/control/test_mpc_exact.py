"""CBF-MPC QP answers: exact (KKT on the active set), reproducible, at the stated tolerance."""

from __future__ import annotations

import numpy as np
import pytest

from cbfrrt.control.mobile.mpc import CBFMPC, MPCStatus, _DAQPBackend, _ProxBackend
from cbfrrt.planning.cbf.qp_kernel import polish_active_set
from cbfrrt.planning.cbf.safety_filter import polish

N = 3
n = 2 * N


def kkt_ok(H, g, C, lo, up, lb, ub, z, tol=1e-8) -> bool:
    """Independent KKT test: feasibility, and non-negative least-squares multipliers on the
    rows tight at ``z`` that zero the gradient of the Lagrangian."""
    A = np.vstack([np.eye(n), C])
    lower, upper = np.concatenate([lb, lo]), np.concatenate([ub, up])
    r = A @ z
    if np.any(r > upper + tol) or np.any(r < lower - tol):
        return False
    tight_up, tight_lo = r >= upper - 1e-7, r <= lower + 1e-7
    G = np.vstack([A[tight_up], -A[tight_lo]])  # outward normals of the tight rows
    grad = H @ z + g
    if len(G) == 0:
        return bool(np.linalg.norm(grad) < tol)
    mu, *_ = np.linalg.lstsq(G.T, -grad, rcond=None)
    return bool(np.all(mu >= -1e-7) and np.linalg.norm(G.T @ mu + grad) < 1e-7)


def random_qp(rng):
    M = rng.normal(size=(n, n))
    H = M @ M.T + 0.5 * np.eye(n)
    g = rng.normal(scale=5, size=n)
    m = int(rng.integers(1, 9))
    C = rng.normal(size=(m, n))
    C /= np.linalg.norm(C, axis=1, keepdims=True)
    lo = rng.normal(scale=1.0, size=m) - 0.5  # rows C z >= lo (the origin is feasible)
    lo = np.minimum(lo, -1e-3)
    up = np.full(m, 1e20)
    lb, ub = -5.0 * np.ones(n), 5.0 * np.ones(n)
    return H, g, C, lo, up, lb, ub


@pytest.mark.parametrize("backend", [_ProxBackend, _DAQPBackend])
def test_polished_answers_pass_kkt_and_match(backend):
    rng = np.random.default_rng(0)
    polished = 0
    for _ in range(300):
        H, g, C, lo, up, lb, ub = random_qp(rng)
        x, status = backend(H, lb, ub, 1e-9, 200).solve(g, C, lo, up)
        if status is not MPCStatus.SOLVED:
            continue
        z = polish(H, g, C, lo, up, lb, ub, x, 1e-6)
        assert z is not None
        polished += 1
        assert kkt_ok(H, g, C, lo, up, lb, ub, z)
        assert np.max(np.abs(z - x)) < 1e-6
        # the same answer bit for bit from a solver answer that differs in its last bits
        z2 = polish(H, g, C, lo, up, lb, ub, x + rng.normal(scale=1e-12, size=n), 1e-6)
        assert np.array_equal(z, z2)
    assert polished > 250


def test_compiled_polish_matches_the_reference():
    rng = np.random.default_rng(1)
    agree = 0
    for _ in range(400):
        H, g, C, lo, up, lb, ub = random_qp(rng)
        x, status = _DAQPBackend(H, lb, ub, 1e-9, 200).solve(g, C, lo, up)
        if rng.random() < 0.3:
            x = x + rng.normal(scale=1e-3, size=n)  # a wrong active set now and then
        ref = polish(H, g, C, lo, up, lb, ub, x, 1e-6)
        z = np.empty(n)
        ok = polish_active_set(H, g, C, lo, up, lb, ub, x, 1e-6, z)
        assert ok == (ref is not None)
        if ok:
            agree += 1
            assert np.max(np.abs(z - ref)) < 1e-11
    assert agree > 250


def test_non_optimal_solver_answer_is_replaced():
    """A SOLVED answer at a feasible but non-optimal point (a row held tight whose
    multiplier is negative, as the warm-started ProxQP returned) is not accepted."""
    mpc = CBFMPC(dt=0.1, horizon=N, u_max=5.0, backend="proxsuite")
    H = mpc.H
    g = -H @ np.full(n, 1.0)  # unconstrained optimum at z = 1 (inside the box)
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    lo, up = np.array([-3.0]), np.array([1e20])  # z_0 >= -3: inactive at the optimum
    bad = np.full(n, 1.0)
    bad[0] = -3.0  # feasible, on the row, but the row pulls the wrong way
    assert not kkt_ok(H, g, C, lo, up, -mpc.config.ub, mpc.config.ub, bad)
    before = mpc.stats.polish_rejected
    z = mpc.exact_answer(g, C, lo, up, bad)
    assert kkt_ok(H, g, C, lo, up, -mpc.config.ub, mpc.config.ub, z)
    assert np.allclose(z, 1.0, atol=1e-9)
    assert mpc.stats.polish_rejected == before


def test_daqp_uses_the_stated_tolerance():
    """Infeasible by 2e-7: DAQP at its default primal tolerance (1e-6) calls it solved."""
    H = np.eye(n)
    C = np.zeros((2, n))
    C[0, 0], C[1, 0] = 1.0, -1.0
    lo = np.array([1.0, -1.0 + 2e-7])  # z_0 >= 1 and z_0 <= 1 - 2e-7
    up = np.full(2, 1e20)
    lb, ub = -5.0 * np.ones(n), 5.0 * np.ones(n)
    _, status = _DAQPBackend(H, lb, ub, 1e-9, 100).solve(np.zeros(n), C, lo, up)
    assert status is MPCStatus.INFEASIBLE


def test_closed_loop_mpc_answers_are_exact(monkeypatch):
    """Every accepted QP answer of a four-robot CBF-MPC run passes the KKT test."""
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.families.base import RunOptions
    from cbfrrt.experiments.mobile import plan as mobile
    from cbfrrt.experiments.mobile.execute import execute_mobile
    from cbfrrt.experiments.outputs import OutputDir

    seen, rejected = [], []
    orig = CBFMPC.exact_answer

    def recording(self, g, C, lo, up, U):
        z = orig(self, g, C, lo, up, U)
        rejected.append(z is U)  # the solver's own answer kept: no polished one passed
        # copies: the batched step reuses its buffers for the next robot
        seen.append(tuple(np.array(a) for a in (self.H, g, C, lo, up, -self.config.ub, self.config.ub, z)))
        return z

    monkeypatch.setattr(CBFMPC, "exact_answer", recording)
    scn = scenario.load("four-robots-mpc", {"sim.extra_time_s": 1.0})
    plans = mobile.plan_all(scn, 4, mobile.priority_order(scn, 4))
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        opts = RunOptions(seed=4, video=False, recording=False, quiet=True)
        execute_mobile(scn, plans, OutputDir(Path(tmp)), opts, lambda *a: None)
    assert len(seen) > 0
    bad = [i for i, q in enumerate(seen) if not kkt_ok(*q)]
    assert bad == []
    assert not any(rejected)

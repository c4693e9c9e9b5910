"""CBF-MPC for the point robot (control/mobile/mpc.py)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cbfrrt.control.mobile.mpc import CBFMPC, MPCOptions, MPCStatus, horizon_discs, predicted_discs
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscUnion

FULL = MPCOptions(exclude_far=False, drop_inactive=False, shortcut=False)  # no reduction

N = 3


def line_reference(start, velocity, t0, dt, n=N):
    """Reference ``x(t) = start + velocity t`` sampled at ``t0 + k dt``, inputs ``velocity``."""
    t = t0 + dt * np.arange(n + 1)
    pts = np.asarray(start, float)[None] + t[:, None] * np.asarray(velocity, float)[None]
    return pts, np.tile(np.asarray(velocity, float), (n, 1))


def h_values(p, discs, t):
    pos, _ = discs.state_batch(np.array([t]))
    return ((p[None] - pos[0]) ** 2).sum(axis=1) - discs.radii**2


def closed_loop(mpc, p0, reference, discs, steps, dt):
    """Apply ``u0`` for ``steps`` steps; returns positions, results and min h at each step."""
    p = np.asarray(p0, float)
    P, results, hmins = [p.copy()], [], [h_values(p, discs, 0.0).min()]
    for k in range(steps):
        t = k * dt
        pts, us = reference(t)
        res = mpc.solve(p, t, pts, us, discs)
        results.append(res)
        p = p + dt * res.u0
        P.append(p.copy())
        hmins.append(h_values(p, discs, t + dt).min())
    return np.array(P), results, np.array(hmins)


# ------------------------------------------------------------------------------ tracking


@pytest.mark.parametrize("backend", ["proxsuite", "daqp", "compiled"])
@pytest.mark.parametrize("shortcut", [True, False])
def test_straight_reference_reproduced_exactly(backend, shortcut):
    dt = 0.02
    mpc = CBFMPC(
        dt=dt,
        u_max=5.0,
        state_lo=(-2, -2),
        state_hi=(8, 8),
        backend=backend,
        options=MPCOptions(shortcut=shortcut, eps=1e-11),
    )
    v = np.array([0.4, 0.3])
    start = np.array([-1.0, -1.0])
    far = ConstantVelocityDiscs([[7.0, 0.0], [0.0, 7.0]], np.zeros((2, 2)), [0.5, 0.4])
    p = start.copy()
    for k in range(150):
        t = k * dt
        pts, us = line_reference(start, v, t, dt)
        res = mpc.solve(p, t, pts, us, far)
        assert res.status is MPCStatus.SOLVED and res.fallback_used == "none"
        np.testing.assert_allclose(res.U, us, atol=1e-8, rtol=0)
        np.testing.assert_allclose(res.X_pred, pts, atol=1e-8, rtol=0)
        p = p + dt * res.u0
        np.testing.assert_allclose(p, start + (t + dt) * v, atol=1e-9, rtol=0)
    assert mpc.stats.solved == 150
    if shortcut:
        assert mpc.stats.qp_solves == 0


def test_linearisation_source_reported():
    dt = 0.02
    mpc = CBFMPC(dt=dt)
    pts, us = line_reference([0, 0], [0.5, 0], 0.0, dt)
    assert mpc.solve([0, 0], 0.0, pts, us).linearised_about == "reference"
    pts, us = line_reference([0, 0], [0.5, 0], dt, dt)
    assert mpc.solve([0.01, 0], dt, pts, us).linearised_about == "previous"
    # A jump in time is not the next step: cold start again.
    assert mpc.solve([0.01, 0], 1.0, pts, us).linearised_about == "reference"


# ------------------------------------------------------------------------------ obstacles


def test_static_obstacle_on_reference_goes_round():
    dt = 0.05
    mpc = CBFMPC(dt=dt, u_max=2.0, gamma=0.1, state_lo=(-2, -2), state_hi=(8, 8))
    c = np.array([2.5, 0.05])
    discs = ConstantVelocityDiscs([c], [[0.0, 0.0]], [0.5])
    P, results, hmins = closed_loop(
        mpc, [0, 0], lambda t: line_reference([0, 0], [0.5, 0], t, dt), discs, 200, dt
    )
    clearance = np.linalg.norm(P - c, axis=1).min() - 0.5
    print(f"static obstacle: min h = {hmins.min():.3e}, min clearance = {clearance:.3e} m")
    assert hmins.min() >= -1e-6
    assert all(r.fallback_used == "none" for r in results)
    assert P[-1, 0] > 4.0  # it went past the disc
    assert mpc.stats.qp_solves > 0  # the barrier was active on the way


def test_moving_obstacle_crossing_is_avoided():
    dt = 0.05
    mpc = CBFMPC(dt=dt, u_max=2.0, gamma=0.1)
    # A disc moving up across the robot's straight path at 0.4 m/s; they would meet at t = 5 s.
    discs = ConstantVelocityDiscs([[2.5, -2.0]], [[0.0, 0.4]], [0.4])
    P, results, hmins = closed_loop(
        mpc, [0, 0], lambda t: line_reference([0, 0], [0.5, 0], t, dt), discs, 200, dt
    )
    pos, _ = discs.state_batch(dt * np.arange(len(P)))
    clearance = (np.linalg.norm(P - pos[:, 0], axis=1) - 0.4).min()
    print(f"moving obstacle: min h = {hmins.min():.3e}, min clearance = {clearance:.3e} m")
    assert hmins.min() >= -1e-6
    assert all(r.status is MPCStatus.SOLVED for r in results)
    assert P[-1, 0] > 3.0  # past the crossing line x = 2.5
    # Without the barrier the robot would have been hit.
    free = dt * np.arange(len(P))[:, None] * np.array([0.5, 0.0])
    assert (np.linalg.norm(free - pos[:, 0], axis=1) - 0.4).min() < 0


def test_predicted_horizon_decay_bound_random():
    """Every predicted state: h(x_k, t_k) >= (1 - gamma)^k h(p0, t0) (the stated guarantee)."""
    rng = np.random.default_rng(1)
    dt, gamma = 0.05, 0.3
    checked = 0
    for _ in range(60):
        mpc = CBFMPC(dt=dt, u_max=2.0, gamma=gamma, options=MPCOptions(shortcut=False))
        M = 4
        centers = rng.uniform(-1.5, 1.5, (M, 2))
        vel = rng.uniform(-0.5, 0.5, (M, 2))
        radii = rng.uniform(0.2, 0.6, M)
        discs = ConstantVelocityDiscs(centers, vel, radii)
        p0 = rng.uniform(-2, 2, 2)
        h0 = h_values(p0, discs, 0.0)
        if h0.min() < 0:
            continue
        ang = rng.uniform(0, 2 * np.pi)
        v = 1.5 * np.array([np.cos(ang), np.sin(ang)])
        for step in range(3):  # also with the shifted previous solution
            t0 = step * dt
            pts, us = line_reference(p0 - t0 * v, v, t0, dt)
            res = mpc.solve(p0, t0, pts, us, discs)
            if res.status is not MPCStatus.SOLVED:
                break
            h0 = h_values(p0, discs, t0)
            for k in range(N + 1):
                hk = h_values(res.X_pred[k], discs, t0 + k * dt)
                assert np.all(hk >= (1 - gamma) ** k * h0 - 1e-7)
            checked += 1
            p0 = res.X_pred[1]
    assert checked > 50


# ------------------------------------------------------------------------------ fallback


def test_infeasible_start_inside_margin_falls_back_to_safety_filter():
    dt = 0.05
    # Start inside the disc's margin (h < 0) with tight bounds: the DCBF asks h to recover by
    # gamma |h0| in one step, impossible with |u_i| <= 0.1.  The filter with a small k is not.
    mpc = CBFMPC(dt=dt, u_max=0.1, gamma=0.5, options=MPCOptions(fallback_k=0.1))
    discs = ConstantVelocityDiscs([[0.0, 0.0]], [[0.0, 0.0]], [1.0])
    p0 = np.array([0.95, 0.0])
    pts, us = line_reference(p0, [-0.1, 0.0], 0.0, dt)
    res = mpc.solve(p0, 0.0, pts, us, discs)
    assert res.status is MPCStatus.INFEASIBLE
    assert res.fallback_used == "safety_filter"
    assert mpc.stats.infeasible == 1 and mpc.stats.fallback_safety_filter == 1
    # The filter's u satisfies its CBF row 2 d.u >= -k h at (p0, t0).
    h0 = h_values(p0, discs, 0.0)[0]
    assert 2 * p0 @ res.u0 >= -0.1 * h0 - 1e-9
    assert np.all(np.abs(res.u0) <= 0.1 + 1e-12)
    np.testing.assert_allclose(res.X_pred[1], p0 + dt * res.u0)
    # The next call starts cold.
    res2 = mpc.solve(p0 + dt * res.u0, dt, *line_reference(p0, [-0.1, 0.0], dt, dt), discs)
    assert res2.linearised_about == "reference"


def test_infeasible_filter_too_recovers_at_full_speed():
    """Inside the disc, with k so large that no bounded input keeps the filter's row, the
    fallback takes the input that violates it least: straight out at the bound (braking
    would hold the robot inside)."""
    dt = 0.05
    mpc = CBFMPC(dt=dt, u_max=0.1, gamma=0.5, options=MPCOptions(fallback_k=10.0))
    discs = ConstantVelocityDiscs([[0.0, 0.0]], [[0.0, 0.0]], [1.0])
    p0 = np.array([0.95, 0.0])
    res = mpc.solve(p0, 0.0, *line_reference(p0, [-0.1, 0.0], 0.0, dt), discs)
    assert res.status is MPCStatus.INFEASIBLE
    assert res.fallback_used == "recover"
    np.testing.assert_allclose(res.u0, [0.1, 0.0], atol=1e-9)
    assert mpc.stats.fallback_recover == 1 and mpc.stats.fallback_brake == 0
    # h grows along the roll-out (braking would keep it at h0 < 0)
    h = [h_values(x, discs, 0.0)[0] for x in res.X_pred]
    assert h[0] < 0 and all(b > a for a, b in zip(h, h[1:], strict=False))


@pytest.mark.parametrize("backend", ["proxsuite", "daqp", "compiled"])
def test_infeasible_found_by_solver_not_only_by_box_test(backend):
    """Two discs squeeze the robot: each row alone is satisfiable, together they are not.

    The robot sits inside both margins (h0 < 0); the left disc asks for u_x >= 0.09, the
    right one for u_x <= -0.09, both within |u_x| <= 0.2, so only the solver can tell.
    """
    dt = 0.05
    mpc = CBFMPC(dt=dt, u_max=0.2, gamma=0.9, backend=backend)
    discs = ConstantVelocityDiscs([[-1.0, 0.0], [1.0, 0.0]], np.zeros((2, 2)), [1.005, 1.005])
    p0 = np.zeros(2)
    res = mpc.solve(p0, 0.0, *line_reference(p0, [0.0, 0.0], 0.0, dt), discs)
    assert res.status is MPCStatus.INFEASIBLE
    assert res.fallback_used in ("safety_filter", "recover")
    assert mpc.stats.qp_solves == 1


# ------------------------------------------------------------------------------ solvers


def random_instance(rng):
    dt = 0.05
    M = int(rng.integers(1, 6))
    centers = rng.uniform(-1.2, 1.2, (M, 2))
    vel = rng.uniform(-0.4, 0.4, (M, 2)) * (rng.random(M) < 0.5)[:, None]
    radii = rng.uniform(0.2, 0.5, M)
    discs = ConstantVelocityDiscs(centers, vel, radii)
    while True:
        p0 = rng.uniform(-1.5, 1.5, 2)
        if h_values(p0, discs, 0.0).min() > 0.01:
            break
    goal = rng.uniform(-1.5, 1.5, 2)
    v = 1.5 * (goal - p0) / max(np.linalg.norm(goal - p0), 1e-9)
    pts = p0[None] + dt * np.arange(N + 1)[:, None] * v[None] + rng.normal(0, 0.02, (N + 1, 2))
    us = np.tile(v, (N, 1)) + rng.normal(0, 0.2, (N, 2))
    return dt, p0, pts, us, discs


def test_proxsuite_and_daqp_agree_on_random_instances():
    rng = np.random.default_rng(7)
    kw = dict(u_max=1.5, gamma=0.4, state_lo=(-1.6, -1.6), state_hi=(1.6, 1.6),
              options=MPCOptions(shortcut=False))
    agree = active = 0
    for _ in range(50):
        dt, p0, pts, us, discs = random_instance(rng)
        a = CBFMPC(dt=dt, backend="proxsuite", **kw).solve(p0, 0.0, pts, us, discs)
        b = CBFMPC(dt=dt, backend="daqp", **kw).solve(p0, 0.0, pts, us, discs)
        assert a.status == b.status
        assert a.n_constraints == b.n_constraints
        if a.status is MPCStatus.SOLVED:
            np.testing.assert_allclose(a.U, b.U, atol=1e-6, rtol=0)
            agree += 1
            active += not np.allclose(a.U, np.clip(us, -1.5, 1.5), atol=1e-6)
    assert agree >= 45
    assert active >= 10  # constraints mattered in a good share of them


def test_compiled_and_daqp_give_the_same_polished_answers():
    """The compiled active-set solver and DAQP on the MPC's own problems: the same status,
    and the same bits once polished (the polish depends only on the active set)."""
    rng = np.random.default_rng(11)
    kw = dict(u_max=1.5, gamma=0.4, state_lo=(-1.6, -1.6), state_hi=(1.6, 1.6),
              options=MPCOptions(shortcut=False))
    solved = 0
    for _ in range(50):
        dt, p0, pts, us, discs = random_instance(rng)
        a = CBFMPC(dt=dt, backend="compiled", **kw).solve(p0, 0.0, pts, us, discs)
        b = CBFMPC(dt=dt, backend="daqp", **kw).solve(p0, 0.0, pts, us, discs)
        assert a.status == b.status and a.fallback_used == b.fallback_used
        np.testing.assert_array_equal(a.U, b.U)
        solved += a.status is MPCStatus.SOLVED and a.solver == "compiled"
    assert solved >= 40


# ------------------------------------------------------------------------------ exclusion


def test_excluded_discs_provably_cannot_matter():
    rng = np.random.default_rng(3)
    excluded_total = 0
    for _ in range(40):
        dt = 0.05
        mpc_kw = dict(dt=dt, u_max=1.0, gamma=0.5, backend="daqp")
        near = ConstantVelocityDiscs(
            rng.uniform(-0.6, 0.6, (2, 2)), rng.uniform(-0.3, 0.3, (2, 2)), [0.2, 0.25]
        )
        far = ConstantVelocityDiscs(
            rng.uniform(-6, 6, (10, 2)), rng.uniform(-0.5, 0.5, (10, 2)), rng.uniform(0.2, 0.6, 10)
        )
        discs = DiscUnion([near, far])
        p0 = rng.uniform(-0.3, 0.3, 2)
        if h_values(p0, discs, 0.0).min() < 0.01:
            continue
        v = rng.normal(0, 1, 2)
        pts, us = line_reference(p0, v, 0.0, dt)
        reduced = CBFMPC(**mpc_kw)
        full = CBFMPC(**mpc_kw, options=FULL)
        r1 = reduced.solve(p0, 0.0, pts, us, discs)
        r2 = full.solve(p0, 0.0, pts, us, discs)
        assert r1.status == r2.status
        if r1.status is MPCStatus.SOLVED:
            np.testing.assert_allclose(r1.U, r2.U, atol=1e-9, rtol=0)
        assert r2.n_constraints == N * len(discs.radii)
        # The rows of the excluded discs hold at every vertex of the input box, hence
        # (being linear) for every admissible input.
        times = dt * np.arange(N + 1)
        C = np.swapaxes(discs.state_batch(times)[0], 0, 1)
        mask = reduced.far_mask(p0, C, discs.radii)
        excluded_total += int(mask.sum())
        if mask.any():
            Xbar = reduced.rollout(p0, np.clip(us, -1.0, 1.0))
            A, b = reduced.linearised_rows(p0, C[mask], discs.radii[mask], Xbar)
            vertices = np.array(list(itertools.product([-1.0, 1.0], repeat=2 * N)))
            assert np.all(vertices @ A.T >= b - 1e-12)
    assert excluded_total > 100


def test_reach_only_exclusion_would_be_wrong():
    """A disc beyond reach can still shape the solution through the DCBF decay condition."""
    dt, u_max, gamma, R = 0.05, 2.0, 0.05, 0.5
    mpc = CBFMPC(dt=dt, u_max=u_max, gamma=gamma)
    reach = N * dt * u_max * np.sqrt(2)
    c = np.array([R + reach + 0.2, 0.0])  # distance minus radius > reach (static disc)
    discs = ConstantVelocityDiscs([c], [[0.0, 0.0]], [R])
    p0 = np.zeros(2)
    pts, us = line_reference(p0, [u_max, 0.0], 0.0, dt)
    C = np.swapaxes(discs.state_batch(dt * np.arange(N + 1))[0], 0, 1)
    assert not mpc.far_mask(p0, C, discs.radii)[0]
    with_disc = mpc.solve(p0, 0.0, pts, us, discs)
    without = CBFMPC(dt=dt, u_max=u_max, gamma=gamma).solve(p0, 0.0, pts, us, None)
    assert with_disc.status is MPCStatus.SOLVED
    assert np.abs(with_disc.U - without.U).max() > 1e-2


# ------------------------------------------------------------------------------ bounds


def test_state_bounds_respected():
    dt = 0.05
    lo, hi = np.array([-2.0, -2.0]), np.array([1.0, 8.0])
    mpc = CBFMPC(dt=dt, u_max=2.0, state_lo=lo, state_hi=hi)
    # The reference runs straight through the x <= 1 wall.
    p = np.array([0.0, 0.0])
    bound_rows = 0
    for k in range(80):
        t = k * dt
        res = mpc.solve(p, t, *line_reference([0, 0], [1.0, 0.2], t, dt), None)
        assert res.status is MPCStatus.SOLVED
        assert np.all(res.X_pred >= lo - 1e-9) and np.all(res.X_pred <= hi + 1e-9)
        assert np.all(np.abs(res.U) <= 2.0 + 1e-9)
        bound_rows = max(bound_rows, res.n_constraints)
        p = p + dt * res.u0
    assert p[0] == pytest.approx(hi[0], abs=1e-6)  # pressed against the wall
    assert bound_rows > 0


def test_input_bounds_respected():
    dt = 0.05
    mpc = CBFMPC(dt=dt, u_max=(0.3, 0.5))
    res = mpc.solve([0, 0], 0.0, *line_reference([0, 0], [2.0, -2.0], 0.0, dt), None)
    assert res.status is MPCStatus.SOLVED and res.solver != "unconstrained"
    assert np.all(np.abs(res.U) <= np.array([0.3, 0.5]) + 1e-9)


# ------------------------------------------------------------------------------ robots


def test_predicted_discs_and_horizon_discs():
    pos = np.array([[1.0, 2.0], [3.0, 4.0]])
    vel = np.array([[0.5, 0.0], [0.0, -1.0]])
    d = predicted_discs(pos, vel, [0.2, 0.2], t0=10.0)
    p, v = d.state_batch(np.array([10.0, 11.0]))
    np.testing.assert_allclose(p[0], pos)
    np.testing.assert_allclose(p[1], pos + vel)
    np.testing.assert_allclose(v[0], vel)

    X = np.array([[[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.3, 0.0]]])
    hd = horizon_discs(5.0, X, 0.1, [0.2])
    p, _ = hd.state_batch(np.array([5.0, 5.25, 5.4]))
    np.testing.assert_allclose(p[:, 0], [[0.0, 0.0], [0.25, 0.0], [0.4, 0.0]], atol=1e-12)


def test_two_robots_swap_without_collision():
    """Each robot sees the other by constant-velocity prediction (last applied input).

    Safety here holds only relative to the prediction: the other robot's actual step
    differs from it by dt |u_new - u_old|.  With gamma = 0.1 this run keeps clear; with
    gamma = 0.2 the same run dips 6 mm into the sum of the radii (see the module docs).
    """
    dt, r = 0.05, 0.15
    starts = np.array([[0.0, 0.0], [3.0, 0.05]])
    goals = np.array([[3.0, 0.0], [0.0, 0.05]])
    mpcs = [CBFMPC(dt=dt, u_max=1.0, gamma=0.1) for _ in range(2)]
    P = starts.copy()
    V = np.zeros((2, 2))
    dmin = np.inf
    for k in range(160):
        t = k * dt
        U = np.zeros((2, 2))
        for i in range(2):
            j = 1 - i
            others = predicted_discs(P[j : j + 1], V[j : j + 1], [2 * r], t0=t)
            d = goals[i] - P[i]
            v = 0.5 * d / max(np.linalg.norm(d), 0.5)  # slow down near the goal
            pts = P[i][None] + dt * np.arange(N + 1)[:, None] * v[None]
            res = mpcs[i].solve(P[i], t, pts, np.tile(v, (N, 1)), others)
            assert res.fallback_used == "none"
            U[i] = res.u0
        P = P + dt * U
        V = U
        dmin = min(dmin, np.linalg.norm(P[0] - P[1]))
    print(f"two robots: min centre distance {dmin:.4f} m (sum of radii {2 * r} m)")
    assert dmin > 2 * r
    assert np.linalg.norm(P - goals, axis=1).max() < 0.3


# ------------------------------------------------------------------------------ inputs


def test_bad_inputs_rejected():
    with pytest.raises(ValueError):
        CBFMPC(dt=0.0)
    with pytest.raises(ValueError):
        CBFMPC(gamma=0.0)
    with pytest.raises(ValueError):
        CBFMPC(state_lo=(0, 0))
    with pytest.raises(ValueError):
        CBFMPC(Q=0.0, R=0.0)
    with pytest.raises(ValueError):
        CBFMPC(Q=-1.0)
    mpc = CBFMPC()
    with pytest.raises(ValueError):
        mpc.solve([0, 0], 0.0, np.zeros((N, 2)), np.zeros((N, 2)))
    with pytest.raises(ValueError):
        mpc.solve([0, np.nan], 0.0, np.zeros((N + 1, 2)), np.zeros((N, 2)))


def test_all_far_solution_equals_the_unreduced_one():
    """When far_mask excludes every disc, the solution equals the one without exclusion,
    shortcut or row dropping (moving discs, state bounds)."""
    rng = np.random.default_rng(21)
    dt = 0.02
    kw = dict(dt=dt, horizon=N, u_max=0.5, gamma=0.1,
              state_lo=np.array([-2.0, -2.0]), state_hi=np.array([8.0, 8.0]))
    n_far = n_not = 0
    for _ in range(400):
        m = int(rng.integers(1, 12))
        discs = DiscUnion([
            ConstantVelocityDiscs(rng.uniform(-2, 8, (m, 2)), rng.uniform(-0.6, 0.6, (m, 2)),
                                  rng.uniform(0.2, 0.7, m)),
            ConstantVelocityDiscs(rng.uniform(-2, 8, (2, 2)), rng.uniform(-0.6, 0.6, (2, 2)),
                                  np.full(2, 0.45)),
        ])
        t0 = float(rng.uniform(0, 20))
        p0 = rng.uniform(-2.5, 8.5, 2)
        mpc = CBFMPC(**kw)
        times = t0 + dt * np.arange(N + 1)
        C = np.swapaxes(discs.state_batch(times)[0], 0, 1)
        if mpc.far_mask(p0, C, discs.radii).all():
            n_far += 1
            if h_values(p0, discs, t0).min() > 0 and np.all((p0 > -2) & (p0 < 8)):
                pts, us = line_reference(p0, rng.normal(0, 0.3, 2), t0, dt)
                r1 = mpc.solve(p0, t0, pts, us, discs)
                full = CBFMPC(**kw, options=FULL)
                r2 = full.solve(p0, t0, pts, us, discs)
                assert r1.status == r2.status
                if r1.status is MPCStatus.SOLVED:
                    np.testing.assert_allclose(r1.U, r2.U, atol=1e-8, rtol=0)
        else:
            n_not += 1
    assert n_far >= 100 and n_not >= 20, (n_far, n_not)

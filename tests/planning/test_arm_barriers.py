"""Capsule-sphere barriers (planning/arm/barriers.py).

Properties checked:
- the batched kinematics equals ArmKinematics (endpoints and Jacobians) on random q;
- the barrier gradient equals central finite differences of h, for both arms and for the
  Baxter 4-DoF subset (other joints held), and the active rows are exactly
  ``grad_h . u >= -k h``;
- activation follows paper §7.3 on the surface clearance: delta_1 when the centre
  projects inside the segment, delta_2 when it projects beyond an end; inactive rows
  are exactly ``A = 0``, ``b = -1e30`` and never bind in the safety filter;
- the capsule distance equals a brute-force minimum over points sampled on the segment.
"""

from __future__ import annotations

import numpy as np
import pytest

from cbfrrt.planning.arm.barriers import (
    INACTIVE_B,
    BatchedCapsuleKinematics,
    CapsuleSphereBarrier,
    capsule_clearances,
    min_capsule_clearance,
    segment_closest,
)
from cbfrrt.planning.cbf.safety_filter import QPStatus, SafetyFilter
from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim.arm.model import load_arm
from tests.helpers import spheres_near

BAXTER_4DOF = [0, 1, 2, 3]  # s0 s1 e0 e1


@pytest.fixture(scope="module")
def arms():
    return {name: load_arm(name) for name in ("two-link-arm", "baxter")}




def _random_q(arm, rng, n):
    return rng.uniform(arm.lower, arm.upper, size=(n, arm.nq))


@pytest.mark.parametrize("name", ["two-link-arm", "baxter"])
def test_batched_kinematics_matches_arm_kinematics(arms, name):
    arm = arms[name]
    kin = arm.kinematics()
    bk = BatchedCapsuleKinematics(kin)
    Q = _random_q(arm, np.random.default_rng(1), 30)
    P, J = bk.forward(Q)
    for k, q in enumerate(Q):
        p0, p1, J0, J1 = kin.segments_and_jacobians(q)
        np.testing.assert_allclose(P[k, :, 0], p0, atol=1e-12)
        np.testing.assert_allclose(P[k, :, 1], p1, atol=1e-12)
        np.testing.assert_allclose(J[k, :, 0], J0, atol=1e-12)
        np.testing.assert_allclose(J[k, :, 1], J1, atol=1e-12)


def _fd_grad(bar, X, eps=1e-6):
    G = np.zeros((len(X), bar.n_rows, bar.n_u))
    for i in range(bar.n_u):
        dx = np.zeros(bar.n_u)
        dx[i] = eps
        G[:, :, i] = (bar.values_batch(X + dx) - bar.values_batch(X - dx)) / (2 * eps)
    return G


@pytest.mark.parametrize(
    "name,dofs", [("two-link-arm", None), ("baxter", None), ("baxter", BAXTER_4DOF)]
)
def test_gradient_matches_finite_differences(arms, name, dofs):
    arm = arms[name]
    rng = np.random.default_rng(2)
    q_fixed = rng.uniform(arm.lower, arm.upper)
    bar = CapsuleSphereBarrier(arm.kinematics(), spheres_near(arm, rng, n=4), k=2.0,
                               delta_1=1e3, delta_2=1e3, active_dofs=dofs, q_fixed=q_fixed)
    cols = list(range(arm.nq)) if dofs is None else dofs
    X = _random_q(arm, rng, 40)[:, cols]
    G = bar.grad_batch(X)
    scale = np.abs(G).max()
    np.testing.assert_allclose(G, _fd_grad(bar, X), atol=1e-6 * max(1.0, scale))
    # All rows active (huge thresholds): rows are exactly grad . u >= -k h.
    A, b = bar.rows_batch(X)
    np.testing.assert_array_equal(A, G)
    np.testing.assert_allclose(b, -2.0 * bar.values_batch(X), rtol=1e-14)
    # h_dot along an input equals the directional finite difference.
    u = rng.normal(size=bar.n_u)
    x = X[0]
    fd = (bar.values(x + 1e-6 * u, 0) - bar.values(x - 1e-6 * u, 0)) / 2e-6
    np.testing.assert_allclose(bar.h_dot(x, 0.0, u), fd, atol=1e-6 * max(1.0, scale))


def test_subset_rows_are_columns_of_full_rows(arms):
    arm = arms["baxter"]
    rng = np.random.default_rng(3)
    spheres = spheres_near(arm, rng, n=4)
    Q = _random_q(arm, rng, 10)
    full = CapsuleSphereBarrier(arm.kinematics(), spheres, 2.0, 1e3, 1e3)
    for q in Q:
        sub = CapsuleSphereBarrier(arm.kinematics(), spheres, 2.0, 1e3, 1e3,
                                   active_dofs=BAXTER_4DOF, q_fixed=q)
        A_f, b_f = full.rows(q, 0.0)
        A_s, b_s = sub.rows(q[BAXTER_4DOF], 0.0)
        np.testing.assert_allclose(A_s, A_f[:, BAXTER_4DOF], atol=1e-13)
        np.testing.assert_allclose(b_s, b_f, rtol=1e-13)
        np.testing.assert_array_equal(sub.full_q(q[None, BAXTER_4DOF])[0], q)


def test_subset_requires_q_fixed(arms):
    with pytest.raises(ValueError, match="q_fixed"):
        CapsuleSphereBarrier(arms["baxter"].kinematics(), [], 2.0, 1.0, 0.5, active_dofs=[0, 1])


# --------------------------------------------------------------------------- activation
# Two-link arm at q = (0, 0): link 1 is the segment (0,0,0)-(3,0,0), link 2 (3,0,0)-(6,0,0),
# both of radius 0.3.


def _planar_barrier(arms, spheres, delta_1, delta_2):
    return CapsuleSphereBarrier(arms["two-link-arm"].kinematics(), spheres, 2.0, delta_1, delta_2)


@pytest.mark.parametrize("gap,active", [(0.9, True), (1.1, False)])
def test_case1_inside_projection_uses_delta_1(arms, gap, active):
    r = 0.5
    sph = Sphere([1.5, 0.3 + r + gap, 0.0], r)  # above link 1's middle: 0 < s* < 1
    bar = _planar_barrier(arms, [sph], delta_1=1.0, delta_2=0.01)
    x = np.zeros(2)
    np.testing.assert_allclose(bar.clearance_batch(x[None])[0, 0], gap, atol=1e-12)
    # Link 1 row: case 1, threshold delta_1 (delta_2 would switch it off at any gap here).
    assert bool(bar.active_batch(x[None])[0, 0]) is active


@pytest.mark.parametrize("gap,active", [(0.4, True), (0.6, False)])
def test_case2_outside_projection_uses_delta_2(arms, gap, active):
    r = 0.5
    sph = Sphere([-(0.3 + r + gap), 0.0, 0.0], r)  # behind the base: s* < 0 for both links
    bar = _planar_barrier(arms, [sph], delta_1=10.0, delta_2=0.5)
    x = np.zeros(2)
    # The distance is to the segment END (capsule cap), not to the infinite axis line
    # (which passes through the centre: axis distance 0).
    np.testing.assert_allclose(bar.clearance_batch(x[None])[0, 0], gap, atol=1e-12)
    assert bool(bar.active_batch(x[None])[0, 0]) is active
    assert not bar.active_batch(x[None])[0, 1]  # link 2: 3.4+ m beyond its near end


def test_inactive_rows_are_excluded_exactly(arms):
    near = Sphere([1.5, -1.0, 0.0], 0.5)  # link 1: inside projection, clearance 0.2
    far = Sphere([7.5, 1.0, 0.0], 0.5)  # beyond link 2's tip: clearance 1.0 > delta_2
    bar = _planar_barrier(arms, [near, far], delta_1=5.0, delta_2=0.5)
    # rows: link1|near, link1|far, link2|near, link2|far
    X = np.array([[0.0, 0.0], [0.05, -0.1]])
    A, b = bar.rows_batch(X)
    act = bar.active_batch(X)
    np.testing.assert_array_equal(act, [[True, False, False, False]] * 2)
    G, h = bar.grad_batch(X), bar.values_batch(X)
    np.testing.assert_array_equal(A[act], G[act])
    np.testing.assert_array_equal(b[act], (-2.0 * h)[act])
    assert np.all(A[~act] == 0.0) and np.all(b[~act] == INACTIVE_B)
    # An input that would violate the far row if it were active passes the filter
    # untouched (the near row does not bind for it).
    g_far = G[0, 3]
    assert np.linalg.norm(g_far) > 1.0
    u = -3.0 * g_far / np.linalg.norm(g_far)
    assert g_far @ u < -2.0 * h[0, 3]  # would violate grad.u >= -k h
    assert A[0, 0] @ u >= b[0, 0]
    filt = SafetyFilter(-5 * np.ones(2), 5 * np.ones(2))
    res = filt.solve(u, A[0], b[0])
    assert res.status is QPStatus.SKIPPED
    np.testing.assert_array_equal(res.u, u)


def test_rows_switch_on_only_while_h_positive(arms):
    """Along a sweep into a sphere, every state with clearance < min(delta) is active."""
    sph = Sphere([4.5, 2.0, 0.0], 1.0)
    bar = _planar_barrier(arms, [sph], delta_1=5.0, delta_2=0.5)
    X = np.stack([np.linspace(0.0, 1.0, 400), np.zeros(400)], axis=1)
    g = bar.clearance_batch(X)
    act = bar.active_batch(X)
    assert np.all(act[g < 0.5])


# --------------------------------------------------------------------------- distance
def test_capsule_distance_matches_brute_force_sampling():
    rng = np.random.default_rng(4)
    K, L, S = 8, 3, 5
    P = rng.normal(size=(K, L, 2, 3))
    C = rng.normal(size=(S, 3)) * 1.5
    _, _, d = segment_closest(P, C)
    dist = np.linalg.norm(d, axis=-1)
    t = np.linspace(0.0, 1.0, 10001)
    pts = P[:, :, None, 0] + t[None, None, :, None] * (P[:, :, None, 1] - P[:, :, None, 0])
    brute = np.linalg.norm(pts[:, :, None] - C[None, None, :, None], axis=-1).min(axis=-1)
    lengths = np.linalg.norm(P[:, :, 1] - P[:, :, 0], axis=-1)
    # Sampling error <= half the spacing.
    assert np.all(dist <= brute + 1e-12)
    assert np.all(brute - dist <= 0.5 * lengths[:, :, None] / 10000 + 1e-12)
    # Both kinds of closest point occur: interior projections and segment ends.
    s_raw, _, _ = segment_closest(P, C)
    inside = (s_raw > 0) & (s_raw < 1)
    assert inside.any() and (~inside).any()


def test_clearance_helpers_agree(arms):
    rng = np.random.default_rng(5)
    for arm in arms.values():
        spheres = spheres_near(arm, rng, n=4)
        bar = CapsuleSphereBarrier(arm.kinematics(), spheres, 2.0, 5.0, 0.5)
        for q in _random_q(arm, rng, 5):
            g = capsule_clearances(arm.kinematics(), spheres, q)
            np.testing.assert_allclose(bar.clearance_batch(q[None])[0], g.ravel(), atol=1e-12)
            assert min_capsule_clearance(arm.kinematics(), spheres, q) == pytest.approx(g.min())
    assert min_capsule_clearance(arms["baxter"].kinematics(), [], np.zeros(7)) == np.inf


def test_margin_shifts_h_not_clearance(arms):
    sph = Sphere([1.5, 1.5, 0.0], 0.5)
    kin = arms["two-link-arm"].kinematics()
    a = CapsuleSphereBarrier(kin, [sph], 2.0, 5.0, 0.5)
    b = CapsuleSphereBarrier(kin, [sph], 2.0, 5.0, 0.5, margin=0.1)
    x = np.zeros((1, 2))
    np.testing.assert_allclose(a.clearance_batch(x), b.clearance_batch(x))
    # h = |d|^2 - (R + r + margin)^2 with |d| = 1.5
    np.testing.assert_allclose(b.values_batch(x)[0, 0], 1.5**2 - 0.9**2)

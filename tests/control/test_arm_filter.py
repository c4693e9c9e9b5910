"""The arm's closed-loop CBF-QP filter (control/arm/): the compiled step against the numpy
reference (degenerate input too), the rows against Pinocchio's Jacobians and against
finite differences of ``h(q, c)`` along a joint velocity and a sphere velocity, the
velocity estimate, the bounds and the fallback of an infeasible step."""

from __future__ import annotations

import numpy as np
import pytest

from cbfrrt.control.arm.filter import ArmCBFFilter, ArmFilterConfig
from cbfrrt.planning.arm.barriers import segment_closest
from cbfrrt.sim.arm.model import robot_model

DT = 0.02
CFG = ArmFilterConfig(k=2.0, margin=0.01, kp=3.0, u_max=1.5, a_max=5.0, dt=DT)
CENTRES = np.array([[0.914, -0.532, 1.13], [0.70, -0.55, 1.55], [0.60, -0.95, 0.95]])
RADII = [0.1, 0.08, 0.08]
START = np.array([0.8, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0])


def _near_centres():
    """One sphere 3 cm off each link at ``START`` (so that the rows bite)."""
    kin = robot_model("baxter").kinematics()
    p0, p1 = kin.segments(START)
    out = []
    for j, r in enumerate(RADII):
        e = p1[j] - p0[j]
        n = np.cross(e, [0.0, 0.0, 1.0])
        n /= np.linalg.norm(n)
        out.append(p0[j] + 0.6 * e + (kin.radii[j] + r + CFG.margin + 0.03) * n)
    return np.array(out)


def _filters(dofs=tuple(range(7)), radii=RADII, cfg=CFG):
    arm = robot_model("baxter")
    dofs = np.array(dofs)
    return [ArmCBFFilter(arm.kinematics(), radii, arm.lower[dofs], arm.upper[dofs], dofs,
                         START, cfg, compiled=c, backend="daqp") for c in (True, False)]


def _h(kin, q, centres, radii, margin):
    """Every capsule-sphere ``h`` from Pinocchio's segments (capsule-major)."""
    p0, p1 = kin.segments(q)
    _, _, d = segment_closest(np.stack([p0, p1], axis=1)[None], centres)
    r = np.asarray(kin.radii)[:, None] + np.asarray(radii)[None, :] + margin
    return (np.einsum("lsa,lsa->ls", d[0], d[0]) - r ** 2).reshape(-1)


@pytest.mark.parametrize("dofs", [tuple(range(7)), (0, 1, 2, 3)])
def test_compiled_step_matches_the_numpy_reference(dofs):
    """Same commands and statuses along a closed loop among moving spheres, with random
    references (many steps active, some left to the solver)."""
    comp, ref = _filters(dofs)
    near = _near_centres()
    rng = np.random.default_rng(3)
    q = START.copy()
    n = len(dofs)
    g = np.zeros(n)
    for k in range(300):
        t = DT * k
        c = near + 0.05 * np.sin(2.0 * t) * np.array([1.0, 0.5, 0.0])
        q_ref = q[list(dofs)] + rng.normal(0, 0.1, n)
        v_ref = -g / max(np.linalg.norm(g), 1e-9) + rng.normal(0, 0.3, n)  # into the spheres
        u1 = comp.step(t, q, c, q_ref, v_ref)
        u2 = ref.step(t, q, c, q_ref, v_ref)
        np.testing.assert_allclose(u1, u2, rtol=0, atol=1e-9)
        np.testing.assert_allclose(comp.h, ref.h, rtol=0, atol=1e-12)
        q[list(dofs)] += DT * u1
        g = comp.work.A[: 3 * len(RADII)].sum(axis=0)
    assert comp.stats.status == ref.stats.status
    assert comp.stats.solver_calls == ref.stats.solver_calls
    assert comp.stats.active > 30 and comp.stats.solver_calls > 0, comp.stats.as_dict()


def test_degenerate_input_matches_the_reference():
    """A sphere centred on a capsule axis (``d = 0``: a zero row with ``h < 0``), a sphere
    inside another arm link and one far away: infeasible steps, answered by the
    least-violating command within the bounds, the same in both."""
    arm = robot_model("baxter")
    kin = arm.kinematics()
    p0, p1 = kin.segments(START)
    centres = np.array([0.5 * (p0[1] + p1[1]), p0[2] + 0.3 * (p1[2] - p0[2]) + [0.0, 0.05, 0.0],
                        [5.0, 5.0, 5.0]])
    comp, ref = _filters()
    v_ref = np.full(7, 0.5)
    for k in range(3):
        u1 = comp.step(DT * k, START, centres, START, v_ref)
        u2 = ref.step(DT * k, START, centres, START, v_ref)
        np.testing.assert_allclose(u1, u2, rtol=0, atol=1e-9)
        assert np.all(np.abs(u1) <= CFG.a_max * DT * (k + 1) + 1e-12)
    assert comp.stats.status == ref.stats.status == [2, 2, 2]
    assert comp.stats.infeasible == 3 and comp.stats.recovered == ref.stats.recovered


def test_capsule_rows_use_pinocchio_jacobians():
    """Row ``j S + i`` is ``2 d^T ((1 - s) J0 + s J1)`` with Pinocchio's world Jacobians of
    the capsule's endpoints (``ArmKinematics``), at random configurations."""
    arm = robot_model("baxter")
    kin = arm.kinematics()
    comp, _ = _filters()
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.uniform(arm.lower, arm.upper)
        comp.step(0.0, q, CENTRES, q, np.zeros(7))
        p0, p1, J0, J1 = kin.segments_and_jacobians(q)
        e = p1 - p0
        s = np.clip(np.einsum("lsa,la->ls", CENTRES[None] - p0[:, None], e)
                    / np.einsum("la,la->l", e, e)[:, None], 0.0, 1.0)
        d = p0[:, None] + s[..., None] * e[:, None] - CENTRES[None]
        Jbar = (1 - s)[..., None, None] * J0[:, None] + s[..., None, None] * J1[:, None]
        A = 2.0 * np.einsum("lsa,lsan->lsn", d, Jbar).reshape(-1, 7)
        np.testing.assert_allclose(comp.work.A[: len(A)], A, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("compiled", [True, False])
def test_rows_match_finite_differences_with_moving_spheres(compiled):
    """Along ``q' = u`` and ``c' = v``: ``dh/dt = A u - 2 d . v``, and the row's right-hand
    side is ``b = -k h + 2 d . v``, so ``dh/dt = A u - (b + k h)`` (central differences of
    Pinocchio's ``h``)."""
    arm = robot_model("baxter")
    kin = arm.kinematics()
    f = _filters()[0 if compiled else 1]
    rng = np.random.default_rng(7)
    nc = 3 * len(RADII)
    for trial in range(10):
        q = rng.uniform(arm.lower, arm.upper)
        c0 = CENTRES + rng.normal(0, 0.1, CENTRES.shape)
        v = rng.normal(0, 0.5, CENTRES.shape)
        u = rng.normal(0, 1.0, 7)
        t0 = 10.0 * trial
        f.step(t0 - DT, q, c0 - DT * v, q, np.zeros(7))  # the estimate: v exactly
        f.step(t0, q, c0, q, np.zeros(7))
        np.testing.assert_allclose(f.velocities, v, rtol=1e-9, atol=1e-12)
        A, b = f.work.A[:nc], f.work.b[:nc]
        h = f.h[:nc]
        eps = 1e-6
        fd = (_h(kin, q + eps * u, c0 + eps * v, RADII, CFG.margin)
              - _h(kin, q - eps * u, c0 - eps * v, RADII, CFG.margin)) / (2 * eps)
        np.testing.assert_allclose(A @ u - (b + CFG.k * h), fd, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(h, _h(kin, q, c0, RADII, CFG.margin), atol=1e-12)


def test_joint_limit_rows_and_bounds():
    """The joint-limit rows are ``+-u >= -k h``; every command stays within the velocity
    bound and within ``a_max dt`` of the previous one."""
    arm = robot_model("baxter")
    comp, _ = _filters()
    nc = 3 * len(RADII)
    rng = np.random.default_rng(5)
    prev = np.zeros(7)
    for k in range(200):
        q = rng.uniform(arm.lower, arm.upper)
        u = comp.step(DT * k, q, CENTRES, q + rng.normal(0, 1, 7), rng.normal(0, 3, 7))
        A, b, h = comp.work.A[nc: nc + 14], comp.work.b[nc: nc + 14], comp.h[nc: nc + 14]
        np.testing.assert_array_equal(A, np.vstack([np.eye(7), -np.eye(7)]))
        np.testing.assert_allclose(h, np.concatenate([q - arm.lower, arm.upper - q]))
        np.testing.assert_allclose(b, -CFG.k * h)
        assert np.all(np.abs(u) <= CFG.u_max + 1e-12)
        assert np.all(np.abs(u - prev) <= CFG.a_max * DT + 1e-9)
        prev = u


def test_velocity_estimate_is_the_backward_difference():
    comp, ref = _filters()
    for f in (comp, ref):
        f.step(0.0, START, CENTRES, START, np.zeros(7))
        np.testing.assert_array_equal(f.velocities, 0.0)  # first measurement: none
        f.step(0.5, START, CENTRES + [0.1, -0.2, 0.05], START, np.zeros(7))
        np.testing.assert_allclose(f.velocities, np.tile([0.2, -0.4, 0.1], (3, 1)))


def test_reference_kept_when_nothing_is_near():
    """Far spheres, a reference inside the bounds: the command is the reference."""
    comp, ref = _filters(radii=[0.05])
    far = np.array([[5.0, 5.0, 5.0]])
    for f in (comp, ref):
        q_ref = START + 0.01
        u = f.step(0.0, START, far, q_ref, np.full(7, 0.02))
        np.testing.assert_allclose(u, 0.02 + CFG.kp * 0.01)
        assert f.stats.status == [0] and f.stats.active == 0


def test_apply_is_the_cbf_filter_interface():
    """``apply(t, state, u_ref, barrier)`` (the project's one filter interface): the step
    with the reference velocity ``u_ref`` among the barrier's measured centres."""
    from cbfrrt.planning.arm.barriers import CapsuleSphereBarrier
    from cbfrrt.planning.cbf.safety_filter import CBFFilter
    from cbfrrt.planning.geometry import Sphere

    comp, ref = _filters()
    assert isinstance(comp, CBFFilter)
    near = _near_centres()
    bar = CapsuleSphereBarrier(robot_model("baxter").kinematics(),
                               [Sphere(c, r) for c, r in zip(near, RADII, strict=True)],
                               CFG.k, 1.0, 1.0)
    u_ref = np.full(7, 0.05)
    u, status = comp.apply(0.0, START, u_ref, bar)
    np.testing.assert_allclose(u, ref.step(0.0, START, near, START, u_ref), atol=1e-12)
    assert status is comp.last_status

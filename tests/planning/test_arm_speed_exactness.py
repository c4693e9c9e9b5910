"""The compiled arm rows (``cbfrrt.planning.arm.edge_kernel.arm_rows`` and ``arm_rows_at``)
against the numpy barrier and the two kinematics libraries.

The kernel's forward kinematics is built from the Pinocchio model at load time
(:meth:`CapsuleSphereBarrier.kernel_data`: joint placements, axes, parents; no
hand-typed numbers).  Checked on random configurations, for the two-link arm, the
7-joint Baxter arm and its 4-joint subset:

- capsule endpoints equal ``pinocchio.forwardKinematics`` and MuJoCo's capsule geoms
  (1e-9);
- the activation pattern equals ``rows_batch``'s, inactive rows are exactly ``A = 0``,
  ``b = INACTIVE_B``, active rows agree to ``1e-12`` relative (measured: ~1e-15; only
  the summation order differs), and the joint-limit rows equal ``BoxBarrier``'s bit for
  bit.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from cbfrrt.planning.arm.barriers import INACTIVE_B, CapsuleSphereBarrier
from cbfrrt.planning.arm.edge_kernel import arm_rows, arm_rows_at
from cbfrrt.planning.arm.kinematics import find_frame
from cbfrrt.planning.cbf.barriers import BoxBarrier
from cbfrrt.planning.geometry import Sphere
from cbfrrt.sim.arm.model import load_arm
from tests.helpers import spheres_near

BAXTER_4DOF = [0, 1, 2, 3]
TOL = 1e-12


@pytest.fixture(scope="module")
def arms():
    return {name: load_arm(name) for name in ("two-link-arm", "baxter")}


def _kernel_rows(bar, box, x, t=0.0):
    caps, n_u = bar.kernel_data(), bar.n_u
    m_max = bar.n_rows + 2 * n_u
    assert caps.n_rows == bar.n_rows
    A, b = np.zeros((m_max, n_u)), np.zeros(m_max)
    hb = np.zeros(m_max)
    m = (arm_rows(np.asarray(x, float), caps, box.kernel_data(), A, b, hb) if t == 0.0
         else arm_rows_at(np.asarray(x, float), t, caps, box.kernel_data(), A, b, hb))
    assert m == m_max
    pts = caps.pts
    # every row's h, active or not, is the barrier's value
    h = np.concatenate([bar.values_batch(np.asarray(x, float)[None], np.array([t]))[0],
                        box.values_batch(np.asarray(x, float)[None], None)[0]])
    np.testing.assert_array_less(np.abs(hb - h) / (1.0 + np.abs(h)), TOL)
    return A, b, pts


def _check(bar, box, X):
    A, b = bar.rows_batch(X)
    Ab, bb = box.rows_batch(X, None)
    n_active = 0
    L = bar.n_rows
    for x, Ak, bk, Abk, bbk in zip(X, A, b, Ab, bb, strict=True):
        A2, b2, _ = _kernel_rows(bar, box, x)
        inactive = bk == INACTIVE_B
        np.testing.assert_array_equal(b2[:L] == INACTIVE_B, inactive)
        assert np.all(A2[:L][inactive] == 0.0) and np.all(Ak[inactive] == 0.0)
        np.testing.assert_array_less(np.abs(A2[:L] - Ak) / (1.0 + np.abs(Ak)), TOL)
        np.testing.assert_array_less(np.abs(b2[:L] - bk) / (1.0 + np.abs(bk)), TOL)
        np.testing.assert_array_equal(A2[L:], Abk)
        np.testing.assert_array_equal(b2[L:], bbk)
        n_active += int((~inactive).sum())
    return n_active, b.size


@pytest.mark.parametrize(("name", "dofs"), [("two-link-arm", None), ("baxter", None),
                                            ("baxter", BAXTER_4DOF)])
def test_kernel_rows_match_rows_batch(arms, name, dofs):
    arm = arms[name]
    rng = np.random.default_rng(7)
    n_active = total = 0
    for _ in range(12):
        q_fixed = rng.uniform(arm.lower, arm.upper)
        bar = CapsuleSphereBarrier(
            arm.kinematics(), spheres_near(arm, rng, n=5), k=rng.uniform(0.5, 3.0),
            delta_1=rng.uniform(0.1, 3.0), delta_2=rng.uniform(0.05, 1.0),
            active_dofs=dofs, q_fixed=q_fixed, margin=rng.choice([0.0, 0.01]),
        )
        cols = list(range(arm.nq)) if dofs is None else dofs
        box = BoxBarrier(arm.lower[cols], arm.upper[cols], rng.uniform(0.5, 3.0))
        X = rng.uniform(arm.lower, arm.upper, size=(30, arm.nq))[:, cols]
        a, t = _check(bar, box, X)
        n_active, total = n_active + a, total + t
    assert 0 < n_active < total  # both kinds of rows were exercised


def test_kernel_rows_degenerate(arms):
    """A centre exactly on a link axis: d = 0, zero gradient, h < 0, active."""
    arm = arms["two-link-arm"]
    kin = arm.kinematics()
    q = np.array([0.3, -0.7])
    p0, p1 = kin.segments(q)
    bar = CapsuleSphereBarrier(kin, [Sphere(0.5 * (p0[1] + p1[1]), 0.2)], 2.0, 1.0, 0.5)
    _check(bar, BoxBarrier(arm.lower, arm.upper, 2.0), q[None])


@pytest.mark.parametrize("name", ["two-link-arm", "baxter"])
def test_kernel_kinematics_match_pinocchio_and_mujoco(arms, name):
    arm = arms[name]
    kin = arm.kinematics()
    pm, m = arm.pin_model, arm.mj_model
    pd, d = pm.createData(), mujoco.MjData(m)
    bar = CapsuleSphereBarrier(kin, [Sphere(np.array([5.0, 5.0, 5.0]), 0.1)], 1.0, 0.1, 0.1)
    box = BoxBarrier(arm.lower, arm.upper, 1.0)
    rng = np.random.default_rng(11)
    for q in rng.uniform(arm.lower, arm.upper, size=(40, arm.nq)):
        _, _, pts = _kernel_rows(bar, box, q)
        pin.forwardKinematics(pm, pd, q)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        for i, cap in enumerate(arm.capsules):
            frame = find_frame(pm, cap.body)
            oMi = pd.oMi[frame.parentJoint]
            for e, p_local in enumerate((cap.p0_local, cap.p1_local)):
                ref = oMi.act(frame.placement.act(p_local))
                np.testing.assert_allclose(pts[2 * i + e], ref, rtol=0, atol=1e-9)
            g = arm.capsule_geom_ids[i]
            axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
            half = m.geom_size[g, 1]
            ends = [d.geom_xpos[g] + s * half * axis for s in (-1, 1)]
            for e in range(2):
                assert min(np.linalg.norm(pts[2 * i + e] - c) for c in ends) < 1e-9


@pytest.mark.parametrize(("name", "dofs"), [("two-link-arm", None), ("baxter", None),
                                            ("baxter", BAXTER_4DOF)])
def test_kernel_rows_match_rows_batch_among_moving_spheres(arms, name, dofs):
    """Spheres at ``c + v t``: the compiled rows at time ``t`` (their ``dh/dt`` term
    included) equal ``rows_batch`` at ``T = [t]``."""
    arm = arms[name]
    rng = np.random.default_rng(17)
    scale = max(c.length for c in arm.capsules)
    n_active = 0
    for _ in range(6):
        spheres = [Sphere(s.center, s.radius, rng.normal(size=3) * 0.3 * scale)
                   for s in spheres_near(arm, rng, n=5)]
        bar = CapsuleSphereBarrier(arm.kinematics(), spheres, k=rng.uniform(0.5, 3.0),
                                   delta_1=rng.uniform(0.1, 3.0), delta_2=rng.uniform(0.05, 1.0),
                                   active_dofs=dofs, q_fixed=rng.uniform(arm.lower, arm.upper))
        assert bar.kernel_data().moving
        cols = list(range(arm.nq)) if dofs is None else dofs
        box = BoxBarrier(arm.lower[cols], arm.upper[cols], 1.0)
        L = bar.n_rows
        for x in rng.uniform(arm.lower, arm.upper, size=(10, arm.nq))[:, cols]:
            t = float(rng.uniform(0.0, 3.0))
            A, b = bar.rows_batch(x[None], np.array([t]))
            A2, b2, _ = _kernel_rows(bar, box, x, t)
            np.testing.assert_array_equal(b2[:L] == INACTIVE_B, b[0] == INACTIVE_B)
            np.testing.assert_array_less(np.abs(A2[:L] - A[0]) / (1.0 + np.abs(A[0])), TOL)
            np.testing.assert_array_less(np.abs(b2[:L] - b[0]) / (1.0 + np.abs(b[0])), TOL)
            n_active += int((b[0] != INACTIVE_B).sum())
    assert n_active > 0

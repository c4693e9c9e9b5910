"""Barrier derivatives against central finite differences along the exact dynamics.

Every barrier in :mod:`cbfrrt.planning.cbf.barriers` and :mod:`cbfrrt.planning.mobile.barriers`
claims exact time derivatives of ``h``
along its dynamics.  Here they are compared with central differences of ``h``
(and of ``h_dot``) evaluated on the exact flow:

* single integrator ``p' = u`` (constant ``u``): ``p(s) = p + s u``;
* unicycle at constant speed ``v`` and constant turn rate ``omega``: the exact arc
  ``x(s) = x + v/omega (sin(th + omega s) - sin th)``, ``y(s) = y - v/omega (cos(th +
  omega s) - cos th)``, ``th(s) = th + omega s`` (written here independently of
  :mod:`cbfrrt.planning.dynamics`, and compared with its ``step``);
* discs at ``c(t)`` from the disc set itself (static, constant velocity, or a
  time-stamped polyline evaluated strictly inside a segment).

The CBF rows are checked to be exactly the CBF conditions:
``A u - b = h' + k h`` (relative degree 1) and ``A omega - b = h'' + k2 h' + k1 h``
(exponential CBF), for random inputs.
"""

from __future__ import annotations

import numpy as np
import pytest

from cbfrrt.planning.cbf.barriers import BarrierStack, BoxBarrier
from cbfrrt.planning.dynamics import ConstantSpeedUnicycle
from cbfrrt.planning.mobile.barriers import DiscBarrier, UnicycleBoxECBF, UnicycleDiscECBF
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscUnion, PathDiscs

N_STATES = 200
EPS = 1e-6  # FD step for h (h is a polynomial in s along these flows: FD is exact up to round-off)
EPS2 = 1e-5  # FD step for h_dot along the unicycle arc


def _discs(rng, m: int, moving: bool) -> ConstantVelocityDiscs:
    centers = rng.uniform(-5, 5, (m, 2))
    vel = rng.uniform(-0.5, 0.5, (m, 2)) if moving else np.zeros((m, 2))
    radii = rng.uniform(0.2, 2.0, m)
    return ConstantVelocityDiscs(centers, vel, radii)


def _path_discs(rng) -> tuple[PathDiscs, list[np.ndarray]]:
    """Two polylines; returns the disc set and each path's knot times."""
    paths, knots = [], []
    for _ in range(2):
        t = np.cumsum(rng.uniform(0.5, 1.5, 6))
        x = rng.uniform(-5, 5, (6, 2))
        paths.append((t, x))
        knots.append(t)
    return PathDiscs(paths, rng.uniform(0.2, 1.0, 2)), knots


def _away_from_knots(rng, knots, n, margin=1e-3):
    """Times strictly inside a segment of every path (and some before / after all samples)."""
    lo = min(k[0] for k in knots) - 2.0
    hi = max(k[-1] for k in knots) + 2.0
    allk = np.concatenate(knots)
    out = []
    while len(out) < n:
        t = rng.uniform(lo, hi)
        if np.min(np.abs(allk - t)) > margin:
            out.append(t)
    return np.array(out)


def _arc(x, omega, v, s):
    """Exact unicycle flow for time ``s`` at constant ``v`` and ``omega``."""
    th = x[2]
    if abs(omega) < 1e-12:
        return np.array([x[0] + v * s * np.cos(th), x[1] + v * s * np.sin(th), th])
    return np.array([
        x[0] + v / omega * (np.sin(th + omega * s) - np.sin(th)),
        x[1] - v / omega * (np.cos(th + omega * s) - np.cos(th)),
        th + omega * s,
    ])


def _close(a, b, rel, scale):
    a, b = np.asarray(a, float), np.asarray(b, float)
    tol = rel * (1.0 + np.abs(np.asarray(scale, float)))
    assert np.all(np.abs(a - b) <= tol), f"max error {np.max(np.abs(a - b) - tol):.3g} over tol"



# --------------------------------------------------------------------------- single integrator


def _check_disc_barrier(bar: DiscBarrier, rng, times):
    for t in times:
        p = rng.uniform(-6, 6, 2)
        u = rng.uniform(-5, 5, 2)
        h = bar.values(p, t)
        fd = (bar.values(p + EPS * u, t + EPS) - bar.values(p - EPS * u, t - EPS)) / (2 * EPS)
        hd = bar.h_dot(p, t, u)
        _close(hd, fd, 1e-6, h)
        # rows are the CBF condition h' + k h >= 0, exactly
        A, b = bar.rows(p, t)
        _close(A @ u - b, hd + bar.k * h, 1e-12, h)


@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
def test_disc_barrier_h_dot_matches_fd(moving):
    rng = np.random.default_rng(1 + moving)
    discs = _discs(rng, 5, moving)
    bar = DiscBarrier(discs, k=1.3)
    _check_disc_barrier(bar, rng, rng.uniform(-3, 3, N_STATES))


def test_disc_barrier_moving_disc_depends_on_time():
    """A moving disc is seen where it is at time ``t`` (``h`` is not the t = 0 value)."""
    discs = ConstantVelocityDiscs([[0.0, 0.0]], [[1.0, 0.0]], [0.5])
    bar = DiscBarrier(discs, k=1.0)
    assert bar.values([2.0, 0.0], 0.0)[0] == pytest.approx(4.0 - 0.25)
    assert bar.values([2.0, 0.0], 2.0)[0] == pytest.approx(-0.25)
    # approaching disc: h' = 2 d.(u - v) = 2 * 2 * (0 - 1) = -4 for u = 0
    assert bar.h_dot([2.0, 0.0], 0.0, [0.0, 0.0])[0] == pytest.approx(-4.0)


def test_disc_barrier_path_discs_h_dot_matches_fd():
    rng = np.random.default_rng(3)
    paths, knots = _path_discs(rng)
    bar = DiscBarrier(DiscUnion([paths, _discs(rng, 2, True)]), k=0.7)
    assert bar.n_rows == 4
    _check_disc_barrier(bar, rng, _away_from_knots(rng, knots, N_STATES))


def test_path_discs_rest_at_the_ends():
    paths = PathDiscs([(np.array([1.0, 2.0]), np.array([[0.0, 0.0], [1.0, 0.0]]))], [0.5])
    pos, vel = paths.state_batch(np.array([0.0, 1.5, 3.0]))
    np.testing.assert_allclose(pos[:, 0], [[0, 0], [0.5, 0], [1, 0]])
    np.testing.assert_allclose(vel[:, 0], [[0, 0], [1, 0], [0, 0]])


def test_disc_barrier_batch_matches_single():
    rng = np.random.default_rng(4)
    bar = DiscBarrier(_discs(rng, 4, True), k=2.0, n_u=3)  # extra input column stays zero
    X = rng.uniform(-5, 5, (50, 3))
    T = rng.uniform(0, 3, 50)
    A, b = bar.rows_batch(X, T)
    H = bar.values_batch(X, T)
    assert A.shape == (50, 4, 3) and b.shape == (50, 4) and H.shape == (50, 4)
    assert np.all(A[..., 2] == 0)
    for i in range(0, 50, 7):
        Ai, bi = bar.rows(X[i], T[i])
        np.testing.assert_array_equal(Ai, A[i])
        np.testing.assert_array_equal(bi, b[i])
        np.testing.assert_array_equal(bar.values(X[i], T[i]), H[i])


def test_box_barrier_h_dot_and_rows():
    rng = np.random.default_rng(5)
    lo, hi = np.array([-2.0, -1.0, 0.0]), np.array([8.0, 3.0, 1.0])
    bar = BoxBarrier(lo, hi, k=1.7)
    assert bar.n_rows == 6
    for _ in range(N_STATES):
        x = rng.uniform(-3, 9, 3)
        u = rng.uniform(-5, 5, 3)
        t = rng.uniform(0, 5)
        h = bar.values(x, t)
        np.testing.assert_allclose(h, np.concatenate([x - lo, hi - x]))
        fd = (bar.values(x + EPS * u, t + EPS) - bar.values(x - EPS * u, t - EPS)) / (2 * EPS)
        hd = bar.h_dot(x, t, u)
        _close(hd, fd, 1e-6, h)
        A, b = bar.rows(x, t)
        _close(A @ u - b, hd + bar.k * h, 1e-12, h)


def test_stack_rows_are_the_concatenation():
    rng = np.random.default_rng(6)
    d = DiscBarrier(_discs(rng, 3, True), k=1.0)
    box = BoxBarrier([-2, -2], [8, 8], k=1.0, names=["x", "y"])
    st = BarrierStack([d, box])
    assert st.labels == ["disc0", "disc1", "disc2", "x>=lo", "y>=lo", "x<=hi", "y<=hi"]
    X, T = rng.uniform(-2, 8, (20, 2)), rng.uniform(0, 2, 20)
    A, b = st.rows_batch(X, T)
    A1, b1 = d.rows_batch(X, T)
    A2, b2 = box.rows_batch(X, T)
    np.testing.assert_array_equal(A, np.concatenate([A1, A2], axis=1))
    np.testing.assert_array_equal(b, np.concatenate([b1, b2], axis=1))
    with pytest.raises(ValueError):
        BarrierStack([d, UnicycleBoxECBF([0, 0], [1, 1], 1.0, 1.0, 1.0)])


# --------------------------------------------------------------------------- unicycle


def _check_unicycle(bar, rng, times, v):
    for t in times:
        x = np.array([*rng.uniform(-6, 6, 2), rng.uniform(-np.pi, np.pi)])
        om = rng.uniform(-3, 3)
        h = bar.values(x, t)
        xp, xm = _arc(x, om, v, EPS), _arc(x, om, v, -EPS)
        fd1 = (bar.values(xp, t + EPS) - bar.values(xm, t - EPS)) / (2 * EPS)
        hd = bar.h_dot(x, t)
        _close(hd, fd1, 1e-6, h)
        # h'' as the FD of h' along the same exact arc at constant omega
        xp, xm = _arc(x, om, v, EPS2), _arc(x, om, v, -EPS2)
        fd2 = (bar.h_dot(xp, t + EPS2) - bar.h_dot(xm, t - EPS2)) / (2 * EPS2)
        hdd = bar.h_ddot(x, t, om)
        _close(hdd, fd2, 1e-6, hd)
        # rows are the exponential CBF condition h'' + k2 h' + k1 h >= 0, exactly
        A, b = bar.rows(x, t)
        assert A.shape == (bar.n_rows, 1)
        _close(A[:, 0] * om - b, hdd + bar.k2 * hd + bar.k1 * h, 1e-12, np.abs(h) + np.abs(hd))


@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
def test_unicycle_disc_ecbf_derivatives_match_fd(moving):
    rng = np.random.default_rng(10 + moving)
    bar = UnicycleDiscECBF(_discs(rng, 4, moving), v=1.5, k1=2.0, k2=4.0)
    _check_unicycle(bar, rng, rng.uniform(-3, 3, N_STATES), 1.5)


def test_unicycle_disc_ecbf_path_discs_derivatives_match_fd():
    rng = np.random.default_rng(12)
    paths, knots = _path_discs(rng)
    bar = UnicycleDiscECBF(paths, v=0.8, k1=1.0, k2=3.0)
    # the ECBF assumes a constant obstacle velocity: true strictly inside a segment
    _check_unicycle(bar, rng, _away_from_knots(rng, knots, N_STATES, margin=1e-3), 0.8)


def test_unicycle_box_ecbf_derivatives_match_fd():
    rng = np.random.default_rng(13)
    bar = UnicycleBoxECBF([-8.0, -4.0], [13.0, 10.0], v=1.5, k1=2.0, k2=4.0)
    _check_unicycle(bar, rng, rng.uniform(0, 3, N_STATES), 1.5)


def test_exact_arc_matches_planning_model_step():
    """The planner's sub-step is the exact arc used above (so the FD checks are on its flow)."""
    rng = np.random.default_rng(14)
    model = ConstantSpeedUnicycle(1.5, 2.0, 3.0)
    for _ in range(100):
        x = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)])
        om = rng.uniform(-3, 3) if rng.random() > 0.1 else 0.0
        dt = rng.uniform(1e-3, 0.5)
        np.testing.assert_allclose(model.step(x, np.array([om]), dt), _arc(x, om, 1.5, dt),
                                   rtol=0, atol=1e-12)


def test_erratum_static_drift_is_2v2():
    """Paper eq. 18 prints L_f^2 h = 2 x1 v^2 cos^2 + 2 x2 v^2 sin^2; for a static disc it is 2 v^2.

    The printed omega coefficient 2 (x2 - xo2) cos - 2 (x1 - xo1) sin also lacks the
    factor v: the true one is 2 v (d . n).
    """
    rng = np.random.default_rng(15)
    v = 1.5
    disc = ConstantVelocityDiscs([[3.75, 0.0]], [[0.0, 0.0]], [3.0])
    bar = UnicycleDiscECBF(disc, v=v, k1=2.0, k2=4.0)
    worst_printed = 0.0
    for _ in range(100):
        x = np.array([*rng.uniform(-8, 13, 2), rng.uniform(-np.pi, np.pi)])
        t = rng.uniform(0, 10)
        drift = bar.h_ddot(x, t, 0.0)[0]
        assert drift == pytest.approx(2 * v**2, abs=1e-12)
        # and it is the FD of h' along the straight line (omega = 0)
        fd = (bar.h_dot(_arc(x, 0.0, v, EPS2), t) - bar.h_dot(_arc(x, 0.0, v, -EPS2), t)) / (
            2 * EPS2
        )
        assert fd[0] == pytest.approx(2 * v**2, abs=1e-5)
        c, s = np.cos(x[2]), np.sin(x[2])
        printed = 2 * x[0] * v**2 * c**2 + 2 * x[1] * v**2 * s**2
        worst_printed = max(worst_printed, abs(printed - drift))
        gain = bar.h_ddot(x, t, 1.0)[0] - drift
        d = x[:2] - [3.75, 0.0]
        printed_gain = 2 * d[1] * c - 2 * d[0] * s
        assert gain == pytest.approx(v * printed_gain, abs=1e-9)
    assert worst_printed > 1.0  # the printed formula is not just a rounding away


def test_erratum_moving_drift():
    """With a moving disc the drift is 2 |v e - v_o|^2 (paper adds 2 |v_o|^2 instead)."""
    v, vo = 1.5, np.array([0.3, -0.2])
    bar = UnicycleDiscECBF(ConstantVelocityDiscs([[0.0, 0.0]], [vo], [1.0]), v=v, k1=2, k2=4)
    for th in np.linspace(-np.pi, np.pi, 13):
        w = v * np.array([np.cos(th), np.sin(th)]) - vo
        assert bar.h_ddot([4.0, 1.0, th], 0.7, 0.0)[0] == pytest.approx(2 * w @ w, abs=1e-12)

"""Near-identity (look-ahead point) map and diff-drive wheel map (control/mobile/lookahead.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbfrrt.control.mobile.lookahead import (
    lookahead_matrix,
    lookahead_point,
    point_velocity_from_unicycle,
    saturate_wheel_speeds,
    unicycle_from_point_velocity,
    unicycle_from_wheels,
    wheel_speeds,
)


def unicycle_rhs(pose, v, omega):
    return np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), omega])


def track(reference, reference_velocity, pose0, l=0.2, gain=2.0, T=12.0, dt=1e-3):
    """Integrate the unicycle (RK4, command held per step) under ``u = r' + k (r - p)``.

    Returns the look-ahead point error ``|r(t) - p(t)|`` over time.
    """
    pose = np.array(pose0, dtype=float)
    errors = []
    for k in range(round(T / dt)):
        t = k * dt
        p = lookahead_point(pose, l)
        err = reference(t) - p
        errors.append(np.linalg.norm(err))
        v, omega = unicycle_from_point_velocity(pose[2], reference_velocity(t) + gain * err, l)
        k1 = unicycle_rhs(pose, v, omega)
        k2 = unicycle_rhs(pose + dt / 2 * k1, v, omega)
        k3 = unicycle_rhs(pose + dt / 2 * k2, v, omega)
        k4 = unicycle_rhs(pose + dt * k3, v, omega)
        pose = pose + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.array(errors)


def test_map_inverts_the_lookahead_point_kinematics():
    rng = np.random.default_rng(0)
    for _ in range(50):
        yaw, l = rng.uniform(-math.pi, math.pi), rng.uniform(0.05, 1.0)
        u = rng.normal(size=2)
        v, omega = unicycle_from_point_velocity(yaw, u, l)
        np.testing.assert_allclose(point_velocity_from_unicycle(yaw, v, omega, l), u, atol=1e-12)
        np.testing.assert_allclose(lookahead_matrix(yaw, l) @ [v, omega], u, atol=1e-12)


def test_point_velocity_matches_finite_difference_of_the_point():
    pose, v, omega, l, h = np.array([0.3, -1.0, 0.9]), 0.7, -1.3, 0.25, 1e-6
    moved = pose + h * unicycle_rhs(pose, v, omega)
    fd = (lookahead_point(moved, l) - lookahead_point(pose, l)) / h
    np.testing.assert_allclose(fd, point_velocity_from_unicycle(pose[2], v, omega, l), atol=1e-5)


def test_tracks_a_straight_line():
    direction = np.array([math.cos(0.4), math.sin(0.4)])

    def reference(t):
        return np.array([1.0, -0.5]) + 0.5 * t * direction

    errors = track(reference, lambda t: 0.5 * direction, pose0=(0.0, 0.0, 2.5))
    assert errors[0] > 0.5
    assert errors[-1] < 1e-6
    assert np.all(np.diff(errors) <= 1e-12)  # p' = u exactly, so the error decays monotonically


def test_tracks_a_circle():
    radius, rate = 2.0, 0.4

    def reference(t):
        return radius * np.array([math.cos(rate * t), math.sin(rate * t)])

    def reference_velocity(t):
        return radius * rate * np.array([-math.sin(rate * t), math.cos(rate * t)])

    errors = track(reference, reference_velocity, pose0=(0.5, -0.5, -1.0))
    assert errors[0] > 1.0
    assert errors[-1] < 1e-6


def test_wheel_map_round_trip_and_turning_sign():
    r, b = 0.03, 0.14
    left, right = wheel_speeds(0.5, 1.0, r, b)
    assert right > left  # positive omega (counter-clockwise) spins the right wheel faster
    assert unicycle_from_wheels(left, right, r, b) == pytest.approx((0.5, 1.0))
    assert wheel_speeds(1.5, 0.0, r, b) == pytest.approx((50.0, 50.0))
    with pytest.raises(ValueError):
        wheel_speeds(1.0, 0.0, 0.0, b)


def test_saturation_scales_both_wheels_and_keeps_curvature():
    left, right = saturate_wheel_speeds(30.0, 90.0, 60.0)
    assert (left, right) == pytest.approx((20.0, 60.0))
    assert saturate_wheel_speeds(-10.0, 5.0, 60.0) == (-10.0, 5.0)
    r, b = 0.03, 0.14
    v0, w0 = unicycle_from_wheels(30.0, 90.0, r, b)
    v1, w1 = unicycle_from_wheels(left, right, r, b)
    assert w1 / v1 == pytest.approx(w0 / v0)


def test_rejects_nonpositive_lookahead():
    with pytest.raises(ValueError):
        unicycle_from_point_velocity(0.0, (1.0, 0.0), 0.0)

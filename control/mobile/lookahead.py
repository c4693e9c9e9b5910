"""Unicycle kinematics: the near-identity (look-ahead point) map and the diff-drive wheel map.

Pure computation: no MuJoCo, no I/O. Units are metres, seconds and radians; poses are
``(x, y, yaw)`` in the world frame, ``yaw`` from the world x axis. The map, its inverse and
the clearance it keeps: docs/derivations.md ("Look-ahead point").
"""

from __future__ import annotations

import numpy as np


def _check_l(l: float) -> float:
    l = float(l)
    if not (np.isfinite(l) and l > 0.0):
        raise ValueError(f"look-ahead distance must be positive and finite, got {l}")
    return l


def lookahead_point(pose, l: float) -> np.ndarray:
    """Look-ahead point ``p = (x + l cos yaw, y + l sin yaw)`` [m] of ``pose = (x, y, yaw)``."""
    l = _check_l(l)
    x, y, yaw = (float(c) for c in pose)
    return np.array([x + l * np.cos(yaw), y + l * np.sin(yaw)])


def lookahead_matrix(yaw: float, l: float) -> np.ndarray:
    """Matrix ``M`` with ``p' = M (v, omega)``: ``M = [[cos, -l sin], [sin, l cos]]``."""
    l = _check_l(l)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -l * s], [s, l * c]])


def unicycle_from_point_velocity(yaw: float, u, l: float) -> tuple[float, float]:
    """Unicycle command ``(v [m/s], omega [rad/s])`` that makes the look-ahead point move at ``u``.

    ``v = cos(yaw) u1 + sin(yaw) u2`` and ``omega = (-sin(yaw) u1 + cos(yaw) u2) / l``, the
    inverse of :func:`lookahead_matrix`.
    """
    l = _check_l(l)
    u1, u2 = (float(c) for c in np.asarray(u, dtype=float).reshape(2))
    c, s = np.cos(yaw), np.sin(yaw)
    return float(c * u1 + s * u2), float((-s * u1 + c * u2) / l)


def point_velocity_from_unicycle(yaw: float, v: float, omega: float, l: float) -> np.ndarray:
    """Look-ahead point velocity ``p' = (v cos - l omega sin, v sin + l omega cos)`` [m/s]."""
    return lookahead_matrix(yaw, l) @ np.array([float(v), float(omega)])


def wheel_speeds(v: float, omega: float, wheel_radius: float, track: float) -> tuple[float, float]:
    """Wheel angular speeds ``(left, right)`` [rad/s] of a differential drive.

    With wheel radius ``r`` and track (distance between the wheel contact points) ``b``::

        left  = (v - omega b / 2) / r,     right = (v + omega b / 2) / r.

    Positive wheel speed rolls the robot forward.
    """
    r, b = float(wheel_radius), float(track)
    if not (r > 0.0 and b > 0.0):
        raise ValueError(f"wheel_radius and track must be positive, got {r}, {b}")
    half = 0.5 * float(omega) * b
    return (float(v) - half) / r, (float(v) + half) / r


def unicycle_from_wheels(
    left: float, right: float, wheel_radius: float, track: float
) -> tuple[float, float]:
    """Inverse of :func:`wheel_speeds`.

    ``v = r (left + right) / 2`` [m/s] and ``omega = r (right - left) / b`` [rad/s].
    """
    r, b = float(wheel_radius), float(track)
    if not (r > 0.0 and b > 0.0):
        raise ValueError(f"wheel_radius and track must be positive, got {r}, {b}")
    return r * (float(left) + float(right)) / 2.0, r * (float(right) - float(left)) / b


def saturate_wheel_speeds(left: float, right: float, max_speed: float) -> tuple[float, float]:
    """Scale ``(left, right)`` by one factor so that ``max(|left|, |right|) <= max_speed``.

    A common factor keeps the ratio ``right / left``, hence the path curvature
    ``omega / v = 2 (right - left) / (b (right + left))``; only the speed along the path drops.
    """
    max_speed = float(max_speed)
    if not max_speed > 0.0:
        raise ValueError(f"max_speed must be positive, got {max_speed}")
    peak = max(abs(float(left)), abs(float(right)))
    if peak <= max_speed:
        return float(left), float(right)
    k = max_speed / peak
    return float(left) * k, float(right) * k

"""Compiled (numba) state reads and command writes of every robot of a
:class:`cbfrrt.sim.mobile.scene.MobileScene` at once: the closed loop's per-period I/O as
one call over ``qpos``/``qvel``/``ctrl`` index arrays instead of Python work per robot.

Each kernel does, per robot, exactly the floating-point operations of the scene's
per-robot Python methods (same formulas, same order), so the values are the same bit for
bit; the numpy references (:func:`poses_reference`, :func:`velocities_reference`,
:func:`commands_reference`) spell them out and ``tests/sim/test_state_kernel.py`` compares
all three with the kernels, degenerate input included.  Pure computation.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi


class RobotIndex(NamedTuple):
    """Where each robot lives in MuJoCo's arrays (built by the scene)."""

    qadr: np.ndarray  # (R,) int64: first qpos of the free joint, or of the x slide (light)
    vadr: np.ndarray  # (R,) int64: first qvel, as qadr
    light: np.ndarray  # (R,) bool: the light model (slide x, slide y, hinge yaw)
    act: np.ndarray  # (R, 3) int64: wheeled (left, right, -1); light (x, y, yaw) actuators


class Wheels(NamedTuple):
    """Each robot's drive: wheel radius, track [m] and wheel speed limit [rad/s] (R,)."""

    r: np.ndarray
    b: np.ndarray
    w_max: np.ndarray


@njit(cache=True)
def _wrap(a):
    """``math.remainder(a, 2 pi)``: IEEE remainder, exact, from the exact ``fmod``."""
    r = np.fmod(a, TWO_PI)
    half = 0.5 * TWO_PI
    if abs(r) > half or (abs(r) == half and abs(np.fmod(a, 2.0 * TWO_PI)) >= TWO_PI):
        r -= math.copysign(TWO_PI, r)
    return r


@njit(cache=True)
def read_poses(qpos, idx, out):
    """``out (R, 3)``: every robot's ``(x, y, yaw)`` (``MobileScene.robot_pose_list``)."""
    for i in range(idx.qadr.shape[0]):
        a = idx.qadr[i]
        out[i, 0], out[i, 1] = qpos[a], qpos[a + 1]
        if idx.light[i]:
            out[i, 2] = _wrap(qpos[a + 2])
            continue
        w, qx, qy, qz = qpos[a + 3], qpos[a + 4], qpos[a + 5], qpos[a + 6]
        out[i, 2] = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


@njit(cache=True)
def read_velocities(qpos, qvel, idx, out):
    """``out (R, 2)``: every robot's measured ``(v, omega)``
    (``MobileScene.robot_velocity_list``)."""
    for i in range(idx.qadr.shape[0]):
        a, b = idx.qadr[i], idx.vadr[i]
        if idx.light[i]:
            c, s = math.cos(qpos[a + 2]), math.sin(qpos[a + 2])
            out[i, 0], out[i, 1] = qvel[b] * c + qvel[b + 1] * s, qvel[b + 2]
            continue
        w, x, y, z = qpos[a + 3], qpos[a + 4], qpos[a + 5], qpos[a + 6]
        vx, vy, vz, wx, wy, wz = qvel[b], qvel[b + 1], qvel[b + 2], qvel[b + 3], qvel[b + 4], qvel[b + 5]
        r00, r10, r20 = w * w + x * x - y * y - z * z, 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)
        r21, r22 = 2.0 * (y * z + w * x), w * w - x * x - y * y + z * z
        out[i, 0] = vx * r00 + vy * r10 + vz * r20
        out[i, 1] = r20 * wx + r21 * wy + r22 * wz


@njit(cache=True)
def write_commands(v, omega, qpos, idx, wheels, ctrl, sent):
    """Every robot's ``(v, omega)`` to its actuators (``MobileScene.set_unicycle_command``:
    wheel speeds, scaled by one factor to the limit); ``sent (R, 2)``: what was sent."""
    for i in range(idx.qadr.shape[0]):
        r, b, w_max = wheels.r[i], wheels.b[i], wheels.w_max[i]
        half = 0.5 * omega[i] * b
        left, right = (v[i] - half) / r, (v[i] + half) / r
        al, ar = abs(left), abs(right)
        peak = ar if ar > al else al  # Python's max(al, ar), NaN included
        if not peak <= w_max:
            k = w_max / peak
            left, right = left * k, right * k
        vs, ws = r * (left + right) / 2.0, r * (right - left) / b
        sent[i, 0], sent[i, 1] = vs, ws
        act = idx.act[i]
        if idx.light[i]:  # world-frame velocity targets at the current yaw
            yaw = qpos[idx.qadr[i] + 2]
            ctrl[act[0]], ctrl[act[1]], ctrl[act[2]] = vs * math.cos(yaw), vs * math.sin(yaw), ws
        else:
            ctrl[act[0]], ctrl[act[1]] = left, right


def poses_reference(qpos, idx: RobotIndex) -> np.ndarray:
    """:func:`read_poses` in numpy: ``(R, 3)``."""
    q = np.asarray(qpos, float)
    a = np.asarray(idx.qadr)
    light = np.asarray(idx.light, bool)
    out = np.column_stack([q[a], q[a + 1], np.zeros(len(a))])
    aw = a[~light]
    w, qx, qy, qz = q[aw + 3], q[aw + 4], q[aw + 5], q[aw + 6]
    out[~light, 2] = np.arctan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    out[light, 2] = [math.remainder(y, TWO_PI) for y in q[a[light] + 2]]
    return out


def velocities_reference(qpos, qvel, idx: RobotIndex) -> np.ndarray:
    """:func:`read_velocities` in numpy: ``(R, 2)``."""
    q, qv = np.asarray(qpos, float), np.asarray(qvel, float)
    a, b = np.asarray(idx.qadr), np.asarray(idx.vadr)
    light = np.asarray(idx.light, bool)
    out = np.zeros((len(a), 2))
    al, bl = a[light], b[light]
    out[light, 0] = qv[bl] * np.cos(q[al + 2]) + qv[bl + 1] * np.sin(q[al + 2])
    out[light, 1] = qv[bl + 2]
    aw, bw = a[~light], b[~light]
    w, x, y, z = (q[aw + k] for k in range(3, 7))
    vx, vy, vz, wx, wy, wz = (qv[bw + k] for k in range(6))
    r00, r10, r20 = w * w + x * x - y * y - z * z, 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)
    r21, r22 = 2.0 * (y * z + w * x), w * w - x * x - y * y + z * z
    out[~light, 0] = vx * r00 + vy * r10 + vz * r20
    out[~light, 1] = r20 * wx + r21 * wy + r22 * wz
    return out


def commands_reference(v, omega, qpos, idx: RobotIndex, wheels: Wheels, ctrl):
    """:func:`write_commands` in numpy: writes ``ctrl``, returns ``sent (R, 2)``."""
    r, b, w_max = (np.asarray(c, float) for c in wheels)
    v, omega = np.asarray(v, float), np.asarray(omega, float)
    half = 0.5 * omega * b
    left, right = (v - half) / r, (v + half) / r
    al, ar = np.abs(left), np.abs(right)
    peak = np.where(ar > al, ar, al)
    over = ~(peak <= w_max)
    k = w_max / np.where(over, peak, 1.0)
    left, right = np.where(over, left * k, left), np.where(over, right * k, right)
    vs, ws = r * (left + right) / 2.0, r * (right - left) / b
    light, act = np.asarray(idx.light, bool), np.asarray(idx.act)
    yaw = np.asarray(qpos, float)[np.asarray(idx.qadr)[light] + 2]
    ctrl[act[~light, 0]], ctrl[act[~light, 1]] = left[~light], right[~light]
    ctrl[act[light, 0]] = vs[light] * np.cos(yaw)
    ctrl[act[light, 1]] = vs[light] * np.sin(yaw)
    ctrl[act[light, 2]] = ws[light]
    return np.column_stack([vs, ws])


def warm_up() -> None:
    """Compile (or load from the cache) now, outside any timed loop."""
    idx = RobotIndex(np.array([0, 7]), np.array([0, 6]), np.array([False, True]),
                     np.array([[0, 1, -1], [2, 3, 4]]))
    q = np.zeros(10)
    q[3] = 1.0
    wheels = Wheels(np.ones(2), np.ones(2), np.ones(2))
    read_poses(q, idx, np.empty((2, 3)))
    read_velocities(q, np.zeros(9), idx, np.empty((2, 2)))
    write_commands(np.zeros(2), np.zeros(2), q, idx, wheels, np.zeros(5), np.empty((2, 2)))

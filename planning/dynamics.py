r"""Planning models: how a sub-step moves the state, and the reference each edge follows.

Each model knows how to

* ``step(x, u, dt)``: integrate one sub-step exactly for a constant input;
* ``sample_steer(rng, x, goal, sigma2, biased)``: draw the steering parameter of
  an edge (a heading angle, or a unit direction in joint space);
* ``reference(x, steer)``: the reference input ``u_ref`` at state ``x``.

The compiled edges (:mod:`cbfrrt.planning.mobile.edge_kernel`,
:mod:`cbfrrt.planning.arm.edge_kernel`) repeat ``step`` and ``reference`` operation
by operation; a model names its kind there (``kernel_kind``) and builds its parameters
(``kernel_data``, a :class:`cbfrrt.planning.kernel_data.ModelTables`).
"""

from __future__ import annotations

import math

import numpy as np

from cbfrrt.planning.kernel_data import ModelTables

_EPS = float(np.finfo(float).eps)


def wrap_angle(a):
    """Angle(s) mapped to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def goal_biased_heading(rng: np.random.Generator, x, goal, sigma2: float, biased: bool) -> float:
    """``th ~ N(atan2(goal - x), sigma^2)`` (paper eq. 10-11), or uniform on ``[-pi, pi)``."""
    if biased:
        th_d = math.atan2(goal[1] - x[1], goal[0] - x[0])
        return th_d + math.sqrt(sigma2) * rng.standard_normal()
    return rng.uniform(-math.pi, math.pi)


class SingleIntegrator:
    """``x' = u`` in ``R^n``; in the plane the edge reference is ``u_ref = v_r (cos th, sin th)``.

    For ``n > 2`` (joint space, paper §8.2.2) the steering parameter is a unit
    direction: the goal direction plus a Gaussian vector ``N(0, sigma^2 I)``,
    normalised; uniform directions are normalised standard Gaussians.
    """

    kernel_kind = "single_integrator"

    def __init__(self, n: int, v_ref: float):
        self.n_x = self.n_u = n
        self.v_ref = float(v_ref)

    def kernel_data(self) -> ModelTables:
        """Kind 0, ``par = (v_ref,)``."""
        return ModelTables(0, np.array([self.v_ref]))

    def position(self, X: np.ndarray) -> np.ndarray:
        return X[..., :2]

    def step(self, x, u, dt):
        return x + dt * u

    def sample_steer(self, rng, x, goal, sigma2, biased):
        if self.n_x == 2:
            th = goal_biased_heading(rng, x, goal, sigma2, biased)
            return np.array([math.cos(th), math.sin(th)])
        if biased:
            g = np.asarray(goal, float) - x
            norm = np.linalg.norm(g)
            g = g / norm if norm > 0 else g
            d = g + math.sqrt(sigma2) * rng.standard_normal(self.n_x)
        else:
            d = rng.standard_normal(self.n_x)
        return d / np.linalg.norm(d)

    def reference(self, x, steer):
        return self.v_ref * steer


class ConstantSpeedUnicycle:
    r"""Unicycle ``(x, y, th)`` at constant speed ``v``; the input is ``omega`` only (paper §6).

    A sub-step at constant ``omega`` is integrated exactly (an arc): with
    :math:`\Delta = \omega\,dt`, the chord :math:`v\,dt\,\mathrm{sinc}(\Delta/2)` along
    :math:`th + \Delta/2`.  The edge reference turns the heading toward the sampled
    heading ``th_s``: :math:`\omega_{ref} = \mathrm{sat}(k_\theta\,\mathrm{wrap}(th_s - th))`.
    """

    n_x, n_u = 3, 1
    kernel_kind = "unicycle"

    def __init__(self, v: float, heading_gain: float, omega_max: float):
        self.v = float(v)
        self.heading_gain = float(heading_gain)
        self.omega_max = float(omega_max)

    def kernel_data(self) -> ModelTables:
        """Kind 1, ``par = (v, heading_gain, omega_max)``."""
        return ModelTables(1, np.array([self.v, self.heading_gain, self.omega_max]))

    def position(self, X):
        return X[..., :2]

    def step(self, x, u, dt):
        """One exact arc, with Python floats: the chord ``v dt sinc(omega dt / 2)`` along
        ``th + omega dt / 2`` (``sinc(y) = sin(y) / y``, ``y`` replaced by machine epsilon
        when it is 0)."""
        om = float(np.ravel(u)[0])
        x0, x1, th = (float(a) for a in x[:3])
        half = 0.5 * om * dt
        y = math.pi * (half / math.pi)
        if y == 0.0:
            y = _EPS
        chord = self.v * dt * (math.sin(y) / y)
        mid = th + half
        return np.array([x0 + chord * math.cos(mid), x1 + chord * math.sin(mid), th + om * dt])

    def sample_steer(self, rng, x, goal, sigma2, biased):
        return goal_biased_heading(rng, x, goal, sigma2, biased)

    def omega_ref(self, th, steer):
        # wrap_angle with Python floats: ``%`` on floats has numpy's floor semantics.
        e = (float(steer - th) + math.pi) % (2.0 * math.pi) - math.pi
        return min(self.omega_max, max(-self.omega_max, self.heading_gain * e))

    def reference(self, x, steer):
        return np.array([self.omega_ref(x[2], steer)])

r"""The barriers of the planar robots: discs (moving circles, other robots) and the
unicycle's exponential CBFs.

Relative degree 1 (single integrator, ``x' = u``):
    :math:`\dot h + k h \ge 0`.
Relative degree 2 (unicycle at constant speed ``v``, input ``omega``), the
exponential CBF :math:`\ddot h + k_2 \dot h + k_1 h \ge 0`.  With ``d = p - c``,
``e = (cos th, sin th)``, ``n = (-sin th, cos th)`` and the obstacle velocity
``v_o`` (constant between samples):

.. math::
    h = |d|^2 - R^2, \quad \dot h = 2 d\cdot(v e - v_o), \quad
    \ddot h = 2 |v e - v_o|^2 + 2 v\,\omega\,(d\cdot n).

(The paper's eq. 18 prints :math:`L_f^2 h` and the :math:`\omega` coefficient
wrongly; see ``docs/paper-notes.md``.)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cbfrrt.planning.cbf.barriers import Barrier, box_tables
from cbfrrt.planning.kernel_data import BoxTables, DiscTables, cull_tables
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscSet, DiscUnion, PathDiscs

# --------------------------------------------------------------------------- single integrator


def _disc_tables(discs: DiscSet, gains: np.ndarray) -> DiscTables | None:
    """Constant-velocity discs then path discs as kernel tables, or ``None`` (another order
    or another kind of disc set)."""
    parts = discs.parts if isinstance(discs, DiscUnion) else [discs]
    cv, paths, seen_path = [], [], False
    for p in parts:
        if isinstance(p, ConstantVelocityDiscs):
            if seen_path:
                return None
            cv.append(p)
        elif isinstance(p, PathDiscs):
            seen_path = True
            paths.append(p)
        else:
            return None
    c = np.concatenate([p.centers for p in cv]) if cv else np.zeros((0, 2))
    v = np.concatenate([p.velocities for p in cv]) if cv else np.zeros((0, 2))
    r = np.concatenate([p.radii for p in cv]) if cv else np.zeros(0)
    ts, xs, off, pr = [], [], [0], []
    for p in paths:
        for (t, x), rad in zip(p.paths, p.radii.tolist(), strict=True):
            ts.append(t)
            xs.append(x[:, :2])
            off.append(off[-1] + len(t))
            pr.append(rad)
    # The culling's bucket tables, when every path set has them (else none: no culling).
    boxes, vmax, boff = [], [], [0]
    if all(p.buckets is not None for p in paths):
        for bx, bv in (b for p in paths for b in p.buckets):
            boxes.append(bx)
            vmax.append(bv)
            boff.append(boff[-1] + len(bv))
    cv_r2, p_r2 = r ** 2, np.array(pr, float) ** 2
    cull = cull_tables(np.hypot(v[:, 0], v[:, 1]),
                       np.concatenate(boxes) if boxes else np.zeros((0, 4)),
                       np.concatenate(vmax) if vmax else np.zeros(0), np.array(boff, np.int64))
    return DiscTables(np.ascontiguousarray(c, float), np.ascontiguousarray(v, float), cv_r2,
                        np.concatenate(ts) if ts else np.zeros(0),
                        np.ascontiguousarray(np.concatenate(xs), float) if xs else np.zeros((0, 2)),
                        np.array(off, np.int64), p_r2, gains, len(cv_r2) + len(p_r2), cull,
                        np.array(off[:-1], np.int64))


class _DiscRows(Barrier):
    """Shared set-up of the disc barriers: labels and squared radii."""

    def _init_discs(self, discs: DiscSet, names: Sequence[str] | None) -> None:
        self.discs = discs
        m = len(discs.radii)
        self._labels = list(names) if names is not None else [f"disc{j}" for j in range(m)]
        self._r2 = np.asarray(discs.radii, float) ** 2

    @property
    def labels(self):
        return self._labels

    @property
    def squared_radii(self) -> np.ndarray:
        """``R_j^2 (M,)``, the disc radii squared (as the rows use them)."""
        return self._r2


class DiscBarrier(_DiscRows):
    r"""Point robot ``p' = u`` (first two state components) outside moving discs.

    :math:`h_j = |p - c_j(t)|^2 - R_j^2`, :math:`\dot h_j = 2 d_j\cdot(u - \dot c_j)`,
    rows :math:`2 d_j^\top u \ge 2 d_j\cdot \dot c_j - k h_j`.  ``R_j`` already
    includes the robot's radius.
    """

    kernel_kind = "discs"

    def __init__(self, discs: DiscSet, k: float, n_u: int = 2, names: Sequence[str] | None = None):
        self.k = float(k)
        self.n_u = n_u
        self._init_discs(discs, names)

    def kernel_data(self) -> DiscTables | None:
        """:class:`~cbfrrt.planning.kernel_data.DiscTables` (gains ``(k,)``), or ``None`` for
        disc sets other than constant-velocity discs followed by path discs."""
        return _disc_tables(self.discs, np.array([self.k]))

    def _d(self, X, T):
        pos, vel = self.discs.state_batch(T)
        return X[:, None, :2] - pos, vel

    def values_batch(self, X, T):
        d, _ = self._d(np.asarray(X, float), T)
        return np.einsum("kmi,kmi->km", d, d) - self._r2

    def h_dot(self, x, t, u):
        """Exact time derivative of ``h`` along ``p' = u``."""
        d, vel = self._d(np.asarray(x, float)[None], np.array([t]))
        return 2.0 * np.einsum("mi,mi->m", d[0], np.asarray(u, float)[None, :2] - vel[0])

    def rows_batch(self, X, T):
        d, vel = self._d(np.asarray(X, float), T)
        h = np.einsum("kmi,kmi->km", d, d) - self._r2
        A = np.zeros(d.shape[:2] + (self.n_u,))
        A[..., :2] = 2.0 * d
        b = 2.0 * np.einsum("kmi,kmi->km", d, vel) - self.k * h
        return A, b


# --------------------------------------------------------------------------- unicycle


class UnicycleDiscECBF(_DiscRows):
    r"""Unicycle ``(x, y, th)`` at constant speed ``v``, input ``omega``, outside moving discs.

    Exponential CBF of relative degree 2 (module docstring), rows
    :math:`2 v (d\cdot n)\,\omega \ge -(2|v e - v_o|^2 + k_2 \dot h + k_1 h)`.
    """

    n_u = 1
    kernel_kind = "unicycle_discs"

    def __init__(self, discs: DiscSet, v: float, k1: float, k2: float, names=None):
        self.v, self.k1, self.k2 = float(v), float(k1), float(k2)
        self._init_discs(discs, names)

    def kernel_data(self) -> DiscTables | None:
        """:class:`~cbfrrt.planning.kernel_data.DiscTables` (gains ``(k1, k2)``; the kernel
        takes ``v`` from the model, :meth:`kernel_fits`)."""
        return _disc_tables(self.discs, np.array([self.k1, self.k2]))

    def kernel_fits(self, model) -> bool:
        return self.v == model.v

    def _terms(self, X, T):
        X = np.asarray(X, float)
        pos, vel = self.discs.state_batch(T)
        d = X[:, None, :2] - pos
        c, s = np.cos(X[:, 2]), np.sin(X[:, 2])
        e = np.stack([c, s], axis=1)[:, None, :]
        n = np.stack([-s, c], axis=1)[:, None, :]
        w = self.v * e - vel
        h = np.einsum("kmi,kmi->km", d, d) - self._r2
        hd = 2.0 * np.einsum("kmi,kmi->km", d, w)
        drift2 = 2.0 * np.einsum("kmi,kmi->km", w, w)
        gain = 2.0 * self.v * np.einsum("kmi,kmi->km", d, n)
        return h, hd, drift2, gain

    def values_batch(self, X, T):
        return self._terms(X, T)[0]

    def h_dot(self, x, t):
        return self._terms(np.asarray(x, float)[None], np.array([t]))[1][0]

    def h_ddot(self, x, t, omega):
        _, _, drift2, gain = self._terms(np.asarray(x, float)[None], np.array([t]))
        return drift2[0] + gain[0] * float(np.asarray(omega).reshape(-1)[0])

    def rows_batch(self, X, T):
        h, hd, drift2, gain = self._terms(X, T)
        return gain[..., None], -(drift2 + self.k2 * hd + self.k1 * h)


class UnicycleBoxECBF(Barrier):
    r"""Position bounds for the unicycle at constant speed, as exponential CBFs.

    For ``h = x - lo``: :math:`\dot h = v\cos\theta`, :math:`\ddot h = -v\sin\theta\,\omega`;
    the other three bounds follow by symmetry.
    """

    n_u = 1
    kernel_kind = "unicycle_box"

    def __init__(self, lo, hi, v: float, k1: float, k2: float):
        self.lo = np.asarray(lo, float).reshape(2)
        self.hi = np.asarray(hi, float).reshape(2)
        self.v, self.k1, self.k2 = float(v), float(k1), float(k2)
        self._labels = ["x>=lo", "y>=lo", "x<=hi", "y<=hi"]

    @property
    def labels(self):
        return self._labels

    def values_batch(self, X, T):
        P = np.asarray(X, float)[:, :2]
        return np.concatenate([P - self.lo, self.hi - P], axis=1)

    def _derivs(self, X):
        th = np.asarray(X, float)[:, 2]
        c, s = self.v * np.cos(th), self.v * np.sin(th)
        hd = np.stack([c, s, -c, -s], axis=1)
        gain = np.stack([-s, c, s, -c], axis=1)  # d(h_dot)/dth
        return hd, gain

    def h_dot(self, x, t):
        return self._derivs(np.asarray(x, float)[None])[0][0]

    def h_ddot(self, x, t, omega):
        return self._derivs(np.asarray(x, float)[None])[1][0] * float(np.ravel(omega)[0])

    def rows_batch(self, X, T):
        h = self.values_batch(X, T)
        hd, gain = self._derivs(X)
        return gain[..., None], -(self.k2 * hd + self.k1 * h)

    def kernel_data(self) -> BoxTables:
        """:class:`~cbfrrt.planning.kernel_data.BoxTables` (gains ``(k1, k2)``)."""
        return box_tables(self.lo, self.hi, np.array([self.k1, self.k2]))

    def kernel_fits(self, model) -> bool:
        return self.v == model.v

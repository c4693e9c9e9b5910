r"""Control barrier functions.

A :class:`Barrier` is a stack of ``m`` scalar functions :math:`h_j(x, t)` whose
zero super-level set is the safe set, together with the rows of its CBF
condition, linear in the input,

.. math::  A(x, t)\, u \ge b(x, t).

The same objects serve the planner's safety filter, the MPC (which linearises
them) and the safety checks.  Every class also exposes the time derivatives of
``h`` along its dynamics, so tests can compare them with finite differences.

The robot families' barriers: :mod:`cbfrrt.planning.mobile.barriers` (discs, unicycle
ECBFs) and :mod:`cbfrrt.planning.arm.barriers` (link capsules and spheres).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np

from cbfrrt.planning.kernel_data import BoxTables, DiscTables, cull_tables


class Barrier(ABC):
    """A stack of barrier functions with their CBF rows ``A u >= b``.

    A barrier the compiled edges cover names its rows' kind (:attr:`kernel_kind`, which
    :mod:`cbfrrt.planning.compiled_steer` looks up in its edge layouts) and builds its
    tables itself (:meth:`kernel_data`).  A subclass that changes the rows sets
    ``kernel_kind = None`` (or its own kind, with its kernel function).
    """

    n_u: int
    kernel_kind: str | None = None  # the compiled rows of this class, or None (numpy only)

    @property
    @abstractmethod
    def labels(self) -> list[str]:
        """One name per row, for logs and plots."""

    @abstractmethod
    def values_batch(self, X: np.ndarray, T: np.ndarray) -> np.ndarray:
        """``h`` at ``K`` states and times: ``(K, m)``."""

    @abstractmethod
    def rows_batch(self, X: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CBF rows at ``K`` states and times: ``A (K, m, n_u)``, ``b (K, m)``."""

    def values(self, x: np.ndarray, t: float) -> np.ndarray:
        return self.values_batch(np.asarray(x, float)[None], np.array([t]))[0]

    def rows(self, x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        A, b = self.rows_batch(np.asarray(x, float)[None], np.array([t]))
        return A[0], b[0]

    @property
    def n_rows(self) -> int:
        return len(self.labels)

    def kernel_data(self):
        """This barrier's tables for its compiled rows (a :mod:`cbfrrt.planning.kernel_data`
        bundle), or ``None`` where the kernels do not cover this instance."""
        return None

    def kernel_fits(self, model) -> bool:
        """Whether the compiled rows of this barrier serve ``model`` (same input size)."""
        return self.n_u == model.n_u


class BarrierStack(Barrier):
    """Several barriers over the same input, concatenated row-wise."""

    def __init__(self, barriers: Sequence[Barrier]):
        self.barriers = [b for b in barriers if b.n_rows]
        n_us = {b.n_u for b in barriers}
        if len(n_us) > 1:
            raise ValueError(f"barriers disagree on the input size: {sorted(n_us)}")
        self.n_u = n_us.pop() if n_us else 0
        self._labels = [label for b in self.barriers for label in b.labels]

    @property
    def labels(self) -> list[str]:
        return self._labels

    def values_batch(self, X, T):
        if not self.barriers:
            return np.zeros((len(X), 0))
        return np.concatenate([b.values_batch(X, T) for b in self.barriers], axis=1)

    def rows_batch(self, X, T):
        if not self.barriers:
            return np.zeros((len(X), 0, self.n_u)), np.zeros((len(X), 0))
        parts = [b.rows_batch(X, T) for b in self.barriers]
        return (
            np.concatenate([p[0] for p in parts], axis=1),
            np.concatenate([p[1] for p in parts], axis=1),
        )


def no_discs() -> DiscTables:
    """The disc tables of a stack without discs (no rows)."""
    return DiscTables(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                        np.zeros((0, 2)), np.zeros(1, np.int64), np.zeros(0), np.zeros(2), 0,
                        cull_tables(np.zeros(0), np.zeros((0, 4)), np.zeros(0),
                                    np.zeros(1, np.int64)), np.zeros(0, np.int64))


def no_box() -> BoxTables:
    """The bounds of a stack without state bounds (no rows)."""
    return BoxTables(np.zeros(2), np.zeros(2), np.zeros(2), False, 0)


def box_tables(lo: np.ndarray, hi: np.ndarray, gains: np.ndarray) -> BoxTables:
    return BoxTables(np.ascontiguousarray(lo, float).copy(),
                       np.ascontiguousarray(hi, float).copy(), gains, True, 2 * len(lo))


class BoxBarrier(Barrier):
    r"""State bounds ``lo <= x_i <= hi`` for ``x' = u`` (first ``n`` components).

    :math:`h = x_i - lo_i` and :math:`h = hi_i - x_i`, rows
    :math:`u_i \ge -k (x_i - lo_i)` and :math:`-u_i \ge -k (hi_i - x_i)`.
    """

    kernel_kind = "box"

    def __init__(self, lo: np.ndarray, hi: np.ndarray, k: float, names: Sequence[str] | None = None):
        self.lo = np.asarray(lo, float).reshape(-1)
        self.hi = np.asarray(hi, float).reshape(-1)
        self.n_u = len(self.lo)
        self.k = float(k)
        n = self.n_u
        base = list(names) if names is not None else [f"x{i}" for i in range(n)]
        self._labels = [f"{s}>=lo" for s in base] + [f"{s}<=hi" for s in base]
        eye = np.eye(n)
        self._A = np.concatenate([eye, -eye])

    @property
    def labels(self):
        return self._labels

    def values_batch(self, X, T):
        X = np.asarray(X, float)[:, : self.n_u]
        return np.concatenate([X - self.lo, self.hi - X], axis=1)

    def h_dot(self, x, t, u):
        u = np.asarray(u, float)[: self.n_u]
        return np.concatenate([u, -u])

    def rows_batch(self, X, T):
        h = self.values_batch(X, T)
        return np.broadcast_to(self._A, (len(h),) + self._A.shape), -self.k * h

    def kernel_data(self) -> BoxTables:
        """:class:`~cbfrrt.planning.kernel_data.BoxTables` (gains ``(k,)``)."""
        return box_tables(self.lo, self.hi, np.array([self.k]))

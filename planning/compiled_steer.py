"""SafeSteer edges through the compiled kernels of :mod:`cbfrrt.planning.mobile.edge_kernel` and
:mod:`cbfrrt.planning.arm.edge_kernel`.

:func:`compile_steer` reads a planner's model, barrier stack and safety filter into the
arrays of one kernel, or returns ``None`` when the kernels do not cover them (the planner
then runs its numpy reference).  Covered:

* a :class:`~cbfrrt.planning.dynamics.SingleIntegrator` in the plane or a
  :class:`~cbfrrt.planning.dynamics.ConstantSpeedUnicycle` with the disc barrier of its
  model (:class:`~cbfrrt.planning.mobile.barriers.DiscBarrier` /
  :class:`~cbfrrt.planning.mobile.barriers.UnicycleDiscECBF`)
  over constant-velocity discs and time-stamped paths (higher-priority robots), optionally
  followed by its state bounds (:class:`~cbfrrt.planning.cbf.barriers.BoxBarrier` /
  :class:`~cbfrrt.planning.mobile.barriers.UnicycleBoxECBF`);
* a joint-space :class:`~cbfrrt.planning.dynamics.SingleIntegrator` with a
  :class:`~cbfrrt.planning.arm.barriers.CapsuleSphereBarrier` (tables of its Pinocchio model)
  followed by joint limits (:class:`~cbfrrt.planning.cbf.barriers.BoxBarrier`).

Each of these is an :class:`EdgeLayout` of :data:`LAYOUTS`: the model's ``kernel_kind``
and the barrier kinds (each barrier's ``kernel_kind``) in row order.  The model and every
barrier build their kernel bundles themselves (``kernel_data``); adding a barrier kind is
its class (``kernel_kind``, ``kernel_data``), its rows in the kernel, and its slot in a
layout.

Every QP that the exact forms do not decide is handed back here and solved by the
filter's configured backend (:meth:`cbfrrt.planning.cbf.safety_filter.SafetyFilter.solve`); the
kernel then resumes the edge with that answer.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

from cbfrrt.planning.arm.edge_kernel import edge_arm
from cbfrrt.planning.cbf.barriers import BarrierStack, no_box, no_discs
from cbfrrt.planning.cbf.safety_filter import (
    FEAS_TOL,
    KKT_2D_MAX_ROWS,
    KKT_TOL,
    POINT_TOL,
    PROJ_TOL,
    QPStatus,
)
from cbfrrt.planning.kernel_data import CapsuleTables, ChainTables, EdgeQuery, EdgeWork, QPTables
from cbfrrt.planning.mobile.edge_kernel import edge_planar
from cbfrrt.planning.mobile.obstacles import BUCKET_S
from cbfrrt.planning.steer_kernel import (
    C_CALLS,
    C_CLOSED,
    C_INFEAS,
    C_LAST,
    C_SKIP,
    EDGE_FALLBACK,
    EDGE_GOAL,
    EDGE_INFEASIBLE,
    EDGE_UNSAFE,
)

# The tolerances the compiled QP reads, in the order of planning.cbf.qp_kernel.qp_exact
KERNEL_TOLS = np.array([FEAS_TOL, PROJ_TOL, KKT_TOL, float(KKT_2D_MAX_ROWS), POINT_TOL])


@dataclass(frozen=True)
class Slot:
    """A barrier of a layout: its ``kernel_kind`` and the bundle that stands for it when
    the stack has none (``None``: required)."""

    kind: str
    empty: Callable | None = None


@dataclass(frozen=True)
class EdgeLayout:
    """An edge kernel and what it integrates: the model's ``kernel_kind`` (and state size,
    ``None``: any) and the barrier stack, slot by slot in row order.  ``fn(model,
    *barrier bundles, qp, edge, work, k, use_given)``."""

    fn: Callable
    model: str
    slots: tuple[Slot, ...]
    n_x: int | None = None
    cull: bool = False  # the first bundle is a DiscTables the kernel can cull

    def match(self, model, parts: list) -> list | None:
        """The stack's barriers slot by slot (``None`` for an absent optional one), or
        ``None`` where this layout does not cover ``model`` and ``parts``."""
        if getattr(model, "kernel_kind", None) != self.model:
            return None
        if self.n_x is not None and model.n_x != self.n_x:
            return None
        rest, found = list(parts), []
        for slot in self.slots:
            if rest and getattr(rest[0], "kernel_kind", None) == slot.kind:
                found.append(rest.pop(0))
            elif slot.empty is None:
                return None
            else:
                found.append(None)
        if rest or not all(p.kernel_fits(model) for p in found if p is not None):
            return None
        return found

    def bundles(self, found: list) -> list | None:
        """The barriers' kernel data (an absent one's empty bundle), or ``None`` where one
        of them is not covered."""
        out = []
        for slot, p in zip(self.slots, found, strict=True):
            data = slot.empty() if p is None else p.kernel_data()
            if data is None:
                return None
            out.append(data)
        return out


# Tried in order; the first that covers the model and stack is the kernel.
LAYOUTS = (
    EdgeLayout(edge_planar, "single_integrator", (Slot("discs", no_discs), Slot("box", no_box)),
               n_x=2, cull=True),
    EdgeLayout(edge_planar, "unicycle",
               (Slot("unicycle_discs", no_discs), Slot("unicycle_box", no_box)), cull=True),
    EdgeLayout(edge_arm, "single_integrator", (Slot("capsules"), Slot("box"))),
)


def _parts(barrier):
    if isinstance(barrier, BarrierStack):
        return list(barrier.barriers)
    return [barrier] if barrier.n_rows else []


def _edge_query(n_sub, dt, t0, steer, goal, r_goal2) -> EdgeQuery:
    """One edge's query, always of the same types (the compiled overload's)."""
    f64 = np.float64
    return EdgeQuery(int(n_sub), float(dt), float(t0),
                       np.ascontiguousarray(steer, f64).reshape(-1),
                       np.ascontiguousarray(goal, f64).reshape(-1), float(r_goal2))


_ENTRIES: dict = {}  # compiled overloads by (kernel, _layout_key of the arguments)


def _layout_key(x):
    """What numba's type of ``x`` depends on: a NamedTuple's fields in order, an array's
    dtype, dimensions, layout, writability and alignment, a scalar's Python type."""
    if isinstance(x, tuple):
        return (type(x), tuple(_layout_key(v) for v in x))
    if isinstance(x, np.ndarray):
        f = x.flags
        return (x.dtype.str, x.ndim, f.c_contiguous, f.f_contiguous, f.writeable, f.aligned)
    return type(x)


class CompiledSteer:
    """One model/barrier/filter triple as kernel bundles, and the edge loop around it."""

    def __init__(self, fn, model, tables: tuple, qp, n_sub: int):
        self.fn = fn
        self.model = model
        self.tables = (model.kernel_data(), *tables)  # the model's, then the barriers'
        self.qp = qp
        n_u, n_x = model.n_u, model.n_x
        rows = max(sum(t.n_rows for t in tables), 1)
        self.work = EdgeWork(
            X=np.empty((n_sub + 1, n_x)), A=np.zeros((rows, n_u)), b=np.zeros(rows),
            u_ref=np.zeros(n_u), cons=np.zeros((rows + 2 * n_u + 4, n_u + 3)),
            viol=np.zeros(rows), out=np.zeros(n_u), last_u=np.zeros(n_u),
            counters=np.zeros(5, np.int64),
            hb=np.zeros(rows),  # h of every row at the current sub-node
            hp=np.zeros(rows),  # ... and at the previous one
            u_given=np.zeros(n_u))
        self.counters = self.work.counters
        self.last_cut = False  # the latest edge ended before a sub-node with some h < 0
        self.kernel_time_s = 0.0  # wall time inside the kernel calls (not their fallbacks)
        # The filter's bounds and closed_form are fixed when it is built.
        self.qp_tables = QPTables(np.ascontiguousarray(qp.u_min, np.float64),
                                    np.ascontiguousarray(qp.u_max, np.float64),
                                    bool(qp.closed_form), KERNEL_TOLS)
        self.static = (*self.tables, self.qp_tables)
        # The compiled overload for exactly these argument types (compiled or loaded from
        # numba's cache now): calling it skips the dispatcher's typing of six bundles on
        # every call (~7 us). Every call's arguments have these types: the bundles above,
        # an EdgeQuery from _edge_query, the work buffers, an int and a bool.
        sample = (*self.static, _edge_query(n_sub, 0.0, 0.0, np.zeros(n_u), np.zeros(1), 0.0),
                  self.work, 0, False)
        key = (fn, _layout_key(sample))
        if key not in _ENTRIES:  # numba.typeof of the bundles costs ~5 ms: once per layout
            _ENTRIES[key] = fn.compile(tuple(numba.typeof(a) for a in sample))
        self.entry = _ENTRIES[key]

    def steer(self, x0, t0: float, steer, goal, r_goal2: float, n_sub: int, dt: float):
        """One edge: ``(X (k + 1, n_x) copy, reached, status)``; :attr:`last_cut` says
        whether it ended before a sub-node where some barrier turned negative."""
        qp, w = self.qp, self.work
        X = w.X
        if not 0 <= n_sub < len(X):  # the kernel writes X[:n_sub + 1] without bounds checks
            raise ValueError(f"n_sub = {n_sub}: this kernel's buffers hold 0..{len(X) - 1}")
        X[0] = x0
        edge = _edge_query(n_sub, dt, t0, steer, goal, r_goal2)
        static, entry = self.static, self.entry
        k, use_given, status = 0, False, QPStatus.SKIPPED
        reached = False
        while True:
            t_in = time.perf_counter()
            code, k, m = entry(*static, edge, w, k, use_given)
            self.kernel_time_s += time.perf_counter() - t_in
            use_given = False
            if code == EDGE_FALLBACK:
                self.flush()
                args = (w.u_ref.copy(), w.A[:m].copy(), w.b[:m].copy())
                res = qp.solve_undecided(*args)  # rows already scaled by the kernel
                if not res.status.ok:
                    status = res.status
                    break
                w.u_given[:] = res.u
                use_given = True
                continue
            if code == EDGE_INFEASIBLE:
                status = QPStatus.INFEASIBLE
            reached = code == EDGE_GOAL
            break
        self.last_cut = code == EDGE_UNSAFE
        return X[: k + 1].copy(), reached, status

    def flush(self):
        """The kernel's QP decisions so far into the filter's statistics and its last
        answer (before the filter solves a QP itself, and at the end of a plan)."""
        cnt, st = self.counters, self.qp.stats
        st.calls += int(cnt[C_CALLS])
        st.skipped += int(cnt[C_SKIP])
        st.closed_form += int(cnt[C_CLOSED])
        st.infeasible += int(cnt[C_INFEAS])
        if cnt[C_LAST] == 1:
            self.qp.set_last_solution(self.work.last_u.copy())
        elif cnt[C_LAST] == 2:
            self.qp.set_last_solution(None)
        cnt[:] = 0


_warm = False


def find_layout(model, barrier) -> tuple[EdgeLayout, list] | None:
    """The first layout of :data:`LAYOUTS` that covers ``model`` and ``barrier``, with the
    barriers' kernel bundles, or ``None``."""
    parts = _parts(barrier)
    for layout in LAYOUTS:
        found = layout.match(model, parts)
        data = None if found is None else layout.bundles(found)
        if data is not None:
            return layout, data
    return None


# Culling (planning.mobile.cull_kernel): a chunk's anchor radius [m] and duration [s], and
# the slack [input units] a left-out row keeps. Chosen: a robot at v_ref = 0.5 m/s and
# 50 sub-steps a second moves 0.25 m in 0.5 s, so a chunk spans about 25 sub-steps.
CULL_DELTA, CULL_T, CULL_EPS = 0.25, 0.5, 1e-6


def cull_params(model):
    """``CullTables.par`` for ``model``: the input norm the culling is sized for is twice
    the single integrator's reference speed, or the unicycle's whole turn-rate bound (the
    culled rows then hold for every admissible input)."""
    md = model.kernel_data()
    u_thresh = float(md.par[2]) if md.kind == 1 else 2.0 * float(md.par[0])
    return np.array([CULL_DELTA, CULL_T, BUCKET_S, u_thresh, CULL_EPS])


def compile_steer(model, barrier, qp, n_sub: int, cull: bool = True) -> CompiledSteer | None:
    """The kernel for this planner, or ``None`` where the kernels do not cover it.
    ``cull``: the planar kernels leave out the discs that cannot change a sub-step's
    decision (same tree; :mod:`cbfrrt.planning.mobile.cull_kernel`), where every path set
    comes with its time buckets (``PathDiscs.buckets``).

    The first call in a process compiles the kernels or loads them from numba's cache
    (:func:`warm_up`), so that no plan timer counts it."""
    global _warm
    found = find_layout(model, barrier)
    if found is None:
        return None
    if not _warm:
        _warm = True
        warm_up()
    layout, tables = found
    d = tables[0] if layout.cull else None
    if cull and d is not None and d.n_rows and len(d.cull.p_boff) == len(d.p_r2) + 1:
        tables[0] = tables[0]._replace(
            cull=tables[0].cull._replace(on=True, par=cull_params(model)))
    return CompiledSteer(layout.fn, model, tuple(tables), qp, n_sub)


def warm_up() -> None:
    """Compile (or load from numba's cache) both edge kernels now, with the argument types
    of real calls, outside any timed loop."""
    global _warm
    _warm = True
    from cbfrrt.planning.cbf.barriers import BoxBarrier
    from cbfrrt.planning.cbf.safety_filter import SafetyFilter
    from cbfrrt.planning.dynamics import SingleIntegrator
    from cbfrrt.planning.mobile.barriers import DiscBarrier
    from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs

    discs = ConstantVelocityDiscs(np.array([[1.0, 1.0]]), np.zeros((1, 2)), np.array([0.3]))
    box = BoxBarrier(-np.ones(2) * 5, np.ones(2) * 5, 1.0)
    bar = BarrierStack([DiscBarrier(discs, 1.0), box])
    qp = SafetyFilter(-np.ones(2), np.ones(2), closed_form=True)
    for cull in (False, True):  # the two overloads (culling on and off) of real calls
        planar = compile_steer(SingleIntegrator(2, 0.5), bar, qp, 2, cull=cull)
        planar.steer(np.zeros(2), 0.0, np.array([1.0, 0.0]), np.array([3.0, 3.0]), 0.01, 2, 0.1)
    n, nJ, P, S = 2, 2, 2, 1
    Mj = np.zeros((nJ, 4, 4))
    Mj[:] = np.eye(4)
    i64 = np.int64
    chain = ChainTables(np.array([-1, 0], i64), np.arange(nJ, dtype=i64), Mj,
                          np.array([1, 1], i64), np.zeros((P, 3)), np.arange(n, dtype=i64),
                          np.ones((P, n)))
    caps = CapsuleTables(np.zeros(n), np.arange(n, dtype=i64), chain, np.full((S, 3), 9.0),
                           np.ones((1, S)), np.ones((1, S)), np.ones((1, S)), 1.0,
                           np.zeros((nJ, 3, 4)), np.zeros((P, 3)), np.zeros((P, 3, n)), S,
                           np.zeros((S, 3)), False, np.zeros((S, 3)))
    arm = CompiledSteer(edge_arm, SingleIntegrator(n, 0.5), (caps, box.kernel_data()), qp, 2)
    arm.steer(np.zeros(n), 0.0, np.array([1.0, 0.0]), np.array([3.0, 3.0]), 0.01, 2, 0.1)
    arm.counters[:] = 0
    planar.counters[:] = 0

"""SafeSteer edges through the compiled kernels of :mod:`cbfrrt.planning.kernels`.

:func:`compile_steer` reads a planner's model, barrier stack and safety filter into the
arrays of one kernel, or returns ``None`` when the kernels do not cover them (the planner
then runs its numpy reference).  Covered:

* a :class:`~cbfrrt.planning.dynamics.SingleIntegrator` in the plane or a
  :class:`~cbfrrt.planning.dynamics.ConstantSpeedUnicycle` with the disc barrier of its model
  (:class:`~cbfrrt.planning.barriers.DiscBarrier` / :class:`~cbfrrt.planning.barriers.UnicycleDiscECBF`)
  over constant-velocity discs and time-stamped paths (higher-priority robots), optionally
  followed by its state bounds (:class:`~cbfrrt.planning.barriers.BoxBarrier` /
  :class:`~cbfrrt.planning.barriers.UnicycleBoxECBF`);
* a joint-space :class:`~cbfrrt.planning.dynamics.SingleIntegrator` with a
  :class:`~cbfrrt.planning.arm_barriers.CapsuleSphereBarrier` (tables of its Pinocchio model),
  optionally followed by joint limits (:class:`~cbfrrt.planning.barriers.BoxBarrier`).

Every QP that the exact forms do not decide is handed back here and solved by the
filter's configured backend (:meth:`cbfrrt.planning.safety_filter.SafetyFilter.solve`); the
kernel then resumes the edge with that answer.
"""

from __future__ import annotations

import time

import numpy as np

from cbfrrt.planning import kernels as K
from cbfrrt.planning.arm_barriers import CapsuleSphereBarrier
from cbfrrt.planning.barriers import (
    BarrierStack,
    BoxBarrier,
    DiscBarrier,
    UnicycleBoxECBF,
    UnicycleDiscECBF,
)
from cbfrrt.planning.dynamics import ConstantSpeedUnicycle, SingleIntegrator
from cbfrrt.planning.obstacles import ConstantVelocityDiscs, DiscUnion, PathDiscs
from cbfrrt.planning.safety_filter import (
    FEAS_TOL,
    KKT_2D_MAX_ROWS,
    KKT_TOL,
    POINT_TOL,
    PROJ_TOL,
    QPStatus,
)

# The tolerances the compiled QP reads, in the order of planning.kernels.qp_exact
KERNEL_TOLS = np.array([FEAS_TOL, PROJ_TOL, KKT_TOL, float(KKT_2D_MAX_ROWS), POINT_TOL])


def _parts(barrier):
    if isinstance(barrier, BarrierStack):
        return list(barrier.barriers)
    return [barrier] if barrier.n_rows else []


def _disc_arrays(discs):
    """Constant-velocity discs then path discs as arrays, or ``None`` (another order or
    another kind of disc set)."""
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
    return (np.ascontiguousarray(c, float), np.ascontiguousarray(v, float), r ** 2,
            np.concatenate(ts) if ts else np.zeros(0),
            np.ascontiguousarray(np.concatenate(xs), float) if xs else np.zeros((0, 2)),
            np.array(off, np.int64), np.array(pr, float) ** 2)


class CompiledSteer:
    """One model/barrier/filter triple as kernel arguments, and the edge loop around it."""

    def __init__(self, kind: str, args: tuple, model, qp, n_rows: int, n_sub: int):
        self.kind = kind
        self.args = args
        self.model = model
        self.qp = qp
        n_u, n_x = model.n_u, model.n_x
        self.X = np.empty((n_sub + 1, n_x))
        self.A = np.zeros((max(n_rows, 1), n_u))
        self.b = np.zeros(max(n_rows, 1))
        self.u_ref = np.zeros(n_u)
        self.cons = np.zeros((max(n_rows, 1) + 2 * n_u + 4, n_u + 3))
        self.viol = np.zeros(max(n_rows, 1))
        self.out = np.zeros(n_u)
        self.last_u = np.zeros(n_u)
        self.u_given = np.zeros(n_u)
        self.counters = np.zeros(5, np.int64)
        self.hb = np.zeros(max(n_rows, 1))  # h of every row at the current sub-node
        self.hp = np.zeros(max(n_rows, 1))  # ... and at the previous one
        self.last_cut = False  # the latest edge ended before a sub-node with some h < 0
        self.kernel_time_s = 0.0  # wall time inside the kernel calls (not their fallbacks)
        self.fn = K.edge_planar if kind in ("si", "unicycle") else K.edge_arm

    def _call(self, k, n_sub, dt, t0, steer, goal, r_goal2, use_given):
        tail = (self.qp.u_min, self.qp.u_max, self.qp.closed_form, KERNEL_TOLS, self.u_given,
                use_given)
        bufs = (self.A, self.b, self.u_ref, self.cons, self.viol, self.out, self.last_u,
                self.counters, self.hb, self.hp)
        if self.kind == "arm":
            speed, tables, work = self.args
            return self.fn(self.X, k, n_sub, dt, t0, steer, speed, goal, r_goal2, *tables,
                           *tail, *work, *bufs)
        a = self.args
        return self.fn(a[0], self.X, k, n_sub, dt, t0, steer, a[1], goal, r_goal2, *a[2:],
                       *tail, *bufs)

    def steer(self, x0, t0: float, steer, goal, r_goal2: float, n_sub: int, dt: float):
        """One edge: ``(X (k + 1, n_x) copy, reached, status)``; :attr:`last_cut` says
        whether it ended before a sub-node where some barrier turned negative."""
        qp, X = self.qp, self.X
        X[0] = x0
        steer = np.atleast_1d(np.asarray(steer, float))
        k, use_given, status = 0, False, QPStatus.SKIPPED
        reached = False
        while True:
            t_in = time.perf_counter()
            code, k, m = self._call(k, n_sub, dt, t0, steer, goal, r_goal2, use_given)
            self.kernel_time_s += time.perf_counter() - t_in
            use_given = False
            if code == K.EDGE_FALLBACK:
                self.flush()
                args = (self.u_ref.copy(), self.A[:m].copy(), self.b[:m].copy())
                res = qp.solve_undecided(*args)  # rows already scaled by the kernel
                if not res.status.ok:
                    status = res.status
                    break
                self.u_given[:] = res.u
                use_given = True
                continue
            if code == K.EDGE_INFEASIBLE:
                status = QPStatus.INFEASIBLE
            reached = code == K.EDGE_GOAL
            break
        self.last_cut = code == K.EDGE_UNSAFE
        return X[: k + 1].copy(), reached, status

    def flush(self):
        """The kernel's QP decisions so far into the filter's statistics and its last
        answer (before the filter solves a QP itself, and at the end of a plan)."""
        cnt, st = self.counters, self.qp.stats
        st.calls += int(cnt[K.C_CALLS])
        st.skipped += int(cnt[K.C_SKIP])
        st.closed_form += int(cnt[K.C_CLOSED])
        st.infeasible += int(cnt[K.C_INFEAS])
        if cnt[K.C_LAST] == 1:
            self.qp.set_last_solution(self.last_u.copy())
        elif cnt[K.C_LAST] == 2:
            self.qp.set_last_solution(None)
        cnt[:] = 0


def _planar(model, parts):
    if isinstance(model, ConstantSpeedUnicycle):
        disc_t, box_t, kind = UnicycleDiscECBF, UnicycleBoxECBF, "unicycle"
    elif isinstance(model, SingleIntegrator) and model.n_x == 2:
        disc_t, box_t, kind = DiscBarrier, BoxBarrier, "si"
    else:
        return None
    disc = box = None
    rest = list(parts)
    if rest and type(rest[0]) is disc_t:
        disc = rest.pop(0)
    if rest and type(rest[0]) is box_t:
        box = rest.pop(0)
    if rest:
        return None
    if kind == "si":
        if (disc is not None and disc.n_u != 2) or (box is not None and box.n_u != 2):
            return None
        gains = np.array([disc.k if disc is not None else 0.0,
                          box.k if box is not None else 0.0])
        par = np.array([model.v_ref])
    else:
        if any(p.v != model.v for p in (disc, box) if p is not None):
            return None
        gains = np.array([model.v,
                          disc.k1 if disc is not None else 0.0, disc.k2 if disc is not None else 0.0,
                          box.k1 if box is not None else 0.0, box.k2 if box is not None else 0.0])
        par = np.array([model.v, model.heading_gain, model.omega_max])
    arrays = _disc_arrays(disc.discs) if disc is not None else (
        np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 2)),
        np.zeros(1, np.int64), np.zeros(0))
    if arrays is None:
        return None
    if box is not None:
        lo, hi = box.lo, box.hi
        boxv = np.array([lo[0], lo[1], hi[0], hi[1]], float)
    else:
        boxv = np.zeros(4)
    n_rows = len(arrays[2]) + len(arrays[6]) + (4 if box is not None else 0)
    code = 1 if kind == "unicycle" else 0
    return kind, (code, par, *arrays, gains, boxv, box is not None), n_rows


def _arm(model, parts):
    if not (isinstance(model, SingleIntegrator) and parts
            and type(parts[0]) is CapsuleSphereBarrier):
        return None
    caps, rest = parts[0], parts[1:]
    box = None
    if rest and type(rest[0]) is BoxBarrier:
        box = rest.pop(0)
    if rest or caps.n_u != model.n_u or (box is not None and box.n_u != model.n_u):
        return None
    if box is None:
        return None  # the kernel always emits the joint-limit rows
    n_u = model.n_u
    tables = (*caps.kernel_tables(), box.lo.copy(), box.hi.copy(), box.k)
    nJ, P = len(tables[2]), len(tables[5])
    work = (np.zeros((nJ, 3, 4)), np.zeros((P, 3)), np.zeros((P, 3, n_u)))
    n_rows = caps.n_rows + 2 * n_u
    return "arm", (model.v_ref, tables, work), n_rows


_warm = False


def compile_steer(model, barrier, qp, n_sub: int) -> CompiledSteer | None:
    """The kernel for this planner, or ``None`` where the kernels do not cover it.

    The first call in a process compiles the kernels or loads them from numba's cache
    (:func:`warm_up`), so that no plan timer counts it."""
    global _warm
    parts = _parts(barrier)
    found = _planar(model, parts) or _arm(model, parts)
    if found is None:
        return None
    if not _warm:
        _warm = True
        warm_up()
    kind, args, n_rows = found
    return CompiledSteer(kind, args, model, qp, n_rows, n_sub)


def warm_up() -> None:
    """Compile (or load from numba's cache) both edge kernels now, with the argument types
    of real calls, outside any timed loop."""
    global _warm
    _warm = True
    from cbfrrt.planning.barriers import BoxBarrier, DiscBarrier
    from cbfrrt.planning.obstacles import ConstantVelocityDiscs
    from cbfrrt.planning.safety_filter import SafetyFilter

    discs = ConstantVelocityDiscs(np.array([[1.0, 1.0]]), np.zeros((1, 2)), np.array([0.3]))
    bar = BarrierStack([DiscBarrier(discs, 1.0), BoxBarrier(-np.ones(2) * 5, np.ones(2) * 5, 1.0)])
    qp = SafetyFilter(-np.ones(2), np.ones(2), closed_form=True)
    planar = compile_steer(SingleIntegrator(2, 0.5), bar, qp, 2)
    planar.steer(np.zeros(2), 0.0, np.array([1.0, 0.0]), np.array([3.0, 3.0]), 0.01, 2, 0.1)
    n, nJ, P, S = 2, 2, 2, 1
    Mj = np.zeros((nJ, 4, 4))
    Mj[:] = np.eye(4)
    i64 = np.int64
    tables = (np.zeros(n), np.arange(n, dtype=i64), np.array([-1, 0], i64),
              np.arange(nJ, dtype=i64), Mj, np.array([1, 1], i64), np.zeros((P, 3)),
              np.arange(n, dtype=i64), np.ones((P, n)), np.full((S, 3), 9.0),
              np.ones((1, S)), np.ones((1, S)), np.ones((1, S)), 1.0,
              -np.ones(n), np.ones(n), 1.0)
    work = (np.zeros((nJ, 3, 4)), np.zeros((P, 3)), np.zeros((P, 3, n)))
    arm = CompiledSteer("arm", (0.5, tables, work), SingleIntegrator(n, 0.5), qp, S + 2 * n, 2)
    arm.steer(np.zeros(n), 0.0, np.array([1.0, 0.0]), np.array([3.0, 3.0]), 0.01, 2, 0.1)
    arm.counters[:] = 0
    planar.counters[:] = 0

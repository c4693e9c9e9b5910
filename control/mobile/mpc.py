"""CBF-MPC for the point robot ``p_{k+1} = p_k + dt u_k`` (paper eq. 13, Part I).

Pure computation: no I/O, no drawing, no MuJoCo.  Units: metres, seconds, m/s.

Each step solves a QP in the ``2N`` inputs alone (states condensed): tracking cost, input
and state bounds, and discrete-time CBF rows for the moving discs that can matter within
the horizon, linearised about the previous solution shifted by one step.  Feasible
answers keep ``h(x_k) >= (1 - gamma)^k h(p_0)`` over the predicted horizon.  When the
unconstrained minimiser is feasible no solver runs; otherwise ProxQP or the compiled
active-set solver (DAQP when it does not converge), the answer polished on its active
set (exact, the same bit for bit).  An infeasible step falls back to the first-order
safety filter, then to the least-violating input, then to braking; every path is counted
in :attr:`CBFMPC.stats`.  Other robots enter as discs (:func:`predicted_discs`,
:func:`horizon_discs`).

The problem, the guarantee and its proof, the disc exclusion test: docs/derivations.md
("CBF-MPC"); the measurements behind the solver settings: docs/performance.md.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass

import numpy as np

from cbfrrt.control.mobile import mpc_kernel as _k
from cbfrrt.control.mobile.mpc_qp import (
    QP_INFEASIBLE,
    QP_NOT_CONVERGED,
    QP_SOLVED,
    dual_active_set,
)
from cbfrrt.planning.cbf.barriers import BarrierStack, BoxBarrier
from cbfrrt.planning.cbf.safety_filter import (  # noqa: F401  (polish: the reference)
    RECOVER_WEIGHT,
    SafetyFilter,
    least_violation,
    polish,
)
from cbfrrt.planning.mobile.barriers import DiscBarrier
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscSet, PathDiscs

_INF_PROX = 1e20
_INF_DAQP = 1e30
SHORTCUT_TOL = 1e-12  # slack when accepting the unconstrained minimiser
COMPILED_MAX_ITER = 200  # adds and drops of the compiled active-set solver (a few typical)


class MPCStatus(enum.StrEnum):
    SOLVED = "solved"
    INFEASIBLE = "infeasible"
    NOT_CONVERGED = "not_converged"


FALLBACKS = ("none", "safety_filter", "recover", "brake")


@dataclass
class MPCResult:
    u0: np.ndarray  # (2,) input to apply now [m/s]
    U: np.ndarray  # (N, 2) planned inputs [m/s]
    X_pred: np.ndarray  # (N+1, 2) predicted positions at t0 + k dt [m], X_pred[0] = p0
    status: MPCStatus
    solve_time_s: float  # wall time of the step: compiled rows, solver, fallback (batched:
    # this robot's share of the compiled call); the disc predictions are not included
    n_constraints: int  # general rows handed to the QP (CBF + state bounds), box excluded
    fallback_used: str  # "none" | "safety_filter" | "recover" | "brake"
    solver: str = ""  # "unconstrained" (exact shortcut), "proxsuite", "daqp", "" (none)
    n_discs: int = 0  # discs given
    n_discs_used: int = 0  # discs whose rows were built (not excluded as far)
    linearised_about: str = ""  # "previous" (shifted previous solution) | "reference"


@dataclass(frozen=True)
class MPCOptions:
    """Solver settings and exact reductions of :class:`CBFMPC` (its docstring)."""

    eps: float = 1e-9
    max_iter: int = 30
    fallback_k: float | None = None
    exclude_far: bool = True
    drop_inactive: bool = True
    shortcut: bool = True


@dataclass
class MPCStats:
    calls: int = 0
    shortcut: int = 0  # unconstrained minimiser feasible: no solver call
    qp_solves: int = 0
    daqp_rescues: int = 0  # ProxQP did not converge, DAQP classified/solved
    polish_rejected: int = 0  # no exact active-set answer passed the KKT test
    solved: int = 0
    infeasible: int = 0
    not_converged: int = 0
    fallback_safety_filter: int = 0
    fallback_recover: int = 0  # no input kept every row: the least-violating one
    fallback_brake: int = 0
    discs_seen: int = 0
    discs_excluded: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _as_weight(w, name: str) -> np.ndarray:
    w = np.asarray(w, float)
    if w.ndim == 0:
        w = float(w) * np.eye(2)
    elif w.shape == (2,):
        w = np.diag(w)
    if w.shape != (2, 2) or not np.allclose(w, w.T):
        raise ValueError(f"{name} must be a scalar, a (2,) diagonal or a symmetric (2, 2) matrix")
    if np.linalg.eigvalsh(w).min() < 0:
        raise ValueError(f"{name} must be positive semidefinite")
    return w


class _ProxBackend:
    name = "proxsuite"

    def __init__(self, H, lb, ub, eps, max_iter):
        import proxsuite

        self._px = proxsuite
        self.H, self.lb, self.ub = H, lb, ub
        self.eps, self.max_iter = eps, max_iter
        self._qps: dict[int, object] = {}
        self._solved = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED

    def solve(self, g, C, l, u):
        m = len(l)
        qp = self._qps.get(m)
        Cm, lm, um = (C, l, u) if m else (None, None, None)
        if qp is None:
            qp = self._px.proxqp.dense.QP(len(g), 0, m, True)
            qp.settings.eps_abs = self.eps
            qp.settings.eps_rel = 0.0
            qp.settings.max_iter = self.max_iter
            qp.settings.max_iter_in = self.max_iter  # inner loop too: a hard case can take
            # thousands of inner iterations inside a bounded number of outer ones
            qp.settings.verbose = False
            # Without the duality-gap test ProxQP can stop with a multiplier on a row
            # that is not tight (residuals small, solution off by ~1e-6).
            qp.settings.check_duality_gap = True
            qp.settings.eps_duality_gap_abs = self.eps
            qp.settings.eps_duality_gap_rel = 0.0
            qp.init(self.H, g, None, None, Cm, lm, um, self.lb, self.ub)
            qp.solve()
            self._qps[m] = qp
        else:
            if m:
                qp.update(g=g, C=C, l=l, u=u, update_preconditioner=False)
            else:
                qp.update(g=g, update_preconditioner=False)
            qp.solve()
        res = qp.results
        status = MPCStatus.SOLVED if res.info.status == self._solved else MPCStatus.NOT_CONVERGED
        return np.array(res.x), status


class _DAQPBackend:
    name = "daqp"

    def __init__(self, H, lb, ub, eps, max_iter):
        import daqp

        self._daqp = daqp
        self.H, self.lb, self.ub = np.ascontiguousarray(H), lb, ub
        self.eps = eps

    def solve(self, g, C, l, u):
        m = len(l)
        n = len(g)
        u = np.where(u >= _INF_PROX, _INF_DAQP, u)
        bupper = np.concatenate([self.ub, u])
        blower = np.concatenate([self.lb, l])
        sense = np.zeros(n + m, dtype=np.int32)
        A = np.ascontiguousarray(C) if m else np.zeros((0, n))
        x, _, flag, _ = self._daqp.solve(self.H, g, A, bupper, blower, sense,
                                         primal_tol=self.eps, dual_tol=self.eps)
        if flag >= 1:
            return np.asarray(x, float), MPCStatus.SOLVED
        if flag == -1:
            return np.asarray(x, float), MPCStatus.INFEASIBLE
        return np.asarray(x, float), MPCStatus.NOT_CONVERGED


class _CompiledBackend:
    """:func:`cbfrrt.control.mobile.mpc_qp.dual_active_set` (what the batched step runs
    inside its compiled call)."""

    name = "compiled"
    max_iter = COMPILED_MAX_ITER

    def __init__(self, H, lb, ub, eps, max_iter):
        self.Hinv, self.lb, self.ub = np.linalg.inv(H), lb, ub

    def solve(self, g, C, l, u):
        x = np.empty(len(g))
        code = dual_active_set(self.Hinv, g, np.ascontiguousarray(C).reshape(len(l), len(g)),
                               l, u, self.lb, self.ub, self.max_iter, x)
        return x, _QP_STATUS[code]


_QP_STATUS = {QP_SOLVED: MPCStatus.SOLVED, QP_INFEASIBLE: MPCStatus.INFEASIBLE,
              QP_NOT_CONVERGED: MPCStatus.NOT_CONVERGED}
_BACKENDS = {"proxsuite": _ProxBackend, "daqp": _DAQPBackend, "compiled": _CompiledBackend}


class CBFMPC:
    """CBF-MPC tracker for the point robot ``p_{k+1} = p_k + dt u_k`` (module docstring).

    Args:
        dt: control step [s].
        horizon: ``N`` (paper: 3).
        u_max: input bound, scalar or ``(2,)``: ``|u_i| <= u_max_i`` [m/s] (paper: 5).
        state_lo, state_hi: state bounds ``(2,)`` [m], both or neither (paper: -2, 8).
        Q, R, P: stage state, input and terminal weights (scalar, diagonal ``(2,)`` or
            ``(2, 2)``); defaults ``Q = I``, ``R = 0.1 I``, ``P = Q``.
        gamma: DCBF decay rate in ``(0, 1]``: ``h_{k+1} >= (1 - gamma) h_k``.
        backend: ``"proxsuite"`` (default), ``"daqp"`` or ``"compiled"`` (the dual
            active-set method of :mod:`cbfrrt.control.mobile.mpc_qp`; DAQP classifies what
            it does not solve, as for ProxSuite).
        options: :class:`MPCOptions`:

            * ``eps``: absolute solver tolerance (rows are unit-normalised).
            * ``max_iter``: ProxQP outer and inner iteration limit before DAQP classifies
              the problem.
            * ``fallback_k``: gain ``k`` of the fallback filter's ``h' + k h >= 0``;
              default ``-ln(1 - gamma) / dt``, the continuous rate of the same decay
              (``k = 1/dt`` large when ``gamma = 1``).
            * ``exclude_far``: leave out discs that provably cannot matter (exact).
            * ``drop_inactive``: drop rows that hold on the whole input box (exact).
            * ``shortcut``: return the unconstrained minimiser without a solve when it is
              feasible.

    The horizon, step, decay rate and every fixed array of the compiled step live in one
    place, :attr:`config` (:class:`cbfrrt.control.mobile.mpc_kernel.MPCConfig`); :attr:`N`,
    :attr:`dt` and :attr:`gamma` read it.
    """

    def __init__(
        self,
        dt: float = 0.02,
        horizon: int = 3,
        u_max=5.0,
        state_lo=None,
        state_hi=None,
        Q=1.0,
        R=0.1,
        P=None,
        gamma: float = 0.1,
        backend: str = "proxsuite",
        *,
        options: MPCOptions | None = None,
    ):
        opt = MPCOptions() if options is None else options
        dt_in, dt = dt, float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be positive, got {dt_in}")
        N = int(horizon)
        if N < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self._set_bounds(u_max, state_lo, state_hi)
        gamma_in, gamma = gamma, float(gamma)
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma_in}")
        if backend not in _BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; choose from {sorted(_BACKENDS)}")
        self.backend_name = backend
        self.Q = _as_weight(Q, "Q")
        self.R = _as_weight(R, "R")
        self.P = self.Q.copy() if P is None else _as_weight(P, "P")
        fallback_k = opt.fallback_k
        if fallback_k is None:
            fallback_k = 1.0 / dt if gamma >= 1.0 else -math.log1p(-gamma) / dt
        self.fallback_k = float(fallback_k)

        n = 2 * N
        self.n_var = n
        H = self._condense(dt, N)
        self._ub = np.tile(self.u_max, N)
        self._lb = -self._ub
        # CBF row structure: coefficient of u_i in row k (k, i = 0..N-1).
        self._le = np.tril(np.ones((N, N)))[None, :, :, None]  # i <= k
        self._lt = np.tril(np.ones((N, N)), -1)[None, :, :, None]  # i < k
        self._kk = np.arange(N + 1, dtype=float)
        self._step = dt * float(np.linalg.norm(self.u_max))  # s: longest step [m]
        self._reach = dt * np.outer(np.arange(1, N + 1), self.u_max).reshape(-1)  # (2N,)
        bounded = self.state_lo is not None
        self._lo_arr = self.state_lo if bounded else np.zeros(2)
        self._hi_arr = self.state_hi if bounded else np.zeros(2)
        # Buffers of the compiled step (grown when a call brings more discs).
        self._A_buf = np.empty((8 * N + n, n))
        self._lo_buf, self._up_buf = np.empty(len(self._A_buf)), np.empty(len(self._A_buf))
        self._Xbar = np.empty((N + 1, 2))
        self._no_prev = np.zeros((N, 2))
        self.config = _k.MPCConfig(
            N, dt, gamma, self._Gx, self._Gu, self._Hinv, self._ub, self._reach, self._step,
            self._S, bounded, self._lo_arr, self._hi_arr, opt.exclude_far, opt.drop_inactive,
            opt.shortcut, SHORTCUT_TOL)

        eps, max_iter = opt.eps, opt.max_iter
        self._backend = _BACKENDS[backend](H, self._lb, self._ub, eps, max_iter)
        self._polish_tol = max(1e3 * eps, 1e-7)  # tight-row test on the solver's answer
        self._eps = eps
        self._checker = (
            _DAQPBackend(H, self._lb, self._ub, eps, max_iter) if backend != "daqp" else None
        )
        # the fallback filter's solver: DAQP beside the compiled QP (the one that rescues it)
        self._filter = SafetyFilter(-self.u_max, self.u_max,
                                    backend="daqp" if backend == "compiled" else backend)
        self.stats = MPCStats()
        self.reset()

    def _set_bounds(self, u_max, state_lo, state_hi) -> None:
        """The input box and the state bounds (``None``: not bounded), checked."""
        self.u_max = np.broadcast_to(np.asarray(u_max, float), (2,)).copy()
        if np.any(~np.isfinite(self.u_max)) or np.any(self.u_max <= 0):
            raise ValueError(f"u_max must be positive and finite, got {u_max}")
        if (state_lo is None) != (state_hi is None):
            raise ValueError("give both state_lo and state_hi, or neither")
        if state_lo is not None:
            self.state_lo = np.broadcast_to(np.asarray(state_lo, float), (2,)).copy()
            self.state_hi = np.broadcast_to(np.asarray(state_hi, float), (2,)).copy()
            if np.any(self.state_lo >= self.state_hi):
                raise ValueError("state bounds must satisfy state_lo < state_hi")
        else:
            self.state_lo = self.state_hi = None

    def _condense(self, dt: float, N: int) -> np.ndarray:
        """The condensed problem in ``U``: ``S``, the cost's ``Gx``, ``Gu``, the Hessian
        ``H`` (returned, also :attr:`H`) and its inverse."""
        n = 2 * N
        self._S = dt * np.kron(np.tril(np.ones((N, N))), np.eye(2))  # X[1:] = p0 + S U
        Qbar = np.zeros((n, n))
        Rbar = np.zeros((n, n))
        for k in range(N):
            sl = slice(2 * k, 2 * k + 2)
            Qbar[sl, sl] = self.P if k == N - 1 else self.Q
            Rbar[sl, sl] = self.R
        H = 2.0 * (self._S.T @ Qbar @ self._S + Rbar)
        H = 0.5 * (H + H.T)
        try:
            np.linalg.cholesky(H)
        except np.linalg.LinAlgError as exc:
            msg = "the cost is not strictly convex in U: R must be positive definite"
            raise ValueError(msg) from exc
        self.H = H
        self._Hinv = np.linalg.inv(H)
        self._Gx = 2.0 * self._S.T @ Qbar  # g = Gx (1 p0 - Xref) - Gu Uref
        self._Gu = 2.0 * Rbar
        return H

    # ------------------------------------------------------------------ public

    @property
    def N(self) -> int:
        """The horizon (:attr:`config`)."""
        return self.config.horizon

    @property
    def dt(self) -> float:
        """The control step [s] (:attr:`config`)."""
        return self.config.dt

    @property
    def gamma(self) -> float:
        """The DCBF decay rate (:attr:`config`)."""
        return self.config.gamma

    @property
    def polish_tol(self) -> float:
        """The tight-row tolerance of the polish (:meth:`exact_answer`)."""
        return self._polish_tol

    @property
    def backend(self):
        """The QP backend the MPC solves with (``solve(g, C, lo, up) -> (U, status)``)."""
        return self._backend

    def reset(self) -> None:
        """Forget the previous solution (the next call linearises about the reference)."""
        self._prev_U: np.ndarray | None = None
        self._prev_t: float | None = None

    def rollout(self, p0, U) -> np.ndarray:
        """Positions ``(N+1, 2)`` of ``p_{k+1} = p_k + dt u_k`` from ``p0``."""
        U = np.ascontiguousarray(U, dtype=float).reshape(-1, 2)
        X = np.empty((len(U) + 1, 2))
        p0 = np.asarray(p0, float).reshape(2)
        _k.rollout_into(float(p0[0]), float(p0[1]), U, self.dt, X)
        return X

    def predicted_centres(self, discs: DiscSet | None, t0: float) -> tuple[np.ndarray, np.ndarray]:
        """Disc centres ``(M, N+1, 2)`` at ``t0 + k dt`` and radii ``(M,)`` (what the MPC
        sees of a disc set: its predicted positions at the horizon's sample times)."""
        if discs is None or len(discs.radii) == 0:
            return np.zeros((0, self.N + 1, 2)), np.zeros(0)
        times = float(t0) + self.dt * self._kk
        pos, _ = discs.state_batch(times)
        return np.ascontiguousarray(np.swapaxes(pos, 0, 1)), np.asarray(discs.radii, float)

    def solve(
        self,
        p0,
        t0: float,
        ref_points,
        ref_inputs,
        discs: DiscSet | None = None,
    ) -> MPCResult:
        """One MPC step.

        Args:
            p0: current position ``(2,)`` [m] at time ``t0`` [s].
            ref_points: ``(N+1, 2)`` reference positions at ``t0 + k dt`` [m]
                (``ref_points[0]`` is not used: ``x_0 = p0``).
            ref_inputs: ``(N, 2)`` reference inputs [m/s].
            discs: moving discs (radii include the robot's radius), or ``None``.
        """
        t_call = time.perf_counter()
        centres, radii = self.predicted_centres(discs, t0)
        return self.solve_centres(p0, t0, ref_points, ref_inputs, centres, radii, t_call)

    def solve_centres(self, p0, t0: float, ref_points, ref_inputs, centres, radii,
                      t_call: float | None = None) -> MPCResult:
        """:meth:`solve` with the discs given as :meth:`predicted_centres` ``(M, N+1, 2)``
        and radii ``(M,)`` (the closed loop builds them without disc-set objects).

        The fallback filter sees each disc at ``centres[:, 0]`` moving at its predicted
        velocity over the first step, ``(centres[:, 1] - centres[:, 0]) / dt``.
        """
        if t_call is None:
            t_call = time.perf_counter()
        N = self.N
        p0 = np.ascontiguousarray(p0, dtype=float).reshape(-1)
        ref_points = np.ascontiguousarray(ref_points, dtype=float)
        ref_inputs = np.ascontiguousarray(ref_inputs, dtype=float)
        centres = np.ascontiguousarray(centres, dtype=float)
        radii = np.ascontiguousarray(radii, dtype=float).reshape(-1)
        M = len(radii)
        if (p0.shape != (2,) or ref_points.shape != (N + 1, 2) or ref_inputs.shape != (N, 2)
                or centres.shape != (M, N + 1, 2)):
            self._shape_error(p0, ref_points, ref_inputs, centres, M)
        t0 = float(t0)

        # Linearisation trajectory (module docstring): built by the kernel.
        warm = self.warm_start_ok(t0)
        rows = M * N + self.n_var
        if rows > len(self._A_buf):
            self._A_buf = np.empty((rows, self.n_var))
            self._lo_buf, self._up_buf = np.empty(rows), np.empty(rows)
        A_buf, lo_buf, up_buf = self._A_buf, self._lo_buf, self._up_buf
        inp = _k.MPCInputs(p0, ref_points, ref_inputs, self._prev_U if warm else self._no_prev,
                           warm)
        discs = _k.Discs(centres, radii)
        out = _k.MPCBuffers(A_buf, lo_buf, up_buf, np.empty(self.n_var), np.empty(self.n_var),
                            self._Xbar)
        code, m, n_used = _k.mpc_prepare(self.config, inp, discs, out)
        return self.finish(code, m, n_used, inp, t0, discs, out, t_call)

    @property
    def previous_solution(self) -> np.ndarray | None:
        """``U (N, 2)`` of the last solved step (``None`` after :meth:`reset`)."""
        return self._prev_U

    @property
    def previous_time(self) -> float | None:
        """The time of :attr:`previous_solution`'s step (``None`` after :meth:`reset`)."""
        return self._prev_t

    def exact_answer(self, g, C, lo, up, U):
        """The polished answer (:func:`polish`, compiled) of the solver's ``U`` to the QP
        ``min 1/2 z^T H z + g^T z``, ``lo <= C z <= up``, the input box, else of DAQP's;
        ``U`` itself (counted in ``stats.polish_rejected``) when neither passes."""
        z = np.empty(len(g))
        args = (self.H, g, C, lo, up, self._lb, self._ub)
        if _k.polish_active_set(*args, U, self._polish_tol, z):
            return z
        if self._checker is not None:
            U2, status2 = self._checker.solve(g, C, lo, up)
            if status2 is MPCStatus.SOLVED and _k.polish_active_set(*args, U2, self._polish_tol,
                                                                     z):
                return z
        self.stats.polish_rejected += 1
        return U

    def set_previous_solution(self, U, t0: float) -> None:
        """``U (N, 2)`` is the solution of the step at ``t0``: the next step at
        ``t0 + dt`` linearises about it (:meth:`warm_start_ok`)."""
        self._prev_U, self._prev_t = U, t0

    def warm_start_ok(self, t0: float) -> bool:
        """Whether the previous solution is the step before ``t0`` (linearise about it)."""
        return self._prev_U is not None and abs(t0 - (self._prev_t + self.dt)) <= 1e-9 * max(
            1.0, abs(t0))

    def shortcut(self, p0, U, t0, m, n_used, n_discs, warm, t_call,
                 X_pred=None) -> MPCResult:
        """:meth:`finish` of a step whose unconstrained minimiser ``U (2N,)`` (owned by the
        result) is feasible (``SHORTCUT``): the same statistics and result without the
        solver's branches (the batched step's common case).  ``X_pred``: its rollout from
        ``p0`` (``mpc_kernel.rollout_into``, owned by the result), if already made."""
        st = self.stats
        st.calls += 1
        st.discs_seen += n_discs
        st.discs_excluded += n_discs - n_used
        st.shortcut += 1
        st.solved += 1
        U = U.reshape(self.N, 2)
        self._prev_U, self._prev_t = U, t0
        if X_pred is None:
            X_pred = np.empty((self.N + 1, 2))
            _k.rollout_into(float(p0[0]), float(p0[1]), U, self.dt, X_pred)
        return MPCResult(u0=U[0].copy(), U=U, X_pred=X_pred, status=MPCStatus.SOLVED,
                         solve_time_s=time.perf_counter() - t_call, n_constraints=m,
                         fallback_used="none", solver="unconstrained", n_discs=n_discs,
                         n_discs_used=n_used,
                         linearised_about="previous" if warm else "reference")

    def finish(self, code, m, n_used, inp, t0, discs, out, t_call, everyone=None,
               n_discs=None) -> MPCResult:
        """The rest of a step after :func:`cbfrrt.control.mobile.mpc_kernel.mpc_prepare` (its
        ``(code, m, n_used)`` and bundles ``inp``, ``discs``, ``out``; ``out.U`` becomes the
        result's ``U`` on the shortcut): solver, status, fallback, statistics and the
        result (shared by :meth:`solve_centres` and
        :class:`cbfrrt.control.mobile.mpc_tracking.BatchedMPCStep`).  When ``discs`` are
        only the neighbours that can matter, ``everyone()`` returns all of them (what the
        fallback filters) and ``n_discs`` their number (the statistics count all)."""
        N, dt, st = self.N, self.dt, self.stats
        p0, ref_inputs, warm = inp.p0, inp.ref_inputs, inp.warm
        centres, radii = discs
        A_buf, lo_buf, up_buf, g, Uu, _ = out
        st.calls += 1
        if code == _k.NON_FINITE:
            if not np.all(np.isfinite(p0)):
                raise ValueError(f"p0 must be a finite (2,) position, got {p0}")
            raise ValueError("reference contains non-finite values")
        M = len(radii) if n_discs is None else n_discs
        st.discs_seen += M
        st.discs_excluded += M - n_used

        U = None
        solver = ""
        if code == _k.IMPOSSIBLE:
            status = MPCStatus.INFEASIBLE
        elif code == _k.SHORTCUT:
            U, status, solver = Uu, MPCStatus.SOLVED, "unconstrained"
            st.shortcut += 1
        else:
            C, lo, up = A_buf[:m].copy(), lo_buf[:m].copy(), up_buf[:m].copy()
            st.qp_solves += 1
            U, status = self._backend.solve(g, C, lo, up)
            solver = self._backend.name
            if status is not MPCStatus.SOLVED and self._checker is not None:
                U2, status2 = self._checker.solve(g, C, lo, up)
                st.daqp_rescues += 1
                if status2 is not MPCStatus.NOT_CONVERGED:
                    U, status, solver = U2, status2, self._checker.name
            if status is MPCStatus.SOLVED:
                U = self.exact_answer(g, C, lo, up, U)

        fallback = "none"
        if status is MPCStatus.SOLVED:
            st.solved += 1
            U = U.reshape(N, 2)
            self._prev_U, self._prev_t = U, t0
        else:
            if status is MPCStatus.INFEASIBLE:
                st.infeasible += 1
            else:
                st.not_converged += 1
            if everyone is not None:
                centres, radii = everyone()
            u0, fallback = self._fallback(p0, t0, ref_inputs[0], centres, radii)
            U = np.tile(u0, (N, 1))
            self.reset()
        X_pred = np.empty((N + 1, 2))
        _k.rollout_into(float(p0[0]), float(p0[1]), U, dt, X_pred)
        return MPCResult(
            u0=U[0].copy(),
            U=U,
            X_pred=X_pred,
            status=status,
            solve_time_s=time.perf_counter() - t_call,
            n_constraints=m,
            fallback_used=fallback,
            solver=solver,
            n_discs=M,
            n_discs_used=n_used,
            linearised_about="previous" if warm else "reference",
        )

    def _shape_error(self, p0, ref_points, ref_inputs, centres, M):
        N = self.N
        if p0.shape != (2,):
            raise ValueError(f"p0 must be a finite (2,) position, got {p0}")
        if ref_points.shape != (N + 1, 2):
            raise ValueError(f"ref_points must have shape ({N + 1}, 2), got {ref_points.shape}")
        if ref_inputs.shape != (N, 2):
            raise ValueError(f"ref_inputs must have shape ({N}, 2), got {ref_inputs.shape}")
        raise ValueError(f"centres must have shape ({M}, {N + 1}, 2), got {centres.shape}")

    # ------------------------------------------------------------------ pieces

    def far_mask(self, p0, C, radii) -> np.ndarray:
        """Discs (rows of ``C (M, N+1, 2)``, predicted centres) that provably cannot matter.

        The test of the module docstring: ``|p0 - c_k| - k s >= D*_k`` for ``k = 0..N-1``.
        """
        g = self.gamma
        s = self._step
        N = self.N
        dist = np.sqrt(((C[:, :N] - p0) ** 2).sum(axis=2))  # (M, N)
        dmin = dist - s * self._kk[:N]
        w = s + np.sqrt(((C[:, 1:] - C[:, :-1]) ** 2).sum(axis=2))  # (M, N)
        e = 2.0 * s * self._kk[1:]  # (N,)
        dstar = (w + np.sqrt((1 - g) * w * w + g * g * radii[:, None] ** 2 + g * e * e)) / g
        return np.all(dmin >= dstar, axis=1)

    def disc_rows(self, p0, Cc, radii, Xbar):
        """Unit-normalised CBF rows ``A U >= b`` of the discs that can matter (numpy).

        ``Cc (M, N+1, 2)`` predicted centres, ``Xbar`` the linearisation trajectory.
        Returns ``A (m, 2N)``, ``b (m,)``, the number of discs kept and whether some row is
        violated by every admissible input (exact infeasibility).  The reference for the
        compiled :func:`cbfrrt.control.mobile.mpc_kernel.mpc_prepare` (:meth:`solve` uses the kernel).
        """
        n = self.n_var
        empty = (np.zeros((0, n)), np.zeros(0), 0, False)
        Cc = np.asarray(Cc, float)
        radii = np.asarray(radii, float)
        if len(radii) == 0:
            return empty
        if self.config.exclude_far:
            keep = ~self.far_mask(p0, Cc, radii)
            if not keep.any():
                return empty
            Cc, radii = Cc[keep], radii[keep]
        M = len(radii)
        A, b = self.linearised_rows(p0, Cc, radii, Xbar)
        norm = np.sqrt(np.einsum("ij,ij->i", A, A))
        tiny = norm < 1e-12
        if np.any(tiny & (b > 0)):
            return A[:0], b[:0], M, True
        if np.any(tiny):
            A, b, norm = A[~tiny], b[~tiny], norm[~tiny]
        A = A / norm[:, None]
        b = b / norm
        if self.config.drop_inactive:
            spread = np.abs(A) @ self._ub  # max of A U over the box (min is its negative)
            if np.any(spread < b):
                return A[:0], b[:0], M, True
            active = -spread < b
            A, b = A[active], b[active]
        return A, b, M, False

    def linearised_rows(self, p0, Cc, radii, Xbar):
        """Raw rows ``A (M N, 2N)``, ``b (M N,)`` of the linearised DCBF chain.

        ``Cc (M, N+1, 2)`` predicted centres at ``t0 + k dt``, ``Xbar (N+1, 2)`` the
        linearisation trajectory (``Xbar[0]`` is replaced by ``p0``).  Row ``(j, k)`` is
        ``l_{j,k+1}(x_{k+1}) - (1-gamma) l_{j,k}(x_k) >= 0`` written in ``U``.
        """
        N, dt, g = self.N, self.dt, self.gamma
        M = len(radii)
        Y = np.empty((M, N + 1, 2))
        Y[:, 0] = p0
        Y[:, 1:] = Xbar[1:]
        D = Y - Cc
        dist = np.sqrt((D * D).sum(axis=2))
        inside = dist[:, 1:] < radii[:, None]
        if inside.any():
            jj, kk = np.nonzero(inside)
            kk = kk + 1
            d = D[jj, kk]
            r = dist[jj, kk]
            deg = r < 1e-12
            if deg.any():  # at the centre: take the direction of p0, else +x
                alt = p0 - Cc[jj[deg], kk[deg]]
                na = np.linalg.norm(alt, axis=1)
                alt = np.where(na[:, None] > 1e-12, alt, np.array([1.0, 0.0]))
                d[deg] = alt
                r = np.where(deg, np.linalg.norm(d, axis=1), r)
            D[jj, kk] = d * (radii[jj] / r)[:, None]
            Y[jj, kk] = Cc[jj, kk] + D[jj, kk]
        G = 2.0 * D  # gradients at the linearisation points
        # l_k(p0) = h(y_k) + G_k (p0 - y_k)
        lp0 = (D * D).sum(axis=2) - radii[:, None] ** 2 + (G * (p0 - Y)).sum(axis=2)
        A = dt * (G[:, 1:, None, :] * self._le - (1.0 - g) * G[:, :-1, None, :] * self._lt)
        b = (1.0 - g) * lp0[:, :-1] - lp0[:, 1:]
        return A.reshape(M * N, 2 * N), b.reshape(M * N)

    def _fallback(self, p0, t0, uref0, centres, radii):
        """First-order CBF safety filter on ``uref0`` at ``(p0, t0)``; else brake.

        Each disc at ``centres[:, 0]``, moving at its predicted first-step velocity.
        """
        if self.backend_name == "compiled":
            return self._compiled_fallback(p0, uref0, centres, radii)
        parts = []
        if len(radii):
            vel = (centres[:, 1] - centres[:, 0]) / self.dt
            discs = ConstantVelocityDiscs(centres[:, 0] - vel * t0, vel, radii)
            parts.append(DiscBarrier(discs, k=self.fallback_k))
        if self.state_lo is not None:
            parts.append(BoxBarrier(self.state_lo, self.state_hi, k=self.fallback_k))
        if parts:
            A, b = BarrierStack(parts).rows(p0, t0)
        else:
            A, b = np.zeros((0, 2)), np.zeros(0)
        res = self._filter.solve(uref0, A, b)
        if res.status.ok:
            self.stats.fallback_safety_filter += 1
            return np.asarray(res.u, float).copy(), "safety_filter"
        u = self._least_violation(uref0, A, b)
        if u is not None:
            self.stats.fallback_recover += 1
            return u, "recover"
        self.stats.fallback_brake += 1
        return np.zeros(2), "brake"

    def _compiled_fallback(self, p0, uref0, centres, radii):
        """:meth:`_fallback`'s three answers by the compiled
        :func:`cbfrrt.control.mobile.mpc_kernel.fallback_filter` (backend ``"compiled"``)."""
        u = np.empty(2)
        c = self.config
        code = _k.fallback_filter(np.ascontiguousarray(p0, dtype=float),
                                  np.ascontiguousarray(uref0, dtype=float),
                                  _k.Discs(np.ascontiguousarray(centres, dtype=float),
                                           np.ascontiguousarray(radii, dtype=float)),
                                  c.dt, self.fallback_k, (c.bounded, c.lo, c.hi), self.u_max,
                                  RECOVER_WEIGHT, COMPILED_MAX_ITER, u)
        name = FALLBACKS[code]
        setattr(self.stats, f"fallback_{name}", getattr(self.stats, f"fallback_{name}") + 1)
        return (u, name) if code != _k.FALLBACK_BRAKE else (np.zeros(2), name)

    def _least_violation(self, uref0, A, b):
        """:func:`cbfrrt.planning.cbf.safety_filter.least_violation` of the filter's rows, every row
        of weight ``RECOVER_WEIGHT``, in the input box.

        When no input keeps every row (a robot already inside another's disc, whose
        barrier cannot recover within one step at bounded speed) braking would hold it
        there for ever; this moves it out as fast as the bounds allow."""
        return least_violation(uref0, A, b, -self.u_max, self.u_max,
                               np.full(len(b), RECOVER_WEIGHT), self._eps)


# ---------------------------------------------------------------------- other robots


def predicted_discs(positions, velocities, radii, *, t0: float) -> ConstantVelocityDiscs:
    """Other robots as discs moving at constant velocity from their state at ``t0``.

    ``positions (R, 2)`` [m] and ``velocities (R, 2)`` [m/s] measured at time ``t0`` [s];
    ``radii (R,)`` [m] must already be the sums ``r_self + r_other``.  The disc centres
    are ``c(t) = positions + velocities (t - t0)`` (``ConstantVelocityDiscs`` uses absolute
    time, hence ``t0``).
    """
    positions = np.asarray(positions, float).reshape(-1, 2)
    velocities = np.asarray(velocities, float).reshape(-1, 2)
    return ConstantVelocityDiscs(positions - velocities * float(t0), velocities, radii)


def horizon_discs(t_start, predictions, dt: float, radii, extend: int = 1) -> PathDiscs:
    """Other robots as discs following their own predicted horizons.

    ``predictions (R, K, 2)`` are positions at ``t_start + k dt`` (e.g. the other robots'
    ``MPCResult.X_pred`` from their last solve at ``t_start``); each is extended by
    ``extend`` samples at its last segment's velocity so it covers a horizon that starts
    later (a prediction made one step ago needs one more sample).  ``radii`` as in
    :func:`predicted_discs`.
    """
    P = np.asarray(predictions, float)
    if P.ndim != 3 or P.shape[2] != 2 or P.shape[1] < 1:
        raise ValueError(f"predictions must have shape (R, K, 2), got {P.shape}")
    K = P.shape[1]
    if K >= 2 and extend > 0:
        v = P[:, -1] - P[:, -2]
        ext = P[:, -1:] + v[:, None] * np.arange(1, extend + 1)[None, :, None]
        P = np.concatenate([P, ext], axis=1)
    times = float(t_start) + float(dt) * np.arange(P.shape[1])
    return PathDiscs([(times, p) for p in P], radii)

"""Compiled inner step of :class:`cbfrrt.control.mobile.mpc.CBFMPC` (numba).

One call does everything of an MPC step that comes before a solver: the linear cost
term, the exact exclusion of far discs, the linearised DCBF rows of the others
(unit-normalised, exactly inactive rows dropped, exact infeasibility), the state-bound
rows, and the unconstrained minimiser with its feasibility test.  The mathematics and
every test are those documented in :mod:`cbfrrt.control.mobile.mpc`; the numpy methods there
(:meth:`~cbfrrt.control.mobile.mpc.CBFMPC.far_mask`,
:meth:`~cbfrrt.control.mobile.mpc.CBFMPC.linearised_rows`,
:meth:`~cbfrrt.control.mobile.mpc.CBFMPC.disc_rows`) are the reference this kernel is tested against
(``tests/control/test_mpc_kernel.py``).

Why compiled: per robot and control step these are ~40 small array operations on
problems of 6 variables and a few rows; in numpy each costs ~1 us of call overhead,
which made the four-robot closed loop spend ~0.1 ms per robot-step before any solver
ran.  Plain loops (no ``fastmath``) keep IEEE semantics; sums run in index order.

Inputs and outputs travel as a few bundles (``NamedTuple`` classes, heterogeneous tuples to
numba), each built by the object that owns its data: :class:`MPCConfig` (``CBFMPC.config``,
the horizon's one home), :class:`MPCInputs`, :class:`Discs` and :class:`MPCBuffers` per
step; for the batched step (``BatchedMPCStep``) :class:`MPCStack`, :class:`Paths`,
:class:`Robots`, :class:`BatchBuffers`, :class:`Commands`, :class:`FilterDiscs` and the
command buffers.

Pure computation, no I/O.  ``cache=True`` keeps the compiled code in ``__pycache__``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from cbfrrt.control.mobile.filter_kernel import (
    FilterWork,
    MovingDiscs,
    disc_interval_1d,
    lookahead_filter_near,
)
from cbfrrt.control.mobile.mpc_qp import QP_SOLVED, dual_active_set
from cbfrrt.control.mobile.neighbours import filter_reach, mpc_reach, neighbours_within
from cbfrrt.planning.cbf.qp_kernel import polish_active_set
from cbfrrt.planning.kernel_data import QPTables

INF_ROW = 1e20  # upper bound of a one-sided row (ProxQP's infinity)

# codes returned by mpc_prepare
SHORTCUT = 0  # the unconstrained minimiser is feasible: U_out is the solution
NEEDS_QP = 1  # rows in A_out[:m], lo_out[:m], up_out[:m]; cost term in g_out
IMPOSSIBLE = 2  # a row (or bound) no admissible input satisfies
NON_FINITE = 3  # p0 or the reference is not finite
SOLVED_QP = 4  # (mpc_step_batch) the compiled QP solved it and the polish passed: U_out

# Columns of BatchState.stats: the MPCStats counters the batched step's kernel counts
# (the rest, and every count of a step Python finishes, go to CBFMPC.stats directly).
BATCH_STATS = ("calls", "shortcut", "qp_solves", "solved", "discs_seen", "discs_excluded")


# ---------------------------------------------------------------------- bundles
# Heterogeneous tuples to numba: each is built by the object that owns its data.


class MPCConfig(NamedTuple):
    """One :class:`~cbfrrt.control.mobile.mpc.CBFMPC`'s fixed data (``CBFMPC.config``, built
    once): the horizon's only home, the step, the decay rate, the condensed cost, the
    bounds and the flags."""

    horizon: int  # N
    dt: float  # control step [s]
    gamma: float  # DCBF decay rate
    Gx: np.ndarray  # (2N, 2N): g = Gx (1 p0 - Xref) - Gu Uref
    Gu: np.ndarray  # (2N, 2N)
    Hinv: np.ndarray  # (2N, 2N) inverse Hessian: the unconstrained minimiser is -Hinv g
    ub: np.ndarray  # (2N,) input bound per variable
    reach: np.ndarray  # (2N,) largest displacement after k steps, per axis
    step: float  # s = dt |u_max|_2, the longest step [m]
    S: np.ndarray  # (2N, 2N) X[1:] = p0 + S U
    bounded: bool  # state bounds given
    lo: np.ndarray  # (2,) state bounds (zeros when not bounded)
    hi: np.ndarray
    exclude_far: bool  # leave out discs that provably cannot matter
    drop_inactive: bool  # drop rows that hold on the whole input box
    shortcut: bool  # accept the unconstrained minimiser when feasible
    tol: float  # slack when accepting the unconstrained minimiser


class MPCInputs(NamedTuple):
    """One step's data: position, reference, linearisation."""

    p0: np.ndarray  # (2,) current position [m]
    ref_points: np.ndarray  # (N+1, 2) reference positions at t0 + k dt
    ref_inputs: np.ndarray  # (N, 2) reference inputs
    prev_U: np.ndarray  # (N, 2) previous solution (read when warm)
    warm: bool  # linearise about prev_U shifted (else about the reference inputs)


class Discs(NamedTuple):
    """Predicted discs: centres ``(M, N+1, 2)`` at ``t0 + k dt``, radii ``(M,)`` (batched:
    a leading robot axis)."""

    centres: np.ndarray
    radii: np.ndarray


class MPCBuffers(NamedTuple):
    """What :func:`mpc_prepare` writes (batched: a leading robot axis)."""

    A: np.ndarray  # (rows, 2N) QP rows
    lo: np.ndarray  # (rows,) lower bounds
    up: np.ndarray  # (rows,) upper bounds
    g: np.ndarray  # (2N,) linear cost term
    U: np.ndarray  # (2N,) unconstrained minimiser (the answer on SHORTCUT)
    Xbar: np.ndarray  # (N+1, 2) linearisation trajectory


class MPCStack(NamedTuple):
    """Every robot's :class:`MPCConfig` of a batched step (``BatchedMPCStep``): the shared
    part (robot 0's, the same for all) and the per-robot arrays stacked ``(R, ...)``."""

    shared: MPCConfig
    Gx: np.ndarray
    Gu: np.ndarray
    Hinv: np.ndarray
    ub: np.ndarray
    reach: np.ndarray
    step: np.ndarray  # (R,)


class Paths(NamedTuple):
    """Every robot's planned path, padded: knot times ``(R, K)``, positions ``(R, K, 2)``,
    slopes ``(R, K-1, 2)`` and the knot count ``(R,)`` of each."""

    t: np.ndarray
    x: np.ndarray
    dx: np.ndarray
    n: np.ndarray


class Robots(NamedTuple):
    """The robots of a batched step: which run, their poses, look-ahead distance, reference
    times and linearisation (previous solutions, whether warm)."""

    active: np.ndarray  # (R,) bool
    poses: np.ndarray  # (R, 3)
    lookahead: float
    taus: np.ndarray  # (R,)
    prev_U: np.ndarray  # (R, N, 2)
    warm: np.ndarray  # (R,) bool


class BatchBuffers(NamedTuple):
    """What :func:`mpc_prepare_batch` writes, per robot: look-ahead point, reference and
    tracking error, the codes of :func:`mpc_prepare` and its buffers (stacked), and for a
    ``SHORTCUT`` step the predicted look-ahead points of its solution (:func:`rollout_into`)."""

    p0: np.ndarray  # (R, 2)
    pts: np.ndarray  # (R, N+1, 2)
    uref: np.ndarray  # (R, N, 2)
    err: np.ndarray  # (R,)
    codes: np.ndarray  # (R,) int64
    ms: np.ndarray  # (R,) int64
    n_used: np.ndarray  # (R,) int64
    qp: MPCBuffers  # stacked (R, ...)
    X_pred: np.ndarray  # (R, N+1, 2) rollout of a SHORTCUT step's U


class Commands(NamedTuple):
    """The robots' look-ahead velocities ``U0 (R, 2)`` to turn into unicycle commands, with
    their limits."""

    active: np.ndarray  # (R,) bool
    poses: np.ndarray  # (R, 3)
    U0: np.ndarray  # (R, 2)
    lookahead: float
    v_max: np.ndarray  # (R,)
    w_max: np.ndarray  # (R,)


class FilterDiscs(NamedTuple):
    """Each robot's safety-filter discs (``ConstantVelocityDiscs`` as arrays): centres at
    ``t = 0`` ``(R, M, 2)``, velocities ``(R, M, 2)``, squared radii ``(R, M)``, gains
    ``(R,)``; robot ``i`` has the first ``n[i]`` (``(R,)``)."""

    c0: np.ndarray
    v: np.ndarray
    r2: np.ndarray
    k: np.ndarray
    n: np.ndarray


class DiscSets(NamedTuple):
    """Every robot's MPC discs of a batched step: centres ``(R, M, N+1, 2)``, radii
    ``(R, M)``; robot ``i`` has the first ``n[i]`` (``(R,)``)."""

    centres: np.ndarray
    radii: np.ndarray
    n: np.ndarray


class SolveStack(NamedTuple):
    """What :func:`mpc_step_batch` needs besides the :class:`MPCStack`: every robot's
    Hessian ``H (R, 2N, 2N)`` and lower input bound ``lb = -ub (R, 2N)`` (the polish's
    arguments), whether the QPs are solved here (``compiled``: backend ``"compiled"``;
    else Python's :meth:`~cbfrrt.control.mobile.mpc.CBFMPC.finish` solves them), the polish
    tolerance and the solver's iteration limit (``CBFMPC``'s, the same for every robot)."""

    H: np.ndarray
    lb: np.ndarray
    compiled: bool
    polish_tol: float
    max_iter: int


class BatchState(NamedTuple):
    """What the batched step owns per robot across steps (``BatchedMPCStep``): the
    linearisation (previous solution ``prev_U (R, N, 2)`` and its time ``prev_t (R,)``,
    NaN: none), the reference clock (``tau (R,)``, read when ``governed (R,)``, advanced
    as :class:`~cbfrrt.control.mobile.tracking.TimeGovernor` with ``e_max (R,)``), and the
    step's results: input ``U0 (R, 2)`` and prediction ``X_pred (R, N+1, 2)`` (of the
    steps done in the kernel, ``BatchBuffers.codes`` :data:`SHORTCUT` or
    :data:`SOLVED_QP`; Python finishes the others and writes theirs), and the
    :data:`BATCH_STATS` counters ``stats (R, 6)``."""

    prev_U: np.ndarray
    prev_t: np.ndarray
    tau: np.ndarray
    governed: np.ndarray
    e_max: np.ndarray
    U0: np.ndarray
    X_pred: np.ndarray
    stats: np.ndarray


class CommandBuffers(NamedTuple):
    """What :func:`command_batch` writes: filter codes, filtered ``v``, clipped ``omega``."""

    codes: np.ndarray
    v: np.ndarray
    w: np.ndarray


class LookaheadBuffers(NamedTuple):
    """What :func:`lookahead_command_batch` writes per robot, and its scratch rows."""

    codes: np.ndarray  # (R, 2) both passes
    W_ref: np.ndarray  # (R, 2)
    W_out: np.ndarray  # (R, 2)
    A: np.ndarray  # (R, 2M, 2)
    b: np.ndarray  # (R, 2M)
    h: np.ndarray  # (R, 2M)
    Aw: np.ndarray  # scratch (2M, 2)
    bw: np.ndarray  # scratch (2M,)
    cons: np.ndarray  # scratch (2M + 4, 4)
    viol: np.ndarray  # scratch (2M,)


class Predictions(NamedTuple):
    """What :func:`constant_velocity_predictions` writes."""

    centres: np.ndarray  # (R, Mc + R - 1, N+1, 2) MPC discs
    fc0: np.ndarray  # (R, Mc + R - 1, 2) filter discs at t = 0
    fv: np.ndarray  # (R, Mc + R - 1, 2) their velocities
    lp: np.ndarray  # (R, 2) look-ahead points
    lpv: np.ndarray  # (R, 2) their velocities


class Reach(NamedTuple):
    """What the broad phase of :func:`neighbour_predictions` needs to bound the pairs that
    can matter (``cbfrrt.control.mobile.neighbours``): the MPCs' decay, longest step,
    period and horizon, largest robot-disc radius, whether they exclude far discs; the
    filters' smallest gain, largest disc radius and largest ``|w|`` over their box."""

    gamma: float
    s: float  # largest s = dt |u_max|_2 of the robots [m]
    dt: float
    N: int
    r_mpc: float  # largest robot-robot MPC disc radius [m]
    exclude_far: bool
    k_filter: float  # smallest filter gain
    r_filter: float  # largest robot-robot filter disc radius [m]
    w_filter: float  # largest |(v, l omega)| (or |v|) the filters admit [m/s]


class Neighbours(NamedTuple):
    """What :func:`neighbour_predictions` writes besides its :class:`Predictions`: per
    robot the neighbours ``nbr[i, :counts[i]]`` (increasing index), the disc count
    ``n_discs[i] = Mc + counts[i]`` and the discs' radii for the MPC ``radii (R, Mc+R-1)``
    and squared for the filter ``r2`` (the circles' columns set by the caller, once)."""

    nbr: np.ndarray
    counts: np.ndarray
    n_discs: np.ndarray
    radii: np.ndarray
    r2: np.ndarray


@njit(cache=True)
def far_flags(p0x, p0y, Cc, radii, gamma, s, N, far):
    """``far[j]``: disc ``j`` passes the exclusion test (``CBFMPC.far_mask``)."""
    g = gamma
    for j in range(Cc.shape[0]):
        r2 = radii[j] * radii[j]
        ok = True
        for k in range(N):
            dx, dy = Cc[j, k, 0] - p0x, Cc[j, k, 1] - p0y
            dmin = math.sqrt(dx * dx + dy * dy) - s * k
            mx, my = Cc[j, k + 1, 0] - Cc[j, k, 0], Cc[j, k + 1, 1] - Cc[j, k, 1]
            w = s + math.sqrt(mx * mx + my * my)
            e = 2.0 * s * (k + 1)
            dstar = (w + math.sqrt((1 - g) * w * w + g * g * r2 + g * e * e)) / g
            if not dmin >= dstar:
                ok = False
                break
        far[j] = ok


@njit(cache=True)
def rollout_into(p0x, p0y, U, dt, X):
    """``X[0] = p0``, ``X[k+1] = p0 + sum_{i<=k} dt u_i`` (``CBFMPC.rollout``'s order)."""
    X[0, 0], X[0, 1] = p0x, p0y
    sx = sy = 0.0
    for k in range(U.shape[0]):
        sx += U[k, 0] * dt
        sy += U[k, 1] * dt
        X[k + 1, 0] = sx + p0x
        X[k + 1, 1] = sy + p0y


@njit(cache=True)
def _disc_rows_into(cfg, p0x, p0y, discs, keep, Xbar, A_out, b_out):
    """Normalised rows of the kept discs into ``A_out``/``b_out``; returns (m, impossible)."""
    Cc, radii = discs.centres, discs.radii
    N, dt, ub, drop_inactive = cfg.horizon, cfg.dt, cfg.ub, cfg.drop_inactive
    n = 2 * N
    g1 = 1.0 - cfg.gamma
    D = np.empty((N + 1, 2))
    Y = np.empty((N + 1, 2))
    lp0 = np.empty(N + 1)
    row = np.empty(n)
    m = 0
    for j in range(Cc.shape[0]):
        if not keep[j]:
            continue
        rj = radii[j]
        for k in range(N + 1):
            yx, yy = (p0x, p0y) if k == 0 else (Xbar[k, 0], Xbar[k, 1])
            dx, dy = yx - Cc[j, k, 0], yy - Cc[j, k, 1]
            if k >= 1:
                dist = math.sqrt(dx * dx + dy * dy)
                if dist < rj:  # inside: linearise on the boundary, radially
                    if dist < 1e-12:
                        ax, ay = p0x - Cc[j, k, 0], p0y - Cc[j, k, 1]
                        if math.sqrt(ax * ax + ay * ay) > 1e-12:
                            dx, dy = ax, ay
                        else:
                            dx, dy = 1.0, 0.0
                        dist = math.sqrt(dx * dx + dy * dy)
                    f = rj / dist
                    dx, dy = dx * f, dy * f
                    yx, yy = Cc[j, k, 0] + dx, Cc[j, k, 1] + dy
            D[k, 0], D[k, 1] = dx, dy
            Y[k, 0], Y[k, 1] = yx, yy
        for k in range(N + 1):
            gx, gy = 2.0 * D[k, 0], 2.0 * D[k, 1]
            lp0[k] = ((D[k, 0] * D[k, 0] + D[k, 1] * D[k, 1]) - rj * rj
                      + (gx * (p0x - Y[k, 0]) + gy * (p0y - Y[k, 1])))
        for k in range(N):
            # row (j, k): l_{k+1}(x_{k+1}) - (1 - gamma) l_k(x_k) >= 0 in U
            gnx, gny = 2.0 * D[k + 1, 0], 2.0 * D[k + 1, 1]
            gkx, gky = g1 * (2.0 * D[k, 0]), g1 * (2.0 * D[k, 1])
            for i in range(N):
                if i < k:
                    row[2 * i] = dt * (gnx - gkx)
                    row[2 * i + 1] = dt * (gny - gky)
                elif i == k:
                    row[2 * i] = dt * gnx
                    row[2 * i + 1] = dt * gny
                else:
                    row[2 * i] = 0.0
                    row[2 * i + 1] = 0.0
            bk = g1 * lp0[k] - lp0[k + 1]
            sq = 0.0
            for q in range(n):
                sq += row[q] * row[q]
            norm = math.sqrt(sq)
            if norm < 1e-12:
                if bk > 0:
                    return m, True
                continue
            bk = bk / norm
            spread = 0.0
            for q in range(n):
                row[q] = row[q] / norm
                spread += abs(row[q]) * ub[q]
            if drop_inactive:
                if spread < bk:
                    return m, True
                if not -spread < bk:
                    continue
            for q in range(n):
                A_out[m, q] = row[q]
            b_out[m] = bk
            m += 1
    return m, False


@njit(cache=True)
def _finite(inp, N):
    """Whether ``p0`` and the reference are finite (one sum first: the common case)."""
    p0, ref_points, ref_inputs = inp.p0, inp.ref_points, inp.ref_inputs
    p0x, p0y = p0[0], p0[1]
    total = p0x + p0y
    for k in range(N + 1):
        total += ref_points[k, 0] + ref_points[k, 1]
    for k in range(N):
        total += ref_inputs[k, 0] + ref_inputs[k, 1]
    if math.isfinite(total):
        return True
    ok = math.isfinite(p0x) and math.isfinite(p0y)
    for k in range(N + 1):
        ok = ok and math.isfinite(ref_points[k, 0]) and math.isfinite(ref_points[k, 1])
    for k in range(N):
        ok = ok and math.isfinite(ref_inputs[k, 0]) and math.isfinite(ref_inputs[k, 1])
    return ok


@njit(cache=True)
def _cost_term(cfg, inp, g_out):
    """``g = Gx (1 p0 - Xref) - Gu Uref`` into ``g_out``."""
    N, Gx, Gu = cfg.horizon, cfg.Gx, cfg.Gu
    p0, ref_points, ref_inputs = inp.p0, inp.ref_points, inp.ref_inputs
    n = 2 * N
    dx = np.empty(n)
    for k in range(N):
        dx[2 * k] = p0[0] - ref_points[k + 1, 0]
        dx[2 * k + 1] = p0[1] - ref_points[k + 1, 1]
    for a in range(n):
        acc = 0.0
        for q in range(n):
            acc += Gx[a, q] * dx[q]
        acc2 = 0.0
        for k in range(N):
            acc2 += Gu[a, 2 * k] * ref_inputs[k, 0]
            acc2 += Gu[a, 2 * k + 1] * ref_inputs[k, 1]
        g_out[a] = acc - acc2


@njit(cache=True)
def _disc_part(cfg, inp, discs, out):
    """The discs' rows (far ones excluded) about the linearisation trajectory, into
    ``out``; returns ``(m, n_used, impossible)``."""
    N, ub = cfg.horizon, cfg.ub
    p0x, p0y = inp.p0[0], inp.p0[1]
    Ubar = np.empty((N, 2))
    for k in range(N):
        src = inp.prev_U[min(k + 1, N - 1)] if inp.warm else inp.ref_inputs[k]
        Ubar[k, 0], Ubar[k, 1] = src[0], src[1]
    M = discs.radii.shape[0]
    m = 0
    n_used = 0
    impossible = False
    if M:
        keep = np.ones(M, dtype=np.bool_)
        if cfg.exclude_far:
            far = np.empty(M, dtype=np.bool_)
            far_flags(p0x, p0y, discs.centres, discs.radii, cfg.gamma, cfg.step, N, far)
            for j in range(M):
                keep[j] = not far[j]
        for j in range(M):
            if keep[j]:
                n_used += 1
        if n_used:
            for k in range(N):
                for q in range(2):
                    Ubar[k, q] = min(max(Ubar[k, q], -ub[q]), ub[q])
            rollout_into(p0x, p0y, Ubar, cfg.dt, out.Xbar)
            m, impossible = _disc_rows_into(cfg, p0x, p0y, discs, keep, out.Xbar, out.A,
                                            out.lo)
            if impossible:  # no rows are reported (the numpy reference returns none)
                m = 0
            for r in range(m):
                out.up[r] = INF_ROW
    return m, n_used, impossible


@njit(cache=True)
def _state_rows(cfg, p0, m, out):
    """The state-bound rows that some admissible input can violate, after row ``m``;
    returns ``(m, impossible)``."""
    n, reach, state_lo, state_hi = 2 * cfg.horizon, cfg.reach, cfg.lo, cfg.hi
    impossible = False
    inside = True
    for i in range(2):
        x, r = p0[i], reach[n - 2 + i]
        if not (state_lo[i] - x <= -r and r <= state_hi[i] - x):
            inside = False
    if not inside:
        for a in range(n):
            slo, shi, r = state_lo[a % 2] - p0[a % 2], state_hi[a % 2] - p0[a % 2], reach[a]
            if r < slo or -r > shi:
                impossible = True
            if -r < slo or r > shi:
                for q in range(n):
                    out.A[m, q] = cfg.S[a, q]
                out.lo[m], out.up[m] = slo, shi
                m += 1
    return m, impossible


@njit(cache=True)
def _shortcut_ok(cfg, m, out):
    """The unconstrained minimiser ``-Hinv g`` into ``out.U``; whether it is feasible (then
    clipped to the box)."""
    n, Hinv, ub, tol = 2 * cfg.horizon, cfg.Hinv, cfg.ub, cfg.tol
    A_out, lo_out, up_out, g_out, U_out = out.A, out.lo, out.up, out.g, out.U
    ok = True
    for a in range(n):
        acc = 0.0
        for q in range(n):
            acc += Hinv[a, q] * g_out[q]
        U_out[a] = -acc
        if not abs(U_out[a]) <= ub[a] + tol:
            ok = False
    if ok:
        for r in range(m):
            cu = 0.0
            for q in range(n):
                cu += A_out[r, q] * U_out[q]
            if not (cu >= lo_out[r] - tol and cu <= up_out[r] + tol):
                ok = False
                break
    if ok:
        for a in range(n):
            U_out[a] = min(max(U_out[a], -ub[a]), ub[a])
    return ok


@njit(cache=True)
def mpc_prepare(cfg, inp, discs, out):
    """One MPC step up to the solver (module docstring): :class:`MPCConfig` ``cfg``,
    :class:`MPCInputs` ``inp``, :class:`Discs` ``discs``, into :class:`MPCBuffers` ``out``.

    Returns ``(code, m, n_used)``: :data:`SHORTCUT`, :data:`NEEDS_QP`,
    :data:`IMPOSSIBLE` or :data:`NON_FINITE` (``p0`` or the reference);  ``m`` rows
    written; ``n_used`` discs whose rows were built.  The linearisation inputs are
    ``prev_U`` shifted by one step (last repeated) when ``warm``, else the reference
    inputs, clipped to the box; ``Xbar`` receives their roll-out when some disc is kept.
    """
    if not _finite(inp, cfg.horizon):
        return NON_FINITE, 0, 0
    _cost_term(cfg, inp, out.g)
    m, n_used, impossible = _disc_part(cfg, inp, discs, out)
    if cfg.bounded and not impossible:
        m, impossible = _state_rows(cfg, inp.p0, m, out)
    if impossible:  # m: the rows built (disc rows and every state-bound row kept)
        return IMPOSSIBLE, m, n_used
    if cfg.shortcut and _shortcut_ok(cfg, m, out):
        return SHORTCUT, m, n_used
    return NEEDS_QP, m, n_used


@njit(cache=True)
def sample_reference(tk, xk, dxk, tau, dt, pts, uref):
    """``pts[k] = path(tau + k dt)`` (first two components), ``uref[k] = (pts[k+1] -
    pts[k]) / dt``: :meth:`cbfrrt.control.mobile.tracking.PathReference.state`'s arithmetic (segment by
    ``bisect_right``, time clamped to the path, ``x_k + (t - t_k) dx_k``)."""
    n_seg = dxk.shape[0]
    for k in range(pts.shape[0]):
        t = tau + k * dt
        j = np.searchsorted(tk, t, side="right") - 1
        j = min(max(j, 0), n_seg - 1)
        tc = min(max(t, tk[0]), tk[-1])
        h = tc - tk[j]
        pts[k, 0] = xk[j, 0] + h * dxk[j, 0]
        pts[k, 1] = xk[j, 1] + h * dxk[j, 1]
    for k in range(uref.shape[0]):
        uref[k, 0] = (pts[k + 1, 0] - pts[k, 0]) / dt
        uref[k, 1] = (pts[k + 1, 1] - pts[k, 1]) / dt


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, outside any timed loop."""
    N, n = 1, 2
    z2, e = np.zeros((N + 1, 2)), np.eye(n)
    Cc, r = np.full((1, N + 1, 2), 1.0), np.array([0.5])
    A, lo, up = np.empty((N + n, n)), np.empty(N + n), np.empty(N + n)
    cfg = MPCConfig(N, 0.02, 0.1, e, e, e, np.ones(n), np.ones(n), 0.03, e, True, -np.ones(2),
                    np.ones(2), True, True, True, 0.0)
    mpc_prepare(cfg, MPCInputs(np.zeros(2), z2, np.zeros((N, 2)), np.zeros((N, 2)), False),
                Discs(Cc, r), MPCBuffers(A, lo, up, np.empty(n), np.empty(n), np.empty((N + 1, 2))))
    sample_reference(np.array([0.0, 1.0]), z2, np.zeros((1, 2)), 0.0, 0.02, z2.copy(),
                     np.empty((N, 2)))
    a1, e1 = np.ones(1, np.bool_), e[None]
    stack = MPCStack(cfg, e1, e1, e1, np.ones((1, n)), np.ones((1, n)), np.array([0.03]))
    paths = Paths(np.array([[0.0, 1.0]]), np.zeros((1, 2, 2)), np.zeros((1, 1, 2)),
                  np.array([2]))
    robots = Robots(a1, np.zeros((1, 3)), 0.05, np.zeros(1), np.zeros((1, N, 2)),
                    np.zeros(1, np.bool_))
    dsets = DiscSets(Cc[None], r[None], np.ones(1, np.int64))
    bb = BatchBuffers(np.zeros((1, 2)), np.zeros((1, N + 1, 2)), np.zeros((1, N, 2)), np.zeros(1),
                      np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1, np.int64),
                      MPCBuffers(A[None].copy(), lo[None].copy(), up[None].copy(),
                                 np.zeros((1, n)), np.zeros((1, n)), np.zeros((1, N + 1, 2))),
                      np.zeros((1, N + 1, 2)))
    mpc_prepare_batch(stack, paths, robots, dsets, bb)
    state = BatchState(np.zeros((1, N, 2)), np.full(1, np.nan), np.zeros(1), np.zeros(1, np.bool_),
                       np.ones(1), np.zeros((1, 2)), np.zeros((1, N + 1, 2)),
                       np.zeros((1, len(BATCH_STATS)), np.int64))
    mpc_step_batch(0.0, stack, SolveStack(e1, -np.ones((1, n)), True, 1e-6, 10), paths, robots,
                   dsets, bb, state)
    fallback_filter(np.zeros(2), np.ones(2), Discs(Cc, r), 0.02, 1.0, (True, -np.ones(2),
                    np.ones(2)), np.ones(2), 1e6, 10, np.empty(2))
    cmd = Commands(a1, np.zeros((1, 3)), np.zeros((1, 2)), 0.05, np.ones(1), np.ones(1))
    fd = FilterDiscs(np.zeros((1, 1, 2)), np.zeros((1, 1, 2)), np.ones((1, 1)), np.ones(1),
                     np.ones(1, np.int64))
    command_batch(cmd, 0.0, fd, 1e-10, 1e-12,
                  CommandBuffers(np.zeros(1, np.int64), np.zeros(1), np.zeros(1)))
    lookahead_command_batch(cmd._replace(U0=np.ones((1, 2))), 0.0, 0.02, fd,
                            np.array([1e-10, 1e-12, 1e-12, 48.0, 1e-12]),
                            LookaheadBuffers(np.zeros((1, 2), np.int64), np.zeros((1, 2)),
                                             np.zeros((1, 2)), np.zeros((1, 2, 2)),
                                             np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((2, 2)),
                                             np.zeros(2), np.zeros((6, 4)), np.zeros(2)))
    polish_active_set(e, np.zeros(n), np.ones((1, n)), np.zeros(1), np.full(1, INF_ROW),
                      -np.ones(n), np.ones(n), np.zeros(n), 1e-6, np.empty(n))
    R, K = 2, N + 1
    constant_velocity_predictions(
        np.zeros((R, 3)), np.zeros((R, 2)), 0.05, 0.0, np.zeros(K), np.zeros((1, 2)),
        np.zeros((1, 2)), np.array([[1], [0]]),
        Predictions(np.empty((R, 2, K, 2)), np.empty((R, 2, 2)), np.empty((R, 2, 2)),
                    np.empty((R, 2)), np.empty((R, 2))))
    neighbour_predictions(
        np.zeros((R, 3)), np.zeros((R, 2)), 0.05, 0.0, np.zeros(K), np.zeros((1, 2)),
        np.zeros((1, 2)), Reach(0.1, 0.03, 0.02, N, 0.3, True, 1.0, 0.3, 0.5),
        (np.ones((R, R)), np.ones((R, R))),
        Predictions(np.empty((R, 2, K, 2)), np.empty((R, 2, 2)), np.empty((R, 2, 2)),
                    np.empty((R, 2)), np.empty((R, 2))),
        Neighbours(np.empty((R, 1), np.int64), np.empty(R, np.int64), np.empty(R, np.int64),
                   np.empty((R, 2)), np.empty((R, 2))))


@njit(cache=True, inline="always")
def _lookahead_states(poses, vel, l, out, cvx, cvy):
    """Every robot's look-ahead point and its velocity (``out.lp``, ``out.lpv``) and its
    chassis velocity ``v e`` (``cvx``, ``cvy``)."""
    lp_out, lpv_out = out[3], out[4]
    for i in range(poses.shape[0]):
        c, s = math.cos(poses[i, 2]), math.sin(poses[i, 2])
        v, w = vel[i, 0], vel[i, 1]
        lp_out[i, 0], lp_out[i, 1] = poses[i, 0] + l * c, poses[i, 1] + l * s
        lpv_out[i, 0], lpv_out[i, 1] = v * c - (l * w) * s, v * s + (l * w) * c
        cvx[i], cvy[i] = v * c, v * s


@njit(cache=True, inline="always")
def _robot_discs(i, t, kdt, circ_c0, circ_v, others, n, poses, cvx, cvy, out):
    """Robot ``i``'s discs: the circles, then the robots ``others[:n]`` (MPC centres over the
    horizon, chassis-filter centres at ``t = 0`` and velocities)."""
    centres_out, fc0_out, fv_out, lp_out, lpv_out = out
    Mc, K = circ_c0.shape[0], kdt.shape[0]
    for j in range(Mc):
        for k in range(K):
            tk = t + kdt[k]
            centres_out[i, j, k, 0] = circ_c0[j, 0] + circ_v[j, 0] * tk
            centres_out[i, j, k, 1] = circ_c0[j, 1] + circ_v[j, 1] * tk
        fc0_out[i, j, 0], fc0_out[i, j, 1] = circ_c0[j, 0], circ_c0[j, 1]
        fv_out[i, j, 0], fv_out[i, j, 1] = circ_v[j, 0], circ_v[j, 1]
    for q in range(n):
        o = others[q]
        for k in range(K):
            centres_out[i, Mc + q, k, 0] = lp_out[o, 0] + lpv_out[o, 0] * kdt[k]
            centres_out[i, Mc + q, k, 1] = lp_out[o, 1] + lpv_out[o, 1] * kdt[k]
        fc0_out[i, Mc + q, 0] = poses[o, 0] - cvx[o] * t
        fc0_out[i, Mc + q, 1] = poses[o, 1] - cvy[o] * t
        fv_out[i, Mc + q, 0], fv_out[i, Mc + q, 1] = cvx[o], cvy[o]


@njit(cache=True)
def constant_velocity_predictions(poses, vel, l, t, kdt, circ_c0, circ_v, others, out):
    """Per robot ``i``, the disc predictions of the multi-robot closed loop, in one call.

    ``poses (R, 3)`` chassis ``(x, y, yaw)``, ``vel (R, 2)`` measured ``(v, omega)``,
    ``l`` the look-ahead distance, ``kdt (N+1,)`` the horizon offsets ``k dt``, circles
    ``c(t) = circ_c0 + circ_v t``, ``others (R, R-1)`` the other robots of each robot.

    Into :class:`Predictions` ``out``:

    * ``lp``/``lpv (R, 2)``: look-ahead points ``p + l e`` and their velocities
      ``v e + l omega n`` (``cbfrrt.control.mobile.lookahead.point_velocity_from_unicycle``).
    * ``centres (R, Mc + R - 1, N+1, 2)``: for robot ``i``'s MPC, the circles at
      ``t + k dt`` then the other robots' look-ahead points at constant velocity,
      ``lp_j + lpv_j k dt``.
    * ``fc0``/``fv (R, Mc + R - 1, 2)``: for robot ``i``'s chassis filter, the
      same discs as :class:`~cbfrrt.planning.mobile.obstacles.ConstantVelocityDiscs` (centre at
      ``t = 0``, velocity): the circles, then the other robots' chassis at their
      measured velocity ``v e`` (centre ``p - v e t``).
    """
    R = poses.shape[0]
    cvx, cvy = np.empty(R), np.empty(R)
    _lookahead_states(poses, vel, l, out, cvx, cvy)
    for i in range(R):
        _robot_discs(i, t, kdt, circ_c0, circ_v, others[i], others.shape[1], poses, cvx, cvy,
                     out)


@njit(cache=True)
def neighbour_predictions(poses, vel, l, t, kdt, circ_c0, circ_v, reach, pair_r, out, nb):
    """:func:`constant_velocity_predictions` with only the other robots that can matter
    (``nb`` a :class:`Neighbours`): those whose look-ahead point is within the larger of
    :func:`~cbfrrt.control.mobile.neighbours.mpc_reach` and
    :func:`~cbfrrt.control.mobile.neighbours.filter_reach` (:class:`Reach` ``reach``, the
    fastest robot of this step) of robot ``i``'s, in increasing index after the circles;
    ``pair_r = (mpc_r, filt_r2)``, ``(R, R)`` each, their radii.  Every robot left out
    passes the MPC's far-disc test and satisfies its filter row over the whole box, so
    the MPC rows and the filter decisions are those of all pairs."""
    lp_out, lpv_out = out[3], out[4]
    R = poses.shape[0]
    Mc = circ_c0.shape[0]
    cvx, cvy = np.empty(R), np.empty(R)
    _lookahead_states(poses, vel, l, out, cvx, cvy)
    v_lp = v_ch = 0.0
    for i in range(R):
        v_lp = max(v_lp, math.hypot(lpv_out[i, 0], lpv_out[i, 1]))
        v_ch = max(v_ch, math.hypot(cvx[i], cvy[i]))
    rho = math.inf
    if reach.exclude_far:
        rho = max(mpc_reach(reach.gamma, reach.s, reach.N, reach.dt, reach.r_mpc, v_lp),
                  filter_reach(reach.k_filter, reach.r_filter, reach.w_filter, v_ch, l))
    neighbours_within(lp_out, rho, nb.nbr, nb.counts)
    mpc_r, filt_r2 = pair_r
    for i in range(R):
        nb.n_discs[i] = Mc + nb.counts[i]
        _robot_discs(i, t, kdt, circ_c0, circ_v, nb.nbr[i], nb.counts[i], poses, cvx, cvy, out)
        for q in range(nb.counts[i]):
            o = nb.nbr[i, q]
            nb.radii[i, Mc + q] = mpc_r[i, o]
            nb.r2[i, Mc + q] = filt_r2[i, o]


@njit(cache=True)
def robot_config(st, i):
    """Robot ``i``'s :class:`MPCConfig` of the :class:`MPCStack` ``st``."""
    c = st.shared
    return MPCConfig(c.horizon, c.dt, c.gamma, st.Gx[i], st.Gu[i], st.Hinv[i], st.ub[i],
                     st.reach[i], st.step[i], c.S, c.bounded, c.lo, c.hi, c.exclude_far,
                     c.drop_inactive, c.shortcut, c.tol)


@njit(cache=True)
def mpc_prepare_batch(st, paths, robots, discs, out):
    """For every active robot ``i``: its look-ahead point ``out.p0[i]`` (pose
    ``robots.poses[i]``, distance ``robots.lookahead``), its reference
    (:func:`sample_reference` of path ``i``, the first ``paths.n[i]`` knots, from
    ``robots.taus[i]``) with the tracking error ``out.err[i]``, and :func:`mpc_prepare`
    (:func:`robot_config` of ``st``, the bundles indexed by robot); the same arithmetic as
    one ``MPCTracker.command`` per robot, in one call."""
    l, dt, q = robots.lookahead, st.shared.dt, out.qp
    poses, p0_out, pts_out, uref_out = robots.poses, out.p0, out.pts, out.uref
    for i in range(poses.shape[0]):
        if not robots.active[i]:
            continue
        x, y, yaw = poses[i, 0], poses[i, 1], poses[i, 2]
        c, sn = math.cos(yaw), math.sin(yaw)
        px, py = x + l * c, y + l * sn
        p0_out[i, 0], p0_out[i, 1] = px, py
        n = paths.n[i]
        sample_reference(paths.t[i, :n], paths.x[i, :n], paths.dx[i, : n - 1], robots.taus[i],
                         dt, pts_out[i], uref_out[i])
        out.err[i] = math.hypot(pts_out[i, 0, 0] - px, pts_out[i, 0, 1] - py)
        code, m, nu = mpc_prepare(
            robot_config(st, i),
            MPCInputs(p0_out[i], pts_out[i], uref_out[i], robots.prev_U[i], robots.warm[i]),
            Discs(discs.centres[i, : discs.n[i]], discs.radii[i, : discs.n[i]]),
            MPCBuffers(q.A[i], q.lo[i], q.up[i], q.g[i], q.U[i], q.Xbar[i]))
        out.codes[i], out.ms[i], out.n_used[i] = code, m, nu
        if code == SHORTCUT:
            rollout_into(px, py, q.U[i].reshape((-1, 2)), dt, out.X_pred[i])


FALLBACK_FILTER, FALLBACK_RECOVER, FALLBACK_BRAKE = 1, 2, 3  # codes of fallback_filter


@njit(cache=True)
def _fallback_rows(p0, discs, dt, k, cfg_bounds, A, b):
    """The fallback filter's rows ``A u >= b`` at ``p0``: each disc at ``centres[:, 0]``
    moving at its first-step velocity, ``2 d.u >= 2 d.v - k h`` (``h = |d|^2 - r^2``,
    ``d = p0 - c``), then, when bounded, the state box ``+-u_i >= -k h_i``
    (``h = p0 - lo``, ``hi - p0``): the rows of ``DiscBarrier`` and ``BoxBarrier``."""
    Cc, radii = discs.centres, discs.radii
    bounded, lo, hi = cfg_bounds
    M = radii.shape[0]
    for j in range(M):
        dx, dy = p0[0] - Cc[j, 0, 0], p0[1] - Cc[j, 0, 1]
        vx, vy = (Cc[j, 1, 0] - Cc[j, 0, 0]) / dt, (Cc[j, 1, 1] - Cc[j, 0, 1]) / dt
        h = dx * dx + dy * dy - radii[j] * radii[j]
        A[j, 0], A[j, 1] = 2.0 * dx, 2.0 * dy
        b[j] = 2.0 * (dx * vx + dy * vy) - k * h
    m = M
    if bounded:
        for i in range(2):
            for sgn in (1.0, -1.0):
                A[m, 0], A[m, 1] = 0.0, 0.0
                A[m, i] = sgn
                b[m] = -k * (p0[i] - lo[i] if sgn > 0 else hi[i] - p0[i])
                m += 1
    return m


@njit(cache=True)
def fallback_filter(p0, uref0, discs, dt, k, cfg_bounds, u_max, weight, max_iter, u_out):
    """The fallback of a step without a feasible MPC answer (``CBFMPC``, backend
    ``"compiled"``), into ``u_out (2,)``: the first-order safety filter ``min |u -
    uref0|^2`` on :func:`_fallback_rows` in the box ``|u_i| <= u_max_i``
    (:data:`FALLBACK_FILTER`); when no input keeps every row, the least-violating input
    (``least_violation``'s problem, unit rows, slack weight ``weight``:
    :data:`FALLBACK_RECOVER`); else braking (:data:`FALLBACK_BRAKE`).  Both QPs by
    :func:`~cbfrrt.control.mobile.mpc_qp.dual_active_set`."""
    M = discs.radii.shape[0]
    A, b = np.empty((M + 4, 2)), np.empty(M + 4)
    m = _fallback_rows(p0, discs, dt, k, cfg_bounds, A, b)
    A, b = A[:m], b[:m]
    up = np.full(m, INF_ROW)
    Hinv = 0.5 * np.eye(2)
    g = np.array([-2.0 * uref0[0], -2.0 * uref0[1]])
    if dual_active_set(Hinv, g, A, b, up, -u_max, u_max, max_iter, u_out) == QP_SOLVED:
        return FALLBACK_FILTER
    keep = np.empty(m, np.int64)
    mk = 0
    for j in range(m):
        if A[j, 0] * A[j, 0] + A[j, 1] * A[j, 1] > 0.0:
            keep[mk] = j
            mk += 1
    n = 2 + mk
    Hil, gl = np.zeros((n, n)), np.zeros(n)  # inverse Hessian diag(2, 2, 2 weight...)
    Cl, lol = np.zeros((mk, n)), np.empty(mk)
    lb, ub = np.zeros(n), np.full(n, INF_ROW)
    Hil[0, 0] = Hil[1, 1] = 0.5
    gl[0], gl[1] = g[0], g[1]
    lb[0], lb[1], ub[0], ub[1] = -u_max[0], -u_max[1], u_max[0], u_max[1]
    for q in range(mk):
        j = keep[q]
        norm = math.sqrt(A[j, 0] * A[j, 0] + A[j, 1] * A[j, 1])
        Cl[q, 0], Cl[q, 1], Cl[q, 2 + q] = A[j, 0] / norm, A[j, 1] / norm, 1.0
        lol[q] = b[j] / norm
        Hil[2 + q, 2 + q] = 1.0 / (2.0 * weight)
    x = np.empty(n)
    if dual_active_set(Hil, gl, Cl, lol, np.full(mk, INF_ROW), lb, ub, max_iter, x) == QP_SOLVED:
        u_out[0], u_out[1] = x[0], x[1]
        return FALLBACK_RECOVER
    u_out[0] = u_out[1] = 0.0
    return FALLBACK_BRAKE


@njit(cache=True)
def _accept(state, i, t, U, dt, p0):
    """Robot ``i``'s step is solved with ``U (2N,)``: the next linearises about it; its
    input and prediction."""
    prev = state.prev_U[i]
    for k in range(prev.shape[0]):
        prev[k, 0], prev[k, 1] = U[2 * k], U[2 * k + 1]
    state.prev_t[i] = t
    state.U0[i, 0], state.U0[i, 1] = U[0], U[1]
    rollout_into(p0[0], p0[1], prev, dt, state.X_pred[i])


@njit(cache=True)
def _solve_here(st, ss, out, i):
    """Robot ``i``'s QP (``NEEDS_QP``) by :func:`~cbfrrt.control.mobile.mpc_qp.dual_active_set`
    and the polish into ``out.qp.U[i]``; whether both succeeded (else Python's
    ``CBFMPC.finish`` decides: DAQP, the fallbacks)."""
    q, m = out.qp, out.ms[i]
    C, lo, up, g = q.A[i, :m], q.lo[i, :m], q.up[i, :m], q.g[i]
    x = np.empty(g.shape[0])
    if dual_active_set(st.Hinv[i], g, C, lo, up, ss.lb[i], st.ub[i], ss.max_iter,
                       x) != QP_SOLVED:
        return False
    return polish_active_set(ss.H[i], g, C, lo, up, ss.lb[i], st.ub[i], x, ss.polish_tol,
                             q.U[i])


@njit(cache=True)
def mpc_step_batch(t, st, ss, paths, robots, discs, out, state):
    """One batched CBF-MPC step at time ``t`` for every active robot: its linearisation
    (``robots.warm``/``prev_U`` from ``state``, ``CBFMPC.warm_start_ok``'s test) and
    reference time, :func:`mpc_prepare_batch`, the clock advanced, and the steps that
    need no Python finished here (``state.codes``): the shortcut, and with
    ``ss.compiled`` a QP solved and polished; their statistics counted in
    ``state.stats``."""
    dt, tol = st.shared.dt, 1e-9 * max(1.0, abs(t))
    R = robots.poses.shape[0]
    for i in range(R):
        pt = state.prev_t[i]
        robots.warm[i] = not math.isnan(pt) and abs(t - (pt + dt)) <= tol
        robots.taus[i] = state.tau[i] if state.governed[i] else t
    mpc_prepare_batch(st, paths, robots, discs, out)
    M_all = discs.centres.shape[1]
    for i in range(R):
        if not robots.active[i]:
            continue
        state.tau[i] += dt * min(1.0, max(0.0, 1.0 - out.err[i] / state.e_max[i]))
        code = out.codes[i]
        if code == NEEDS_QP and ss.compiled and _solve_here(st, ss, out, i):
            code = out.codes[i] = SOLVED_QP
        if code != SHORTCUT and code != SOLVED_QP:
            continue
        _accept(state, i, t, out.qp.U[i], dt, out.p0[i])
        s = state.stats[i]
        s[0] += 1
        s[1 if code == SHORTCUT else 2] += 1
        s[3] += 1
        s[4] += M_all
        s[5] += M_all - out.n_used[i]


@njit(cache=True, inline="always")
def _unicycle_command(cmd, i):
    """Robot ``i``'s ``(x, y, cos yaw, sin yaw)`` and the unicycle command ``(v, omega)`` of
    its look-ahead velocity ``cmd.U0[i]`` (``MPCTracker``'s inverse near-identity map)."""
    poses, U0, l = cmd.poses, cmd.U0, cmd.lookahead
    x, y, yaw = poses[i, 0], poses[i, 1], poses[i, 2]
    c, sn = math.cos(yaw), math.sin(yaw)
    u1, u2 = U0[i, 0], U0[i, 1]
    return x, y, c, sn, c * u1 + sn * u2, (-sn * u1 + c * u2) / l


@njit(cache=True)
def command_batch(cmd, t, fd, feas_tol, point_tol, out):
    """For every active robot of :class:`Commands` ``cmd``: the unicycle command of
    look-ahead velocity ``U0[i]`` (``MPCTracker``'s inverse near-identity map), clipped to
    ``v_max``/``w_max``, and the chassis disc filter
    (:func:`cbfrrt.control.mobile.filter_kernel.disc_interval_1d`, robot ``i``'s :class:`FilterDiscs`
    ``fd``): into :class:`CommandBuffers` ``out``, ``codes[i]`` and the filtered ``v[i]``
    (before braking on infeasibility), ``w[i]``."""
    for i in range(cmd.poses.shape[0]):
        if not cmd.active[i]:
            continue
        x, y, c, sn, v, w = _unicycle_command(cmd, i)
        vm, wm = cmd.v_max[i], cmd.w_max[i]
        v_ref = min(max(v, -vm), vm)
        out.w[i] = min(max(w, -wm), wm)
        n = fd.n[i]
        discs = MovingDiscs(fd.c0[i, :n], fd.v[i, :n], fd.r2[i, :n], fd.k[i])
        code, u = disc_interval_1d(x, y, c, sn, t, discs, v_ref, -vm, vm, feas_tol, point_tol)
        out.codes[i], out.v[i] = code, u


@njit(cache=True)
def lookahead_command_batch(cmd, t, dt, fd, tols, out):
    """:func:`command_batch` with the look-ahead point filter
    (:func:`cbfrrt.control.mobile.filter_kernel.lookahead_filter_near`, period ``dt``) instead of the chassis
    filter: per active robot the command ``(v, omega)`` of ``U0[i]``, clipped, as
    ``out.W_ref[i] = (v, l omega)``; ``out.codes[i]`` (both passes), the answer
    ``out.W_out[i]`` and the rows ``out.A[i]``, ``out.b[i]``, ``out.h[i]`` (a
    :class:`LookaheadBuffers`;
    :meth:`cbfrrt.control.mobile.lookahead_filter.LookaheadSafetyFilter.record_compiled` goes on)."""
    lo, hi = np.empty(2), np.empty(2)
    qp = QPTables(lo, hi, True, tols)
    l, W_ref = cmd.lookahead, out.W_ref
    Mw = fd.c0.shape[1]
    near = MovingDiscs(np.empty((Mw, 2)), np.empty((Mw, 2)), np.empty(Mw), 0.0)
    for i in range(cmd.poses.shape[0]):
        if not cmd.active[i]:
            continue
        x, y, c, sn, v, w = _unicycle_command(cmd, i)
        vm, wm = cmd.v_max[i], cmd.w_max[i]
        W_ref[i, 0] = min(max(v, -vm), vm)
        W_ref[i, 1] = l * min(max(w, -wm), wm)
        lo[0], lo[1], hi[0], hi[1] = -vm, -l * wm, vm, l * wm
        n = fd.n[i]
        discs = MovingDiscs(fd.c0[i, :n], fd.v[i, :n], fd.r2[i, :n], fd.k[i])
        work = FilterWork(out.A[i], out.b[i], out.h[i], out.Aw, out.bw, out.cons, out.viol,
                          out.W_out[i])
        c1, c2, _ = lookahead_filter_near((x, y, c, sn), l, t, dt, discs, W_ref[i], qp, work,
                                          near)
        out.codes[i, 0], out.codes[i, 1] = c1, c2

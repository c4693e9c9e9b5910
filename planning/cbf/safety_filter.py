r"""The CBF-QP safety filter.

.. math::
    \min_u \|u - u_{ref}\|^2 \quad \text{s.t.}\quad A u \ge b,\quad u_{min} \le u \le u_{max}

Exact shortcuts keep the answer identical to a full solve (up to the solver's tolerance):

* if ``u_ref`` already satisfies every row and the bounds, it is the minimiser;
* (optional, ``closed_form=True``) when the projection onto the most violated row
  is feasible it is the minimiser, returned without a solver call;
* (optional, ``closed_form=True``, one input only) the problem is a projection onto
  an interval, solved exactly in closed form without a solver (see
  :meth:`SafetyFilter._solve_interval`);
* (optional, ``closed_form=True``) an enumeration of the active sets of at most two
  constraints (rows or bounds) returns the first KKT point, the minimiser (see
  :meth:`SafetyFilter.kkt_2d`, two inputs, and :meth:`SafetyFilter.kkt_pairs`, more);
  when none passes, the solver decides;
* a row with :math:`\min_{u \in [u_{min}, u_{max}]} a^\top u \ge b` holds for every
  admissible ``u`` and can never be active, so it is left out.  Conversely a row with
  :math:`\max_{u \in box} a^\top u < b` proves infeasibility without a solve.

The skip test and the one-row projection run on Python floats (at a dozen rows a numpy
call costs more than the arithmetic).  The planner's compiled edges
(:mod:`cbfrrt.planning.cbf.qp_kernel`) repeat these exact forms and call :meth:`SafetyFilter.solve`
only for the QPs they leave undecided.  The QP objects are built once per row count and
reused (``update`` + ``solve``).
Every solver answer is polished: the rows and bounds it holds tight within the polish
tolerance (``max(1e3 eps, 1e-7)``, 1e-6 at the default ``eps``, on unit-normal rows) are
solved as equalities and the result kept when it passes the KKT test to that tolerance
(:func:`polish`), so answers are exact for the active set found, within that tolerance,
and do not follow the last bits of ProxQP's iterates (heap alignment).
Backends: ``proxsuite`` (default, dense ProxQP) and ``daqp`` (dual active set, used
for cross-checks and to classify ProxQP runs that stop without converging:
ProxQP 0.8 does not detect primal infeasibility of these small box-constrained
problems, it runs to its iteration limit).
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from cbfrrt.planning.cbf.qp_kernel import INFEASIBLE, QP_CLOSED, QP_SKIP, SKIPPED, SOLVED, polish_active_set

if TYPE_CHECKING:
    from cbfrrt.planning.cbf.barriers import Barrier

FEAS_TOL = 1e-10  # slack allowed when testing whether u_ref already satisfies a row
PROJ_TOL = 1e-12  # rounding slack for a projection that lands exactly on its row
KKT_TOL = 1e-12  # relative round-off allowed in the two-input active-set closed form
KKT_2D_MAX_ROWS = 48  # more rows than this: the reduction and the solver instead
POINT_TOL = 1e-12  # a 1-D feasible interval [lo, hi] with lo > hi by rounding only is a point
RECOVER_WEIGHT = 1e6  # slack weight of the least-violation answer (least_violation)


def _unit_row(a: list, bj: float) -> tuple[list, float]:
    """The row ``a u >= b`` scaled to a unit normal, with
    ``|a| = max|a_i| sqrt(sum (a_i / max|a_i|)^2)`` (no under- or overflow for tiny or huge
    rows); a row with ``a = 0`` or a non-finite ``max|a_i|`` unchanged.  The operations of
    :func:`cbfrrt.planning.cbf.qp_kernel.unit_row`."""
    amax = 0.0
    for ai in a:
        x = abs(ai)
        if x > amax:
            amax = x
    if not (0.0 < amax < math.inf):
        return a, bj
    sq = 0.0
    for ai in a:
        q = ai / amax
        sq += q * q
    norm = amax * math.sqrt(sq)
    return [ai / norm for ai in a], bj / norm


def least_violation(u_ref, A, b, u_min, u_max, weights, eps: float = 1e-9):
    r"""The input in the box that violates the rows ``A u >= b`` least, nearest ``u_ref``
    among those: the answer when no admissible input keeps every row.

    .. math:: \min_{u, s}\; \|u - u_{ref}\|^2 + \sum_j w_j s_j^2 \quad\text{s.t.}\quad
              \hat a_j^\top u + s_j \ge \hat b_j,\; s \ge 0,\; u_{min} \le u \le u_{max}

    on the rows scaled to unit normals (``s_j`` is then a velocity along the row's normal;
    rows with ``a_j = 0`` are left out with their weights).  Braking instead would hold a
    robot that no input can keep out of every disc (e.g. one already inside another's)
    where it is.  Solved by DAQP at tolerance ``eps``; ``None`` when DAQP does not solve it.
    """
    import daqp

    A = np.asarray(A, float)
    b = np.asarray(b, float)
    n = A.shape[1]
    norm = np.sqrt(np.einsum("mi,mi->m", A, A))
    keep = norm > 0.0
    An, bn = A[keep] / norm[keep, None], b[keep] / norm[keep]
    w = np.asarray(weights, float)[keep]
    m = len(bn)
    H = np.diag(np.concatenate([np.full(n, 2.0), 2.0 * w]))
    f = np.concatenate([-2.0 * np.asarray(u_ref, float), np.zeros(m)])
    C = np.hstack([An, np.eye(m)])
    upper = np.concatenate([np.asarray(u_max, float), np.full(m, 1e30), np.full(m, 1e30)])
    lower = np.concatenate([np.asarray(u_min, float), np.zeros(m), bn])
    x, _, flag, _ = daqp.solve(H, f, np.ascontiguousarray(C), upper, lower,
                               np.zeros(n + 2 * m, dtype=np.int32),
                               primal_tol=eps, dual_tol=eps)
    if flag < 1:
        return None
    return np.asarray(x[:n], float).copy()


class QPStatus(enum.Enum):
    SOLVED = "solved"
    SKIPPED = "skipped"  # u_ref was feasible: no solve needed
    INFEASIBLE = "infeasible"
    NOT_CONVERGED = "not_converged"

    @property
    def ok(self) -> bool:
        return self in (QPStatus.SOLVED, QPStatus.SKIPPED)


@dataclass
class FilterResult:
    u: np.ndarray
    status: QPStatus
    n_rows: int  # rows handed to the solver


@runtime_checkable
class CBFFilter(Protocol):
    """The one safety-filter interface: the admissible input nearest ``u_ref`` that keeps
    ``barrier``'s rows at ``state`` and time ``t``.

    The obstacles (and the other robots) are the ``barrier`` argument of each call, not
    state swapped in between calls.  Implemented by :class:`SafetyFilter` (``state`` the
    point, ``u_ref`` its velocity; the QP of the planner's steering and of the CBF-MPC's
    fallback, which hand it rows through :meth:`SafetyFilter.solve`), the
    execution filters :class:`cbfrrt.control.mobile.tracking.UnicycleSafetyFilter` and
    :class:`cbfrrt.control.mobile.lookahead_filter.LookaheadSafetyFilter` (``state`` the pose,
    ``u_ref = (v, omega)``) and perturbations that wrap one of them
    (:class:`cbfrrt.experiments.bench.robustness.NoisyFilter`).  Returns the filtered
    input and the status.
    """

    def apply(self, t: float, state, u_ref, barrier: Barrier) -> tuple[np.ndarray, QPStatus]:
        ...


@dataclass
class FilterStats:
    calls: int = 0
    solves: int = 0
    skipped: int = 0
    infeasible: int = 0
    not_converged: int = 0
    closed_form: int = 0  # exact closed-form solutions returned without the solver
    polish_rejected: int = 0  # no polished active-set answer passed the KKT test (to its tolerance)
    solve_time_s: float = 0.0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class _ProxQPBackend:
    def __init__(self, n: int, eps: float, max_iter: int):
        import proxsuite

        self._proxsuite = proxsuite
        self.n, self.eps, self.max_iter = n, eps, max_iter
        self._qps: dict[int, object] = {}
        self._H = 2.0 * np.eye(n)
        self._solved = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED

    def _make(self, m: int, g, C, lo, up, lb, ub):
        qp = self._proxsuite.proxqp.dense.QP(self.n, 0, m, True)
        qp.settings.eps_abs = self.eps
        qp.settings.eps_rel = 0.0
        qp.settings.max_iter = self.max_iter
        qp.settings.max_iter_in = self.max_iter
        # Without the duality-gap test ProxQP 0.8 reports SOLVED with active rows still
        # slack, and a warm start returns the previous x after 0 iterations whenever it is
        # primal feasible (tests/planning/test_safety_filter.py checks both).
        qp.settings.check_duality_gap = True
        qp.settings.eps_duality_gap_abs = self.eps
        qp.settings.eps_duality_gap_rel = 0.0
        qp.settings.verbose = False
        qp.init(self._H, g, None, None, C, lo, up, lb, ub)
        return qp

    def solve(self, u_ref, C, lo, lb, ub) -> tuple[np.ndarray, QPStatus]:
        m = len(lo)
        g = -2.0 * u_ref
        up = np.full(m, 1e20)
        qp = self._qps.get(m)
        if qp is None:
            qp = self._make(m, g, C, lo, up, lb, ub)
            qp.solve()
            # No warm start: WARM_START_WITH_PREVIOUS_RESULT (which must only be set after
            # the first solve: proxsuite 0.8 segfaults otherwise) starts from the answer of
            # a different problem and can stop at non-optimal points.
            self._qps[m] = qp
        else:
            qp.update(g=g, C=C, l=lo, u=up, l_box=lb, u_box=ub, update_preconditioner=False)
            qp.solve()
        res = qp.results
        x = np.array(res.x)
        if res.info.status == self._solved:
            return x, QPStatus.SOLVED
        return x, QPStatus.NOT_CONVERGED


class _DAQPBackend:
    def __init__(self, n: int, eps: float, max_iter: int):
        import daqp

        self._daqp = daqp
        self.n = n
        self._H = 2.0 * np.eye(n)
        self.eps = eps
        self.dual_tol = min(eps, 1e-12)  # DAQP's default 1e-12 unless eps is smaller

    def solve(self, u_ref, C, lo, lb, ub) -> tuple[np.ndarray, QPStatus]:
        m = len(lo)
        bupper = np.concatenate([ub, np.full(m, 1e30)])
        blower = np.concatenate([lb, lo])
        sense = np.zeros(self.n + m, dtype=np.int32)
        # DAQP's own default primal tolerance (1e-6) reported rows violated by up to
        # 1e-6, and instances infeasible by 2e-7, as SOLVED; the rows come normalised.
        x, _, flag, _ = self._daqp.solve(
            self._H, -2.0 * u_ref, np.ascontiguousarray(C), bupper, blower, sense,
            primal_tol=self.eps, dual_tol=self.dual_tol,
        )
        if flag >= 1:
            return np.asarray(x, float), QPStatus.SOLVED
        if flag == -1:
            return np.asarray(x, float), QPStatus.INFEASIBLE
        return np.asarray(x, float), QPStatus.NOT_CONVERGED


BACKENDS = {"proxsuite": _ProxQPBackend, "daqp": _DAQPBackend}


class SafetyFilter:
    """``argmin ||u - u_ref||^2`` subject to CBF rows and input bounds.

    Args:
        u_min, u_max: input bounds, shape ``(n_u,)``.
        backend: ``"proxsuite"`` or ``"daqp"``.
        eps: absolute solver tolerance.
    """

    def __init__(
        self,
        u_min,
        u_max,
        backend: str = "proxsuite",
        eps: float = 1e-9,
        max_iter: int = 50,
        closed_form: bool = False,
    ):
        self.u_min = np.asarray(u_min, float).reshape(-1)
        self.u_max = np.asarray(u_max, float).reshape(-1)
        if self.u_min.shape != self.u_max.shape or np.any(self.u_min > self.u_max):
            raise ValueError("input bounds must satisfy u_min <= u_max")
        if backend not in BACKENDS:
            raise ValueError(f"unknown QP backend {backend!r}; choose from {sorted(BACKENDS)}")
        self.n = len(self.u_min)
        self.backend_name = backend
        self._backend = BACKENDS[backend](self.n, eps, max_iter)
        self._checker = _DAQPBackend(self.n, eps, max_iter) if backend != "daqp" else None
        self._H = 2.0 * np.eye(self.n)
        # The polish's tolerance (polish, polish_active_set): a row or bound within it of a
        # side at the solver's answer is held as an equality, and the KKT test allows it.
        # Absolute, on the unit-normal rows the filter passes: a distance in input units.
        self._polish_tol = max(1e3 * eps, 1e-7)
        self.stats = FilterStats()
        self._last_u: np.ndarray | None = None
        self.closed_form = closed_form
        self._lo_list, self._hi_list = self.u_min.tolist(), self.u_max.tolist()

    def set_last_solution(self, u: np.ndarray | None) -> None:
        """The latest solution (``None``: none), as a compiled edge that answered the
        filter's QPs itself leaves it: the hint :meth:`reduce` starts from."""
        self._last_u = u

    def feasible(self, u: np.ndarray, A: np.ndarray, b: np.ndarray, tol: float = FEAS_TOL) -> bool:
        """Whether ``u`` satisfies every row and the bounds."""
        return bool(
            (A @ u >= b - tol).all() and (u >= self.u_min).all() and (u <= self.u_max).all()
        )

    def reduce(self, A: np.ndarray, b: np.ndarray, u_ref: np.ndarray):
        """Normalised rows that can be active, and whether some row is impossible.

        Rows are scaled to unit normals (same feasible set, better conditioning).
        Exact tests: a row that holds on the whole input box, or on the ball around
        ``u_ref`` that contains the minimiser (radius = distance to a known feasible
        point, here the previous solution when it is still feasible), is dropped.
        """
        norm = np.sqrt(np.einsum("mi,mi->m", A, A))
        # The rows come scaled to unit normals (_unit_row): only a = 0 rows (or rows
        # whose squares underflow) have a zero norm here.
        tiny = ~(norm > 0.0)
        if np.any(tiny & (b > 0)):
            return A[:0], b[:0], True
        keep = ~tiny
        An, bn = A[keep] / norm[keep, None], b[keep] / norm[keep]
        lo_part = np.minimum(An * self.u_min, An * self.u_max).sum(axis=1)
        hi_part = np.maximum(An * self.u_min, An * self.u_max).sum(axis=1)
        if np.any(hi_part < bn):
            return An[:0], bn[:0], True
        keep = lo_part < bn
        radius = None
        hint = self._last_u
        if hint is not None and self.feasible(hint, An, bn, tol=0.0):
            radius = float(np.linalg.norm(hint - u_ref))
        proj = self._single_row_projection(u_ref, An, bn)
        if proj is not None and self.feasible(proj, An, bn, tol=0.0):
            r = float(np.linalg.norm(proj - u_ref))
            radius = r if radius is None else min(radius, r)
        if radius is not None:
            keep &= An @ u_ref - radius <= bn + 1e-12
        return An[keep], bn[keep], False

    def _interval_empty(self, An, bn) -> bool:
        """One input: the rows are half-lines; infeasible iff their intersection with the box is empty."""
        a = An[:, 0]
        lo = max([self.u_min[0]] + [bi / ai for ai, bi in zip(a, bn, strict=False) if ai > 0])
        hi = min([self.u_max[0]] + [bi / ai for ai, bi in zip(a, bn, strict=False) if ai < 0])
        return lo > hi + POINT_TOL * (1.0 + abs(hi))

    def _single_row_projection(self, u_ref, An, bn):
        """Projection of ``u_ref`` onto the most violated (unit-normal) row, clipped to the box."""
        if len(bn) == 0:
            return None
        viol = bn - An @ u_ref
        j = int(np.argmax(viol))
        if viol[j] <= 0:
            return None
        return np.clip(u_ref + viol[j] * An[j], self.u_min, self.u_max)

    def _closed_form(self, u_ref, An, bn):
        """Exact minimiser when one row is active: its projection, if it is feasible.

        The projection onto row ``j`` minimises the relaxed problem that keeps only row
        ``j``; if it lies in the box and satisfies every row it is the minimiser.
        """
        if len(bn) == 0:
            return None
        viol = bn - An @ u_ref
        j = int(np.argmax(viol))
        if viol[j] <= 0:  # rows hold at u_ref: only the box binds, not a one-row case
            return None
        p = u_ref + viol[j] * An[j]
        if self.feasible(p, An, bn, tol=0.0):
            return p
        return None

    def _solve_interval(self, u_ref: np.ndarray, A: np.ndarray, b: np.ndarray) -> FilterResult:
        r"""One input: the exact minimiser in closed form (``closed_form=True``, ``n == 1``).

        Each row :math:`a_j w \ge b_j` is a half-line: :math:`w \ge b_j / a_j` for
        :math:`a_j > 0`, :math:`w \le b_j / a_j` for :math:`a_j < 0`; a row with
        :math:`a_j = 0` holds for every ``w`` when :math:`b_j \le 0` and for none
        otherwise.  With the bounds, the feasible set
        is the interval

        .. math:: [lo, hi] = [\max(w_{min}, \max_{a_j>0} b_j/a_j),\;
                              \min(w_{max}, \min_{a_j<0} b_j/a_j)],

        empty iff :math:`lo > hi` (INFEASIBLE, answered with ``u_ref`` clipped to the
        box, as the general path does), and the minimiser of :math:`(w - w_{ref})^2`
        over it is :math:`\mathrm{clip}(w_{ref}, lo, hi)`.  This is the exact solution;
        it differs from a ProxQP answer only by the solver's tolerance.  ``u_ref``
        that already satisfies every row within ``FEAS_TOL``
        (``b_j - a_j w <= FEAS_TOL |a_j|``, the normalised row) is returned unchanged
        (SKIPPED), as in the general path.
        """
        return self._interval_lists(u_ref, float(u_ref[0]), A[:, 0].tolist(), b.tolist())

    def _interval_lists(self, u_ref, w: float, a_list: list, b_list: list) -> FilterResult:
        """:meth:`_solve_interval` on Python floats (``u_ref``: the array to return, or None)."""
        w_min, w_max = self._lo_list[0], self._hi_list[0]
        in_box = w_min <= w <= w_max
        # Tolerances relative to |a_j| and bounds b_j / a_j: a row's scale does not matter.
        if in_box and all(bj - aj * w <= FEAS_TOL * abs(aj)
                          for aj, bj in zip(a_list, b_list, strict=True)):
            return self._interval_outcome(SKIPPED, w, 0, u_ref)
        lo, hi = w_min, w_max
        for aj, bj in zip(a_list, b_list, strict=True):
            if aj > 0.0:
                lo = max(lo, bj / aj)
            elif aj < 0.0:
                hi = min(hi, bj / aj)
            elif bj > 0:
                lo = math.inf  # 0 * w >= b > 0: no w
        if lo > hi + POINT_TOL * (1.0 + abs(hi)):
            return self._interval_outcome(INFEASIBLE, min(max(w, w_min), w_max), 0)
        u = min(max(w, lo), hi) if lo <= hi else 0.5 * (lo + hi)
        return self._interval_outcome(SOLVED, u, len(b_list))

    def _interval_outcome(self, code: int, w: float, n_rows: int, u_ref=None) -> FilterResult:
        """Result and statistics of the 1-D interval (list path and compiled path alike):
        ``code`` SKIPPED (``u_ref``, the caller's array, returned as is when given),
        INFEASIBLE (``w`` the clipped reference) or SOLVED (``w`` the projection)."""
        st = self.stats
        if code == SKIPPED:
            st.skipped += 1
            return FilterResult(u_ref if u_ref is not None else np.array([w]), QPStatus.SKIPPED, 0)
        if code == INFEASIBLE:
            st.infeasible += 1
            self._last_u = None
            return FilterResult(np.array([w]), QPStatus.INFEASIBLE, 0)
        st.closed_form += 1
        u = np.array([w])
        self._last_u = u
        return FilterResult(u, QPStatus.SOLVED, n_rows)

    def solve(self, u_ref: np.ndarray, A: np.ndarray, b: np.ndarray) -> FilterResult:
        """Filter ``u_ref`` through the rows ``A u >= b`` (``A (m, n_u)``, ``b (m,)``)."""
        self.stats.calls += 1
        u_ref = np.asarray(u_ref, float).reshape(-1)
        b = np.asarray(b, float).reshape(-1)
        A = np.asarray(A, float)
        if A.shape != (len(b), self.n):
            if A.size:
                raise ValueError(f"A must have shape ({len(b)}, {self.n}), got {A.shape}")
            A = A.reshape(len(b), self.n)
        if self.n == 1 and self.closed_form:
            return self._solve_interval(u_ref, A, b)
        return self._solve(u_ref.tolist(), A.tolist(), b.tolist(), u_ref, A, b)

    def apply(self, t: float, state, u_ref, barrier: Barrier) -> tuple[np.ndarray, QPStatus]:
        """:class:`CBFFilter`: :meth:`solve` on ``barrier``'s rows at the point ``state`` and
        time ``t`` (when the status is not ``ok``, ``u`` is no admissible input)."""
        A, b = barrier.rows(np.asarray(state, float), t)
        res = self.solve(u_ref, A, b)
        return res.u, res.status

    def solve_undecided(self, u_ref: np.ndarray, A: np.ndarray, b: np.ndarray) -> FilterResult:
        """:meth:`solve` for a QP whose exact forms were already tried and did not decide
        (rows scaled to unit normals, without the never-active ``a = 0, b <= 0`` ones):
        the compiled edges (:func:`cbfrrt.planning.cbf.qp_kernel.qp_exact`) hand such QPs here, and
        :meth:`solve` would go on exactly so (``closed_form=True``: the reduction, then
        the backend; ``False``: from the skip test on, rows not scaled again)."""
        self.stats.calls += 1
        u_ref = np.asarray(u_ref, float)
        A = np.asarray(A, float).reshape(len(b), self.n)
        b = np.asarray(b, float)
        if not self.closed_form:
            return self._solve(u_ref.tolist(), A.tolist(), b.tolist(), u_ref, None, None,
                               unit=True)
        return self._solve_arrays(u_ref, A, b, True, None)

    def interval_result(self, code: int, w: float, n_rows: int) -> FilterResult:
        """The result (and statistics) of a compiled one-input :meth:`solve`
        (:func:`cbfrrt.control.mobile.filter_kernel.disc_interval_1d`'s ``code`` and value)."""
        if not (self.n == 1 and self.closed_form):
            raise ValueError("interval_result needs one input and closed_form=True")
        self.stats.calls += 1
        return self._interval_outcome(code, w, n_rows)

    def exact_result(self, code: int, u) -> FilterResult:
        """The result (and statistics) of a compiled :meth:`solve` that its exact forms
        decided (:func:`cbfrrt.planning.cbf.qp_kernel.qp_exact`'s ``QP_SKIP`` with ``u = u_ref``, or
        ``QP_CLOSED`` with its answer)."""
        self.stats.calls += 1
        if code == QP_SKIP:
            self.stats.skipped += 1
            return FilterResult(np.array(u, float), QPStatus.SKIPPED, 0)
        if code != QP_CLOSED:
            raise ValueError(f"exact_result: code {code} is not an exact answer")
        self.stats.closed_form += 1
        self._last_u = np.array(u, float)
        return FilterResult(self._last_u, QPStatus.SOLVED, 1)

    def _solve(self, u, A, b, u_arr, A_arr, b_arr, unit: bool = False) -> FilterResult:
        """The skip test and the one-row projection with Python floats, then the solver.

        At a few rows and inputs a numpy call costs more than the arithmetic, so the two
        exact shortcuts that answer most calls (``u_ref`` feasible; the projection onto
        the most violated row feasible) run on lists; the rest (reduction, solver) on
        arrays.  Sums run in index order.  ``unit``: the rows are already unit normals.
        """
        st = self.stats
        lo, hi = self._lo_list, self._hi_list
        in_box = all(l <= x <= h for l, x, h in zip(lo, u, hi, strict=True))
        A, b, viol = self._kept_rows(u, A, b, unit)
        A_arr = b_arr = None
        if any(v != v for v in viol):  # NaN rows: the array path decides
            return self._solve_arrays(*self._as_arrays(u, A, b, u_arr, A_arr, b_arr), in_box, None)
        if in_box and (not viol or max(viol) <= FEAS_TOL):
            st.skipped += 1
            return FilterResult(u_arr if u_arr is not None else np.array(u, float),
                                QPStatus.SKIPPED, 0)
        # One violated row whose projection is feasible (the usual case).
        p = self._projection(u, A, b, viol) if in_box else None
        if p is not None and self.closed_form:
            st.closed_form += 1
            self._last_u = np.array(p, float)
            return FilterResult(self._last_u, QPStatus.SOLVED, 1)
        if (self.closed_form and self.n >= 2 and in_box and p is None
                and len(b) <= KKT_2D_MAX_ROWS):
            found = self.kkt_2d(u, A, b) if self.n == 2 else self.kkt_pairs(u, A, b)
            if found is not None:
                q, n_active = found
                st.closed_form += 1
                self._last_u = np.array(q, float)
                return FilterResult(self._last_u, QPStatus.SOLVED, n_active)
        return self._solve_arrays(*self._as_arrays(u, A, b, u_arr, A_arr, b_arr), in_box, p)

    def _kept_rows(self, u, A, b, unit: bool):
        """The rows that can be active, as lists, and their violations ``b_j - a_j u``.

        A zero row with ``b <= 0`` holds for every ``u`` and is never active: left out (the
        array path drops it too), e.g. the exactly inactive arm-barrier rows.  The others
        are scaled to unit normals (:func:`_unit_row`; not again with ``unit``): every
        tolerance after it is then independent of a row's scale."""
        scale = (lambda a, bj: (a, bj)) if unit else _unit_row
        if self.n == 2:
            u0, u1 = u
            rows = [scale(a, bj) for a, bj in zip(A, b, strict=True)
                    if bj > 0.0 or a[0] != 0.0 or a[1] != 0.0]
            viol = [bj - (a[0] * u0 + a[1] * u1) for a, bj in rows]
        else:
            rows = [scale(a, bj) for a, bj in zip(A, b, strict=True)
                    if bj > 0.0 or any(a)]
            viol = [bj - _dot(a, u) for a, bj in rows]
        return [r[0] for r in rows], [r[1] for r in rows], viol

    def _projection(self, u, A, b, viol):
        """The projection of ``u`` (in the box) onto the most violated row when it is
        feasible (the box exactly, every row within ``PROJ_TOL (1 + |b_j|)``), else None."""
        best, j, sq_j = -math.inf, -1, 0.0
        for i, (a, v) in enumerate(zip(A, viol, strict=True)):
            if v <= 0.0:  # a satisfied row is never the most violated one here
                continue
            sq = 0.0
            for ai in a:
                sq += ai * ai
            score = v / math.sqrt(sq if sq > 1e-300 else 1e-300)
            if score > best:
                best, j, sq_j = score, i, sq
        if not (j >= 0 and sq_j > 1e-24):
            return None
        c, a_j = viol[j] / sq_j, A[j]
        p = [ui + c * ai for ui, ai in zip(u, a_j, strict=True)]
        tol = PROJ_TOL * (1.0 + abs(b[j]))
        if not all(l <= x <= h for l, x, h in zip(self._lo_list, p, self._hi_list, strict=True)):
            return None
        if self.n == 2:
            p0, p1 = p
            ok = all(a[0] * p0 + a[1] * p1 >= bj - tol for a, bj in zip(A, b, strict=True))
        else:
            ok = all(_dot(a, p) >= bj - tol for a, bj in zip(A, b, strict=True))
        return p if ok else None

    def _as_arrays(self, u, A, b, u_arr, A_arr, b_arr):
        if A_arr is None:
            return (u_arr if u_arr is not None else np.array(u, float),
                    np.array(A, float).reshape(len(b), self.n), np.array(b, float))
        return u_arr, A_arr, b_arr

    def kkt_2d(self, u, A, b):
        r"""Two inputs: the exact minimiser by enumerating active sets, or ``None``.

        With the four box faces written as rows too, the minimiser of
        :math:`\|u - u_{ref}\|^2` over the polygon :math:`\{c_i^\top u \ge d_i\}` has at
        most two active constraints (two inputs; degenerate vertices aside).  Candidates:
        the projection onto one violated constraint (multiplier
        :math:`\lambda = 2 (d_i - c_i^\top u_{ref}) / |c_i|^2 > 0`), then the vertex of two
        non-parallel constraints with both multipliers of
        :math:`2 (u - u_{ref}) = \lambda_i c_i + \lambda_j c_j` non-negative.  A candidate
        that also satisfies every constraint is a KKT point of a strictly convex QP,
        hence the minimiser; the first one found is returned with its number of active
        constraints.  Rows are scaled to unit normals first; feasibility allows the
        round-off of a 2x2 solve (``KKT_TOL`` relative to the row's terms).  ``None``
        (no candidate passes, e.g. an infeasible problem or a degenerate vertex, or a
        non-finite input): the caller goes on to the reduction and the QP solver.  Used
        for references inside the box (the planner's case), so that references outside
        it keep the statuses of the general path.
        """
        u0, u1 = u
        if not (math.isfinite(u0) and math.isfinite(u1)):
            return None
        (lo0, lo1), (hi0, hi1) = self._lo_list, self._hi_list
        # Unit normals: the tolerances and the multiplier test do not depend on row scale.
        cons = []
        for a, bj in zip(A, b, strict=True):
            norm = math.sqrt(a[0] * a[0] + a[1] * a[1])  # as the compiled kernel
            if not (norm > 1e-12 and math.isfinite(bj / norm)):
                return None  # zero, huge or non-finite rows: the general path decides
            cons.append((a[0] / norm, a[1] / norm, bj / norm))
        cons += [(1.0, 0.0, lo0), (-1.0, 0.0, -hi0), (0.0, 1.0, lo1), (0.0, -1.0, -hi1)]

        def feasible(p0, p1):
            if not (math.isfinite(p0) and math.isfinite(p1)):
                return False
            for c0, c1, d in cons:
                t0, t1 = c0 * p0, c1 * p1
                if not t0 + t1 >= d - KKT_TOL * (1.0 + abs(d) + abs(t0) + abs(t1)):
                    return False
            return True

        for c0, c1, d in cons:
            v = d - (c0 * u0 + c1 * u1)
            if v > 0.0:  # violated: multiplier 2 v > 0
                p0, p1 = u0 + v * c0, u1 + v * c1
                if feasible(p0, p1):
                    return [p0, p1], 1
        n = len(cons)
        for i in range(n):
            ci0, ci1, di = cons[i]
            for j in range(i + 1, n):
                cj0, cj1, dj = cons[j]
                det = ci0 * cj1 - ci1 * cj0
                if abs(det) <= 1e-9:
                    continue  # (nearly) parallel unit normals: no vertex
                p0 = (di * cj1 - ci1 * dj) / det
                p1 = (ci0 * dj - di * cj0) / det
                g0, g1 = 2.0 * (p0 - u0), 2.0 * (p1 - u1)
                lam_i = (g0 * cj1 - cj0 * g1) / det
                lam_j = (ci0 * g1 - g0 * ci1) / det
                scale = KKT_TOL * (1.0 + abs(g0) + abs(g1))
                if lam_i >= -scale and lam_j >= -scale and feasible(p0, p1):
                    return [p0, p1], 2
        return None

    def kkt_pairs(self, u, A, b):
        r"""Three or more inputs: :meth:`kkt_2d`'s enumeration for active sets of one or
        two constraints, or ``None``.

        Constraints :math:`c_i^\top u \ge d_i`: the rows scaled to unit normals, then the
        box faces (``e_k u >= lo_k``, ``-e_k u >= -hi_k``).  With the residuals
        :math:`r_i = d_i - c_i^\top u_{ref}`, one active constraint gives
        :math:`u = u_{ref} + r_i c_i` (``r_i > 0``); two, with :math:`g = c_i^\top c_j`,
        :math:`\lambda_i = (r_i - g r_j) / (1 - g^2)`, :math:`\lambda_j = (r_j - g r_i) /
        (1 - g^2)` and :math:`u = u_{ref} + \lambda_i c_i + \lambda_j c_j` (the multipliers
        of :math:`2 (u - u_{ref})` are :math:`2 \lambda`, they must be non-negative).  The
        first candidate that satisfies every constraint is a KKT point of the strictly
        convex QP, hence the minimiser.  Tolerances as :meth:`kkt_2d`; the operations in
        the order of :func:`cbfrrt.planning.cbf.qp_kernel.kkt_pairs`.  ``None``: the solver decides
        (three or more active constraints, degenerate or infeasible instances).
        """
        if not all(math.isfinite(x) for x in u):
            return None
        cons = self._unit_constraints(A, b)
        if cons is None:
            return None
        res = [d - _dot(c, u) for c, d in cons]
        for (c, _), r in zip(cons, res, strict=True):
            if r > 0.0:
                p = [uk + r * ck for uk, ck in zip(u, c, strict=True)]
                if _feasible_nd(cons, p):
                    return p, 1
        return _pair_point(u, cons, res)

    def _unit_constraints(self, A, b):
        """The rows as unit normals ``(c, d)``, then the box faces (``e_k u >= lo_k``,
        ``-e_k u >= -hi_k``); None for a zero, huge or non-finite row."""
        n = self.n
        cons = []
        for a, bj in zip(A, b, strict=True):
            sq = 0.0
            for ak in a:
                sq += ak * ak
            norm = math.sqrt(sq)
            if not norm > 1e-12:
                return None
            d = bj / norm
            if not math.isfinite(d):
                return None
            cons.append(([ak / norm for ak in a], d))
        for k, (lo, hi) in enumerate(zip(self._lo_list, self._hi_list, strict=True)):
            e = [0.0] * n
            e[k] = 1.0
            f = [0.0] * n
            f[k] = -1.0
            cons += [(e, lo), (f, -hi)]
        return cons

    def _solve_arrays(self, u_ref, A, b, in_box: bool, p) -> FilterResult:
        """The rest of :meth:`_solve`: row reduction, closed forms, then the QP solver.

        ``p``: the feasible projection onto the most violated row (``closed_form=False``
        only), whose distance bounds the ball that contains the minimiser.
        """
        st = self.stats
        Ar = br = None
        if p is not None:
            # The minimiser lies within |p - u_ref| of u_ref: only rows that this ball
            # touches can be active.
            sq = np.einsum("mi,mi->m", A, A)
            radius = float(np.linalg.norm(np.asarray(p) - u_ref))
            norm = np.sqrt(sq)
            keep = (A @ u_ref - b) <= (radius + 1e-12) * norm
            keep &= norm > 1e-12
            Ar, br = A[keep] / norm[keep, None], b[keep] / norm[keep]
        if Ar is None:
            Ar, br, impossible = self.reduce(A, b, u_ref)
            if not impossible and self.n == 1 and len(br):
                impossible = self._interval_empty(Ar, br)
            if impossible:
                st.infeasible += 1
                return FilterResult(np.clip(u_ref, self.u_min, self.u_max), QPStatus.INFEASIBLE, 0)
            if len(br) == 0:  # only the bounds bind: the projection is a clip
                st.skipped += 1
                return FilterResult(np.clip(u_ref, self.u_min, self.u_max), QPStatus.SKIPPED, 0)
            if self.closed_form:
                p = self._closed_form(u_ref, Ar, br)
                if p is not None:
                    st.closed_form += 1
                    self._last_u = p
                    return FilterResult(p, QPStatus.SOLVED, len(br))
        t0 = time.perf_counter()
        u, status = self._backend.solve(u_ref, Ar, br, self.u_min, self.u_max)
        if status is QPStatus.NOT_CONVERGED and self._checker is not None:
            u2, status2 = self._checker.solve(u_ref, Ar, br, self.u_min, self.u_max)
            if status2 is not QPStatus.NOT_CONVERGED:
                u, status = u2, status2
        if status is QPStatus.SOLVED:
            u = self._polished(u_ref, Ar, br, u)
        st.solve_time_s += time.perf_counter() - t0
        st.solves += 1
        self._last_u = u if status is QPStatus.SOLVED else None
        if status is QPStatus.INFEASIBLE:
            st.infeasible += 1
        elif status is QPStatus.NOT_CONVERGED:
            st.not_converged += 1
        return FilterResult(u, status, len(br))

    def _polished(self, u_ref, A, b, u):
        """The solver's answer made reproducible: the rows and bounds it holds tight within
        ``self._polish_tol`` are solved as equalities (:func:`polish`, compiled), so the
        answer is exact for that active set, within that tolerance (a row forced tight at
        a slack below it moves the answer by up to about the tolerance), and does not
        depend on the last bits of the iterates (ProxQP's follow heap alignment).  If that
        fails the KKT test, DAQP's answer polished the same way; else the solver's own
        (counted, ``polish_rejected``)."""
        g = -2.0 * u_ref
        up = np.full(len(b), 1e20)
        z = np.empty(self.n)
        H = self._H
        if polish_active_set(H, g, A, b, up, self.u_min, self.u_max, u, self._polish_tol, z):
            return z
        if self._checker is not None:
            u2, status2 = self._checker.solve(u_ref, A, b, self.u_min, self.u_max)
            if status2 is QPStatus.SOLVED and polish_active_set(
                    H, g, A, b, up, self.u_min, self.u_max, u2, self._polish_tol, z):
                return z
        self.stats.polish_rejected += 1
        return u


def _dot(a, x) -> float:
    """``a . x`` summed in index order (as the compiled kernels sum)."""
    s = 0.0
    for ai, xi in zip(a, x, strict=True):
        s += ai * xi
    return s


def _feasible_nd(cons, p) -> bool:
    """Whether ``p`` satisfies every constraint ``c . p >= d`` to ``KKT_TOL`` (relative)."""
    if not all(math.isfinite(x) for x in p):
        return False
    for c, d in cons:
        s = sa = 0.0
        for ck, pk in zip(c, p, strict=True):
            t = ck * pk
            s += t
            sa += abs(t)
        if not s >= d - KKT_TOL * (1.0 + abs(d) + sa):
            return False
    return True


def _pair_point(u, cons, res):
    """:meth:`SafetyFilter.kkt_pairs` for two active constraints: the first feasible
    candidate with non-negative multipliers, ``(p, 2)``, or None."""
    bound = 2.0 * math.sqrt(len(u))
    nc = len(cons)
    for i in range(nc):
        ci, ri = cons[i][0], res[i]
        for j in range(i + 1, nc):
            cj, rj = cons[j][0], res[j]
            g = _dot(ci, cj)
            det = 1.0 - g * g
            if det <= 1e-9:
                continue
            li = (ri - g * rj) / det
            lj = (rj - g * ri) / det
            pre = -KKT_TOL * (1.0 + bound * (abs(li) + abs(lj)))
            if 2.0 * li < pre or 2.0 * lj < pre:
                continue
            p, s_abs = [], 0.0
            for uk, a1, a2 in zip(u, ci, cj, strict=True):
                pk = uk + li * a1 + lj * a2
                p.append(pk)
                s_abs += abs(2.0 * (pk - uk))
            scale = KKT_TOL * (1.0 + s_abs)
            if 2.0 * li >= -scale and 2.0 * lj >= -scale and _feasible_nd(cons, p):
                return p, 2
    return None


def _tight_rows(C, lo, up, lb, ub, x, tol):
    """The constraints tight at ``x`` (within ``tol``), bounds first then the rows of ``C``,
    in index order: ``[(normal, value it is held at, on its upper side)]``, or ``None``
    when more than ``n`` are tight (degenerate: :func:`polish` gives up)."""
    n = len(x)
    eye = np.eye(n)
    cons = [(eye[i], x[i], lb[i], ub[i]) for i in range(n)]
    cons += [(C[i], _dot(C[i], x), lo[i], up[i]) for i in range(len(C))]
    tight = []
    for a, r, lower, upper in cons:
        if r >= upper - tol or r <= lower + tol:
            if len(tight) == n:
                return None
            on_up = bool(r >= upper - tol)
            tight.append((a, upper if on_up else lower, on_up))
    return tight


def _solve_pivoting(K):
    """Solve ``K[:, :-1] s = K[:, -1]`` in place by Gaussian elimination with partial
    pivoting in index order (the first largest pivot), or ``None`` on an exactly zero
    pivot: the operations of :func:`cbfrrt.planning.cbf.qp_kernel.polish_active_set`, so both
    decide alike on singular and nearly singular systems (duplicate or near-parallel
    tight rows), where LAPACK's blocked LU would not."""
    d = K.shape[0]
    for c in range(d):
        p = c
        for r in range(c + 1, d):
            if abs(K[r, c]) > abs(K[p, c]):
                p = r
        if K[p, c] == 0.0:
            return None
        if p != c:
            K[[c, p]] = K[[p, c]]
        for r in range(c + 1, d):
            f = K[r, c] / K[c, c]
            if f != 0.0:
                K[r, c:] -= f * K[c, c:]
    sol = np.empty(d)
    for c in range(d - 1, -1, -1):
        acc = K[c, d]
        for j in range(c + 1, d):
            acc -= K[c, j] * sol[j]
        sol[c] = acc / K[c, c]
    return sol


def polish(H, g, C, lo, up, lb, ub, x, tol):
    """The minimiser on the active set of ``x``, exact for that active set within ``tol``,
    or None when it fails the KKT test (numpy reference of
    :func:`cbfrrt.planning.cbf.qp_kernel.polish_active_set`, which takes the same decisions and
    returns the same bits).

    QP: ``min 0.5 z'Hz + g'z`` s.t. ``lb <= z <= ub``, ``lo <= C z <= up``.  The bounds
    and rows within ``tol`` of a side at ``x`` are taken as equalities (more than ``n``:
    None); the KKT system ``[H A'; A 0] [z; y] = [-g; b]`` is solved by elimination with
    partial pivoting (:func:`_solve_pivoting`; an exactly zero pivot: None); the answer is
    returned when every multiplier (``y`` signed by the side it sits on) is ``>= -tol``
    and every bound and row holds to ``tol`` (then, ``H`` being positive definite, it is
    the unique minimiser of the QP with each constraint relaxed by ``tol``: a row forced
    to equality at slack below ``tol`` can move the answer by about ``tol``; a QP
    infeasible by more than ``tol`` is refused).

    ``tol`` is absolute.  The safety filter hands it rows scaled to unit normals, so there
    it is a distance in input units (``max(1e3 eps, 1e-7)``, 1e-6 by default).  It stays
    absolute: a tolerance relative to the rows' and bounds' magnitudes would take other
    rows as tight on the MPC's unnormalised rows (and at large bounds), and the executed
    motion's digests follow the polished answers bit for bit.
    """
    n = len(g)
    tight = _tight_rows(C, lo, up, lb, ub, x, tol)
    if tight is None:
        return None  # degenerate: more tight rows than inputs
    k = len(tight)
    K = np.zeros((n + k, n + k + 1))
    K[:n, :n] = H
    K[:n, -1] = -g
    for i, (a, value, _) in enumerate(tight):
        K[n + i, :n] = a
        K[:n, n + i] = a
        K[n + i, -1] = value
    sol = _solve_pivoting(K)
    if sol is None:
        return None
    z = sol[:n]
    for (_, _, on_up), y in zip(tight, sol[n:], strict=True):
        if not (y if on_up else -y) >= -tol:
            return None
    if not np.all(np.isfinite(z)):
        return None
    if np.any(z > ub + tol) or np.any(z < lb - tol):
        return None
    for c, lower, upper in zip(C, lo, up, strict=True):
        r = _dot(c, z)
        if r > upper + tol or r < lower - tol:
            return None
    return z

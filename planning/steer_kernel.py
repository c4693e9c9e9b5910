"""What the compiled SafeSteer edges of both robot families share: their exit codes, their
counters, the goal test and how one sub-step's QP answer is settled and recorded.

The family kernels are :func:`cbfrrt.planning.mobile.edge_kernel.edge_planar` and
:func:`cbfrrt.planning.arm.edge_kernel.edge_arm`; the Python side that composes their
bundles and solves the QPs they hand back is :mod:`cbfrrt.planning.compiled_steer`.
"""

from __future__ import annotations

from numba import njit

from cbfrrt.planning.cbf.qp_kernel import QP_CLOSED, QP_FALLBACK, QP_INFEASIBLE, QP_SKIP

# =========================================================================== SafeSteer edges
#
# One call integrates the sub-steps of one SafeSteer edge (paper Alg. 3): the CBF rows at
# (x_k, t_k), the QP by its exact forms, the step, the goal test and the truncation rule
# (§7.4).  The numpy reference is ``SteeringCBFRRT`` with ``compiled=False``
# (``Barrier.rows_batch``, ``SafetyFilter.solve``, ``model.step``); the
# operations follow it term by term (no ``fastmath``), so trees agree to round-off
# (``tests/planning/test_steer_kernel.py``).  Where the exact forms cannot decide a QP the call
# returns FALLBACK with the rows and ``u_ref`` in its buffers; Python solves that QP
# (:meth:`cbfrrt.planning.cbf.safety_filter.SafetyFilter.solve`) and resumes the edge with the answer.

EDGE_DONE = 0  # all n_sub sub-steps integrated


EDGE_GOAL = 1  # a sub-node entered the goal ball: the edge ends there


EDGE_INFEASIBLE = 2  # the 1-D interval is empty at sub-step k: the edge is cut there


EDGE_FALLBACK = 3  # the exact forms do not decide the QP at sub-step k: Python solves it


EDGE_UNSAFE = 4  # a barrier turned negative at sub-node k + 1: the edge is cut at k


# counters: calls, skipped, closed forms, infeasible, last-solution state (0 unchanged,
# 1 ``last_u`` holds the latest closed-form answer, 2 cleared by an infeasible interval)
C_CALLS, C_SKIP, C_CLOSED, C_INFEAS, C_LAST = 0, 1, 2, 3, 4


@njit(cache=True)
def goal_hit(x, goal, r_goal2):
    dg = 0.0
    for i in range(goal.shape[0]):
        e = x[i] - goal[i]
        dg += e * e
    return dg <= r_goal2


@njit(cache=True, inline="always")
def settle(code, u_ref, out, counters, last_u):
    """After :func:`qp_exact`: a decided answer is counted (:func:`record`) and, when
    ``u_ref`` already holds, copied into ``out``."""
    if code != QP_FALLBACK:
        record(code, counters, out, last_u)
        if code == QP_SKIP:
            for i in range(u_ref.shape[0]):
                out[i] = u_ref[i]


@njit(cache=True)
def record(code, counters, out, last_u):
    counters[C_CALLS] += 1
    if code == QP_SKIP:
        counters[C_SKIP] += 1
    elif code == QP_CLOSED:
        counters[C_CLOSED] += 1
        for i in range(last_u.shape[0]):
            last_u[i] = out[i]
        counters[C_LAST] = 1
    elif code == QP_INFEASIBLE:
        counters[C_INFEAS] += 1
        counters[C_LAST] = 2


@njit(cache=True)
def crossed(hb, hp, m, first):
    """Whether some row's ``h`` went from ``>= 0`` (``hp``, the previous sub-node) to
    ``< 0`` (``hb``, this one); ``hp`` becomes ``hb``.  ``first``: the edge's first node
    (its parent vertex, already in the tree): nothing to compare with.  A row already
    negative before (an unsafe start that the CBF drives back) may stay negative."""
    crossed = False
    for j in range(m):
        h = hb[j]
        if h < 0.0 and not first and not hp[j] < 0.0:
            crossed = True
        hp[j] = h
    return crossed

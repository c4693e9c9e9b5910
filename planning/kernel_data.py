"""The bundles the compiled kernels read (numba takes a NamedTuple of arrays and scalars as
one typed argument).

Each object that owns the data builds its bundle: the model
(:meth:`~cbfrrt.planning.dynamics.SingleIntegrator.kernel_data`), every barrier the
kernels cover (``Barrier.kernel_data``), the planner (:class:`EdgeQuery`) and the safety
filter's bounds (:class:`QPTables`); :mod:`cbfrrt.planning.compiled_steer` composes them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# --------------------------------------------------------------------------- kernel data
#
# What the edge kernels read, as a few bundles (numba takes a NamedTuple of arrays and
# scalars as one typed argument).  Each object that owns the data builds its bundle: the
# model (:meth:`~cbfrrt.planning.dynamics.SingleIntegrator.kernel_data`), every barrier the
# kernels cover (``Barrier.kernel_data``), the planner (:class:`EdgeQuery`) and the safety
# filter's bounds (:class:`QPTables`); :mod:`cbfrrt.planning.compiled_steer` composes them.
# The edge kernels unpack ModelTables, QPTables, EdgeQuery and EdgeWork by position at
# their top: a new field goes at the end, and into those unpackings.


class ModelTables(NamedTuple):
    """A planning model: ``kind`` 0 single integrator (``par = (v_ref,)``), 1 constant-speed
    unicycle (``par = (v, heading_gain, omega_max)``)."""

    kind: int
    par: np.ndarray


class CullTables(NamedTuple):
    """What the planar edge kernel reads to leave out the discs that cannot matter
    (:mod:`cbfrrt.planning.mobile.cull_kernel`): ``on``; ``par`` = (delta, t_chunk, tau,
    u_thresh, eps): a chunk's anchor radius [m] and duration [s], the path buckets' length
    [s], the input norm the culling is sized for and the slack a culled row keeps; the
    circles' speeds; each path's bucket boxes ``(xmin, xmax, ymin, ymax)`` and largest
    speeds, with per-path offsets; and the chunk's scratch (``cand``: the kept discs,
    ``mark``: the chunk that last kept each, ``state``: kept count, chunk serial, chunks,
    full recomputes, kept discs summed over chunks; ``fstate``: anchor x, y, start time,
    the certified input norm)."""

    on: bool
    par: np.ndarray
    cv_speed: np.ndarray
    p_box: np.ndarray
    p_vmax: np.ndarray
    p_boff: np.ndarray
    cand: np.ndarray
    mark: np.ndarray
    state: np.ndarray
    fstate: np.ndarray


class DiscTables(NamedTuple):
    """A disc barrier: constant-velocity discs (centres, velocities, squared radii), then
    time-stamped path discs (times, positions, per-path offsets into them, squared radii);
    ``gains``: ``(k,)`` (single integrator) or ``(k1, k2)`` (unicycle ECBF); ``cull``: the
    culling tables (:class:`CullTables`, ``on = False``: every disc every sub-step);
    ``p_at``: scratch, each path's segment index at its latest query (where the next
    search starts: a sub-step's time is near the previous one's)."""

    cv_c: np.ndarray
    cv_v: np.ndarray
    cv_r2: np.ndarray
    p_t: np.ndarray
    p_x: np.ndarray
    p_off: np.ndarray
    p_r2: np.ndarray
    gains: np.ndarray
    n_rows: int
    cull: CullTables
    p_at: np.ndarray


class BoxTables(NamedTuple):
    """State bounds ``lo <= x <= hi``; ``gains``: ``(k,)`` or ``(k1, k2)`` (unicycle ECBF);
    ``present``: False for a stack without bounds (no rows)."""

    lo: np.ndarray
    hi: np.ndarray
    gains: np.ndarray
    present: bool
    n_rows: int


class ChainTables(NamedTuple):
    """The forward pass of an arm (``BatchedCapsuleKinematics``) for its planned columns:
    joint parents, joint ``q`` indices, axis-aligned placements ``M'_j``, each capsule
    point's joint slot and local position, each planned column's joint slot, the support
    mask (point, column)."""

    parent: np.ndarray
    qidx: np.ndarray
    Mj: np.ndarray
    pt_slot: np.ndarray
    local: np.ndarray
    colslot: np.ndarray
    supp: np.ndarray


class CapsuleTables(NamedTuple):
    """A capsule-sphere barrier: the full configuration (``q``, scratch: the planned joints
    ``dofs`` are written into it), the chain, sphere centres (at ``t = 0``), activation
    thresholds and radius sums squared ``(L, S)``, the gain ``k``, the forward pass's
    scratch (joint poses ``T``, points ``pts``, point Jacobians ``J``), the spheres'
    constant velocities ``vel (S, 3)``, ``moving`` (some velocity is not zero: the rows
    take the time) and the scratch of the centres at a sub-node's time ``ct (S, 3)``."""

    q: np.ndarray
    dofs: np.ndarray
    chain: ChainTables
    centers: np.ndarray
    act1: np.ndarray
    act2: np.ndarray
    rsum2: np.ndarray
    k: float
    T: np.ndarray
    pts: np.ndarray
    J: np.ndarray
    n_rows: int
    vel: np.ndarray
    moving: bool
    ct: np.ndarray


class QPTables(NamedTuple):
    """The safety filter as the exact forms read it: input bounds, ``closed_form`` and the
    tolerances (``compiled_steer.KERNEL_TOLS``)."""

    u_min: np.ndarray
    u_max: np.ndarray
    closed: bool
    tols: np.ndarray


class EdgeQuery(NamedTuple):
    """One edge: sub-steps, their length, the start time, the steering parameter, the goal
    (its first components) and the goal radius squared."""

    n_sub: int
    dt: float
    t0: float
    steer: np.ndarray
    goal: np.ndarray
    r_goal2: float


class EdgeWork(NamedTuple):
    """Buffers of one edge: states ``X``, rows ``A``, ``b``, the reference ``u_ref``, the
    QP's scratch ``cons`` and ``viol``, its answer ``out``, the latest closed-form answer
    ``last_u``, the counters (``C_*``), every row's ``h`` at this and the previous sub-node
    (``hb``, ``hp``) and the solver's answer to resume with (``u_given``)."""

    X: np.ndarray
    A: np.ndarray
    b: np.ndarray
    u_ref: np.ndarray
    cons: np.ndarray
    viol: np.ndarray
    out: np.ndarray
    last_u: np.ndarray
    counters: np.ndarray
    hb: np.ndarray
    hp: np.ndarray
    u_given: np.ndarray


def cull_tables(cv_speed, p_box, p_vmax, p_boff, on: bool = False, par=None) -> CullTables:
    """Culling tables over ``len(cv_speed)`` circles and ``len(p_boff) - 1`` paths, with
    fresh scratch (``par`` default zeros: set by the planner that turns culling on)."""
    n = len(cv_speed) + len(p_boff) - 1
    return CullTables(bool(on), np.zeros(5) if par is None else np.asarray(par, np.float64),
                      np.ascontiguousarray(cv_speed, np.float64),
                      np.ascontiguousarray(p_box, np.float64).reshape(-1, 4),
                      np.ascontiguousarray(p_vmax, np.float64),
                      np.ascontiguousarray(p_boff, np.int64),
                      np.zeros(n, np.int64), np.full(n, -1, np.int64), np.zeros(5, np.int64),
                      np.zeros(4))

"""Capsule-sphere control barrier functions for manipulators (paper §7.2-7.3).

Every link is a capsule (a segment ``[p0_j(q), p1_j(q)]`` of radius ``r_j``), every
obstacle a sphere ``(c_i, R_i)``; with ``p`` the segment point closest to ``c`` (from
:func:`segment_closest`) and ``d = p - c`` the barrier is ``h_ij(q) = |d|^2 - (R_i + r_j)^2``
(exact for the capsule, ends included, not the paper's infinite cylinder), its gradient
``2 d^T ((1-s) J0 + s J1)``, and the row for ``q' = u`` is ``grad h . u >= -k h``. A row is
active while the surface clearance ``|d| - (R_i + r_j)`` is below ``delta_1`` (the centre
projects inside the segment) or ``delta_2`` (beyond an end); inactive rows are excluded
exactly (``A = 0``, ``b = INACTIVE_B``). Spheres may move at constant velocity,
``c_i(t) = c_i + v_i t``: then ``h`` depends on ``t`` too, ``dh/dt = -2 d . v_i``, and the
row is ``grad h . u >= 2 d . v_i - k h`` (space-time planning, paper §5.3).
:class:`CapsuleSphereBarrier` holds the rows (on a subset ``active_dofs`` of the joints,
the others at ``q_fixed``) and its kernel tables, :class:`BatchedCapsuleKinematics` the
vectorised forward kinematics.

Derivation: docs/derivations.md ("Arm barriers").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from cbfrrt.planning.arm.kinematics import ArmKinematics, find_frame
from cbfrrt.planning.cbf.barriers import Barrier
from cbfrrt.planning.geometry import Sphere
from cbfrrt.planning.kernel_data import CapsuleTables, ChainTables

INACTIVE_B = -1e30  # right-hand side of an excluded row: 0 . u >= -1e30 always holds

_AXES = {"RX": 0, "RY": 1, "RZ": 2}


def _joint_axis(joint: pin.JointModel) -> np.ndarray:
    """Unit rotation axis of a revolute joint in its own frame."""
    short = joint.shortname()
    for key, i in _AXES.items():
        if short == f"JointModel{key}":
            ax = np.zeros(3)
            ax[i] = 1.0
            return ax
    if short == "JointModelRevoluteUnaligned":
        ax = np.asarray(joint.axis, float)
        return ax / np.linalg.norm(ax)
    raise ValueError(f"only revolute joints are supported, got {short}")


def _align_z(axis: np.ndarray) -> np.ndarray:
    """A rotation ``B`` with ``B e_z = axis`` (identity for the z axis)."""
    z = np.array([0.0, 0.0, 1.0])
    a = axis / np.linalg.norm(axis)
    v, c = np.cross(z, a), float(z @ a)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


def _homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


class BatchedCapsuleKinematics:
    """Capsule segment endpoints and Jacobians for ``K`` configurations at once.

    Built from the same Pinocchio model and capsules as an :class:`ArmKinematics`.
    Every joint frame is re-expressed so that its rotation axis is its local z
    (``B_j e_z = axis_j``; ``B_j = I`` for the z-axis hinges of the MJCF models), so
    the forward pass is ``T_j = T_parent(j) * M'_j * Rz(q_j)`` with the constant
    ``M'_j = B_parent^T * jointPlacement_j * B_j``, in batched 4x4 numpy products.
    Point Jacobian columns are ``w_i x (p - o_i)`` for every revolute joint ``i`` that
    supports the point's link (``w_i``: world axis = z column of ``T_i``, ``o_i``: its
    origin), zero otherwise.
    """

    def __init__(self, kin: ArmKinematics):
        model = kin.model
        self.nq = kin.nq
        self.n_capsules = kin.n_capsules
        nj = model.njoints
        for j in range(1, nj):
            if model.joints[j].nq != 1:
                raise ValueError("only one-dof joints are supported")
        # Moving joints 1..nj-1 become slots 0..nj-2.
        self._parent_slot = [int(model.parents[j]) - 1 for j in range(1, nj)]
        self._qidx = np.array([int(model.joints[j].idx_q) for j in range(1, nj)])
        B = [np.eye(3)] + [_align_z(_joint_axis(model.joints[j])) for j in range(1, nj)]
        M = []
        for j in range(1, nj):
            pl = model.jointPlacements[j]
            Bp = B[int(model.parents[j])]
            M.append(_homogeneous(Bp.T @ pl.rotation @ B[j], Bp.T @ pl.translation))
        self._M = np.array(M)  # (nJ, 4, 4)
        slot_of_col = np.zeros(self.nq, dtype=int)
        slot_of_col[self._qidx] = np.arange(nj - 1)
        self._slot_of_col = slot_of_col
        slots, local = [], []
        for cap in kin.capsules:
            frame = find_frame(model, cap.body)
            jid = int(frame.parentJoint)
            if jid == 0:
                raise ValueError(f"capsule {cap.name!r} is not moved by any joint")
            for p in (cap.p0_local, cap.p1_local):
                slots.append(jid - 1)
                local.append(np.append(B[jid].T @ frame.placement.act(np.asarray(p, float)), 1.0))
        self._pt_slot = np.array(slots)
        self._local = np.array(local)[:, :, None]  # (P, 4, 1) homogeneous, aligned frames
        self._col_cache: dict = {}
        # support[p, c] = 1 if joint column c moves point p.
        self._support = np.zeros((len(slots), self.nq))
        for r, sl in enumerate(slots):
            for jj in model.supports[sl + 1]:
                if jj > 0:
                    self._support[r, model.joints[jj].idx_v] = 1.0

    def kernel_data(self, cols: np.ndarray) -> ChainTables:
        """The chain the compiled arm rows read, for the planned joint columns ``cols``:
        joint parents, joint ``q`` indices, the axis-aligned placements ``M'_j``, each
        capsule point's joint slot and local position, the joint slot of each planned
        column and the support mask (point, column)."""
        return ChainTables(
            np.array(self._parent_slot, np.int64), np.asarray(self._qidx, np.int64),
            np.ascontiguousarray(self._M, float), np.asarray(self._pt_slot, np.int64),
            np.ascontiguousarray(self._local[:, :3, 0], float),
            np.asarray(self._slot_of_col[cols], np.int64),
            np.ascontiguousarray(self._support[:, cols], float),
        )

    def transforms(self, Q: np.ndarray) -> np.ndarray:
        """World poses of the (axis-aligned) joint frames: ``(K, nJ, 4, 4)``."""
        Q = np.asarray(Q, float)
        Kn, nJ = Q.shape[0], len(self._parent_slot)
        qj = Q[:, self._qidx]
        c, s = np.cos(qj), np.sin(qj)
        Rz = np.zeros((Kn, nJ, 16))
        Rz[..., 0] = c
        Rz[..., 5] = c
        Rz[..., 1] = -s
        Rz[..., 4] = s
        Rz[..., 10] = 1.0
        Rz[..., 15] = 1.0
        L = self._M @ Rz.reshape(Kn, nJ, 4, 4)
        T = np.empty_like(L)
        for j, p in enumerate(self._parent_slot):
            T[:, j] = L[:, j] if p < 0 else T[:, p] @ L[:, j]
        return T

    def _columns(self, columns):
        key = None if columns is None else tuple(int(c) for c in columns)
        cached = self._col_cache.get(key)
        if cached is None:
            cols = np.arange(self.nq) if columns is None else np.asarray(columns, int)
            cached = (self._slot_of_col[cols], self._support[None, :, None, cols], len(cols))
            self._col_cache[key] = cached
        return cached

    def forward(self, Q: np.ndarray, jacobians: bool = True, columns=None):
        """Endpoints ``P (K, L, 2, 3)`` and, if asked, Jacobians ``J (K, L, 2, 3, nc)``.

        ``columns``: the joint columns (indices into ``q``) of the Jacobians; default all.
        """
        T = self.transforms(Q)
        Kn = T.shape[0]
        pts = (T[:, self._pt_slot] @ self._local)[:, :, :3, 0]  # (K, P, 3)
        P = pts.reshape(Kn, self.n_capsules, 2, 3)
        if not jacobians:
            return P, None
        slots, support, nc = self._columns(columns)
        Tc = T[:, slots]
        w = np.swapaxes(Tc[:, None, :, :3, 2], 2, 3)  # (K, 1, 3, nc) world axes
        lever = pts[:, :, :, None] - np.swapaxes(Tc[:, None, :, :3, 3], 2, 3)  # (K, P, 3, nc)
        J = w[:, :, _I1] * lever[:, :, _I2] - w[:, :, _I2] * lever[:, :, _I1]  # w x lever
        J *= support
        return P, J.reshape(Kn, self.n_capsules, 2, 3, nc)


_I1 = np.array([1, 2, 0])
_I2 = np.array([2, 0, 1])


def segment_closest(P: np.ndarray, C: np.ndarray):
    """Closest points of capsule axes to sphere centres.

    Args:
        P: endpoints ``(K, L, 2, 3)``.
        C: centres ``(S, 3)``, or ``(K, S, 3)`` (one set per configuration: moving spheres).

    Returns:
        ``s_raw (K, L, S)`` (unclamped projection parameter ``s*``), ``s (K, L, S)``
        (clamped to [0, 1]) and ``d (K, L, S, 3)`` (closest point minus centre).
    """
    if C.ndim == 3:
        C = C[:, None]  # (K, 1, S, 3)
    p0 = P[:, :, 0]
    e = P[:, :, 1] - p0  # (K, L, 3)
    ee = np.einsum("kla,kla->kl", e, e)
    w = C - p0[:, :, None, :]  # (K, L, S, 3)
    s_raw = np.einsum("klsa,kla->kls", w, e) / np.maximum(ee, 1e-300)[:, :, None]
    s = np.clip(s_raw, 0.0, 1.0)
    d = s[..., None] * e[:, :, None, :] - w
    return s_raw, s, d


class CapsuleSphereBarrier(Barrier):
    """``h_ij = dist(c_i, segment_j)^2 - (R_i + r_j)^2`` for ``q' = u`` (module docstring).

    Args:
        kin: kinematics of the arm (its Pinocchio model and capsules are used).
        spheres: obstacles, centres (at ``t = 0``) and constant velocities in the world
            frame of ``kin``'s model.
        k: CBF gain, rows ``grad_h . u >= -k h``.
        delta_1: activation threshold on the surface clearance when the centre
            projects inside the segment (case 1) [m].
        delta_2: the same when it projects outside (case 2) [m].
        active_dofs: indices of the planned joints (default: all).
        q_fixed: full configuration supplying the other joints (required when
            ``active_dofs`` is a strict subset).
        margin: extra clearance added to every ``R_i + r_j`` [m] (default 0, the
            paper's barrier).

    Rows are ordered capsule-major: row ``j * S + i`` is capsule ``j`` vs sphere ``i``.
    The queries take the times ``T (K,)`` of the states; ``T = None`` means ``t = 0``
    (the same for static spheres).
    """

    kernel_kind = "capsules"

    def __init__(
        self,
        kin: ArmKinematics,
        spheres: Sequence[Sphere],
        k: float,
        delta_1: float,
        delta_2: float,
        active_dofs: Sequence[int] | None = None,
        q_fixed: np.ndarray | None = None,
        margin: float = 0.0,
    ):
        self.kin = kin
        self.batched = BatchedCapsuleKinematics(kin)
        nq = kin.nq
        self.spheres = list(spheres)
        self.k = float(k)
        self.delta_1, self.delta_2 = float(delta_1), float(delta_2)
        if not (self.delta_1 > 0 and self.delta_2 > 0):
            raise ValueError("delta_1 and delta_2 must be positive")
        if active_dofs is None:
            active_dofs = list(range(nq))
        self.active_dofs = np.array(active_dofs, dtype=int)
        if len(set(self.active_dofs.tolist())) != len(self.active_dofs) or not np.all(
            (self.active_dofs >= 0) & (self.active_dofs < nq)
        ):
            raise ValueError(f"active_dofs must be distinct indices in [0, {nq}): {active_dofs}")
        if q_fixed is None:
            if len(self.active_dofs) != nq:
                raise ValueError("q_fixed is required when only some joints are active")
            q_fixed = np.zeros(nq)
        self.q_fixed = np.asarray(q_fixed, float).reshape(-1).copy()
        if self.q_fixed.shape != (nq,):
            raise ValueError(f"q_fixed must have {nq} entries")
        self.n_u = len(self.active_dofs)
        self._cols = tuple(int(c) for c in self.active_dofs)
        self._identity = bool(np.array_equal(self.active_dofs, np.arange(nq)))
        self.centers = (
            np.array([s.center for s in self.spheres], float).reshape(-1, 3)
        )
        self.velocities = np.array([s.velocity for s in self.spheres], float).reshape(-1, 3)
        self.moving = bool(np.any(self.velocities != 0.0))
        r_obs = np.array([s.radius for s in self.spheres], float)
        # Radius sums (L, S): geometric (clearance, activation) and with the margin (h).
        self.rsum = np.asarray(kin.radii)[:, None] + r_obs[None, :]
        self.margin = float(margin)
        self._rsum2 = (self.rsum + self.margin) ** 2
        self._act1 = (self.rsum + self.delta_1) ** 2
        self._act2 = (self.rsum + self.delta_2) ** 2
        self._labels = [
            f"{cap.name}|sphere{i}" for cap in kin.capsules for i in range(len(self.spheres))
        ]

    # ---------------------------------------------------------------- helpers
    @property
    def labels(self) -> list[str]:
        return self._labels

    def kernel_data(self) -> CapsuleTables:
        """The tables of :func:`cbfrrt.planning.arm.edge_kernel.arm_rows_at`, from the Pinocchio model
        this barrier was built on (:class:`BatchedCapsuleKinematics`): ``q_fixed`` (a
        copy, the kernel's scratch), the planned joints, the chain, sphere centres,
        activation thresholds and radius sums squared, the gain ``k``, the forward
        pass's scratch, the spheres' velocities, whether any moves, and the scratch of
        their centres at a sub-node's time."""
        cols = np.asarray(self.active_dofs, np.int64)
        chain = self.batched.kernel_data(cols)
        nJ, P = len(chain.parent), len(chain.pt_slot)
        return CapsuleTables(
            self.q_fixed.copy(), cols, chain,
            np.ascontiguousarray(self.centers, float).reshape(-1, 3),
            np.ascontiguousarray(self._act1, float), np.ascontiguousarray(self._act2, float),
            np.ascontiguousarray(self._rsum2, float), self.k,
            np.zeros((nJ, 3, 4)), np.zeros((P, 3)), np.zeros((P, 3, self.n_u)), self.n_rows,
            np.ascontiguousarray(self.velocities, float).reshape(-1, 3), self.moving,
            np.zeros((len(self.spheres), 3)),
        )

    def full_q(self, X: np.ndarray) -> np.ndarray:
        """Full configurations ``(K, nq)`` from planner states ``(K, n_u)``."""
        X = np.asarray(X, float).reshape(-1, self.n_u)
        if self._identity:
            return X
        Q = np.broadcast_to(self.q_fixed, (len(X), len(self.q_fixed))).copy()
        Q[:, self.active_dofs] = X
        return Q

    def centers_at(self, T) -> np.ndarray:
        """Sphere centres at the times ``T (K,)``: ``(K, S, 3)``; ``(S, 3)`` when no sphere
        moves or ``T`` is ``None`` (``t = 0``)."""
        if not self.moving or T is None:
            return self.centers
        T = np.asarray(T, float).reshape(-1)
        return self.centers[None] + self.velocities[None] * T[:, None, None]

    def _geometry(self, X, jacobians, T=None):
        """Endpoints, Jacobians (active columns), ``s*``, clamped ``s`` and ``d``."""
        P, J = self.batched.forward(self.full_q(X), jacobians, self._cols)
        s_raw, s, d = segment_closest(P, self.centers_at(T))
        return P, J, s_raw, s, d

    def _d_dot_v(self, d):
        """``d . v_i`` of every pair ``(K, L, S)``, summed in the kernel's order."""
        v = self.velocities
        return d[..., 0] * v[:, 0] + d[..., 1] * v[:, 1] + d[..., 2] * v[:, 2]

    def _flat(self, a):
        return a.reshape(a.shape[0], -1)

    def _active(self, s_raw, s, dist2):
        """Activation from the squared distance: ``g < delta  <=>  |d|^2 < (R + r + delta)^2``."""
        # s == s_raw exactly when the projection falls inside the segment (case 1).
        return dist2 < np.where(s_raw == s, self._act1, self._act2)

    # ---------------------------------------------------------------- queries
    def values_batch(self, X, T=None):
        _, _, _, _, d = self._geometry(X, False, T)
        return self._flat(np.einsum("klsa,klsa->kls", d, d) - self._rsum2)

    def clearance_batch(self, X, T=None) -> np.ndarray:
        """Surface clearance ``|d| - (R + r)`` [m] of every pair: ``(K, m)``."""
        _, _, _, _, d = self._geometry(X, False, T)
        return self._flat(np.linalg.norm(d, axis=-1) - self.rsum)

    def active_batch(self, X, T=None) -> np.ndarray:
        """Activation mask ``(K, m)`` (paper §7.3, thresholds on the surface clearance)."""
        _, _, s_raw, s, d = self._geometry(X, False, T)
        return self._flat(self._active(s_raw, s, np.einsum("klsa,klsa->kls", d, d)))

    def _grad(self, J, s, d):
        r"""``2 d^T ((1 - s) J0 + s J1)`` as one product: ``[(1-s) d, s d] @ [J0; J1]``."""
        Kn, L, S = s.shape
        D = np.empty((Kn, L, S, 2, 3))
        D[:, :, :, 1] = s[..., None] * d
        D[:, :, :, 0] = d - D[:, :, :, 1]
        G = D.reshape(Kn, L, S, 6) @ J.reshape(Kn, L, 6, self.n_u)
        return 2.0 * G.reshape(Kn, L * S, self.n_u)

    def grad_batch(self, X, T=None) -> np.ndarray:
        """``dh/dx`` over the active joints, for every pair: ``(K, m, n_u)``."""
        _, J, _, s, d = self._geometry(X, True, T)
        return self._grad(J, s, d)

    def time_derivative_batch(self, X, T=None) -> np.ndarray:
        """``dh/dt`` at fixed joints (the spheres' motion), every pair: ``(K, m)``."""
        _, _, _, _, d = self._geometry(X, False, T)
        return self._flat(-2.0 * self._d_dot_v(d))

    def h_dot(self, x, t, u):
        """Exact time derivative of every ``h`` along ``x' = u`` at time ``t``: ``(m,)``."""
        X, T = np.asarray(x, float)[None], np.array([float(t)])
        return (self.grad_batch(X, T)[0] @ np.asarray(u, float)
                + self.time_derivative_batch(X, T)[0])

    def rows_batch(self, X, T=None):
        _, J, s_raw, s, d = self._geometry(X, True, T)
        dist2 = np.einsum("klsa,klsa->kls", d, d)
        active = self._flat(self._active(s_raw, s, dist2))
        A = self._grad(J, s, d)
        A *= active[..., None]
        b = self._flat(dist2 - self._rsum2) * -self.k
        if self.moving:  # grad h . u >= -k h - dh/dt = -k h + 2 d . v
            b += self._flat(2.0 * self._d_dot_v(d))
        b = np.where(active, b, INACTIVE_B)
        return A, b


def capsule_clearances(kin: ArmKinematics, spheres: Sequence[Sphere], q,
                       t: float = 0.0) -> np.ndarray:
    """Surface clearance ``dist(c_i(t), segment_j) - (R_i + r_j)`` [m], shape ``(L, S)``.

    Uses :meth:`ArmKinematics.segments` (independent of the batched pass above).
    """
    p0, p1 = kin.segments(np.asarray(q, float))
    P = np.stack([p0, p1], axis=1)[None]
    C = np.array([s.center_at(t) for s in spheres], float).reshape(-1, 3)
    _, _, d = segment_closest(P, C)
    r_obs = np.array([s.radius for s in spheres], float)
    return np.linalg.norm(d[0], axis=-1) - (np.asarray(kin.radii)[:, None] + r_obs[None, :])


def min_capsule_clearance(kin: ArmKinematics, spheres: Sequence[Sphere], q,
                          t: float = 0.0) -> float:
    """Smallest capsule-sphere surface clearance [m] at ``q`` and time ``t`` (``inf``
    without spheres)."""
    if not spheres:
        return float("inf")
    return float(capsule_clearances(kin, spheres, q, t).min())

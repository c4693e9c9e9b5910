"""Forward kinematics of manipulator link capsules, for arm barriers (paper §7.2-7.3).

Each link is over-approximated by a capsule: the set of points within ``radius`` of a
segment ``[p0, p1]`` fixed in one link frame. The barriers need, for every capsule, the
segment's world endpoints and their translational Jacobians w.r.t. the joint angles:

    p_k(q) = oMf(q) * p_k_local,        J_k(q) = d p_k / d q   (k = 0, 1)

Everything here is pure computation on a ``pinocchio.Model`` (no file I/O, no MuJoCo).
Units: metres, radians. World frame = the model's universe frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin


@dataclass(frozen=True, eq=False)
class LinkCapsule:
    """A collision capsule rigidly attached to one link.

    Attributes:
        name: capsule (geom) name, e.g. ``"link1_collision"``.
        body: name of the link frame the endpoints are expressed in (the MJCF body name,
            which is also the name of Pinocchio's BODY frame).
        p0_local: segment start in the ``body`` frame [m], shape (3,).
        p1_local: segment end in the ``body`` frame [m], shape (3,).
        radius: capsule radius [m].
    """

    name: str
    body: str
    p0_local: np.ndarray
    p1_local: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        for attr in ("p0_local", "p1_local"):
            arr = np.array(getattr(self, attr), dtype=float).reshape(-1)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"{attr} of capsule {self.name!r} must be 3 finite numbers")
            arr.setflags(write=False)
            object.__setattr__(self, attr, arr)
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius of capsule {self.name!r} must be positive, got {self.radius}")
        object.__setattr__(self, "radius", float(self.radius))

    @property
    def length(self) -> float:
        """Length of the capsule's axis segment [m] (the caps add ``radius`` at each end)."""
        return float(np.linalg.norm(self.p1_local - self.p0_local))


# skew(p) = [[0, -z, y], [z, 0, -x], [-y, x, 0]] is linear in p: skew(p).ravel() = p @ _SKEW.
_SKEW = np.array(
    [
        [0, 0, 0, 0, 0, -1, 0, 1, 0],  # x
        [0, 0, 1, 0, 0, 0, -1, 0, 0],  # y
        [0, -1, 0, 1, 0, 0, 0, 0, 0],  # z
    ],
    dtype=float,
)


def find_frame(model: pin.Model, name: str) -> pin.Frame | None:
    """The BODY frame called ``name`` if there is one, else any frame of that name."""
    fid = model.getFrameId(name, pin.FrameType.BODY)
    if fid >= model.nframes and model.existFrame(name):
        fid = model.getFrameId(name)
    return model.frames[fid] if fid < model.nframes else None


class ArmKinematics:
    """World positions and Jacobians of link-capsule segments and of the end effector.

    Args:
        pin_model: kinematic model (revolute joints, ``nq == nv``).
        capsules: capsules whose ``body`` names frames of ``pin_model``.
        ee_frame: name of the end-effector frame; ignored if the model has none.

    One ``pin.Data`` is reused and all tracked points (capsule endpoints and end
    effector) are computed together in a few batched numpy operations. Kinematics is
    recomputed only when ``q`` changes, Jacobians only when asked for, so calling
    ``segments`` then ``segment_jacobians`` with the same ``q`` costs one pass. Returned
    arrays are fresh copies that the caller may keep.

    Jacobians use Pinocchio's world-frame joint Jacobian ``data.J`` (columns are spatial
    velocities ``(v_O, w)`` at the world origin ``O``), so a world point ``p`` moves with
    ``v_O + w x p``: ``J_p = J_v - [p]_x J_w``, restricted to the joints supporting the
    point's link.
    """

    def __init__(
        self,
        pin_model: pin.Model,
        capsules: Sequence[LinkCapsule],
        ee_frame: str = "ee",
    ) -> None:
        if pin_model.nq != pin_model.nv:
            raise ValueError("ArmKinematics expects nq == nv (revolute/prismatic joints only)")
        if len(capsules) == 0:
            raise ValueError("at least one capsule is required")
        self.model = pin_model
        self.data = pin_model.createData()
        self.capsules: tuple[LinkCapsule, ...] = tuple(capsules)
        self.nq = int(pin_model.nq)
        self.radii = np.array([c.radius for c in self.capsules])
        self.radii.setflags(write=False)
        self.n_capsules = len(self.capsules)

        # Tracked points, each expressed once in its parent *joint* frame:
        # rows 2i, 2i+1 = capsule i endpoints; last row = end effector (if any).
        joints: list[int] = []
        local: list[np.ndarray] = []
        for cap in self.capsules:
            frame = find_frame(pin_model, cap.body)
            if frame is None:
                raise ValueError(f"capsule {cap.name!r}: model has no frame {cap.body!r}")
            for p in (cap.p0_local, cap.p1_local):
                joints.append(int(frame.parentJoint))
                local.append(frame.placement.act(np.asarray(p, dtype=float)))
        frame = find_frame(pin_model, ee_frame)
        self.has_ee = frame is not None
        if frame is not None:
            joints.append(int(frame.parentJoint))
            local.append(frame.placement.translation.copy())

        self._joints = sorted(set(joints))  # distinct parent joints
        self._slot = np.array([self._joints.index(j) for j in joints])
        self._local = np.array(local)  # (m, 3)
        # Column mask: joint column c moves point r iff its joint supports the point's link.
        self._mask = np.zeros((len(joints), 1, self.nq))
        for r, j in enumerate(joints):
            for jj in pin_model.supports[j]:
                if jj == 0:
                    continue
                jm = pin_model.joints[jj]
                self._mask[r, 0, jm.idx_v : jm.idx_v + jm.nv] = 1.0

        self._q = np.full(self.nq, np.nan)
        self._pts = np.empty((len(joints), 3))
        self._jac: np.ndarray | None = None
        self._jac_data_ready = False

    # ------------------------------------------------------------------ internals
    def _check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (self.nq,):
            raise ValueError(f"q must have {self.nq} entries, got {q.shape[0]}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"q must be finite, got {q}")
        return q

    def _update(self, q: np.ndarray, jacobians: bool) -> None:
        if not np.array_equal(q, self._q):
            if jacobians:
                pin.computeJointJacobians(self.model, self.data, q)  # also sets data.oMi
            else:
                pin.forwardKinematics(self.model, self.data, q)
            self._jac_data_ready = jacobians
            self._jac = None
            self._q = q.copy()
            H = np.array([self.data.oMi[j].homogeneous for j in self._joints])[self._slot]
            # p_world = R p_local + t, batched over points.
            self._pts = (H[:, :3, :3] @ self._local[:, :, None])[:, :, 0] + H[:, :3, 3]
        if jacobians and self._jac is None:
            if not self._jac_data_ready:
                pin.computeJointJacobians(self.model, self.data, q)
                self._jac_data_ready = True
            Jw = self.data.J  # (6, nv), world frame
            skew = (self._pts @ _SKEW).reshape(-1, 3, 3)
            self._jac = (Jw[:3] - skew @ Jw[3:]) * self._mask

    # -------------------------------------------------------------------- queries
    def segments(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World endpoints of every capsule axis: ``(p0, p1)``, each of shape (L, 3) [m]."""
        self._update(self._check_q(q), jacobians=False)
        n2 = 2 * self.n_capsules
        return self._pts[0:n2:2].copy(), self._pts[1:n2:2].copy()

    def segment_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World-frame translational Jacobians ``(J0, J1)``, each (L, 3, nq): ``dp_k = J_k dq``."""
        self._update(self._check_q(q), jacobians=True)
        n2 = 2 * self.n_capsules
        return self._jac[0:n2:2].copy(), self._jac[1:n2:2].copy()

    def segments_and_jacobians(
        self, q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(p0, p1, J0, J1)`` from one kinematics pass; shapes (L,3), (L,3), (L,3,nq) x 2."""
        self._update(self._check_q(q), jacobians=True)
        n2 = 2 * self.n_capsules
        return (
            self._pts[0:n2:2].copy(),
            self._pts[1:n2:2].copy(),
            self._jac[0:n2:2].copy(),
            self._jac[1:n2:2].copy(),
        )

    def ee_position(self, q: np.ndarray) -> np.ndarray:
        """World position of the end-effector frame [m], shape (3,)."""
        self._require_ee()
        self._update(self._check_q(q), jacobians=False)
        return self._pts[-1].copy()

    def ee_jacobian(self, q: np.ndarray) -> np.ndarray:
        """World-frame translational Jacobian of the end effector, shape (3, nq)."""
        self._require_ee()
        self._update(self._check_q(q), jacobians=True)
        return self._jac[-1].copy()

    def _require_ee(self) -> None:
        if not self.has_ee:
            raise ValueError("this model has no end-effector frame")

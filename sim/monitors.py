"""What the closed loop (:mod:`cbfrrt.sim.loop`) logs after every control period, measured with
MuJoCo's own geometry (geom poses and sizes, ``mj_geomDistance``, contacts), never with a
planner's barrier.

Mobile robots report planar clearances (:func:`cbfrrt.sim.mobile.clearance_kernel.planar_clearances`:
the signed distance between footprints, whose depth ``mj_geomDistance`` under-reports for
a chassis inside a tall cylinder), arms MuJoCo's 3-D ``mj_geomDistance``.  The summaries
state which, in these words (:data:`MOBILE_CLEARANCE_MEASURE`, :data:`ARM_CLEARANCE_MEASURE`).
"""

from __future__ import annotations

import mujoco
import numpy as np

from cbfrrt.sim.mobile import clearance_kernel as _ck

DIST_MAX = 10.0  # [m] mj_geomDistance search radius (clearances beyond it read as 10)
_PLANAR = ("planar signed distance between the {} footprints (m): vertical projections of "
           "MuJoCo's {} cylinder geoms as simulated, every control step; negative: the "
           "overlap's depth in the plane; a pair that does not overlap in height counts its "
           "3-D gap (>= 0)")
MOBILE_CLEARANCE_MEASURE = {
    "min_clearance_m": _PLANAR.format("robot's and the obstacle's", "chassis and obstacle"),
    "min_robot_clearance_m": _PLANAR.format("two robots'", "chassis"),
    "collision_steps": "per robot: control steps whose min_clearance_m figure is <= 0",
    "robot_collision_steps": "per robot: control steps whose min_robot_clearance_m figure "
                             "is <= 0",
}
ARM_CLEARANCE_MEASURE = {
    "min_clearance_m": "3-D signed distance between an arm link's capsule and an obstacle "
                       "sphere (m): MuJoCo's mj_geomDistance, every control step; negative: "
                       "penetration depth",
}


def link_clearances(scene, data: mujoco.MjData, ids=None) -> np.ndarray:
    """Signed distance of every capsule geom to every obstacle geom of an arm scene:
    ``(L, S)`` [m]. ``ids``: the geoms' ids ``(capsules, obstacles)``, looked up by name
    when not given."""
    m = scene.mj_model
    ft = np.empty(6)
    caps, obs = ids if ids is not None else (
        [m.geom(g).id for g in scene.capsule_geoms], [m.geom(g).id for g in scene.obstacle_geoms])
    out = np.full((len(caps), len(obs)), DIST_MAX)
    for a, ga in enumerate(caps):
        for b, gb in enumerate(obs):
            out[a, b] = mujoco.mj_geomDistance(m, data, ga, gb, DIST_MAX, ft)
    return out


class MobileMonitor:
    """Poses, the planar clearance of every chassis to the nearest obstacle and to the
    nearest other robot (:func:`planar_clearances`), and the number of steps with a contact
    (:class:`cbfrrt.sim.mobile.scene.MobileScene`).

    Each period is two compiled calls writing straight into the log's preallocated rows
    (grown by doubling): the poses (``MobileScene.robot_poses``) and the clearances; no
    Python work per robot."""

    def __init__(self, scene, rows: int = 256):
        self.scene = scene
        self.screen = scene.contact_screen_m
        self._args = _clearance_args(scene)
        R = scene.n_robots
        self._t = np.empty(rows)
        self._poses = np.empty((rows, R, 3))
        self._clr = np.empty((rows, 2 * R))
        self._n = 0
        self.pose = None  # the latest poses (R, 3): a row of the log, not to be written
        self.contact_steps_obstacles = 0
        self.contact_steps_robots = 0

    def observe(self, k: int) -> None:
        scene, j, R = self.scene, self._n, self.scene.n_robots
        if j == len(self._t):
            self._t, self._poses, self._clr = (np.concatenate([a, np.empty_like(a)])
                                               for a in (self._t, self._poses, self._clr))
        self._t[j] = scene.data.time
        pose = scene.robot_poses(self._poses[j])
        # The scene rests with positions and contacts of the current state (MobileScene.step).
        clr = self._clr[j]
        _ck.planar_clearances(*self._args, clr[:R], clr[R:])
        self._n = j + 1
        # Contacts need a chassis within the screen distance of something
        # (MobileScene.contact_screen_m); a planar figure never exceeds the 3-D distance
        # (sim.clearance_kernel), so beyond it there is none to count.
        if clr.min() <= self.screen:
            co, cr = scene.count_robot_contacts()
            self.contact_steps_obstacles += co > 0
            self.contact_steps_robots += cr > 0
        self.pose = pose

    def trajectory(self, n: int) -> dict:
        R = self.scene.n_robots
        poses, clr = self._poses[:n], self._clr[:n]
        return {"t": self._t[:n].copy(), "robot_xy": poses[:, :, :2].copy(),
                "robot_yaw": poses[:, :, 2].copy(), "clearance_obstacles": clr[:, :R].copy(),
                "clearance_robots": clr[:, R:].copy()}


def _cylinder_ids(m: mujoco.MjModel, ids) -> np.ndarray:
    ids = np.asarray(ids, dtype=np.int64)
    bad = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ids
           if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_CYLINDER]
    if bad:
        raise ValueError(f"planar clearances need cylinder geoms; not cylinders: {bad}")
    return ids


def planar_clearances(scene):
    """A function of no argument that returns, for the scene's current MuJoCo state,
    ``(to_obstacles, to_robots)``: per robot the smallest planar clearance
    (:func:`cbfrrt.sim.mobile.clearance_kernel.planar_clearances`) to any obstacle and to any other robot,
    as lists of floats (``inf`` where there is nothing to measure against)."""
    args = _clearance_args(scene)
    to_obst, to_robot = np.empty(scene.n_robots), np.empty(scene.n_robots)

    def measure() -> tuple[list[float], list[float]]:
        _ck.planar_clearances(*args, to_obst, to_robot)
        return to_obst.tolist(), to_robot.tolist()

    return measure


def _clearance_args(scene) -> tuple:
    """The kernel's inputs but its outputs: live views of the geoms' poses as MuJoCo last
    computed them, their sizes in the model, the chassis and obstacle geom ids."""
    m, d = scene.model, scene.data
    return (d.geom_xpos, d.geom_xmat, m.geom_size, _cylinder_ids(m, scene.chassis_geom_ids),
            _cylinder_ids(m, scene.obstacle_geom_ids))


def planar_clearances_reference(xpos, xmat, size, chassis, obst, cells: int = 256):
    """The numpy reference of :func:`cbfrrt.sim.mobile.clearance_kernel.planar_clearances`, every pair by
    brute force: ``(robot_obstacle (R, M), robot_robot (R, R))`` [m], ``inf`` diagonal.

    The footprint distance is the largest separation found by a golden-section search on
    each of ``cells`` equal cells of the circle of directions, with no bounds or windows."""
    chassis, obst = np.asarray(chassis, int), np.asarray(obst, int)
    R, M = len(chassis), len(obst)
    ro = _figures(xpos, xmat, size, np.repeat(chassis, M), np.tile(obst, R), cells)
    iu = np.triu_indices(R, 1)
    rr = np.full((R, R), np.inf)
    rr[iu] = _figures(xpos, xmat, size, chassis[iu[0]], chassis[iu[1]], cells)
    rr.T[iu] = rr[iu]
    return ro.reshape(R, M), rr


def _figures(xpos, xmat, size, a, b, cells: int) -> np.ndarray:
    """The figure of every pair ``(a[p], b[p])`` of cylinder geoms (clearance_kernel)."""
    if len(a) == 0:
        return np.zeros(0)
    d = xpos[b, :2] - xpos[a, :2]

    def support(u, g):  # a footprint's support about its centre, along u (P, K, 2)
        n = xmat[g][:, None, [2, 5, 8]]  # the axes (P, 1, 3)
        u3 = np.concatenate([u, np.zeros_like(u[..., :1])], axis=-1)
        return (size[g, 0][:, None] * np.linalg.norm(np.cross(u3, n), axis=-1)
                + size[g, 1][:, None] * np.abs((u3 * n).sum(-1)))

    def gap(phi):  # separation along the directions phi (P, K)
        u = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        return (u * d[:, None]).sum(-1) - support(u, a) - support(u, b)

    lo = np.broadcast_to(np.linspace(0.0, 2.0 * np.pi, cells, endpoint=False), (len(a), cells))
    sd = _golden_max(gap, lo, lo + 2.0 * np.pi / cells).max(axis=1)

    def half_height(g):  # half the vertical extent
        return size[g, 0] * np.hypot(xmat[g, 2], xmat[g, 5]) + size[g, 1] * np.abs(xmat[g, 8])

    gz = np.abs(xpos[a, 2] - xpos[b, 2]) - half_height(a) - half_height(b)
    return np.where(gz < 0.0, sd, np.hypot(np.maximum(sd, 0.0), gz))


def _golden_max(f, lo, hi, steps: int = 60) -> np.ndarray:
    """Element-wise golden-section maximum of ``f`` on ``[lo, hi]`` (the largest value
    evaluated, the ends included); both inner points are evaluated anew every step."""
    g = (np.sqrt(5.0) - 1.0) / 2.0
    best = np.maximum(f(lo), f(hi))
    for _ in range(steps):
        c, d = hi - g * (hi - lo), lo + g * (hi - lo)
        fc, fd = f(c), f(d)
        best = np.maximum(best, np.maximum(fc, fd))
        left = fc >= fd  # a maximum lies in [lo, d]
        lo, hi = np.where(left, lo, c), np.where(left, d, hi)
    return best


class ArmMonitor:
    """Joint angles and their reference, each capsule's clearance to the nearest obstacle
    sphere, arm-obstacle contacts, the capsule axes and the end effector
    (:class:`cbfrrt.sim.arm.scene.ArmScene`)."""

    def __init__(self, scene, data: mujoco.MjData, qadr: np.ndarray, reference):
        m = scene.mj_model
        self.scene, self.data, self.qadr, self.reference = scene, data, qadr, reference
        self.cap_list = [m.geom(g).id for g in scene.capsule_geoms]
        self.cap_ids = set(self.cap_list)
        self.cap_idx = np.array(self.cap_list, int)
        self.obs_list = [m.geom(g).id for g in scene.obstacle_geoms]
        self.obs_ids = set(self.obs_list)
        self.ee_id = m.site(scene.ee_site).id
        self._ft = np.empty(6)
        self.half = m.geom_size[self.cap_list, 1]
        self.logs: dict[str, list] = {k: [] for k in ("t", "qpos", "qref", "link_clearance",
                                                       "contacts", "segments", "ee")}

    def observe(self, k: int) -> None:
        d, log, scene = self.data, self.logs, self.scene
        log["t"].append(d.time)
        log["qpos"].append(d.qpos[self.qadr])  # fancy indexing: a copy
        log["qref"].append(self.reference(k))
        # Per capsule the nearest obstacle (the minimum of link_clearances' rows, in floats).
        m, ft, dist = scene.mj_model, self._ft, mujoco.mj_geomDistance
        log["link_clearance"].append(
            [min(dist(m, d, ga, gb, DIST_MAX, ft) for gb in self.obs_list) for ga in self.cap_list]
            if self.obs_list else [np.inf] * len(self.cap_list))
        log["segments"].append((d.geom_xmat[self.cap_idx], d.geom_xpos[self.cap_idx]))
        log["ee"].append(d.site_xpos[self.ee_id].copy())
        nc = 0
        if d.ncon:
            g = d.contact.geom[: d.ncon]
            cap, obs = self.cap_list, self.obs_list
            nc = int(((np.isin(g[:, 0], cap) & np.isin(g[:, 1], obs))
                      | (np.isin(g[:, 1], cap) & np.isin(g[:, 0], obs))).sum())
        log["contacts"].append(nc)

    def trajectory(self, n: int) -> dict:
        out = {k: np.array(v[:n]) for k, v in self.logs.items() if k != "segments"}
        out["contacts"] = np.array(self.logs["contacts"][:n], dtype=int)
        # Capsule axis endpoints ``(n, L, 2, 3)``: centre +- half-length along the local z.
        segs = self.logs["segments"][:n]
        xmat = np.array([s[0] for s in segs]).reshape(len(segs), -1, 3, 3)
        centre = np.array([s[1] for s in segs]).reshape(len(segs), -1, 3)
        axis = xmat[:, :, :, 2] * self.half[None, :, None]
        out["segments"] = np.stack([centre + axis, centre - axis], axis=2)
        return out

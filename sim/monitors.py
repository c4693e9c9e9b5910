"""What the closed loop (:mod:`sim.loop`) logs after every control period, measured with
MuJoCo's own geometry (``mj_geomDistance``, contacts), never with a planner's barrier."""

from __future__ import annotations

import mujoco
import numpy as np

DIST_MAX = 10.0  # [m] mj_geomDistance search radius (clearances beyond it read as 10)


def link_clearances(scene, data: mujoco.MjData) -> np.ndarray:
    """Signed distance of every capsule geom to every obstacle geom of an arm scene:
    ``(L, S)`` [m]."""
    m = scene.mj_model
    ft = np.empty(6)
    caps = [m.geom(g).id for g in scene.capsule_geoms]
    obs = [m.geom(g).id for g in scene.obstacle_geoms]
    out = np.full((len(caps), len(obs)), DIST_MAX)
    for a, ga in enumerate(caps):
        for b, gb in enumerate(obs):
            out[a, b] = mujoco.mj_geomDistance(m, data, ga, gb, DIST_MAX, ft)
    return out


class MobileMonitor:
    """Poses, the clearance of every chassis to the nearest obstacle and to the nearest
    other robot, and the number of steps with a contact (:class:`sim.scene.MobileScene`)."""

    def __init__(self, scene):
        self.scene = scene
        self.screen = scene.contact_screen_m
        self.t: list[float] = []
        self.poses: list = []
        self.clearance: list = []
        self.pose = None  # the latest poses [(x, y, yaw)] (Python floats)
        self.contact_steps_obstacles = 0
        self.contact_steps_robots = 0

    def observe(self, k: int) -> None:
        scene = self.scene
        pl = scene.robot_pose_list()
        self.t.append(scene.data.time)
        self.poses.append(pl)
        # The scene rests with positions and contacts of the current state (MobileScene.step).
        to_obst, to_robot = scene.min_clearances()
        self.clearance.append(to_obst + to_robot)
        # Contacts need a chassis within the screen distance of something
        # (MobileScene.contact_screen_m); otherwise there is none to count.
        if min(to_obst + to_robot) <= self.screen:
            co, cr = scene.count_robot_contacts()
            self.contact_steps_obstacles += co > 0
            self.contact_steps_robots += cr > 0
        self.pose = pl

    def trajectory(self, n: int) -> dict:
        R = self.scene.n_robots
        poses = np.array(self.poses[:n], float).reshape(n, R, 3)
        clr = np.array(self.clearance[:n], float).reshape(n, 2 * R)
        return {"t": np.array(self.t[:n]), "robot_xy": poses[:, :, :2],
                "robot_yaw": poses[:, :, 2], "clearance_obstacles": clr[:, :R],
                "clearance_robots": clr[:, R:]}


class ArmMonitor:
    """Joint angles and their reference, each capsule's clearance to the nearest obstacle
    sphere, arm-obstacle contacts, the capsule axes and the end effector
    (:class:`sim.arm_sim.ArmScene`)."""

    def __init__(self, scene, data: mujoco.MjData, qadr: np.ndarray, reference):
        m = scene.mj_model
        self.scene, self.data, self.qadr, self.reference = scene, data, qadr, reference
        self.cap_list = [m.geom(g).id for g in scene.capsule_geoms]
        self.cap_ids = set(self.cap_list)
        self.obs_ids = {m.geom(g).id for g in scene.obstacle_geoms}
        self.ee_id = m.site(scene.ee_site).id
        self.half = m.geom_size[self.cap_list, 1]
        self.logs: dict[str, list] = {k: [] for k in ("t", "qpos", "qref", "link_clearance",
                                                       "contacts", "segments", "ee")}

    def observe(self, k: int) -> None:
        d, log, scene = self.data, self.logs, self.scene
        log["t"].append(d.time)
        log["qpos"].append(d.qpos[self.qadr].copy())
        log["qref"].append(self.reference(k))
        log["link_clearance"].append(
            link_clearances(scene, d).min(axis=1) if scene.obstacle_geoms
            else np.full(len(scene.capsule_geoms), np.inf))
        axis = d.geom_xmat[self.cap_list].reshape(-1, 3, 3)[:, :, 2] * self.half[:, None]
        centre = d.geom_xpos[self.cap_list]
        log["segments"].append(np.stack([centre + axis, centre - axis], axis=1))
        log["ee"].append(d.site_xpos[self.ee_id].copy())
        nc = 0
        for i in range(d.ncon):
            g1, g2 = d.contact[i].geom1, d.contact[i].geom2
            if (g1 in self.cap_ids and g2 in self.obs_ids) or (g2 in self.cap_ids
                                                               and g1 in self.obs_ids):
                nc += 1
        log["contacts"].append(nc)

    def trajectory(self, n: int) -> dict:
        out = {k: np.array(v[:n]) for k, v in self.logs.items()}
        out["contacts"] = np.array(self.logs["contacts"][:n], dtype=int)
        return out

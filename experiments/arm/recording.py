"""Rerun recordings of arm runs (3-D world in metres, angles in radians).

Entities (listed by :class:`ArmRecorder`): the spheres and the capsule axes under
``world/``, barrier values, joint angles and MuJoCo clearances on ``path_time`` and
``sim_time``, and for the planar arm the configuration space under ``cspace/``.
:meth:`ArmRecorder.blueprint` is the viewer layout.
"""

from __future__ import annotations

import re

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cbfrrt.experiments.arm.plan import path_segments
from cbfrrt.experiments.arm.plots import cspace_obstacles
from cbfrrt.experiments.artifacts.recording import (
    EXEC_COLOUR,
    OBST_COLOUR,
    PLAN_COLOUR,
    TREE_COLOUR,
    Recorder,
    blueprint_layout,
)

LINK_COLOUR = [60, 110, 220]
EXEC_LINK_COLOUR = [230, 120, 30]
CSPACE_RECORD_GRID = 100


def entity_name(label: str) -> str:
    """A barrier label as a Rerun entity path: ``link|sphere0`` -> ``link/sphere0``."""
    return re.sub(r"[^A-Za-z0-9_/\-]", "_", label.replace("|", "/").replace(">=", "_ge_")
                  .replace("<=", "_le_"))


class ArmRecorder(Recorder):
    """:class:`cbfrrt.experiments.artifacts.recording.Recorder` with 3-D arm entities.

    Entity layout:

    * ``world/obstacles``: the spheres (``Ellipsoids3D``): static when none moves; else
      where they are on ``sim_time`` (every sphere of the scene, the unknown ones too,
      from the trajectory's ``obstacle_track``) and on ``path_time`` (the planner's, at
      their constant velocities);
    * ``world/arm/links``: the collision capsules' axes as ``LineStrips3D`` with the capsule
      radii, on ``path_time`` along the planned path and on ``sim_time`` when executed;
    * ``world/arm/ee_plan``: the planned end-effector path (static);
      ``world/arm/ee_trail`` the executed one (``sim_time``);
    * ``barriers/plan/<capsule>/<sphere>`` and ``barriers/plan/<joint>_ge_lo`` ...: every
      barrier value along the planned path (``path_time``); ``barriers/executed/...`` the
      same functions of the executed joint angles (``sim_time``);
    * ``joints/plan/<joint>`` (``path_time``), ``joints/executed/<joint>`` and
      ``joints/reference/<joint>`` (``sim_time``);
    * ``clearance/<capsule>``: MuJoCo ``mj_geomDistance`` clearance (``sim_time``);
    * CBF loop only: ``filter/barriers/...``, ``filter/active``, ``filter/command/<joint>``
      and ``filter/reference/<joint>`` (:meth:`ArmRecorder.filter_record`, ``sim_time``);
    * 2-link arm: ``cspace/obstacles`` (colliding grid cells, ``Points2D``), ``cspace/tree/
      edge_<i>`` (``LineStrips2D``, each at its ``iteration``, and at 0 on the time
      timelines), ``cspace/plan``, ``cspace/start``, ``cspace/goal``, ``cspace/configuration``
      (the planned joint angles on ``path_time``, the executed ones on ``sim_time``); ``cspace``
      carries a static y-up transform.

    Layout (:meth:`ArmRecorder.blueprint`): the 3-D workspace view (and, for the planar arm,
    the C-space view under it) on the left; on the right two tabs, "executed" (joints with
    their reference, barrier values, MuJoCo clearance per link, on ``sim_time``) and "plan"
    (joints and barrier values along the plan, ``path_time``), and with the CBF loop
    "filter" (its barriers, when it was active, its command).  The time panel opens on
    ``sim_time`` (``path_time`` without execution).
    """

    FLIP_Y = ("cspace",)
    has_cspace = False
    has_filter = False

    def obstacles3d(self, centers: np.ndarray, radii: np.ndarray) -> None:
        if not len(radii):
            return
        self.rec.log("world/obstacles",
                     rr.Ellipsoids3D(centers=centers, half_sizes=np.repeat(radii[:, None], 3, 1),
                                     colors=OBST_COLOUR, fill_mode="solid"), static=True)

    def moving_obstacles(self, timeline: str, times: np.ndarray, centers: np.ndarray,
                         radii: np.ndarray, max_frames: int = 2000) -> None:
        """``centers (T, S, 3)``: the spheres where they are at each of ``times``."""
        if not len(radii):
            return
        idx = np.unique(np.linspace(0, len(times) - 1, min(len(times), max_frames)).astype(int))
        T, S = len(idx), len(radii)
        self.rec.send_columns(
            "world/obstacles",
            indexes=[rr.TimeColumn(timeline, duration=np.asarray(times, float)[idx])],
            columns=rr.Ellipsoids3D.columns(
                centers=centers[idx].reshape(T * S, 3),
                half_sizes=np.repeat(np.tile(np.asarray(radii, float), T)[:, None], 3, 1),
                colors=np.tile(np.asarray(OBST_COLOUR, np.uint8), (T * S, 1)),
                fill_mode=np.full(T * S, rr.components.FillMode.Solid),
            ).partition(lengths=[S] * T),
        )

    def spheres(self, plan, traj: dict | None) -> None:
        """``world/obstacles`` (class docstring)."""
        spheres = plan.spheres
        centers = np.array([s.center for s in spheres], float).reshape(-1, 3)
        radii = np.array([s.radius for s in spheres], float)
        moving = traj is not None and "obstacle_track" in traj
        if not moving and not any(s.moving for s in spheres):
            self.obstacles3d(centers, radii)
            return
        if plan.success and any(s.moving for s in spheres):
            v = np.array([s.velocity for s in spheres], float).reshape(-1, 3)
            t = np.asarray(plan.path_t, float)
            self.moving_obstacles("path_time", t, centers[None] + t[:, None, None] * v[None],
                                  radii)
        if moving:
            self.moving_obstacles("sim_time", traj["t"], traj["obstacle_track"],
                                  traj["obstacle_radius"])

    def links(self, timeline: str, times: np.ndarray, segments: np.ndarray, radii: np.ndarray,
              colour, max_frames: int = 2000) -> None:
        """``segments (T, L, 2, 3)``: one frame of L capsule axes per time."""
        idx = np.unique(np.linspace(0, len(times) - 1, min(len(times), max_frames)).astype(int))
        T, L = len(idx), segments.shape[1]
        self.rec.send_columns(
            "world/arm/links",
            indexes=[rr.TimeColumn(timeline, duration=np.asarray(times, float)[idx])],
            columns=rr.LineStrips3D.columns(
                strips=list(segments[idx].reshape(T * L, 2, 3)),
                radii=np.tile(np.asarray(radii, float), T),
                colors=np.tile(np.asarray(colour, np.uint8), (T * L, 1)),
            ).partition(lengths=[L] * T),
        )

    def cspace(self, plan, grid: int = CSPACE_RECORD_GRID) -> None:
        dofs = plan.active_dofs
        a, b, mask = cspace_obstacles(plan, grid)
        A, B = np.meshgrid(a, b)
        pts = np.column_stack([A[mask], B[mask]])
        step = float(a[1] - a[0]) if len(a) > 1 else 0.05
        self.rec.log("cspace/obstacles", rr.Points2D(pts, radii=0.5 * step, colors=[0, 0, 0]),
                     static=True)
        self.rec.log("cspace/start", rr.Points2D([plan.q_start[dofs]], radii=0.06,
                                                  colors=[40, 200, 40]), static=True)
        self.rec.log("cspace/goal", rr.Ellipses2D(centers=[plan.q_goal[dofs]],
                                                  half_sizes=[[plan.scenario.goal_radius] * 2],
                                                  colors=[150, 40, 180]), static=True)
        self.has_cspace = True
        tree = plan.result.tree
        for i, e in enumerate(tree.edge_states):
            self._at_zero(i + 1)
            self.rec.log(f"cspace/tree/edge_{i}",
                         rr.LineStrips2D([e], colors=[220, 40, 40], radii=0.01))
        self.rec.reset_time()
        if plan.success:
            self._at_zero(len(tree))
            self.rec.log("cspace/plan", rr.LineStrips2D([plan.path_q[:, dofs]],
                                                        colors=[40, 170, 40], radii=0.025))
            self.rec.reset_time()
            self._configuration("path_time", plan.path_t, plan.path_q[:, dofs], LINK_COLOUR)

    def _configuration(self, timeline: str, t: np.ndarray, q: np.ndarray, colour) -> None:
        self.rec.send_columns(
            "cspace/configuration", indexes=[rr.TimeColumn(timeline, duration=np.asarray(t, float))],
            columns=rr.Points2D.columns(positions=q, radii=np.full(len(t), 0.08),
                                        colors=np.tile(np.asarray(colour, np.uint8), (len(t), 1))))

    def record(self, plan, arm, traj: dict | None, cspace: bool = False) -> None:
        scn = plan.scenario
        self.spheres(plan, traj)
        radii = np.array([c.radius for c in arm.capsules])
        names = list(scn.joint_names)
        self._robot_index("arm")
        if plan.success:
            self.planned.add("arm")
            self.links("path_time", plan.path_t, path_segments(plan, arm), radii, LINK_COLOUR)
            kin = arm.kinematics()
            ee = np.array([kin.ee_position(q) for q in plan.path_q])
            self.rec.log("world/arm/ee_plan", rr.LineStrips3D([ee], colors=PLAN_COLOUR,
                                                              radii=0.005), static=True)
            labels = [entity_name(lb) for lb in plan.labels]
            self.scalars("barriers/plan", "path_time", plan.path_t, labels, plan.values)
            self.scalars("joints/plan", "path_time", plan.path_t, names, plan.path_q)
        if cspace:
            self.cspace(plan)
        if traj is not None:
            self.executed.add("arm")
            t = traj["t"]
            if cspace:
                self._configuration("sim_time", t, traj["qpos"][:, plan.active_dofs],
                                    EXEC_LINK_COLOUR)
            self.links("sim_time", t, traj["link_segments"], radii, EXEC_LINK_COLOUR)
            self.scalars("joints/executed", "sim_time", t, names, traj["qpos"])
            self.scalars("joints/reference", "sim_time", t, names, traj["qref"])
            self.scalars("clearance", "sim_time", t, [str(n) for n in traj["link_names"]],
                         traj["link_clearance"])
            X = traj["qpos"][:, plan.active_dofs]
            self.scalars("barriers/executed", "sim_time", t,
                         [entity_name(lb) for lb in plan.labels], plan.barrier.values_batch(X, t))
            if "filter_h" in traj:
                self.filter_record(traj, [names[j] for j in plan.active_dofs])
            ee = traj["ee_xyz"]
            stride = max(1, len(t) // 60)
            for k in range(0, len(t), stride):
                self.rec.set_time("sim_time", duration=float(t[k]))
                self.rec.log("world/arm/ee_trail",
                             rr.LineStrips3D([ee[: k + 1 : stride]], colors=EXEC_COLOUR,
                                             radii=0.004))
            self.rec.reset_time()


    def filter_record(self, traj: dict, joints: list[str]) -> None:
        """The CBF loop's filter (``sim.controller = "cbf"``) on ``sim_time``, at its
        measurement times: every barrier it held (``filter/barriers/...``: the spheres as
        MuJoCo had them, unseen ones included), ``filter/active`` (0 the reference kept,
        1 changed by the filter, 2 no admissible command: the least-violating one) and the
        command with its reference per planned joint (``filter/command``,
        ``filter/reference``)."""
        t = traj["filter_t"]
        self.has_filter = True
        labels = [entity_name(str(lb)) for lb in traj["filter_labels"]]
        self.scalars("filter/barriers", "sim_time", t, labels, traj["filter_h"])
        self.scalars("filter", "sim_time", t, ["active"],
                     traj["filter_status"].astype(float)[:, None])
        self.scalars("filter/command", "sim_time", t, joints, traj["filter_u"])
        self.scalars("filter/reference", "sim_time", t, joints, traj["filter_u_ref"])

    def blueprint(self) -> rrb.Blueprint:
        """The viewer layout (module docstring) of what was logged."""
        space = [rrb.Spatial3DView(origin="/world",
                                   name="workspace: capsules, spheres, end-effector paths")]
        if self.has_cspace:
            space.append(rrb.Spatial2DView(origin="/", contents="/cspace/**",
                                           name="configuration space (black: collision)",
                                           background=[255, 255, 255]))
        left = space[0] if len(space) == 1 else rrb.Vertical(*space, row_shares=[3, 2])
        tabs = []
        if self.executed:
            tabs.append(rrb.Vertical(
                rrb.TimeSeriesView(origin="/joints", contents=["/joints/executed/**",
                                                               "/joints/reference/**"],
                                   name="joints [rad]: executed and reference (sim_time)"),
                rrb.TimeSeriesView(origin="/barriers/executed",
                                   name="barrier h, executed joint angles (sim_time)"),
                rrb.TimeSeriesView(origin="/clearance",
                                   name="MuJoCo clearance per link [m] (sim_time)"),
                name="executed"))
        if self.has_filter:
            tabs.append(rrb.Vertical(
                rrb.TimeSeriesView(origin="/filter/barriers",
                                   name="barrier h held by the filter (sim_time)"),
                rrb.TimeSeriesView(origin="/filter/active",
                                   name="filter: 0 reference kept, 1 active, 2 infeasible"),
                rrb.TimeSeriesView(origin="/filter", contents=["/filter/command/**",
                                                               "/filter/reference/**"],
                                   name="joint velocity [rad/s]: command and reference"),
                name="filter"))
        if self.planned:
            tabs.append(rrb.Vertical(
                rrb.TimeSeriesView(origin="/joints/plan", name="joints [rad] along the plan "
                                                               "(path_time)"),
                rrb.TimeSeriesView(origin="/barriers/plan",
                                   name="barrier h along the plan (path_time)"),
                name="plan"))
        if not tabs:
            root = left
        else:
            root = rrb.Horizontal(left, tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs),
                                  column_shares=[3, 2])
        return blueprint_layout(root, self.timeline())


__all__ = ["ArmRecorder", "TREE_COLOUR"]


def record_arm(path, plan, arm, executed: dict | None) -> None:
    """The recording of an arm run (the C-space view for the planar arm)."""
    scn = plan.scenario
    rec = ArmRecorder(path, f"{scn.name} seed {plan.seed}",
                      recording_id=f"{scn.name}-seed-{plan.seed}")
    try:
        rec.record(plan, arm, executed["trajectory"] if executed else None,
                   cspace=arm.name == "two-link-arm")
    finally:
        rec.close()

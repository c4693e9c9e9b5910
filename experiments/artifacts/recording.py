"""Rerun recordings (``.rrd``) of plans and executions (both robot families), each with its viewer layout.

Entities (listed by :class:`Recorder`): the 2-D world under ``world/`` (a
static y-up transform, so it reads like ``plot.png``), barrier values under
``barriers/``, commands, clearances and MPC solve times on three timelines:
``iteration`` (the trees grow), ``path_time`` (the plans' clock) and ``sim_time``
(MuJoCo). What does not change with a timeline is also stamped at 0 on the others, so
every timeline shows the whole map. :meth:`Recorder.blueprint` is the viewer layout.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cbfrrt.experiments.artifacts.colours import OBSTACLE_HEX, TREE_HEX, executed_hex, rgb8, robot_hex

PLAN_COLOUR = rgb8(robot_hex(0))
TREE_COLOUR = rgb8(TREE_HEX)
EXEC_COLOUR = rgb8(executed_hex(0, 1))
OBST_COLOUR = rgb8(OBSTACLE_HEX)
TIMELINES = ("iteration", "path_time", "sim_time")
FLOOR_BACKGROUND = [238, 238, 238]  # the 2-D views on a light ground, as plot.png and the video
TABS_ROBOTS = 8  # above this many robots the blueprint groups its views (one per quantity)


class Recorder:
    """A Rerun file sink; ``close()`` sends the layout and flushes it to ``path``.

    Entity layout (2-D world in metres; ``world`` carries a static y-up transform, so the
    2-D view shows the map the way ``plot.png`` does):

    * ``world/obstacles``: circles (points with radii) at t = 0, then, when executed, where
      they are at each step on ``sim_time`` and ``path_time`` (their motion depends on time
      alone);
    * ``world/<robot>/tree/edge_<i>``: tree edges, each appearing at its ``iteration``;
    * ``world/<robot>/plan``: the planned path; ``world/<robot>/goal``, ``.../start``;
      ``world/<robot>/plan_pose``: the robot's planned position on ``path_time``;
    * ``barriers/<robot>/plan/<label>``: barrier values along the planned path (``path_time``);
      ``barriers/<robot>/executed/<label>`` along the executed motion (``sim_time``);
    * ``world/<robot>/pose``, ``world/<robot>/heading`` (an arrow, centre to rim),
      ``world/<robot>/trail``, ``command/<robot>/{v,omega}``,
      ``clearance/<robot>/{obstacles,robots}`` on ``sim_time`` (from MuJoCo geometry);
    * with CBF-MPC tracking, ``world/<robot>/mpc_horizon``: the predicted look-ahead point
      positions ``x_0..x_N`` made at each control step (``sim_time``; at most
      ``horizon_frames`` steps, evenly subsampled) and ``mpc/<robot>/solve_time_ms``.

    Timelines: ``iteration`` (the trees grow), ``path_time`` (the plans' clock), ``sim_time``
    (MuJoCo).  What does not change with a timeline (the final trees, the plans, obstacles at
    t = 0) is also stamped at 0 on the others, so every timeline shows the whole map.

    Layout (:meth:`Recorder.blueprint`, sent on :meth:`Recorder.close`): the 2-D world view on
    the left; on the right one tab per executed robot (its barrier values, MuJoCo clearance,
    commands and MPC solve times on ``sim_time``) and a tab "plans (path_time)" (every
    robot's barrier values along its plan).  The time panel opens on ``sim_time``
    (``path_time`` without execution); the blueprint, selection and time panels start
    collapsed (the time panel as its compact bar).
    """

    FLIP_Y: tuple[str, ...] = ("world",)  # 2-D roots shown y up

    def __init__(self, path: Path, name: str, recording_id: str):
        self.rec = rr.RecordingStream("cbfrrt", recording_id=recording_id)
        self.rec.save(str(path))
        self.rec.send_recording_name(name)
        self.robots: list[str] = []  # in the scenario's order (colours follow it)
        self.planned: set[str] = set()
        self.executed: set[str] = set()
        self.has_robot_clearance = False
        self.has_mpc: set[str] = set()
        self._n_robots: int | None = None
        for root in self.FLIP_Y:  # y up in 2-D views (Rerun's draw y down, as images)
            self.rec.log(root, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)

    def close(self) -> None:
        try:
            self.rec.send_blueprint(self.blueprint())
        finally:
            self.rec.flush()
            self.rec.disconnect()

    def _at_zero(self, iteration: int = 0) -> None:
        """Stamp the next log calls at ``iteration`` and at 0 on the time timelines."""
        self.rec.set_time("iteration", sequence=iteration)
        self.rec.set_time("path_time", duration=0.0)
        self.rec.set_time("sim_time", duration=0.0)

    def _robot_index(self, robot: str) -> int:
        if robot not in self.robots:
            self.robots.append(robot)
        return self.robots.index(robot)

    def set_robot_count(self, n: int) -> None:
        """Colours depend on the number of robots (one robot: red trail); default: as seen."""
        self._n_robots = int(n)

    def _colours(self, robot: str) -> tuple[list[int], list[int]]:
        i = self._robot_index(robot)
        n = self._n_robots or len(self.robots)
        return rgb8(robot_hex(i)), rgb8(executed_hex(i, n))

    # ------------------------------------------------------------------ planning
    def obstacles(self, centers: np.ndarray, radii: np.ndarray, static: bool = False,
                  velocities: np.ndarray | None = None, path_times: np.ndarray | None = None
                  ) -> None:
        """Circles at t = 0.  Not static by default: a static value would hide the moving
        positions that :meth:`execution` logs on ``sim_time`` (Rerun: static data wins).
        With ``velocities`` and ``path_times``, moving circles are also logged at
        ``c + v t`` on ``path_time``, so they move with the plans (plan-only runs too)."""
        if static:
            self.rec.log("world/obstacles", rr.Points2D(centers, radii=radii, colors=OBST_COLOUR),
                         static=True)
            return
        self._at_zero()
        self.rec.log("world/obstacles", rr.Points2D(centers, radii=radii, colors=OBST_COLOUR))
        self.rec.reset_time()
        if velocities is None or path_times is None or not np.any(velocities):
            return
        t = np.asarray(path_times, float)
        pos = np.asarray(centers, float)[None] + t[:, None, None] * np.asarray(velocities)[None]
        M = pos.shape[1]
        self.rec.send_columns(
            "world/obstacles", indexes=[rr.TimeColumn("path_time", duration=t)],
            columns=rr.Points2D.columns(positions=pos.reshape(-1, 2),
                                        radii=np.tile(radii, len(t))).partition(
                lengths=[M] * len(t)))

    def start_goal(self, robot: str, start, goal, goal_radius: float) -> None:
        colour, _ = self._colours(robot)
        self.rec.log(f"world/{robot}/start", rr.Points2D([start[:2]], radii=0.08,
                                                         colors=[40, 200, 40]), static=True)
        self.rec.log(f"world/{robot}/goal", rr.Ellipses2D(centers=[goal[:2]],
                                                           half_sizes=[[goal_radius] * 2],
                                                           colors=colour), static=True)

    def tree(self, robot: str, tree, max_points: int = 12) -> None:
        """Each edge appears on the ``iteration`` timeline when it was added (and at 0 on
        the time timelines: there the whole tree shows)."""
        self._robot_index(robot)
        for i, e in enumerate(tree.edge_states):
            self._at_zero(i + 1)
            idx = np.unique(np.linspace(0, len(e) - 1, min(len(e), max_points)).astype(int))
            self.rec.log(f"world/{robot}/tree/edge_{i}",
                         rr.LineStrips2D([e[idx, :2]], colors=TREE_COLOUR, radii=0.01))
        self.rec.reset_time()

    def plan(self, robot: str, path_t: np.ndarray, path_x: np.ndarray, iteration: int,
             labels: list[str], values: np.ndarray) -> None:
        colour, _ = self._colours(robot)
        self.planned.add(robot)
        self._at_zero(iteration)
        self.rec.log(f"world/{robot}/plan",
                     rr.LineStrips2D([path_x[:, :2]], colors=colour, radii=0.02))
        self.rec.reset_time()
        idx = [rr.TimeColumn("path_time", duration=np.asarray(path_t, float))]
        self.rec.send_columns(
            f"world/{robot}/plan_pose", indexes=idx,
            columns=rr.Points2D.columns(positions=path_x[:, :2], radii=np.full(len(path_t), 0.1),
                                        colors=np.tile(np.array(colour, np.uint8),
                                                       (len(path_t), 1))))
        self.scalars(f"barriers/{robot}/plan", "path_time", path_t, labels, values)

    def scalars(self, prefix: str, timeline: str, times: np.ndarray, labels: list[str],
                values: np.ndarray) -> None:
        """One scalar series per label, sent column-wise (fast for long series)."""
        idx = [rr.TimeColumn(timeline, duration=np.asarray(times, float))]
        for j, label in enumerate(labels):
            self.rec.send_columns(f"{prefix}/{label}", indexes=idx,
                                  columns=rr.Scalars.columns(scalars=values[:, j]))

    # ------------------------------------------------------------------ execution
    def execution(self, robots: list[str], traj: dict, labels: dict[str, list[str]],
                  barrier_values: dict[str, np.ndarray], trail_frames: int = 60,
                  horizon_frames: int = 1500) -> None:
        if self._n_robots is None:
            self.set_robot_count(len(robots))
        t = traj["t"]
        self.has_robot_clearance = traj["clearance_robots"].shape[1] > 1
        for i, name in enumerate(robots):
            self.executed.add(name)
            self._executed_robot(i, name, traj, max(1, len(t) // trail_frames))
            if name in barrier_values:
                self.scalars(f"barriers/{name}/executed", "sim_time", t, labels[name],
                             barrier_values[name])
        if "mpc_horizon" in traj:
            self.mpc_horizons(robots, t, traj["mpc_horizon"], traj.get("mpc_solve_time_s"),
                              horizon_frames)
        obs = traj["obstacle_xy"]
        if obs.shape[1]:
            # An obstacle's position is a function of time alone (c + v t), the same on the
            # plans' clock: logged on both, the obstacles move when path_time is scrubbed too.
            self.rec.send_columns(
                "world/obstacles", indexes=[rr.TimeColumn("sim_time", duration=t),
                                            rr.TimeColumn("path_time", duration=t)],
                columns=rr.Points2D.columns(
                    positions=obs.reshape(-1, 2),
                    radii=np.tile(traj["obstacle_radius"], len(t)),
                ).partition(lengths=[obs.shape[1]] * len(t)),
            )
        self.rec.reset_time()

    def _executed_robot(self, i: int, name: str, traj: dict, stride: int) -> None:
        """Robot ``i``'s pose, heading, commands, clearances and trail on ``sim_time``."""
        t = traj["t"]
        idx = [rr.TimeColumn("sim_time", duration=t)]
        colour, trail_colour = self._colours(name)
        xy, yaw, rad = traj["robot_xy"][:, i], traj["robot_yaw"][:, i], traj["robot_radius"][i]
        self.rec.send_columns(
            f"world/{name}/pose", indexes=idx,
            columns=rr.Points2D.columns(positions=xy, radii=np.full(len(t), rad),
                                        colors=np.tile(np.array(colour, np.uint8), (len(t), 1))),
        )
        self.rec.send_columns(
            f"world/{name}/heading", indexes=idx,
            columns=rr.Arrows2D.columns(
                origins=xy, vectors=rad * np.column_stack([np.cos(yaw), np.sin(yaw)]),
                radii=np.full(len(t), 0.25 * rad),
                colors=np.tile(np.array([255, 255, 255], np.uint8), (len(t), 1))),
        )
        for k, key in enumerate(("v", "omega")):
            self.rec.send_columns(f"command/{name}/{key}", indexes=idx,
                                  columns=rr.Scalars.columns(scalars=traj["command"][:, i, k]))
        self.rec.send_columns(f"clearance/{name}/obstacles", indexes=idx,
                              columns=rr.Scalars.columns(scalars=traj["clearance_obstacles"][:, i]))
        if self.has_robot_clearance:
            self.rec.send_columns(f"clearance/{name}/robots", indexes=idx,
                                  columns=rr.Scalars.columns(scalars=traj["clearance_robots"][:, i]))
        for k in range(0, len(t), stride):
            self.rec.set_time("sim_time", duration=float(t[k]))
            self.rec.log(f"world/{name}/trail",
                         rr.LineStrips2D([xy[: k + 1 : stride]], colors=trail_colour, radii=0.015))

    def mpc_horizons(self, robots: list[str], t: np.ndarray, horizon: np.ndarray,
                     solve_s: np.ndarray | None, max_frames: int) -> None:
        """``horizon (T, R, N+1, 2)``: prediction made at ``t[k]`` (NaN rows: none)."""
        idx = np.unique(np.linspace(0, len(t) - 1, min(len(t), max_frames)).astype(int))
        for i, name in enumerate(robots):
            H = horizon[idx, i]
            ok = np.all(np.isfinite(H), axis=(1, 2))
            if not ok.any():
                continue
            k_ok = idx[ok]
            self.rec.send_columns(
                f"world/{name}/mpc_horizon",
                indexes=[rr.TimeColumn("sim_time", duration=t[k_ok])],
                columns=rr.LineStrips2D.columns(strips=list(H[ok])).partition(
                    lengths=[1] * len(k_ok)),
            )
            if solve_s is not None:
                s = solve_s[:, i]
                m = np.isfinite(s)
                self.has_mpc.add(name)
                self.rec.send_columns(f"mpc/{name}/solve_time_ms",
                                      indexes=[rr.TimeColumn("sim_time", duration=t[m])],
                                      columns=rr.Scalars.columns(scalars=s[m] * 1e3))

    # ------------------------------------------------------------------ layout
    def timeline(self) -> str:
        """The timeline the viewer opens on."""
        if self.executed:
            return "sim_time"
        return "path_time" if self.planned else "iteration"

    def blueprint(self) -> rrb.Blueprint:
        """The viewer layout (module docstring) of what was logged."""
        world = rrb.Spatial2DView(origin="/", contents="/world/**",
                                  name="world: obstacles, trees, plans, robots, trails",
                                  background=FLOOR_BACKGROUND)
        tabs = (self._grouped_tabs() if len(self.robots) > TABS_ROBOTS
                else self._robot_tabs())
        if not tabs:
            root = world
        else:
            side = tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs, name="robots")
            root = rrb.Horizontal(world, side, column_shares=[3, 2])
        return blueprint_layout(root, self.timeline())

    def _grouped_tabs(self) -> list:
        """More than :data:`TABS_ROBOTS` robots: one view per quantity holding every robot
        (the viewer's entity list shows or hides each), not one tab per robot."""
        views = []
        if self.executed:
            views += [
                rrb.TimeSeriesView(origin="/barriers",
                                   contents=[f"/barriers/{n}/executed/**" for n in self.robots
                                             if n in self.executed],
                                   name="every robot: barrier h, executed (sim_time)"),
                rrb.TimeSeriesView(origin="/clearance", name="every robot: MuJoCo clearance [m]"),
                rrb.TimeSeriesView(origin="/command", name="every robot: command v, omega"),
            ]
            if self.has_mpc:
                views.append(rrb.TimeSeriesView(origin="/mpc",
                                                name="every robot: MPC solve time [ms]"))
        tabs = [rrb.Vertical(*views, name="all robots")] if views else []
        if self.planned:
            tabs.append(rrb.TimeSeriesView(origin="/barriers",
                                           contents=[f"/barriers/{n}/plan/**"
                                                     for n in self.robots if n in self.planned],
                                           name="plans (path_time)"))
        return tabs

    def _robot_tabs(self) -> list:
        """One tab per executed robot, and one of the plans."""
        tabs = []
        for name in self.robots:
            if name not in self.executed:
                continue
            views = [
                rrb.TimeSeriesView(origin=f"/barriers/{name}/executed",
                                   name=f"{name}: barrier h, executed (sim_time)"),
                rrb.TimeSeriesView(origin=f"/clearance/{name}",
                                   name=f"{name}: MuJoCo clearance [m]"
                                        + (" to circles / robots" if self.has_robot_clearance
                                           else " to circles")),
                rrb.TimeSeriesView(origin=f"/command/{name}",
                                   name=f"{name}: command v [m/s], omega [rad/s]"),
            ]
            if name in self.has_mpc:
                views.append(rrb.TimeSeriesView(origin=f"/mpc/{name}",
                                                name=f"{name}: MPC solve time [ms]"))
            tabs.append(rrb.Vertical(*views, name=name))
        planned = [n for n in self.robots if n in self.planned]
        if planned:
            tabs.append(rrb.Vertical(
                *[rrb.TimeSeriesView(origin=f"/barriers/{n}/plan",
                                     name=f"{n}: barrier h along the plan (path_time)")
                  for n in planned], name="plans (path_time)"))
        return tabs


def blueprint_layout(root, timeline: str) -> rrb.Blueprint:
    return rrb.Blueprint(root, rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline=timeline))

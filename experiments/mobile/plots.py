"""Paper-style figures of mobile runs.

Top panel: circles at t = 0 (moving ones with an arrow and their final outline), every
robot's tree (thin green), planned path, executed path, start (green dot) and goal
region (black circle).  Below it, over time: the smallest circle barrier value ``h`` of
each robot (planned path on its path time, dashed; executed motion on the simulation
clock, solid) and, when executed, the MuJoCo clearance of each robot to the nearest
circle (``trajectory.npz`` ``clearance_obstacles``).

Colours come from :mod:`cbfrrt.experiments.artifacts.colours` (the video and the recording use the same).
Legends sit outside the axes, so they never cover a start, a goal or a path.  With more
than :data:`LEGEND_ROBOTS` robots the legends summarise (one entry per kind of line, the
robot count) instead of listing every robot, and robots are not named on the map.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from cbfrrt.experiments.artifacts.colours import OBSTACLE_HEX, TREE_HEX, executed_hex, robot_hex  # noqa: E402

LEGEND_ROBOTS = 8  # above this many robots, legends summarise


def _label(multi: bool, many: bool, i: int, n: int, name: str, what: str) -> str | None:
    """A line's legend label: per robot, or once for all (``many``), or plain (one robot)."""
    if many:
        return f"{what} ({n} robots, one colour each)" if i == 0 else None
    return f"{name} {what}" if multi else what


def _executed_states(p, traj, i) -> np.ndarray:
    xy = traj["robot_xy"][:, i]
    if p.spec.kind == "unicycle":
        return np.column_stack([xy, traj["robot_yaw"][:, i]])
    return xy


def plot_mobile(path: Path, scn, plans, executed: dict | None = None, title: str = "") -> Figure:
    """Write the figure (module docstring) to ``path``; returns it (tests read its layout).

    With several robots each robot has its own colour: planned path solid, executed path
    dashed in a darker shade of the same colour; a robot without a plan is labelled so."""
    fig = Figure(figsize=(8.6, 9.6), dpi=100, layout="constrained")  # not registered with pyplot
    gs = fig.add_gridspec(3, 1, height_ratios=[3.2, 1, 1])
    ax = fig.add_subplot(gs[0])
    xmin, xmax, ymin, ymax = scn.bounds
    t_end = max((float(p.result.path_t[-1]) for p in plans if p.result.success), default=0.0)
    for o in scn.obstacles:
        ax.add_patch(plt.Circle(o.center, o.radius, color=OBSTACLE_HEX, alpha=0.75, lw=0))
        if any(o.velocity):
            c1 = np.array(o.center) + t_end * np.array(o.velocity)
            ax.add_patch(plt.Circle(c1, o.radius, fill=False, ec=OBSTACLE_HEX, ls="--", lw=0.8))
            ax.annotate("", xy=c1, xytext=o.center,
                        arrowprops=dict(arrowstyle="->", color="0.2", lw=0.8))
    n = len(plans)
    multi, many = n > 1, n > LEGEND_ROBOTS
    for i, p in enumerate(plans):
        tree = p.result.tree
        segs = [e[:, :2] for e in tree.edge_states]
        if segs:
            ax.add_collection(LineCollection(segs, colors=TREE_HEX, linewidths=0.5, alpha=0.55,
                                             label="tree" if i == 0 else None))
        if p.result.success:
            ax.plot(p.result.path_x[:, 0], p.result.path_x[:, 1], color=robot_hex(i),
                    lw=1.2 if many else 2.0,
                    label=_label(multi, many, i, n, p.spec.name, "planned") if multi
                    else "planned path")
        if executed is not None and i < executed["robot_xy"].shape[1]:
            xy = executed["robot_xy"][:, i]
            ax.plot(xy[:, 0], xy[:, 1], color=executed_hex(i, n), lw=1.3,
                    ls="--" if multi else "-",
                    label=_label(multi, many, i, n, p.spec.name, "executed"))
        ax.plot(*p.spec.start, "o", color="tab:green", ms=7, mec="k", zorder=5,
                label="start" if i == 0 else None)
        ax.add_patch(plt.Circle(p.spec.goal, p.spec.goal_radius, fill=False, ec="k", lw=1.2))
        ax.plot(*p.spec.goal, "k*", ms=9, zorder=5, label="goal" if i == 0 else None)
        if multi and (not many or not p.result.success):
            name = p.spec.name if p.result.success else f"{p.spec.name} (no plan)"
            ax.annotate(name, p.spec.start, textcoords="offset points", xytext=(5, 5),
                        fontsize=8)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.set_title(title or scn.name, fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=8,
              framealpha=0.9)
    _time_panels(fig, gs, plans, executed)
    fig.savefig(path)
    return fig


def _time_panels(fig, gs, plans, executed) -> None:
    """Smallest circle barrier per robot over time, and the MuJoCo clearance."""
    n = len(plans)
    many = n > LEGEND_ROBOTS
    ax_h = fig.add_subplot(gs[1])
    ax_c = fig.add_subplot(gs[2], sharex=ax_h)
    for i, p in enumerate(plans):
        name = p.spec.name
        bar = p.circle_barrier
        if not bar.labels:
            continue
        if p.result.success:
            r = p.result
            h = bar.values_batch(r.path_x, r.path_t).min(axis=1)
            ax_h.plot(r.path_t, h, color=robot_hex(i), lw=1.0, ls="--",
                      label=_label(True, many, i, n, name, "planned"))
        if executed is not None and i < executed["robot_xy"].shape[1]:
            t = executed["t"]
            h = bar.values_batch(_executed_states(p, executed, i), t).min(axis=1)
            ax_h.plot(t, h, color=executed_hex(i, n), lw=1.3,
                      label=_label(True, many, i, n, name, "executed"))
            ax_c.plot(t, executed["clearance_obstacles"][:, i], color=executed_hex(i, n), lw=1.3,
                      label=(f"{n} robots" if i == 0 else None) if many else name)
    for a in (ax_h, ax_c):
        a.axhline(0.0, color="k", lw=0.8)
        a.grid(True, lw=0.3, alpha=0.5)
        a.set_ylim(bottom=min(0.0, a.get_ylim()[0]))
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
                     fontsize=7, framealpha=0.9)
    ax_h.set_ylabel("min circle barrier h [m²]", fontsize=8)
    ax_h.set_title("smallest barrier value (planned: path time; executed: simulation time)",
                   fontsize=9)
    ax_c.set_ylabel("clearance [m]", fontsize=8)
    ax_c.set_xlabel("time [s]")
    if executed is None:
        ax_c.text(0.5, 0.5, "not executed (--plan-only): no MuJoCo clearance",
                  transform=ax_c.transAxes, ha="center", va="center", fontsize=8, color="0.4")
    else:
        ax_c.set_title("MuJoCo clearance to the nearest circle (planar signed distance "
                       "between footprints)", fontsize=9)

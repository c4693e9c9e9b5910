"""Figures of arm runs.

* planar 2-link arm: the configuration-space picture of paper Fig. 19: C-space
  obstacle regions (black: configurations whose capsule clearance to some sphere is
  negative, on a ``CSPACE_GRID`` x ``CSPACE_GRID`` grid over the joint limits), tree
  edges (red), vertices (blue stars), planned path (green), executed joint path
  (orange, dashed), start and goal ball;
* Baxter arms: every capsule-sphere barrier that is active somewhere on the path, over
  path time (paper Fig. 24; solid where active, dotted where not), and, when executed,
  the per-link MuJoCo clearance over execution time with the planned capsule clearance
  on the same (time-scaled) clock.

Legends sit outside the axes (right), so they never cover a start, a goal or a path.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from cbfrrt.sim.arm.model import robot_model  # noqa: E402

CSPACE_GRID = 200


def cspace_obstacles(plan, n: int = CSPACE_GRID):
    """Grid axes and the collision mask ``(n, n)`` (``[i, j]``: theta2[i], theta1[j])
    over the joint limits of a 2-joint arm, from the capsule-sphere clearance (the
    spheres at ``t = 0``)."""
    arm = robot_model(plan.scenario.robot)
    dofs = plan.active_dofs
    lo, hi = arm.lower[dofs], arm.upper[dofs]
    a = np.linspace(lo[0], hi[0], n)
    b = np.linspace(lo[1], hi[1], n)
    A, B = np.meshgrid(a, b)
    X = np.column_stack([A.ravel(), B.ravel()])
    if not plan.spheres:
        return a, b, np.zeros((n, n), bool)
    g = plan.capsule_barrier.clearance_batch(X).min(axis=1)
    return a, b, (g < 0).reshape(n, n)


def plot_arm(path: Path, plan, executed: dict | None = None, title: str = "") -> Figure:
    """Write the figure to ``path``; returns it (tests read its layout)."""
    if len(plan.active_dofs) == 2:
        return _plot_cspace(path, plan, executed, title)
    return _plot_barriers(path, plan, executed, title)


def _outside_legend(ax, **kw) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
              framealpha=0.9, **kw)


def _plot_cspace(path, plan, executed, title) -> None:
    scn = plan.scenario
    dofs = plan.active_dofs
    a, b, mask = cspace_obstacles(plan)
    fig = Figure(figsize=(8.2, 6.4), dpi=110, layout="constrained")  # not registered with pyplot
    ax = fig.subplots()
    ax.imshow(mask, origin="lower", extent=(a[0], a[-1], b[0], b[-1]), cmap="Greys",
              vmin=0, vmax=1, interpolation="nearest", aspect="auto")
    tree = plan.result.tree
    if tree.edge_states:
        ax.add_collection(LineCollection(tree.edge_states, colors="tab:red", linewidths=0.6,
                                         alpha=0.8, label="tree edges"))
    V = np.array(tree.states).reshape(-1, len(dofs))
    ax.plot(V[:, 0], V[:, 1], "*", color="tab:blue", ms=3.5, ls="none", label="vertices")
    if plan.success:
        X = plan.path_q[:, dofs]
        ax.plot(X[:, 0], X[:, 1], color="tab:green", lw=2.2, label="planned path")
    if executed is not None:
        Q = executed["qpos"][:, dofs]
        ax.plot(Q[:, 0], Q[:, 1], color="tab:orange", lw=1.2, ls="--", label="executed")
    s, g = plan.q_start[dofs], plan.q_goal[dofs]
    ax.plot(*s, "o", color="limegreen", mec="k", ms=8, zorder=6, label="start")
    ax.add_patch(plt.Circle(g, scn.goal_radius, fill=False, ec="tab:purple", lw=1.5))
    ax.plot(*g, "P", color="tab:purple", mec="k", ms=9, zorder=6, label="goal")
    ax.set_xlim(a[0], a[-1])
    ax.set_ylim(b[0], b[-1])
    ax.set_aspect("equal")
    names = scn.active_names
    ax.set_xlabel(f"{names[0]} [rad]")
    ax.set_ylabel(f"{names[1]} [rad]")
    when = " at t = 0: the spheres move" if any(sp.moving for sp in plan.spheres) else ""
    ax.set_title((title or scn.name) + f"\nconfiguration space (black: collision{when})",
                 fontsize=10)
    _outside_legend(ax, fontsize=7)
    fig.savefig(path)
    return fig


def _plot_barriers(path, plan, executed, title) -> None:
    scn = plan.scenario
    n_panels = 2 if executed is not None else 1
    fig = Figure(figsize=(9.6, 3.6 * n_panels), dpi=110, layout="constrained")  # not in pyplot
    axes = fig.subplots(n_panels, 1, squeeze=False)
    ax = axes[0, 0]
    caps = plan.capsule_barrier.n_rows
    t = plan.path_t
    shown = 0
    if plan.success:
        cmap = plt.get_cmap("tab10")
        for j in range(caps):
            act = plan.active[:, j]
            if not act.any():
                continue
            c = cmap(shown % 10)
            h = plan.values[:, j]
            ax.plot(t, np.where(act, h, np.nan), color=c, lw=1.6, label=plan.labels[j])
            ax.plot(t, h, color=c, lw=0.8, ls=":")
            shown += 1
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("path time [s]")
    ax.set_ylabel("h = d² - (r_obs + r_link)² [m²]")
    ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]))
    ax.set_title((title or scn.name) + f": active capsule-sphere barriers ({shown})",
                 fontsize=10)
    if shown:
        _outside_legend(ax, fontsize=7, ncol=2 if shown > 12 else 1)
    ax.grid(True, lw=0.3, alpha=0.5)
    if executed is not None:
        ax = axes[1, 0]
        te = executed["t"]
        clr = executed["link_clearance"]
        names = [str(n) for n in executed["link_names"]]
        scale = float(executed["time_scale"])
        for k, name in enumerate(names):
            ax.plot(te, clr[:, k], lw=1.2, label=f"{name} (MuJoCo)")
        if plan.spheres:
            ax.plot(t[0] + scale * (t - t[0]), plan.clearance, "k--", lw=1.0,
                    label="planned min clearance")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel(f"execution time [s] (reference slowed {scale:.1f}x)")
        ax.set_ylabel("link-obstacle clearance [m]")
        ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]))
        _outside_legend(ax, fontsize=7)
        ax.grid(True, lw=0.3, alpha=0.5)
    fig.savefig(path)
    return fig

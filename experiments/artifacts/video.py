"""Videos of runs: opening the writer, and the lines drawn into the mobile runs' frames
in the colours of plot.png and the recording (:mod:`cbfrrt.experiments.artifacts.colours`)."""

from __future__ import annotations

import math
import time

import numpy as np

from cbfrrt.experiments.artifacts import colours
from cbfrrt.experiments.errors import RendererUnavailable
from cbfrrt.sim.video import Polyline, RenderingUnavailable, Segments, VideoWriter, ensure_gl

ROBOT_RGBA = [colours.rgba(colours.robot_hex(i)) for i in range(6)]
HORIZON_RGBA = (1.0, 1.0, 1.0, 1.0)
HEADING_RGBA = (1.0, 1.0, 1.0, 1.0)
OUTLINE_RGBA = (0.1, 0.1, 0.1, 1.0)
PATH_TOLERANCE = 0.005  # [m] planned paths drawn simplified (0.3 px at 640 px over 10.8 m)
# Above this many robots a frame stays legible with thinner, paler planned paths and the
# trails of the last TRAIL_FRAMES periods only (robots, outlines and headings unchanged).
MANY_ROBOTS = 16
TRAIL_FRAMES = 150  # 3 s at the default 50 Hz


def open_video(path, model, **kwargs) -> VideoWriter:
    """An entered :class:`cbfrrt.sim.video.VideoWriter` on ``model`` (its caller exits it);
    no OpenGL backend raises :class:`~cbfrrt.experiments.errors.RendererUnavailable` (exit 3)."""
    try:
        ensure_gl()
        video = VideoWriter(path, model, **kwargs)
        video.__enter__()
    except RenderingUnavailable as err:
        raise RendererUnavailable(f"no OpenGL backend for the video ({err}); "
                                  "use --no-video or set MUJOCO_GL") from None
    return video


def close_video(video: VideoWriter | None, err: BaseException | None = None) -> float:
    """Exit ``video`` (``None``: nothing to do), passing on ``err`` if a run failed;
    returns the seconds the encoder took to finish."""
    if video is None:
        return 0.0
    t0 = time.perf_counter()
    if err is None:
        video.__exit__(None, None, None)
    else:
        video.__exit__(type(err), err, err.__traceback__)
    return time.perf_counter() - t0


def robot_rgba(i: int):
    return ROBOT_RGBA[i % len(ROBOT_RGBA)]


def static_overlays(plans, trees: bool | None = None):
    """Planned paths (robot colours) and, by default for one robot only, the tree edges
    (four trees hide the paths), each edge as at most 3 segments, the paths simplified to
    within ``PATH_TOLERANCE``: a line costs ~15 us a frame (sim.video)."""
    trees = len(plans) == 1 if trees is None else trees
    out = []
    for i, p in enumerate(plans):
        edges = p.result.tree.edge_states
        if edges and trees:
            pts = [e[np.unique(np.linspace(0, len(e) - 1, 4).round().astype(int)), :2]
                   for e in edges]
            starts = np.concatenate([q[:-1] for q in pts])
            ends = np.concatenate([q[1:] for q in pts])
            out.append(Segments(starts, ends, rgba=colours.rgba(colours.TREE_HEX, 0.6),
                                width=1.0, max_segments=300))
        if p.result.success:
            many = len(plans) > MANY_ROBOTS
            rgba = robot_rgba(i)[:3] + (0.45,) if many else robot_rgba(i)
            out.append(Polyline(p.result.path_x[:, :2], rgba=rgba, width=1.5 if many else 3.0,
                                z=0.012, max_segments=100, tolerance=PATH_TOLERANCE))
    return out


def trails(xy_so_far):
    """Executed trails ``(T, R, 2)`` in plot.png's executed colours (red for a lone robot);
    above :data:`MANY_ROBOTS` robots only the last :data:`TRAIL_FRAMES` periods."""
    n = xy_so_far.shape[1]
    if n > MANY_ROBOTS:
        xy_so_far = xy_so_far[-TRAIL_FRAMES:]
    return [Polyline(xy_so_far[:, i], rgba=colours.rgba(colours.executed_hex(i, n)),
                     width=2.0, z=0.015, max_segments=60 if n == 1 else 40) for i in range(n)]


def horizons(X):
    """Every robot's current MPC prediction ``(R, N+1, 2)`` (NaN rows: none)."""
    return [Polyline(X[i], rgba=HORIZON_RGBA, width=4.0, z=0.02)
            for i in range(len(X)) if np.all(np.isfinite(X[i]))]


def robot_marks(poses, radii, width: float = 3.0):
    """Per robot a white mark from its centre to its rim along its heading and a dark
    outline (8 segments) round its chassis, drawn above it (the chassis top is at 1.05
    radius: assets/diffdrive)."""
    out = []
    ring = np.linspace(0.0, 2.0 * np.pi, 9)
    for (x, y, yaw), r in zip(poses, radii, strict=True):
        z = 1.2 * r + 0.01
        out.append(Polyline(np.column_stack([x + r * np.cos(ring), y + r * np.sin(ring),
                                             np.full(9, z)]), rgba=OUTLINE_RGBA, width=1.5))
        out.append(Polyline(np.array([[x, y, z], [x + r * math.cos(yaw), y + r * math.sin(yaw), z]]),
                            rgba=HEADING_RGBA, width=width))
    return out

"""One palette for every output: ``plot.png``, ``video.mp4`` and ``recording.rrd`` draw
robot ``i`` in the same colour (matplotlib's tab10 values, written out so that the
video and the recording do not import matplotlib).

* robot body and planned path: :func:`robot_hex` (``tab:blue`` for a lone robot);
* executed path / trail: :func:`executed_hex`, ``tab:red`` for a lone robot, else the
  robot colour darkened to 60 %.
"""

from __future__ import annotations

_ROBOT_HEX = ["#1f77b4", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"]
_LONE_EXECUTED_HEX = "#d62728"  # tab:red
TREE_HEX = "#2ca02c"  # tab:green
OBSTACLE_HEX = "#595959"  # 0.35 grey
DARKEN = 0.6


def _rgb(hex_colour: str) -> tuple[float, float, float]:
    h = hex_colour.lstrip("#")
    return tuple(int(h[k : k + 2], 16) / 255.0 for k in (0, 2, 4))


def _hex(rgb) -> str:
    return "#" + "".join(f"{round(255 * c):02x}" for c in rgb)


def robot_hex(i: int) -> str:
    return _ROBOT_HEX[i % len(_ROBOT_HEX)]


def executed_hex(i: int, n_robots: int) -> str:
    if n_robots == 1:
        return _LONE_EXECUTED_HEX
    return _hex(DARKEN * c for c in _rgb(robot_hex(i)))


def rgba(hex_colour: str, alpha: float = 1.0) -> tuple[float, float, float, float]:
    """``(r, g, b, a)`` floats in [0, 1] (MuJoCo, the video overlays)."""
    return (*_rgb(hex_colour), float(alpha))


def rgb8(hex_colour: str) -> list[int]:
    """``[r, g, b]`` bytes (Rerun)."""
    return [round(255 * c) for c in _rgb(hex_colour)]

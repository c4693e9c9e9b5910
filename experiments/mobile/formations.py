"""Formations: the starts and goals of a ``[[robot_groups]]`` table (pure computation).

* ``antipodal-ring``: ``count`` robots evenly on a circle of ``ring_radius`` about
  ``center`` (the first at angle ``phase``), each going to the opposite point: the classic
  swap in which every robot meets every other one in the middle.
* ``grid-swap``: ``count`` robots on a grid of ``columns`` columns (default the smallest
  square that holds them) and ``spacing``, centred on ``center``, filled row by row; each
  goes to its point reflection through the centre (a full grid swaps every robot with the
  one opposite).
* ``random``: starts and goals drawn uniformly in ``region`` from ``seed`` by rejection:
  every start (and every goal) at least ``2 radius + separation`` from the others and
  clear of the static circles by ``separation``.

The schema (:mod:`cbfrrt.experiments.mobile.schema`) turns them into ordinary robots and
checks them like hand-written ones.
"""

from __future__ import annotations

import math

import numpy as np

MAX_DRAWS = 1000  # random: draws per robot before the region is declared too full


def antipodal_ring(count: int, center, ring_radius: float, phase: float):
    """``(starts (count, 2), goals (count, 2))`` on the ring."""
    th = phase + 2.0 * math.pi * np.arange(count) / count
    off = ring_radius * np.stack([np.cos(th), np.sin(th)], axis=1)
    c = np.asarray(center, float)
    return c + off, c - off


def grid_swap(count: int, center, spacing: float, columns: int | None):
    """``(starts, goals)`` of the grid, goals the point reflections through ``center``."""
    cols = columns or math.ceil(math.sqrt(count))
    rows = math.ceil(count / cols)
    k = np.arange(count)
    ix, iy = k % cols, k // cols
    off = np.stack([(ix - (cols - 1) / 2.0) * spacing, ((rows - 1) / 2.0 - iy) * spacing], axis=1)
    c = np.asarray(center, float)
    return c + off, c - off


def random_layout(count: int, region, seed: int, min_sep: float, circles, clear: float):
    """``(starts, goals)`` drawn in ``region = [xmin, xmax, ymin, ymax]``, or ``None`` when
    some robot found no free place in :data:`MAX_DRAWS` draws.  ``circles``: ``(centres (M,
    2), radii (M,))`` that every point keeps ``clear`` of (beyond the circle radius)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0x4752,)))
    lo = np.array([region[0], region[2]], float)
    hi = np.array([region[1], region[3]], float)
    cc, cr = circles
    out = []
    for _ in range(2):  # starts, then goals
        pts = np.empty((count, 2))
        for i in range(count):
            for _ in range(MAX_DRAWS):
                p = lo + (hi - lo) * rng.random(2)
                if (np.all(np.hypot(*(pts[:i] - p).T) >= min_sep)
                        and np.all(np.hypot(*(cc - p).T) > cr + clear)):
                    break
            else:
                return None
            pts[i] = p
        out.append(pts)
    return out[0], out[1]

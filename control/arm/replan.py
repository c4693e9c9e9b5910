"""Bounded waiting for an arm under the CBF loop, computing only: when a stalled arm is to
be planned again (:class:`StallWatch`). The planning itself is passed to the loop by the
application, as for the mobile robots (:mod:`cbfrrt.control.mobile.replan`).
"""

from __future__ import annotations

import collections

import numpy as np


class StallWatch:
    """The arm is *stalled* when its reference is more than ``far`` [rad] ahead of the
    measured planned joints and the arm has come less than ``stall`` [rad] nearer the
    path's end over the last ``window`` control periods (a sphere the plan did not expect
    holds it behind the filter, or pushes it about, and the reference will not come
    back). At most ``max_replans`` replans; after one the window starts again."""

    def __init__(self, window: int, stall: float, far: float, max_replans: int):
        self.window, self.stall, self.far = int(window), float(stall), float(far)
        self.left = int(max_replans)
        self.past: collections.deque = collections.deque(maxlen=self.window)

    def stalled(self, x, x_ref, x_end) -> bool:
        """Record the planned joints ``x`` of this period (its reference ``x_ref``, the
        path's end ``x_end``); whether to plan again now (a replan left, stalled over a
        full window)."""
        x = np.asarray(x, float)
        togo = float(np.linalg.norm(np.asarray(x_end, float) - x))
        self.past.append(togo)
        if self.left <= 0 or len(self.past) < self.window:
            return False
        ahead = float(np.linalg.norm(np.asarray(x_ref, float) - x))
        return ahead > self.far and self.past[0] - togo < self.stall

    def replanned(self) -> None:
        """Book a replan (one fewer left, a fresh window)."""
        self.left -= 1
        self.past.clear()

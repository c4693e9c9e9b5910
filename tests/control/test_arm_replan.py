"""Bounded waiting for an arm (control/arm/replan.py): when a stalled arm is planned again."""

from __future__ import annotations

import numpy as np

from cbfrrt.control.arm.replan import StallWatch


def test_stalled_only_when_held_with_the_reference_ahead():
    w = StallWatch(window=5, stall=0.05, far=0.2, max_replans=1)
    x = np.zeros(3)
    # Moving on: never stalled, however far the reference.
    assert not any(w.stalled(x + 0.1 * k, x + 1.0) for k in range(10))
    # Held, the reference near: waiting at the goal, not stalled.
    w = StallWatch(window=5, stall=0.05, far=0.2, max_replans=1)
    assert not any(w.stalled(x, x + 0.1) for _ in range(10))
    # Held with the reference far ahead: stalled once the window is full.
    got = [w.stalled(x, x + 1.0) for _ in range(5)]
    assert got == [True] * 5  # the window was already full of held positions
    w.replanned()
    assert w.left == 0 and not any(w.stalled(x, x + 1.0) for _ in range(10))  # none left


def test_window_restarts_after_a_replan():
    w = StallWatch(window=4, stall=0.05, far=0.2, max_replans=2)
    x = np.zeros(2)
    assert [w.stalled(x, x + 1.0) for _ in range(4)] == [False, False, False, True]
    w.replanned()
    assert [w.stalled(x, x + 1.0) for _ in range(4)] == [False, False, False, True]

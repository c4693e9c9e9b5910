"""Bounded waiting for an arm (control/arm/replan.py): when a stalled arm is planned again."""

from __future__ import annotations

import numpy as np

from cbfrrt.control.arm.replan import StallWatch

END = np.full(3, 5.0)


def test_stalled_only_when_held_with_the_reference_ahead():
    w = StallWatch(window=5, stall=0.05, far=0.2, max_replans=1)
    x = np.zeros(3)
    # Coming nearer the end: never stalled, however far the reference.
    assert not any(w.stalled(x + 0.1 * k, x + 1.0, END) for k in range(10))
    # Held, the reference near: waiting, not stalled.
    w = StallWatch(window=5, stall=0.05, far=0.2, max_replans=1)
    assert not any(w.stalled(x, x + 0.1, END) for _ in range(10))
    # Pushed about (moving, but no nearer the end) with the reference far ahead: stalled.
    side = np.array([1.0, -1.0, 0.0])
    got = [w.stalled(x + 0.2 * np.sin(k) * side, x + 1.0, END) for k in range(5)]
    assert got[-1] and w.left == 1
    w.replanned()
    assert w.left == 0 and not any(w.stalled(x, x + 1.0, END) for _ in range(10))  # none left


def test_window_restarts_after_a_replan():
    w = StallWatch(window=4, stall=0.05, far=0.2, max_replans=2)
    x = np.zeros(2)
    end = np.full(2, 3.0)
    assert [w.stalled(x, x + 1.0, end) for _ in range(4)] == [False, False, False, True]
    w.replanned()
    assert [w.stalled(x, x + 1.0, end) for _ in range(4)] == [False, False, False, True]

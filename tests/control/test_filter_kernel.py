"""The compiled unicycle disc filter (control/mobile/filter_kernel.py) is bit for bit the list path."""

from __future__ import annotations

import numpy as np

from cbfrrt.control.mobile.tracking import UnicycleSafetyFilter
from cbfrrt.planning.cbf.barriers import BarrierStack
from cbfrrt.planning.cbf.safety_filter import QPStatus
from cbfrrt.planning.mobile.barriers import DiscBarrier
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs


def test_compiled_filter_equals_the_list_path_bit_for_bit():
    rng = np.random.default_rng(3)
    seen = {s: 0 for s in QPStatus}
    for trial in range(3000):
        m = int(rng.integers(0, 12))
        static = trial % 3 == 0
        vel = np.zeros((m, 2)) if static else rng.uniform(-0.3, 0.3, (m, 2))
        discs = ConstantVelocityDiscs(rng.uniform(-2, 8, (m, 2)), vel, rng.uniform(0.2, 0.7, m))
        bar = DiscBarrier(discs, k=float(rng.uniform(0.5, 5.0)))
        fast = UnicycleSafetyFilter(bar, v_max=0.4, omega_max=3.0)
        # A stack of one barrier has the same rows but no compiled path: the reference.
        slow = UnicycleSafetyFilter(BarrierStack([bar]), v_max=0.4, omega_max=3.0)
        t = float(rng.uniform(0, 30))
        if m and rng.random() < 0.7:  # near a disc's rim, where rows bind
            c = discs.state_batch(np.array([t]))[0][0, 0]
            a = rng.uniform(0, 2 * np.pi)
            p = c + (discs.radii[0] + rng.uniform(-0.02, 0.3)) * np.array([np.cos(a), np.sin(a)])
        else:
            p = rng.uniform(-2, 8, 2)
        pose = (float(p[0]), float(p[1]), float(rng.uniform(-np.pi, np.pi)))
        v, w = float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-4, 4))
        r1, r2 = fast.filter(t, pose, v, w), slow.filter(t, pose, v, w)
        assert r1 == r2, (trial, r1, r2)  # floats compared exactly
        assert fast.last.n_rows == slow.last.n_rows
        assert fast.qp.stats.as_dict() == slow.qp.stats.as_dict()
        seen[r1[2]] += 1
    assert seen[QPStatus.SKIPPED] > 300 and seen[QPStatus.SOLVED] > 300, seen
    assert seen[QPStatus.INFEASIBLE] > 5, seen

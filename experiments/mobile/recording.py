"""The Rerun recording (``.rrd``) of a mobile run: plans, trees, executed motion, barrier values
and MPC horizons, through :class:`cbfrrt.experiments.artifacts.recording.Recorder`.
"""

from __future__ import annotations

import numpy as np

from cbfrrt.experiments.artifacts.recording import Recorder


def record_mobile(path, scn, plans, seed: int, executed: dict | None) -> None:
    """The recording of a mobile run: circles, starts and goals, trees, plans and the
    executed motion with its barrier values."""
    rec = Recorder(path, f"{scn.name} seed {seed}", recording_id=f"{scn.name}-seed-{seed}")
    try:
        circles = scn.circles()
        if circles:
            ends = [p.result.path_t[-1] for p in plans if p.result.success]
            rec.obstacles(np.array([c.center for c in circles]),
                          np.array([c.radius for c in circles]),
                          velocities=np.array([c.velocity for c in circles]),
                          path_times=np.arange(0.0, max(ends, default=0.0) + 0.05, 0.05))
        for p in plans:
            rec.start_goal(p.spec.name, p.x_init, np.array(p.spec.goal), p.spec.goal_radius)
            rec.tree(p.spec.name, p.result.tree)
            if p.result.success:
                r = p.result
                rec.plan(p.spec.name, r.path_t, r.path_x, len(r.tree),
                         p.barrier.labels, p.barrier.values_batch(r.path_x, r.path_t))
        if executed is not None:
            rec.execution([p.spec.name for p in plans], executed["trajectory"],
                          executed["barrier_labels"], executed["barrier_values"])
    finally:
        rec.close()

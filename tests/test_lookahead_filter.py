"""The look-ahead point filter: rows checked by finite differences, authority where the
chassis filter has none, and the campaign's unicycle-moving contact (seed 690)."""

from __future__ import annotations

import math
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from control.lookahead_filter import LookaheadSafetyFilter  # noqa: E402
from control.tracking import UnicycleSafetyFilter  # noqa: E402
from planning.barriers import DiscBarrier  # noqa: E402
from planning.obstacles import ConstantVelocityDiscs  # noqa: E402
from planning.safety_filter import QPStatus  # noqa: E402

L, K = 0.1, 1.0


def _h_lookahead(bar, pose, t):
    x, y, yaw = pose
    return bar.values(np.array([x + L * math.cos(yaw), y + L * math.sin(yaw)]), t)


def _h_after(bar, pose, t, v, w, dt):
    """h at the look-ahead point after the exact unicycle motion (an arc) over ``dt``."""
    yaw = pose[2] + w * dt
    if abs(w) > 1e-12:
        dx = v / w * (math.sin(yaw) - math.sin(pose[2]))
        dy = -v / w * (math.cos(yaw) - math.cos(pose[2]))
    else:
        dx, dy = v * dt * math.cos(yaw), v * dt * math.sin(yaw)
    return _h_lookahead(bar, (pose[0] + dx, pose[1] + dy, yaw), t + dt)


def test_filtered_command_keeps_the_barrier_condition_at_the_lookahead_point():
    """h_l' + k h_l >= 0 for the filtered (v, omega), h_l' by a central difference of the
    unicycle's motion, on random poses among moving discs."""
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(200):
        discs = ConstantVelocityDiscs(rng.uniform(-1, 1, (3, 2)), rng.uniform(-0.3, 0.3, (3, 2)),
                                      rng.uniform(0.2, 0.4, 3))
        bar = DiscBarrier(discs, K)
        pose = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi)])
        t = float(rng.uniform(0, 2))
        if np.any(_h_lookahead(bar, pose, t) < 0):
            continue
        f = LookaheadSafetyFilter(bar, L, v_max=1.5, omega_max=20.0)
        v, w, status = f.filter(t, pose, *rng.uniform(-1.5, 1.5, 2))
        if not status.ok:
            continue
        e = 1e-6
        hdot = (_h_after(bar, pose, t, v, w, e) - _h_after(bar, pose, t, v, w, -e)) / (2 * e)
        assert np.all(hdot + K * _h_lookahead(bar, pose, t) >= -1e-5), (hdot, status)
        checked += 1
    assert checked >= 100


def test_a_circle_approaching_across_the_heading():
    """The chassis filter constrains v only: a circle coming from the side leaves it no
    admissible command.  Through the look-ahead point the robot can turn away."""
    discs = ConstantVelocityDiscs([[0.0, -0.75]], [[0.0, 0.5]], [0.5])  # coming up the y axis
    pose = (0.0, 0.0, 0.0)  # heading +x, the circle below, approaching
    chassis = UnicycleSafetyFilter(DiscBarrier(discs, K), v_max=1.0, omega_max=10.0)
    _, _, st_c = chassis.filter(0.0, pose, 0.5, 0.0)
    assert st_c is QPStatus.INFEASIBLE
    grown = ConstantVelocityDiscs(discs.centers, discs.velocities, discs.radii + L)
    look = LookaheadSafetyFilter(DiscBarrier(grown, K), L, v_max=1.0, omega_max=10.0)
    v, w, st_l = look.filter(0.0, pose, 0.5, 0.0)
    assert st_l is QPStatus.SOLVED
    assert w > 0  # turns away from the circle (to +y), the look-ahead point rising


def test_unicycle_moving_seed_690_has_no_contact_with_the_lookahead_filter(tmp_path):
    """The 1,000-seed campaign's one unicycle-moving contact: a circle moving at 0.15 m/s
    came across the robot's heading and pushed into it (4.7 mm) while the chassis filter
    could only reverse; with the scenario's look-ahead filter it passes clear."""
    from experiments import scenario
    from experiments.families.base import RunOptions
    from experiments.outputs import OutputDir
    from experiments.runs.execute import execute_mobile
    from experiments.runs.mobile import plan_all

    out = {}
    for point in ("chassis", "lookahead"):
        scn = scenario.load("unicycle-moving", {"sim.filter_point": point})
        plans = plan_all(scn, 690)
        d = tmp_path / point
        d.mkdir()
        opts = RunOptions(seed=690, video=False, recording=False, quiet=True)
        out[point] = execute_mobile(scn, plans, OutputDir(d), opts, lambda *a: None)["summary"]
    assert out["chassis"]["collisions"] > 0  # the campaign's finding, reproduced
    assert out["lookahead"]["collisions"] == 0 and out["lookahead"]["reached_goal"]
    assert out["lookahead"]["min_clearance_m"] > 0.05


"""The look-ahead point filter: rows checked by finite differences, authority where the
chassis filter has none, the compiled filter against its numpy reference, the rows at the
heading a command turns to, recovery when no command is admissible, and the campaign's
contacts it removed (unicycle-moving seed 690, four-robots-moving robustness levels)."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from cbfrrt.control.mobile.lookahead_filter import LookaheadSafetyFilter  # noqa: E402
from cbfrrt.control.mobile.tracking import UnicycleSafetyFilter  # noqa: E402
from cbfrrt.experiments import scenario  # noqa: E402
from cbfrrt.planning.cbf.safety_filter import QPStatus  # noqa: E402
from cbfrrt.planning.mobile.barriers import DiscBarrier  # noqa: E402
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscUnion  # noqa: E402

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
    from cbfrrt.experiments.families.base import RunOptions
    from cbfrrt.experiments.mobile.execute import execute_mobile
    from cbfrrt.experiments.mobile.plan import plan_all
    from cbfrrt.experiments.outputs import OutputDir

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



def _random_case(rng, fast: bool):
    M = int(rng.integers(1, 6))
    speed = 1.5 if fast else 0.3
    discs = ConstantVelocityDiscs(rng.uniform(-1, 1, (M, 2)), rng.uniform(-speed, speed, (M, 2)),
                                  rng.uniform(0.2, 0.5, M))
    pose = np.array([*rng.uniform(-1.5, 1.5, 2), rng.uniform(-math.pi, math.pi)])
    return discs, pose, float(rng.uniform(0, 1)), rng.uniform(-1.5, 1.5), rng.uniform(-20, 20)


@pytest.mark.parametrize("dt", [None, 0.02])
def test_compiled_filter_equals_the_numpy_reference(dt):
    """filter_discs (compiled rows and exact forms, both passes) gives the numpy reference's
    status and command (the same barrier as a DiscUnion takes the reference path), on
    random instances, infeasible ones (answered by recover) included."""
    rng = np.random.default_rng(1)
    seen = set()
    for n in range(400):
        discs, pose, t, v, w = _random_case(rng, fast=n % 2 == 1)
        a = LookaheadSafetyFilter(DiscBarrier(discs, K), L, v_max=1.5, omega_max=20.0, dt=dt)
        b = LookaheadSafetyFilter(DiscBarrier(DiscUnion([discs]), K), L, v_max=1.5,
                                  omega_max=20.0, dt=dt)
        va, wa, sa = a.filter(t, pose, v, w)
        vb, wb, sb = b.filter(t, pose, v, w)
        assert sa is sb
        np.testing.assert_allclose([va, wa * L], [vb, wb * L], atol=1e-9)
        assert a.recovered == b.recovered
        seen.add(sa)
    assert {QPStatus.SKIPPED, QPStatus.SOLVED, QPStatus.INFEASIBLE} <= seen


def _rows(bar, pose, t, yaw):
    x, y = pose[0] + L * math.cos(pose[2]), pose[1] + L * math.sin(pose[2])
    A, b = bar.rows(np.array([x, y]), t)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([A[:, 0] * c + A[:, 1] * s, -A[:, 0] * s + A[:, 1] * c]), b


def test_rows_hold_at_the_heading_the_command_turns_to():
    """With the control period dt the answer keeps the rows at the heading psi, and at
    psi + omega_1 dt, where the first pass's answer (the one-pass filter's) ends the
    period; at its own end heading psi + omega dt within the heading mismatch,
    |a| |w| |omega - omega_1| dt.  The one-pass answer breaks the turned rows often."""
    rng = np.random.default_rng(2)
    dt, broken, checked = 0.02, 0, 0
    for _ in range(600):
        discs, pose, t, v, w = _random_case(rng, fast=False)
        bar = DiscBarrier(discs, K)
        if np.any(_h_lookahead(bar, pose, t) < 0):
            continue
        v2, w2, st = LookaheadSafetyFilter(bar, L, v_max=1.5, omega_max=20.0, dt=dt).filter(
            t, pose, v, w)
        v1, w1, st1 = LookaheadSafetyFilter(bar, L, v_max=1.5, omega_max=20.0).filter(
            t, pose, v, w)
        if not (st.ok and st1.ok):
            continue
        u2 = np.array([v2, L * w2])
        for yaw, slack in ((pose[2], 0.0), (pose[2] + w1 * dt, 0.0),
                           (pose[2] + w2 * dt, np.linalg.norm(u2) * abs(w2 - w1) * dt)):
            A, b = _rows(bar, pose, t, yaw)
            tol = 1e-9 * (1 + np.abs(b)) + slack * np.linalg.norm(A, axis=1)
            assert np.all(A @ u2 - b >= -tol)
        checked += 1
        A, b = _rows(bar, pose, t, pose[2] + w1 * dt)
        broken += bool(np.any(A @ [v1, L * w1] - b < -1e-3))
    assert checked >= 300 and broken >= 10


def test_recover_keeps_out_of_the_near_disc_and_lets_the_far_one_give_way():
    """A circle close behind, approaching fast, needs v >= ~0.55; a circle 1.5 m ahead,
    approaching, caps v at ~0.2 by its conservative rate limit: no admissible command
    (the campaign's speed-0.25 seed 20, where braking let the near one hit).  recover()
    splits the violation in the ratio of the squared gaps: the far row gives way, the near
    one loses less than 1% of its gap over a control period."""
    near = ([-0.6, 0.0], [0.6, 0.0], 0.62)
    far = ([1.5, 0.0], [-0.5, 0.0], 0.3)
    discs = ConstantVelocityDiscs([near[0], far[0]], [near[1], far[1]], [near[2], far[2]])
    bar = DiscBarrier(discs, K)
    pose = (0.0, 0.0, 0.0)
    f = LookaheadSafetyFilter(bar, L, v_max=2.0, omega_max=20.0, dt=0.02)
    v, w, st = f.filter(0.0, pose, 0.3, 0.0)
    assert st is QPStatus.INFEASIBLE and f.recovered == 1
    A, b = _rows(bar, pose, 0.0, 0.0)
    norm = np.linalg.norm(A, axis=1)
    resid = (A @ [v, L * w] - b) / norm  # normal velocity margin [m/s]
    gap = _h_lookahead(bar, pose, 0.0) / norm  # h / |grad h| [m]
    deficit = -resid.sum()
    assert resid[1] < -0.95 * deficit  # the far one gives way
    assert -resid[0] * 0.02 < 0.01 * gap[0]  # the near one: < 1% of its gap per period
    # the weights RECOVER_WEIGHT (RECOVER_GAP / gap)^2; the tracking term shifts it a little
    np.testing.assert_allclose(resid[0] / resid[1], (gap[0] / gap[1]) ** 2, rtol=1e-2)
    assert v > 0.5  # away from the near circle, not a brake


@pytest.mark.parametrize(("level", "seed", "before", "one_pass", "isolated"), [
    # the chassis filter (v only, braking when infeasible) let a circle push into a robot
    ("speed-0.25", 20, {"sim.filter_point": "chassis"}, False, None),
    # one pass let a robot turning at ~10 rad/s drift 4 mm into a circle within its
    # control periods; the second pass alone (same cap) removes it
    ("mass-1.3", 36, {"sim.omega_max": 15.0}, True, {"sim.omega_max": 15.0}),
    # uncapped, a robot turning at up to 24 rad/s spun beside its goal, never reaching it
    ("gain-1.2", 66, {"sim.omega_max": 1000.0}, False, None),
    # at 15 rad/s a robot reversing its turn beside a circle kept turning into it
    ("speed-0.25", 8, {"sim.omega_max": 15.0}, False, None),
])
def test_campaign_robustness_failures_are_gone(level, seed, before, one_pass, isolated, tmp_path,
                                               monkeypatch):
    """Robustness failures of the 1,000-seed campaign (four-robots-moving), each reproduced
    with what the MPC robots had then, and gone with the scenario as it is."""
    from cbfrrt.experiments.bench.robustness import Perturbation, parse_level
    from cbfrrt.experiments.families.base import RunOptions
    from cbfrrt.experiments.mobile import execute
    from cbfrrt.experiments.mobile.plan import plan_all
    from cbfrrt.experiments.outputs import OutputDir

    scn = scenario.load("four-robots-moving")
    plans = plan_all(scn, seed)
    opts = RunOptions(seed=seed, video=False, recording=False, quiet=True)

    def run(name, overrides=None, one_pass=False):
        d = tmp_path / name
        d.mkdir()
        pert = Perturbation(parse_level(level)[1], seed)
        with monkeypatch.context() as m:
            if one_pass:
                init = LookaheadSafetyFilter.__init__
                m.setattr(LookaheadSafetyFilter, "__init__",
                          lambda self, *a, **kw: init(self, *a, **{**kw, "dt": None}))
            return execute.execute_mobile(scenario.load("four-robots-moving", overrides or {}), plans,
                                          OutputDir(d), opts, lambda *a: None, pert)["summary"]

    def clear(s):
        return (s["collisions"] == 0 and s["robot_collisions"] == 0 and s["reached_goal"]
                and s["min_clearance_m"] > 0.02)

    was = run("before", before, one_pass)
    # the campaign's finding, reproduced
    assert was["collisions"] > 0 if level != "gain-1.2" else not was["reached_goal"]
    if isolated is not None:
        assert clear(run("isolated", isolated))
    assert clear(run("after"))

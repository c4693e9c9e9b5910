"""The sphere-speed robustness level for arms (experiments/bench/robustness.py).

Properties checked: every constant-velocity or static sphere moves at the level's speed
in the executed scenario (a moving one along its own direction, a static one in a
direction drawn from the job's seed, the same for the same seed), a sinusoid keeps its
motion, the planner's spheres of the nominal scenario are untouched, and levels that
perturb mobile robots are one-line input errors for an arm scenario; an arm's default
levels are the speed ones, and the arm family executes under a level with its MuJoCo
spheres moving at that speed (the plan being the nominal one).
"""

from __future__ import annotations

import numpy as np
import pytest

from cbfrrt.experiments.bench.robustness import Perturbation, check_perturbation, parse_level
from cbfrrt.experiments.errors import InputError
from cbfrrt.experiments.scenario import load


@pytest.mark.parametrize("name", ["baxter-7dof-moving", "baxter-7dof-intruder"])
def test_sphere_speed_level_moves_every_sphere_at_that_speed(name):
    scn = load(name)
    nominal = [s.velocity.copy() for s in scn.spheres()]
    moved = Perturbation(parse_level("speed-0.2")[1], 5).scenario(scn)
    again = Perturbation(parse_level("speed-0.2")[1], 5).scenario(scn)
    other = Perturbation(parse_level("speed-0.2")[1], 6).scenario(scn)
    assert moved.obstacles == again.obstacles and moved.obstacles != other.obstacles
    _, motions = moved.scene_spheres()
    for o, new, mo in zip(scn.obstacles, moved.obstacles, motions, strict=True):
        if o.motion is not None and o.motion.kind != "constant":
            assert new == o and type(mo).__name__ == "Sinusoid"
            continue
        v = np.array(new.velocity)
        np.testing.assert_allclose(np.linalg.norm(v), 0.2, rtol=1e-12)
        if any(o.velocity):
            np.testing.assert_allclose(v / 0.2, np.array(o.velocity) / np.linalg.norm(o.velocity))
        np.testing.assert_allclose(mo.velocity, v)  # world frame: these are given in it
    for s, v in zip(scn.spheres(), nominal, strict=True):
        np.testing.assert_array_equal(s.velocity, v)


def test_mobile_levels_are_input_errors_for_arms():
    scn = load("baxter-7dof-moving")
    check_perturbation(scn, {"speed": 0.3})
    for level in ("mass-1.3", "noise-0.02", "speed-0.1+gain-1.2"):
        with pytest.raises(InputError) as exc:
            check_perturbation(scn, parse_level(level)[1])
        assert "\n" not in str(exc.value) and "arm scenario takes speed" in str(exc.value)


def test_arm_default_levels_are_nominal_and_the_speed_ones():
    from cbfrrt.experiments.bench.robustness import default_levels

    names = [n for n, _ in default_levels(load("two-link-arm"))]
    assert names == ["nominal", "speed-0.25", "speed-0.5"]
    assert len(default_levels(load("single-robot"))) > len(names)


def test_arm_execution_moves_the_scene_spheres_at_the_level_speed(tmp_path):
    """The arm family takes the level: its MuJoCo scene is the perturbed scenario's (every
    sphere at 0.3 m/s, as logged in ``obstacle_track``) while the plan is the nominal one."""
    from cbfrrt.experiments.families import family_for
    from cbfrrt.experiments.families.base import RunOptions
    from cbfrrt.experiments.outputs import OutputDir

    scn = load("two-link-arm")
    fam = family_for(scn)
    assert fam.perturbable
    opts = RunOptions(seed=0, video=False, recording=False, quiet=True)
    plan = fam.make_plan(scn, 0, opts)
    assert plan.success and not any(s.moving for s in plan.spheres)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    nominal = fam.execute(plan, OutputDir(tmp_path / "a"), opts)["trajectory"]
    assert "obstacle_track" not in nominal
    level = Perturbation(parse_level("speed-0.3")[1], 0)
    traj = fam.execute(plan, OutputDir(tmp_path / "b"), opts, level)["trajectory"]
    track, t = traj["obstacle_track"], traj["t"]
    assert track.shape == (len(t), len(scn.obstacles), 3)
    speed = np.linalg.norm(np.diff(track, axis=0), axis=-1) / np.diff(t)[:, None]
    np.testing.assert_allclose(speed, 0.3, rtol=1e-9)
    np.testing.assert_array_equal(track[0], nominal["obstacle_xyz"])

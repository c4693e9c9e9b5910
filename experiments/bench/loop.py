"""``cbfrrt bench loop``: closed-loop speed without rendering (real-time factor), the
physics alone on the same commands (the ceiling on this machine, same run), and the
video's frame rate (step + render of what the video draws, encoding excluded). Each seed
runs ``--repeats`` times; the fastest run per seed and the median of all are printed, and
whether the repeats moved identically. What it measures: docs/performance.md.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from cbfrrt.control.mobile.controllers import control_period
from cbfrrt.experiments.bench.report import check_outputs, publish_text, tee_stdout

FRAMES = 60  # rendered frames per pass


def closed_loop(scn, plans, repeats: int):
    """Execute ``plans`` ``repeats`` times, each followed by a replay of its commands
    through a fresh scene; real-time factors, the largest position difference to the
    first of each repeat that moved differently, the last execution and its scene."""
    from cbfrrt.experiments.families.base import RunOptions
    from cbfrrt.experiments.mobile.execute import build_scene, execute_mobile
    from cbfrrt.experiments.outputs import OutputDir

    opts = RunOptions(video=False, recording=False, quiet=True)
    runs, replays, first_xy, differ = [], [], None, []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            res = execute_mobile(scn, plans, OutputDir(Path(tmp)), opts, lambda *a: None)
        xy = res["trajectory"]["robot_xy"]
        if first_xy is None:
            first_xy = xy
        elif xy.shape != first_xy.shape:
            differ.append(math.inf)
        elif not np.array_equal(xy, first_xy):
            differ.append(float(np.abs(xy - first_xy).max()))
        runs.append(res["summary"]["realtime_factor"])
        scene = build_scene(scn)
        replays.append(replay(scn, scene, res))
    return runs, replays, differ, res, scene


def replay(scn, scene, res) -> float:
    """Real-time factor of the executed commands replayed through ``scene`` alone, with
    the closed loop's own command writes and stability check
    (:func:`cbfrrt.sim.mobile.loop.physics_alone`), so that the two are comparable."""
    from cbfrrt.sim.mobile.loop import physics_alone

    n_phys, _ = control_period(scn.sim)
    wall = physics_alone(scene, res["trajectory"]["command"][:-1], n_phys)
    return res["summary"]["sim_time_s"] / wall


def frame_rates(scn, scene, plans, trail, repeats: int) -> list[float]:
    """Frames per second of step + render with the video's overlays, one per repeat."""
    from cbfrrt.experiments.artifacts.video import robot_marks, static_overlays, trails
    from cbfrrt.sim.video import FrameRenderer, clock_text

    overlays = static_overlays(plans)
    radii = [r.radius for r in scn.robots]
    rates = []
    with FrameRenderer(scene.render_model, scn.sim.video_width, scn.sim.video_height) as r:
        for _ in range(repeats):
            scene.reset()
            r.render(scene.render_data(), overlays)
            t0 = time.perf_counter()
            for k in range(FRAMES):
                scene.step(10)
                j = min(len(trail), 1 + (k + 1) * len(trail) // FRAMES)  # trails as they grow
                r.render(scene.render_data(), overlays + trails(trail[:j])
                         + robot_marks(scene.robot_pose_list(), radii),
                         clock_text(scene.data.time))
            rates.append(FRAMES / (time.perf_counter() - t0))
    return rates


def measure(scn, seeds, repeats: int) -> dict:
    """Per executed seed: the fastest of the repeats; and every repeat."""
    from cbfrrt.experiments.mobile.plan import plan_all

    m = {"rtf": [], "phys": [], "fps": [], "rtf_all": [], "phys_all": [], "fps_all": [],
         "differ": []}
    for seed in seeds:
        plans = plan_all(scn, seed)
        if not all(p.result.success for p in plans):
            continue
        runs, replays, differ, res, scene = closed_loop(scn, plans, repeats)
        m["differ"] += [(seed, d) for d in differ]
        rates = frame_rates(scn, scene, plans, res["trajectory"]["robot_xy"], repeats)
        for key, xs in (("rtf", runs), ("phys", replays), ("fps", rates)):
            m[key].append(max(xs))
            m[key + "_all"] += xs
    return m


def print_summary(scn, m: dict, repeats: int) -> None:
    rtf, rtf_all, phys, phys_all = m["rtf"], m["rtf_all"], m["phys"], m["phys_all"]
    fps, fps_all, differ = m["fps"], m["fps_all"], m["differ"]
    W, H = scn.sim.video_width, scn.sim.video_height
    print(f"scenario {scn.name}, {len(rtf)} executed seeds x {repeats} runs, "
          f"{os.cpu_count()} CPUs")
    print(f"closed loop without rendering: real-time factor median of the seeds' fastest runs "
          f"{np.median(rtf):.0f}x (min {np.min(rtf):.0f}x, max {np.max(rtf):.0f}x); median of "
          f"all runs {np.median(rtf_all):.0f}x (min {np.min(rtf_all):.0f}x)")
    ratio = np.array(rtf_all) / np.array(phys_all)
    print(f"physics alone (same commands, MobileScene.step only): real-time factor median of "
          f"the fastest {np.median(phys):.0f}x, of all {np.median(phys_all):.0f}x; closed loop / "
          f"physics alone, run by run: median {np.median(ratio):.2f}")
    if differ:
        worst = max(d for _, d in differ)
        print(f"repeats that moved differently: {len(differ)} (seeds {sorted({s for s, _ in differ})}"
              f"), largest position difference {worst:.1e} m")
    else:
        print("repeats moved identically, bit for bit")
    print(f"{W}x{H} rendering with the video's overlays (plans, trails, heading marks and "
          f"outlines, clock), step + render, no encoding: median of the seeds' fastest runs "
          f"{np.median(fps):.0f} frames/s (min {np.min(fps):.0f}); median of all runs "
          f"{np.median(fps_all):.0f} frames/s (min {np.min(fps_all):.0f})")


def run(args) -> int:
    """``cbfrrt bench loop [SCENARIO]``: see the module docstring (MUJOCO_GL: set by the
    CLI, else by :func:`cbfrrt.sim.video.ensure_gl` when the scenario's family is loaded)."""
    from cbfrrt.experiments import scenario

    scn = scenario.load(args.scenario, scenario.parse_overrides(args.set))
    check_outputs(args)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    m = measure(scn, seeds, args.repeats)
    with tee_stdout() as printed:
        print_summary(scn, m, args.repeats)
    publish_text(args, printed.copy.getvalue(), m)
    return 0

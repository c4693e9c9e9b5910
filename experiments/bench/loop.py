"""Closed-loop simulation speed: real-time factor without rendering, and video frame rate.

``python -m experiments.bench_sim [SCENARIO] [--seeds N]`` plans each seed, executes
the plan in MuJoCo without rendering (real-time factor = simulated / wall time of the
control loop), replays the executed commands through a fresh scene with nothing but
``MobileScene.step`` (the physics alone: the ceiling of the closed loop on this machine,
measured in the same run), then steps and renders frames of the same scene at the
scenario's video size (``sim.video_width`` x ``sim.video_height``) with what the video
draws: the plan overlays, the executed trails, the heading marks and outlines and the
clock (60 frames, frames per second of wall time, encoding excluded; repeated like the
closed loop).

This VM's speed drifts and stalls (other tenants): ``--repeats R`` (default 3) runs each
seed's closed loop, replay and rendering ``R`` times and prints, besides the median of every run,
the median over seeds of each seed's fastest run (``timeit``'s convention: noise only
adds time).  The repeats are compared: the motion is the same bit for bit unless a
ProxSuite solve came out differently in its last bits (it varies with heap alignment;
README, Reproducibility); the largest position difference is printed.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from experiments import scenario
    from experiments.execute import _static_overlays, _trails, build_scene, execute_mobile, robot_marks
    from experiments.mobile import plan_all
    from experiments.outputs import OutputDir
    from experiments.run import RunOptions
    from sim.video import FrameRenderer, clock_text

    ap = argparse.ArgumentParser(prog="python -m experiments.bench_sim")
    ap.add_argument("scenario", nargs="?", default="single-robot")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3, choices=range(1, 21), metavar="R")
    args = ap.parse_args(argv)
    scn = scenario.load(args.scenario)
    W, H = scn.sim.video_width, scn.sim.video_height
    rtf, fps, phys = [], [], []  # per seed: the fastest of the repeats
    rtf_all, phys_all, fps_all = [], [], []
    differ = []  # (seed, largest position difference [m]) of repeats that moved differently
    opts = RunOptions(video=False, recording=False, quiet=True)
    for seed in range(args.seeds):
        plans = plan_all(scn, seed)
        if not all(p.result.success for p in plans):
            continue
        runs, replays, first_xy = [], [], None
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as tmp:
                res = execute_mobile(scn, plans, OutputDir(Path(tmp)), opts, lambda *a: None)
            xy = res["trajectory"]["robot_xy"]
            if first_xy is None:
                first_xy = xy
            elif xy.shape != first_xy.shape:
                differ.append((seed, math.inf))
            elif not np.array_equal(xy, first_xy):
                differ.append((seed, float(np.abs(xy - first_xy).max())))
            runs.append(res["summary"]["realtime_factor"])
            scene = build_scene(scn)
            scene.reset()
            cmd, sim_t = res["trajectory"]["command"], res["summary"]["sim_time_s"]
            n_phys = max(1, round(scn.sim.control_dt / scn.sim.physics_dt))
            t0 = time.perf_counter()
            for row in cmd[:-1].tolist():
                for i, (v, w) in enumerate(row):
                    scene.set_unicycle_command(i, v, w)
                scene.step(n_phys)
            replays.append(sim_t / (time.perf_counter() - t0))
        rtf_all += runs
        phys_all += replays
        rtf.append(max(runs))
        phys.append(max(replays))
        overlays = _static_overlays(plans)
        radii = [r.radius for r in scn.robots]
        trail = res["trajectory"]["robot_xy"]
        with FrameRenderer(scene.render_model, W, H) as r:
            rates = []
            for _ in range(args.repeats):
                scene.reset()
                r.render(scene.render_data(), overlays)
                n = 60
                t0 = time.perf_counter()
                for k in range(n):
                    scene.step(10)
                    j = min(len(trail), 1 + (k + 1) * len(trail) // n)  # trails as they grow
                    r.render(scene.render_data(), overlays + _trails(trail[:j])
                             + robot_marks(scene.robot_pose_list(), radii),
                             clock_text(scene.data.time))
                rates.append(n / (time.perf_counter() - t0))
            fps.append(max(rates))
            fps_all += rates
    print(f"scenario {scn.name}, {len(rtf)} executed seeds x {args.repeats} runs, "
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
              f"), largest position difference {worst:.1e} m (ProxSuite's last bits vary with "
              f"heap alignment: README, Reproducibility)")
    else:
        print("repeats moved identically, bit for bit")
    print(f"{W}x{H} rendering with the video's overlays (plans, trails, heading marks and "
          f"outlines, clock), step + render, no encoding: median of the seeds' fastest runs "
          f"{np.median(fps):.0f} frames/s (min {np.min(fps):.0f}); median of all runs "
          f"{np.median(fps_all):.0f} frames/s (min {np.min(fps_all):.0f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

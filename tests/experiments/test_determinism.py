"""Same seed, same result, bit for bit, in fresh processes with different PYTHONHASHSEED."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from cbfrrt.experiments import scenario

ROOT = Path(__file__).resolve().parents[2]
EXECUTED = ["single-robot", "four-robots-mpc", "two-link-arm", "two-link-arm-moving"]

SCRIPT = r"""
import hashlib, sys
from pathlib import Path
import numpy as np
from cbfrrt.experiments import cli, scenario

out = Path(sys.argv[1])
for name in scenario.available():
    args = ["run", name, "--no-video", "--no-recording", "-q", "--out", str(out / name)]
    if name not in sys.argv[2].split(","):
        args.append("--plan-only")
    cli.main(args)
    h = hashlib.sha256()
    for f in ("tree.npz", "path.npz", "trajectory.npz"):
        if (out / name / f).exists():
            with np.load(out / name / f) as z:
                for k in sorted(z.files):
                    if k.endswith("time_s"):
                        continue  # timings (solve times) are not results
                    h.update(k.encode())
                    h.update(np.ascontiguousarray(z[k]).tobytes())
    print(name, h.hexdigest())
"""


def _digests(tmp: Path, hashseed: str) -> dict[str, str]:
    env = {**os.environ, "PYTHONHASHSEED": hashseed, "MUJOCO_GL": "egl"}
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp), ",".join(EXECUTED)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    return dict(line.split() for line in r.stdout.splitlines() if line.strip())


def test_bundled_scenarios_are_bit_identical_across_processes(tmp_path):
    a = _digests(tmp_path / "a", "0")
    b = _digests(tmp_path / "b", "4242")
    assert set(a) == set(scenario.available())
    assert {k: (a[k], b[k]) for k in a if a[k] != b[k]} == {}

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


def _start(tmp: Path, hashseed: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONHASHSEED": hashseed, "MUJOCO_GL": "egl"}
    return subprocess.Popen([sys.executable, "-c", SCRIPT, str(tmp), ",".join(EXECUTED)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _digests(p: subprocess.Popen) -> dict[str, str]:
    out, err = p.communicate(timeout=900)
    assert p.returncode == 0, err[-2000:]
    return dict(line.split() for line in out.splitlines() if line.strip())


def test_bundled_scenarios_are_bit_identical_across_processes(tmp_path):
    # the two processes run side by side (the slowest test of the suite otherwise)
    pa, pb = _start(tmp_path / "a", "0"), _start(tmp_path / "b", "4242")
    a, b = _digests(pa), _digests(pb)
    assert set(a) == set(scenario.available())
    assert {k: (a[k], b[k]) for k in a if a[k] != b[k]} == {}

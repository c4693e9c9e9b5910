"""``cbfrrt view RUN_DIR`` as users run it (a subprocess): no display, no recording."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cbfrrt.experiments.cli import main
from cbfrrt.experiments.view import EXIT_NO_DISPLAY


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("view") / "run"
    assert main(["run", "single-robot", "--out", str(out), "--plan-only", "-q"]) == 0
    return out


def _cbfrrt(*args, env=None):
    exe = Path(sys.executable).parent / "cbfrrt"
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=120,
                          env=env)


def test_view_without_a_display_prints_one_line_and_exits_4(run_dir):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = _cbfrrt("view", str(run_dir), env=env)
    assert proc.returncode == EXIT_NO_DISPLAY == 4
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no display" in lines[0] and "Traceback" not in proc.stderr
    assert proc.stdout == ""


def test_view_of_a_folder_without_recording_is_bad_input(tmp_path):
    proc = _cbfrrt("view", str(tmp_path))
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "recording.rrd" in proc.stderr
    proc = _cbfrrt("view", str(tmp_path / "missing"))
    assert proc.returncode == 2 and "no such run folder" in proc.stderr

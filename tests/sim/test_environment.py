"""The environment a user's shell gives ``cbfrrt``: ``MUJOCO_GL`` spellings and backends
that cannot work here, the C locale, a stdout closed early (``| head -1``) and stop
signals that arrive late or in a row. Real processes (the installed ``cbfrrt``), since
what fails here fails at import or at exit; ``--plan-only`` and tiny videos keep it fast.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfrrt.experiments import cli, scenario
from cbfrrt.experiments.cli import main
from cbfrrt.sim import video
from tests.helpers import short_single_robot

ROOT = Path(__file__).resolve().parents[2]
EXE = Path(sys.executable).parent / "cbfrrt"
CBFRRT = [str(EXE)] if EXE.exists() else [sys.executable, "-m", "cbfrrt.experiments.cli"]
PLAN = ["run", "single-robot", "--plan-only", "--no-recording", "-q"]
TINY_VIDEO = ["run", "single-robot", "--no-recording", "-q", "--set", "sim.video_width=64",
              "--set", "sim.video_height=64", "--set", "sim.extra_time_s=0"]


def environ(**changes) -> dict:
    """This process's environment without a display or MUJOCO_GL, then ``changes``
    (``None`` removes a variable)."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")}
    env["PYTHONPATH"] = str(ROOT)
    for k, v in changes.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return env


def cbfrrt(args, cwd, timeout=240, **env) -> subprocess.CompletedProcess:
    return subprocess.run(CBFRRT + list(args), cwd=cwd, env=environ(**env),
                          capture_output=True, text=True, timeout=timeout)


def one_line(text: str) -> str:
    lines = text.strip("\n").split("\n")
    assert len(lines) == 1, text
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    """Hidden entries (staging folders, temporary files) left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# --------------------------------------------------------------------------- MUJOCO_GL

# values that work without a display for a run that renders nothing; "" is unset (egl).
# A command that renders nothing replaces any value by 'disable' before mujoco loads, so
# one of each kind is enough: unset, a spelling of egl, one that needs a display (glx is
# glfw's alias: test_cli_and_sim_video_read_mujoco_gl_alike) and an unknown one.
ANY_GL = ["", " EGL ", "glfw", "bogus"]


@pytest.mark.parametrize("value", ANY_GL, ids=repr)
def test_plan_only_never_fails_for_the_renderer(value, tmp_path):
    r = cbfrrt([*PLAN, "--out", str(tmp_path / "o")], tmp_path, MUJOCO_GL=value)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert (tmp_path / "o" / "summary.json").is_file() and leftovers(tmp_path) == []


@pytest.mark.parametrize("value", ["", "glfw"], ids=repr)
def test_execution_without_video_exits_cleanly(value, tmp_path):
    """These aborted natively at exit (libc++abi, 134) once a GLFW context was tried
    (glx too: it is glfw's alias, and the run replaces either by 'disable')."""
    r = cbfrrt(["run", str(short_single_robot(tmp_path)), "--no-video", "--no-recording", "-q",
                "--out", str(tmp_path / "o")], tmp_path, MUJOCO_GL=value)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert (tmp_path / "o" / "trajectory.npz").is_file() and leftovers(tmp_path) == []


@pytest.mark.parametrize("value, words", [
    ("glx", "needs a display"), ("glfw", "needs a display"), (" GLFW ", "needs a display"),
    ("1", "needs a display"), ("bogus", "not an OpenGL backend"),
], ids=repr)
def test_video_without_a_working_backend_is_exit_3_before_work(value, words, tmp_path):
    t0 = time.perf_counter()
    r = cbfrrt([*TINY_VIDEO, "--out", str(tmp_path / "o")], tmp_path, MUJOCO_GL=value)
    assert r.returncode == 3, r.stderr
    line = one_line(r.stderr)
    assert line.startswith("cbfrrt: error: MUJOCO_GL=") and words in line
    assert "--no-video" in line and time.perf_counter() - t0 < 30
    assert not (tmp_path / "o").exists() and leftovers(tmp_path) == []


def test_bench_loop_renders_so_it_checks_the_backend(tmp_path):
    r = cbfrrt(["bench", "loop", "--seeds", "1", "--repeats", "1"], tmp_path,
               MUJOCO_GL="glfw")
    assert r.returncode == 3 and "needs a display" in one_line(r.stderr)


def test_video_with_a_spelling_of_egl(tmp_path):
    argv = [TINY_VIDEO[0], str(short_single_robot(tmp_path)), *TINY_VIDEO[2:]]
    r = cbfrrt([*argv, "--out", str(tmp_path / "o")], tmp_path, MUJOCO_GL=" EGL ")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert (tmp_path / "o" / "video.mp4").stat().st_size > 0 and leftovers(tmp_path) == []


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(st.one_of(st.sampled_from(["egl", "osmesa", "glfw", "glx", "disable", "off", "on", ""]),
                 st.text(max_size=8)).flatmap(
    lambda v: st.sampled_from([v, v.upper(), f" {v}", f"{v}\t", v.title()])))
def test_cli_and_sim_video_read_mujoco_gl_alike(value):
    assert cli.gl_backend(value) == video.gl_backend(value)
    assert video.gl_backend(value) in ("egl", "osmesa", "glfw", "disable", None)


@pytest.mark.parametrize("value, display, expected", [
    (None, None, "egl"), ("", None, "egl"), (" EGL ", None, "egl"), ("OSMesa", None, "osmesa"),
    ("glfw", None, "disable"), ("glx", ":0", "glfw"), ("bogus", None, "disable"),
    ("Disabled", None, "disable"),
])
def test_ensure_gl_leaves_a_value_mujoco_and_dm_control_accept(value, display, expected,
                                                              monkeypatch):
    for name, v in (("MUJOCO_GL", value), ("DISPLAY", display)):
        if v is None:
            monkeypatch.delenv(name, raising=False)
        else:
            monkeypatch.setenv(name, v)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert video.ensure_gl() == expected and os.environ["MUJOCO_GL"] == expected


def test_renderer_never_tries_glfw_without_a_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(video, "_bound_backend", lambda: "glfw")
    assert video.gl_attempts("disable") == ["egl", "osmesa"]
    assert video.gl_attempts("osmesa") == ["osmesa", "egl"]
    monkeypatch.setenv("DISPLAY", ":0")
    assert video.gl_attempts("glfw") == [None, "egl", "osmesa"]


# --------------------------------------------------------------------------- locale, pipes


def test_list_in_the_c_locale(tmp_path):
    """The bundled files are UTF-8 (TOML's encoding) whatever the locale; what the
    terminal's encoding lacks is escaped, not an error."""
    r = cbfrrt(["list"], tmp_path, LC_ALL="C", LANG="C", PYTHONUTF8="0",
               PYTHONIOENCODING=None)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    names = [line.split()[0] for line in r.stdout.splitlines()]
    assert names == scenario.available()


@pytest.mark.parametrize("args", [["list"], ["--help"], ["bench", "mpc", "--steps", "20"],
                                  ["run", "single-robot", "--plan-only", "--no-recording"]],
                         ids=" ".join)
def test_closed_stdout_is_quiet(args, tmp_path):
    """stdout closed before the first line (a reader that went away): no BrokenPipeError,
    the command's own exit code; for ``run`` also stderr closed, and the run complete."""
    p = subprocess.Popen(CBFRRT + args + (["--out", "o"] if args[0] == "run" else []),
                         cwd=tmp_path, env=environ(), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    p.stdout.close()
    if args[0] == "run":
        p.stderr.close()
        err = ""
    else:
        err = p.stderr.read()
    assert p.wait(timeout=240) == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err and "internal" not in err, err
    if args[0] == "run":
        assert (tmp_path / "o" / "summary.json").is_file() and leftovers(tmp_path) == []


def test_list_into_head(tmp_path):
    r = subprocess.run(["bash", "-c", "set -o pipefail; \"$@\" list | head -1", "bash",
                        *CBFRRT], cwd=tmp_path, env=environ(), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert r.stdout.split()[0] == scenario.available()[0]


# --------------------------------------------------------------------------- signals


def _start(args, tmp_path) -> subprocess.Popen:
    return subprocess.Popen(CBFRRT + args, cwd=tmp_path, env=environ(MUJOCO_GL="egl"),
                            stderr=subprocess.PIPE, text=True)


def test_signals_in_a_row_give_one_message_and_its_code(tmp_path):
    """INT, INT, TERM: the first signal names both the line and the exit code."""
    p = _start(["run", "single-robot", "--no-recording", "--out", "o", "--set",
                "sim.video_width=64", "--set", "sim.video_height=64"], tmp_path)
    assert p.stderr.readline().startswith("robot0: path found")  # now executing
    for sig in (signal.SIGINT, signal.SIGINT, signal.SIGTERM):
        p.send_signal(sig)
        time.sleep(0.01)
    err = p.stderr.read()
    assert p.wait(timeout=60) == 130, err
    assert one_line(err) == "cbfrrt: stopped by SIGINT"
    assert not (tmp_path / "o").exists() and leftovers(tmp_path) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_once_the_output_is_written_keeps_it(sig, tmp_path):
    p = _start([*PLAN[:-1], "--out", "o"], tmp_path)
    while not (line := p.stderr.readline()).startswith("wrote"):
        assert line, "no 'wrote' line"
    p.send_signal(sig)
    p.send_signal(signal.SIGINT)
    rest = p.stderr.read()
    assert p.wait(timeout=60) == 0, rest
    assert rest == "" or one_line(rest).endswith("already complete and is kept (exit 0)")
    assert (tmp_path / "o" / "summary.json").is_file() and leftovers(tmp_path) == []


def test_signal_after_publishing_is_one_line_and_the_runs_code(tmp_path, monkeypatch, capsys):
    """In the window between publishing and returning: the run's exit code, one line."""
    from cbfrrt.experiments import run as run_module

    def log(opts, msg):
        if msg.startswith("wrote"):
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(run_module, "log", log)
    before = signal.getsignal(signal.SIGTERM)
    code = main([*PLAN, "--out", str(tmp_path / "o")])
    assert code == 0 and (tmp_path / "o" / "summary.json").is_file()
    assert one_line(capsys.readouterr().err) == (
        "cbfrrt: SIGTERM: the output was already complete and is kept (exit 0)")
    assert signal.getsignal(signal.SIGTERM) is before  # in-process: handlers restored

"""``cbfrrt sweep`` as processes: a bad Ray address fails within seconds, a stopped or
killed driver leaves no process and no job folder behind, stale job folders of ours (and
only ours) are removed."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from cbfrrt.experiments.bench import sweep
from tests.helpers import descendants

ROOT = Path(__file__).resolve().parents[2]
CBFRRT = [sys.executable, "-m", "cbfrrt.experiments.cli"]
ENV = {**os.environ, "MUJOCO_GL": "disable", "PYTHONPATH": str(ROOT)}
needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")


def _stat(pid: int) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name (state first), or None."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _processes() -> dict[int, list[str]]:
    return {int(d.name): f for d in Path("/proc").iterdir()
            if d.name.isdigit() and (f := _stat(int(d.name))) is not None}


def _living(pids) -> set[int]:
    return {p for p in pids if (f := _stat(p)) is not None and f[0] != "Z"}


def _session(sid: int) -> set[int]:
    """Living processes of session ``sid`` (orphans keep it when reparented)."""
    return {p for p, f in _processes().items() if int(f[3]) == sid and f[0] != "Z"}


def _wait_for(pred, timeout: float, step: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


def _job_dirs(tmp: Path) -> list[str]:
    return sorted(p.name for p in tmp.iterdir() if p.name.startswith(sweep.TMP_PREFIX))


def _kill_session(p: subprocess.Popen) -> None:
    """What is left of a test's own process group, killed (a failed test cleans up)."""
    if p.poll() is None or _session(p.pid):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)


def _lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.strip()]


# --------------------------------------------------------------------------- Ray


@needs_proc
def test_bogus_ray_address_fails_within_seconds(tmp_path):
    out = tmp_path / "sw"
    t0 = time.monotonic()
    p = subprocess.Popen(CBFRRT + ["sweep", "single-robot", "--seeds", "1", "--ray",
                                   "127.0.0.1:1", "--out", str(out), "-q"],
                         cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    try:
        _, err = p.communicate(timeout=30)
    finally:
        _kill_session(p)
    assert time.monotonic() - t0 < 20
    assert p.returncode == 2, err
    (line,) = _lines(err)
    assert line.startswith("cbfrrt: error: --ray 127.0.0.1:1") and "Traceback" not in err
    assert not out.exists()
    assert _wait_for(lambda: not _session(p.pid), 5)


def test_ray_init_that_does_not_answer_is_cut_short(tmp_path):
    """Something listens but is no Ray cluster: ray.init would wait for minutes in C++."""
    pytest.importorskip("ray")
    with socket.socket() as srv:
        srv.bind(("0.0.0.0", 0))
        srv.listen(8)
        port = srv.getsockname()[1]
        code = ("import sys; from cbfrrt.experiments.bench import sweep; "
                "sweep.RAY_CONNECT_TIMEOUT_S = 1; from cbfrrt.experiments.cli import main; "
                f"sys.exit(main(['sweep', 'single-robot', '--seeds', '1', '--ray', "
                f"'127.0.0.1:{port}', '--out', {str(tmp_path / 'sw')!r}, '-q']))")
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=ENV,
                           capture_output=True, text=True, timeout=30)
    assert time.monotonic() - t0 < 20
    assert r.returncode == 2, r.stderr
    (line,) = _lines(r.stderr)
    assert "no Ray cluster answered within 1 s" in line
    assert not (tmp_path / "sw").exists()


# --------------------------------------------------------------------------- signals


@needs_proc
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_stopped_sweep_leaves_no_process_and_no_job_folder(sig, tmp_path, request):
    """TERM/INT: the driver stops its workers, which remove their job folders. KILL of the
    driver: the workers see their pipe to it close, stop themselves (removing their folders),
    and the forkserver and the resource tracker follow them."""
    # a short TMPDIR, so that the forkserver's socket fits (see the long-TMPDIR test)
    tmp = Path(tempfile.mkdtemp(prefix="sw", dir="/tmp"))
    request.addfinalizer(lambda: shutil.rmtree(tmp, ignore_errors=True))
    p = subprocess.Popen(CBFRRT + ["sweep", "single-robot", "--seeds", "40", "--execute",
                                   "--workers", "2", "--out", str(tmp_path / "sw"), "-q"],
                         cwd=tmp_path, env={**ENV, "TMPDIR": str(tmp)},
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        assert _wait_for(lambda: _job_dirs(tmp) or p.poll() is not None, 120)
        assert p.poll() is None, p.communicate()[1]
        family = descendants(p.pid)
        assert len(family) >= 3  # the workers, the forkserver, the resource tracker
        p.send_signal(sig)
        _, err = p.communicate(timeout=30)
        assert _wait_for(lambda: not _living(family) and not _session(p.pid), 15), \
            _living(family)
    finally:
        _kill_session(p)
    if sig == signal.SIGKILL:
        assert p.returncode == -signal.SIGKILL
    else:
        assert p.returncode == 128 + sig, err
        assert _lines(err) == [f"cbfrrt: stopped by {signal.Signals(sig).name}"]
    assert _job_dirs(tmp) == []


# --------------------------------------------------------------------------- job folders


def test_job_tempdir_is_locked_while_it_lives_and_removed_after(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep.tempfile, "tempdir", str(tmp_path))
    with sweep.job_tempdir() as d:
        assert d.parent == tmp_path and d.name.startswith(sweep.TMP_PREFIX)
        (d / "trajectory.npz").write_bytes(b"x")
        assert sweep.remove_stale_job_dirs(tmp_path) == []  # its owner (we) lives
        assert d.exists()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError), sweep.job_tempdir() as d:
        raise RuntimeError("the job failed")
    assert list(tmp_path.iterdir()) == []


def _folder(root: Path, name: str, owner: bool = True) -> Path:
    d = root / name
    d.mkdir()
    (d / "trajectory.npz").write_bytes(b"x")
    if owner:
        (d / sweep.OWNER_LOCK).write_text("cbfrrt sweep job, pid 1\n")
    return d


def test_stale_job_folders_of_ours_only_are_removed(tmp_path):
    stale = _folder(tmp_path, sweep.TMP_PREFIX + "dead")
    live = _folder(tmp_path, sweep.TMP_PREFIX + "live")
    not_ours = _folder(tmp_path, sweep.TMP_PREFIX + "user", owner=False)
    other_name = _folder(tmp_path, "my-results")
    (tmp_path / (sweep.TMP_PREFIX + "file")).write_text("mine")
    (tmp_path / (sweep.TMP_PREFIX + "link")).symlink_to(stale)
    odd = _folder(tmp_path, sweep.TMP_PREFIX + "odd", owner=False)
    (odd / sweep.OWNER_LOCK).mkdir()  # not a regular file: not our lock
    fd = os.open(live / sweep.OWNER_LOCK, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # a living job holds its lock
        assert sweep.remove_stale_job_dirs(tmp_path) == [stale]
    finally:
        os.close(fd)
    assert not stale.exists()
    assert all(p.exists() for p in (live, not_ours, other_name, odd))
    assert (tmp_path / (sweep.TMP_PREFIX + "file")).read_text() == "mine"
    assert (tmp_path / (sweep.TMP_PREFIX + "link")).is_symlink()
    assert sweep.remove_stale_job_dirs(tmp_path) == [live]  # its owner is gone now
    assert sweep.remove_stale_job_dirs(tmp_path / "missing") == []


def test_sweep_runs_with_a_tmpdir_too_long_for_the_forkservers_socket(tmp_path):
    """A TMPDIR whose Unix-socket paths would pass 107 bytes: the sweep takes spawn and
    runs, instead of an internal error."""
    tmp = tmp_path / ("t" * 60) / ("m" * 60)
    tmp.mkdir(parents=True)
    r = subprocess.run(CBFRRT + ["sweep", "single-robot", "--seeds", "2", "--workers", "2",
                                 "--out", str(tmp_path / "sw"), "-q"],
                       cwd=tmp_path, env={**ENV, "TMPDIR": str(tmp)}, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "sw").is_dir()

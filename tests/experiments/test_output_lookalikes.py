"""Folders that only look like cbfrrt's are never replaced (issue 20, class 1 and the
output parts of 3, 5 and 9): user folders holding a ``summary.json`` or ``results.json``,
forged or stale markers, read-only earlier outputs, folders named like staging folders,
pictures under ``docs/outputs/``, long names, ``--report`` files checked before the work,
read-only and full file systems. Every case builds real files and compares the SHA-256 of
every one of them (and every link and folder) before and after."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MUJOCO_GL", "egl")

from cbfrrt.experiments import cli, outputs  # noqa: E402
from cbfrrt.experiments.bench import pictures, report  # noqa: E402
from cbfrrt.experiments.errors import InputError, OutputWriteError  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
RUN = ["run", "single-robot", "--plan-only", "--no-recording", "-q"]
IS_ROOT = os.geteuid() == 0


def sentinel(folder: Path) -> dict[str, str]:
    """Every entry under ``folder`` (hidden ones too): a file's SHA-256, a link's target,
    "dir" or the type of anything else."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(folder))
            st_ = os.lstat(p)
            if stat.S_ISLNK(st_.st_mode):
                out[rel] = "link:" + os.readlink(p)
            elif stat.S_ISDIR(st_.st_mode):
                out[rel] = f"dir {stat.S_IMODE(st_.st_mode):o}"
            elif stat.S_ISREG(st_.st_mode):
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            else:
                out[rel] = f"special {stat.S_IFMT(st_.st_mode):o}"
    return out


def leftovers(folder: Path) -> list[str]:
    """Staging folders, trash folders and temporary files of ours under ``folder``."""
    return sorted(p.name for p in folder.rglob("*") if outputs.STAGING_TAG in p.name
                  or p.name.endswith("-old") or p.name.endswith(".tmp"))


def one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def refused(argv, capsys, within_s: float = 10.0) -> str:
    """``cbfrrt argv`` is exit 2 with one line, before any work; returns the line."""
    capsys.readouterr()
    t0 = time.perf_counter()
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert time.perf_counter() - t0 < within_s
    return one_line(err)


def own_run(out: Path, *flags) -> None:
    assert cli.main([*RUN, "--out", str(out), *flags]) == 0


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> Path:
    """One output of ``cbfrrt run`` (:data:`RUN`), written once for the module's tests."""
    out = tmp_path_factory.mktemp("written") / "o"
    own_run(out)
    return out


def own_copy(written: Path, out: Path) -> None:
    """A byte-for-byte copy of ``written`` at ``out``: what :func:`own_run` would write."""
    shutil.copytree(written, out, symlinks=True)


# --------------------------------------------------------------------------- look-alikes


def _legacy_run(folder: Path) -> None:
    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps(
        {"scenario": "single-robot", "artifacts": {"summary": "summary.json"}}))
    (folder / "paper.tex").write_text("\\documentclass{article}")


def _legacy_sweep(folder: Path) -> None:
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({"points": []}))
    (folder / "results.md").write_text("# my results\n")
    (folder / "other.txt").write_text("mine")


def _legacy_bench(folder: Path) -> None:
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({"scenarios": [], "configs": []}))
    (folder / "results.md").write_text("# mine\n")
    (folder / "figure.png").write_bytes(b"\x89PNG\r\n\x1a\nmine")


@pytest.mark.parametrize("build,argv", [
    (_legacy_run, RUN),
    (_legacy_sweep, ["sweep", "single-robot", "--seeds", "1", "--workers", "1", "-q"]),
    (_legacy_bench, ["bench", "mpc"]),
])
def test_folder_that_looks_like_an_output_is_kept(build, argv, tmp_path, capsys):
    """The issue's three cases: a user's summary.json or results.json is not our marker."""
    folder = tmp_path / "mine"
    build(folder)
    before = sentinel(tmp_path)
    line = refused([*argv, "--out", str(folder)], capsys)
    assert "holds no cbfrrt" in line and "move or delete" in line, line
    assert sentinel(tmp_path) == before


USER_NAMES = ["summary.json", "results.json", "results.md", "plot.png", "path.npz",
              "tree.npz", "video.mp4", "recording.rrd", "jobs", outputs.MARKER, "notes.txt",
              "figure.png", "paper.tex", outputs.STAGING_LOCK]


@given(names=st.lists(st.one_of(st.sampled_from(USER_NAMES),
                                st.text("abcxyz._-", min_size=1, max_size=8)),
                      min_size=1, max_size=6, unique=True),
       content=st.sampled_from([b"", b"{}", b'{"kind": "run", "files": []}',
                                b'{"cbfrrt_output": 2, "kind": "run", "files": {}}',
                                b'{"scenario": "x", "artifacts": {}, "points": []}', b"\xff"]))
@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_user_folders_are_never_taken_for_outputs(tmp_path_factory, names, content):
    """Any set of user files, with any of these contents (a marker-shaped one included,
    whose file list does not match), is refused by every kind and left byte-identical."""
    names = [n for n in names if n not in (".", "..")]
    if not names:
        return
    base = tmp_path_factory.mktemp("user")
    folder = base / "f"
    folder.mkdir()
    for n in names:
        (folder / n).write_bytes(content + n.encode())
    before = sentinel(base)
    for kind in ("run", "bench"):
        with pytest.raises(InputError) as err:
            with outputs.atomic_output_dir(folder, kind) as od:
                od.path("summary.json").write_text("{}")
        assert "\n" not in str(err.value)
    for kind in ("sweep", "campaign"):
        with pytest.raises(InputError):
            with outputs.incremental_output_dir(folder, kind):
                pass
    assert sentinel(base) == before


def _forge(folder: Path, how: str) -> str:
    """Change a run output of ours in one way a user might; returns the expected words."""
    if how == "edited":  # same size, other bytes
        p = folder / "summary.json"
        data = bytearray(p.read_bytes())
        data[1] ^= 0x01
        p.write_bytes(bytes(data))
        return "changed since"
    if how == "symlink":
        (tmp := folder.parent / "elsewhere.json").write_text("{}")
        (folder / "summary.json").unlink()
        (folder / "summary.json").symlink_to(tmp)
        return "where cbfrrt wrote a file"
    if how == "subfolder":
        (folder / "plot.png").unlink()
        (folder / "plot.png").mkdir()
        (folder / "plot.png" / "mine.txt").write_text("x")
        return "did not write"
    if how == "added":
        (folder / "thesis.tex").write_text("x")
        return "did not write"
    if how == "old-format":
        marker = json.loads((folder / outputs.MARKER).read_text())
        (folder / outputs.MARKER).write_text(json.dumps(
            {"kind": "run", "files": sorted(marker["files"])}))
        return "lists no checksums"
    if how == "marker-link":
        (folder.parent / "m.json").write_bytes((folder / outputs.MARKER).read_bytes())
        (folder / outputs.MARKER).unlink()
        (folder / outputs.MARKER).symlink_to(folder.parent / "m.json")
        return "holds no cbfrrt run output"
    if how == "no-checksums":
        marker = json.loads((folder / outputs.MARKER).read_text())
        marker["files"] = {k: {"type": "file"} for k in marker["files"]}
        (folder / outputs.MARKER).write_text(json.dumps(marker))
        return "lists no checksums"
    raise AssertionError(how)


@pytest.mark.parametrize("how", ["edited", "symlink", "subfolder", "added", "old-format",
                                 "marker-link", "no-checksums"])
def test_output_whose_files_do_not_match_its_marker_is_kept(how, written, tmp_path, capsys):
    out = tmp_path / "o"
    own_copy(written, out)
    words = _forge(out, how)
    before = sentinel(tmp_path)
    line = refused([*RUN, "--seed", "1", "--out", str(out)], capsys)
    assert words in line, line
    assert sentinel(tmp_path) == before
    assert leftovers(tmp_path) == []


def test_own_output_with_a_file_deleted_is_still_replaced(written, tmp_path):
    out = tmp_path / "o"
    own_copy(written, out)  # a copy of an own output is recognised as one
    (out / "plot.png").unlink()
    own_run(out, "--seed", "1")
    assert json.loads((out / "summary.json").read_text())["seed"] == 1
    assert leftovers(tmp_path) == []


# --------------------------------------------------------------------------- growing kinds


def test_sweep_adds_to_its_folder_and_keeps_user_files(tmp_path, capsys):
    """Decided: a sweep folder is ours by its marker; the sweep regenerates only what the
    marker lists (jobs/, results.json, results.md) and never touches anything else."""
    out = tmp_path / "sw"
    argv = ["sweep", "single-robot", "--seeds", "1", "--workers", "1", "-q", "--out", str(out)]
    assert cli.main(argv) == 0
    (out / "notes.txt").write_text("mine")
    (out / ".notes.tmp").write_text("mine too")  # not one of our temporaries
    (out / ".results.md.cbfrrt-0123abcd.tmp").write_text("a temporary of a killed writer")
    assert cli.main(argv) == 0
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / ".notes.tmp").read_text() == "mine too"
    assert not (out / ".results.md.cbfrrt-0123abcd.tmp").exists()
    capsys.readouterr()


@pytest.mark.parametrize("name", ["jobs", "results.md"])
def test_sweep_folder_with_a_link_where_it_writes_is_kept(name, tmp_path):
    out = tmp_path / "sw"
    with outputs.incremental_output_dir(out):
        pass
    target = tmp_path / "users"
    target.mkdir()
    (target / "keep.txt").write_text("x")
    (out / name).symlink_to(target if name == "jobs" else target / "keep.txt")
    before = sentinel(tmp_path)
    with pytest.raises(InputError, match=f"holds {name} where cbfrrt writes"):
        outputs.check_destination(out, "sweep")
    assert sentinel(tmp_path) == before


def test_full_disk_leaves_no_marker_and_a_retry_works(tmp_path, monkeypatch):
    """A marker write that fails (disk full) leaves neither a marker nor the folder it
    made, so the next try is not refused."""
    out = tmp_path / "new" / "sw"

    def full(path, data, **kw):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(outputs, "write_bytes_atomic", full)
    with pytest.raises(OutputWriteError, match="No space left"):
        with outputs.incremental_output_dir(out, "campaign"):
            pass
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    with outputs.incremental_output_dir(out, "campaign"):
        pass
    assert outputs.read_marker(out)["kind"] == "campaign"


def test_marker_in_a_users_empty_folder_is_removed_on_failure(tmp_path, monkeypatch):
    out = tmp_path / "empty"
    out.mkdir()
    real_open = os.open

    def failing_open(path, flags, *a, **kw):
        # the marker opened to be locked (read_marker opens it with O_NONBLOCK)
        if str(path).endswith(outputs.MARKER) and not flags & os.O_NONBLOCK:
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(path))
        return real_open(path, flags, *a, **kw)

    monkeypatch.setattr(outputs.os, "open", failing_open)
    with pytest.raises(OutputWriteError):
        with outputs.incremental_output_dir(out):
            pass
    monkeypatch.undo()
    assert out.is_dir() and list(out.iterdir()) == []  # the user's folder, as it was


def test_atomic_write_on_a_full_file_system_keeps_the_old_file(tmpfs):
    """A real full file system: the file keeps its old bytes, no temporary is left."""
    target = tmpfs(64) / "results.json"
    target.write_text("old")
    with pytest.raises(OSError) as err:
        outputs.write_bytes_atomic(target, b"x" * (200 << 10))
    assert err.value.errno == errno.ENOSPC
    assert target.read_text() == "old"
    assert sorted(p.name for p in target.parent.iterdir()) == ["results.json"]


# --------------------------------------------------------------------------- read-only outputs


@pytest.mark.parametrize("kind", ["run", "sweep"])
def test_read_only_earlier_output_is_refused_before_work(kind, tmp_path, capsys):
    """A folder of ours made read-only (mode 555) is refused, as root too (root could
    write it: the mode, not os.access, says the user protected it), and nothing is left
    behind. Its files stay byte-identical."""
    out = tmp_path / "o"
    argv = (RUN if kind == "run" else
            ["sweep", "single-robot", "--seeds", "1", "--workers", "1", "-q"])
    assert cli.main([*argv, "--out", str(out)]) == 0
    capsys.readouterr()
    os.chmod(out, 0o555)
    try:
        before = sentinel(tmp_path)
        line = refused([*argv, "--seed" if kind == "run" else "--first-seed", "1",
                        "--out", str(out)], capsys)
        assert "read-only" in line, line
        assert sentinel(tmp_path) == before
        assert leftovers(tmp_path) == []
    finally:
        os.chmod(out, 0o755)


@pytest.mark.skipif(IS_ROOT, reason="root removes files from a 555 folder; the mode check "
                    "itself is tested above")
def test_read_only_output_is_refused_by_permissions_too(tmp_path):
    out = tmp_path / "o"
    own_run(out)
    os.chmod(out, 0o555)
    try:
        with pytest.raises(InputError, match="read-only"):
            outputs.check_destination(out, "run")
    finally:
        os.chmod(out, 0o755)


def test_fallback_publish_restores_the_earlier_output_and_leaves_no_trash(tmp_path,
                                                                          monkeypatch):
    """Without renameat2: the earlier output moves into the (locked) staging folder, never
    to a ``-old`` sibling; a failed second rename puts it back."""
    monkeypatch.setattr(outputs, "_renameat2", None)
    dest = tmp_path / "o"
    with outputs.atomic_output_dir(dest) as od:
        od.path("a.txt").write_text("one")
    before = sentinel(dest)
    real_rename = os.rename

    def rename(src, dst, *a, **kw):
        if Path(src).name == "out" and Path(dst) == dest:
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(dst))
        return real_rename(src, dst, *a, **kw)

    monkeypatch.setattr(outputs.os, "rename", rename)
    with pytest.raises(OutputWriteError):
        with outputs.atomic_output_dir(dest) as od:
            od.path("a.txt").write_text("two")
    assert sentinel(dest) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


# --------------------------------------------------------------------------- staging folders


def _fake_staging(parent: Path, lock: str) -> Path:
    """A user folder with a staging-like name (a dead pid) and a lock file of some kind."""
    folder = parent / f".o{outputs.STAGING_TAG}999999999-deadbeef"
    folder.mkdir()
    (folder / "thesis.tex").write_text("mine")
    path = folder / outputs.STAGING_LOCK
    if lock == "text":
        path.write_text("my lock\n")
    elif lock == "other-pid":
        path.write_bytes(outputs.lock_text(1, "deadbeef"))
    elif lock == "symlink":
        (parent / "real.lock").write_bytes(outputs.lock_text(999999999, "deadbeef"))
        path.symlink_to(parent / "real.lock")
    elif lock == "fifo":
        os.mkfifo(path)
    elif lock == "folder":
        path.mkdir()
    return folder


@pytest.mark.parametrize("lock", ["none", "text", "other-pid", "symlink", "fifo", "folder"])
def test_folder_named_like_staging_is_never_deleted(lock, tmp_path, capsys):
    fake = _fake_staging(tmp_path, lock)
    before = sentinel(tmp_path)
    own_run(tmp_path / "o")  # an output beside it cleans stale staging folders
    after = sentinel(tmp_path)
    assert {k: v for k, v in after.items() if k.split("/")[0] in before} == before
    line = refused([*RUN, "--out", str(fake)], capsys)
    assert "cbfrrt uses for its own files" in line


def test_staging_of_a_killed_process_is_removed_with_the_earlier_output(tmp_path):
    """Killed between the exchange and the removal: the staging folder holds the earlier
    output and its unlocked lock file; the next output beside it removes it."""
    dest = tmp_path / "o"
    root, fd = outputs.make_staging(dest)
    (root / "out" / "old.txt").write_text("the earlier output")
    os.close(fd)  # as if the process died
    assert outputs.clean_stale_staging(tmp_path) == [root]
    assert list(tmp_path.iterdir()) == []


def test_live_staging_is_kept(tmp_path):
    root, fd = outputs.make_staging(tmp_path / "o")
    try:
        assert outputs.clean_stale_staging(tmp_path) == []
        assert root.is_dir()
    finally:
        os.close(fd)
        outputs.remove_staging(root)


@given(st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="/\0"),
               min_size=1, max_size=255))
@settings(max_examples=200, deadline=None)
def test_staging_names_are_short_and_parse_back(name):
    if len(os.fsencode(name)) > outputs.NAME_MAX:
        return
    staging = outputs.staging_name(name, 4194304, "0123abcd")
    assert len(os.fsencode(staging)) <= 120
    assert outputs.staging_id(Path(staging)) == (4194304, "0123abcd")


# --------------------------------------------------------------------------- long names


@pytest.mark.parametrize("name", ["a" * 230, "é" * 127, "a" * 255])
def test_long_final_name_is_written(name, tmp_path):
    out = tmp_path / name
    own_run(out)
    assert outputs.read_marker(out)["kind"] == "run"
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("parts", [["a" * 256], ["b" * 300, "run"], ["x", "é" * 128]])
def test_too_long_name_is_refused_before_work(parts, tmp_path, capsys):
    out = tmp_path.joinpath(*parts)
    line = refused([*RUN, "--out", str(out)], capsys, within_s=5)
    assert "bytes long" in line
    assert list(tmp_path.iterdir()) == []


def test_too_long_path_is_refused_before_work(tmp_path, capsys):
    out = tmp_path.joinpath(*(["d" * 200] * 19))
    line = refused([*RUN, "--out", str(out)], capsys, within_s=5)
    assert "too long" in line
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- file systems


@pytest.fixture
def tmpfs(tmp_path):
    """A function that mounts a tmpfs of ``kib`` KiB (``ro``: read-only) in ``tmp_path``;
    skipped where mounting is not allowed (not root, or a container without it)."""
    mounted = []

    def mount(kib: int, ro: bool = False) -> Path:
        where = tmp_path / f"fs{len(mounted)}"
        where.mkdir()
        opts = f"size={kib}k" + (",ro" if ro else "")
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip()}")
        mounted.append(where)
        return where

    yield mount
    for where in reversed(mounted):
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.mark.skipif(shutil.which("mount") is None or not IS_ROOT, reason="needs root mount")
def test_read_only_file_system_is_exit_2_before_work(tmpfs, capsys):
    ro = tmpfs(1024, ro=True)
    for argv in (RUN, ["sweep", "single-robot", "--seeds", "1", "-q"], ["bench", "mpc"]):
        line = refused([*argv, "--out", str(ro / "o")], capsys, within_s=5)
        assert "read-only file system" in line, line
    line = refused(["bench", "mpc", "--report", str(ro / "r.md")], capsys, within_s=5)
    assert "read-only file system" in line


@pytest.mark.skipif(shutil.which("mount") is None or not IS_ROOT, reason="needs root mount")
def test_full_file_system_is_exit_2_before_work(tmpfs, capsys):
    """Found before any work, as every unusable destination: exit 2, nothing written (a
    disk that fills during the work is exit 1, tests/experiments/test_outputs.py)."""
    full = tmpfs(512)  # less than outputs.MIN_FREE_BYTES free
    for argv in ([*RUN, "--out", str(full / "o")],
                 ["sweep", "single-robot", "--seeds", "1", "-q", "--out", str(full / "o")],
                 ["bench", "mpc", "--report", str(full / "r.md")]):
        assert "no space left" in refused(argv, capsys, within_s=5)
    assert list(full.iterdir()) == []


def test_write_failing_with_erofs_during_the_work_is_exit_1(tmp_path, monkeypatch, capsys):
    """A file system that turns read-only during the work is a failed write (exit 1)."""
    out = tmp_path / "o"
    own_run(out)
    before = sentinel(out)

    def ro(self, name, **arrays):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self.path(name)))

    monkeypatch.setattr(outputs.OutputDir, "write_npz", ro)
    capsys.readouterr()
    assert cli.main([*RUN, "--seed", "4", "--out", str(out)]) == 1
    assert "Read-only file system" in one_line(capsys.readouterr().err)
    assert sentinel(out) == before
    assert leftovers(tmp_path) == []


# --------------------------------------------------------------------------- --report


def _args(out=None, rep=None):
    import argparse

    return argparse.Namespace(out=None if out is None else str(out),
                              report=None if rep is None else rep)


@pytest.mark.parametrize("case", ["non-utf8-name", "not-utf8", "read-only", "folder",
                                  "fifo", "link", "no-folder", "inside-out", "too-long",
                                  "empty", "not-md"])
def test_bad_report_is_refused_before_work(case, tmp_path):
    out = None
    rep = tmp_path / "r.md"
    if case == "non-utf8-name":
        rep = tmp_path / os.fsdecode(b"r\xff.md")
    elif case == "not-utf8":
        rep.write_bytes(b"# \xff\xfe\n")
    elif case == "read-only":
        rep.write_text("# mine\n")
        rep.chmod(0o444)
    elif case == "folder":
        rep.mkdir()
    elif case == "fifo":
        os.mkfifo(rep)
    elif case == "link":
        (tmp_path / "t.md").write_text("x")
        rep.symlink_to(tmp_path / "t.md")
    elif case == "no-folder":
        rep = tmp_path / "nope" / "r.md"
    elif case == "inside-out":
        out = tmp_path / "o"
        rep = out / "r.md"
    elif case == "too-long":
        rep = tmp_path / ("r" * 260 + ".md")
    elif case == "empty":
        rep = ""
    elif case == "not-md":
        rep = tmp_path / "r.txt"
    before = sentinel(tmp_path)
    with pytest.raises(InputError) as err:
        report.check_outputs(_args(out, os.fspath(rep)))
    assert "\n" not in str(err.value) and str(err.value).startswith("--report")
    assert sentinel(tmp_path) == before


def test_good_reports_pass_and_keep_the_rest_of_the_file(tmp_path):
    new = tmp_path / "new.md"
    assert report.check_report(new) == new
    mine = tmp_path / "mine.md"
    mine.write_text("# my notes\n\nkeep this\n")
    mine.chmod(0o640)
    report.update_report(mine, "cbfrrt bench mpc", "body")
    text = mine.read_text()
    assert text.startswith("# my notes\n\nkeep this\n") and "body" in text
    assert stat.S_IMODE(mine.stat().st_mode) == 0o640  # the mode is kept
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_report_of_another_owner_is_refused(tmp_path):
    tag = "<!-- written by cbfrrt campaign; regenerate, do not edit -->"
    rep = tmp_path / "c.md"
    rep.write_text("# my campaign notes\n")
    with pytest.raises(InputError, match="not a report cbfrrt wrote"):
        report.check_report(rep, owner_tag=tag)
    rep.write_text(tag + "\n\n# Safety campaign\n")
    assert report.check_report(rep, owner_tag=tag) == rep


def test_bench_with_a_bad_report_fails_before_the_bench(tmp_path, capsys):
    rep = tmp_path / os.fsdecode(b"r\xff.md")
    line = refused(["bench", "mpc", "--report", str(rep)], capsys, within_s=5)
    assert "not valid UTF-8" in line
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- pictures


def _image(colour=(200, 30, 30)):
    from PIL import Image

    return Image.new("RGB", (32, 16), colour)


def test_pictures_refuse_files_they_did_not_write(tmp_path, capsys):
    docs = tmp_path / "outputs"
    docs.mkdir()
    (docs / "mobile-plot.png").write_bytes(b"\x89PNG\r\n\x1a\nthe user's")
    (docs / "notes.md").write_text("mine")
    before = sentinel(tmp_path)
    line = refused(["bench", "pictures", "--out", str(docs)], capsys, within_s=5)
    assert "mobile-plot.png was not written by cbfrrt bench pictures" in line
    assert sentinel(tmp_path) == before


def test_pictures_replace_only_their_own_files(tmp_path):
    docs = tmp_path / "outputs"
    assert pictures.check_pictures_folder(docs) == {}
    docs.mkdir()
    known: dict = {}
    pictures.save_picture(_image(), docs / "arm-plot.png", 720, known)
    (docs / "notes.md").write_text("mine")
    known = pictures.check_pictures_folder(docs)  # ours: listed with its hash
    pictures.save_picture(_image((10, 200, 10)), docs / "arm-plot.png", 720, known)
    assert set(pictures.read_marker(docs)) == {"arm-plot.png"}
    assert (docs / "notes.md").read_text() == "mine"
    assert sorted(p.name for p in docs.iterdir()) == [pictures.MARKER, "arm-plot.png",
                                                       "notes.md"]
    # changed by hand: no longer ours
    (docs / "arm-plot.png").write_bytes(b"edited")
    with pytest.raises(InputError, match="arm-plot.png was not written"):
        pictures.check_pictures_folder(docs)
    with pytest.raises(InputError):
        pictures.save_picture(_image(), docs / "arm-plot.png", 720, known)
    assert (docs / "arm-plot.png").read_bytes() == b"edited"


@pytest.mark.parametrize("case", ["link-picture", "bad-marker", "link-folder", "file"])
def test_pictures_refuse_odd_folders(case, tmp_path):
    docs = tmp_path / "outputs"
    docs.mkdir()
    if case == "link-picture":
        (tmp_path / "mine.png").write_bytes(b"x")
        (docs / "arm-video.png").symlink_to(tmp_path / "mine.png")
    elif case == "bad-marker":
        (docs / pictures.MARKER).write_text("[]")
    elif case == "link-folder":
        docs = tmp_path / "link"
        docs.symlink_to(tmp_path / "outputs")
    else:
        docs = tmp_path / "f"
        docs.write_text("x")
    before = sentinel(tmp_path)
    with pytest.raises(InputError):
        pictures.check_pictures_folder(docs)
    assert sentinel(tmp_path) == before


def test_subprocess_lookalike_run_is_exit_2(tmp_path):
    """The same through the installed command line, as a user runs it."""
    folder = tmp_path / "paper"
    _legacy_run(folder)
    before = sentinel(tmp_path)
    r = subprocess.run([sys.executable, "-m", "cbfrrt.experiments.cli", *RUN, "--out", str(folder)],
                       cwd=tmp_path, capture_output=True, text=True, timeout=120,
                       env={**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(ROOT)})
    assert r.returncode == 2
    assert one_line(r.stderr).startswith("cbfrrt: error: --out")
    assert sentinel(tmp_path) == before

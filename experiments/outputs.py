"""Output folders: checked before any work, written to a hidden staging folder, published
atomically, and never put where they would replace something the user did not ask to lose.

The rules are the README's ("Outputs"): what ``--out`` may name (else
:class:`InputError`, exit 2, before any work), the marker :data:`MARKER` of every output,
publishing by one atomic exchange under a lock on the parent folder, stale staging
folders removed, and a failed write as :class:`OutputWriteError` (exit 1) that keeps the
earlier output.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import json
import os
import platform
import secrets
import shutil
import stat
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path

import numpy as np

from experiments.errors import InputError, OutputWriteError, check_stop

PACKAGES = ["cbfrrt", "numpy", "mujoco", "dm-control", "proxsuite", "daqp", "pin", "mink",
            "rerun-sdk", "pydantic", "matplotlib"]
KINDS = ("run", "bench", "sweep", "campaign")
GROWING = ("sweep", "campaign")  # kinds that add to their folder and delete nothing
MARKER = ".cbfrrt-output.json"
STAGING_TAG = ".cbfrrt-staging-"
_STAGING_LOCK = ".cbfrrt-staging.lock"
# errno values that mean "the output could not be written", not a bug
WRITE_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EIO}
# files a sweep writes at its top level (it also keeps jobs/<hash>.json)
SWEEP_FILES = {"jobs", "results.json", "results.md"}


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    return out


def jsonable(x):
    """``x`` with numpy scalars and arrays as Python values and non-finite floats as None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


class OutputDir:
    """A staging folder; ``path(name)`` gives a file inside it, ``artifacts`` lists them."""

    def __init__(self, staging: Path):
        self.staging = staging
        self.artifacts: dict[str, str] = {}

    def path(self, name: str) -> Path:
        self.artifacts[Path(name).stem] = name
        return self.staging / name

    def write_json(self, name: str, data: dict) -> None:
        with open(self.path(name), "w") as f:
            json.dump(jsonable(data), f, indent=2, sort_keys=False, allow_nan=False)
            f.write("\n")

    def write_npz(self, name: str, **arrays) -> None:
        with open(self.path(name), "wb") as f:
            np.savez_compressed(f, **arrays)


# --------------------------------------------------------------------------- checks


def check_destination(dest: str | os.PathLike, kind: str) -> Path:
    """``dest`` as a path if an output of ``kind`` may be written there, else InputError.

    Nothing is created or changed.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown output kind {kind!r}")
    text = os.fspath(dest)
    if "\0" in text:
        raise InputError("--out: the path contains a NUL byte")
    if not text.strip():
        raise InputError("--out: empty path")
    path = Path(text)
    absolute = Path(os.path.abspath(text))
    if path.name in ("", ".", "..") or absolute.parent == absolute:
        raise InputError(f"--out {text}: name a new folder to write to, not {text!r}")
    try:
        real = absolute.parent.resolve() / absolute.name
        cwd = Path.cwd().resolve()
    except (OSError, RuntimeError) as err:
        raise InputError(f"--out {text}: cannot resolve the path ({err})") from None
    if real == cwd or real in cwd.parents:
        raise InputError(f"--out {text}: this folder holds the current folder; "
                         "name a folder inside it instead")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        raise InputError(f"--out {text}: a part of the path is a file, not a folder") from None
    except OSError as err:
        raise InputError(f"--out {text}: {err.strerror}") from None
    if st is None:
        _check_parent(path, text)
        return path
    if stat.S_ISLNK(st.st_mode):
        raise InputError(f"--out {text}: is a symbolic link; cbfrrt does not replace links "
                         "(give another --out)")
    if not stat.S_ISDIR(st.st_mode):
        raise InputError(f"--out {text}: exists and is not a folder; cbfrrt does not "
                         "replace it (give another --out)")
    if os.path.ismount(path):
        raise InputError(f"--out {text}: is a mount point; name a folder inside it")
    reason = _why_not_replaceable(path, kind)
    if reason:
        raise InputError(f"--out {text}: {reason}")
    _check_parent(path, text)
    return path


def _check_parent(path: Path, text: str) -> None:
    """The nearest existing ancestor of ``path`` is a folder we may create entries in."""
    parent = path.parent
    while True:
        try:
            st = os.stat(parent)
            break
        except FileNotFoundError:
            if parent.parent == parent:
                break
            parent = parent.parent
        except OSError as err:
            raise InputError(f"--out {text}: {err.strerror} ({parent})") from None
    if not stat.S_ISDIR(st.st_mode):
        raise InputError(f"--out {text}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"--out {text}: cannot create files in {parent} (permission denied)")


def read_marker(folder: Path) -> dict | None:
    """The marker of a cbfrrt output folder, or None."""
    try:
        with open(folder / MARKER) as f:
            data = json.load(f)
    except (OSError, ValueError, RecursionError):
        return None
    if (not isinstance(data, dict) or data.get("kind") not in KINDS
            or not isinstance(data.get("files"), list)
            or not all(isinstance(f, str) for f in data["files"])):
        return None
    return data


def _legacy_files(folder: Path, kind: str) -> set[str] | None:
    """Files of an output written before markers existed (recognised by its index file)."""
    index = {"run": "summary.json", "bench": "results.json", "sweep": "results.json"}.get(kind)
    if index is None:
        return None
    try:
        with open(folder / index) as f:
            data = json.load(f)
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(data, dict):
        return None
    if kind == "run":
        arts = data.get("artifacts")
        if "scenario" not in data or not isinstance(arts, dict):
            return None
        return {v for v in arts.values() if isinstance(v, str)} | {"summary.json"}
    if kind == "bench":
        if "scenarios" not in data or "configs" not in data:
            return None
        plots = data.get("plots") or []
        return {"results.json", "results.md"} | {p for p in plots if isinstance(p, str)}
    return set(SWEEP_FILES) if "points" in data else None


def _why_not_replaceable(folder: Path, kind: str) -> str | None:
    try:
        entries = set(os.listdir(folder))
    except OSError as err:
        return f"cannot read the folder ({err.strerror})"
    if not entries:
        return None
    marker = read_marker(folder)
    if marker is not None:
        if marker["kind"] != kind:
            return (f"holds a cbfrrt {marker['kind']} output, not a {kind} output; "
                    "give another --out")
        files = set(marker["files"]) | {MARKER}
    else:
        files = _legacy_files(folder, kind)
        if files is None:
            return (f"is not empty and holds no cbfrrt {kind} output; cbfrrt does not "
                    "replace it (give a new or empty folder)")
    if kind in GROWING:
        return None  # it adds to its folder and deletes nothing
    extra = sorted(entries - files)
    if extra:
        shown = ", ".join(extra[:3]) + (f" and {len(extra) - 3} more" if len(extra) > 3 else "")
        return (f"holds files cbfrrt did not write ({shown}); move them or give another "
                "--out")
    return None


# --------------------------------------------------------------------------- staging


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _staging_is_stale(folder: Path) -> bool:
    lock = folder / _STAGING_LOCK
    try:
        fd = os.open(lock, os.O_RDWR)
    except FileNotFoundError:
        # no lock file: the folder is being published or removed by its owner
        try:
            pid = int(folder.name.split(STAGING_TAG, 1)[1].split("-", 1)[0])
        except (IndexError, ValueError):
            return False
        return pid != os.getpid() and not _pid_alive(pid)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False  # its process holds the lock: it is alive
    finally:
        os.close(fd)
    return True


def clean_stale_staging(parent: Path) -> list[Path]:
    """Remove the staging folders in ``parent`` whose process is gone; returns them."""
    removed = []
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return removed
    for e in entries:
        if not (e.name.startswith(".") and STAGING_TAG in e.name):
            continue
        if not e.is_dir(follow_symlinks=False):
            continue
        folder = Path(e.path)
        if _staging_is_stale(folder):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def _make_parents(parent: Path) -> list[Path]:
    """Create ``parent`` and its missing ancestors; returns those created, deepest last."""
    missing = []
    p = parent
    while not p.exists():
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    created = []
    for p in reversed(missing):
        try:
            os.mkdir(p)
            created.append(p)
        except FileExistsError:
            pass
    return created


def _remove_empty(folders: list[Path]) -> None:
    for p in reversed(folders):
        try:
            os.rmdir(p)
        except OSError:
            break


@contextmanager
def _folder_lock(folder: Path):
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2
try:
    _renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
except (AttributeError, OSError):
    _renameat2 = None


def _exchange(a: Path, b: Path) -> bool:
    """Swap ``a`` and ``b`` atomically; False where the system cannot."""
    if _renameat2 is None:
        return False
    r = _renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if r == 0:
        return True
    e = ctypes.get_errno()
    if e in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(e, os.strerror(e), str(b))


def _publish(staging: Path, dest: Path, kind: str) -> None:
    """Replace ``dest`` by ``staging`` (under the parent's lock); staging ends up removed."""
    with _folder_lock(dest.parent):
        check_destination(dest, kind)  # it may have changed since the run started
        if not os.path.lexists(dest):
            os.rename(staging, dest)
            return
        if not _exchange(staging, dest):
            trash = dest.with_name(f".{dest.name}{STAGING_TAG}{os.getpid()}-old")
            os.rename(dest, trash)
            os.rename(staging, dest)
            staging = trash
    shutil.rmtree(staging, ignore_errors=True)  # the earlier output


def write_marker(folder: Path, kind: str, files) -> None:
    with open(folder / MARKER, "w") as f:
        json.dump({"kind": kind, "files": sorted(files), "cbfrrt": versions()["cbfrrt"]},
                  f, indent=1)
        f.write("\n")


def as_write_error(err: OSError, dest: Path) -> OutputWriteError | None:
    """The user-facing error for a failed write, or None when ``err`` is something else."""
    if err.errno not in WRITE_ERRNOS:
        return None
    return OutputWriteError(f"cannot write the output {dest}: {err.strerror}; "
                            "nothing was published and any earlier output is kept")


@contextmanager
def recording_write_errors(path: Path):
    """Rerun reports a failed file write as a RuntimeError: make it an OutputWriteError."""
    try:
        yield
    except RuntimeError as err:
        msg = " ".join(str(err).split())
        if "writ" not in msg.lower() and "sink" not in msg.lower():
            raise
        raise OutputWriteError(f"cannot write {Path(path).name}: {msg}; nothing was "
                               "published and any earlier output is kept") from None


def verify_videos(folder: Path) -> None:
    """Every ``.mp4`` in ``folder`` opens and has frames (an encoder cut short by a
    file-size limit can leave a file without its index)."""
    videos = sorted(folder.glob("*.mp4"))
    if not videos:
        return
    import imageio_ffmpeg

    for v in videos:
        try:
            frames, _ = imageio_ffmpeg.count_frames_and_secs(str(v))
        except (RuntimeError, OSError) as err:
            raise OutputWriteError(f"cannot write {v.name}: the video does not open "
                                   f"({' '.join(str(err).split())[:200]}); nothing was "
                                   "published and any earlier output is kept") from None
        if frames <= 0:
            raise OutputWriteError(f"cannot write {v.name}: the video has no frames; "
                                   "nothing was published")


@contextmanager
def atomic_output_dir(dest: str | os.PathLike, kind: str = "run"):
    """Yield an :class:`OutputDir`; on normal exit publish it at ``dest``, else delete it.

    ``dest`` is checked first (:func:`check_destination`); call that before long work too,
    so that bad input fails before the work rather than after it.
    """
    dest = check_destination(dest, kind)
    created = _make_parents(dest.parent)
    clean_stale_staging(dest.parent)
    staging = dest.with_name(f".{dest.name}{STAGING_TAG}{os.getpid()}-{secrets.token_hex(4)}")
    try:
        os.mkdir(staging)
        # The lock file appears under its name only once locked, so another process never
        # finds it unlocked while this one lives (it would take the folder for stale).
        tmp_lock = staging / (_STAGING_LOCK + ".new")
        lock_fd = os.open(tmp_lock, os.O_CREAT | os.O_RDWR, 0o600)
        fcntl.flock(lock_fd, fcntl.LOCK_EX)
        os.rename(tmp_lock, staging / _STAGING_LOCK)
    except OSError as err:
        shutil.rmtree(staging, ignore_errors=True)
        _remove_empty(created)
        if err.errno in WRITE_ERRNOS:
            raise as_write_error(err, dest) from None
        raise InputError(f"--out {dest}: cannot create the output ({err.strerror})") from None
    try:
        od = OutputDir(staging)
        yield od
        check_stop()  # a stop signal whose exception was swallowed: do not publish
        verify_videos(staging)
        files = [f for f in os.listdir(staging) if f != _STAGING_LOCK]
        write_marker(staging, kind, files)
        os.unlink(staging / _STAGING_LOCK)
        _publish(staging, dest, kind)
    except BaseException as err:
        shutil.rmtree(staging, ignore_errors=True)
        _remove_empty(created)
        if isinstance(err, OSError) and (werr := as_write_error(err, dest)) is not None:
            raise werr from None
        raise
    finally:
        os.close(lock_fd)


# --------------------------------------------------------------------------- sweep folders


@contextmanager
def incremental_output_dir(dest: str | os.PathLike, kind: str = "sweep"):
    """An output folder that grows in place (a resumable sweep), held by one process at a time.

    Checked as :func:`check_destination`; created with its marker if new; locked for the
    duration (a second sweep on the same folder is an InputError). Yields the path.
    """
    dest = check_destination(dest, kind)
    created = _make_parents(dest.parent)
    try:
        os.makedirs(dest, exist_ok=True)
        if read_marker(dest) is None:
            write_marker(dest, kind, SWEEP_FILES if kind == "sweep" else [])
        fd = os.open(dest / MARKER, os.O_RDONLY)
    except OSError as err:
        _remove_empty(created)
        if (werr := as_write_error(err, dest)) is not None:
            raise werr from None
        raise InputError(f"--out {dest}: cannot create the output ({err.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(f"--out {dest}: another cbfrrt {kind} is writing to this "
                             "folder") from None
        yield dest
    except OSError as err:
        if (werr := as_write_error(err, dest)) is not None:
            raise werr from None
        raise
    finally:
        os.close(fd)


def remove_stale_temporaries(folder: Path) -> None:
    """Delete ``.NAME.XXXX.tmp`` files left by killed writers (call with the folder locked)."""
    with contextlib.suppress(OSError):
        for e in os.scandir(folder):
            if e.name.startswith(".") and e.name.endswith(".tmp") and e.is_file(
                    follow_symlinks=False):
                with contextlib.suppress(OSError):
                    os.unlink(e.path)


def write_json_atomic(path: Path, data) -> None:
    """Write JSON through a temporary file in the same folder, then rename it over ``path``."""
    write_text_atomic(path, json.dumps(jsonable(data), indent=1, allow_nan=False) + "\n")


def write_text_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "x") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise

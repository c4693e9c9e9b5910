"""Output folders: checked before any work, written to a hidden staging folder, published
atomically, and never put where they would replace something the user did not ask to lose.

The rules are docs/outputs.md's ("Output folders"): what ``--out`` may name (else
:class:`InputError`, exit 2, before any work), the marker :data:`MARKER` of every output
(its kind and every file with its size and SHA-256: only a folder whose contents match
its marker is ours), publishing by one atomic exchange under a lock on the parent
folder, staging folders recognised by their lock file only, and a failed write as
:class:`OutputWriteError` (exit 1) that keeps the earlier output.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import hashlib
import json
import os
import platform
import re
import secrets
import shutil
import stat
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path

import numpy as np

from cbfrrt.experiments.errors import InputError, OutputWriteError, check_stop

PACKAGES = ["cbfrrt", "numpy", "mujoco", "dm-control", "proxsuite", "daqp", "pin", "mink",
            "rerun-sdk", "pydantic", "matplotlib"]
KINDS = ("run", "bench", "sweep", "campaign")
GROWING = ("sweep", "campaign")  # kinds that add to their folder and delete nothing
MARKER = ".cbfrrt-output.json"
MARKER_KEY = "cbfrrt_output"  # the marker's format number is stored under this key
MARKER_FORMAT = 2
STAGING_TAG = ".cbfrrt-staging-"
STAGING_LOCK = ".cbfrrt-staging.lock"
_LOCK_MAGIC = "cbfrrt staging lock"
_TMP_TAG = ".cbfrrt-"  # in the names of our temporary files: .NAME.cbfrrt-XXXXXXXX.tmp
_TMP_RE = re.compile(r"\..*\.cbfrrt-[0-9a-f]{8}\.tmp")
# errno values that mean "the output could not be written", not a bug
WRITE_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EIO}
# what a sweep writes at its top level (it also keeps jobs/<hash>.json); regenerated
SWEEP_ENTRIES = {"jobs": {"type": "dir"}, "results.json": {"type": "file"},
                 "results.md": {"type": "file"}}
SWEEP_FILES = set(SWEEP_ENTRIES)
NAME_MAX = 255  # bytes in one file name
_PATH_MAX = 4096
_SHORT_NAME = 40  # bytes of a long output name kept in its staging folder's name
MIN_FREE_BYTES = 1 << 20  # less free space than this is a full disk (exit 2 before any work)
_MARKER_MAX_BYTES = 16 << 20
_MAX_DEPTH = 16  # folders nested deeper in an output are not ours


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in PACKAGES:
        out[p] = _version(p)
    return out


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "not installed"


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
        with open(self.path(name), "w", encoding="utf-8") as f:
            json.dump(jsonable(data), f, indent=2, sort_keys=False, allow_nan=False)
            f.write("\n")

    def write_npz(self, name: str, **arrays) -> None:
        with open(self.path(name), "wb") as f:
            np.savez_compressed(f, **arrays)


# --------------------------------------------------------------------------- checks


def check_destination(dest: str | os.PathLike, kind: str, *, check_room: bool = True,
                      locked: bool = False) -> Path:
    """``dest`` as a path if an output of ``kind`` may be written there, else InputError
    (a full disk too, unless ``check_room`` is false: publishing needs no room).

    Nothing is created or changed. An existing folder is read under a shared lock on its
    parent (``locked``: the caller holds the exclusive one), so that an output published
    meanwhile is seen whole, never half the old one and half the new.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown output kind {kind!r}")
    text = os.fspath(dest)
    path, absolute = _parse_out(text)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        raise InputError(f"--out {text}: a part of the path is a file, not a folder") from None
    except OSError as err:
        raise InputError(f"--out {text}: {err.strerror}") from None
    if st is None:
        check_parent(path, f"--out {text}", check_room)
        return path
    if stat.S_ISLNK(st.st_mode):
        raise InputError(f"--out {text}: is a symbolic link; cbfrrt does not replace links "
                         "(give another --out)")
    if not stat.S_ISDIR(st.st_mode):
        raise InputError(f"--out {text}: exists and is not a folder; cbfrrt does not "
                         "replace it (give another --out)")
    if os.path.ismount(path):
        raise InputError(f"--out {text}: is a mount point; name a folder inside it")
    check_parent(path, f"--out {text}", check_room)  # a read-only file system said first
    with _folder_lock(path.parent, shared=True, skip=locked):
        reason = _why_not_replaceable(path, kind, st)
    if reason:
        raise InputError(f"--out {text}: {reason}")
    return path


def _parse_out(text: str) -> tuple[Path, Path]:
    """``--out`` as given and absolute; InputError for a path that names no new folder."""
    if "\0" in text:
        raise InputError("--out: the path contains a NUL byte")
    if not text.strip():
        raise InputError("--out: empty path")
    check_name_encodable(text, "--out")
    path = Path(text)
    absolute = Path(os.path.abspath(text))
    if path.name in ("", ".", "..") or absolute.parent == absolute:
        raise InputError(f"--out {text}: name a new folder to write to, not {text!r}")
    if STAGING_TAG in path.name or path.name == MARKER:
        raise InputError(f"--out {text}: the name is one cbfrrt uses for its own files; "
                         "give another --out")
    check_name_lengths(absolute, f"--out {text}")
    try:
        real = absolute.parent.resolve() / absolute.name
        cwd = Path.cwd().resolve()
    except (OSError, RuntimeError) as err:
        raise InputError(f"--out {text}: cannot resolve the path ({err})") from None
    if real == cwd or real in cwd.parents:
        raise InputError(f"--out {text}: this folder holds the current folder; "
                         "name a folder inside it instead")
    return path, absolute


def check_name_encodable(text: str, what: str) -> None:
    """``text`` can be a file name (a string from the command line always can)."""
    try:
        os.fsencode(text)
    except UnicodeEncodeError:
        raise InputError(f"{what}: the path is not a valid file name "
                         f"({ascii(text)[:80]})") from None


def check_name_lengths(absolute: Path, what: str) -> None:
    """Every part of ``absolute`` fits a file name, and the path leaves room for the
    staging folder and the files inside it."""
    for part in absolute.parts[1:]:
        n = len(os.fsencode(part))
        if n > NAME_MAX:
            raise InputError(f"{what}: a name in the path is {n} bytes long, longer than "
                             f"the {NAME_MAX} a file name may have")
    if len(os.fsencode(str(absolute))) + 2 * NAME_MAX > _PATH_MAX:
        raise InputError(f"{what}: the path is too long")


def check_parent(path: Path, what: str, check_room: bool = True) -> None:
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
            raise InputError(f"{what}: {err.strerror} ({parent})") from None
    if not stat.S_ISDIR(st.st_mode):
        raise InputError(f"{what}: {parent} is not a folder")
    check_writable_folder(parent, what, check_room)


def check_writable_folder(folder: Path, what: str, check_room: bool = True) -> None:
    """Files may be created in ``folder``, else InputError (exit 2, found before any work):
    a read-only file system, no permission, or (``check_room``) a full one."""
    try:
        fs = os.statvfs(folder)
    except OSError:
        fs = None
    if fs is not None and fs.f_flag & os.ST_RDONLY:
        raise InputError(f"{what}: {folder} is on a read-only file system")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{what}: cannot create files in {folder} (permission denied)")
    if check_room and fs is not None and fs.f_blocks and fs.f_bavail * fs.f_frsize < MIN_FREE_BYTES:
        raise InputError(f"{what}: no space left on the file system of {folder} (less "
                         f"than {MIN_FREE_BYTES >> 20} MiB free); nothing was written")


def _protected(folder: Path, st: os.stat_result, kind: str) -> str | None:
    """Why cbfrrt may not change or remove ``folder`` (a protected folder), or None."""
    if not st.st_mode & stat.S_IWUSR or not os.access(folder, os.W_OK | os.X_OK):
        return (f"{folder} is read-only (mode {stat.S_IMODE(st.st_mode):o}); cbfrrt does "
                "not change a folder you protected (make it writable or give another --out)")
    if kind not in GROWING and os.geteuid() not in (0, st.st_uid):
        return f"{folder} belongs to another user; cbfrrt does not replace it"
    return None


# --------------------------------------------------------------------------- the marker


def _entry_ok(name, entry) -> bool:
    """A marker's entry: a relative path, a type, and for a file optionally its size and
    SHA-256."""
    if not isinstance(name, str) or not name or "\0" in name or name.startswith("/"):
        return False
    if any(p in ("", ".", "..") for p in name.split("/")):
        return False
    if not isinstance(entry, dict) or entry.get("type") not in ("file", "dir"):
        return False
    size, digest = entry.get("size"), entry.get("sha256")
    return ((size is None or (type(size) is int and size >= 0))
            and (digest is None or (isinstance(digest, str)
                                    and re.fullmatch(r"[0-9a-f]{64}", digest) is not None)))


def _normalise_marker(data) -> dict | None:
    """The marker's content with ``files`` as {path: entry}; None if it is not ours.

    Format 1 (a list of names, no checksums) is read for the growing kinds only."""
    if not isinstance(data, dict) or data.get("kind") not in KINDS:
        return None
    files = data.get("files")
    if data.get(MARKER_KEY) == MARKER_FORMAT and isinstance(files, dict):
        if not all(_entry_ok(k, v) for k, v in files.items()):
            return None
        return {**data, "files": files, "format": MARKER_FORMAT}
    if MARKER_KEY not in data and isinstance(files, list) and all(
            isinstance(f, str) for f in files):
        entries = {f: {"type": "dir" if f == "jobs" else "file"} for f in files}
        if not all(_entry_ok(k, v) for k, v in entries.items()):
            return None
        return {**data, "files": entries, "format": 1}
    return None


def _read_regular(path: Path, limit: int) -> bytes | None:
    """The bytes of ``path`` if it is a regular file (not a link, FIFO, device) of at
    most ``limit`` bytes, else None."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > limit:
            return None
        with os.fdopen(os.dup(fd), "rb") as f:
            return f.read(limit + 1)
    except OSError:
        return None
    finally:
        os.close(fd)


def read_marker(folder: Path) -> dict | None:
    """The marker of a cbfrrt output folder (``kind``, ``files`` as {path: entry}), or
    None if there is none or it is not one cbfrrt wrote."""
    raw = _read_regular(Path(folder) / MARKER, _MARKER_MAX_BYTES)
    if raw is None:
        return None
    try:
        data = json.loads(raw.decode("utf-8"))
    except (ValueError, RecursionError):
        return None
    return _normalise_marker(data)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _scan(folder: Path, prefix: str = "", depth: int = 0
          ) -> dict[str, tuple[str, os.stat_result, Path]]:
    """Every entry under ``folder`` (not following links): {relative path: (type, stat,
    path)} with type "file", "dir" or "other" (also a folder nested too deep to be ours);
    the top-level marker left out."""
    out = {}
    with os.scandir(folder) as it:
        entries = list(it)
    for e in entries:
        rel = prefix + e.name
        if rel == MARKER:
            continue
        st = e.stat(follow_symlinks=False)
        kind = ("dir" if stat.S_ISDIR(st.st_mode) else
                "file" if stat.S_ISREG(st.st_mode) else "other")
        if kind == "dir" and depth >= _MAX_DEPTH:
            kind = "other"
        out[rel] = (kind, st, Path(e.path))
        if kind == "dir":
            out.update(_scan(Path(e.path), rel + "/", depth + 1))
    return out


def describe(folder: Path) -> dict[str, dict]:
    """The marker's entries for what ``folder`` holds now: files with size and SHA-256."""
    out = {}
    for rel, (kind, st, path) in _scan(Path(folder)).items():
        if kind == "file":
            out[rel] = {"type": "file", "size": st.st_size, "sha256": _sha256(path)}
        elif kind == "dir":
            out[rel] = {"type": "dir"}
    return out


def write_marker(folder: Path, kind: str, files: dict | None = None, *,
                 exclusive: bool = False) -> None:
    """Write ``folder``'s marker atomically: ``files`` ({path: entry}; None: what the
    folder holds now). ``exclusive``: FileExistsError if a marker is there already."""
    if kind not in KINDS:
        raise ValueError(f"unknown output kind {kind!r}")
    entries = describe(folder) if files is None else dict(files)
    data = {MARKER_KEY: MARKER_FORMAT, "kind": kind, "cbfrrt": _version("cbfrrt"),
            "files": dict(sorted(entries.items()))}
    text = json.dumps(data, indent=1) + "\n"
    write_bytes_atomic(Path(folder) / MARKER, text.encode("utf-8"), exclusive=exclusive)


def _shown(names: list[str]) -> str:
    names = sorted(names)
    return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def _why_not_replaceable(folder: Path, kind: str, st: os.stat_result) -> str | None:
    """Why ``folder`` (an existing real folder) may not take an output of ``kind``."""
    protected = _protected(folder, st, kind)
    if protected:
        return protected
    try:
        if not os.listdir(folder):
            return None
    except OSError as err:
        return f"cannot read the folder ({err.strerror})"
    marker = read_marker(folder)
    if marker is None:
        return (f"is not empty and holds no cbfrrt {kind} output (no valid {MARKER}); "
                "cbfrrt does not replace it: give a new or empty folder (an output of an "
                "older cbfrrt, written without that file: move or delete it)")
    if marker["kind"] != kind:
        return (f"holds a cbfrrt {marker['kind']} output, not a {kind} output; "
                "give another --out")
    try:
        if kind in GROWING:
            return _growing_mismatch(folder, marker, kind)
        return _mismatch(folder, marker)
    except OSError as err:
        return f"cannot read the folder ({err.strerror})"


def _growing_mismatch(folder: Path, marker: dict, kind: str) -> str | None:
    """A growing output adds to its folder and deletes nothing; what it writes (the
    marker's entries, regenerated each time) must be what it was."""
    for name, entry in marker["files"].items():
        path = folder / name
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            continue
        is_dir = stat.S_ISDIR(st.st_mode)
        if entry["type"] == "dir" and not is_dir or entry["type"] == "file" and not (
                stat.S_ISREG(st.st_mode)):
            return (f"holds {name} where cbfrrt writes a {entry['type']}, so it is not the "
                    "output cbfrrt wrote; move it or give another --out")
        if is_dir and (why := _protected(path, st, kind)):
            return why
    return None


def _mismatch(folder: Path, marker: dict) -> str | None:
    """Why the folder's contents are not what its marker lists (files added, changed, of
    another type, unverifiable), or None when cbfrrt may replace it."""
    listed = marker["files"]
    found = _scan(folder)
    extra = [p for p in found if p not in listed]
    if extra:
        return (f"holds files cbfrrt did not write ({_shown(extra)}); move them or give "
                "another --out")
    changed = []
    for rel, (kind, st, path) in found.items():
        entry = listed[rel]
        if kind != entry["type"]:
            return (f"holds {rel} where cbfrrt wrote a {entry['type']}; move it or give "
                    "another --out")
        if kind == "dir":
            if why := _protected(path, st, "run"):
                return why
            continue
        if entry.get("sha256") is None or entry.get("size") is None:
            return (f"its {MARKER} lists no checksums (an older cbfrrt wrote it), so "
                    "cbfrrt cannot tell its files from yours: move or delete it")
        if st.st_size != entry["size"] or _sha256(path) != entry["sha256"]:
            changed.append(rel)
    if changed:
        return (f"holds files changed since cbfrrt wrote them ({_shown(changed)}); move "
                "them or give another --out")
    return None


# --------------------------------------------------------------------------- staging


def staging_name(name: str, pid: int, token: str) -> str:
    """The staging folder's name for the output ``name``: at most about 100 bytes (a long
    name is cut and completed by a hash of it)."""
    raw = os.fsencode(name)
    if len(raw) > _SHORT_NAME:
        name = os.fsdecode(raw[:_SHORT_NAME]) + "~" + hashlib.sha256(raw).hexdigest()[:12]
    return f".{name}{STAGING_TAG}{pid}-{token}"


def lock_text(pid: int, token: str) -> bytes:
    return f"{_LOCK_MAGIC} {pid} {token}\n".encode()


def staging_id(folder: Path) -> tuple[int, str] | None:
    """(pid, token) from a staging folder's name, or None."""
    m = re.fullmatch(r"([0-9]{1,10})-([0-9a-f]{8})", folder.name.rsplit(STAGING_TAG, 1)[-1])
    if not folder.name.startswith(".") or STAGING_TAG not in folder.name or m is None:
        return None
    return int(m.group(1)), m.group(2)


def _staging_is_stale(folder: Path) -> bool:
    """``folder`` is a staging folder of ours (its lock file, a regular file, says so)
    whose process is gone (the lock is free). A folder without it is never ours."""
    ident = staging_id(folder)
    if ident is None:
        return False
    lock = folder / STAGING_LOCK
    if _read_regular(lock, 256) != lock_text(*ident):
        return False
    return lock_is_free(lock)


def lock_is_free(lock: Path) -> bool:
    """Whether ``lock`` is a regular file (a link is not followed) on which no process
    holds an ``flock``: the process that made it and held it is gone."""
    try:
        fd = os.open(lock, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return False
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False  # its process holds the lock: it is alive
    finally:
        os.close(fd)
    return True


def remove_staging(folder: Path) -> bool:
    """Remove a staging folder of ours: its contents, then its lock file, then the folder;
    the lock file stays while anything else does (so it is still known as ours)."""
    with contextlib.suppress(OSError):
        for e in os.scandir(folder):
            if e.name == STAGING_LOCK:
                continue
            if e.is_dir(follow_symlinks=False):
                shutil.rmtree(e.path, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    os.unlink(e.path)
    try:
        if set(os.listdir(folder)) - {STAGING_LOCK}:
            return False
        with contextlib.suppress(FileNotFoundError):
            os.unlink(folder / STAGING_LOCK)
        os.rmdir(folder)
    except FileNotFoundError:
        pass
    except OSError:
        return False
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
        if _staging_is_stale(folder) and remove_staging(folder):
            removed.append(folder)
    return removed


def make_staging(dest: Path) -> tuple[Path, int]:
    """Create the staging folder of ``dest``, holding its lock file (locked; returns the
    descriptor) and ``out/``, the output being written."""
    token = secrets.token_hex(4)
    root = dest.with_name(staging_name(dest.name, os.getpid(), token))
    os.mkdir(root, 0o700)
    fd = -1
    try:
        # The lock file appears under its name only once locked and written, so another
        # process never finds it unlocked while this one lives (it would take it for stale).
        tmp = root / (STAGING_LOCK + ".new")
        fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_RDWR | os.O_CLOEXEC, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, lock_text(os.getpid(), token))
        os.rename(tmp, root / STAGING_LOCK)
        os.mkdir(root / "out")
    except BaseException:
        if fd >= 0:
            os.close(fd)
        shutil.rmtree(root, ignore_errors=True)
        raise
    return root, fd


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
        except OSError:
            _remove_empty(created)
            raise
    return created


def _remove_empty(folders: list[Path]) -> None:
    for p in reversed(folders):
        try:
            os.rmdir(p)
        except OSError:
            break


@contextmanager
def _folder_lock(folder: Path, shared: bool = False, skip: bool = False):
    """The lock on ``folder`` that publishing holds (exclusive) and checking of a folder
    in it (shared); a shared one that cannot be taken (no read permission) is skipped."""
    if skip:
        yield
        return
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError:
        if not shared:
            raise
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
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


def _publish(out: Path, dest: Path, kind: str) -> None:
    """Put ``out`` (inside its staging folder) at ``dest``, under the parent's lock; an
    earlier output ends up inside the staging folder, which is still locked and ours."""
    with _folder_lock(dest.parent):
        check_destination(dest, kind, check_room=False, locked=True)  # changed meanwhile?
        if not os.path.lexists(dest):
            os.rename(out, dest)
            return
        if _exchange(out, dest):
            return
        old = out.with_name("old")
        os.rename(dest, old)
        try:
            os.rename(out, dest)
        except BaseException:
            os.rename(old, dest)
            raise


def as_write_error(err: OSError, dest: Path) -> OutputWriteError | None:
    """The user-facing error for a failed write, or None when ``err`` is something else."""
    if err.errno not in WRITE_ERRNOS:
        return None
    return OutputWriteError(f"cannot write the output {dest}: {err.strerror}; "
                            "nothing was published and any earlier output is kept")


def _creation_error(err: OSError, dest: Path) -> Exception:
    """The error for an output folder that could not be created (before the work)."""
    if err.errno == errno.EROFS:
        return InputError(f"--out {dest}: is on a read-only file system")
    werr = as_write_error(err, dest)
    if werr is not None:
        return werr
    return InputError(f"--out {dest}: cannot create the output ({err.strerror})")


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
    try:
        created = _make_parents(dest.parent)
    except OSError as err:
        raise _creation_error(err, dest) from None
    clean_stale_staging(dest.parent)
    try:
        root, lock_fd = make_staging(dest)
    except OSError as err:
        _remove_empty(created)
        raise _creation_error(err, dest) from None
    published = False
    try:
        od = OutputDir(root / "out")
        yield od
        check_stop()  # a stop signal whose exception was swallowed: do not publish
        verify_videos(od.staging)
        write_marker(od.staging, kind)
        _publish(od.staging, dest, kind)
        published = True
    except OSError as err:
        if (werr := as_write_error(err, dest)) is not None:
            raise werr from None
        raise
    finally:
        remove_staging(root)  # the unpublished output, or the earlier one
        os.close(lock_fd)
        if not published:
            _remove_empty(created)


# --------------------------------------------------------------------------- sweep folders


@contextmanager
def incremental_output_dir(dest: str | os.PathLike, kind: str = "sweep"):
    """An output folder that grows in place (a resumable sweep), held by one process at a time.

    Checked as :func:`check_destination`; created with its marker if new (written
    atomically: a failed write leaves no marker, and no folder it created); locked for
    the duration (a second sweep on the same folder is an InputError). Yields the path.
    """
    dest = check_destination(dest, kind)
    fd = _open_incremental(dest, kind)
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


def _open_incremental(dest: Path, kind: str) -> int:
    """Create ``dest`` and its marker where missing; the marker opened (to lock it)."""
    made_parents: list[Path] = []
    made_dir = wrote_marker = False
    try:
        made_parents = _make_parents(dest.parent)
        try:
            os.mkdir(dest)
            made_dir = True
        except FileExistsError:
            pass
        if read_marker(dest) is None:
            with contextlib.suppress(FileExistsError):  # another process just wrote it
                write_marker(dest, kind, SWEEP_ENTRIES if kind == "sweep" else {},
                             exclusive=True)
                wrote_marker = True
        check_destination(dest, kind, check_room=False)  # another process may have written
        return os.open(dest / MARKER, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except BaseException as err:
        if wrote_marker:
            with contextlib.suppress(OSError):
                os.unlink(dest / MARKER)
        if made_dir:
            with contextlib.suppress(OSError):
                os.rmdir(dest)
        _remove_empty(made_parents)
        if isinstance(err, OSError):
            raise _creation_error(err, dest) from None
        raise


def remove_stale_temporaries(folder: Path) -> None:
    """Delete our ``.NAME.cbfrrt-XXXXXXXX.tmp`` files left by killed writers (call with the
    folder locked); other files, the user's, are never touched."""
    with contextlib.suppress(OSError):
        for e in os.scandir(folder):
            if _TMP_RE.fullmatch(e.name) and e.is_file(follow_symlinks=False):
                with contextlib.suppress(OSError):
                    os.unlink(e.path)


def _temp_name(name: str) -> str:
    """A temporary file's name beside ``name``: hidden, tagged as ours, at most about
    70 bytes (a long name is cut and completed by a hash of it)."""
    raw = os.fsencode(name)
    if len(raw) > _SHORT_NAME:
        name = os.fsdecode(raw[:_SHORT_NAME]) + "~" + hashlib.sha256(raw).hexdigest()[:12]
    return f".{name}{_TMP_TAG}{secrets.token_hex(4)}.tmp"


def write_json_atomic(path: Path, data) -> None:
    """Write JSON through a temporary file in the same folder, then rename it over ``path``."""
    write_text_atomic(path, json.dumps(jsonable(data), indent=1, allow_nan=False) + "\n")


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` as UTF-8, atomically (see :func:`write_bytes_atomic`)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(Path(path), text.encode("utf-8"))


def write_bytes_atomic(path: Path, data: bytes, *, exclusive: bool = False) -> None:
    """Write ``data`` to a temporary file beside ``path`` (flushed to disk), then rename it
    over ``path`` keeping its mode; ``exclusive``: link it instead, FileExistsError if
    ``path`` exists. A failed write leaves ``path`` as it was and no temporary file."""
    tmp = path.with_name(_temp_name(path.name))
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        mode = None
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        if exclusive:
            os.link(tmp, path)
        else:
            os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)

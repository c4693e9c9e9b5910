"""``cbfrrt sweep``: a parameter grid times the seeds, one job each, on a local pool or Ray.

``cbfrrt sweep SCENARIO --set planner.k=0.5,1,2 --set planner.sigma2=0.1,0.2 --seeds N``
expands every ``--set KEY=V1,V2,...`` into an axis (values parsed as TOML scalars; commas
inside ``[...]`` do not split; a value listed twice, ``1`` and ``1.0``, is an error) and
runs the cartesian product of the axes times the seeds ``first_seed .. first_seed + N - 1``,
at most :data:`MAX_JOBS` jobs, generated as they are submitted (:class:`Jobs`).  A job
plans one ``(scenario, parameters, seed)`` (and with ``--execute`` runs it closed loop in
MuJoCo, no video, no recording, in a temporary ``cbfrrt-sweep-*`` folder) and returns a
small flat record (:func:`run_job`).

Executors: a local :class:`concurrent.futures.ProcessPoolExecutor` (default,
``--workers`` processes, default ``os.cpu_count()``), or Ray tasks with ``--ray ADDRESS``
(``ray.init(address=ADDRESS)``) or ``--ray local`` (a local instance,
``ray.init(num_cpus=W, include_dashboard=False)``).  Ray is an optional extra
(``pip install .[ray]``); on a cluster every node needs this package installed.  An
address is probed with a TCP connect first, and ``ray.init`` gets
:data:`RAY_CONNECT_TIMEOUT_S`: a bad one is exit 2 within seconds, before any output.

Processes: a worker stopped by TERM or HUP removes its job's folder and exits; a worker
whose driver is gone, even killed with SIGKILL, reads EOF on a pipe only the driver holds
and stops itself, and with the workers the forkserver and the resource tracker go.  A
job folder carries an owner lock held by its process; the driver removes those of dead
processes (:func:`remove_stale_job_dirs`), never a folder without one.

Resume: a job is identified by the SHA-256 of its canonical description (the scenario's
name and file contents, the parameter overrides, the seed, whether it executes and the
robustness perturbation), so it is deterministic from those.  Every finished job is
written by the driver to ``DIR/jobs/<hash>.json`` (temporary file, then rename), and a
rerun of the same sweep skips the jobs whose file exists.  A job that crashed becomes a
record with an ``error`` string (never a traceback); its file is written too, but a
rerun tries it again.

Per grid point (and robustness level): success rate with its 95% Wilson interval, median
and 90th percentile of the plan time (over all seeds: a failure costs its budget), median
tree size, QP time share ``sum(qp_time) / sum(plan_time)``, and when executed the
goal-reached and collision-free rates, collision steps and the smallest clearance.
``DIR/results.json`` and ``DIR/results.md`` hold them; the table is printed.  Exit code 0,
1 when any job crashed, 2 for bad input (checked before the first job).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import itertools
import json
import math
import os
import re
import select
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from cbfrrt.experiments import families, scenario
from cbfrrt.experiments.bench.report import fmt, machine_info, md_table
from cbfrrt.experiments.errors import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_SIGNAL_BASE,
    InputError,
)
from cbfrrt.experiments.outputs import (
    incremental_output_dir,
    lock_is_free,
    remove_stale_temporaries,
    write_json_atomic,
    write_text_atomic,
)
from cbfrrt.experiments.stats import wilson_interval

RECORD_KEYS = ("success", "plan_time_s", "tree_nodes", "qp_solves", "qp_time_s", "path_length",
               "min_barrier")
EXEC_KEYS = ("min_clearance_m", "collisions", "reached_goal")
JOB_VERSION = 1  # bump when a record's meaning changes: old job files are then ignored


# --------------------------------------------------------------------------- the grid


def split_values(text: str) -> list[str]:
    """Split ``"0.5,1,[1, 2]"`` at the commas outside brackets and quotes."""
    parts, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def parse_axes(items: list[str] | None) -> list[tuple[str, list]]:
    """``["planner.k=0.5,1,2", ...]`` -> ``[("planner.k", [0.5, 1, 2]), ...]`` (file order).

    A value listed twice (equal once parsed: ``1`` and ``1.0``) is an error: two grid rows
    would be the same point and pool each other's jobs."""
    axes: dict[str, list] = {}
    for item in items or []:
        if "=" not in item:
            raise InputError(f"--set {item!r}: expected KEY=VALUE[,VALUE...]")
        key, value = item.split("=", 1)
        key = key.strip()
        if not key:
            raise InputError(f"--set {item!r}: empty key")
        texts = split_values(value)
        values = [scenario.parse_value(v, f"--set {key}") for v in texts]
        if any(v == "" for v in values):
            raise InputError(f"--set {item!r}: empty value")
        if key in axes:
            raise InputError(f"--set {key} given twice")
        _check_distinct(key, texts, values)
        axes[key] = values
    return list(axes.items())


def _check_distinct(key: str, texts: list[str], values: list) -> None:
    for j, b in enumerate(values):
        for i in range(j):
            if not same_value(values[i], b):
                continue
            what = (f"{texts[j]!r} is listed twice" if texts[i] == texts[j] else
                    f"{texts[i]!r} and {texts[j]!r} are the same value")
            raise InputError(f"--set {key}: {what}; list each grid value once")


def same_value(a, b) -> bool:
    """Equal as parsed TOML values: ``1`` is ``1.0``, ``nan`` is ``nan``, ``true`` is not ``1``."""
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return a == b or (a != a and b != b)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(map(same_value, a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_value(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def expand_grid(axes: list[tuple[str, list]]) -> list[dict]:
    """Cartesian product of the axes, the last axis varying fastest; ``[{}]`` without axes."""
    keys = [k for k, _ in axes]
    return [dict(zip(keys, combo, strict=True))
            for combo in itertools.product(*(vals for _, vals in axes))]


def _canon(x) -> str:
    return json.dumps(x, sort_keys=True, separators=(",", ":"), allow_nan=True)


def scenario_identity(name: str) -> dict:
    """Name, resolved path and SHA-256 of the scenario file (edits make new jobs)."""
    path = scenario.resolve(name)
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as err:
        raise InputError(f"{path}: cannot read: {err}") from None
    return {"name": name, "path": str(path.resolve()), "sha256": digest}


def job_key(spec: dict) -> str:
    ident = {"v": JOB_VERSION, "scenario": spec["scenario"]["sha256"],
             "scenario_name": Path(spec["scenario"]["path"]).stem,
             "overrides": spec["overrides"], "seed": spec["seed"],
             "execute": spec["execute"], "perturbation": spec.get("perturbation")}
    return hashlib.sha256(_canon(ident).encode()).hexdigest()[:24]


# --------------------------------------------------------------------------- one job


def _err_line(err: BaseException) -> str:
    msg = " ".join(str(err).split())
    return f"{type(err).__name__}: {msg}" if msg else type(err).__name__


def run_job(spec: dict) -> dict:
    """Plan (and execute) one job; never raises: a crash is a record with ``error``."""
    t0 = time.perf_counter()
    rec = {"key": spec["key"], "seed": spec["seed"], "params": spec["params"],
           "level": spec.get("level"), "executed": False, "error": None}
    try:
        rec.update(_job_body(spec))
    except BaseException as err:  # noqa: BLE001 - a crash is data, not a traceback
        if isinstance(err, KeyboardInterrupt):
            raise
        rec["error"] = _err_line(err)
        rec["success"] = False
    rec["wall_time_s"] = time.perf_counter() - t0
    rec["worker_pid"] = os.getpid()
    return rec


def _job_body(spec: dict) -> dict:
    from cbfrrt.experiments.families.base import RunOptions

    scn = scenario.load(spec["scenario"]["path"], spec["overrides"])
    seed = int(spec["seed"])
    family = families.family_for(scn)
    opts = RunOptions(seed=seed, plan_only=False, video=False, recording=False, quiet=True)
    plan = family.plan(scn, seed, opts)
    figures = family.plan_figures(plan)
    ok = bool(figures["success"])
    out = {
        "success": ok,
        "plan_success": ok,
        "plan_time_s": figures["plan_time_s"],
        **{k: int(figures[k]) for k in ("tree_nodes", "qp_solves")},
        "qp_time_s": figures["qp_time_s"],
        "qp_infeasible": int(figures["qp_infeasible"]),
        **{k: figures[k] for k in ("path_length", "min_barrier", "stop_reasons")},
    }
    if spec["execute"] and family.executable(plan):
        ex = _execute(family, plan, opts, spec.get("perturbation"))
        out.update(ex)
        out["executed"] = True
        out["success"] = bool(ok and ex["reached_goal"] and ex["collisions"] == 0
                              and not ex["robot_collisions"] and not ex["unstable"])
    return out


def _execute(family, plan, opts, perturbation: dict | None) -> dict:
    """Execute one plan (no video, no recording), with the robustness level if any."""
    from cbfrrt.experiments.bench.robustness import Perturbation
    from cbfrrt.experiments.errors import RunFailed
    from cbfrrt.experiments.outputs import OutputDir

    level = Perturbation(perturbation, opts.seed) if perturbation else None
    with job_tempdir() as tmp:
        try:
            s = family.execute(plan, OutputDir(tmp), opts, level)["summary"]
        except RunFailed as err:  # an arm's simulation that MuJoCo reported unstable
            s = {"reached_goal": False, "collisions": 0, "unstable": str(err)}
    mpc = s.get("mpc") or {}
    return {
        "mpc_infeasible": int(mpc.get("infeasible") or 0),
        "mpc_fallbacks": int(mpc.get("fallbacks") or 0),
        "reached_goal": bool(s["reached_goal"]),
        "collisions": int(s["collisions"]),
        "robot_collisions": int(s.get("robot_collisions") or 0),
        "min_clearance_m": s.get("min_clearance_m"),
        "min_robot_clearance_m": s.get("min_robot_clearance_m"),
        "clearance_measure": _measure(s),
        "sim_time_s": s.get("sim_time_s"),
        "unstable": s.get("unstable"),
        "replans": _replans(s),
    }


def _replans(summary: dict) -> int:
    """How many replans a run made: the mobile summary lists them (``replans``), the
    arm's counts them (``replans``, its events under ``replan_events``)."""
    r = summary.get("replans") or 0
    return int(r) if isinstance(r, int) else len(r)


def _measure(summary: dict) -> str | None:
    """What a run summary's ``min_clearance_m`` is, in its own words (``None``: unsaid)."""
    m = summary.get("clearance_measure")
    m = m.get("min_clearance_m") if isinstance(m, dict) else m
    return m if isinstance(m, str) else None


# --------------------------------------------------------------------------- temporary folders


TMP_PREFIX = "cbfrrt-sweep-"  # a job's folder in tempfile.gettempdir()
OWNER_LOCK = ".cbfrrt-sweep-owner.lock"  # inside it, locked by the job's process while it lives
_LIVE_TMP: list[Path] = []  # this process's job folders, removed when it is stopped
_STOP = {"busy": 0, "pending": 0}  # a stop signal deferred while a folder is made or removed


@contextlib.contextmanager
def job_tempdir():
    """A temporary folder for one job, removed when the job ends or its worker is stopped
    (:func:`_on_stop`); its owner lock tells a later sweep whether its process is gone."""
    with _stop_deferred():
        path = Path(tempfile.mkdtemp(prefix=TMP_PREFIX))
        _LIVE_TMP.append(path)
        try:
            fd = _take_ownership(path)
        except BaseException:
            _drop_tempdir(path)
            raise
    try:
        yield path
    finally:
        with _stop_deferred():
            _drop_tempdir(path)
            os.close(fd)


def _take_ownership(path: Path) -> int:
    """Lock the owner file (it appears under its name only once locked)."""
    tmp = path / (OWNER_LOCK + ".new")
    fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, f"cbfrrt sweep job, pid {os.getpid()}\n".encode())
        os.rename(tmp, path / OWNER_LOCK)
    except BaseException:
        os.close(fd)
        raise
    return fd


def _drop_tempdir(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
    with contextlib.suppress(ValueError):
        _LIVE_TMP.remove(path)


@contextlib.contextmanager
def _stop_deferred():
    """TERM/HUP wait until a job folder is made (and registered) or removed."""
    _STOP["busy"] += 1
    try:
        yield
    finally:
        _STOP["busy"] -= 1
        if not _STOP["busy"] and _STOP["pending"]:
            _exit_now(_STOP["pending"])


def _on_stop(signum, frame) -> None:
    """A worker's TERM/HUP handler: remove its job folders and exit at once."""
    if _STOP["busy"]:
        _STOP["pending"] = signum
        return
    _exit_now(signum)


def _exit_now(signum: int) -> None:
    for path in list(_LIVE_TMP):
        shutil.rmtree(path, ignore_errors=True)
    os._exit(128 + signum)


def remove_stale_job_dirs(root: str | os.PathLike | None = None) -> list[Path]:
    """Remove the job folders in ``root`` (default: the temporary folder) whose process is
    gone: ours (an owner lock file inside, this user's) and unlocked. Returns them."""
    root = Path(root if root is not None else tempfile.gettempdir())
    try:
        entries = list(os.scandir(root))
    except OSError:
        return []
    removed = []
    for e in entries:
        if e.name.startswith(TMP_PREFIX) and _owner_gone(e):
            shutil.rmtree(e.path, ignore_errors=True)
            removed.append(Path(e.path))
    return removed


def _owner_gone(entry: os.DirEntry) -> bool:
    try:
        if not entry.is_dir(follow_symlinks=False):
            return False
        if entry.stat(follow_symlinks=False).st_uid != os.getuid():
            return False
    except OSError:
        return False
    return lock_is_free(Path(entry.path) / OWNER_LOCK)  # no owner lock: not ours


# --------------------------------------------------------------------------- job files


_NUMBER = (int, float)
# the fields summarize() reads, with their types (None allowed where a run may lack them)
_RECORD_TYPES = {"success": (bool,), "plan_success": (bool,), "plan_time_s": _NUMBER,
                 "tree_nodes": (int,), "qp_solves": (int,), "qp_time_s": _NUMBER}
_OPTIONAL_TYPES = {"path_length": _NUMBER, "min_barrier": _NUMBER}
_EXEC_TYPES = {"reached_goal": (bool,), "collisions": (int,)}


def valid_record(rec) -> bool:
    """A finished job's record has every field the statistics read, of the right type."""
    if not isinstance(rec, dict) or rec.get("error"):
        return False
    checks = [(k, t, False) for k, t in _RECORD_TYPES.items()]
    checks += [(k, t, True) for k, t in _OPTIONAL_TYPES.items()]
    if rec.get("executed"):
        checks += [(k, t, False) for k, t in _EXEC_TYPES.items()]
        checks += [("min_clearance_m", _NUMBER, True), ("robot_collisions", (int,), True)]
    for key, types, optional in checks:
        v = rec.get(key)
        if v is None and optional:
            continue
        if isinstance(v, bool) and bool not in types:
            return False
        if not isinstance(v, types):
            return False
    return True


def load_finished(jobs_dir: Path, key: str) -> dict | None:
    """The stored record of a finished job, or ``None`` (missing, unreadable, crashed or
    incomplete: such a job runs again)."""
    f = jobs_dir / f"{key}.json"
    try:
        rec = json.loads(f.read_text())
    except (OSError, ValueError, RecursionError):
        return None
    if not valid_record(rec) or rec.get("key") != key:
        return None
    return rec


# --------------------------------------------------------------------------- executors


def run_local(specs: Iterable[dict], workers: int, on_done) -> None:
    """Run the jobs on a process pool, at most ``2 * workers`` submitted at a time (the
    jobs are generated as they are submitted); every record goes to ``on_done``."""
    from concurrent.futures import ProcessPoolExecutor

    ctx = _mp_context()
    # The workers hold the read end, only this process the write end: when it is gone
    # (even killed with SIGKILL) they read EOF and stop (_watch_driver).
    alive_r, alive_w = ctx.Pipe(duplex=False)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                               initargs=(alive_r,))
    try:
        drain(pool, iter(specs), 2 * workers, on_done)
    except BaseException:  # a signal: drop the queued jobs (finished ones are on disk)
        pool.shutdown(wait=False, cancel_futures=True)
        _stop_workers()
        remove_stale_job_dirs()  # those of workers that had to be killed
        raise
    finally:
        alive_r.close()
    pool.shutdown()
    alive_w.close()


def _mp_context():
    import multiprocessing as mp

    methods = mp.get_all_start_methods()
    # The forkserver listens on a Unix socket under TMPDIR; its path has at most 107 bytes
    # (Linux), so a long TMPDIR takes spawn (pipes only) instead of failing.
    address = os.path.join(tempfile.gettempdir(), "pymp-12345678", "listener-12345678")
    fits = len(os.fsencode(address)) <= 100
    ctx = mp.get_context("forkserver" if "forkserver" in methods and fits else "spawn")
    if ctx.get_start_method() == "forkserver":
        ctx.set_forkserver_preload(["cbfrrt.experiments.bench.sweep", "cbfrrt.experiments.mobile.plan",
                                    "cbfrrt.experiments.mobile.execute"])
    return ctx


def drain(pool, specs: Iterator[dict], window: int, on_done) -> None:
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    pending: dict = {}

    def fill():
        while len(pending) < window:
            spec = next(specs, None)
            if spec is None:
                return
            try:
                pending[pool.submit(run_job, spec)] = spec
            except BrokenProcessPool as err:  # a worker died: the rest cannot run
                on_done(_crash_record(spec, err))

    fill()
    while pending:
        done, _ = wait(pending, return_when=FIRST_COMPLETED)
        for fut in done:
            spec = pending.pop(fut)
            try:
                rec = fut.result()
            except Exception as err:  # a worker died (killed, out of memory)
                rec = _crash_record(spec, err)
            on_done(rec)
        fill()


def _worker_init(alive=None) -> None:
    """Workers leave Ctrl-C to the driver (which stops them); TERM and HUP remove the
    running job's folder and exit; a worker stops itself when its driver is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_stop)
    signal.signal(signal.SIGHUP, _on_stop)
    _die_with_parent()
    if alive is not None:
        threading.Thread(target=_watch_driver, args=(alive,), daemon=True,
                         name="cbfrrt-driver-watch").start()


def _die_with_parent() -> None:
    """Linux: SIGTERM when the parent (the forkserver, or the driver under spawn) dies."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))


PR_SET_PDEATHSIG = 1
STOP_GRACE_S = 3.0  # a worker stuck in native code this long is ended from its watch thread


def _watch_driver(alive) -> None:
    """Block on the driver's pipe; at EOF (the driver is gone) stop this worker as TERM
    does, from this thread if the main one cannot take the signal in time."""
    with contextlib.suppress(EOFError, OSError):
        while True:
            alive.recv_bytes()  # the driver never writes: this returns only at EOF
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(STOP_GRACE_S)
    _exit_now(signal.SIGTERM)


def _stop_workers(timeout: float = 5.0) -> None:
    """Terminate this process's worker processes (running jobs are lost, not recorded)."""
    import multiprocessing as mp

    children = mp.active_children()
    for p in children:
        p.terminate()
    deadline = time.monotonic() + timeout
    for p in children:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)


# --------------------------------------------------------------------------- Ray


RAY_PROBE_TIMEOUT_S = 3.0  # a TCP connect to the address, before ray.init
RAY_CONNECT_TIMEOUT_S = 20.0  # ray.init(address=...) past this: exit 2 (it waits in C++)
_RAY_FORMS = "HOST:PORT, ray://HOST:PORT, auto or local"


def run_ray(specs: Iterable[dict], address: str, workers: int | None, on_done) -> None:
    """Run the jobs as Ray tasks, at most twice the cluster's CPUs submitted at a time."""
    with ray_session(address, workers):
        import ray

        task = ray.remote(num_cpus=1, max_retries=0)(run_job)
        window = 2 * (workers or max(1, int(ray.cluster_resources().get("CPU", 1))))
        specs = iter(specs)
        pending = {task.remote(s): s for s in itertools.islice(specs, window)}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                spec = pending.pop(ref)
                try:
                    rec = ray.get(ref)
                except Exception as err:  # the task's worker died
                    rec = _crash_record(spec, err)
                on_done(rec)
            for s in itertools.islice(specs, window - len(pending)):
                pending[task.remote(s)] = s


@contextlib.contextmanager
def ray_session(address: str | None, workers: int | None):
    """Ray connected (or a local instance started) for the block, then shut down; one
    already initialised is used as it is. A bad address is exit 2 within seconds."""
    if address is None:
        yield
        return
    if not address.strip():
        raise InputError(f"--ray {address!r}: expected {_RAY_FORMS}")
    try:
        import ray
    except ImportError:
        raise InputError("--ray needs Ray: pip install 'cbfrrt[ray]'") from None
    target = None if address == "local" else _ray_target(address)
    if ray.is_initialized():
        yield
        return
    _start_ray(ray, address, target, workers)
    try:
        yield
    finally:
        ray.shutdown()


def _start_ray(ray, address: str, target: tuple[str, int] | None, workers: int | None) -> None:
    if address == "local":
        import logging

        # the local instance's one-line notice that token authentication is on
        logging.getLogger("ray._private.authentication.authentication_token_setup"
                          ).setLevel(logging.ERROR)
        try:
            ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False,
                     log_to_driver=False, configure_logging=False)
        except Exception as err:
            raise InputError(f"--ray local: Ray could not start: {_err_line(err)}") from None
        return
    if target is not None:
        _probe(address, *target)
    with _RayConnectGuard(address, RAY_CONNECT_TIMEOUT_S):
        try:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
        except Exception as err:
            raise InputError(f"--ray {address}: Ray could not connect: {_err_line(err)}"
                             ) from None


def _ray_target(address: str) -> tuple[str, int] | None:
    """The ``(host, port)`` Ray will connect to (``None``: ``auto`` with nothing to find)."""
    text = address.strip()
    if not text or any(c.isspace() for c in text):
        raise InputError(f"--ray {address!r}: expected {_RAY_FORMS}")
    if text.startswith("ray://"):
        hostport = text.removeprefix("ray://")
    else:
        try:
            from ray._private.services import canonicalize_bootstrap_address

            hostport = canonicalize_bootstrap_address(text)  # "auto", localhost -> node IP
        except ValueError:
            raise InputError(f"--ray {address!r}: expected {_RAY_FORMS}") from None
        except Exception:  # noqa: BLE001 - Ray's private API changed: the address as typed
            hostport = None if text == "auto" else text
    if hostport is None:
        return None
    host, sep, port = hostport.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")
    if not (sep and host and port.isdigit() and 0 < int(port) < 65536):
        raise InputError(f"--ray {address!r}: expected {_RAY_FORMS}")
    return host, int(port)


def _probe(address: str, host: str, port: int) -> None:
    """A plain TCP connect: a closed port or unknown host fails here, not in ray.init."""
    try:
        with socket.create_connection((host, port), timeout=RAY_PROBE_TIMEOUT_S):
            pass
    except OSError as err:
        why = err.strerror or str(err) or type(err).__name__
        raise InputError(f"--ray {address}: nothing answers at {host}:{port} ({why})") from None


class _RayConnectGuard:
    """While ``ray.init`` connects: Ray's log lines go to a file, and a watch thread ends the
    process with one line if no cluster answers in time (exit 2), or on INT/TERM/HUP
    (128 + N): ``ray.init`` waits in native code, where no Python signal handler runs."""

    STOP = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self, address: str, deadline_s: float):
        self.address, self.deadline_s = address, deadline_s

    def __enter__(self):
        sys.stderr.flush()
        self.log = tempfile.TemporaryFile()
        self.saved = os.dup(2)
        os.dup2(self.log.fileno(), 2)
        self.r, self.w = os.pipe()
        os.set_blocking(self.w, False)
        try:
            self.old_wakeup = signal.set_wakeup_fd(self.w, warn_on_full_buffer=False)
        except ValueError:  # not the main thread: no signal watch
            self.old_wakeup = None
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._watch, daemon=True,
                                       name="cbfrrt-ray-connect")
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.done.set()
        if self.old_wakeup is not None:
            signal.set_wakeup_fd(self.old_wakeup)
        self.thread.join()
        self._restore()
        os.close(self.saved)
        os.close(self.r)
        os.close(self.w)
        self.log.close()

    def _restore(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            sys.stderr.flush()
        os.dup2(self.saved, 2)

    def _watch(self) -> None:
        end = time.monotonic() + self.deadline_s
        while not self.done.is_set():
            left = end - time.monotonic()
            if left <= 0:
                self._abandon(EXIT_BAD_INPUT, f"cbfrrt: error: --ray {self.address}: no Ray "
                              f"cluster answered within {self.deadline_s:g} s{self._ray_said()}")
            ready, _, _ = select.select([self.r], [], [], min(left, 0.1))
            sigs = [n for n in (os.read(self.r, 64) if ready else b"") if n in self.STOP]
            if sigs and not self.done.wait(1.0):
                self._abandon(EXIT_SIGNAL_BASE + sigs[0],
                              f"cbfrrt: stopped by {signal.Signals(sigs[0]).name}")

    def _ray_said(self) -> str:
        """Ray's last log line, without its time stamp and source file."""
        try:
            text = os.pread(self.log.fileno(), 1 << 16, 0).decode("utf-8", "replace")
        except OSError:
            return ""
        lines = [ln for ln in text.splitlines() if ln.strip()]
        if not lines:
            return ""
        last = re.sub(r"^\[[^\]]*\]\s*\S+:\d+:\s*", "", lines[-1]).strip()
        return f" (Ray: {last[:200]})"

    def _abandon(self, code: int, line: str) -> None:
        self._restore()
        os.write(2, (line + "\n").encode("utf-8", "replace"))
        os._exit(code)


def _crash_record(spec: dict, err: BaseException) -> dict:
    return {"key": spec["key"], "seed": spec["seed"], "params": spec["params"],
            "level": spec.get("level"), "executed": False, "success": False,
            "error": "worker died: " + _err_line(err)}


# --------------------------------------------------------------------------- statistics


def _median(xs):
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if len(xs) else None


MAX_LISTED = 20  # failed runs listed by seed in a summary
# what min_clearance_m is in a record without "clearance_measure" (written before the
# summaries named it): MuJoCo's 3-D distance, for mobile robots as for arms
LEGACY_MEASURE = "3-D signed distance (m): MuJoCo's mj_geomDistance (a record of a version " \
                 "that did not name its measure)"


def _why(r: dict) -> str:
    """Why a finished run is not a success, in a word."""
    if not r.get("plan_success"):
        return "no plan"
    if r.get("unstable"):
        return "unstable"
    if r.get("collisions") or r.get("robot_collisions"):
        return "contact"
    return "missed goal"


def summarize(records: list[dict]) -> dict:
    """Statistics of one grid point (crashed jobs counted apart, not in the rates)."""
    done = [r for r in records if valid_record(r)]
    n = len(done)
    k = sum(bool(r["success"]) for r in done)
    lo, hi = wilson_interval(k, n)
    times = np.array([r["plan_time_s"] for r in done], float)
    total = float(times.sum())
    out = {
        "n": n,
        "errors": len(records) - n,
        "successes": k,
        "success_rate": k / n if n else None,
        "success_ci95": [lo, hi],
        "plan_success_rate": (sum(bool(r["plan_success"]) for r in done) / n) if n else None,
        "plan_time_median_s": _median(times),
        "plan_time_p90_s": float(np.percentile(times, 90)) if n else None,
        "tree_nodes_median": _median([r["tree_nodes"] for r in done]),
        "qp_solves_median": _median([r["qp_solves"] for r in done]),
        "qp_time_share": sum(r["qp_time_s"] for r in done) / total if total > 0 else None,
        "path_length_median": _median([r["path_length"] for r in done
                                       if r.get("path_length") is not None]),
    }
    ex = [r for r in done if r.get("executed")]
    if ex:
        m = len(ex)
        reached = sum(bool(r["reached_goal"]) for r in ex)
        free = sum(r["collisions"] == 0 and not r.get("robot_collisions") for r in ex)
        clear = [r["min_clearance_m"] for r in ex if r.get("min_clearance_m") is not None]
        robot_clear = [r["min_robot_clearance_m"] for r in ex
                       if r.get("min_robot_clearance_m") is not None]
        out.update({
            "executed": m,
            "reached_goal_rate": reached / m,
            "reached_goal_ci95": list(wilson_interval(reached, m)),
            "collision_free_rate": free / m,
            "collision_free_ci95": list(wilson_interval(free, m)),
            "runs_with_collision": m - free,
            "collision_steps_total": int(sum(r["collisions"] for r in ex)),
            "min_clearance_m": min(clear) if clear else None,
            "min_clearance_median_m": _median(clear),
            "clearance_measures": sorted({r["clearance_measure"]
                                          if isinstance(r.get("clearance_measure"), str)
                                          else LEGACY_MEASURE for r in ex}),
            "min_robot_clearance_m": min(robot_clear) if robot_clear else None,
            "unstable": sum(bool(r.get("unstable")) for r in ex),
            "mpc_infeasible_steps": int(sum(r.get("mpc_infeasible") or 0 for r in ex)),
            "mpc_fallbacks": int(sum(r.get("mpc_fallbacks") or 0 for r in ex)),
            "runs_with_mpc_infeasible": sum(bool(r.get("mpc_infeasible")) for r in ex),
            "runs_with_replans": sum(bool(r.get("replans")) for r in ex),
        })
    out["failures"] = [{"seed": r.get("seed"), "why": _why(r)}
                       for r in done if not r["success"]][:MAX_LISTED]
    out["job_wall_time_s"] = float(sum(r.get("wall_time_s") or 0.0 for r in done))
    return out


# --------------------------------------------------------------------------- report


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def format_table(results: dict) -> str:
    keys = results["axes"]
    robust = results.get("robustness") is not None
    executed = any("executed" in p["summary"] for p in results["points"])
    head = ([*keys] + (["level"] if robust else [])
            + ["n", "success", "95% CI", "median plan [s]", "p90 plan [s]", "median nodes",
               "QP time share"])
    if executed:
        head += ["reached", "collision-free", "runs with collision", "collision steps",
                 "min clearance [m]"]
    head += ["errors"]
    rows = []
    for p in results["points"]:
        s = p["summary"]
        lo, hi = s["success_ci95"]
        row = [_canon(p["params"][k]) for k in keys] + ([p["level"]] if robust else [])
        row += [str(s["n"]),
                f"{s['successes']}/{s['n']} ({_pct(s['success_rate'])})",
                f"[{_pct(lo)}, {_pct(hi)}]",
                fmt(s["plan_time_median_s"], ".3f"), fmt(s["plan_time_p90_s"], ".3f"),
                fmt(s["tree_nodes_median"], ".0f"), fmt(s["qp_time_share"], ".1%")]
        if executed:
            row += [_pct(s.get("reached_goal_rate")), _pct(s.get("collision_free_rate")),
                    str(s.get("runs_with_collision", "-")),
                    str(s.get("collision_steps_total", "-")),
                    fmt(s.get("min_clearance_m"), ".3f")]
        row += [str(s["errors"])]
        rows.append(row)
    return md_table(head, rows)


def format_report(results: dict) -> str:
    m = results["machine"]
    seeds = results["seeds"]
    run = results["run"]
    lines = [
        f"# cbfrrt sweep: {results['scenario']['name']}",
        "",
        f"- seeds {seeds['first']}..{seeds['first'] + seeds['count'] - 1} per grid point; "
        + ("planned and executed in MuJoCo" if results["execute"] else "plan only"),
        "- grid: " + (", ".join(f"{k} in {_canon(v)}" for k, v in results["grid"].items())
                        or "none") + (f"; fixed: {_canon(results['fixed'])}"
                                      if results["fixed"] else ""),
        f"- jobs: {run['jobs']} ({run['ran']} ran, {run['skipped']} resumed from jobs/, "
        f"{run['errors']} crashed) on {run['executor']}, wall time {run['wall_time_s']:.1f} s",
        f"- CPU: {m['cpu_model']}, {m['cpu_count']} cores ({m['cpu_usable']} usable); "
        f"{m['platform']}",
        "- success = planned (and, executed, reached every goal without a collision); plan "
        "times over all seeds, p90 by linear interpolation; QP time share = "
        "sum(qp_time) / sum(plan_time); crashed jobs are counted under errors only",
    ]
    measures = sorted({m for p in results["points"]
                       for m in p["summary"].get("clearance_measures") or []})
    if measures:
        lines.append("- min clearance [m]: " + "; ".join(measures))
    if results.get("robustness") is not None:
        from cbfrrt.experiments.bench.robustness import DESCRIPTION

        lines.append(f"- robustness levels (one perturbation each, unknown to the planner): "
                     f"{DESCRIPTION}")
    lines += ["", format_table(results), ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- command


MAX_JOBS = 100_000  # jobs in one sweep: the driver keeps every record for the statistics


def check_size(points: int, levels: int, seeds: int) -> None:
    """A sweep of at most :data:`MAX_JOBS` jobs (checked before the grid is expanded)."""
    n = points * levels * seeds
    if n > MAX_JOBS:
        raise InputError(f"--seeds {seeds}: {n:,} jobs ({points} grid points x {levels} levels "
                         f"x {seeds} seeds), more than the {MAX_JOBS:,} a sweep runs; run "
                         "fewer seeds at a time (--first-seed)")


class Jobs:
    """The jobs of a sweep, generated when iterated (never held in a list), grid point by
    grid point, level by level, seed by seed."""

    def __init__(self, ident: dict, grid: list[dict], fixed: dict, seeds: Sequence[int],
                 execute: bool, levels: list[tuple[str, dict | None]]):
        self.ident, self.grid, self.fixed, self.seeds = ident, grid, fixed, seeds
        self.execute, self.levels = execute, levels

    def __len__(self) -> int:
        return len(self.grid) * len(self.levels) * len(self.seeds)

    def __iter__(self) -> Iterator[dict]:
        for *_, specs in self.points():
            yield from specs

    def points(self) -> Iterator[tuple[dict, str, dict | None, Iterator[dict]]]:
        """``(params, level name, perturbation, its jobs)`` per grid point and level."""
        for params in self.grid:
            for name, pert in self.levels:
                yield params, name, pert, (self.spec(params, name, pert, seed)
                                           for seed in self.seeds)

    def spec(self, params: dict, name: str, pert: dict | None, seed) -> dict:
        s = {"scenario": self.ident, "overrides": {**self.fixed, **params}, "params": params,
             "seed": int(seed), "execute": self.execute, "level": name, "perturbation": pert}
        s["key"] = job_key(s)
        return s


def build_specs(ident: dict, grid: list[dict], fixed: dict, seeds, execute: bool,
                levels: list[tuple[str, dict | None]]) -> Jobs:
    return Jobs(ident, grid, fixed, seeds, execute, levels)


def _levels(args, scn) -> tuple[list[tuple[str, dict | None]], bool]:
    """The robustness levels (``[("-", None)]`` without) and whether the jobs execute."""
    if args.levels is not None and not args.levels.strip():
        raise InputError("--levels: no level given")
    if not (args.robustness or args.levels):
        return [("-", None)], bool(args.execute)
    from cbfrrt.experiments.bench.robustness import check_perturbation, default_levels, parse_levels

    if not families.family_for(scn).perturbable:
        raise InputError(f"{args.scenario}: robustness levels apply to mobile scenarios "
                         f"only, not {scn.type!r}")
    levels = parse_levels(args.levels) if args.levels else default_levels(scn)
    for _, pert in levels:
        check_perturbation(scn, pert)
    return levels, True


def run_sweep(args) -> int:
    axes = parse_axes(args.set)
    fixed = {k: v[0] for k, v in axes if len(v) == 1}
    axes = [(k, v) for k, v in axes if len(v) > 1]
    scn = scenario.load(args.scenario, fixed)
    levels, execute = _levels(args, scn)
    robust = levels[0][1] is not None
    check_size(math.prod(len(v) for _, v in axes), len(levels), args.seeds)
    grid = expand_grid(axes)
    ident = scenario_identity(args.scenario)
    # Validate every grid point before the first job (bad input: exit 2, nothing written).
    for params in grid:
        scn = scenario.load(args.scenario, {**fixed, **params})
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    jobs = build_specs(ident, grid, fixed, seeds, execute, levels)
    out = Path(args.out) if args.out else Path("runs") / "sweep" / scn.name
    with ray_session(args.ray, args.workers), incremental_output_dir(out, "sweep") as out:
        return _sweep_in(out, args, jobs, axes, fixed, levels, execute, robust, ident)


def _resume(jobs: Jobs, jobs_dir: Path) -> tuple[dict, int, Iterator[dict]]:
    """The records of the jobs finished earlier, how many others, and those others
    (generated as they are consumed)."""
    records: dict[str, dict] = {}
    for s in jobs:
        rec = load_finished(jobs_dir, s["key"])
        if rec is not None:
            records[s["key"]] = rec
    todo = (s for s in jobs if s["key"] not in records)
    return records, len(jobs) - len(records), todo


def _points(jobs: Jobs, records: dict) -> list[dict]:
    """One summary per grid point and robustness level."""
    points = []
    for params, name, pert, specs in jobs.points():
        recs = [records[s["key"]] for s in specs if s["key"] in records]
        points.append({"params": params, "level": name, "perturbation": pert,
                       "summary": summarize(recs), "jobs": [r["key"] for r in recs]})
    return points


def _sweep_in(out: Path, args, jobs: Jobs, axes, fixed, levels, execute, robust, ident) -> int:
    from tqdm import tqdm

    from cbfrrt.experiments.outputs import versions

    jobs_dir = out / "jobs"
    jobs_dir.mkdir(exist_ok=True)
    remove_stale_temporaries(out)
    remove_stale_temporaries(jobs_dir)
    remove_stale_job_dirs()

    records, n_todo, todo = _resume(jobs, jobs_dir)
    workers = min(args.workers or os.cpu_count() or 1, max(n_todo, 1))
    executor = (f"Ray ({args.ray})" if args.ray else
                f"local process pool ({workers} workers)" if n_todo else "nothing to run")
    t0 = time.perf_counter()
    errors = 0
    with tqdm(total=len(jobs), initial=len(jobs) - n_todo, file=sys.stderr, unit="job",
              desc="sweep", dynamic_ncols=True, disable=args.quiet) as bar:
        def on_done(rec):
            nonlocal errors
            write_json_atomic(jobs_dir / f"{rec['key']}.json", rec)
            records[rec["key"]] = rec
            errors += bool(rec.get("error"))
            bar.update(1)
            if rec.get("error"):
                bar.write(f"cbfrrt: job {rec['key']} (seed {rec['seed']}, {rec['params']}, "
                          f"level {rec['level']}) crashed: {rec['error']}", file=sys.stderr)

        if n_todo:
            if args.ray:
                run_ray(todo, args.ray, args.workers, on_done)
            else:
                run_local(todo, workers, on_done)
    wall = time.perf_counter() - t0

    results = {
        "scenario": ident,
        "axes": [k for k, _ in axes],
        "grid": dict(axes),
        "fixed": fixed,
        "seeds": {"first": args.first_seed, "count": args.seeds},
        "execute": execute,
        "robustness": [n for n, _ in levels] if robust else None,
        "points": _points(jobs, records),
        "run": {"jobs": len(jobs), "ran": n_todo, "skipped": len(jobs) - n_todo,
                "errors": errors, "executor": executor, "wall_time_s": wall},
        "machine": machine_info(),
        "versions": versions(),
    }
    report = format_report(results)
    write_json_atomic(out / "results.json", results)
    write_text_atomic(out / "results.md", report)
    print(report, flush=True)
    if not args.quiet:
        print(f"wrote {out}/ (results.json, results.md, jobs/: {len(jobs)} jobs, "
              f"{n_todo} ran)", file=sys.stderr)
    return EXIT_FAILED if errors else EXIT_OK

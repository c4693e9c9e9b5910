"""Output folders, signals, write failures and input bounds (nothing lost, nothing silently
wrong): each class of failure is tried for real, in subprocesses where a process must die."""

from __future__ import annotations

import contextlib
import io
import json
import multiprocessing as mp
import os
import re
import signal
import subprocess
import sys
import time
import typing
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cbfrrt.experiments import cli, outputs, scenario
from cbfrrt.experiments.bench import sweep
from cbfrrt.experiments.errors import InputError, OutputWriteError
from cbfrrt.experiments.mobile import schema
from tests.helpers import descendants, short_single_robot

ROOT = Path(__file__).resolve().parents[2]
CBFRRT = [sys.executable, "-m", "cbfrrt.experiments.cli"]
ENV = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(ROOT)}


def cbfrrt(args, cwd, timeout=240, **kw):
    return subprocess.run(CBFRRT + list(args), cwd=cwd, env=ENV, capture_output=True,
                          text=True, timeout=timeout, **kw)


def snapshot(folder: Path) -> dict:
    """Every file under ``folder`` (hidden ones too) with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if outputs.STAGING_TAG in p.name
                  or p.name.endswith(".tmp") or p.name.endswith(".tmp.mp4"))


def earlier_output(out: Path) -> dict:
    """A complete run output at ``out`` (plan only), written in this process (what a
    later run must keep is an output, not a process), and its :func:`snapshot`."""
    with contextlib.redirect_stderr(io.StringIO()) as err:
        rc = cli.main(["run", "single-robot", "--plan-only", "--no-recording", "--out", str(out),
                       "-q"])
    assert rc == 0, err.getvalue()
    return snapshot(out)


def one_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    return lines[0]


# --------------------------------------------------------------------------- destinations


def test_existing_foreign_folder_is_kept(tmp_path, capsys):
    proj = tmp_path / "myproj"
    proj.mkdir()
    (proj / "scene.toml").write_text((scenario.SCENARIO_DIR / "single-robot.toml").read_text())
    (proj / "notes.txt").write_text("mine")
    before = snapshot(proj)
    rc = cli.main(["run", str(proj / "scene.toml"), "--plan-only", "--out", str(proj), "-q"])
    assert rc == 2
    assert "holds no cbfrrt run output" in capsys.readouterr().err
    assert snapshot(proj) == before


@pytest.mark.parametrize("kind", ["file", "symlink", "fifo", "devnull"])
def test_non_folder_destination_is_kept(kind, tmp_path, capsys):
    dest = tmp_path / "x"
    if kind == "file":
        dest.write_text("data")
    elif kind == "symlink":
        (tmp_path / "target").mkdir()
        dest.symlink_to(tmp_path / "target")
    elif kind == "fifo":
        os.mkfifo(dest)
    else:
        dest = Path("/dev/null")
    st_before = os.lstat(dest)
    rc = cli.main(["run", "single-robot", "--plan-only", "--out", str(dest), "-q"])
    assert rc == 2, capsys.readouterr().err
    st_after = os.lstat(dest)
    assert (st_before.st_mode, st_before.st_ino) == (st_after.st_mode, st_after.st_ino)
    assert not [p for p in dest.parent.iterdir() if ".old-" in p.name or outputs.STAGING_TAG in p.name]


@pytest.mark.parametrize("out", [".", "..", "/", "sub/..", "/proc"])
def test_special_destinations_fail_before_work(out, tmp_path, monkeypatch, capsys):
    (tmp_path / "sub").mkdir()
    monkeypatch.chdir(tmp_path / "sub")
    t0 = time.perf_counter()
    rc = cli.main(["run", "single-robot", "--plan-only", "--out", out, "-q"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("cbfrrt: error: --out")
    assert time.perf_counter() - t0 < 5  # refused before planning
    assert not leftovers(tmp_path)


def test_rerun_replaces_own_output_but_not_added_files(tmp_path, capsys):
    out = tmp_path / "runs" / "a"
    assert cli.main(["run", "single-robot", "--plan-only", "--no-recording", "--out", str(out),
                     "-q"]) == 0
    marker = outputs.read_marker(out)
    assert marker["kind"] == "run"
    assert set(marker["files"]) == {p.name for p in out.iterdir()} - {outputs.MARKER}
    assert cli.main(["run", "single-robot", "--plan-only", "--no-recording", "--seed", "1",
                     "--out", str(out), "-q"]) == 0
    assert json.loads((out / "summary.json").read_text())["seed"] == 1
    (out / "notes.txt").write_text("mine")
    before = snapshot(out)
    assert cli.main(["run", "single-robot", "--plan-only", "--out", str(out), "-q"]) == 2
    assert "notes.txt" in capsys.readouterr().err
    assert snapshot(out) == before
    assert not leftovers(tmp_path)


def test_kinds_do_not_replace_each_other(tmp_path):
    run_dir = tmp_path / "r"
    run_dir.mkdir()
    outputs.write_marker(run_dir, "run")
    with pytest.raises(InputError, match="run output, not a bench output"):
        outputs.check_destination(run_dir, "bench")
    with pytest.raises(InputError, match="run output, not a sweep output"):
        outputs.check_destination(run_dir, "sweep")
    assert outputs.check_destination(run_dir, "run") == run_dir


def test_bench_out_checked_before_work(tmp_path, capsys):
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "thesis.tex").write_text("x")
    t0 = time.perf_counter()
    rc = cli.main(["bench", "single-robot", "--seeds", "50", "--out", str(keep)])
    assert rc == 2
    assert time.perf_counter() - t0 < 5
    assert "holds no cbfrrt bench output" in capsys.readouterr().err
    assert (keep / "thesis.tex").read_text() == "x"


def test_output_without_marker_is_not_recognised(tmp_path):
    """A folder that looks like an output written before markers existed (its summary.json
    lists its files) is refused: only the marker says a folder is ours."""
    old = tmp_path / "old"
    old.mkdir()
    (old / "summary.json").write_text(json.dumps(
        {"scenario": "single-robot", "artifacts": {"summary": "summary.json", "plot": "plot.png"}}))
    (old / "plot.png").write_bytes(b"png")
    with pytest.raises(InputError, match="holds no cbfrrt run output.*move or delete it"):
        outputs.check_destination(old, "run")


NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._\-]{0,99}")
hostile = st.one_of(
    st.sampled_from(["", ".", "..", "../../x", "/tmp/abs", "a/b", "a\0b", "-rf", " x", "x/",
                     "~", "a" * 101, "..hidden", "\\..\\x", "C:\\x", "\n"]),
    st.text(max_size=12),
)


@given(hostile)
@settings(max_examples=150, deadline=None)
def test_scenario_names_are_names_not_paths(name):
    data = {"name": name, "bounds": [0.0, 10.0, 0.0, 10.0],
            "robots": [{"name": "r", "kind": "single-integrator", "start": [1.0, 1.0],
                        "goal": [9.0, 9.0]}]}
    try:
        scn = scenario.parse(data)
    except InputError as err:
        assert "\n" not in str(err)
        assert not NAME_RE.fullmatch(name)
        return
    assert NAME_RE.fullmatch(name)
    runs = Path("runs").resolve()
    out = (Path("runs") / scn.name / "seed-0").resolve()
    assert out.parent.parent == runs  # never outside runs/, never runs/ itself


@given(st.lists(st.sampled_from(["a", "..", ".", "f", "link", "d", "", "\0", "x.toml"]),
                min_size=1, max_size=4))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_check_destination_accepts_only_free_or_own_folders(tmp_path, parts):
    base = tmp_path / "w"
    if not base.exists():
        base.mkdir()
        (base / "f").write_text("file")
        (base / "d").mkdir()
        (base / "d" / "mine.txt").write_text("x")
        (base / "link").symlink_to(base / "d")
    before = snapshot(base)
    cwd = os.getcwd()
    os.chdir(base)
    try:
        path = "/".join(parts)
        try:
            got = outputs.check_destination(path, "run")
        except InputError as err:
            assert "\n" not in str(err)
            return
        finally:
            assert snapshot(base) == before  # the check changes nothing
        assert not os.path.lexists(got) or (got.is_dir() and not got.is_symlink()
                                            and not any(got.iterdir()))
    finally:
        os.chdir(cwd)


# --------------------------------------------------------------------------- publishing


def _publisher(dest: str, who: int, rounds: int, q) -> None:
    errors = []
    for r in range(rounds):
        try:
            with outputs.atomic_output_dir(dest, "run") as od:
                for i in range(5):
                    od.path(f"f{i}.txt").write_text(f"{who}-{r}")
                    time.sleep(0.001 * ((who + i + r) % 3))
        except BaseException as err:  # noqa: BLE001 - reported to the test
            errors.append(repr(err))
    q.put(errors)


def test_concurrent_publishers_to_one_destination(tmp_path):
    dest = str(tmp_path / "out")
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    procs = [ctx.Process(target=_publisher, args=(dest, w, 15, q)) for w in range(4)]
    for p in procs:
        p.start()
    errors = [e for _ in procs for e in q.get(timeout=120)]
    for p in procs:
        p.join(30)
    assert errors == []
    contents = {(Path(dest) / f"f{i}.txt").read_text() for i in range(5)}
    assert len(contents) == 1  # one publisher's whole output, not a mix
    assert sorted(os.listdir(dest)) == [outputs.MARKER] + [f"f{i}.txt" for i in range(5)]
    assert leftovers(tmp_path) == []


def test_exchange_fallback_publishes_too(tmp_path, monkeypatch):
    monkeypatch.setattr(outputs, "_renameat2", None)
    dest = tmp_path / "o"
    for text in ("one", "two"):
        with outputs.atomic_output_dir(dest, "run") as od:
            od.path("a.txt").write_text(text)
    assert (dest / "a.txt").read_text() == "two"
    assert leftovers(tmp_path) == []


def test_failure_inside_removes_staging_and_created_parents(tmp_path):
    dest = tmp_path / "new" / "deeper" / "o"
    with pytest.raises(ZeroDivisionError):
        with outputs.atomic_output_dir(dest, "run") as od:
            od.path("a.txt").write_text("x")
            1 / 0  # noqa: B018
    assert list(tmp_path.iterdir()) == []


_HOLD = """
import sys, time
from cbfrrt.experiments import outputs
with outputs.atomic_output_dir(sys.argv[1], "run") as od:
    od.path("a.txt").write_text("x")
    print("ready", flush=True)
    time.sleep(60)
"""


def test_stale_staging_of_killed_process_is_cleaned(tmp_path):
    dest = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-c", _HOLD, str(dest)], env=ENV, cwd=ROOT,
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    live = leftovers(tmp_path)
    assert len(live) == 1
    # a live owner's staging is not touched by another output beside it
    assert outputs.clean_stale_staging(tmp_path) == []
    p.kill()
    p.wait()
    assert leftovers(tmp_path) == live  # kill -9 leaves it behind ...
    with outputs.atomic_output_dir(tmp_path / "other", "run") as od:
        od.path("b.txt").write_text("y")
    assert leftovers(tmp_path) == []  # ... and the next output there removes it
    assert not dest.exists()


def test_broken_video_is_not_published(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "video.mp4").write_bytes(b"\x00\x00\x00\x18ftypisom" + b"\x00" * 100)
    with pytest.raises(OutputWriteError, match="video.mp4"):
        outputs.verify_videos(folder)


# --------------------------------------------------------------------------- real processes


def _wait_for(pred, timeout=120.0, step=0.02):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(step)
    return False


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129),
                                      (signal.SIGINT, 130)])
def test_signal_mid_run_leaves_nothing_and_keeps_earlier(sig, code, tmp_path):
    out = tmp_path / "runs" / "o"
    before = earlier_output(out)
    p = subprocess.Popen(CBFRRT + ["run", "single-robot", "--no-recording", "--out", str(out),
                                   "-q"], cwd=tmp_path, env=ENV, stderr=subprocess.PIPE,
                         text=True)
    assert _wait_for(lambda: any(outputs.STAGING_TAG in n for n in os.listdir(out.parent)))
    time.sleep(0.3)  # inside the execution (video being written)
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == code, err
    assert one_line(err) == f"cbfrrt: stopped by {signal.Signals(sig).name}"
    assert leftovers(tmp_path) == []
    assert snapshot(out) == before


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_sigterm_stops_sweep_and_its_workers(tmp_path):
    out = tmp_path / "sw"
    p = subprocess.Popen(CBFRRT + ["sweep", str(short_single_robot(tmp_path)), "--seeds", "40",
                                   "--workers", "2", "--execute", "--out", str(out), "-q"],
                         cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    assert _wait_for(lambda: (out / "jobs").is_dir() and any((out / "jobs").glob("*.json")))
    family = descendants(p.pid)
    assert len(family) >= 2  # the workers (and the forkserver)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 143, err
    assert one_line(err) == "cbfrrt: stopped by SIGTERM"
    assert _wait_for(lambda: not any(_alive(c) for c in family), timeout=15)
    assert leftovers(out) == []


def test_second_sweep_on_same_folder_is_refused(tmp_path):
    with outputs.incremental_output_dir(tmp_path / "sw") as d:
        with pytest.raises(InputError, match="another cbfrrt sweep"):
            with outputs.incremental_output_dir(d):
                pass
    with outputs.incremental_output_dir(tmp_path / "sw"):
        pass  # free again


@pytest.mark.parametrize("args,limit_kb", [
    (["--plan-only"], 20),  # the plan files or the figure
    # an execution's files (the video, then the trajectory): the short single-robot's
    # are 8 KB and more, written in 4 s instead of 20
    (["--no-recording"], 5),
    (["--plan-only"], 150),  # the Rerun recording
])
def test_file_size_limit_is_exit_1_and_keeps_earlier(args, limit_kb, tmp_path):
    out = tmp_path / "o"
    before = earlier_output(out)
    name = str(short_single_robot(tmp_path)) if "--plan-only" not in args else "single-robot"
    cmd = " ".join(CBFRRT + ["run", name, "--seed", "2", "--out", str(out), "-q", *args])
    r = subprocess.run(["bash", "-c", f"ulimit -f {limit_kb}; exec {cmd}"], cwd=tmp_path,
                       env=ENV, capture_output=True, text=True, timeout=240)
    assert r.returncode == 1, r.stderr
    line = one_line(r.stderr)
    assert line.startswith("cbfrrt: error: cannot write"), line
    assert snapshot(out) == before
    assert leftovers(tmp_path) == []


# --------------------------------------------------------------------------- inputs


def _number_fields(model, prefix=""):
    """(dotted name, FieldInfo, annotation) of every int/float field, nested models too."""
    from pydantic import BaseModel

    for name, f in model.model_fields.items():
        ann = f.annotation
        args = [a for a in typing.get_args(ann) if a is not type(None)] or [ann]
        for a in args:
            if isinstance(a, type) and issubclass(a, BaseModel):
                yield from _number_fields(a, f"{prefix}{name}.")
            elif a in (int, float):
                yield f"{prefix}{name}", f
            elif typing.get_origin(a) in (list, dict):
                inner = typing.get_args(a)[-1]
                base = typing.get_args(inner)[0] if typing.get_origin(inner) is typing.Annotated \
                    else inner
                if base in (int, float):
                    yield f"{prefix}{name}[]", _annotated_field(inner)


def _annotated_field(ann):
    from pydantic.fields import FieldInfo

    metas = typing.get_args(ann)[1:] if typing.get_origin(ann) is typing.Annotated else ()
    return FieldInfo.merge_field_infos(*[m for m in metas if isinstance(m, FieldInfo)]) \
        if metas else FieldInfo()


def _bounds(f) -> tuple:
    lo = hi = None
    for m in f.metadata:
        lo = getattr(m, "ge", None) if getattr(m, "ge", None) is not None else (
            getattr(m, "gt", None) if getattr(m, "gt", None) is not None else lo)
        hi = getattr(m, "le", None) if getattr(m, "le", None) is not None else (
            getattr(m, "lt", None) if getattr(m, "lt", None) is not None else hi)
    return lo, hi


UNBOUNDED_OK = {"seed", "priority_order[]"}  # any seed >= 0; robot indices (a permutation)


def test_every_physical_quantity_is_bounded():
    from cbfrrt.experiments.arm.schema import ArmScenario

    missing = []
    for model in (schema.MobileScenario, ArmScenario):
        for name, f in _number_fields(model):
            if name.split(".")[-1] in UNBOUNDED_OK:
                continue
            lo, hi = _bounds(f)
            if lo is None or hi is None or abs(hi) > 1e7 or abs(lo) > 1e7:
                missing.append(f"{model.__name__}.{name} [{lo}, {hi}]")
    assert missing == []


OVERFLOWING = ["planner.k=1e300", "planner.max_time_s=1e300", "planner.edge_duration=1e300",
               "sim.extra_time_s=1e300", "sim.physics_dt=1e-300", "sim.control_dt=1e-9",
               "sim.mpc.margin=1e300", "sim.mpc.Q=1e-300", "planner.max_iterations=10000000000",
               "sim.lookahead=1e300", "planner.sigma2=1e300"]


@pytest.mark.parametrize("item", OVERFLOWING)
def test_overflowing_values_are_exit_2(item, tmp_path, capsys):
    rc = cli.main(["run", "four-robots-mpc", "--plan-only", "--out", str(tmp_path / "o"),
                   "--set", item, "-q"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.count("\n") == 1 and ("less than" in err or "greater than" in err), err
    assert not (tmp_path / "o").exists()


def test_overflowing_robot_and_arm_fields(tmp_path):
    base = (scenario.SCENARIO_DIR / "single-robot.toml").read_text()
    for old, new in (("goal_radius = 0.3", "goal_radius = 1e300"),
                     ("radius = 0.1", "radius = 1e300"), ("u_max = 5.0", "u_max = 1e300")):
        f = tmp_path / "s.toml"
        f.write_text(base.replace(old, new, 1))
        with pytest.raises(InputError, match="less than or equal"):
            scenario.load(str(f))
    arm = (scenario.SCENARIO_DIR / "baxter-7dof.toml").read_text()
    f = tmp_path / "a.toml"
    f.write_text(arm.replace("ee_goal = ", "ee_goal_quat = [1e300, 0.0, 0.0, 0.0]\nee_goal = ", 1))
    with pytest.raises(InputError, match="ee_goal_quat"):
        scenario.load(str(f))


@pytest.mark.parametrize("where", ["file", "set"])
def test_deep_nesting_is_exit_2(where, tmp_path, capsys):
    deep = "[" * 5000 + "]" * 5000
    if where == "file":
        f = tmp_path / "deep.toml"
        f.write_text((scenario.SCENARIO_DIR / "single-robot.toml").read_text()
                     + f"\n[extra]\nv = {deep}\n")
        argv = ["run", str(f), "--plan-only", "--out", str(tmp_path / "o")]
    else:
        argv = ["run", "single-robot", "--plan-only", "--set", f"planner.k={deep}",
                "--out", str(tmp_path / "o")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nested" in err, err
    with pytest.raises(InputError, match="nested"):
        sweep.parse_axes([f"planner.k=1,{deep}"])


def test_unknown_gl_backend(tmp_path):
    env = {**ENV, "MUJOCO_GL": "nonsense"}
    r = subprocess.run(CBFRRT + ["run", str(short_single_robot(tmp_path)), "--no-video",
                                 "--no-recording", "--out", str(tmp_path / "a"), "-q"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr  # no rendering needed: the run goes on
    t0 = time.perf_counter()
    r = subprocess.run(CBFRRT + ["run", "single-robot", "--out", str(tmp_path / "b"), "-q"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 3
    assert "MUJOCO_GL" in one_line(r.stderr)
    assert time.perf_counter() - t0 < 30 and not (tmp_path / "b").exists()


def test_sweep_ignores_incomplete_records(tmp_path):
    rec = {"key": "k", "seed": 0, "params": {}, "level": "-", "executed": False, "error": None,
           "success": True, "plan_success": True, "plan_time_s": 0.1, "tree_nodes": None,
           "qp_solves": 0, "qp_time_s": 0.0}
    outputs.write_json_atomic(tmp_path / "k.json", rec)
    assert sweep.load_finished(tmp_path, "k") is None  # runs again
    good = {**rec, "key": "g", "tree_nodes": 10}
    s = sweep.summarize([rec, good])
    assert s["n"] == 1 and s["tree_nodes_median"] == 10.0


def test_help_version_and_exit_codes(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "``" not in text and ":class:" not in text
    for code in ("0", "1", "2", "3", "129", "130", "143"):
        assert re.search(rf"\b{code}\b", text), code
    with pytest.raises(SystemExit):
        cli.main(["--version"])
    assert re.fullmatch(r"cbfrrt \S+\n", capsys.readouterr().out)


def test_normal_runs_print_no_warnings(tmp_path):
    r = cbfrrt(["run", "four-robots-moving", "--no-video", "--out", str(tmp_path / "o")],
               tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Warning" not in r.stderr and "\x1b[" not in r.stderr, r.stderr


def test_disk_full_is_exit_1_and_keeps_earlier(tmp_path, monkeypatch, capsys):
    import errno

    out = tmp_path / "o"
    assert cli.main(["run", "single-robot", "--plan-only", "--no-recording", "--out", str(out),
                     "-q"]) == 0
    before = snapshot(out)

    def full(self, name, **arrays):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path(name)))

    monkeypatch.setattr(outputs.OutputDir, "write_npz", full)
    capsys.readouterr()
    assert cli.main(["run", "single-robot", "--plan-only", "--seed", "3", "--out", str(out),
                     "-q"]) == 1
    line = one_line(capsys.readouterr().err)
    assert "No space left on device" in line and "earlier output is kept" in line
    assert snapshot(out) == before
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("argv", [["run", "--seed", "x"], ["bogus"], [], ["bench", "--seeds", "0"],
                                  ["sweep"], ["run", "--nope"]])
def test_usage_errors_are_one_line(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith("cbfrrt") and "--help" in line


def test_largest_video_the_schema_allows_fits_the_framebuffer():
    from cbfrrt.sim.mobile import scene as sim_scene

    fields = schema.SimSpec.model_fields
    w = _bounds(fields["video_width"])[1]
    h = _bounds(fields["video_height"])[1]
    assert w <= sim_scene.OFFSCREEN_SIZE[0] and h <= sim_scene.OFFSCREEN_SIZE[1]

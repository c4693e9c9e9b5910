"""``cbfrrt campaign``: executed sweeps per scenario (mobile and arm), one report, resumable,
never replacing a file that is not its own report."""

from __future__ import annotations

import json
import os
from types import SimpleNamespace

import pytest

from cbfrrt.experiments import cli
from cbfrrt.experiments.bench import campaign
from cbfrrt.experiments.bench.campaign import REPORT_TAG
from cbfrrt.experiments.bench.sweep import LEGACY_MEASURE


def test_campaign_report_resume_and_refusal(tmp_path, capsys):
    out, report = tmp_path / "camp", tmp_path / "campaign.md"
    argv = ["campaign", "--scenarios", "single-robot,two-link-arm", "--robustness-scenarios",
            "", "--seeds", "1", "--out", str(out), "--report", str(report), "-q"]
    assert cli.main(argv) == 0
    text = report.read_text()
    assert text.startswith(REPORT_TAG)
    rows = [ln for ln in text.splitlines() if ln.startswith("| `")]
    assert [r.split("|")[1].strip() for r in rows] == ["`single-robot`", "`two-link-arm`"]
    assert "## Runs that are not a success\n\nNone." in text  # both seed-0 runs succeed
    for name in ("single-robot", "two-link-arm"):
        res = json.loads((out / name / "results.json").read_text())
        s = res["points"][0]["summary"]
        assert res["execute"] and s["executed"] == 1 and s["min_clearance_m"] is not None
    # a second invocation resumes every job
    capsys.readouterr()
    assert cli.main(argv) == 0
    res = json.loads((out / "two-link-arm" / "results.json").read_text())
    assert res["run"]["ran"] == 0 and res["run"]["skipped"] == 1
    # the report never replaces a file that is not a campaign report
    mine = tmp_path / "mine.md"
    mine.write_text("# my notes\n")
    assert cli.main(argv[:-3] + ["--report", str(mine), "-q"]) == 2
    assert mine.read_text() == "# my notes\n"


@pytest.mark.parametrize("argv", [["campaign", "--scenarios", "nope"],
                                  ["campaign", "--robustness-scenarios", "nope"]])
def test_campaign_bad_input_is_exit_2(argv, tmp_path, capsys):
    assert cli.main(argv + ["--out", str(tmp_path / "c"), "--report",
                            str(tmp_path / "r.md"), "--seeds", "1"]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert not (tmp_path / "r.md").exists()


def test_campaign_lists_the_runs_that_are_not_a_success():
    from cbfrrt.experiments.bench.campaign import format_report
    from cbfrrt.experiments.bench.sweep import summarize

    def rec(seed, **kw):
        r = {"key": str(seed), "seed": seed, "success": True, "plan_success": True,
             "plan_time_s": 0.1, "qp_time_s": 0.0, "tree_nodes": 5, "qp_solves": 0,
             "executed": True, "reached_goal": True, "collisions": 0, "min_clearance_m": 0.1}
        return {**r, **kw}

    recs = [rec(0), rec(1, success=False, plan_success=False, executed=False), rec(2),
            rec(3, success=False, collisions=2, min_clearance_m=-0.001)]
    res = {"points": [{"summary": summarize(recs)}]}
    assert res["points"][0]["summary"]["failures"] == [{"seed": 1, "why": "no plan"},
                                                       {"seed": 3, "why": "contact"}]
    args = SimpleNamespace(seeds=4, robustness_seeds=0, first_seed=0, scenarios="x",
                           robustness_scenarios="")
    text = format_report({"x": res}, args, 1.0)
    assert "| `x` | 1 | no plan |" in text and "| `x` | 3 | contact |" in text


def _lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.strip()]


def test_a_contact_is_exit_1_with_one_line(tmp_path, capsys):
    """unicycle-paper-start starts inside a cylinder: its run has a contact."""
    out, report = tmp_path / "camp", tmp_path / "campaign.md"
    assert cli.main(["campaign", "--scenarios", "unicycle-paper-start",
                     "--robustness-scenarios", "", "--seeds", "1", "--workers", "1",
                     "--out", str(out), "--report", str(report), "-q"]) == 1
    (line,) = _lines(capsys.readouterr().err)
    assert line == f"cbfrrt: error: campaign: 1 of 1 runs had a contact (see {report})"
    text = report.read_text()
    assert "| `unicycle-paper-start` | 0 | contact |" in text  # written all the same
    (row,) = [ln for ln in text.splitlines() if ln.startswith("| `unicycle-paper-start` | 1 |")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    head = [c.strip() for c in campaign.HEAD.splitlines()[0].strip("|").split("|")]
    assert len(cells) == len(head) == 15
    assert cells[head.index("runs with contact")] == "1"
    assert float(cells[head.index("min clearance [m]")]) < 0
    assert cells[head.index("measure")] in ("planar", "3-D")


def test_the_safety_verdict_counts_contacts_unstable_and_crashed_runs():
    def res(**s):
        base = {"n": 10, "errors": 0, "runs_with_collision": 0, "unstable": 0}
        return {"points": [{"summary": base | s}]}

    assert campaign.safety_verdict({"a": res(), "b": res()}) is None
    assert campaign.safety_verdict({"a": res(runs_with_collision=2), "b": res()}) == \
        "2 of 20 runs had a contact"
    assert campaign.safety_verdict({"a": res(unstable=1, n=9, errors=1)}) == \
        "0 of 10 runs had a contact, 1 an unstable simulation, 1 crashed"
    # a run without a path is a result, not a safety failure
    assert campaign.safety_verdict({"a": res(successes=7)}) is None


def test_the_measure_column_names_each_clearance():
    monitors = pytest.importorskip("cbfrrt.sim.monitors")
    mobile = getattr(monitors, "MOBILE_CLEARANCE_MEASURE", None)
    arm = getattr(monitors, "ARM_CLEARANCE_MEASURE", None)
    if not (mobile and arm):
        pytest.skip("the run summaries do not name their clearance measure")
    assert campaign.measure_label([mobile["min_clearance_m"]]) == "planar"
    assert campaign.measure_label([arm["min_clearance_m"]]) == "3-D"
    assert campaign.measure_label([LEGACY_MEASURE]) == "3-D"  # records from before
    assert campaign.measure_label([mobile["min_clearance_m"], LEGACY_MEASURE]) == "planar, 3-D"
    assert campaign.measure_label(None) == "-"
    assert "`planar` (mobile robots)" in campaign.CLEARANCE
    assert "`mj_geomDistance`" in campaign.CLEARANCE


def _campaign(tmp_path, report, *more) -> list[str]:
    return ["campaign", "--scenarios", "single-robot", "--robustness-scenarios", "",
            "--seeds", "1", "--out", str(tmp_path / "camp"), "--report", str(report), *more]


def _code(argv) -> int:
    try:
        return cli.main(argv)
    except SystemExit as exit_:  # refused by the flag parser (a usage error)
        return exit_.code


@pytest.mark.parametrize("name", ["missing/r.md", "r\udcff.md", "dir", "..", "file/r.md"])
def test_a_report_that_cannot_be_written_is_exit_2_before_any_run(name, tmp_path, capsys):
    (tmp_path / "dir").mkdir()
    (tmp_path / "file").write_text("mine")
    assert _code(_campaign(tmp_path, tmp_path / name, "-q")) == 2
    assert len(_lines(capsys.readouterr().err)) == 1
    assert not (tmp_path / "camp").exists()
    assert (tmp_path / "file").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir", "file"]


def test_a_report_beyond_the_file_size_limit_is_refused_before_the_work(tmp_path, capsys):
    import resource
    import signal

    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (campaign.PROBE_BYTES // 2, hard))
    try:
        code = _code(_campaign(tmp_path, tmp_path / "r.md", "-q"))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)
    assert code == 2
    (line,) = _lines(capsys.readouterr().err)
    assert "cannot write in" in line, line
    assert list(tmp_path.iterdir()) == []  # the probe is gone, and no campaign folder


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_a_read_only_folder_is_refused(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert _code(_campaign(tmp_path, ro / "r.md", "-q")) == 2
    finally:
        ro.chmod(0o755)
    (line,) = _lines(capsys.readouterr().err)
    assert "cannot write in" in line, line
    assert not (tmp_path / "camp").exists()


def test_a_read_only_earlier_report_is_kept(tmp_path, monkeypatch, capsys):
    mine = tmp_path / "campaign.md"
    mine.write_text(REPORT_TAG + "\n")
    mine.chmod(0o444)
    if os.geteuid() == 0:  # root may write anything: what a user would see
        monkeypatch.setattr(campaign.os, "access", lambda path, mode: False)
    assert _code(_campaign(tmp_path, mine, "-q")) == 2
    (line,) = _lines(capsys.readouterr().err)
    assert "read-only" in line, line
    assert mine.read_text() == REPORT_TAG + "\n"
    assert not (tmp_path / "camp").exists()


def test_too_many_robustness_jobs_are_exit_2_before_any_run(tmp_path, capsys):
    from cbfrrt.experiments.bench.sweep import MAX_JOBS

    seeds = MAX_JOBS // 2  # 11 levels each
    assert _code(["campaign", "--scenarios", "single-robot", "--robustness-seeds", str(seeds),
                  "--seeds", "1", "--out", str(tmp_path / "camp"),
                  "--report", str(tmp_path / "r.md"), "-q"]) == 2
    (line,) = _lines(capsys.readouterr().err)
    assert "11 levels" in line
    assert not (tmp_path / "camp").exists()


def test_a_bogus_ray_address_is_exit_2_before_any_run(tmp_path, capsys):
    assert _code(_campaign(tmp_path, tmp_path / "r.md", "--ray", "127.0.0.1:1", "-q")) == 2
    assert len(_lines(capsys.readouterr().err)) == 1
    assert not (tmp_path / "camp").exists() and not (tmp_path / "r.md").exists()

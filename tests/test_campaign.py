"""``cbfrrt campaign``: executed sweeps per scenario (mobile and arm), one report, resumable,
never replacing a file that is not its own report."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from experiments import cli
from experiments.bench.campaign import REPORT_TAG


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
                                  ["campaign", "--robustness-scenarios", "two-link-arm"]])
def test_campaign_bad_input_is_exit_2(argv, tmp_path, capsys):
    assert cli.main(argv + ["--out", str(tmp_path / "c"), "--report",
                            str(tmp_path / "r.md"), "--seeds", "1"]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert not (tmp_path / "r.md").exists()


def test_campaign_lists_the_runs_that_are_not_a_success():
    from experiments.bench.campaign import format_report
    from experiments.bench.sweep import summarize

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

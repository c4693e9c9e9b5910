"""``cbfrrt bench <subcommand>``: parsing, the shared options, help, and one tiny run of the
subcommands that finish in seconds."""

from __future__ import annotations

import json

import pytest

from cbfrrt.experiments.bench import cli as bench_cli
from cbfrrt.experiments.bench.report import SECTION_BEGIN, replace_section
from cbfrrt.experiments.cli import build_parser, main


def parse(*argv):
    return build_parser().parse_args(list(argv))


def test_shared_options_on_every_subcommand():
    _, subs = bench_cli.bench_parser()
    for name in bench_cli.SUBCOMMANDS:
        text = subs[name].format_help()
        for flag in ("--seeds", "--first-seed", "--out", "--set", "--jobs", "--report"):
            assert flag + " " in text, (name, flag)


def test_defaults_per_subcommand_and_the_form_before_subcommands():
    a = parse("bench", "multi", "four-robots-mpc", "--jobs", "2")
    assert (a.subcommand, a.seeds, a.first_seed, a.jobs) == ("multi", 100, 0, 2)
    b = parse("bench", "arm")
    assert (b.seeds, b.scenarios) == (20, ["two-link-arm", "baxter-4dof", "baxter-7dof"])
    old = parse("bench", "single-robot", "--seeds", "3", "--out", "x")
    assert (old.subcommand, old.scenarios, old.seeds, old.out) == ("planner", ["single-robot"],
                                                                    3, "x")
    assert old.command_line == "cbfrrt bench planner single-robot --seeds 3"
    assert parse("bench", "--seeds", "2", "unicycle").scenarios == ["unicycle"]


@pytest.mark.parametrize("argv,words", [
    (["bench", "mpc", "--seeds", "3"], "--seeds does not apply"),
    (["bench", "planner", "--jobs", "2"], "--jobs does not apply"),
    (["bench", "loop", "--seeds", "0"], "must be >= 1"),
    (["bench"], "SUBCOMMAND"),
    (["bench", "qp", "--bogus"], "unrecognized"),
])
def test_usage_errors_are_one_line_exit_2(argv, words, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and words in err, err
    assert len(err.strip().splitlines()) == 1 and "--help" in err


@pytest.mark.parametrize("argv", [["bench", "--help"], ["bench", "loop", "--help"]])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    out = capsys.readouterr().out
    assert e.value.code == 0
    assert ("revision" in out) if len(argv) == 2 else ("--repeats" in out and "--report" in out)


def test_bad_input_before_work(tmp_path, capsys):
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "notes.txt").write_text("x")
    assert main(["bench", "mpc", "--steps", "5", "--out", str(keep)]) == 2
    assert main(["bench", "arm", "single-robot"]) == 2
    assert main(["bench", "mpc", "--report", str(tmp_path / "perf.txt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("cbfrrt: error:") for line in err), err
    assert (keep / "notes.txt").read_text() == "x"


def test_mpc_writes_out_and_its_report_section(tmp_path, capsys):
    report = tmp_path / "performance.md"
    report.write_text("# Performance\n\nkept\n")
    out = tmp_path / "mpc"
    for _ in range(2):  # the second run replaces its section and its output
        assert main(["bench", "mpc", "--steps", "20", "--out", str(out),
                     "--report", str(report)]) == 0
    printed = capsys.readouterr().out
    assert "== 1 robot, 8 circles" in printed and "== 4 robots" in printed
    text = report.read_text()
    assert text.startswith("# Performance\n\nkept\n")
    assert text.count(SECTION_BEGIN.format(key="cbfrrt bench mpc --steps 20")) == 1
    res = json.loads((out / "results.json").read_text())
    assert res["command"] == "cbfrrt bench mpc --steps 20" and "== 4 robots" in res["printed"]


def test_qp_one_plan(tmp_path, capsys):
    out = tmp_path / "qp"
    assert main(["bench", "qp", "single-robot", "--set", "planner.max_iterations=60",
                 "--max-instances", "50", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    q = res["qp_instances"]["single-robot"]
    assert q["compared"] <= 50 and q["backends"]["daqp"]["max_abs_diff_vs_daqp"] in (0.0, None)
    assert "| single-robot" in capsys.readouterr().out


def test_replace_section_keeps_the_rest():
    text = replace_section("a\n", "k", "one")
    assert text.startswith("a\n\n") and "one" in text
    again = replace_section(text + "b\n", "k", "two")
    assert "one" not in again and "two" in again and again.endswith("b\n")

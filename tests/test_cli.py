"""The `ive compare` and `ive report` commands: thin wrappers, checked end to end on a tiny comparison."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from ive.cli import app

runner = CliRunner()


def test_compare_then_report_from_the_command_line(tmp_path: Path):
    out = tmp_path / "cmp"
    args = ["compare", "--methods", "ive,random", "--seeds", "1", "--steps", "3", "--workers", "0", "--out", str(out)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "| ive" in result.output and "| random" in result.output
    for name in ("table.md", "table.csv", "report.html", "growth.png", "comparison.json"):
        assert (out / name).is_file(), name
    again = runner.invoke(app, [*args, "--no-report"])
    assert again.exit_code == 0, again.output
    report = runner.invoke(app, ["report", str(out / "ive" / "seed0")])
    assert report.exit_code == 0, report.output
    assert Path(report.output.strip().splitlines()[-1]).name == "report.html"


def test_compare_rejects_an_unknown_method_in_one_line(tmp_path: Path):
    result = runner.invoke(app, ["compare", "--methods", "ive,smart", "--steps", "3", "--out", str(tmp_path / "x")])
    assert result.exit_code == 2
    assert "smart" in result.output and "Traceback" not in result.output

"""`ive compare --downstream` as a user runs it: the comparison's runs, then a world model and a policy trained
on each, their table beside the exploration table, and a report that shows both; rerunning resumes."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

pytest.importorskip("torch", reason="the downstream models need the extra 'learn' (torch)")
pytest.importorskip("diffusers", reason="the policy needs the extra 'learn' (diffusers)")
pytest.importorskip("pytorch_msssim", reason="the world model needs the extra 'learn' (pytorch-msssim)")

from ive.cli import app  # noqa: E402


@pytest.mark.slow
def test_compare_with_downstream_trains_on_every_run_and_the_report_shows_it(tmp_path):
    out = tmp_path / "cmp"
    command = ["compare", "--methods", "ive,random", "--seeds", "1", "--steps", "12", "--episode-length", "6"]
    command += ["--workers", "0", "--out", str(out), "--downstream", "--downstream-tiny"]
    first = CliRunner().invoke(app, command)
    assert first.exit_code == 0, first.output

    summary = json.loads((out / "downstream" / "downstream.json").read_text())
    assert summary["methods"] == ["ive", "random"]
    assert {row["method"] for row in summary["wm"]} == {"ive", "random"}
    assert {row["method"] for row in summary["bc"]} == {"ive", "random"}
    table = (out / "downstream" / "table.md").read_text()
    assert "| ive | 0 |" in table and "| random | 0 |" in table and "WM SSIM" in table
    assert "WM SSIM" in first.output  # the downstream table is printed after the exploration one

    page = (out / "report.html").read_text()
    assert "Downstream models" in page and "World model: held-out transitions" in page

    again = CliRunner().invoke(app, command)  # everything is finished: loaded, not retrained
    assert again.exit_code == 0, again.output
    rerun = json.loads((out / "downstream" / "downstream.json").read_text())
    for before, after in zip(summary["wm"], rerun["wm"], strict=True):
        for key in ("pred_ssim", "skill", "predictor_seconds", "decoder_seconds"):
            assert after[key] == before[key], key
    for before, after in zip(summary["bc"], rerun["bc"], strict=True):
        assert after["goal"]["train_seconds"] == before["goal"]["train_seconds"]
        assert after["goal"]["rollouts"] == before["goal"]["rollouts"]


def test_downstream_compare_on_a_directory_that_is_not_a_comparison_is_a_plain_error(tmp_path):
    result = CliRunner().invoke(app, ["downstream", "compare", str(tmp_path)])
    assert result.exit_code == 2, result.output
    assert "comparison.json" in " ".join(result.output.split())

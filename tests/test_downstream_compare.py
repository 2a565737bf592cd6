"""`ive compare --downstream` as a user runs it: the comparison's runs, then the downstream protocol on them (its
tables beside the exploration table, and in the report); rerunning resumes."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

pytest.importorskip("torch", reason="the downstream models need the extra 'learn' (torch)")
pytest.importorskip("diffusers", reason="the policy needs the extra 'learn' (diffusers)")
pytest.importorskip("pytorch_msssim", reason="the world model needs the extra 'learn' (pytorch-msssim)")

from ive.cli import app  # noqa: E402


@pytest.mark.slow
def test_compare_with_downstream_runs_the_protocol_on_every_run_and_the_report_shows_it(tmp_path):
    out = tmp_path / "cmp"
    command = ["compare", "--methods", "ive,random", "--seeds", "1", "--steps", "16", "--episode-length", "8"]
    command += ["--workers", "0", "--out", str(out), "--downstream", "--downstream-tiny"]
    first = CliRunner().invoke(app, command)
    assert first.exit_code == 0, first.output

    summary = json.loads((out / "downstream" / "downstream.json").read_text())
    assert summary["methods"] == ["ive", "random", "planner demos"]
    titles = [t["title"] for t in summary["tables"]]
    assert any(t.startswith("Goal-conditioned success, spatial action maps") for t in titles)
    assert any(t.startswith("World model on the structured set") for t in titles)
    assert "oracle replay (no learning)" in first.output  # the downstream tables follow the exploration one

    page = (out / "report.html").read_text()
    assert "Downstream models" in page and "Goal-conditioned success" in page

    jobs = json.loads((out / "downstream" / "results.json").read_text())["jobs"]
    again = CliRunner().invoke(app, command)  # everything is finished: read back, not retrained
    assert again.exit_code == 0, again.output
    assert json.loads((out / "downstream" / "results.json").read_text())["jobs"] == jobs


def test_downstream_compare_on_a_directory_that_is_not_a_comparison_is_a_plain_error(tmp_path):
    result = CliRunner().invoke(app, ["downstream", "compare", str(tmp_path)])
    assert result.exit_code == 2, result.output
    assert "comparison.json" in " ".join(result.output.split())

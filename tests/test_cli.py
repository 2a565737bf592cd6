"""The `ive compare`, `ive report` and `ive runs steps` commands: thin wrappers, checked end to end on tiny runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ive.cli import app
from ive.methods import config_for, explore
from ive.runs.store import RunStore

runner = CliRunner()


@pytest.mark.slow
def test_compare_then_report_from_the_command_line(tmp_path: Path):
    out = tmp_path / "cmp"
    args = ["compare", "--methods", "ive,random", "--seeds", "1", "--steps", "3", "--workers", "0", "--out", str(out)]
    args += ["--empowerment-states", "2"]  # the path at a small size (the default 16 costs most of this test)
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


def test_runs_steps_prints_each_interaction_with_its_poses(tmp_path: Path):
    out = tmp_path / "run"
    explore(config_for("random", steps=3, save_frames=False), out)
    result = runner.invoke(app, ["runs", "steps", str(out)])
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in result.output.splitlines()]
    with RunStore.open(out / "run.sqlite") as store:
        steps = list(store.steps())
    assert [r["step"] for r in records] == [s.step for s in steps] == [0, 1, 2]
    for record, step in zip(records, steps, strict=True):
        assert set(record["poses"]) == set(step.poses) and step.poses
        for name, pose in step.poses.items():
            assert record["poses"][name] == {
                "position": list(pose.position), "orientation": list(pose.orientation), "extent": list(pose.extent)
            }  # fmt: skip
    missing = runner.invoke(app, ["runs", "steps", str(tmp_path / "nothing")])
    assert missing.exit_code == 2 and "no run store" in missing.output and "Traceback" not in missing.output

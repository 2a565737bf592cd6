"""Runs on disk, as a hostile user meets them (issue 22): a config.json changed behind a run's back, stores that
are not ive's, a disk that fills up mid-run, and --out names, plugins and options that once traced back. Each ends
in one line and the right exit code, creates nothing it should not, and loses nothing a resume cannot finish."""

from __future__ import annotations

import json
import os
import resource
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ive.cli import app
from ive.methods import config_for, explore
from ive.runs.store import RunStore

runner = CliRunner()


def invoke(*args: str, env: dict | None = None):
    return runner.invoke(app, list(args), env=env)


def one_line(result) -> str:
    return " ".join(result.output.split())


@pytest.fixture()
def run(tmp_path: Path) -> Path:
    out = tmp_path / "run"
    explore(config_for("random", steps=6, episode_length=3, seed=1, save_frames=False), out)
    return out


def steps_of(out: Path) -> list:
    with RunStore.open(out / "run.sqlite") as store:
        return [(s.step, s.skill, s.eval_graph) for s in store.steps()]


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda c: {**c, "seed": 5}, "seed"),
        (lambda c: {**c, "episode_length": 2}, "episode_length"),
        (lambda c: {**c, "steps": 9}, "steps"),
        (lambda c: {}, "in the run"),
    ],
    ids=["seed", "episode-length", "steps", "emptied"],
)
def test_a_changed_config_json_is_refused_on_resume_naming_the_field(run: Path, change, field: str):
    before = steps_of(run)
    meta = sqlite3.connect(run / "run.sqlite").execute("SELECT key, value FROM meta ORDER BY key").fetchall()
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(change(config)))
    result = invoke("explore", "--resume", str(run))
    assert result.exit_code == 2, result.output
    text = one_line(result)
    assert "is not the config this run ran with" in text and field in text and "Traceback" not in text
    assert steps_of(run) == before  # the store was not touched
    assert sqlite3.connect(run / "run.sqlite").execute("SELECT key, value FROM meta ORDER BY key").fetchall() == meta
    (run / "config.json").write_text(json.dumps(config))  # put back, the run resumes as itself
    assert invoke("explore", "--resume", str(run)).exit_code == 0


def _foreign_store(out: Path) -> None:
    for path in out.glob("run.sqlite*"):
        path.unlink()
    db = sqlite3.connect(out / "run.sqlite")
    for table in ("meta", "episodes", "cycles", "steps", "model_calls"):
        db.execute(f"CREATE TABLE {table} (x INTEGER)")  # the right names, other columns
    db.commit()
    db.close()


@pytest.mark.parametrize(
    "command",
    [
        ["report", "{run}"],
        ["runs", "evaluate", "{run}"],
        ["runs", "steps", "{run}"],
        ["explore", "--resume", "{run}"],
        ["view", "{run}", "--port", "0"],
        ["export", "{run}", "--out", "{tmp}/dataset"],
    ],  # fmt: skip
    ids=lambda c: " ".join(c[:2]),
)
def test_a_store_with_the_right_tables_but_other_columns_is_named_as_foreign(run: Path, tmp_path: Path, command):
    if command[0] == "export":
        pytest.importorskip("pyarrow", reason="ive export needs the extra 'learn' (pyarrow)")
    _foreign_store(run)
    result = invoke(*(part.replace("{run}", str(run)).replace("{tmp}", str(tmp_path)) for part in command))
    assert result.exit_code == 2, result.output
    assert "is not a run store written by this ive" in one_line(result)


def test_a_garbage_store_is_named_as_unreadable(run: Path):
    for path in run.glob("run.sqlite*"):
        path.unlink()
    (run / "run.sqlite").write_bytes(b"not a database " * 200)
    for command in (["report", str(run)], ["runs", "steps", str(run)], ["view", str(run), "--port", "0"]):
        result = invoke(*command)
        assert result.exit_code == 2, (command, result.output)
        assert "not a readable run store" in one_line(result)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE as Linux applies it")
def test_a_full_disk_stops_the_run_in_one_line_and_a_resume_finishes_it_as_the_uninterrupted_run(tmp_path: Path):
    """The process's file-size limit (as `ulimit -f`) stands for a full disk: the write the limit refuses stops
    the run with one line saying what is stored; a resume without the limit ends as the run that never stopped."""
    out, whole = tmp_path / "limited", tmp_path / "whole"
    command = [sys.executable, "-m", "ive.cli", "explore", "--agent", "random", "--steps", "60", "--no-frames"]

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (96 * 1024, resource.RLIM_INFINITY))

    env = {**os.environ, "COLUMNS": "200"}
    stopped = subprocess.run([*command, "--out", str(out)], preexec_fn=limited, capture_output=True, text=True,
                             env=env, timeout=300)  # fmt: skip
    assert stopped.returncode == 1, stopped.stderr
    errors = [line for line in stopped.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "disk full" in errors[0] and "interactions stored" in errors[0], stopped.stderr
    assert f"ive explore --resume {out}" in " ".join(stopped.stderr.split())
    assert "Traceback" not in stopped.stderr
    stored = len(steps_of(out))
    assert 0 < stored < 60
    resumed = subprocess.run([*command[:4], "--resume", str(out)], capture_output=True, text=True, env=env,
                             timeout=300)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    subprocess.run([*command, "--out", str(whole)], check=True, capture_output=True, env=env, timeout=300)
    assert steps_of(out) == steps_of(whole)  # nothing lost, nothing duplicated, the same run


def test_out_names_that_cannot_be_directories_are_one_line_errors(tmp_path: Path):
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    too_long = tmp_path / ("n" * 300)
    cases = [
        (["compare", "--methods", "random", "--seeds", "1", "--steps", "2", "--out", str(a_file)], "is a file"),
        (["compare", "--methods", "random", "--seeds", "1", "--steps", "2", "--out", str(too_long)], "too long"),
        (["explore", "--agent", "random", "--steps", "2", "--out", str(too_long)], "too long"),
        (
            [
                "compare",
                "--methods",
                "random",
                "--seeds",
                "1",
                "--steps",
                "2",
                "--workers",
                "-1",
                "--out",
                str(tmp_path / "c"),
            ],
            "--workers must be 0",
        ),  # fmt: skip
    ]
    for args, message in cases:
        result = invoke(*args)
        assert result.exit_code == 2, (args, result.output)
        assert message in one_line(result), (args, result.output)
    assert not (tmp_path / "c").exists()


def test_a_plugin_tool_whose_factory_raises_is_refused_before_anything_is_created(tmp_path: Path):
    (tmp_path / "broken_tool.py").write_text(
        "from ive.tools import register_tool\n\n"
        "def factory(workspace):\n    raise RuntimeError('this factory is broken')\n\n"
        "register_tool('broken', factory)\n"
    )
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "IVE_PLUGINS": "broken_tool", "COLUMNS": "200"}
    args = [
        "explore",
        "--agent",
        "random",
        "--steps",
        "2",
        "--tools",
        "relation,grid,arrange,broken",
        "--out",
        str(out),
    ]
    result = subprocess.run([sys.executable, "-m", "ive.cli", *args], capture_output=True, text=True, env=env)
    assert result.returncode == 2, result.stderr
    assert "the tool 'broken' could not be built: RuntimeError: this factory is broken" in result.stderr
    assert "Traceback" not in result.stderr and not out.exists()  # nothing created: a rerun is not refused


@pytest.mark.slow
def test_a_plugin_that_raises_keyboard_interrupt_on_import_is_a_broken_plugin_not_a_traceback(tmp_path: Path):
    (tmp_path / "interrupting.py").write_text("raise KeyboardInterrupt\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "IVE_PLUGINS": "interrupting", "COLUMNS": "200"}
    args = ["explore", "--agent", "random", "--steps", "2", "--out", str(tmp_path / "run")]
    result = subprocess.run([sys.executable, "-m", "ive.cli", *args], capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stderr  # nothing needed the plugin: the run goes on
    assert "the plugin 'interrupting'" in result.stderr and "KeyboardInterrupt" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.slow
def test_a_ray_address_where_no_cluster_runs_is_a_one_line_error(tmp_path: Path):
    pytest.importorskip("ray", reason="the extra 'ray' is not installed")
    args = ["compare", "--methods", "random", "--seeds", "1", "--steps", "2", "--ray-address", "auto"]
    result = invoke(*args, "--out", str(tmp_path / "c"), env={"RAY_ADDRESS": ""})
    assert result.exit_code == 2, result.output
    assert "no Ray cluster answers" in one_line(result) and "ray start --head" in one_line(result)

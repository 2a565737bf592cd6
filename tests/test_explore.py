"""End-to-end runs of the IVE loop: the run store, `ive runs steps`, resume after kill -9, ablations."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ive.cli import app
from ive.methods import config_for, explore
from ive.runs.config import ConfigError, ExploreConfig
from ive.runs.store import RunStore
from ive.runs.summary import read_metrics
from ive.scene import SceneGraph, parse_recorded

runner = CliRunner()


def cycles_of(out: Path) -> list[dict]:
    with RunStore.open(out / "run.sqlite") as store:
        return [c.record for c in store.cycles()]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "ive"
    explore(config_for("ive", steps=8, episode_length=5), out)
    return out


def test_a_short_run_writes_a_complete_run_directory(short_run: Path):
    for name in ("config.json", "run.sqlite", "metrics.json", "growth.png", "entropy.png"):
        assert (short_run / name).is_file(), name
    metrics = json.loads((short_run / "metrics.json").read_text())
    assert metrics["interactions"] == 8
    assert metrics["episodes"] == 2  # episode_length 5: a new seeded layout after 5 interactions
    assert metrics["offline"] is True and metrics["method"] == "ive"
    assert len(metrics["growth_curve"]) == 8
    assert 1 <= metrics["unique_scene_graphs"] <= 10
    frames = sorted(p.name for p in (short_run / "frames").iterdir())
    assert "step00000_top.png" in frames and "step00007_front.png" in frames
    assert "episode001_start_top.png" in frames


def test_every_interaction_records_graphs_poses_skills_and_the_plan(short_run: Path):
    with RunStore.open(short_run / "run.sqlite") as store:
        steps = list(store.steps())
        episodes = store.episodes()
        cycles = list(store.cycles())
    assert [s.step for s in steps] == list(range(8))
    assert [e.first_step for e in episodes] == [0, 5]
    for step in steps:
        parse_recorded(step.eval_graph)
        parse_recorded(step.agent_graph)  # the agent's own, finer vocabulary
        assert set(step.poses) == {"yellow block", "white heart", "blue ring", "red round", "green star"}
        assert step.skill != "none"
    first = cycles[0].record
    assert first["attempts"] and first["executed"]
    assert first["source"] in ("approved", "fallback:arrange", "declutter")


def test_the_store_reads_one_interaction_by_its_number(short_run: Path):
    with RunStore.open(short_run / "run.sqlite") as store:
        steps = list(store.steps())
        assert [store.step(s.step) for s in steps] == steps
        assert store.step(len(steps)) is None and store.step(-1) is None


def test_read_metrics_reads_a_finished_run_and_nothing_else(short_run: Path, tmp_path: Path):
    assert read_metrics(short_run) == json.loads((short_run / "metrics.json").read_text())
    assert read_metrics(short_run)["interactions"] == 8
    assert read_metrics(tmp_path) is None  # no metrics.json: a run that has not finished
    (tmp_path / "metrics.json").write_text('{"interactions": 8')  # cut short while being written
    assert read_metrics(tmp_path) is None


def test_runs_steps_prints_one_json_line_per_interaction(short_run: Path):
    result = runner.invoke(app, ["runs", "steps", str(short_run)])
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.output.splitlines()]
    assert len(lines) == 8
    first = lines[0]
    for key in ("step", "episode", "agent_graph", "eval_graph", "poses", "skills", "outcomes"):
        assert key in first
    pose = next(iter(first["poses"].values()))
    assert len(pose["position"]) == 3 and len(pose["orientation"]) == 4 and len(pose["extent"]) == 3


@pytest.mark.slow
def test_resume_after_kill_minus_nine_loses_and_duplicates_nothing(tmp_path: Path):
    out = tmp_path / "killed"
    total = 120  # seconds of work: a busy test process cannot miss the whole run between two polls
    command = [sys.executable, "-m", "ive.cli", "explore", "--steps", str(total), "--out", str(out), "--no-frames"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if (out / "run.sqlite").exists() and _steps(out) >= 3:
            break
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    done = _steps(out)
    assert 3 <= done < total, "the run must be killed part-way"
    result = runner.invoke(app, ["explore", "--resume", str(out)])
    assert result.exit_code == 0, result.output
    with sqlite3.connect(out / "run.sqlite") as db:
        steps = [row[0] for row in db.execute("SELECT step FROM steps ORDER BY step")]
        cycles = [row[0] for row in db.execute("SELECT cycle FROM cycles")]
    assert steps == list(range(total))
    assert len(cycles) == len(set(cycles))
    assert json.loads((out / "metrics.json").read_text())["interactions"] == total


def _steps(out: Path) -> int:
    try:
        with sqlite3.connect(out / "run.sqlite") as db:
            return db.execute("SELECT COUNT(*) FROM steps").fetchone()[0]
    except sqlite3.Error:
        return 0


def test_resume_restores_the_world_where_it_was_left(tmp_path: Path):
    out = tmp_path / "run"
    explore(config_for("ive", steps=4, save_frames=False), out)
    with RunStore.open(out / "run.sqlite") as store:
        store.set_meta("config", {**store.config, "steps": 6})
        last = list(store.steps())[-1]
    from ive.methods import LoopSession, RunContext, make_world
    from ive.runs import Recorder

    config = config_for("ive", steps=6, save_frames=False)
    world = make_world(config.world, config.seed)
    with RunStore.open(out / "run.sqlite") as store:
        context = RunContext(config, out, store, world, Recorder(config, out, store, world))
        with LoopSession(context) as session:
            session.restore()
    poses = world.object_poses()
    world.close()
    for name, pose in last.poses.items():
        assert poses[name].position == pytest.approx(pose.position, abs=2e-3)


@pytest.mark.parametrize(
    ("flags", "check"),
    [
        (["--no-verifier"], lambda cycles: all(a["verdict"] is None for c in cycles for a in c["attempts"])),
        (["--no-memory"], lambda cycles: all(c["retrieved"] == [] for c in cycles)),
        (["--explorer", "rule"], lambda cycles: all(c["attempts"][0]["reasoning"].startswith("rule") for c in cycles)),
        (
            ["--agent", "random"],
            lambda cycles: all(len(c["executed"]) == 1 and c["source"] == "unverified" for c in cycles),
        ),
    ],
)
def test_each_ablation_flag_changes_the_loop_as_documented(tmp_path: Path, flags, check):
    out = tmp_path / "ablation"
    result = runner.invoke(app, ["explore", "--steps", "4", "--out", str(out), "--no-frames", *flags])
    assert result.exit_code == 0, result.output
    cycles = cycles_of(out)
    assert cycles and check(cycles)


def test_the_full_agent_retrieves_and_verifies(short_run: Path):
    cycles = cycles_of(short_run)
    assert any(c["retrieved"] for c in cycles[1:])
    assert all(a["verdict"] is not None for c in cycles for a in c["attempts"] if a["skills"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--steps", "0"], "steps must be between 1 and 1,000,000, got 0"),
        (["--agent", "smart"], "unknown method 'smart'; expected one of ive, random"),
        (["--explorer", "vlm"], "needs a model"),
        (["--resume", "/nonexistent/run"], "no config file"),
    ],
)
def test_bad_arguments_get_a_one_line_error(tmp_path: Path, args, message):
    result = runner.invoke(app, ["explore", "--out", str(tmp_path / "x"), *args])
    assert result.exit_code == 2
    assert message in result.output
    assert "Traceback" not in result.output


def test_config_rejects_unknown_fields():
    with pytest.raises(ConfigError, match="unknown config fields: colour"):
        ExploreConfig.from_dict({"colour": "red"})


def test_the_rule_explorer_never_stacks_an_object_onto_its_own_stack():
    from ive.agent.baselines import RuleExplorer
    from ive.agent.types import ExplorerContext

    current = SceneGraph.parse(
        "Nodes: a, b, c\nRelations: <a, Stacked On, b>, <b, Stacked On, c>", objects=["a", "b", "c"]
    )
    explorer = RuleExplorer(["a", "b", "c"])
    for seed in range(200):
        explorer.reseed(seed)
        proposal = explorer.propose(ExplorerContext(current=current, observation=None))
        assert proposal.desired is not None and proposal.skills
        skill = proposal.skills[0]
        assert not (skill.tool == "relation" and skill.args == ("Stacked On", "b") and skill.obj == "a")


def test_the_symbolic_verifier_rejects_what_the_action_tools_cannot_plan():
    from ive.agent.symbolic import SkillEffectModel, SymbolicVerifier, ToolFeasibility
    from ive.agent.types import Proposal, VerifierContext
    from ive.perception import describe_relations
    from ive.sim import TabletopEnv
    from ive.tools import DEFAULT_TOOLS, ActionTools

    with TabletopEnv(preset="vima5", seed=0) as env:
        tools = ActionTools(env, env.workspace, seed=0)
        assert tools.execute(DEFAULT_TOOLS.skill("relation", "green star", "Stacked On", "yellow block")).succeeded
        observation = env.observe()
        current = describe_relations(observation, env.objects)
        verifier = SymbolicVerifier(SkillEffectModel(), feasible=ToolFeasibility(tools.plan, env.workspace))
        covered = DEFAULT_TOOLS.skill("relation", "white heart", "Stacked On", "yellow block")
        verdict = verifier.verify(VerifierContext(current, observation, Proposal(None, (covered,), ""), ()))
        assert not verdict.approved and "cannot carry it out" in verdict.reason
        free = DEFAULT_TOOLS.skill("relation", "white heart", "Stacked On", "green star")
        assert verifier.verify(VerifierContext(current, observation, Proposal(None, (free,), ""), ())).approved


def test_a_random_scene_keeps_its_objects_across_episodes(tmp_path: Path):
    config = config_for("ive", preset=None, n_objects=4, seed=3, steps=4, episode_length=2, save_frames=False)
    explore(config, tmp_path / "random-scene")
    with RunStore.open(tmp_path / "random-scene" / "run.sqlite") as store:
        episodes = store.episodes()
        steps = list(store.steps())
    assert len(episodes) == 2 and episodes[0].seed != episodes[1].seed
    names = {frozenset(e.poses) for e in episodes} | {frozenset(s.poses) for s in steps}
    assert len(names) == 1 and len(next(iter(names))) == 4


def test_names_with_capitals_and_hyphens_survive_a_run_and_its_summary(tmp_path: Path):
    from ive.sim import ObjectSpec, TabletopEnv

    objects = [ObjectSpec("L-shaped block", "red"), ObjectSpec("letter E", "green"), ObjectSpec("block", "blue")]
    names = {"red L-shaped block", "green letter E", "blue block"}
    with TabletopEnv(objects=objects, seed=4) as world:
        result = explore(config_for("random", steps=6, save_frames=False), tmp_path / "names", robot=world)
    with RunStore.open(tmp_path / "names" / "run.sqlite") as store:
        steps = list(store.steps())
    for step in steps:
        assert set(SceneGraph.parse(step.eval_graph).nodes) == names  # parsed without an object list
        assert set(parse_recorded(step.agent_graph).nodes) == names
        assert set(step.poses) == names
    assert result.metrics["unique_scene_graphs"] >= 1
    lines = runner.invoke(app, ["runs", "steps", str(tmp_path / "names")]).output.splitlines()
    assert "red L-shaped block" in json.loads(lines[0])["eval_graph"]

"""Evaluating recorded runs again: every oracle from logged poses, and empowerment by sampling the simulator."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ive.cli import app
from ive.methods import config_for, explore
from ive.methods.evaluate import LoggedRun, evaluate, oracle_metrics, sampled_empowerment
from ive.runs.store import RunStore
from ive.scene.graph import NEAR, Relation, SceneGraph
from ive.sim.oracle import ORACLES
from ive.world import ObjectPose, Workspace

runner = CliRunner()


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """One seed explored twice, recorded under two oracles (the agent never sees the oracle: same run)."""
    root = tmp_path_factory.mktemp("evaluate")
    made = {}
    for oracle in ("coarse", "fine"):
        made[oracle] = root / oracle
        explore(config_for("ive", steps=12, episode_length=6, oracle=oracle, save_frames=False), made[oracle])
    return made


@pytest.mark.slow
def test_recomputing_under_an_oracle_gives_what_a_run_recorded_with_it(runs):
    coarse, fine = (LoggedRun.read(runs[name]) for name in ("coarse", "fine"))
    assert [s.skill for s in coarse.steps] == [s.skill for s in fine.steps]
    recorded = json.loads((runs["fine"] / "metrics.json").read_text())
    again = oracle_metrics(coarse, ["fine", "coarse"])
    for key in ("unique_scene_graphs", "state_entropy", "growth_curve", "entropy_curve", "information_gain"):
        assert again["fine"][key] == pytest.approx(recorded[key]), key
    own = json.loads((runs["coarse"] / "metrics.json").read_text())
    assert again["coarse"]["unique_scene_graphs"] == own["unique_scene_graphs"]
    assert again["coarse"]["growth_curve"] == own["growth_curve"]


@pytest.mark.slow
def test_runs_evaluate_writes_every_oracle_into_metrics_json(runs):
    result = runner.invoke(app, ["runs", "evaluate", str(runs["coarse"]), "--empowerment-states", "2",
                                 "--empowerment-skills", "3"])  # fmt: skip
    assert result.exit_code == 0, result.output
    metrics = json.loads((runs["coarse"] / "metrics.json").read_text())
    applying = set(ORACLES) - {"tangram", "tangram-contact"}  # a vima5 run: the tangram's oracles do not apply
    assert set(metrics["oracles"]) == applying
    assert metrics["empowerment_sampled"]["states"] == 2 and metrics["empowerment_sampled"]["skills_per_state"] == 3
    assert metrics["interactions"] == 12  # what was there stays
    for name in applying:
        assert f"| {name} | {metrics['oracles'][name]['unique_scene_graphs']} |" in result.output
    bad = runner.invoke(app, ["runs", "evaluate", str(runs["coarse"]), "--oracle", "finest"])
    assert bad.exit_code == 2 and "unknown oracle 'finest'" in bad.output
    assert runner.invoke(app, ["runs", "evaluate", str(runs["coarse"].parent / "nothing")]).exit_code == 2


class Toy:
    """A world of two objects and a counter: each pick-place sets what the evaluation graph shows."""

    objects = ("a", "b")
    workspace = Workspace()

    def __init__(self) -> None:
        self.last = ""

    def reset(self, seed=None):
        self.last = ""

    def observe(self):
        raise AssertionError("the toy is acted in through `execute`, not perceived")

    def pick_place(self, pick_xy, place_xy, rotation=0.0):
        raise AssertionError("the toy is acted in through `execute`")

    def object_poses(self):
        box = ObjectPose((0.5, 0.0, 0.01), (0, 0, 0, 1), (0.45, -0.05, 0.0), (0.55, 0.05, 0.02))
        return {"a": box, "b": box}

    def evaluation_graph(self, oracle=None):
        return SceneGraph(["a", "b", *([self.last] if self.last else [])], [Relation("a", NEAR, "b")])

    def restore_poses(self, poses):
        self.last = ""

    def close(self):
        pass


def toy_run(tmp_path: Path) -> LoggedRun:
    out = tmp_path / "toy"
    explore(config_for("random", steps=4, save_frames=False), out)
    return LoggedRun.read(out)


def test_sampled_empowerment_is_log_k_where_every_skill_leads_somewhere_else(tmp_path):
    run = toy_run(tmp_path)
    executed: list[str] = []

    def distinct(world, skill, seed):
        world.last = str(skill)  # each skill its own outcome
        executed.append(str(skill))

    result = sampled_empowerment(run, states=3, skills=8, oracles=["coarse"], world=Toy(), execute=distinct)
    per_state = [executed[i : i + 8] for i in range(0, 24, 8)]
    expected = sum(math.log(len(set(skills))) for skills in per_state) / 3  # log K, K the distinct skills drawn
    assert result["by_oracle"]["coarse"] == pytest.approx(expected)
    assert expected > 0


def test_sampled_empowerment_is_zero_where_nothing_can_move(tmp_path):
    run = toy_run(tmp_path)

    def nothing(world, skill, seed):
        pass

    result = sampled_empowerment(run, states=3, skills=8, oracles=["coarse"], world=Toy(), execute=nothing)
    assert result == {"states": 3, "skills_per_state": 8, "by_oracle": {"coarse": 0.0}}


@pytest.mark.slow
def test_sampled_empowerment_in_the_simulator_is_seeded_and_bounded(runs):
    run = LoggedRun.read(runs["coarse"])
    first = sampled_empowerment(run, states=2, skills=4, oracles=["coarse", "fine"])
    assert first == sampled_empowerment(run, states=2, skills=4, oracles=["coarse", "fine"])
    for value in first["by_oracle"].values():
        assert 0.0 <= value <= math.log(4) + 1e-9
    with RunStore.open(runs["coarse"] / "run.sqlite") as store:
        assert store.count_steps() == 12  # the run itself is untouched


def test_evaluating_a_directory_that_holds_no_run_says_so(tmp_path):
    with pytest.raises(ValueError, match="no run store"):
        evaluate(tmp_path)

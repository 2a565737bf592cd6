"""The downstream protocol end to end at its CI size, as `ive downstream run --tiny` runs it: runs, test sets fixed
before any training (and the same whatever explorers join), every job, the tables with every baseline, resume,
and plain errors."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from typer.testing import CliRunner

torch = pytest.importorskip("torch", reason="the downstream models need the extra 'learn' (torch)")
pytest.importorskip("diffusers", reason="the policy needs the extra 'learn' (diffusers)")
pytest.importorskip("pytorch_msssim", reason="the world model needs the extra 'learn' (pytorch-msssim)")

from ive.cli import app  # noqa: E402
from ive.downstream import DownstreamError  # noqa: E402
from ive.downstream.protocol import Job, ProtocolConfig, plan_jobs, run_protocol  # noqa: E402


@pytest.fixture(scope="module")
def protocol(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("protocol") / "out"
    result = CliRunner().invoke(app, ["downstream", "run", "--tiny", "--workers", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output  # two processes: the pool, the codec job first, then the rest
    return out


@pytest.mark.slow
def test_the_tiny_protocol_writes_both_tables_with_every_baseline(protocol):
    report = (protocol / "downstream.md").read_text()
    for needle in ("chance (no learning)", "oracle replay (no learning)", "planner demos", "goal-free",
                   "Fisher", "World model on the neutral set", "World model on the structured set", "shuffled",
                   "trained on A", "Data scaling, world model", "The goal sets", "Cost"):  # fmt: skip
        assert needle in report, needle
    results = json.loads((protocol / "results.json").read_text())
    keys = set(results["jobs"])
    assert any(k.startswith("wm-ive") for k in keys) and any(k.startswith("bc-random") for k in keys)
    assert any("retrieval" in k for k in keys) and any(k.startswith("bc-control") for k in keys)
    assert (protocol / "scaling_bc.png").read_bytes()[:4] == b"\x89PNG"
    page = CliRunner().invoke(app, ["report", str(protocol)])  # ive report on the protocol's directory
    assert page.exit_code == 0, page.output
    html = (protocol / "report.html").read_text()
    assert "Downstream protocol report" in html and "oracle replay (no learning)" in html
    for result in results["jobs"].values():
        assert result["cpu_seconds"] > 0
        for test in result.get("tests", {}).values():
            if "successes" in test:
                assert 0 <= test["successes"] <= test["trials"] and len(test["rollouts"]) == test["trials"]


@pytest.mark.slow
def test_a_rerun_reads_every_finished_job_back(protocol):
    before = json.loads((protocol / "results.json").read_text())
    again = CliRunner().invoke(app, ["downstream", "run", "--tiny", "--workers", "1", "--out", str(protocol)])
    assert again.exit_code == 0, again.output
    after = json.loads((protocol / "results.json").read_text())
    assert after["jobs"] == before["jobs"]  # nothing retrained, nothing re-tested


@pytest.mark.slow
def test_report_only_trains_nothing_and_says_the_tables_are_partial(protocol):
    def report_only() -> str:
        result = CliRunner().invoke(app, ["downstream", "run", "--tiny", "--report-only", "--out", str(protocol)])
        assert result.exit_code == 0, result.output
        return (protocol / "downstream.md").read_text()

    planned = len(list((protocol / "jobs").glob("*.json")))
    job = sorted((protocol / "jobs").glob("bc-*.json"))[0]
    aside = job.rename(job.with_name("aside"))
    try:
        assert f"Partial: {planned - 1} of {planned} jobs finished" in report_only()
        assert not job.exists()  # not trained again
    finally:
        aside.rename(job)
    assert "Partial" not in report_only()


@pytest.mark.slow
def test_the_test_sets_do_not_depend_on_which_explorers_join(protocol, tmp_path):
    """The goals come from the test seed and the layouts alone: a protocol over only the random explorer's runs
    builds the same goal sets as the one over ive and random."""
    config = ProtocolConfig.tiny(methods=("random",), tasks=("bc",), control=False, scaling_budgets=())
    config = replace(config, bc=replace(config.bc, learners=("retrieval",)))
    run_protocol(config, tmp_path / "other")
    for name in ("unseen", "validation"):
        ours = json.loads((protocol / "tests" / "goals" / f"{name}.json").read_text())
        theirs = json.loads((tmp_path / "other" / "tests" / "goals" / f"{name}.json").read_text())
        assert ours == theirs


@pytest.mark.slow
def test_any_run_directory_joins_as_an_explorer_with_its_own_fixed_scene(tmp_path):
    """A run made elsewhere (a person's `ive play` session is one) joins beside the methods run here: it trains
    like them and is tested on goals from its own first layout."""
    from ive.methods import config_for, explore
    from ive.runs.recorder import episode_seed

    extra = tmp_path / "session"
    explore(config_for("rule", steps=16, episode_length=8, seed=7, save_frames=False), extra)
    config = ProtocolConfig.tiny(methods=("random",), tasks=("bc",), control=False, scaling_budgets=())
    config = replace(config, bc=replace(config.bc, learners=("retrieval",)))
    result = run_protocol(config, tmp_path / "out", runs=[extra])
    assert {(e.method, e.seed) for e in result.explorers} == {("random", 0), ("rule", 7)}
    sets = {r["tests"]["fixed"]["set"] for r in result.results.values() if r["explorer"]["method"] == "rule"}
    assert sets == {f"fixed layout {episode_seed(7, 0)}"}
    assert "| rule |" in (tmp_path / "out" / "downstream.md").read_text()


def test_jobs_cover_every_explorer_learner_variant_and_budget():
    from ive.downstream.protocol import Explorer

    config = ProtocolConfig(train_seeds=2, scaling_budgets=(50, 400), scaling_train_seeds=1)
    explorers = [Explorer(m, 0, "", f"{m}-seed0", 420, 400, 1) for m in ("ive", "random", "rule")]
    jobs = plan_jobs(config, explorers, 400)
    assert len({j.key for j in jobs}) == len(jobs)
    main = [j for j in jobs if j.budget == 400]
    assert len([j for j in main if j.task == "wm"]) == 3 * 2
    assert len([j for j in main if j.learner == "spatial" and j.variant == "goal"]) == 3 * 2  # x training seeds
    assert len([j for j in main if j.learner == "spatial" and j.variant == "free"]) == 3 * 1  # free_train_seeds
    assert len([j for j in main if j.learner == "diffusion"]) == 3 * 1  # goal only, diffusion_train_seeds
    assert len([j for j in main if j.learner == "retrieval"]) == 3  # no training, no training seed
    scaled = [j for j in jobs if j.budget == 50]
    assert {j.explorer for j in scaled} == {"ive-seed0", "random-seed0"}  # the scaling methods only
    assert Job("bc", "ive-seed0", 50, 0, "retrieval", "goal").key == "bc-ive-seed0-b50-retrieval-goal"


def test_jobs_run_the_control_first_then_the_world_models_then_the_policies_then_the_scaling_curves():
    from ive.downstream.protocol import Explorer

    config = ProtocolConfig(train_seeds=1, scaling_budgets=(50,))
    explorers = [Explorer(m, 0, "", f"{m}-seed0", 420, 400, 1) for m in ("ive", "random")]
    control = Explorer("planner", 0, "", "planner-seed0", 400, 400, 1, control=True)
    order = [(j.task, j.explorer, j.budget) for j in plan_jobs(config, [*explorers, control], 400)]
    first = {kind: next(i for i, item in enumerate(order) if test(item)) for kind, test in {
        "control": lambda item: item[1] == "planner-seed0",
        "wm": lambda item: item[0] == "wm",
        "explorer policy": lambda item: item[0] == "bc" and item[1] != "planner-seed0",
        "scaling": lambda item: item[2] == 50,
    }.items()}  # fmt: skip
    assert order[0] == ("codec", "", 0)
    assert first["control"] < first["wm"] < first["explorer policy"] < first["scaling"]
    assert all(item[2] == 400 for item in order[1 : first["scaling"]])


def test_a_different_protocol_in_the_same_directory_is_refused(tmp_path):
    from ive.downstream.protocol import claim

    claim(tmp_path, ProtocolConfig.tiny(), (), None)
    claim(tmp_path, ProtocolConfig.tiny(workers=2), (), None)  # the number of processes is not a result
    with pytest.raises(DownstreamError, match="another downstream protocol"):
        claim(tmp_path, ProtocolConfig.tiny(seeds=2), (), None)


def test_bad_input_is_a_plain_error_with_exit_code_2(tmp_path):
    def error(*args: str) -> str:
        result = CliRunner().invoke(app, list(args))
        assert result.exit_code == 2, result.output
        return " ".join(result.output.split())

    assert "not a readable run directory" in error(
        "downstream", "bc", "--train", str(tmp_path), "--out", str(tmp_path / "x")
    )
    assert "comparison.json" in error("downstream", "compare", str(tmp_path))
    assert "tasks must be" in error("downstream", "run", "--tiny", "--tasks", "rl", "--out", str(tmp_path / "o"))
    assert "learners must be" in error("downstream", "run", "--tiny", "--learners", "act", "--out", str(tmp_path / "q"))
    assert "no run to learn from" in error("downstream", "run", "--methods", "", "--out", str(tmp_path / "p"))
    assert not any((tmp_path / name).exists() for name in "xpq")  # nothing written for bad input


def test_the_world_model_scaling_table_gives_each_budget_its_count_of_models():
    from ive.downstream.report import wm_scaling, wm_scaling_table

    def row(budget, seed, train_seed, skill):
        tests = {"neutral": {"horizons": {"1": {"skill": skill}}}}
        return {"method": "ive", "seed": seed, "train_seed": train_seed, "budget": budget, "moved": budget,
                "tests": tests}  # fmt: skip

    rows = [row(50, s, 0, 0.2 + 0.1 * s) for s in range(3)] + [row(400, s, t, 0.5) for s in range(3) for t in range(2)]
    curves = wm_scaling(rows, ["ive"], ["neutral"])
    table = wm_scaling_table(curves, ["neutral"])
    assert [r[:3] for r in table.rows] == [["ive", "50", "3"], ["ive", "400", "6"]]
    assert table.rows[0][4].startswith("0.300 ± 0.100") and table.rows[1][4].startswith("0.500")

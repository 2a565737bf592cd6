"""The downstream data layer: executed transitions and their frames from a run, actions, equal budgets, reserved
neutral seeds, and the commands' plain errors. No torch needed."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from ive.downstream import DownstreamError, reserved_seed
from ive.downstream.cli import downstream_app, export
from ive.downstream.config import LEARN_MODULES
from ive.downstream.data import (
    FrameReader,
    action_of,
    denormalize_actions,
    equal_budget,
    load_run,
    neutral_set,
    normalize_actions,
)
from ive.methods import config_for
from ive.runs.recorder import episode_seed
from ive.runs.store import StepRecord

LEARN_INSTALLED = all(importlib.util.find_spec(name) is not None for name in LEARN_MODULES)


@pytest.fixture(scope="module")
def run_dir(finished_run) -> Path:
    return finished_run("random", steps=14, episode_length=7, seed=5, save_frames=True)


def test_transitions_chain_within_an_episode_and_skip_what_never_executed(run_dir):
    run = load_run(run_dir)
    assert run.method == "random" and run.interactions == 14
    assert 0 < len(run.transitions) <= 14
    for t in run.transitions:
        assert len(t.action) == 5 and t.action[4] == 0.0  # the paper's tools place without turning
    for a, b in zip(run.transitions, run.transitions[1:], strict=False):
        if a.episode == b.episode:
            assert b.graph_before == a.graph_after
    firsts = [t for t in run.transitions if t.before[0] == "start"]
    assert [t.episode for t in firsts] == [0, 1]


def test_unexecuted_interactions_leave_the_scene_as_it_was(run_dir):
    """Dropping them keeps every before frame equal to the frame after the previous executed interaction."""
    run = load_run(run_dir)
    with FrameReader(run) as reader:
        for a, b in zip(run.transitions, run.transitions[1:], strict=False):
            if a.episode == b.episode:
                assert np.array_equal(reader.frame(a.after), reader.frame(b.before))


def test_frames_are_rendered_from_the_logged_poses_when_the_run_saved_none(run_dir, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(run_dir, bare, ignore=shutil.ignore_patterns("frames"))
    saved, rendered = load_run(run_dir), load_run(bare)
    keys = [saved.transitions[0].before, saved.transitions[-1].after]
    for view in ("top", "front"):
        assert np.array_equal(saved.frames(keys, view), rendered.frames(keys, view))


def test_an_rl_action_keeps_its_rotation_and_a_failed_plan_has_none():
    def step(outcome, skill="pick_place(...)"):
        return StepRecord(0, 0, 0, skill, False, outcome, "", "", "", {}, "noop", 0.0)

    rl = step({"pick_point": [0.3, 0.1], "place_point": [0.6, -0.2], "rotation": 1.5})
    assert action_of(rl) == (0.3, 0.1, 0.6, -0.2, 1.5)
    unplanned = step({"pick_point": [0.3, 0.1, 0.03], "place_point": None}, "move(a, Stacked On, b)")
    assert action_of(unplanned) is None
    command = {"pick_xy": [0.3, 0.1], "place_xy": [0.3, 0.1], "rotation": np.pi / 2}  # as a loop records it
    turned = step({"pick_point": [0.3, 0.1, 0.0], "place_point": [0.3, 0.1, 0.0], "command": command}, "twist(a)")
    assert action_of(turned)[4] == pytest.approx(np.pi / 2)  # the robot's command, whatever the tool is called


def test_actions_normalise_to_the_unit_box_and_back():
    actions = np.array([[0.25, -0.5, 0.75, 0.5, 0.0], [0.5, 0.0, 0.3, 0.2, 3.0]])
    unit = normalize_actions(actions)
    assert unit.min() >= -1 and unit.max() <= 1
    assert unit[0, :4].tolist() == [-1, -1, 1, 1]
    np.testing.assert_allclose(denormalize_actions(unit), actions, atol=1e-6)


def test_every_explorer_gets_the_same_budget_and_too_large_a_budget_is_refused(run_dir):
    run = load_run(run_dir)
    assert equal_budget([run, run], None) == len(run.transitions)
    assert equal_budget([run], 3) == 3
    with pytest.raises(DownstreamError, match="budget"):
        equal_budget([run], len(run.transitions) + 1)
    with pytest.raises(DownstreamError, match="no run"):
        equal_budget([], None)


def test_reserved_seeds_are_beyond_every_seed_a_run_can_draw():
    seeds = [
        reserved_seed(purpose, s, i)
        for purpose in ("encoder", "heldout", "bc-scene")
        for s in (0, 1)
        for i in range(50)
    ]
    assert len(set(seeds)) == len(seeds)
    assert min(seeds) >= 2**32
    assert max(episode_seed(s, e) for s in range(20) for e in range(20)) < 2**32


def test_a_neutral_set_picks_something_every_transition_on_reserved_layouts():
    run_world = config_for("random").world
    made = neutral_set(run_world, 0, "heldout", seed=7, layouts=2, steps_per_layout=3)
    assert 0 < len(made) <= 6
    assert made.before.shape == made.after.shape == (len(made), 128, 256, 3)
    assert set(made.layouts.tolist()) <= {reserved_seed("heldout", 7, i) for i in range(2)}
    assert all((a != b).any() for a, b in zip(made.before, made.after, strict=True))


def test_importing_the_package_and_its_commands_loads_no_torch():
    code = "import sys, ive.downstream, ive.downstream.cli, ive.downstream.export, ive.downstream.data\n"
    code += "print([m for m in sys.modules if m.split('.')[0] in ('torch', 'diffusers', 'pyarrow')])"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert result.stdout.strip() == "[]"


# --- the commands ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def app() -> typer.Typer:
    app = typer.Typer()
    app.command()(export)
    app.add_typer(downstream_app, name="downstream")
    return app


def test_ive_export_writes_a_dataset_and_says_how_to_load_it(app, run_dir, tmp_path):
    pytest.importorskip("pyarrow", reason="the export needs pyarrow (extra 'learn')")
    result = CliRunner().invoke(app, ["export", str(run_dir), "--format", "lerobot", "--out", str(tmp_path / "ds")])
    assert result.exit_code == 0, result.output
    assert "LeRobotDataset(" in result.output
    assert json.loads((tmp_path / "ds/meta/info.json").read_text())["codebase_version"] == "v3.0"


def test_bad_input_is_a_plain_error_with_exit_code_2(app, tmp_path):
    def error(*args: str) -> str:
        result = CliRunner().invoke(app, list(args))
        assert result.exit_code == 2, result.output
        return " ".join(result.output.split())  # Rich wraps long lines

    assert "unknown export format" in error("export", str(tmp_path), "--format", "rlds", "--out", str(tmp_path / "x"))
    assert "no run directory" in error("downstream", "wm", "--out", str(tmp_path / "wm"))
    if LEARN_INSTALLED:
        assert "not a readable run directory" in error("downstream", "bc", "--train", str(tmp_path), "--out", "bc")
    else:  # the missing extra is named first, with its install command, never a traceback
        assert "pip install 'ive[learn]'" in error("downstream", "bc", "--train", str(tmp_path), "--out", "bc")
        assert "pip install 'ive[learn]'" in error("downstream", "wm", "--train", str(tmp_path), "--out", "wm")


def test_the_policy_table_pools_counts_and_spreads_rates_over_seeds():
    from ive.downstream.report import policy_rows, policy_tables
    from ive.downstream.stats import fisher

    def job(method: str, seed: int, k: int) -> dict:
        tests = {t: {"set": t, "successes": k, "trials": 10, "rollouts": []} for t in ("fixed", "unseen")}
        return {"job": {"task": "bc", "train_seed": 0, "budget": 40, "learner": "spatial", "variant": "goal"},
                "explorer": {"method": method, "seed": seed}, "tests": tests}  # fmt: skip

    results = {
        f"{m}{s}": job(m, s, k) for m, s, k in (("ive", 0, 6), ("ive", 1, 8), ("random", 0, 1), ("random", 1, 2))
    }
    baselines = {"unseen": {n: {"successes": 1, "trials": 30} for n in ("chance", "oracle replay")}}
    table = policy_tables(policy_rows(results), ["ive", "random"], 40, ["spatial"], baselines)[0]
    ive, random, chance, _ = table.rows
    assert ive[2] == "14/20 (70.0% [48-85])" and ive[3] == "70.0 ± 14.1 (n=2)"  # pooled with Wilson; over seeds
    assert random[2].startswith("3/20 ")
    # Fisher's p on the pooled counts, then: ive leads on both seeds, and the exact sign-flip p of two pairs
    assert random[5] == f"{fisher(14, 20, 3, 20):.3g} / 2 of 2, 0.5"
    assert chance[0].startswith("chance") and chance[6] == "1/30 (3.3% [1-17])"


def test_a_downstream_comparison_needs_a_comparison_directory(run_dir):
    from ive.downstream import compare_downstream

    with pytest.raises(DownstreamError, match="comparison.json"):
        compare_downstream(run_dir)


def test_a_missing_extra_is_named_with_the_command_that_installs_it():
    from ive.downstream.config import require

    with pytest.raises(DownstreamError, match=r"no_such_module.*pip install 'ive\[learn\]'"):
        require("no_such_module")


def test_the_export_asks_for_its_light_extra_not_for_torch(monkeypatch):
    from ive.downstream import config

    real = importlib.util.find_spec  # neither installed, whatever this environment has (CI without extras too)
    absent = ("pyarrow", "av")
    monkeypatch.setattr(config.importlib.util, "find_spec", lambda name: None if name in absent else real(name))
    with pytest.raises(
        DownstreamError, match=r"needs pyarrow and av, which are not installed: pip install 'ive\[export\]'"
    ):
        config.require("pyarrow", "av")

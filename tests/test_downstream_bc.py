"""The goal-conditioned Diffusion Policy: hindsight goals, the test scene's goals, a policy that reproduces what it
was shown, and a tiny end-to-end training tested in the simulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the policy needs the extra 'learn' (torch)")
pytest.importorskip("diffusers", reason="the policy needs the extra 'learn' (diffusers)")
torch.set_num_threads(1)  # one thread is 3-5x faster than two on a shared 2-core machine

from ive.downstream import BCConfig  # noqa: E402
from ive.downstream.bc import PolicyData, scene_and_goals, train_policies  # noqa: E402
from ive.downstream.policy import DiffusionPolicy  # noqa: E402
from ive.methods import config_for, explore  # noqa: E402


def test_hindsight_goals_and_action_chunks_stay_inside_their_episode():
    # two episodes of 3 transitions: views 0-1-2-3 and 4-5-6-7
    data = PolicyData(
        views=torch.arange(8, dtype=torch.float32).view(8, 1, 1, 1).expand(8, 3, 2, 2),
        before=np.array([0, 1, 2, 4, 5, 6]),
        after=np.array([1, 2, 3, 5, 6, 7]),
        episode_end=np.array([2, 2, 2, 5, 5, 5]),
        actions=torch.arange(6, dtype=torch.float32).view(6, 1).expand(6, 5),
    )
    current, goal, chunk = data.batch(np.random.default_rng(0), 400, horizon=4, goal_horizon=2)
    first, reached = current[:, 0, 0, 0], goal[:, 0, 0, 0]
    assert ((reached - first >= 1) & (reached - first <= 2)).all()  # a goal 1 or 2 interactions ahead
    assert ((first < 4) == (reached < 4)).all()  # never across episodes
    starts = chunk[:, 0, 0]
    assert ((chunk[:, :, 0] >= starts[:, None]) & (chunk[:, :, 0] <= (torch.where(starts < 3, 2, 5))[:, None])).all()
    assert torch.equal(chunk[starts == 2][:, :, 0], torch.full((int((starts == 2).sum()), 4), 2.0))  # padded


def _square(row: int, col: int) -> torch.Tensor:
    """A 16 x 32 table-coloured view with a red square (an object) at (row, col)."""
    image = torch.full((3, 16, 32), 0.6)
    image[:, row : row + 4, col : col + 4] = torch.tensor([0.9, 0.2, 0.1]).view(3, 1, 1)
    return image


@pytest.mark.slow
def test_a_policy_reproduces_the_action_it_was_shown_for_each_goal():
    """Two scenes, two goals, two different pick-places: sampling must tell them apart by the images alone
    (the conditioning works), not return the average or either action at random."""
    torch.manual_seed(0)
    config = BCConfig.tiny(image_size=(16, 32), horizon=2, down_dims=(32, 64), diffusion_steps=20, inference_steps=5)
    policy = DiffusionPolicy(config, goal_conditioned=True)
    g = torch.Generator().manual_seed(0)
    current = torch.stack([_square(2, 4), _square(10, 20)])
    goals = torch.stack([_square(10, 24), _square(3, 5)])
    actions = torch.tensor([[[-0.6, 0.5, 0.4, -0.3, 0.0]] * 2, [[0.7, -0.4, -0.5, 0.6, 0.0]] * 2])
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for _ in range(1200):
        rows = torch.randint(0, 2, (16,), generator=g)
        loss = policy.loss(current[rows], goals[rows], actions[rows], g)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()
    sampled = policy.sample(current.repeat(4, 1, 1, 1), goals.repeat(4, 1, 1, 1), g)
    error = (sampled - actions.repeat(4, 1, 1)).abs()[:, 0, :4]
    assert error.mean() < 0.2  # the average of the two actions would be 0.6 off, the wrong one 1.2
    assert sampled.shape == (8, 2, 5) and sampled.abs().max() <= 1


def test_the_test_goals_change_the_scene_and_differ_from_each_other():
    scene = scene_and_goals(config_for("random").world, 0, BCConfig.tiny(goals=3))
    assert [len(g.skills) for g in scene.goals] == [1, 1, 2]
    first, second = (skill.split("(")[1].split(",")[0] for skill in scene.goals[2].skills)
    assert first != second  # two objects moved: not one object moved twice
    graphs = [g.graph for g in scene.goals]
    assert len(set(graphs)) == 3 and scene.graph not in graphs
    assert scene.seed >= 2**32  # a layout no explorer ever saw
    assert all(g.image.shape == (128, 256, 3) and (g.image != scene.image).any() for g in scene.goals)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("bc-runs")
    dirs = []
    for method in ("random", "ive"):
        out = root / method
        explore(config_for(method, steps=24, episode_length=12, seed=4, save_frames=False), out)
        dirs.append(out)
    return dirs


@pytest.mark.slow
def test_tiny_policies_train_and_are_tested_in_the_simulator(runs, tmp_path):
    config = BCConfig.tiny()
    result = train_policies(runs, tmp_path / "bc", config)
    assert [row["method"] for row in result.rows] == ["random", "ive"]
    for row in result.rows:
        goal, free = row["goal"], row["free"]
        assert goal["trials"] == config.goals * config.trials and 0 <= goal["successes"] <= goal["trials"]
        assert len(goal["rollouts"]) == goal["trials"]
        assert all(1 <= r["actions"] <= config.max_actions for r in goal["rollouts"])
        assert free["rollouts"] == config.free_rollouts and free["achieved_tasks"] >= 0 and free["entropy"] >= 0
        assert goal["train_steps"] == free["train_steps"] == config.train_steps
    assert result.shared["scene"]["goals"] == config.goals
    assert result.figure.read_bytes()[:4] == b"\x89PNG"
    assert "goal success" in result.table.read_text()
    again = train_policies(runs, tmp_path / "bc", config)  # finished trainings are loaded, not redone
    assert [r["goal"]["successes"] for r in again.rows] == [r["goal"]["successes"] for r in result.rows]

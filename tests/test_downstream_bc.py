"""The policies: hindsight samples that stay inside their chain, translations that move maps and points together,
learners that reproduce what they were shown for each goal (spatial action maps, the Diffusion Policy), retrieval
that replays the transition making the asked-for change, and the data built from a real run and from the
planner's demonstrations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the policies need the extra 'learn' (torch)")
pytest.importorskip("diffusers", reason="the Diffusion Policy needs the extra 'learn' (diffusers)")
torch.set_num_threads(1)  # one thread is 3-5x faster than two on a shared 2-core machine

from ive.downstream.bc import MapData, Retrieval, planner_demos, run_map_data, shift_maps  # noqa: E402
from ive.downstream.bc_config import BCConfig, DiffusionConfig  # noqa: E402
from ive.downstream.data import load_run  # noqa: E402
from ive.downstream.policy import DiffusionPolicy  # noqa: E402
from ive.downstream.spatial import SpatialActionPolicy  # noqa: E402
from ive.downstream.topdown import TopDownGrid  # noqa: E402
from ive.methods import config_for, make_world  # noqa: E402
from ive.runs.recorder import episode_seed  # noqa: E402


def _maps_with_square(positions: list[tuple[int, int]], size=(16, 32)) -> torch.Tensor:
    """One 4-channel map per position: a table with a red 3 x 3 'object' of height 0.3 there."""
    maps = torch.zeros(len(positions), 4, *size)
    maps[:, :3] = 0.6
    for i, (r, c) in enumerate(positions):
        maps[i, :3, r : r + 3, c : c + 3] = torch.tensor([0.9, 0.2, 0.1]).view(3, 1, 1)
        maps[i, 3, r : r + 3, c : c + 3] = 0.3
    return maps


def test_hindsight_goals_stay_inside_their_chain_and_a_prefix_cuts_chains_at_its_end():
    # two chains of 3 transitions: scenes 0-1-2-3 and 4-5-6-7
    data = MapData(
        maps=torch.zeros(8, 4, 2, 2), before=np.array([0, 1, 2, 4, 5, 6]), after=np.array([1, 2, 3, 5, 6, 7]),
        chain_end=np.array([2, 2, 2, 5, 5, 5]), actions=np.zeros((6, 5), np.float32), picked=np.ones(6, bool),
    )  # fmt: skip
    rows, goals = data.hindsight(np.random.default_rng(0), 500, goal_horizon=2)
    assert ((goals - rows >= 0) & (goals - rows <= 1)).all()  # a goal 1 or 2 interactions ahead
    assert ((rows < 3) == (goals < 3)).all()  # never across chains
    assert set((goals - rows).tolist()) == {0, 1}
    short = data.prefix(4)
    assert len(short) == 4 and short.chain_end.tolist() == [2, 2, 2, 3]
    rows, goals = short.hindsight(np.random.default_rng(1), 200, goal_horizon=3)
    assert goals.max() <= 3


def test_a_translation_moves_the_maps_and_their_points_alike():
    maps = _maps_with_square([(5, 10)])
    moved = shift_maps(maps, np.array([[2, -3]]))
    assert moved[0, 3, 7, 7] == pytest.approx(0.3) and moved[0, 3, 5, 10] == 0.0
    assert moved.shape == maps.shape


@pytest.mark.slow
def test_spatial_action_maps_reproduce_the_pick_and_place_each_goal_asks_for():
    """Two scenes, two goals: the object at A must go to B in one, at C to D in the other. The argmax pixels must
    be the demonstrated ones (the goal is read, not the average taken)."""
    torch.manual_seed(0)
    current = _maps_with_square([(2, 4), (10, 20)])
    goals = _maps_with_square([(10, 24), (3, 5)])
    pick = torch.tensor([[3, 5], [11, 21]])
    place = torch.tensor([[11, 25], [4, 6]])
    policy = SpatialActionPolicy(goal_conditioned=True, width=8)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(150):
        loss = policy.loss(current, goals, pick, place)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()
    chosen_pick, chosen_place = policy.act(current, goals)
    assert torch.equal(chosen_pick, pick) and torch.equal(chosen_place, place)
    sampled, _ = policy.act(current, goals, torch.Generator().manual_seed(0))
    assert sampled.shape == (2, 2)


@pytest.mark.slow
def test_the_diffusion_policy_reproduces_the_action_it_was_shown_for_each_goal():
    torch.manual_seed(0)
    config = DiffusionConfig(horizon=2, down_dims=(32, 64), kernel_size=3, step_embedding=32, features=32,
                             diffusion_steps=20, inference_steps=5)  # fmt: skip
    policy = DiffusionPolicy(config, goal_conditioned=True)
    g = torch.Generator().manual_seed(0)
    current = _maps_with_square([(2, 4), (10, 20)])
    goals = _maps_with_square([(10, 24), (3, 5)])
    actions = torch.tensor([[[-0.6, 0.5, 0.4, -0.3, 0.0]] * 2, [[0.7, -0.4, -0.5, 0.6, 0.0]] * 2])
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for _ in range(1000):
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


def test_retrieval_replays_the_transition_that_made_the_change_the_goal_asks_for(monkeypatch):
    scenes = _maps_with_square([(2, 4), (10, 24), (10, 20), (3, 5)])
    data = MapData(
        scenes, before=np.array([0, 2]), after=np.array([1, 3]), chain_end=np.array([0, 1]),
        actions=np.array([[1, 1, 1, 1, 0], [2, 2, 2, 2, 0]], np.float32), picked=np.ones(2, bool),
    )  # fmt: skip
    retrieval = Retrieval(data, TopDownGrid((16, 32)), goal_horizon=1)
    monkeypatch.setattr(retrieval.maps, "now", lambda world: scenes[2:3])
    monkeypatch.setattr(retrieval.maps, "goal", lambda goal: scenes[3:4])
    assert retrieval.act(None, object(), 0, np.random.default_rng(0))[0] == 2.0
    monkeypatch.setattr(retrieval.maps, "now", lambda world: scenes[0:1])
    monkeypatch.setattr(retrieval.maps, "goal", lambda goal: scenes[1:2])
    assert retrieval.act(None, object(), 0, np.random.default_rng(0))[0] == 1.0


@pytest.fixture(scope="module")
def run_dir(finished_run) -> Path:
    return finished_run("random", steps=14, episode_length=7, seed=4, save_frames=False)


def test_a_runs_transitions_become_maps_with_their_actions_on_the_grid(run_dir):
    run = load_run(run_dir)
    grid = TopDownGrid((32, 64))
    data = run_map_data(run, len(run.transitions), grid)
    assert len(data) == len(run.transitions) and data.maps.shape[1:] == (4, 32, 64)
    assert data.maps.shape[0] == len(run.transitions) + len({t.episode for t in run.transitions})  # distinct scenes
    pick, place = data.pixels(grid)
    assert (pick >= 0).all() and (pick[:, 0] < 32).all() and (place[:, 1] < 64).all()
    ends = {t.episode: i for i, t in enumerate(run.transitions)}
    assert sorted(set(data.chain_end.tolist())) == sorted(ends.values())  # one chain per episode
    for i in range(len(data) - 1):
        if data.chain_end[i] == data.chain_end[i + 1]:
            assert data.after[i] == data.before[i + 1]


def test_the_planners_demonstrations_are_chains_that_hold_something_every_time():
    world = make_world(config_for("random").world, 0)
    try:
        data = planner_demos(world, [episode_seed(0, 0), episode_seed(0, 1)], 7, TopDownGrid((32, 64)), seed=0)
    finally:
        world.close()
    assert len(data) == 7 and data.picked.all()
    assert (data.chain_end >= np.arange(7)).all()
    assert BCConfig.tiny().map_size == (32, 64)

"""The RL baselines (SAC + RND, SAC + RE3): end-to-end runs into the run store, resume, intrinsic rewards.

Needs the optional extra `rl` (torch, stable-baselines3); without it these tests skip, saying so, except
the one checking that the missing extra gets a clear one-line error.
"""

from __future__ import annotations

import importlib.util
import json
import pickle
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ive.cli import app
from ive.methods import config_for, explore, resume
from ive.rl import RLExtraMissingError, RLSettings, require_rl
from ive.runs.recorder import episode_seed
from ive.runs.store import RunStore

SKIP_REASON = "the RL baselines need the rl extra: pip install -e '.[rl]'"
SHAPE = (3, 48, 96)


@pytest.fixture(scope="module")
def sb3():
    torch = pytest.importorskip("torch", reason=SKIP_REASON)
    sb3 = pytest.importorskip("stable_baselines3", reason=SKIP_REASON)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as RLSession does: far faster on the 2-core machine
    yield sb3
    torch.set_num_threads(threads)


def scene(x: int, y: int, colour=(200, 40, 40), size: int = 8) -> np.ndarray:
    """A synthetic top view: grey table, one coloured square with its corner at (x, y)."""
    image = np.full(SHAPE, 90, dtype=np.uint8)
    image[:, x : x + size, y : y + size] = np.asarray(colour, dtype=np.uint8)[:, None, None]
    return image


# --- the missing extra -------------------------------------------------------------------------


def test_without_the_extra_an_rl_agent_gets_a_one_line_install_hint(tmp_path: Path, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))
    with pytest.raises(RLExtraMissingError, match=r"install the rl extra: pip install -e '\.\[rl\]'"):
        require_rl()
    result = CliRunner().invoke(app, ["explore", "--agent", "sac-rnd", "--steps", "3", "--out", str(tmp_path / "r")])
    assert result.exit_code != 0
    assert "install the rl extra" in result.output and "Traceback" not in result.output


def test_settings_scale_learning_starts_with_the_budget():
    assert RLSettings.for_config(config_for("sac-rnd", steps=400)).learning_starts == 50
    assert RLSettings.for_config(config_for("sac-rnd", steps=30)).learning_starts == 10
    assert RLSettings.for_config(config_for("sac-re3", steps=5000)).learning_starts == 100


def test_rl_actions_map_to_the_workspace_as_the_gym_env_maps_them():
    from ive.rl.recording import PickPlaceCommand
    from ive.rl.wrappers import DownscaleTopView
    from ive.sim import TabletopEnv, TabletopGymEnv
    from ive.sim.gym_env import action_box, scale_action
    from ive.world import Workspace

    workspace = Workspace()
    with TabletopEnv(preset="vima5", seed=0) as world:
        for rotation in (False, True):  # the learner acts in the gym env, through its wrappers
            env = DownscaleTopView(TabletopGymEnv(world=world, rotation=rotation), (48, 96))
            assert env.action_space == action_box(rotation)
            env.reset(options={"layout_seed": 0})
            action = np.array([-1.0, 1.0, 0.0, 3.0, -0.5][: 5 if rotation else 4])
            info = env.step(action)[4]
            assert (info["pick_xy"], info["place_xy"], info["rotation"]) == scale_action(action, workspace, rotation)
    command = PickPlaceCommand(*scale_action(np.array([-1.0, 1.0, 0.0, 3.0, 0.5]), workspace, rotation=True))
    assert command.pick == (0.25, 0.5) and command.place == (0.5, 0.5)
    assert command.rotation == pytest.approx(np.pi / 2)
    assert command.action_key(workspace) == "A10>C10"  # as ive.runs.explore.action_key names the cells
    with pytest.raises(ValueError, match=r"expected an action of shape \(4,\), got \(5,\)"):
        scale_action(np.zeros(5), workspace, rotation=False)


# --- intrinsic rewards -------------------------------------------------------------------------


def test_rnd_prediction_error_falls_on_a_repeated_observation(sb3):
    from ive.rl import RND

    rnd = RND(SHAPE, seed=0)
    views = [scene(x, y) for x in (2, 14, 26, 38) for y in (4, 30, 60, 84)]
    for view in views:  # the running observation statistics of a few distinct scenes
        rnd.observe(view, view)
    repeated, other = views[5], scene(20, 45, colour=(40, 40, 220))
    before = rnd.prediction_error(np.stack([repeated, other]))
    for _ in range(20):
        rnd.update(np.stack([repeated] * 4))
    after = rnd.prediction_error(np.stack([repeated, other]))
    assert after[0] < 0.5 * before[0], (before, after)
    assert after[0] < after[1]  # the novel scene keeps a larger error: it still earns a reward
    assert rnd.reward(repeated[None])[0] < rnd.reward(other[None])[0]


def test_rnd_rewards_are_divided_by_the_running_std_of_the_intrinsic_return(sb3):
    from ive.rl import RND

    rnd = RND(SHAPE, seed=1)
    raw = [float(rnd.prediction_error(scene(x, 10))[0]) for x in (0, 8, 16)]
    rewards = [rnd.observe(scene(x, 10), scene(x, 10)) for x in (0, 8, 16)]
    assert rnd.reward_std == pytest.approx(np.sqrt(rnd.return_rms.var + 1e-8))
    assert all(r > 0 for r in rewards) and len(raw) == 3


def test_re3_rewards_a_novel_observation_more_than_one_repeated_in_the_buffer(sb3):
    from ive.rl import RE3

    re3 = RE3(SHAPE, capacity=64, k=3, seed=0)
    repeated = scene(10, 20)
    re3.add(np.stack([repeated] * 5 + [scene(x, y) for x in (2, 30) for y in (5, 70)]))
    novel = scene(30, 40, colour=(30, 200, 30))
    rewards = re3.reward(np.stack([repeated, novel]))
    assert rewards[0] == pytest.approx(0.0, abs=1e-6)  # >= k copies in the buffer: k-NN distance 0, log(0 + 1)
    assert rewards[1] > rewards[0]
    raw = re3.raw_reward(np.stack([repeated, novel]))
    assert raw[1] > 0
    assert re3.beta == pytest.approx(0.05)
    re3.steps = 100_000
    assert re3.beta == pytest.approx(0.05 * (1 - 1e-5) ** 100_000)


# --- end-to-end ------------------------------------------------------------------------------


@pytest.mark.slow
def test_sac_rnd_learns_online_and_records_every_interaction(sb3, tmp_path: Path):
    out = tmp_path / "rnd"
    config = config_for("sac-rnd", steps=30, episode_length=15, save_frames=False)
    result = explore(config, out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics == json.loads(json.dumps(result.metrics))
    assert metrics["interactions"] == 30 and metrics["episodes"] == 2 and metrics["method"] == "sac-rnd"
    assert metrics["unique_scene_graphs"] >= 1
    with RunStore.open(out / "run.sqlite") as store:
        steps = list(store.steps())
        cycles = list(store.cycles())
        stats = store.get_meta("rl_stats")
        settings = store.get_meta("rl")
        episodes = store.episodes()
    assert [s.step for s in steps] == list(range(30))
    assert [e.first_step for e in episodes] == [0, 15]
    assert steps[0].skill.startswith("pick_place(pick=(") and ">" in steps[0].action_key
    assert all(s.succeeded == (s.outcome["picked"] is not None) for s in steps)
    assert all(len(s.outcome["action"]) == 5 for s in steps)
    assert all(c.record["agent"] == "sac-rnd" and np.isfinite(c.record["intrinsic_reward"]) for c in cycles)
    assert [c.record["random_action"] for c in cycles] == [True] * 10 + [False] * 20  # learning_starts 10
    assert settings["learning_starts"] == 10 and settings["agent"] == "sac-rnd"
    assert stats["recorded_steps"] == 30 and stats["gradient_steps"] == 20  # train_freq 1 after the warm-up
    assert stats["env_steps_per_s"] > 0 and stats["gradient_steps_per_s"] > 0
    assert (out / "rl" / "latest").is_file()


@pytest.mark.slow
def test_sac_re3_resumes_after_interruptions_with_nothing_lost_or_duplicated(sb3, tmp_path: Path, monkeypatch):
    out = tmp_path / "re3"
    scratch = tmp_path / "tmp"  # the temporary directory, where SB3's default logger makes a folder per learn()
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    config = config_for("sac-re3", steps=30, episode_length=20, save_frames=False)

    def interrupt_at(step: int):
        def on_progress(progress):
            if progress.step == step:
                raise KeyboardInterrupt

        return on_progress

    def checkpoint_state() -> dict:
        return json.loads((out / "rl" / (out / "rl" / "latest").read_text().strip() / "state.json").read_text())

    with pytest.raises(KeyboardInterrupt):  # Ctrl-C: the session saves the learner on the way out
        explore(config, out, on_progress=interrupt_at(13))
    state = checkpoint_state()
    assert state["recorded"] == 13 and state["buffered"] == 12  # the 13th was recorded, not yet stored
    with RunStore.open(out / "run.sqlite") as store:
        left = list(store.steps())[-1]
        from ive.methods import make_world
        from ive.rl import RLSession
        from ive.runs import Recorder

        world = make_world(config.world, config.seed)
        recorder = Recorder(config, out, store, world)
        with RLSession(config, out, store, world, recorder) as session:  # what resuming does first
            session.restore()
            session.gym_env.reset()
            for name, pose in world.object_poses().items():  # the world as it was left
                assert np.allclose(pose.position, left.poses[name].position, atol=1e-6), name
        world.close()
    with pytest.raises(KeyboardInterrupt):
        resume(out, on_progress=interrupt_at(22))  # into the second episode
    assert checkpoint_state()["recorded"] == 22
    shutil.rmtree(out / "rl")  # as after kill -9 before any checkpoint: a fresh learner, refilled from the store
    result = resume(out)
    assert result.metrics["interactions"] == 30 and result.metrics["method"] == "sac-re3"
    with RunStore.open(out / "run.sqlite") as store:
        steps = list(store.steps())
        stats = store.get_meta("rl_stats")
        episodes = store.episodes()
    assert [s.step for s in steps] == list(range(30))
    assert [e.first_step for e in episodes] == [0, 20]
    assert steps[12].poses == left.poses  # what was recorded before the interruption is kept as it was
    final = checkpoint_state()
    assert final["recorded"] == 30 and final["buffered"] == 30 and final["num_timesteps"] == 30
    assert stats["recorded_steps"] == 30 and stats["env_steps"] == 30
    assert not list(scratch.glob("SB3-*")), "a learner (new or resumed) left a log folder in the temporary directory"


@pytest.mark.slow
def test_pretraining_steps_train_the_learner_but_are_not_recorded(sb3, tmp_path: Path):
    out = tmp_path / "pre"
    config = config_for("sac-rnd", steps=8, episode_length=8, pretrain_steps=12, save_frames=False)
    result = explore(config, out)
    assert result.metrics["interactions"] == 8 and result.metrics["episodes"] == 1
    with RunStore.open(out / "run.sqlite") as store:
        stats = store.get_meta("rl_stats")
        cycles = [c.record for c in store.cycles()]
        assert store.config["agent"]["pretrain_steps"] == 12 and store.get_meta("rl")["pretrain_steps"] == 12
        assert store.episodes()[0].seed == episode_seed(config.seed, 0)  # the recorded layouts are the usual ones
    assert stats["pretrain_steps"] == 12 and stats["env_steps"] == 20 and stats["recorded_steps"] == 8
    assert stats["gradient_steps"] == 20 - 10  # learning_starts 10 (of all 20 steps), then one per step
    assert not any(c["random_action"] for c in cycles)  # the warm-up was spent in pre-training


def test_the_replay_buffer_serves_fresh_intrinsic_rewards_not_the_stored_ones(sb3):
    from gymnasium import spaces

    from ive.rl.buffer import IntrinsicReplayBuffer

    class Doubling:  # a stand-in intrinsic reward: twice the batch index
        def __init__(self) -> None:
            self.added: list[int] = []

        def on_add(self, pos, obs, next_obs):
            self.added.append(pos)

        def batch_rewards(self, batch_inds, samples):
            import torch

            return torch.as_tensor(2.0 * batch_inds, dtype=torch.float32).reshape(-1, 1)

    buffer = IntrinsicReplayBuffer(8, spaces.Box(0, 255, SHAPE, np.uint8), spaces.Box(-1, 1, (5,), np.float32))
    buffer.intrinsic = Doubling()
    for i in range(6):
        buffer.add(scene(i, i)[None], scene(i, i)[None], np.zeros((1, 5)), np.array([-7.0]), np.array([False]), [{}])
    samples = buffer.sample(16)
    assert buffer.intrinsic.added == list(range(6))
    assert set(samples.rewards.flatten().tolist()) <= {0.0, 2.0, 4.0, 6.0, 8.0, 10.0}  # never the stored -7
    assert "intrinsic" not in pickle.loads(pickle.dumps(buffer)).__dict__  # checkpointed separately

"""The tabletop as a Gymnasium env (``ive/Tabletop-v0``) and the wrappers the RL baselines drive it through.

Registered with Gymnasium on ``import ive.sim``; an env over a world it is given; reset options that
choose the layout and put recorded poses back; the learner's downscaled view; the intrinsic reward;
and `RecordInteractions`, which records exactly the interactions that pass through it on the run's
episode schedule. None of this needs torch.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from PIL import Image

from ive.methods import config_for
from ive.rl.recording import PickPlaceCommand, RecordInteractions, pretrain_seed
from ive.rl.wrappers import AddIntrinsicReward, DownscaleTopView
from ive.runs import Recorder
from ive.runs.recorder import episode_seed
from ive.runs.store import RunStore
from ive.sim import GYM_ENV_ID, TabletopEnv, TabletopGymEnv
from ive.sim.gym_env import action_box, scale_action

ACTION = np.array([0.2, -0.3, -0.5, 0.6, 0.25], dtype=np.float32)


@pytest.fixture
def world():
    with TabletopEnv(preset="vima5", seed=0) as env:
        yield env


def poses(world) -> dict:
    return {name: (pose.position, pose.orientation) for name, pose in world.object_poses().items()}


def assert_same_poses(world, expected: dict, atol: float = 1e-6) -> None:
    for name, pose in world.object_poses().items():
        assert np.allclose(pose.position, expected[name][0], atol=atol), name
        assert np.allclose(pose.orientation, expected[name][1], atol=atol), name


def pick_first_object(world, env: TabletopGymEnv) -> np.ndarray:
    """A normalised action picking the first object and putting it elsewhere (so the step moves something)."""
    ws = world.workspace
    x, y = world.object_poses()[world.objects[0]].position[:2]
    to_unit = lambda v, lo, hi: 2 * (v - lo) / (hi - lo) - 1  # noqa: E731
    action = [to_unit(x, ws.x_min, ws.x_max), to_unit(y, ws.y_min, ws.y_max), 0.0, 0.0]
    return np.array(action + ([0.0] if env.rotation else []), dtype=np.float32)


# --- registration ------------------------------------------------------------------------------


def test_the_env_is_registered_with_gymnasium_and_made_by_gym_make():
    assert GYM_ENV_ID == "ive/Tabletop-v0"
    assert gym.spec(GYM_ENV_ID).entry_point == "ive.sim.gym_env:TabletopGymEnv"
    env = gym.make(GYM_ENV_ID, image_size=(64, 128), rotation=True, max_episode_steps=2)
    try:
        assert isinstance(env.unwrapped, TabletopGymEnv)
        observation, info = env.reset(seed=0)
        assert observation.shape == (64, 128, 3) and observation.dtype == np.uint8 and "layout_seed" in info
        assert env.action_space == action_box(rotation=True)
        _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert reward == 0.0 and not terminated and not truncated
        assert env.step(env.action_space.sample())[3]  # gym.make's TimeLimit, from max_episode_steps
    finally:
        env.close()


def test_the_registered_env_passes_the_gymnasium_checker():
    env = gym.make(GYM_ENV_ID, image_size=(64, 128), rotation=True, render_mode="rgb_array")
    try:
        check_env(env.unwrapped)  # with the spec: render modes and close are checked too
        env.reset(seed=0)
        assert env.render().shape == (64, 128, 3)
    finally:
        env.close()


def test_registering_imports_nothing_and_gym_make_can_import_ive_sim_itself():
    code = (
        "import sys, gymnasium, ive\n"
        "assert 'pybullet' not in sys.modules and 'ive.sim' not in sys.modules, 'imported too early'\n"
        "env = gymnasium.make('ive.sim:ive/Tabletop-v0', image_size=(64, 128))\n"
        "print(env.reset(seed=1)[0].shape)\n"
        "env.close()\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[-2] == "(64, 128, 3)"


# --- an env over a given world -----------------------------------------------------------------


def test_the_env_acts_in_the_world_it_is_given_and_leaves_it_open(world):
    env = TabletopGymEnv(world=world, rotation=True)
    assert env.world is world and env.observation_space.shape == (128, 256, 3)  # the world's own top view
    observation, info = env.reset(options={"layout_seed": 5})
    assert np.array_equal(observation, world.observe().top.rgb) and info == {"layout_seed": 5}
    action = pick_first_object(world, env)
    before = poses(world)
    observation, reward, terminated, truncated, info = env.step(action)
    pick, place, rotation = scale_action(action, world.workspace, rotation=True)
    assert (info["pick_xy"], info["place_xy"], info["rotation"]) == (pick, place, rotation)
    assert info["result"].picked == world.objects[0] == info["picked"]
    assert info["result"].pick_xy == pick
    assert poses(world) != before and np.array_equal(observation, world.observe().top.rgb)
    assert (reward, terminated, truncated) == (0.0, False, False)
    env.close()
    assert world.observe().top.rgb.shape == (128, 256, 3)  # still open: it is the caller's


def test_an_env_over_a_world_passes_the_gymnasium_checker(world):
    check_env(TabletopGymEnv(world=world, rotation=True), skip_render_check=True)


def test_gym_make_takes_a_world(world):
    env = gym.make(GYM_ENV_ID, world=world)
    assert env.unwrapped.world is world
    env.reset(options={"layout_seed": 3})
    env.close()
    world.observe()


def test_an_env_over_a_world_rejects_what_describes_another_simulator(world):
    with pytest.raises(ValueError, match=r"image_size \(64, 128\) is not the world's top view, \(128, 256\)"):
        TabletopGymEnv(world=world, image_size=(64, 128))
    with pytest.raises(ValueError, match="n_objects, preset describe the simulator this env builds"):
        TabletopGymEnv(world=world, preset="vima4", n_objects=4)
    assert TabletopGymEnv(world=world, image_size=(128, 256)).observation_space.shape == (128, 256, 3)


# --- reset options -----------------------------------------------------------------------------


def test_a_layout_seed_builds_that_layout_and_a_gymnasium_seed_draws_one(world):
    env = TabletopGymEnv(world=world)
    with TabletopEnv(preset="vima5", seed=11) as reference:
        env.reset(seed=0, options={"layout_seed": 11})
        assert_same_poses(world, poses(reference), atol=0)
    _, first = env.reset(seed=7)
    _, again = env.reset(seed=7)
    _, other = env.reset(seed=8)
    assert first == again != other and isinstance(first["layout_seed"], int)


def test_recorded_poses_are_put_back_on_the_layout_the_options_name(world):
    env = TabletopGymEnv(world=world)
    env.reset(options={"layout_seed": 4})
    env.step(pick_first_object(world, env))
    recorded = json.loads(json.dumps(poses(world)))  # as a run store keeps them: plain lists
    view = world.observe().top.rgb.copy()
    env.reset(options={"layout_seed": 9})
    assert not np.array_equal(world.observe().top.rgb, view)
    observation, info = env.reset(options={"layout_seed": 4, "poses": recorded})
    assert_same_poses(world, recorded)
    assert info == {"layout_seed": 4} and np.array_equal(observation, view)
    moved = {world.objects[1]: ((0.5, 0.3, recorded[world.objects[1]][0][2]), (0.0, 0.0, 0.0, 1.0))}
    _, info = env.reset(options={"poses": moved})  # poses alone: on the current layout
    assert info == {"layout_seed": None}
    assert world.object_poses()[world.objects[1]].position == pytest.approx(moved[world.objects[1]][0], abs=1e-6)
    assert_same_poses(world, {**recorded, **moved})


def test_keep_layout_leaves_the_scene_as_it_is_and_bad_options_are_named(world):
    env = TabletopGymEnv(world=world)
    env.reset(options={"layout_seed": 2})
    env.step(pick_first_object(world, env))
    left = world.object_poses()
    observation, info = env.reset(options={"keep_layout": True})
    assert world.object_poses() == left and info == {"layout_seed": None}
    assert np.array_equal(observation, world.observe().top.rgb)
    with pytest.raises(ValueError, match=r"unknown reset options \['layout'\]"):
        env.reset(options={"layout": 3})
    with pytest.raises(ValueError, match="not both"):
        env.reset(options={"layout_seed": 3, "keep_layout": True})


# --- the learner's view and reward -------------------------------------------------------------


def test_the_learner_sees_the_top_view_box_filtered_to_a_small_channel_first_image(world):
    env = DownscaleTopView(TabletopGymEnv(world=world, rotation=True), (48, 96))
    assert env.observation_space.shape == (3, 48, 96) and env.action_space == action_box(rotation=True)
    observation, _ = env.reset(options={"layout_seed": 1})
    expected = np.asarray(Image.fromarray(world.observe().top.rgb).resize((96, 48), Image.Resampling.BOX))
    assert observation.dtype == np.uint8 and np.array_equal(observation, expected.transpose(2, 0, 1))
    assert observation.flags.c_contiguous


class Counting:
    """A stand-in intrinsic reward: records the transitions it is shown, rewards their index."""

    def __init__(self) -> None:
        self.seen: list[tuple[np.ndarray, np.ndarray]] = []

    def observe(self, obs: np.ndarray, next_obs: np.ndarray) -> float:
        self.seen.append((obs, next_obs))
        return float(len(self.seen))


def test_the_intrinsic_reward_is_that_of_each_transition(world):
    intrinsic = Counting()
    env = AddIntrinsicReward(DownscaleTopView(TabletopGymEnv(world=world, rotation=True), (48, 96)), intrinsic)
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(ACTION)
    first, _ = env.reset(options={"layout_seed": 1})
    second, reward, _, _, info = env.step(pick_first_object(world, env.unwrapped))
    third, again, _, _, _ = env.step(ACTION)
    assert (reward, again) == (1.0, 2.0) and env.steps == 2
    assert [(a is first, b is second) for a, b in intrinsic.seen[:1]] == [(True, True)]
    assert intrinsic.seen[1][0] is second and intrinsic.seen[1][1] is third
    assert set(info["seconds"]) == {"simulate", "intrinsic"} and env.seconds["simulate"] > 0


# --- recording ---------------------------------------------------------------------------------


class Run:
    """A run directory with a store and a recorder over `world`, and the env the recording wrapper wraps."""

    def __init__(self, out: Path, world, steps: int, episode_length: int, pretrain_steps: int = 0) -> None:
        self.config = config_for("sac-rnd", steps=steps, episode_length=episode_length, seed=3, save_frames=False)
        self.store = RunStore.create(out / "run.sqlite")
        self.recorder = Recorder(self.config, out, self.store, world)
        self.described: list[tuple[float, dict]] = []
        self.env = RecordInteractions(
            TabletopGymEnv(world=world, rotation=True),
            self.recorder,
            pretrain_steps=pretrain_steps,
            describe=self.describe,
        )

    def describe(self, reward: float, info: dict) -> dict:
        self.described.append((reward, info))
        return {"agent": "test", "reward": reward}


@pytest.fixture
def run(tmp_path: Path, world, request):
    steps, episode_length, pretrain_steps = getattr(request, "param", (4, 2, 3))
    run = Run(tmp_path, world, steps, episode_length, pretrain_steps)
    yield run
    run.store.close()


def test_the_recorder_records_exactly_the_interactions_that_pass_through_it(run: Run, world):
    env, store = run.env, run.store
    rng = np.random.default_rng(0)
    passed, layouts, truncations = [], [], []
    _, info = env.reset(seed=0)
    layouts.append(info["layout_seed"])
    for _ in range(3 + 4):
        action = rng.uniform(-1, 1, 5).astype(np.float32)
        _, _, _, truncated, info = env.step(action)
        passed.append((action, info, poses(world), world.evaluation_graph().to_text()))
        truncations.append(truncated)
        if truncated:
            _, reset_info = env.reset()
            layouts.append(reset_info["layout_seed"])
    pretraining, budget = passed[:3], passed[3:]
    assert [i["pretrain_step"] for _, i, _, _ in pretraining] == [0, 1, 2]
    assert [i["interaction"] for _, i, _, _ in budget] == [0, 1, 2, 3]
    assert truncations == [False, True, True, False, True, False, True]  # pre-training: an episode, then its end
    assert layouts == [pretrain_seed(3, 0), pretrain_seed(3, 1), episode_seed(3, 0), episode_seed(3, 1), None]
    steps, episodes, cycles = list(store.steps()), store.episodes(), [c.record for c in store.cycles()]
    assert [s.step for s in steps] == [0, 1, 2, 3] and [s.episode for s in steps] == [0, 0, 1, 1]
    assert [(e.episode, e.seed, e.first_step) for e in episodes] == [(0, layouts[2], 0), (1, layouts[3], 2)]
    for step, (action, info, after, graph) in zip(steps, budget, strict=True):
        command = PickPlaceCommand(info["pick_xy"], info["place_xy"], info["rotation"])
        assert step.skill == command.skill() and step.action_key == command.action_key(world.workspace)
        assert step.outcome["action"] == [float(v) for v in action]
        assert step.outcome["pick_point"] == list(info["pick_xy"])
        assert step.outcome["place_point"] == list(info["place_xy"])
        assert step.outcome["picked"] == info["result"].picked and step.succeeded == (info["picked"] is not None)
        assert step.eval_graph == graph
        for name, pose in step.poses.items():
            assert pose.position == pytest.approx(after[name][0]) and pose.orientation == pytest.approx(after[name][1])
    assert [r for r, _ in run.described] == [0.0] * 4 and all("result" in i for _, i in run.described)
    assert cycles == [{"agent": "test", "reward": 0.0}] * 4
    left = world.object_poses()
    env.reset()  # the budget is spent: the world stays as the last interaction left it
    assert world.object_poses() == left
    with pytest.raises(RuntimeError, match="all 4 interactions of the run are recorded"):
        env.step(ACTION)
    assert run.recorder.steps_done == 4


@pytest.mark.parametrize("run", [(6, 6, 0)], indirect=True)
def test_a_resumed_recording_puts_the_world_back_where_the_last_interaction_left_it(run: Run, world, tmp_path: Path):
    run.env.reset(seed=0)
    for _ in range(3):
        run.env.step(pick_first_object(world, run.env.unwrapped))
    left = {name: (pose.position, pose.orientation) for name, pose in run.store.step(2).poses.items()}
    with TabletopEnv(preset="vima5", seed=99) as fresh, RunStore.open(tmp_path / "run.sqlite") as reopened:
        resumed = RecordInteractions(
            TabletopGymEnv(world=fresh, rotation=True), Recorder(run.config, tmp_path, reopened, fresh)
        )
        resumed.reset()
        assert_same_poses(fresh, left)
        assert len(reopened.episodes()) == 1  # putting the world back begins no episode
        _, _, _, _, info = resumed.step(ACTION)
        assert info["interaction"] == 3 and [s.step for s in reopened.steps()] == [0, 1, 2, 3]


def test_the_recorder_takes_no_layout_from_the_caller_and_only_its_own_world(run: Run):
    with pytest.raises(ValueError, match="chooses the layouts"):
        run.env.reset(options={"layout_seed": 1})
    with TabletopEnv(preset="vima5", seed=0) as other, pytest.raises(ValueError, match="records the recorder's world"):
        RecordInteractions(TabletopGymEnv(world=other), run.recorder)

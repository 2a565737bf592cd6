"""`RLSession`: one process's share of a SAC + RND / SAC + RE3 run (`ive explore --agent sac-rnd|sac-re3`).

SB3 SAC drives the world through `model.learn`: the session's Gymnasium env (`_SessionEnv`) turns each
action into one pick-place in the run's `TabletopEnv`, computes the step's intrinsic reward, and
records the interaction with the shared `Recorder`, exactly as every other method's interactions
are recorded, so the same evaluation scene graphs and metrics come out of the store. The agent is
reward-free: SAC's only reward is the intrinsic one, recomputed for every sampled batch by
`IntrinsicReplayBuffer`. Episodes are `config.episode_length` interactions from the seeded layouts
`episode_seed(seed, episode)` (SB3 sees them as time-limit truncations, so values bootstrap across
them). `RLSettings.pretrain_steps` reward-free steps come first, on layouts of their own
(`pretrain_seed`), and are not recorded as interactions.

Checkpoints (`<run>/rl/`): the SB3 model, its replay buffer and the intrinsic module's state, every
`RLSettings.checkpoint_every` recorded interactions, at every episode end, after pre-training, at
the end and when the session stops on an exception (Ctrl-C). `restore()` loads the latest one; the
interactions recorded after it (a kill -9) are rebuilt from the store (observations re-rendered
from the recorded poses, actions from the recorded outcome) and put back into the replay buffer,
so the learner loses at most their gradient steps; then the world is put back where the last
interaction left it. A resumed run is not bit-identical to an uninterrupted one (RNG streams).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from ive.runs.config import ExploreConfig
from ive.runs.recorder import OnProgress, Recorder, episode_seed, put_world_back, robot_record, set_poses
from ive.runs.store import PoseRecord, RunStore
from ive.tools.outcomes import FailureKind
from ive.world import GroundTruth

from .settings import RLSettings, require_rl

require_rl()

import torch  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

from .buffer import IntrinsicReplayBuffer  # noqa: E402
from .env import PickPlaceCommand, action_space, observation_space, to_command, top_view  # noqa: E402
from .intrinsic import RE3, RND, IntrinsicReward  # noqa: E402

log = logging.getLogger(__name__)

CHECKPOINT_DIR = "rl"
"""The learner's checkpoints, inside the run directory."""


def pretrain_seed(seed: int, episode: int) -> int:
    """Layout seed of a pre-training episode: distinct from every recorded episode's `episode_seed`."""
    return int(np.random.SeedSequence([seed, episode, 1]).generate_state(1)[0])


def make_intrinsic(obs_shape: tuple[int, int, int], capacity: int, settings: RLSettings, seed: int):
    """The intrinsic reward of `settings.algorithm` (``rnd`` or ``re3``)."""
    if settings.algorithm == "rnd":
        return RND(
            obs_shape,
            features=settings.rnd_features,
            learning_rate=settings.rnd_learning_rate,
            obs_clip=settings.rnd_obs_clip,
            gamma=settings.rnd_gamma,
            seed=seed,
        )
    if settings.algorithm == "re3":
        return RE3(
            obs_shape,
            capacity,
            k=settings.re3_k,
            features=settings.re3_features,
            beta0=settings.re3_beta0,
            rho=settings.re3_rho,
            seed=seed,
        )
    raise ValueError(f"not an intrinsic reward: {settings.algorithm!r}")


class _SAC(SAC):
    """SB3 SAC that times its gradient steps and calls hooks at the points where its state is consistent."""

    before_collect: Callable[[], None] | None = None
    after_store: Callable[[], None] | None = None
    train_seconds: float = 0.0

    def collect_rollouts(self, *args: Any, **kwargs: Any):
        if self.before_collect is not None:
            self.before_collect()  # the previous step is stored and trained on: a checkpoint is whole here
        return super().collect_rollouts(*args, **kwargs)

    def _store_transition(self, *args: Any, **kwargs: Any) -> None:
        super()._store_transition(*args, **kwargs)
        if self.after_store is not None:
            self.after_store()

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        start = time.perf_counter()
        super().train(gradient_steps, batch_size)
        self.train_seconds += time.perf_counter() - start

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "before_collect", "after_store"]


class _SessionEnv(gym.Env):
    """The session's world as SB3 sees it; all the logic is the session's (`_begin`, `_step`)."""

    metadata = {"render_modes": []}

    def __init__(self, session: RLSession) -> None:
        self.session = session
        self.observation_space = observation_space(session.settings.image_size)
        self.action_space = action_space(session.settings.rotation)
        self.last: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.last = self.session._begin()
        return self.last, {}

    def step(self, action: np.ndarray):
        if self.last is None:
            raise RuntimeError("step() before reset()")
        obs, reward, truncated, info = self.session._step(np.asarray(action), self.last)
        self.last = obs
        return obs, reward, False, truncated, info


class RLSession:
    """A SAC + RND or SAC + RE3 run over the run's world, recorded like every other method (see the module doc).

    Use as a context manager: ``restore()`` when resuming, then ``run(on_progress)``.
    """

    def __init__(
        self, config: ExploreConfig, out: Path, store: RunStore, world: GroundTruth, recorder: Recorder
    ) -> None:
        require_rl()
        self.config = config
        self.out = Path(out)
        self.store = store
        self.settings = RLSettings.for_config(config)
        self._threads = torch.get_num_threads()
        torch.set_num_threads(self.settings.torch_threads)
        self.env = world
        try:
            self.recorder = recorder
            self.capacity = max(1, config.steps + self.settings.pretrain_steps)
            self.intrinsic: IntrinsicReward = self._new_intrinsic()
            self.gym_env = _SessionEnv(self)
            self.venv = DummyVecEnv([lambda: self.gym_env])
            self.model: _SAC | None = None
        except BaseException:
            torch.set_num_threads(self._threads)
            raise
        self.pretrain_done = 0
        self.buffered = 0  # recorded interactions whose transitions are in the replay buffer
        self.on_progress: OnProgress | None = None
        self._resuming = False
        self._checkpoint_due = False
        self._train_mark = 0.0
        self._seconds = {"simulate": 0.0, "intrinsic": 0.0, "learn": 0.0, "checkpoint": 0.0, "wall": 0.0}
        self._steps_here = 0
        meta = {"agent": self.settings.name, **self.settings.to_dict()}
        store.set_meta("rl", meta)

    def __enter__(self) -> RLSession:
        return self

    def __exit__(self, kind: object, error: object, traceback: object) -> None:
        try:
            if kind is not None and self.model is not None:
                try:
                    self._checkpoint()
                except Exception:  # the original exception matters more
                    log.exception("could not save the learner's checkpoint on the way out")
            self._write_stats()
        finally:
            torch.set_num_threads(self._threads)

    @property
    def phase(self) -> str:
        """``"pretrain"`` while reward-free pre-training steps remain, then ``"budget"`` (recorded)."""
        return "pretrain" if self.pretrain_done < self.settings.pretrain_steps else "budget"

    # --- the learner -----------------------------------------------------------------------------

    def _new_intrinsic(self) -> IntrinsicReward:
        """A fresh intrinsic reward of the run's agent, over the learner's channel-first observations."""
        return make_intrinsic((3, *self.settings.image_size), self.capacity, self.settings, self.config.seed)

    def _new_model(self) -> _SAC:
        s = self.settings
        model = _SAC(
            "CnnPolicy",
            self.venv,
            learning_rate=s.learning_rate,
            buffer_size=self.capacity,
            learning_starts=s.learning_starts,
            batch_size=s.batch_size,
            tau=s.polyak_tau,
            gamma=s.gamma,
            train_freq=1,
            gradient_steps=s.gradient_steps,
            replay_buffer_class=IntrinsicReplayBuffer,
            ent_coef=f"auto_{s.initial_temperature}",
            policy_kwargs={"net_arch": list(s.net_arch), "features_extractor_kwargs": {"features_dim": s.features_dim}},
            seed=self.config.seed,
            device="cpu",
            verbose=0,
        )
        return self._attach(model)

    def _attach(self, model: _SAC) -> _SAC:
        model.replay_buffer.intrinsic = self.intrinsic
        model.before_collect = self._before_collect
        model.after_store = self._after_store
        self._train_mark = model.train_seconds
        return model

    def _before_collect(self) -> None:
        if self._checkpoint_due:
            self._checkpoint()

    def _after_store(self) -> None:
        if self.phase == "budget":
            self.buffered = self.recorder.steps_done

    # --- resuming --------------------------------------------------------------------------------

    def restore(self) -> None:
        """Load the latest learner checkpoint (if any; else a fresh learner is built by `run`).

        `run` then puts the interactions recorded after the checkpoint (all of them without one) into
        the replay buffer, and puts the world back (the layout of the current episode, then the poses
        of the last recorded interaction) when the learner first resets the env.
        """
        self._resuming = True
        directory = self._latest_checkpoint()
        if directory is None:
            log.info("no learner checkpoint in %s: a fresh learner continues the run", self.out)
            return
        try:
            state = json.loads((directory / "state.json").read_text())
            model = _SAC.load(directory / "sac.zip", env=self.venv, device="cpu")
            model.load_replay_buffer(directory / "replay_buffer.pkl")
            self.intrinsic.load_state_dict(torch.load(directory / "intrinsic.pt", weights_only=False))
        except Exception as error:  # a checkpoint we cannot read must not stop the run
            log.warning("cannot load the learner checkpoint %s (%s): a fresh learner continues", directory, error)
            self.intrinsic = self._new_intrinsic()
            return
        self.model = self._attach(model)
        self.pretrain_done = int(state["pretrain_done"])
        self.buffered = int(state["buffered"])

    def _refill(self, start: int) -> None:
        """Put the recorded interactions from `start` on, which the checkpoint lacks, into the replay buffer."""
        assert self.model is not None
        steps = list(self.store.steps())
        lost = [s for s in steps if s.step >= start]
        if not lost:
            return
        episodes = {e.episode: e for e in self.store.episodes()}
        previous = next((s for s in steps if s.step == start - 1), None)
        size = self.settings.image_size
        layout = None
        for step in lost:
            action = step.outcome.get("action")
            if step.episode != layout:
                self.env.reset(episodes[step.episode].seed)  # the episode's objects (random scenes differ)
                layout = step.episode
            same_episode = previous is not None and previous.episode == step.episode
            obs = self._render(previous.poses if same_episode else episodes[step.episode].poses, size)
            next_obs = self._render(step.poses, size)
            previous = step
            if action is None:
                continue
            reward = self.intrinsic.observe(obs, next_obs)
            truncated = (step.step + 1) % self.config.episode_length == 0
            infos = [{"TimeLimit.truncated": truncated, "terminal_observation": next_obs}] if truncated else [{}]
            self.model.replay_buffer.add(
                obs[None], next_obs[None], np.asarray([action], dtype=np.float32), np.array([reward]),
                np.array([truncated]), infos,
            )  # fmt: skip
            self.model.num_timesteps += 1
            self.buffered = step.step + 1
        log.info("put %d interactions recorded after the checkpoint back into the replay buffer", len(lost))

    def _render(self, poses: dict[str, PoseRecord], size: tuple[int, int]) -> np.ndarray:
        set_poses(self.env, poses)
        return top_view(self.env.observe().top.rgb, size)

    # --- running ---------------------------------------------------------------------------------

    def run(self, on_progress: OnProgress | None = None) -> None:
        self.on_progress = on_progress
        if on_progress:
            on_progress(self.recorder.progress())
        if self.model is None:
            self.model = self._new_model()
        if self._resuming:
            self._refill(self.buffered)
            self._resuming = False
        remaining = (self.settings.pretrain_steps - self.pretrain_done) + (self.config.steps - self.recorder.steps_done)
        if remaining <= 0:
            return
        start = time.perf_counter()
        try:
            self.model._last_obs = self.venv.reset()  # our reset: a new episode, or the world put back
            self.model.learn(total_timesteps=remaining, reset_num_timesteps=False, log_interval=None)
        finally:
            self._seconds["wall"] += time.perf_counter() - start
        self._checkpoint()

    def _begin(self) -> np.ndarray:
        """Start (or put back) the episode the next step belongs to; returns the observation."""
        config = self.config
        if self.phase == "pretrain":
            self.env.reset(pretrain_seed(config.seed, self.pretrain_done // config.episode_length))
        else:
            done = self.recorder.steps_done
            if done >= config.steps:
                pass  # the budget is spent (SB3 resets after the last truncation): leave the world as it is
            elif done % config.episode_length == 0:
                episode = done // config.episode_length
                seed = episode_seed(config.seed, episode)
                self.env.reset(seed)
                self.recorder.begin_episode(episode, seed, done, None)
            else:
                self._put_world_back(done)
        return top_view(self.env.observe().top.rgb, self.settings.image_size)

    def _put_world_back(self, done: int) -> None:
        """Mid-episode after a resume: the episode's layout, then the poses the last interaction left."""
        last = self.store.step(done - 1)
        if last is None:
            raise RuntimeError(f"the store has {done} interactions but no step {done - 1}")
        put_world_back(self.env, self.config.seed, last.episode, last.poses)

    def _step(self, action: np.ndarray, last: np.ndarray) -> tuple[np.ndarray, float, bool, dict[str, Any]]:
        """One interaction: act, observe, reward, record (in the budget); returns obs, reward, truncated, info."""
        config, env = self.config, self.env
        assert self.model is not None
        command = to_command(action, env.workspace, self.settings.rotation)
        random_action = self.model.num_timesteps < self.model.learning_starts
        start = time.perf_counter()
        result = env.pick_place(command.pick, command.place, command.rotation)
        observation = env.observe()
        obs = top_view(observation.top.rgb, self.settings.image_size)
        simulated = time.perf_counter()
        reward = float(self.intrinsic.observe(last, obs))
        rewarded = time.perf_counter()
        self._seconds["simulate"] += simulated - start
        self._seconds["intrinsic"] += rewarded - simulated
        self._steps_here += 1
        info = {"picked": result.picked, "left_workspace": result.left_workspace, "toppled": result.toppled}
        if self.phase == "pretrain":
            self.pretrain_done += 1
            ended = self.phase == "budget"
            self._checkpoint_due |= ended
            return obs, reward, ended or self.pretrain_done % config.episode_length == 0, info
        learned = self.model.train_seconds - self._train_mark
        self._train_mark = self.model.train_seconds
        self._seconds["learn"] += learned
        step = self.recorder.steps_done
        picked = result.picked
        outcome = {
            "succeeded": picked is not None,
            "failure": None if picked is not None else str(FailureKind.NOTHING_PICKED),
            "message": _message(command, result.picked),
            "pick_point": list(command.pick),
            "place_point": list(command.place),
            "rotation": command.rotation,
            "action": [float(v) for v in np.asarray(action, dtype=np.float32).reshape(-1)],
            **robot_record(result),
            "disturbed": list(result.moved),
        }
        cycle = {
            "agent": self.settings.name,
            "intrinsic_reward": reward,
            "random_action": random_action,
            "gradient_steps": int(self.model._n_updates),
            "seconds": {"simulate": simulated - start, "intrinsic": rewarded - simulated, "learn": learned},
        }
        if isinstance(self.intrinsic, RE3):
            cycle["beta"] = self.intrinsic.beta
        self.recorder.record(
            step=step,
            cycle=step,
            skill=command.skill(),
            outcome=outcome,
            succeeded=picked is not None,
            action=command.action_key(env.workspace),
            observation=observation,
            new_cycle=cycle,
            calls=(),
        )
        if self.on_progress:
            self.on_progress(self.recorder.progress())
        done = step + 1
        truncated = done % config.episode_length == 0
        if truncated or done % self.settings.checkpoint_every == 0 or done == config.steps:
            self._checkpoint_due = True
        return obs, reward, truncated, info

    # --- checkpoints -----------------------------------------------------------------------------

    def _latest_checkpoint(self) -> Path | None:
        root = self.out / CHECKPOINT_DIR
        latest = root / "latest"
        if not latest.is_file():
            return None
        directory = root / latest.read_text().strip()
        return directory if (directory / "state.json").is_file() else None

    def _checkpoint(self) -> None:
        """Save model, replay buffer and intrinsic state into a new directory, then point `latest` at it."""
        assert self.model is not None
        start = time.perf_counter()
        root = self.out / CHECKPOINT_DIR
        root.mkdir(exist_ok=True)
        name = f"checkpoint-{self.recorder.steps_done:06d}-{self.pretrain_done:06d}"
        staging = root / f"{name}.tmp"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        self.model.save(staging / "sac.zip")
        self.model.save_replay_buffer(staging / "replay_buffer.pkl")
        torch.save(self.intrinsic.state_dict(), staging / "intrinsic.pt")
        state = {
            "recorded": self.recorder.steps_done,
            "buffered": self.buffered,
            "pretrain_done": self.pretrain_done,
            "num_timesteps": int(self.model.num_timesteps),
            "gradient_steps": int(self.model._n_updates),
        }
        (staging / "state.json").write_text(json.dumps(state, indent=2) + "\n")
        final = root / name
        shutil.rmtree(final, ignore_errors=True)
        staging.rename(final)
        pointer = root / "latest.tmp"
        pointer.write_text(name + "\n")
        os.replace(pointer, root / "latest")
        for old in root.iterdir():
            if old.is_dir() and old.name.startswith("checkpoint-") and old.name != name:
                shutil.rmtree(old, ignore_errors=True)
        self._checkpoint_due = False
        self._seconds["checkpoint"] += time.perf_counter() - start

    # --- accounting ------------------------------------------------------------------------------

    def _write_stats(self) -> None:
        """Throughput of this process's share of the run, added to what earlier shares recorded (meta ``rl_stats``)."""
        if self.model is None:
            return
        previous = self.store.get_meta("rl_stats", {}) or {}
        seconds = {k: previous.get("seconds", {}).get(k, 0.0) + v for k, v in self._seconds.items()}
        env_steps = previous.get("env_steps", 0) + self._steps_here
        stats = {
            "env_steps": env_steps,
            "recorded_steps": self.recorder.steps_done,
            "pretrain_steps": self.pretrain_done,
            "gradient_steps": int(self.model._n_updates),
            "seconds": seconds,
            "env_steps_per_s": env_steps / seconds["wall"] if seconds["wall"] else None,
            "gradient_steps_per_s": self.model._n_updates / self.model.train_seconds
            if self.model.train_seconds
            else None,
            "train_seconds": self.model.train_seconds,
            "torch_threads": torch.get_num_threads(),
        }
        self.store.set_meta("rl_stats", stats)
        self._seconds = dict.fromkeys(self._seconds, 0.0)
        self._steps_here = 0


def _message(command: PickPlaceCommand, picked: str | None) -> str:
    (px, py), (qx, qy) = command.pick, command.place
    if picked is None:
        return f"nothing to pick at ({px:.3f}, {py:.3f})"
    return f"picked {picked} at ({px:.3f}, {py:.3f}), placed it at ({qx:.3f}, {qy:.3f})"

"""`RLSession`: one process's share of a SAC + RND / SAC + RE3 run (`ive explore --agent sac-rnd|sac-re3`).

SB3 SAC drives the run's world through `model.learn` and a stack of Gymnasium wrappers over one env:

    RecordInteractions(AddIntrinsicReward(DownscaleTopView(TabletopGymEnv(world=world))))

`TabletopGymEnv` (``ive/Tabletop-v0``) turns each action into one pick-place in the world;
`DownscaleTopView` gives the learner its small channel-first top view; `AddIntrinsicReward` rewards
the transition (RND or RE3); `RecordInteractions` (`ive.rl.recording`) owns the episode schedule and
records every interaction with the shared `Recorder`, exactly as every other method's interactions
are recorded, so the same evaluation scene graphs and metrics come out of the store. The agent is
reward-free: SAC's only reward is the intrinsic one, recomputed for every sampled batch by
`IntrinsicReplayBuffer`. Episodes are `config.episode_length` interactions from the seeded layouts
`episode_seed(seed, episode)` (SB3 sees them as time-limit truncations, so values bootstrap across
them). `RLSettings.pretrain_steps` reward-free steps come first, on layouts of their own
(`pretrain_seed`), and are not recorded as interactions. The session keeps the learner, its
checkpoints, the refill after a kill and the throughput statistics.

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
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ive.runs.config import ExploreConfig
from ive.runs.recorder import OnProgress, Recorder
from ive.runs.store import PoseRecord, RunStore
from ive.sim.gym_env import TabletopGymEnv
from ive.world import GroundTruth

from .recording import RecordInteractions, pretrain_seed
from .settings import RLSettings, require_rl
from .wrappers import AddIntrinsicReward, DownscaleTopView

require_rl()

import torch  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402
from stable_baselines3.common.logger import Logger  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

from .buffer import IntrinsicReplayBuffer  # noqa: E402
from .intrinsic import RE3, RND, IntrinsicReward  # noqa: E402

__all__ = ["CHECKPOINT_DIR", "RLSession", "make_intrinsic", "pretrain_seed"]

log = logging.getLogger(__name__)

CHECKPOINT_DIR = "rl"
"""The learner's checkpoints, inside the run directory."""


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

    replay_buffer: IntrinsicReplayBuffer  # replay_buffer_class below
    before_collect: Callable[[], None] | None = None
    after_store: Callable[[list[dict[str, Any]]], None] | None = None
    train_seconds: float = 0.0

    def collect_rollouts(self, *args: Any, **kwargs: Any):
        if self.before_collect is not None:
            self.before_collect()  # the previous step is stored and trained on: a checkpoint is whole here
        return super().collect_rollouts(*args, **kwargs)

    def _store_transition(self, replay_buffer, buffer_action, new_obs, reward, dones, infos) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        if self.after_store is not None:
            self.after_store(infos)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        start = time.perf_counter()
        super().train(gradient_steps, batch_size)
        self.train_seconds += time.perf_counter() - start

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "before_collect", "after_store"]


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
        self.world = world
        try:
            self.recorder = recorder
            self.capacity = max(1, config.steps + self.settings.pretrain_steps)
            self.intrinsic: IntrinsicReward = self._new_intrinsic()
            self.views = DownscaleTopView(
                TabletopGymEnv(world=world, rotation=self.settings.rotation), self.settings.image_size
            )
            self.rewards = AddIntrinsicReward(self.views, self.intrinsic)
            self.recording = RecordInteractions(
                self.rewards, recorder, pretrain_steps=self.settings.pretrain_steps, describe=self._describe
            )
            self.gym_env = self.recording  # what SB3 drives
            self.venv = DummyVecEnv([lambda: self.gym_env])
            self.model: _SAC | None = None
        except BaseException:
            torch.set_num_threads(self._threads)
            raise
        self.buffered = 0  # recorded interactions whose transitions are in the replay buffer
        self._resuming = False
        self._checkpoint_due = False
        self._train_mark = 0.0
        self._seconds = {"learn": 0.0, "checkpoint": 0.0, "wall": 0.0}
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
        return self.recording.phase

    @property
    def pretrain_done(self) -> int:
        """Pre-training steps taken (in this run, over all its processes)."""
        return self.recording.pretrain_done

    # --- the learner -----------------------------------------------------------------------------

    def _new_intrinsic(self) -> IntrinsicReward:
        """A fresh intrinsic reward of the run's agent, over the learner's channel-first observations."""
        return make_intrinsic((3, *self.settings.image_size), self.capacity, self.settings, self.config.seed)

    def _new_model(self) -> _SAC:
        s = self.settings
        assert s.learning_starts is not None  # RLSettings.for_config resolved it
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
        model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's default makes an empty /tmp/SB3-* per learn()
        model.replay_buffer.intrinsic = self.intrinsic
        model.before_collect = self._before_collect
        model.after_store = self._after_store
        self._train_mark = model.train_seconds
        return model

    def _before_collect(self) -> None:
        if self._checkpoint_due:
            self._checkpoint()

    def _after_store(self, infos: list[dict[str, Any]]) -> None:
        """A transition is in the replay buffer; the step's info says which (`RecordInteractions`)."""
        info, config = infos[0], self.config
        if "interaction" in info:
            done = info["interaction"] + 1
            self.buffered = done
            if done % config.episode_length == 0 or done % self.settings.checkpoint_every == 0 or done == config.steps:
                self._checkpoint_due = True
        elif info.get("pretrain_step", -1) + 1 == self.settings.pretrain_steps:
            self._checkpoint_due = True  # pre-training is over

    def _describe(self, reward: float, info: Mapping[str, Any]) -> dict[str, Any]:
        """The cycle record of a recorded interaction: its reward and what the learner was doing."""
        assert self.model is not None
        learned = self.model.train_seconds - self._train_mark
        self._train_mark = self.model.train_seconds
        self._seconds["learn"] += learned
        cycle = {
            "agent": self.settings.name,
            "intrinsic_reward": reward,
            "random_action": self.model.num_timesteps < self.model.learning_starts,
            "gradient_steps": int(self.model._n_updates),
            "seconds": {**info["seconds"], "learn": learned},
        }
        if isinstance(self.intrinsic, RE3):
            cycle["beta"] = self.intrinsic.beta
        return cycle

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
            self.intrinsic = self.rewards.intrinsic = self._new_intrinsic()
            return
        self.model = self._attach(model)
        self.recording.pretrain_done = int(state["pretrain_done"])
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
        layout = None
        for step in lost:
            action = step.outcome.get("action")
            if previous is not None and previous.episode == step.episode:
                before = previous.poses
            else:
                before = episodes[step.episode].poses
            if step.episode != layout:  # the episode's objects (random scenes differ)
                obs = self._view(before, layout_seed=episodes[step.episode].seed)
                layout = step.episode
            else:
                obs = self._view(before)
            next_obs = self._view(step.poses)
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

    def _view(self, poses: Mapping[str, PoseRecord], layout_seed: int | None = None) -> np.ndarray:
        """The learner's view of the world with the objects at recorded `poses` (on the layout of
        `layout_seed`, or the current one)."""
        options: dict[str, Any] = {"poses": {name: (p.position, p.orientation) for name, p in poses.items()}}
        if layout_seed is not None:
            options["layout_seed"] = layout_seed
        obs, _ = self.views.reset(options=options)
        return obs

    # --- running ---------------------------------------------------------------------------------

    def run(self, on_progress: OnProgress | None = None) -> None:
        self.recording.on_progress = on_progress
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
            self.model._last_obs = self.venv.reset()  # type: ignore[assignment]  # our reset, as SB3's own learn()
            # log_interval None: SB3's loop checks for it and never dumps logs (its annotation says int)
            self.model.learn(total_timesteps=remaining, reset_num_timesteps=False, log_interval=None)  # type: ignore[arg-type]
        finally:
            self._seconds["wall"] += time.perf_counter() - start
        self._checkpoint()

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
        here = {**self.rewards.seconds, **self._seconds}  # simulate, intrinsic, learn, checkpoint, wall
        seconds = {k: previous.get("seconds", {}).get(k, 0.0) + v for k, v in here.items()}
        env_steps = previous.get("env_steps", 0) + self.rewards.steps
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
        self.rewards.seconds = dict.fromkeys(self.rewards.seconds, 0.0)
        self.rewards.steps = 0

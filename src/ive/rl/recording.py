"""`RecordInteractions`: the run's episode schedule and its record, as a Gymnasium wrapper over a tabletop env.

Like Gymnasium's `RecordEpisodeStatistics`, the wrapper watches what passes through it and is not the
wiring: the learner drives the env as any Gymnasium env, and every step of the recorded budget is
written with the run's `Recorder`, exactly as every other method's interactions are, so the same
evaluation scene graphs and metrics come out of the store. It owns the schedule: reward-free
pre-training episodes first (`pretrain_steps` steps on `pretrain_seed` layouts, not recorded), then
episodes of `episode_length` interactions on the `episode_seed(seed, episode)` layouts, each begun
with `Recorder.begin_episode`; an episode ends as a truncation (values bootstrap across it). After a
resume it puts the world back where the last recorded interaction left it.

The env below must act in the recorder's world and report what `ive.sim.TabletopGymEnv` reports in
``info`` (the `PickPlaceResult` and the commanded points). Nothing here knows of the learner: what
the agent was doing at a step (its cycle record) comes from the `describe` callback.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from ive.runs.recorder import OnProgress, Recorder, episode_seed, pick_place_key, robot_record
from ive.tools.outcomes import FailureKind
from ive.world import PickPlaceResult, Workspace

Describe = Callable[[float, Mapping[str, Any]], dict[str, Any]]
"""(reward, step info) -> the interaction's cycle record (the store's ``cycles`` table)."""


def pretrain_seed(seed: int, episode: int) -> int:
    """Layout seed of a pre-training episode: distinct from every recorded episode's `episode_seed`."""
    return int(np.random.SeedSequence([seed, episode, 1]).generate_state(1)[0])


@dataclass(frozen=True)
class PickPlaceCommand:
    """A commanded pick-place in workspace units: pick and place points (m) and rotation (rad)."""

    pick: tuple[float, float]
    place: tuple[float, float]
    rotation: float

    def skill(self) -> str:
        """The interaction as the run store records it."""
        (px, py), (qx, qy) = self.pick, self.place
        return f"pick_place(pick=({px:.3f}, {py:.3f}), place=({qx:.3f}, {qy:.3f}), rotation={self.rotation:.3f})"

    def action_key(self, workspace: Workspace) -> str:
        """The discrete action the metrics count, as `ive.runs.recorder.pick_place_key`: pick cell > place cell."""
        return pick_place_key(self.pick, self.place, workspace)

    def message(self, picked: str | None) -> str:
        (px, py), (qx, qy) = self.pick, self.place
        if picked is None:
            return f"nothing to pick at ({px:.3f}, {py:.3f})"
        return f"picked {picked} at ({px:.3f}, {py:.3f}), placed it at ({qx:.3f}, {qy:.3f})"


def interaction_outcome(command: PickPlaceCommand, result: PickPlaceResult, action: np.ndarray) -> dict[str, Any]:
    """The outcome record of one interaction: success, the commanded points, the normalised action and
    what the robot reported."""
    picked = result.picked
    return {
        "succeeded": picked is not None,
        "failure": None if picked is not None else str(FailureKind.NOTHING_PICKED),
        "message": command.message(picked),
        "pick_point": list(command.pick),
        "place_point": list(command.place),
        "rotation": command.rotation,
        "action": [float(v) for v in np.asarray(action, dtype=np.float32).reshape(-1)],
        **robot_record(result),
        "disturbed": list(result.moved),
    }


def _reward_only(reward: float, info: Mapping[str, Any]) -> dict[str, Any]:
    return {"reward": reward}


class RecordInteractions(gym.Wrapper):
    """Runs the run's episode schedule over `env` and records each interaction of the budget (see the module doc).

    Args:
        env: an env acting in ``recorder.world`` (its `unwrapped` has that `world`), with
            `ive.sim.TabletopGymEnv`'s step info.
        recorder: the run's recorder; its config gives the seed, the budget (`steps`) and `episode_length`.
        pretrain_steps: unrecorded steps before the budget, on layouts of their own.
        describe: the cycle record of each recorded interaction (default: ``{"reward": reward}``).

    `reset` takes no options (the schedule chooses the layout) and passes `seed` on. Step info gains
    ``interaction`` (the recorded step's index) or ``pretrain_step`` (the pre-training step's). Once
    the budget is recorded, `reset` leaves the world as it is and `step` raises RuntimeError.
    `on_progress` (assignable) is called with the recorder's progress after each recorded interaction.
    """

    def __init__(
        self, env: gym.Env, recorder: Recorder, *, pretrain_steps: int = 0, describe: Describe | None = None
    ) -> None:
        super().__init__(env)
        if getattr(env.unwrapped, "world", None) is not recorder.world:
            raise ValueError("RecordInteractions records the recorder's world: wrap an env acting in recorder.world")
        self.recorder = recorder
        self.world = recorder.world
        self.pretrain_steps = pretrain_steps
        self.pretrain_done = 0
        self.describe: Describe = describe or _reward_only
        self.on_progress: OnProgress | None = None

    @property
    def phase(self) -> str:
        """``"pretrain"`` while pre-training steps remain, then ``"budget"`` (recorded)."""
        return "pretrain" if self.pretrain_done < self.pretrain_steps else "budget"

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start (or put back) the episode the next step belongs to."""
        if options:
            raise ValueError(
                f"RecordInteractions chooses the layouts (the run's schedule); got reset options {options}"
            )
        layout, begins = self._next_layout()
        obs, info = self.env.reset(seed=seed, options=layout)
        if begins is not None:
            episode, layout_seed, first_step = begins
            self.recorder.begin_episode(episode, layout_seed, first_step, None)
        return obs, info

    def _next_layout(self) -> tuple[dict[str, Any], tuple[int, int, int] | None]:
        """The reset options of the next episode, and (episode, seed, first step) if it is a recorded one's start."""
        config = self.recorder.config
        if self.phase == "pretrain":
            return {"layout_seed": pretrain_seed(config.seed, self.pretrain_done // config.episode_length)}, None
        done = self.recorder.steps_done
        if done >= config.steps:
            return {"keep_layout": True}, None  # the budget is spent (SB3 resets after the last truncation)
        episode = done // config.episode_length
        if done % config.episode_length == 0:
            seed = episode_seed(config.seed, episode)
            return {"layout_seed": seed}, (episode, seed, done)
        last = self.recorder.store.step(done - 1)  # mid-episode after a resume: where the last interaction left it
        if last is None:
            raise RuntimeError(f"the store has {done} interactions but no step {done - 1}")
        poses = {name: (pose.position, pose.orientation) for name, pose in last.poses.items()}
        return {"layout_seed": episode_seed(config.seed, last.episode), "poses": poses}, None

    def step(self, action: Any):
        config = self.recorder.config
        if self.phase == "pretrain":
            obs, reward, terminated, truncated, info = self.env.step(action)
            index = self.pretrain_done
            self.pretrain_done += 1
            ended = self.phase == "budget" or self.pretrain_done % config.episode_length == 0
            return obs, reward, terminated, truncated or ended, {**info, "pretrain_step": index}
        step = self.recorder.steps_done
        if step >= config.steps:
            raise RuntimeError(f"all {config.steps} interactions of the run are recorded: no step is left")
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._record(step, action, float(reward), info)
        ended = (step + 1) % config.episode_length == 0
        return obs, reward, terminated, truncated or ended, {**info, "interaction": step}

    def _record(self, step: int, action: Any, reward: float, info: Mapping[str, Any]) -> None:
        result: PickPlaceResult = info["result"]
        command = PickPlaceCommand(tuple(info["pick_xy"]), tuple(info["place_xy"]), float(info["rotation"]))
        cycle = self.describe(reward, info)
        self.recorder.record(
            step=step,
            cycle=step,
            skill=command.skill(),
            outcome=interaction_outcome(command, result, action),
            succeeded=result.picked is not None,
            action=command.action_key(self.world.workspace),
            observation=self.world.observe(),
            new_cycle=cycle,
            calls=(),
        )
        if self.on_progress:
            self.on_progress(self.recorder.progress())

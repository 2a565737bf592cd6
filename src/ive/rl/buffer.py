"""`IntrinsicReplayBuffer`: SB3's replay buffer whose sampled rewards are the intrinsic reward, fresh per batch.

SB3 SAC samples its batches through `ReplayBuffer._get_samples`; this subclass replaces the batch's
(stored, collection-time) rewards with `intrinsic.batch_rewards(batch_inds, samples)`, computed when
the batch is drawn, and tells the intrinsic reward about every transition that enters the buffer
(RE3 embeds it there). The intrinsic module is attached after construction and is not pickled with
the buffer (`save_replay_buffer`): the session checkpoints it separately and attaches it again.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from .intrinsic import IntrinsicReward


class IntrinsicReplayBuffer(ReplayBuffer):
    intrinsic: IntrinsicReward | None = None

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward, done, infos) -> None:
        if self.intrinsic is not None:
            self.intrinsic.on_add(self.pos, obs, next_obs)
        super().add(obs, next_obs, action, reward, done, infos)

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> ReplayBufferSamples:
        samples = super()._get_samples(batch_inds, env)
        if self.intrinsic is None:
            return samples
        return samples._replace(rewards=self.intrinsic.batch_rewards(batch_inds, samples))

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("intrinsic", None)
        return state

"""What the RL learner sees of the tabletop env and what it is rewarded with, as Gymnasium wrappers.

`DownscaleTopView` turns the env's top view into the learner's small channel-first image (the box
filter `top_view`); `AddIntrinsicReward` makes each step's reward the intrinsic reward of its
transition (RND, RE3: `ive.rl.intrinsic`). No torch here (the intrinsic module brings it), and
nothing of runs or recording (`ive.rl.recording`).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from PIL import Image

if TYPE_CHECKING:
    from .intrinsic import IntrinsicReward


def top_view(rgb: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """An (H, W, 3) uint8 camera image downscaled (box filter) to channel-first (3, h, w) uint8."""
    height, width = image_size
    image = Image.fromarray(np.ascontiguousarray(rgb)).resize((width, height), Image.Resampling.BOX)
    return np.ascontiguousarray(np.asarray(image, dtype=np.uint8).transpose(2, 0, 1))


class DownscaleTopView(gym.ObservationWrapper):
    """Observations: the (H, W, 3) top view downscaled to `image_size` (h, w), channel-first uint8,
    as SB3's image policies expect (no transposition needed)."""

    def __init__(self, env: gym.Env, image_size: tuple[int, int]) -> None:
        super().__init__(env)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.observation_space = spaces.Box(0, 255, shape=(3, *self.image_size), dtype=np.uint8)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return top_view(observation, self.image_size)


class AddIntrinsicReward(gym.Wrapper):
    """Rewards: the intrinsic reward of each transition, ``intrinsic.observe(obs, next_obs)`` (the env's
    own reward is dropped: the exploration baselines are reward-free).

    ``info["seconds"]`` says how long the step took below this wrapper (``simulate``) and how long the
    reward took (``intrinsic``); `seconds` and `steps` add them up over the wrapper's life. Assign
    `intrinsic` to swap the reward (a restored checkpoint's).
    """

    def __init__(self, env: gym.Env, intrinsic: IntrinsicReward) -> None:
        super().__init__(env)
        self.intrinsic = intrinsic
        self.seconds = {"simulate": 0.0, "intrinsic": 0.0}
        self.steps = 0
        self._last: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._last = obs
        return obs, info

    def step(self, action: Any):
        if self._last is None:
            raise RuntimeError("step() before reset()")
        start = time.perf_counter()
        obs, _, terminated, truncated, info = self.env.step(action)
        simulated = time.perf_counter()
        reward = float(self.intrinsic.observe(self._last, obs))
        rewarded = time.perf_counter()
        self._last = obs
        seconds = {"simulate": simulated - start, "intrinsic": rewarded - simulated}
        for key, value in seconds.items():
            self.seconds[key] += value
        self.steps += 1
        return obs, reward, terminated, truncated, {**info, "seconds": seconds}

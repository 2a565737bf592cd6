"""Intrinsic rewards of the RL baselines: RND (Burda et al. 2019) and RE3 (Seo et al. 2021), in torch.

Both take channel-first uint8 images, shape (N, 3, H, W), and serve SAC at two moments:

- `observe(obs, next_obs)`, once per environment step: updates the running statistics the official
  formulations keep (RND: observation mean/std and the std of the discounted intrinsic return; RE3:
  the step count of the beta schedule) and returns the step's reward, which the run records.
- `batch_rewards(batch_inds, samples)`, once per gradient step, from the replay buffer
  (`IntrinsicReplayBuffer`): the rewards SAC's critic target uses, recomputed for the sampled batch
  with the current predictor (RND, which also takes its predictor step there) or the current buffer
  (RE3), so old transitions never keep a stale novelty bonus.

RND: a fixed random target CNN and a trained predictor CNN (the official architectures: convs 8/4,
4/2, 3/1 with leaky ReLU, 512 features; the predictor adds two 512-unit ReLU layers); the reward is
the mean squared feature error on the *next* observation, observations normalised by a running
per-pixel mean/std and clipped to [-5, 5], the reward divided by the running std of the discounted
(gamma 0.99, non-episodic) intrinsic return.

RE3: a fixed random encoder (4 conv layers 3x3 with 32 filters, the first with stride 2, linear to 50,
LayerNorm, tanh; inputs scaled to [0, 1]) embeds each transition's observation once, when it enters
the buffer (as the official code does); the reward is log(d + 1) with d the distance to the k-th
nearest neighbour (k = 3) among all embeddings in the buffer, divided by a running std, times
beta_t = beta_0 (1 - rho)^t (beta_0 0.05, rho 1e-5, t the environment step). The extrinsic reward is
0 here, so SAC's reward is beta_t times the normalised RE3 reward.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
import torch
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch import nn


class IntrinsicReward(Protocol):
    """What the RL session and the replay buffer need from an intrinsic reward."""

    def observe(self, obs: np.ndarray, next_obs: np.ndarray) -> float: ...

    def on_add(self, pos: int, obs: np.ndarray, next_obs: np.ndarray) -> None: ...

    def batch_rewards(self, batch_inds: np.ndarray, samples: ReplayBufferSamples) -> torch.Tensor: ...

    def reward(self, obs: np.ndarray) -> np.ndarray: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def _batch(obs: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(N, C, H, W) float32 tensor of raw pixel values 0..255 (a single (C, H, W) image gets N = 1)."""
    tensor = torch.as_tensor(obs)
    if tensor.dim() == 3:
        tensor = tensor.unsqueeze(0)
    return tensor.to(torch.float32)


def _flat_size(module: nn.Module, shape: tuple[int, ...]) -> int:
    with torch.no_grad():
        return int(module(torch.zeros(1, *shape)).shape[1])


def _rms_state(rms: RunningMeanStd) -> dict[str, Any]:
    return {"mean": np.asarray(rms.mean).copy(), "var": np.asarray(rms.var).copy(), "count": float(rms.count)}


def _load_rms(rms: RunningMeanStd, state: dict[str, Any]) -> None:
    rms.mean = np.asarray(state["mean"], dtype=np.float64).copy()
    rms.var = np.asarray(state["var"], dtype=np.float64).copy()
    rms.count = float(state["count"])


def _orthogonal(module: nn.Module, gain: float) -> None:
    for layer in module.modules():
        if isinstance(layer, nn.Conv2d | nn.Linear):
            nn.init.orthogonal_(layer.weight, gain=gain)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)


# --- RND ------------------------------------------------------------------------------------------


def rnd_convs(channels: int) -> nn.Sequential:
    """The official RND convolution stack (as for Atari): 32x8/4, 64x4/2, 64x3/1, leaky ReLU."""
    return nn.Sequential(
        nn.Conv2d(channels, 32, 8, stride=4),
        nn.LeakyReLU(),
        nn.Conv2d(32, 64, 4, stride=2),
        nn.LeakyReLU(),
        nn.Conv2d(64, 64, 3, stride=1),
        nn.LeakyReLU(),
        nn.Flatten(),
    )


class RND:
    """Random Network Distillation over (3, H, W) uint8 images (see the module docstring).

    Args:
        obs_shape: (C, H, W) of the observations.
        features: size of the target's output (512 officially).
        learning_rate: Adam learning rate of the predictor (1e-4 officially).
        obs_clip: clip of the normalised observations (5 officially).
        gamma: discount of the intrinsic return whose running std normalises the reward (0.99).
        seed: seeds the random target and the predictor's initialisation.
    """

    name = "rnd"

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        features: int = 512,
        learning_rate: float = 1e-4,
        obs_clip: float = 5.0,
        gamma: float = 0.99,
        seed: int = 0,
    ) -> None:
        generator_state = torch.random.get_rng_state()
        torch.manual_seed(seed)
        try:
            channels = obs_shape[0]
            convs = rnd_convs(channels)
            flat = _flat_size(convs, obs_shape)
            self.target = nn.Sequential(convs, nn.Linear(flat, features))
            predictor_convs = rnd_convs(channels)
            self.predictor = nn.Sequential(
                predictor_convs,
                nn.Linear(flat, 512),
                nn.ReLU(),
                nn.Linear(512, 512),
                nn.ReLU(),
                nn.Linear(512, features),
            )
            _orthogonal(self.target, math.sqrt(2))
            _orthogonal(self.predictor, math.sqrt(2))
        finally:
            torch.random.set_rng_state(generator_state)
        for parameter in self.target.parameters():
            parameter.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.predictor.parameters(), lr=learning_rate)
        self.obs_shape = tuple(obs_shape)
        self.obs_clip = obs_clip
        self.gamma = gamma
        self.obs_rms = RunningMeanStd(shape=self.obs_shape)
        self.return_rms = RunningMeanStd(shape=())
        self.intrinsic_return = 0.0
        self.updates = 0

    # --- the formulation --------------------------------------------------------------------------

    def normalise(self, obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Observations whitened by the running per-pixel mean/std, clipped to [-clip, clip]."""
        x = _batch(obs)
        mean = torch.as_tensor(self.obs_rms.mean, dtype=torch.float32)
        std = torch.as_tensor(np.sqrt(self.obs_rms.var + 1e-8), dtype=torch.float32)
        return ((x - mean) / std).clamp(-self.obs_clip, self.obs_clip)

    def _errors(self, obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        x = self.normalise(obs)
        with torch.no_grad():
            target = self.target(x)
        return (self.predictor(x) - target).pow(2).mean(dim=1)

    def prediction_error(self, obs: np.ndarray | torch.Tensor) -> np.ndarray:
        """Mean squared error of the predictor against the target per observation (no update)."""
        with torch.no_grad():
            return self._errors(obs).numpy().astype(np.float64)

    @property
    def reward_std(self) -> float:
        """The running std of the discounted intrinsic return (what rewards are divided by)."""
        return float(np.sqrt(self.return_rms.var + 1e-8))

    def reward(self, obs: np.ndarray) -> np.ndarray:
        """Normalised intrinsic reward of arriving at each observation (no update)."""
        return self.prediction_error(obs) / self.reward_std

    def update(self, obs: np.ndarray | torch.Tensor) -> float:
        """One Adam step of the predictor on a batch of observations; returns the loss before it."""
        _, loss = self._train_step(obs)
        return loss

    def _train_step(self, obs: np.ndarray | torch.Tensor) -> tuple[torch.Tensor, float]:
        """One Adam step of the predictor on the mean error over `obs`; returns the per-observation errors
        (detached) and their mean, the loss, from before the step."""
        errors = self._errors(obs)
        loss = errors.mean()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        return errors.detach(), float(loss.detach())

    # --- serving SAC -----------------------------------------------------------------------------

    def observe(self, obs: np.ndarray, next_obs: np.ndarray) -> float:
        del obs
        self.obs_rms.update(_batch(next_obs).numpy().astype(np.float64))
        error = float(self.prediction_error(next_obs)[0])
        self.intrinsic_return = self.intrinsic_return * self.gamma + error
        self.return_rms.update(np.array([self.intrinsic_return]))
        return error / self.reward_std

    def on_add(self, pos: int, obs: np.ndarray, next_obs: np.ndarray) -> None:
        pass

    def batch_rewards(self, batch_inds: np.ndarray, samples: ReplayBufferSamples) -> torch.Tensor:
        """Rewards of the sampled transitions (error on next_obs) and one predictor step on them."""
        errors, _ = self._train_step(samples.next_observations)
        return (errors / self.reward_std).reshape(-1, 1).to(samples.rewards.dtype)

    # --- checkpoints -----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "kind": self.name,
            "target": self.target.state_dict(),
            "predictor": self.predictor.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "obs_rms": _rms_state(self.obs_rms),
            "return_rms": _rms_state(self.return_rms),
            "intrinsic_return": self.intrinsic_return,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("kind") != self.name:
            raise ValueError(f"not an RND state: {state.get('kind')!r}")
        self.target.load_state_dict(state["target"])
        self.predictor.load_state_dict(state["predictor"])
        self.optimizer.load_state_dict(state["optimizer"])
        _load_rms(self.obs_rms, state["obs_rms"])
        _load_rms(self.return_rms, state["return_rms"])
        self.intrinsic_return = float(state["intrinsic_return"])
        self.updates = int(state["updates"])


# --- RE3 ------------------------------------------------------------------------------------------


class RandomEncoder(nn.Module):
    """RE3's fixed random encoder: 4 convs 3x3 (32 filters, first stride 2), linear, LayerNorm, tanh."""

    def __init__(self, obs_shape: tuple[int, int, int], features: int = 50) -> None:
        super().__init__()
        channels = obs_shape[0]
        self.convs = nn.Sequential(
            nn.Conv2d(channels, 32, 3, stride=2),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        flat = _flat_size(self.convs, obs_shape)
        self.head = nn.Sequential(nn.Linear(flat, features), nn.LayerNorm(features))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(self.convs(obs / 255.0)))


class RE3:
    """Random Encoders for Efficient Exploration over (3, H, W) uint8 images (see the module docstring).

    Args:
        obs_shape: (C, H, W) of the observations.
        capacity: the replay buffer's size; embeddings are kept per buffer slot.
        k: the k of the k-nearest-neighbour distance (3).
        features: embedding size (50).
        beta0, rho: the weight schedule beta_t = beta0 (1 - rho)^t.
        seed: seeds the random encoder.
    """

    name = "re3"

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        capacity: int,
        k: int = 3,
        features: int = 50,
        beta0: float = 0.05,
        rho: float = 1e-5,
        seed: int = 0,
    ) -> None:
        generator_state = torch.random.get_rng_state()
        torch.manual_seed(seed)
        try:
            self.encoder = RandomEncoder(obs_shape, features)
        finally:
            torch.random.set_rng_state(generator_state)
        self.encoder.eval()
        for parameter in self.encoder.parameters():
            parameter.requires_grad_(False)
        self.obs_shape = tuple(obs_shape)
        self.capacity = capacity
        self.k = k
        self.beta0 = beta0
        self.rho = rho
        self.embeddings = torch.zeros(capacity, features)
        self.filled = torch.zeros(capacity, dtype=torch.bool)
        self.reward_rms = RunningMeanStd(shape=())
        self.steps = 0

    # --- the formulation --------------------------------------------------------------------------

    def embed(self, obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.encoder(_batch(obs))

    @property
    def beta(self) -> float:
        """beta_t = beta_0 (1 - rho)^t at the current environment step t."""
        return self.beta0 * (1.0 - self.rho) ** self.steps

    @property
    def size(self) -> int:
        return int(self.filled.sum())

    def knn_distance(self, queries: torch.Tensor, in_buffer: bool) -> torch.Tensor:
        """Distance from each query embedding to its k-th nearest neighbour among the buffer's embeddings.

        `in_buffer`: the queries are themselves in the buffer (a sampled batch), so the nearest
        "neighbour" at distance 0 is the query itself and the (k + 1)-th is taken, as the official code
        does. With fewer embeddings than that, the farthest one is used; with none, 0.
        """
        stored = self.embeddings[self.filled]
        if len(stored) == 0:
            return torch.zeros(len(queries))
        distances = torch.cdist(queries, stored)
        kth = min(self.k + 1 if in_buffer else self.k, len(stored))
        return torch.kthvalue(distances, kth, dim=1).values

    @property
    def reward_std(self) -> float:
        return float(np.sqrt(self.reward_rms.var + 1e-8))

    def raw_reward(self, obs: np.ndarray) -> np.ndarray:
        """log(d + 1) of each observation against the buffer (not normalised, not weighted)."""
        return torch.log1p(self.knn_distance(self.embed(obs), in_buffer=False)).numpy().astype(np.float64)

    def reward(self, obs: np.ndarray) -> np.ndarray:
        """beta_t times the normalised RE3 reward of observations not (yet) in the buffer (no update)."""
        return self.beta * self.raw_reward(obs) / self.reward_std

    # --- serving SAC -----------------------------------------------------------------------------

    def observe(self, obs: np.ndarray, next_obs: np.ndarray) -> float:
        """The reward of the transition from `obs` (RE3 embeds a transition's observation), then t += 1."""
        del next_obs
        value = float(self.reward(obs)[0])
        self.steps += 1
        return value

    def on_add(self, pos: int, obs: np.ndarray, next_obs: np.ndarray) -> None:
        self.embeddings[pos] = self.embed(obs)[0]
        self.filled[pos] = True

    def add(self, obs: np.ndarray) -> None:
        """Put observations into the next free slots (for use without a replay buffer, e.g. tests)."""
        start = self.size
        for offset, image in enumerate(_batch(obs)):
            self.on_add((start + offset) % self.capacity, image, image)

    def batch_rewards(self, batch_inds: np.ndarray, samples: ReplayBufferSamples) -> torch.Tensor:
        """beta_t log(d + 1) / std for the sampled transitions; the batch updates the running std."""
        queries = self.embeddings[torch.as_tensor(batch_inds, dtype=torch.long)]
        raw = torch.log1p(self.knn_distance(queries, in_buffer=True))
        self.reward_rms.update(raw.numpy().astype(np.float64))
        return (self.beta * raw / self.reward_std).reshape(-1, 1).to(samples.rewards.dtype)

    # --- checkpoints -----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "kind": self.name,
            "encoder": self.encoder.state_dict(),
            "embeddings": self.embeddings.clone(),
            "filled": self.filled.clone(),
            "reward_rms": _rms_state(self.reward_rms),
            "steps": self.steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("kind") != self.name:
            raise ValueError(f"not an RE3 state: {state.get('kind')!r}")
        self.encoder.load_state_dict(state["encoder"])
        if state["embeddings"].shape != self.embeddings.shape:
            raise ValueError(f"RE3 state for a buffer of {len(state['embeddings'])}, this one holds {self.capacity}")
        self.embeddings = state["embeddings"].clone()
        self.filled = state["filled"].clone()
        _load_rms(self.reward_rms, state["reward_rms"])
        self.steps = int(state["steps"])

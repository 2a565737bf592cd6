"""The policies' budgets, sizes and test, as a frozen dataclass written to each output's config.json.

`BCConfig` holds every knob of the goal-conditioned policies (the paper's Diffusion Policy and a spatial
action map learner), their training and their test in the simulator; `BCConfig.tiny()` is the CI size.
Knows nothing of torch, runs or simulators.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from ive.runs.config import ConfigError, check_count, check_number


@dataclass(frozen=True)
class BCConfig:
    """A goal-conditioned Diffusion Policy (and its goal-free variant) and its test in the simulator.

    Attributes:
        seed: seeds the evaluation scene and goals, initialisation, batches and sampling.
        budget: executed transitions each explorer trains on (its first ones); None: the smallest explorer's count.
        image_size: (height, width) the top view is resized to for the policy.
        horizon: actions per predicted chunk (one action is one pick-place; a multiple of 4 for the UNet).
        n_action_steps: actions of a chunk executed before the policy looks again.
        goal_horizon: hindsight goals are the frames 1..goal_horizon interactions ahead.
        down_dims, kernel_size, step_embedding: the 1D conditional UNet (Diffusion Policy: 512/1024/2048, 5, 128).
        features: the image encoder's output size (spatial-softmax keypoints and a pooled map).
        train_steps, batch_size, learning_rate, weight_decay, warmup_steps, ema_decay: AdamW with a cosine
            schedule and an EMA of the weights (Diffusion Policy: 1e-4, 1e-6, 500 warm-up, batch 64, for
            hundreds of thousands of steps; at 1e-4 a CPU budget of two thousand steps ends before the policy
            learns to read its goal, so the rate here is 1e-3).
        diffusion_steps, inference_steps: DDPM training steps (squaredcos_cap_v2, epsilon prediction,
            clip_sample) and the DDIM steps that sample an action.
        goals: evaluation goals, half of one scripted skill and half of two, from one fixed scene on a
            reserved layout seed; trials: rollouts per goal (Table 1: six goals, two trials, k/12).
        max_actions: pick-places a goal-conditioned rollout may take.
        free_rollouts, free_actions: the goal-free variant's rollouts from the same scene, and their length.
        variants: which policies to train: ``goal`` (goal-conditioned), ``free`` (no goal).
        checkpoint_every: training steps between checkpoints.
    """

    seed: int = 0
    budget: int | None = None
    image_size: tuple[int, int] = (64, 128)
    horizon: int = 4
    n_action_steps: int = 1
    goal_horizon: int = 2
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    step_embedding: int = 64
    features: int = 128
    train_steps: int = 2000
    batch_size: int = 64
    learning_rate: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 200
    ema_decay: float = 0.995
    diffusion_steps: int = 100
    inference_steps: int = 10
    goals: int = 6
    trials: int = 2
    max_actions: int = 4
    free_rollouts: int = 12
    free_actions: int = 2
    variants: tuple[str, ...] = ("goal", "free")
    checkpoint_every: int = 100

    def __post_init__(self) -> None:
        for name in ("image_size", "down_dims", "variants"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        if self.budget is not None:
            check_count("budget", self.budget, 2)
        if len(self.image_size) != 2 or any(s % 8 or s <= 0 for s in self.image_size):
            raise ConfigError(f"image_size must be (height, width), multiples of 8, got {self.image_size}")
        check_count("horizon", self.horizon)
        levels = len(self.down_dims) - 1
        if self.horizon % (2**levels):
            raise ConfigError(f"horizon must be a multiple of {2**levels} for {len(self.down_dims)} UNet levels")
        check_count("n_action_steps", self.n_action_steps, 1, self.horizon)
        check_count("goal_horizon", self.goal_horizon, 1, self.horizon)
        for name in ("kernel_size", "step_embedding", "features", "train_steps", "batch_size", "diffusion_steps"):
            check_count(name, getattr(self, name))
        check_count("inference_steps", self.inference_steps, 1, self.diffusion_steps)
        for name in ("goals", "trials", "max_actions", "free_rollouts", "free_actions", "checkpoint_every"):
            check_count(name, getattr(self, name))
        check_count("warmup_steps", self.warmup_steps, 0)
        check_number("learning_rate", self.learning_rate, positive=True)
        check_number("weight_decay", self.weight_decay)
        if not 0 <= self.ema_decay < 1:
            raise ConfigError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        unknown = set(self.variants) - {"goal", "free"}
        if unknown or not self.variants:
            raise ConfigError(f"variants must be some of 'goal', 'free'; got {list(self.variants)}")

    @classmethod
    def tiny(cls, **changes: Any) -> BCConfig:
        """A size for CI: trains both variants and evaluates them in well under two minutes."""
        base = cls(
            image_size=(32, 64), down_dims=(32, 64), horizon=2, kernel_size=3, step_embedding=32, features=32,
            train_steps=60, batch_size=16, warmup_steps=10, diffusion_steps=20, inference_steps=4, goals=2,
            trials=1, max_actions=2, free_rollouts=2, free_actions=1, checkpoint_every=30,
        )  # fmt: skip
        return replace(base, **changes)

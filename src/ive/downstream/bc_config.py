"""The policies' sizes, budgets and test, as frozen dataclasses written to each output's config.json.

`BCConfig` holds the test (goals per scene, trials, the goal-free rollouts), which learners run, and each
learner's own config: `SpatialConfig` (spatial action maps, after Transporter Networks) and `DiffusionConfig`
(the paper's Diffusion Policy). `BCConfig.tiny()` is the CI size. Knows nothing of torch, runs or simulators.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

from ive.runs.config import ConfigError, check_count, check_number

LEARNERS = ("spatial", "diffusion", "retrieval")
"""The policies: spatial action maps, the paper's Diffusion Policy, and nearest-neighbour retrieval of the
explorer's own transitions (no training: whether the data contain the answer, not whether it was learnt)."""

VARIANTS = ("goal", "free")


def _tuple_fields(config: Any, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(config, name)
        if isinstance(value, list):
            object.__setattr__(config, name, tuple(value))


def _nested(config: Any, name: str, kind: type) -> None:
    value = getattr(config, name)
    if isinstance(value, dict):
        known = {f.name for f in fields(kind)}
        unknown = set(value) - known
        if unknown:
            raise ConfigError(f"{name}: unknown fields {sorted(unknown)}; expected some of {sorted(known)}")
        object.__setattr__(config, name, kind(**value))


@dataclass(frozen=True)
class SpatialConfig:
    """Spatial action maps: a pick scorer and a place scorer over the top-down map's pixels.

    Attributes:
        width: channels of the scorers' first scale (doubled at each of the three).
        train_steps, batch_size, learning_rate: Adam on the two cross-entropies.
        shift: pixels of the random translation applied to a sample's maps and points alike.
        sample: draw pick and place from the maps (True: the policy's own distribution, so trials of a goal differ) or
            take the most likely pixels (then every trial of a goal is the same rollout).
    """

    width: int = 16
    train_steps: int = 300
    batch_size: int = 8
    learning_rate: float = 1e-3
    shift: int = 4
    sample: bool = True

    def __post_init__(self) -> None:
        if self.width % 8:
            raise ConfigError(f"spatial.width must be a multiple of 8 (GroupNorm's groups), got {self.width}")
        for name in ("width", "train_steps", "batch_size"):
            check_count(f"spatial.{name}", getattr(self, name))
        check_count("spatial.shift", self.shift, 0)
        check_number("spatial.learning_rate", self.learning_rate, positive=True)


@dataclass(frozen=True)
class DiffusionConfig:
    """The paper's goal-conditioned Diffusion Policy (Chi et al. 2023), sized for a CPU.

    Attributes:
        horizon: actions per predicted chunk (one action is one pick-place; a multiple of 4 for the UNet).
        n_action_steps: actions of a chunk executed before the policy looks again.
        down_dims, kernel_size, step_embedding: the 1D conditional UNet (Diffusion Policy: 512/1024/2048, 5, 128).
        features: the image encoder's output size (spatial-softmax keypoints and a pooled map).
        train_steps, batch_size, learning_rate, weight_decay, warmup_steps, ema_decay: AdamW with a cosine
            schedule and an EMA of the weights (Diffusion Policy: 1e-4, 1e-6, 500 warm-up, batch 64, for
            hundreds of thousands of steps; a CPU budget of a few thousand steps needs the higher rate).
        diffusion_steps, inference_steps: DDPM training steps (squaredcos_cap_v2, epsilon prediction,
            clip_sample) and the DDIM steps that sample an action (as its reference does on the real robot).
        pool: the maps are average-pooled by this factor before the image encoder (its cost falls with the
            square; Diffusion Policy's own images are 96 x 96).
    """

    horizon: int = 4
    n_action_steps: int = 1
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    step_embedding: int = 64
    features: int = 128
    train_steps: int = 2000
    batch_size: int = 32
    learning_rate: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    ema_decay: float = 0.995
    diffusion_steps: int = 100
    inference_steps: int = 8
    pool: int = 2

    def __post_init__(self) -> None:
        _tuple_fields(self, ("down_dims",))
        check_count("diffusion.pool", self.pool, 1, 8)
        check_count("diffusion.horizon", self.horizon)
        levels = len(self.down_dims) - 1
        if self.horizon % (2**levels):
            raise ConfigError(f"diffusion.horizon must be a multiple of {2**levels} for {len(self.down_dims)} levels")
        check_count("diffusion.n_action_steps", self.n_action_steps, 1, self.horizon)
        for name in ("kernel_size", "step_embedding", "features", "train_steps", "batch_size", "diffusion_steps"):
            check_count(f"diffusion.{name}", getattr(self, name))
        check_count("diffusion.inference_steps", self.inference_steps, 1, self.diffusion_steps)
        check_count("diffusion.warmup_steps", self.warmup_steps, 0)
        check_number("diffusion.learning_rate", self.learning_rate, positive=True)
        check_number("diffusion.weight_decay", self.weight_decay)
        if not 0 <= self.ema_decay < 1:
            raise ConfigError(f"diffusion.ema_decay must be in [0, 1), got {self.ema_decay}")


@dataclass(frozen=True)
class BCConfig:
    """The policies and their test in the simulator.

    Attributes:
        budget: executed transitions each explorer trains on (its first ones); None: the smallest explorer's count.
        learners: which policies to train and test (`LEARNERS`).
        variants: ``goal`` (goal-conditioned; tested on the goals) and ``free`` (no goal; tested on the same
            goals as a baseline, and by the paper's non-conditional measures). Retrieval is goal-conditioned only.
        free_learners: the learners that also train a goal-free variant (when `variants` has ``free``).
        free_train_seeds, diffusion_train_seeds: at most this many training seeds for the goal-free variants and
            for the Diffusion Policy (None: the protocol's every training seed): the two costliest extras.
        map_size: (rows, columns) of the top-down map every policy sees.
        goal_horizon: hindsight goals are the scenes 1..goal_horizon interactions ahead, within an episode.
        fixed_goals: goals from each explorer seed's first layout (the paper's fixed initial observation).
        unseen_layouts, unseen_goals: the second test: goals on layouts no run can draw, per layout.
        validation_layouts, validation_goals: goals on other reserved layouts, for choosing sizes and steps
            (never reported as a result).
        trials: rollouts per goal; slack: pick-places a rollout may take beyond the planner's.
        free_rollouts, free_actions: the goal-free policy's rollouts from the fixed scene (distinct graphs
            reached, their entropy).
        spatial, diffusion: the learners' configs.
    """

    budget: int | None = None
    learners: tuple[str, ...] = LEARNERS
    variants: tuple[str, ...] = VARIANTS
    free_learners: tuple[str, ...] = ("spatial",)
    free_train_seeds: int | None = 1
    diffusion_train_seeds: int | None = 1
    map_size: tuple[int, int] = (64, 128)
    goal_horizon: int = 2
    fixed_goals: int = 30
    unseen_layouts: int = 10
    unseen_goals: int = 3
    validation_layouts: int = 5
    validation_goals: int = 4
    trials: int = 3
    slack: int = 1
    free_rollouts: int = 12
    free_actions: int = 2
    spatial: SpatialConfig = field(default_factory=SpatialConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def __post_init__(self) -> None:
        _tuple_fields(self, ("learners", "variants", "free_learners", "map_size"))
        _nested(self, "spatial", SpatialConfig)
        _nested(self, "diffusion", DiffusionConfig)
        if self.budget is not None:
            check_count("budget", self.budget, 2)
        unknown = set(self.learners) - set(LEARNERS)
        if unknown or not self.learners:
            raise ConfigError(f"learners must be some of {', '.join(LEARNERS)}; got {list(self.learners)}")
        unknown = set(self.variants) - set(VARIANTS)
        if unknown or not self.variants:
            raise ConfigError(f"variants must be some of 'goal', 'free'; got {list(self.variants)}")
        unknown = set(self.free_learners) - {"spatial", "diffusion"}
        if unknown:
            raise ConfigError(f"free_learners must be some of 'spatial', 'diffusion'; got {list(self.free_learners)}")
        if len(self.map_size) != 2 or any(s % 8 or s <= 0 for s in self.map_size):
            raise ConfigError(f"map_size must be (rows, columns), multiples of 8, got {self.map_size}")
        for name in ("goal_horizon", "fixed_goals", "unseen_layouts", "unseen_goals", "trials", "free_rollouts"):
            check_count(name, getattr(self, name))
        for name in ("validation_layouts", "validation_goals", "free_actions"):
            check_count(name, getattr(self, name))
        check_count("slack", self.slack, 0)
        for name in ("free_train_seeds", "diffusion_train_seeds"):
            if getattr(self, name) is not None:
                check_count(name, getattr(self, name))

    def train_seeds(self, learner: str, variant: str, available: int) -> int:
        """How many of `available` training seeds a learner's variant trains."""
        limits = [available]
        if variant == "free" and self.free_train_seeds is not None:
            limits.append(self.free_train_seeds)
        if learner == "diffusion" and self.diffusion_train_seeds is not None:
            limits.append(self.diffusion_train_seeds)
        return min(limits)

    @classmethod
    def tiny(cls, **changes: Any) -> BCConfig:
        """A size for CI: every learner and test path, in well under two minutes."""
        base = cls(
            map_size=(32, 64), fixed_goals=3, unseen_layouts=1, unseen_goals=2, validation_layouts=1,
            validation_goals=2, trials=1, free_rollouts=2, free_actions=1,
            free_learners=("spatial", "diffusion"), spatial=SpatialConfig(width=8, train_steps=30, batch_size=4),
            diffusion=DiffusionConfig(
                horizon=2, down_dims=(32, 64), kernel_size=3, step_embedding=32, features=32, train_steps=30,
                batch_size=8, warmup_steps=5, diffusion_steps=20, inference_steps=4,
            ),
        )  # fmt: skip
        return replace(base, **changes)

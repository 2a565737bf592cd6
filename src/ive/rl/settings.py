"""The RL baselines' agent config (every hyperparameter, tunable per run), and the check for the `rl` extra.

Nothing here imports torch: `RLSettings` is the ``rl`` kind of `ive.runs.AgentConfig` (saved in
config.json and recorded into every RL run's store, meta key ``"rl"``), and the check runs before
anything heavy is loaded.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, replace
from typing import ClassVar

from ive.runs.config import AgentConfig, ConfigError, ExploreConfig, check_count, register_agent_config

RL_EXTRA_HINT = (
    "install the rl extra: pip install -e '.[rl]' (or: pip install torch==2.13.0 'stable-baselines3>=2.3,<3', "
    "torch first, to get the CPU build)"
)


class RLExtraMissingError(ConfigError):
    """torch or stable-baselines3 is not installed, so `--agent sac-rnd|sac-re3` cannot run."""


def require_rl() -> None:
    """Raise `RLExtraMissingError` with the install command if torch or stable-baselines3 is missing."""
    missing = [name for name in ("torch", "stable_baselines3") if importlib.util.find_spec(name) is None]
    if missing:
        raise RLExtraMissingError(f"the RL baselines need {' and '.join(missing)}: {RL_EXTRA_HINT}")


ALGORITHMS = ("rnd", "re3")
"""The intrinsic rewards: RND (Burda et al. 2019) and RE3 (Seo et al. 2021)."""


@register_agent_config
@dataclass(frozen=True)
class RLSettings(AgentConfig):
    """Every knob of the SAC + RND / RE3 baselines (defaults: `for_config`).

    Attributes:
        algorithm: the intrinsic reward, ``rnd`` or ``re3`` (methods ``sac-rnd``, ``sac-re3``).
        pretrain_steps: reward-free training steps before the recorded budget, on layouts of their own.
        learning_starts: uniformly random actions before the first gradient step (SB3's warm-up);
            None: 1/8 of the interactions (pre-training included), clamped to [10, 100].
        image_size: (height, width) of the observation: the top view (128 x 256) downscaled with a box
            filter, aspect ratio kept; channel-first uint8 RGB.
        rotation: whether the action has a fifth component, the rotation of the placed object.
        batch_size, learning_rate, gamma, net_arch, features_dim: SB3 SAC's (CnnPolicy, NatureCNN).
        polyak_tau: SAC's soft target update coefficient (SB3's `tau`, renamed: `tau` is the loop's retrieval
            threshold).
        initial_temperature: SAC's entropy temperature alpha at the start; it is then tuned
            automatically (target entropy -dim(action)). 0.1, as RE3's official SAC configuration
            (SB3's default, 1.0, lets the entropy bonus swamp rewards of the size intrinsic rewards have).
        gradient_steps: gradient steps after each interaction (``train_freq`` is 1).
        checkpoint_every: save the learner (model, replay buffer, intrinsic state) every this many
            recorded interactions, at every episode end and when the session stops.
        torch_threads: torch's intra-op threads while the session runs (restored afterwards). One:
            on the 2-core machine, shared with the simulator and other processes, two threads made a
            gradient step several times slower (OpenMP threads contending) than one.
        rnd_*: RND (Burda et al. 2019): predictor learning rate, feature size, observation clip,
            discount of the intrinsic return whose running std normalises the reward.
        re3_*: RE3 (Seo et al. 2021): k of the k-NN, embedding size, beta_0 and its decay rho
            (beta_t = beta_0 (1 - rho)^t).
    """

    kind: ClassVar[str] = "rl"

    algorithm: str = "rnd"
    pretrain_steps: int = 0
    learning_starts: int | None = None
    image_size: tuple[int, int] = (48, 96)
    rotation: bool = True
    batch_size: int = 128
    learning_rate: float = 3e-4
    gamma: float = 0.99
    polyak_tau: float = 0.005
    initial_temperature: float = 0.1
    gradient_steps: int = 1
    net_arch: tuple[int, ...] = (256, 256)
    features_dim: int = 256
    checkpoint_every: int = 50
    torch_threads: int = 1
    rnd_learning_rate: float = 1e-4
    rnd_features: int = 512
    rnd_obs_clip: float = 5.0
    rnd_gamma: float = 0.99
    re3_k: int = 3
    re3_features: int = 50
    re3_beta0: float = 0.05
    re3_rho: float = 1e-5

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ConfigError(f"algorithm must be one of {', '.join(ALGORITHMS)}; got {self.algorithm!r}")
        check_count("pretrain_steps", self.pretrain_steps, 0)
        height, width = self.image_size
        if height < 36 or width < 36:
            raise ConfigError(f"image_size must be at least 36 x 36 for the CNNs, got {self.image_size}")
        for name in ("batch_size", "gradient_steps", "checkpoint_every", "re3_k", "features_dim", "torch_threads"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.learning_starts is not None:
            check_count("learning_starts", self.learning_starts, 0)
        if not 0 < self.polyak_tau <= 1:
            raise ConfigError(f"polyak_tau must be in (0, 1], got {self.polyak_tau}")

    @property
    def name(self) -> str:
        """The method's name: ``sac-rnd`` or ``sac-re3``."""
        return f"sac-{self.algorithm}"

    @classmethod
    def for_config(cls, config: ExploreConfig) -> RLSettings:
        """The settings a run uses: its agent's, with an unset `learning_starts` resolved to 1/8 of the
        interactions (pre-training included), clamped to [10, 100]."""
        settings = config.agent
        if not isinstance(settings, RLSettings):
            raise ConfigError(f"the run's agent is {settings.kind!r}, not an RL baseline")
        if settings.learning_starts is not None:
            return settings
        total = config.steps + settings.pretrain_steps
        return replace(settings, learning_starts=min(100, max(10, total // 8)))

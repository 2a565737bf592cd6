"""The configuration of one exploration run: every knob `ive explore` has, validated, saved as config.json.

A run directory's `config.json` is the whole recipe: `ive explore --resume DIR` reads it back, and
comparisons name methods by `ExploreConfig.method`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

AGENTS = ("ive", "random", "sac-rnd", "sac-re3")
"""`ive`: the imagine-verify-execute loop; `random`: the random tool selector; `sac-*`: RL baselines."""

EXPLORERS = ("auto", "symbolic", "vlm", "rule")
"""`auto` is `vlm` when a model is configured and `symbolic` otherwise."""

PRESETS = ("vima5", "vima4")
ORACLE_LEVELS = ("coarse", "fine")
RL_AGENTS = ("sac-rnd", "sac-re3")
VLM_REPLANS = 2
SYMBOLIC_REPLANS = 10


class ConfigError(ValueError):
    """A configuration that cannot run: the message says which field and why, in one line."""


@dataclass(frozen=True)
class ExploreConfig:
    """Everything that decides what a run does (defaults are `ive explore`'s).

    Attributes:
        preset: named scene (`vima5`, `vima4`), or None for `n_objects` random objects.
        n_objects: objects in a random scene, 3-8.
        seed: seeds the episode layouts, the agent and the action tools.
        steps: interaction budget; one interaction is one attempted skill (one pick-place).
        episode_length: interactions per episode; each episode starts from a new seeded layout.
        agent: see `AGENTS`.
        explorer: see `EXPLORERS`; `rule` is the rule-based ablation.
        model: model backend spec (see `ive.models.from_spec`), or None to run offline.
        max_skills: N, the most skills per proposal.
        lookahead: skills the offline symbolic explorer imagines ahead (at most N); 1 replans after
            every skill, which explored best (see `ive.agent.symbolic.SymbolicExplorer`).
        history: h, transitions the Verifier sees.
        tau: retrieval threshold on graph edit distance (graphs with distance < tau are retrieved).
        max_replans: replans after a Verifier NO before the fallback; None picks by explorer:
            `VLM_REPLANS` for a model (each replan is a model call), `SYMBOLIC_REPLANS` offline (each
            costs milliseconds, and the symbolic explorer learns which skills the tools refuse only
            from the Verifier's NO).
        use_memory: False for the w/o-memory ablation.
        use_verifier: False for the w/o-verifier ablation.
        oracle_level: the evaluation oracle's relation set (`coarse`: Stacked On / Near).
        save_frames: save both camera views after every interaction as PNG.
        pretrain_steps: RL agents only: reward-free training steps before the recorded budget.
    """

    preset: str | None = "vima5"
    n_objects: int = 5
    seed: int = 0
    steps: int = 30
    episode_length: int = 100
    agent: str = "ive"
    explorer: str = "auto"
    model: str | None = None
    max_skills: int = 3
    lookahead: int = 1
    history: int = 5
    tau: float = 3.0
    max_replans: int | None = None
    use_memory: bool = True
    use_verifier: bool = True
    oracle_level: str = "coarse"
    save_frames: bool = True
    pretrain_steps: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ConfigError(f"steps must be at least 1, got {self.steps}")
        if self.episode_length < 1:
            raise ConfigError(f"episode_length must be at least 1, got {self.episode_length}")
        if self.agent not in AGENTS:
            raise ConfigError(f"agent must be one of {', '.join(AGENTS)}; got {self.agent!r}")
        if self.explorer not in EXPLORERS:
            raise ConfigError(f"explorer must be one of {', '.join(EXPLORERS)}; got {self.explorer!r}")
        if self.explorer == "vlm" and self.model is None:
            raise ConfigError("--explorer vlm needs a model: pass --model (e.g. gpt-4o, replay:DIR)")
        if self.preset is not None and self.preset not in PRESETS:
            raise ConfigError(f"preset must be one of {', '.join(PRESETS)} or none; got {self.preset!r}")
        if self.preset is None and not 3 <= self.n_objects <= 8:
            raise ConfigError(f"n_objects must be between 3 and 8, got {self.n_objects}")
        if self.oracle_level not in ORACLE_LEVELS:
            raise ConfigError(f"oracle must be one of {', '.join(ORACLE_LEVELS)}; got {self.oracle_level!r}")
        for name in ("max_skills", "history", "lookahead"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.max_replans is not None and self.max_replans < 0:
            raise ConfigError(f"max_replans must be non-negative, got {self.max_replans}")
        if self.tau <= 0:
            raise ConfigError(f"tau must be positive, got {self.tau}")
        if self.pretrain_steps < 0:
            raise ConfigError(f"pretrain_steps must be non-negative, got {self.pretrain_steps}")
        if self.pretrain_steps and self.agent not in RL_AGENTS:
            raise ConfigError("pretrain_steps applies only to the RL agents (sac-rnd, sac-re3)")

    @property
    def offline(self) -> bool:
        """True when no model is involved: the symbolic reasoner, the baselines, or RL."""
        return self.model is None

    @property
    def resolved_explorer(self) -> str:
        """The explorer actually used: `auto` resolved by whether a model is configured."""
        if self.explorer == "auto":
            return "vlm" if self.model else "symbolic"
        return self.explorer

    @property
    def replans(self) -> int:
        """`max_replans`, or the explorer's default when it is None."""
        if self.max_replans is not None:
            return self.max_replans
        return VLM_REPLANS if self.resolved_explorer == "vlm" else SYMBOLIC_REPLANS

    @property
    def method(self) -> str:
        """A short name for comparisons: `ive`, `random`, `no-memory`, `no-verifier`, `rule`, `sac-rnd`, ...

        Ablations combine with `+`; a model is appended after `@` (`ive@gpt-4o`).
        """
        if self.agent != "ive":
            return self.agent
        parts = ["rule"] if self.explorer == "rule" else []
        if not self.use_memory:
            parts.append("no-memory")
        if not self.use_verifier:
            parts.append("no-verifier")
        name = "+".join(parts) or "ive"
        return f"{name}@{self.model}" if self.model else name

    # --- persistence --------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> ExploreConfig:
        """The config a `to_dict` wrote; unknown fields are an error, not silently dropped."""
        if not isinstance(record, dict):
            raise ConfigError(f"a config must be a JSON object, got {type(record).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(record) - known)
        if unknown:
            raise ConfigError(f"unknown config fields: {', '.join(unknown)}")
        try:
            return cls(**record)
        except TypeError as error:
            raise ConfigError(f"bad config: {error}") from None

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> ExploreConfig:
        if not path.is_file():
            raise ConfigError(f"no config file at {path}: is it a run directory written by `ive explore`?")
        try:
            record = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ConfigError(f"{path} is not valid JSON: {error}") from None
        return cls.from_dict(record)

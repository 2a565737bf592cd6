"""The configuration of one exploration run: the world, the agent, the budget; validated, saved as config.json.

`ExploreConfig` is a world (`WorldConfig`), an agent (an `AgentConfig`: which kind of agent and its
knobs) and the run's seed, budget and episode length. A run directory's `config.json` is the whole
recipe: `ive explore --resume DIR` reads it back. Agent kinds register their config type here by
name (`register_agent_config`), the way LeRobot registers policy configs, so an agent written
outside ive has a config like any other; `ive.methods` registers the built-in ones and names the
paper's methods over them. This module knows nothing of what a world or an agent does.

Older runs wrote a flat config.json (``{"agent": "random", "preset": "vima5", "tau": 3.0, ...}``);
`ExploreConfig.from_dict` still reads it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from ive.registry import Registry

MAX_STEPS = 1_000_000
"""The largest interaction budget a run accepts (about a month of the offline agent on one core)."""


class ConfigError(ValueError):
    """A configuration that cannot run: the message says which field and why, in one line."""


def check_count(name: str, value: object, low: int = 1, high: int = MAX_STEPS) -> None:
    """`value` must be an integer in [low, high]; ConfigError naming `name` otherwise."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{name} must be a whole number, got {value!r}")
    if not low <= value <= high:
        raise ConfigError(f"{name} must be between {low} and {high:,}, got {value:,}")


def check_number(name: str, value: object, positive: bool = False) -> None:
    """`value` must be a finite number (and > 0 if `positive`); ConfigError naming `name` otherwise."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(f"{name} must be positive, got {value}")


# --- the world ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WorldConfig:
    """The world a run explores (built by the world kind registered under `kind` in `ive.methods`).

    Attributes:
        kind: ``"tabletop"``, ive's PyBullet tabletop (`ive.sim.TabletopEnv`), or a registered world.
        preset: named scene (``vima5``, ``vima4``), or None for `n_objects` random objects.
        n_objects: objects in a random scene, 3-8.
        oracle: the evaluation oracle's name (`ive.sim.oracle`; ``coarse`` by default).
    """

    kind: str = "tabletop"
    preset: str | None = "vima5"
    n_objects: int = 5
    oracle: str = "coarse"

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or not self.kind:
            raise ConfigError(f"world kind must be a name, got {self.kind!r}")
        if self.preset is not None and not isinstance(self.preset, str):
            raise ConfigError(f"preset must be a name or none, got {self.preset!r}")
        check_count("n_objects", self.n_objects, 1, 64)
        if not isinstance(self.oracle, str) or not self.oracle:
            raise ConfigError(f"oracle must be a name, got {self.oracle!r}")

    @property
    def scene(self) -> str:
        """The scene in words: the preset, or how many random objects."""
        return self.preset or f"{self.n_objects} random objects"


# --- the agent ------------------------------------------------------------------------------------------

AGENT_CONFIGS: Registry[type[AgentConfig]] = Registry("agent config kind")
"""Every registered agent config type, by the kind its config.json records."""


@dataclass(frozen=True)
class AgentConfig:
    """Which agent explores, and its knobs: one frozen dataclass per agent kind, registered by `kind`.

    A subclass sets the class attribute `kind`, declares its knobs as fields with defaults, checks
    them in `__post_init__` (raising `ConfigError`), and is registered with `register_agent_config`.
    `models` names the model backends it uses (empty for an offline agent).

    Class attributes a kind may set:
        module_fields: the fields that choose a module's implementation, an offline one by name or a
            model backend spec; what ``@`` sets in a method name (``ive@explorer=gpt-4o``). Empty for
            an agent that takes no model.
        limit_fields: knobs that only decide where a run stops (a budget of model calls or dollars):
            a resumed run may change them, and two runs that differ only in them are the same run.
    `upgrade` turns an older config.json record of the kind into today's fields.
    """

    kind: ClassVar[str] = ""
    module_fields: ClassVar[tuple[str, ...]] = ()
    limit_fields: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def upgrade(cls, record: dict[str, Any]) -> dict[str, Any]:
        """`record` (a config.json's fields of this kind, ``type`` removed) in today's fields; as it is here."""
        return record

    @property
    def models(self) -> tuple[str, ...]:
        """The model backend specs this agent calls (none: it runs offline)."""
        return ()

    @property
    def model_label(self) -> str | None:
        """How a comparison names the agent's backends after ``@`` (None when it uses none)."""
        return None

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.kind, **asdict(self)}

    def replace(self, **changes: Any) -> AgentConfig:
        """A copy with `changes` (field names of this kind); ConfigError for a field it does not have."""
        return _replace(self, changes, f"agent {self.kind!r}")


A = TypeVar("A", bound=type[AgentConfig])


def register_agent_config(config_type: A) -> A:
    """Register an agent config type under its `kind` (usable as a class decorator); a kind registers once."""
    kind = getattr(config_type, "kind", "")
    if not kind:
        raise ValueError(f"{config_type.__name__} sets no `kind`: the name its config.json records")
    if kind in AGENT_CONFIGS:
        if AGENT_CONFIGS[kind] is not config_type:
            raise ValueError(f"an agent config of kind {kind!r} is registered already ({AGENT_CONFIGS[kind].__name__})")
        return config_type
    AGENT_CONFIGS.register(kind, config_type, stacklevel=2)
    return config_type


def agent_config_types() -> dict[str, type[AgentConfig]]:
    """Every registered agent config type, by kind."""
    return dict(AGENT_CONFIGS)


def agent_config_from_dict(record: Any) -> AgentConfig:
    """The agent config a `to_dict` wrote: ``{"type": KIND, field: value, ...}``."""
    if not isinstance(record, dict):
        raise ConfigError(f"the agent config must be a JSON object, got {type(record).__name__}")
    kind = record.get("type")
    config_type = AGENT_CONFIGS.get(kind) if isinstance(kind, str) else None
    if config_type is None:
        known = ", ".join(sorted(AGENT_CONFIGS)) or "none yet (import ive.methods to register ive's own)"
        raise ConfigError(f"unknown agent type {kind!r}; registered: {known}")
    fields_ = config_type.upgrade({k: v for k, v in record.items() if k != "type"})
    return _build(config_type, fields_, f"agent {kind!r}")


# --- the run --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExploreConfig:
    """Everything that decides what a run does.

    Attributes:
        agent: which agent explores and its knobs (an `AgentConfig`; `ive.methods.config_for` builds
            one from a method name such as ``ive``, ``random`` or ``no-memory+no-verifier``).
        world: the world explored.
        seed: seeds the episode layouts, the agent and the action tools.
        steps: interaction budget; one interaction is one attempted skill (one pick-place).
        episode_length: interactions per episode; each episode starts from a new seeded layout.
        save_frames: save both camera views after every interaction as PNG.
    """

    agent: AgentConfig
    world: WorldConfig = field(default_factory=WorldConfig)
    seed: int = 0
    steps: int = 30
    episode_length: int = 100
    save_frames: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.agent, AgentConfig):
            raise ConfigError(f"agent must be an AgentConfig (see ive.methods.config_for), got {self.agent!r}")
        if not isinstance(self.world, WorldConfig):
            raise ConfigError(f"world must be a WorldConfig, got {self.world!r}")
        check_count("seed", self.seed, 0, 2**32 - 1)
        check_count("steps", self.steps)
        check_count("episode_length", self.episode_length)
        if not isinstance(self.save_frames, bool):
            raise ConfigError(f"save_frames must be true or false, got {self.save_frames!r}")

    @property
    def offline(self) -> bool:
        """True when no model is involved: the symbolic reasoner, the baselines, or RL."""
        return not self.agent.models

    def replace(self, **changes: Any) -> ExploreConfig:
        """A copy with `changes` (``steps=400``, ``world=...``); ConfigError for an unknown field."""
        return _replace(self, changes, "the run")

    # --- persistence --------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return {
            "world": asdict(self.world),
            "agent": self.agent.to_dict(),
            "seed": self.seed,
            "steps": self.steps,
            "episode_length": self.episode_length,
            "save_frames": self.save_frames,
        }

    @classmethod
    def from_dict(cls, record: Any) -> ExploreConfig:
        """The config a `to_dict` wrote (or an older run's flat one); unknown fields are an error."""
        if not isinstance(record, dict):
            raise ConfigError(f"a config must be a JSON object, got {type(record).__name__}")
        if not isinstance(record.get("agent"), dict):
            record = from_flat(record)
        world = _build(WorldConfig, record.get("world", {}), "world")
        agent = agent_config_from_dict(record["agent"])
        rest = {k: v for k, v in record.items() if k not in ("world", "agent")}
        return _build(cls, {**rest, "world": world, "agent": agent}, "the run")

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> ExploreConfig:
        if not path.is_file():
            raise ConfigError(f"no config file at {path}: is it a run directory written by `ive explore`?")
        try:
            record = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ConfigError(f"{path} is not valid JSON: {error}") from None
        return cls.from_dict(record)


# --- older runs -------------------------------------------------------------------------------------

_FLAT_WORLD = {"preset": "preset", "n_objects": "n_objects", "oracle_level": "oracle"}
_FLAT_RUN = ("seed", "steps", "episode_length", "save_frames")
_FLAT_LOOP = (
    "explorer",
    "model",
    "max_skills",
    "lookahead",
    "history",
    "tau",
    "max_replans",
    "use_memory",
    "use_verifier",
)


def from_flat(record: dict[str, Any]) -> dict[str, Any]:
    """A flat config.json (runs written before the world/agent split) in today's nested form.

    The flat form named the agent ``ive``, ``random``, ``sac-rnd`` or ``sac-re3`` and kept every knob
    beside it; each goes where it lives now (the loop's knobs to the ``loop`` agent, RL's to ``rl``).
    """
    known = {*_FLAT_WORLD, *_FLAT_RUN, *_FLAT_LOOP, "agent", "pretrain_steps"}
    unknown = sorted(set(record) - known)
    if unknown:
        raise ConfigError(f"unknown config fields: {', '.join(unknown)}")
    agent = record.get("agent", "ive")
    nested: dict[str, Any] = {k: record[k] for k in _FLAT_RUN if k in record}
    nested["world"] = {new: record[old] for old, new in _FLAT_WORLD.items() if old in record}
    if nested["world"].get("oracle") == "fine":
        nested["world"]["oracle"] = "direction8"  # what the fine level was when flat configs were written
    if agent in ("sac-rnd", "sac-re3"):
        nested["agent"] = {"type": "rl", "algorithm": agent.removeprefix("sac-")}
        if "pretrain_steps" in record:
            nested["agent"]["pretrain_steps"] = record["pretrain_steps"]
    elif agent in ("ive", "random"):
        loop = {k: record[k] for k in _FLAT_LOOP if k in record}
        if agent == "random":
            loop["explorer"] = "random"
        if record.get("pretrain_steps"):
            raise ConfigError("pretrain_steps applies only to the RL agents (sac-rnd, sac-re3)")
        nested["agent"] = {"type": "loop", **loop}
    else:
        raise ConfigError(f"agent must be one of ive, random, sac-rnd, sac-re3; got {agent!r}")
    return nested


# --- building dataclasses from records ----------------------------------------------------------------

T = TypeVar("T")


def _build(config_type: type[T], record: Any, what: str) -> T:
    if not isinstance(record, dict):
        raise ConfigError(f"{what}: expected a JSON object, got {type(record).__name__}")
    known = {f.name for f in fields(config_type) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(record) - known)
    if unknown:
        raise ConfigError(f"unknown config fields of {what}: {', '.join(unknown)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in record.items()}  # JSON lists back to tuples
    try:
        return config_type(**values)
    except TypeError as error:
        raise ConfigError(f"bad config of {what}: {error}") from None


def _replace(config: T, changes: dict[str, Any], what: str) -> T:
    known = {f.name for f in fields(config) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(changes) - known)
    if unknown:
        raise ConfigError(f"{what} has no setting {', '.join(unknown)}; it has {', '.join(sorted(known))}")
    current = {f.name: getattr(config, f.name) for f in fields(config) if f.init}  # type: ignore[arg-type]
    return type(config)(**{**current, **changes})

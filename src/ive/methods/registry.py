"""The methods ive can run, by name: one registry the CLI, `ive compare` and a run's config all read.

A `Method` is a name (``ive``, ``random``, ``no-memory``, ``sac-rnd``, ...), the agent config it
runs (an `ive.runs.AgentConfig` whose non-default fields are what make the method) and the factory
of the session that runs it. Names combine with ``+`` when they configure the same kind of agent
(``rule+no-memory``), and the modules' backends follow ``@``: one for all (``ive@gpt-4o``) or one per
module (``ive@explorer=gpt-4o``, ``ive@describer=ollama:qwen2.5vl,explorer=gpt-4o``). `method_name` is the
inverse: the name a config's agent goes by, read from the same registry, so the names a comparison
prints and the configs it runs cannot drift apart.
"""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from ive.registry import Registry
from ive.runs.config import AgentConfig, ConfigError, ExploreConfig, WorldConfig

if TYPE_CHECKING:
    from ive.models.base import ChatModel
    from ive.runs.recorder import OnProgress, Recorder
    from ive.runs.store import RunStore
    from ive.sim.scene import Preset
    from ive.tools import ToolBox
    from ive.world import GroundTruth


class MethodError(ConfigError):
    """A method name that names no registered method, or names that do not combine."""


# --- sessions -------------------------------------------------------------------------------------------


@dataclass
class RunContext:
    """What a session is given: the run's config, directory, store and recorder, its world, and the
    objects the caller passed to `explore` instead of having them built from the config."""

    config: ExploreConfig
    out: Path
    store: RunStore
    world: GroundTruth
    recorder: Recorder
    tools: ToolBox | None = None
    models: ChatModel | Mapping[str, ChatModel] | None = None


class Session(Protocol):
    """One process's share of a run of a method, used as a context manager.

    - ``restore()``: on resume, rebuild what the agent knew from the store, and put the world back.
    - ``run(on_progress)``: explore until the run's budget is spent, recording every interaction
      through the context's recorder; raise `ive.methods.RunError` when the run cannot go on.
    - leaving the ``with`` block releases what the session holds and saves what it must on an
      exception (a learner's checkpoint, say); the world is the caller's to close.
    """

    def __enter__(self) -> Session: ...

    def __exit__(self, kind: object, error: object, traceback: object) -> None: ...

    def restore(self) -> None: ...

    def run(self, on_progress: OnProgress | None = None) -> None: ...


SessionFactory = Callable[[RunContext], Session]


# --- methods -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Method:
    """One method: its name, the agent config it runs, and the factory of the session that runs it.

    Attributes:
        name: what the CLI (`--agent`), `ive compare --methods` and tables call it.
        agent: the agent config it runs; its fields that differ from its type's defaults are the
            method's overrides (so the type must have a default for every field).
        session: builds the session that runs an agent of this config type.
        description: one line for `--help` and the README's table.
        needs: importable modules the method needs (an extra), checked before a run starts.
        install: the command that installs them.
        combines: whether the name joins others with ``+`` (an ablation does; the random tool
            selector, whose explorer ignores memory and verifier, does not).
        unattended: whether a run can go without anyone there (False for a person's session, which
            `ive compare` takes as finished run directories instead of scheduling).
        ignores: fields of its agent config that its session does not read (``explorer`` for a loop with an
            explorer of its own): the CLI and `config_for` refuse them, naming the method, rather than record
            a setting that did nothing.
    """

    name: str
    agent: AgentConfig
    session: SessionFactory
    description: str = ""
    needs: tuple[str, ...] = ()
    install: str = ""
    combines: bool = True
    unattended: bool = True
    ignores: tuple[str, ...] = ()
    overrides: Mapping[str, Any] = field(init=False)

    def __post_init__(self) -> None:
        if not self.name or any(c in self.name for c in "+@, "):
            raise ValueError(f"a method name is a word without '+', '@', ',' or spaces; got {self.name!r}")
        default = type(self.agent)()
        changed = {f.name: getattr(self.agent, f.name) for f in fields(self.agent) if f.init}
        overrides = {k: v for k, v in changed.items() if getattr(default, k) != v}
        object.__setattr__(self, "overrides", overrides)

    def missing(self) -> list[str]:
        """The modules of `needs` that are not installed."""
        return [name for name in self.needs if importlib.util.find_spec(name) is None]

    def check_installed(self) -> None:
        """ConfigError naming what to install when a module of `needs` is missing."""
        missing = self.missing()
        if missing:
            raise ConfigError(f"{self.name} needs {' and '.join(missing)}: {self.install or 'install them'}")


METHODS: Registry[Method] = Registry("method", lambda method: method.description)
"""Every registered method, by name, in registration order (`ive list methods`)."""


def register_method(method: Method) -> Method:
    """Make `method` known by its name (to the CLI, `ive compare` and `method_name`); a name registers once."""
    return METHODS.register(method.name, method, stacklevel=2)


def methods() -> dict[str, Method]:
    """Every registered method, by name, in registration order."""
    return dict(METHODS)


def get_method(name: str) -> Method:
    if name not in METHODS:
        from .plugins import failure_notes

        raise MethodError(f"{METHODS.unknown(name)}{failure_notes()}")
    return METHODS[name]


def named_methods(text: str) -> list[Method]:
    """The registered methods a method name joins with ``+`` (``rule+no-memory``), backends after ``@`` left
    out; MethodError for a name that is not registered."""
    return [get_method(part.strip()) for part in text.strip().partition("@")[0].split("+")]


def ignored_fields(text: str) -> set[str]:
    """The agent fields that the sessions of the methods `text` names do not read (`Method.ignores`)."""
    return {field for method in named_methods(text) for field in method.ignores}


def identity_fields(config_type: type[AgentConfig] | None = None) -> set[str]:
    """The agent fields that tell registered methods apart (of `config_type`'s kind, or of every kind): the
    fields a method's name sets (its overrides) and the modules' backends (what follows ``@``)."""
    same_kind = [m for m in METHODS.values() if config_type is None or type(m.agent) is config_type]
    modules = {field for m in same_kind for field in type(m.agent).module_fields}
    return {field for m in same_kind for field in m.overrides} | modules


def parse_method(text: str) -> AgentConfig:
    """The agent config a method name means: ``ive``, ``no-memory+no-verifier``, ``rule@replay:DIR``,
    ``ive@explorer=gpt-4o``, ``no-memory@describer=ollama:qwen2.5vl,explorer=gpt-4o``.

    Names joined by ``+`` must configure the same kind of agent and not set one field two ways. What follows
    ``@`` chooses the backends of an agent's modules (its `AgentConfig.module_fields`): a bare spec for every
    module the names leave free (``ive@gpt-4o``: all three; ``rule@gpt-4o``: all but the rule explorer), and
    ``MODULE=CHOICE`` pairs, comma-separated, for one module each (a spec or an offline name); a bare spec
    first and pairs after it: every free module on the spec but those.
    """
    name, at, backends = text.strip().partition("@")
    chosen = named_methods(name)
    parts = [method.name for method in chosen]
    if len(chosen) > 1:
        for method in chosen:
            if not method.combines:
                raise MethodError(f"{method.name!r} combines with no other method; got {text!r}")
    kinds = {type(m.agent) for m in chosen}
    if len(kinds) > 1:
        raise MethodError(f"{' and '.join(parts)} run different kinds of agent and do not combine; got {text!r}")
    merged: dict[str, Any] = {}
    setters: dict[str, str] = {}
    for method in chosen:
        for key, value in method.overrides.items():
            if key in merged and merged[key] != value:
                raise MethodError(f"{text!r}: the methods set {key} two ways ({merged[key]!r} and {value!r})")
            merged[key] = value
            setters[key] = method.name
    agent_type = type(chosen[0].agent)
    if at:
        merged.update(_module_choices(agent_type, backends.strip(), setters, text, name))
    return agent_type(**merged)


def _module_choices(
    agent_type: type[AgentConfig], text: str, fixed: Mapping[str, str], whole: str, name: str
) -> dict[str, str]:
    """What follows ``@`` in `whole` as module fields of `agent_type`; `fixed`: the fields the names set, by
    which method."""
    modules = agent_type.module_fields
    if not text:
        raise MethodError(f"{whole!r} names no model after '@' (e.g. ive@gpt-4o, ive@explorer=gpt-4o)")
    if not modules:
        raise MethodError(f"{name!r} uses no model; only the IVE loop and its ablations take '@MODEL'")
    choices: dict[str, str] = {}
    explicit: set[str] = set()
    named = "|".join(re.escape(m) for m in modules)
    for piece in re.split(rf",\s*(?=(?:{named})\s*=)", text):
        key, equals, value = piece.partition("=")
        key = key.strip()
        if not (equals and re.fullmatch(r"[A-Za-z_]+", key)):  # a bare spec (it may hold '=': ',mmproj=')
            free = [m for m in modules if m not in fixed]
            choices.update({m: piece.strip() for m in free if m not in choices})
            continue
        if key not in modules:
            raise MethodError(f"{whole!r}: {key!r} is no module; '@' takes {', '.join(modules)} (MODULE=SPEC)")
        if key in fixed:
            raise MethodError(f"{whole!r}: {fixed[key]!r} sets the {key} already")
        if not value.strip():
            raise MethodError(f"{whole!r} names no model for the {key} (e.g. {key}=gpt-4o)")
        if key in explicit:
            raise MethodError(f"{whole!r} sets the {key} twice")
        explicit.add(key)
        choices[key] = value.strip()
    return choices


def method_name(agent: AgentConfig) -> str:
    """The name `agent` goes by: the registered methods of its kind whose overrides it has, joined by
    ``+`` (the kind's base method when it has none), then ``@`` and its modules' backends, if any: one
    spec when every module the names leave free uses it (``ive@gpt-4o``, ``rule@gpt-4o``), else
    ``MODULE=CHOICE`` for each free module off its default (``ive@explorer=gpt-4o``). `parse_method`
    reads it back to the same config."""
    same_kind = [m for m in METHODS.values() if type(m.agent) is type(agent)]
    if not same_kind:
        raise MethodError(f"no registered method runs an agent of kind {agent.kind!r}")
    matched = [m for m in same_kind if m.overrides and _has(agent, m.overrides)]
    names = [m.name for m in matched]
    if not names:
        bases = [m.name for m in same_kind if not m.overrides]
        names = bases[:1] or [same_kind[0].name]
    label = _modules_label(agent, {key for m in matched for key in m.overrides})
    return "+".join(names) + (f"@{label}" if label else "")


def _modules_label(agent: AgentConfig, fixed: set[str]) -> str:
    """What `method_name` writes after ``@`` (empty for none); `fixed`: the fields the names set."""
    modules = type(agent).module_fields
    if not modules:
        return agent.model_label or ""
    default = type(agent)()
    free = [m for m in modules if m not in fixed]
    changed = {m: getattr(agent, m) for m in free if getattr(agent, m) != getattr(default, m)}
    if not changed:
        return ""
    if len(changed) == len(free) and len(set(changed.values())) == 1:
        return next(iter(changed.values()))
    return ",".join(f"{m}={v}" for m, v in changed.items())


def method_for(agent: AgentConfig) -> Method:
    """The registered method that runs agents of `agent`'s kind (its session factory and needs)."""
    for method in METHODS.values():
        if type(method.agent) is type(agent):
            return method
    raise MethodError(f"no registered method runs an agent of kind {agent.kind!r}")


def _has(agent: AgentConfig, overrides: Mapping[str, Any]) -> bool:
    return all(getattr(agent, key, object()) == value for key, value in overrides.items())


# --- configs from names -------------------------------------------------------------------------------

_RUN_FIELDS = ("seed", "steps", "episode_length", "save_frames")
_WORLD_FIELDS = tuple(f.name for f in fields(WorldConfig))


def config_for(method: str = "ive", **options: Any) -> ExploreConfig:
    """The `ExploreConfig` of `method` with `options`: the run's (``seed``, ``steps``, ``episode_length``,
    ``save_frames``), the world's (``preset``, ``n_objects``, ``oracle``, ``kind``) and the agent's own
    knobs (``tau``, ``max_skills``, ``pretrain_steps``, ...). A knob the method's agent does not have is
    a ConfigError, not silently dropped.

    >>> config_for("no-memory", steps=50, preset="vima4").agent.use_memory
    False
    """
    run = {k: options.pop(k) for k in _RUN_FIELDS if k in options}
    world_options = {k: options.pop(k) for k in _WORLD_FIELDS if k in options}
    world = WorldConfig(**world_options)
    preset = preset_of(world)
    if "oracle" not in world_options and preset is not None and preset.oracle:
        world = replace(world, oracle=preset.oracle)
    agent = parse_method(method)
    if options:
        agent = agent.replace(**options)
        check_reads_back(method, agent, options)
    return ExploreConfig(agent=with_preset_defaults(agent, world, options), world=world, **run)


def preset_of(world: WorldConfig) -> Preset | None:
    """The tabletop preset `world` names, or None (another world, a random scene, a name ive does not know)."""
    if world.kind != "tabletop" or world.preset is None:
        return None
    from ive.sim.scene import PRESETS

    return PRESETS.get(world.preset)


def with_preset_defaults(agent: AgentConfig, world: WorldConfig, given: Mapping[str, Any] = {}) -> AgentConfig:
    """`agent` with what the tabletop preset brings (`ive.sim.Preset`: its tools, its relation vocabulary) in
    the fields of its own it has and `given` does not set; ``--preset tangram`` brings the align tool so
    (`config_for` also takes the preset's evaluation oracle where none is given)."""
    preset = preset_of(world)
    if preset is None:
        return agent
    brought = {"tools": preset.tools or None, "vocabulary": preset.vocabulary}
    changes = {k: v for k, v in brought.items() if v is not None and k not in given and hasattr(agent, k)}
    return agent.replace(**changes) if changes else agent


def check_reads_back(method: str, agent: AgentConfig, options: Mapping[str, Any]) -> None:
    """MethodError when `method` with `options` is a config its name does not describe: the name it goes by
    (`method_name`) must read back (`parse_method`) to the same method, every field that tells the methods of
    its kind apart (their overrides, the modules' backends) equal. ``random`` with ``use_memory=False`` is
    refused so (``random`` combines with no ablation), where ``ive`` with it is ``no-memory``."""
    name = method_name(agent)
    given = ", ".join(f"{key}={value!r}" for key, value in options.items())
    ignored = [key for key in options if key in ignored_fields(method)]
    if ignored:
        raise MethodError(f"the method {method!r} does not use {', '.join(ignored)} (its session ignores it)")
    try:
        back = parse_method(name)
    except MethodError as error:
        raise MethodError(f"{method!r} with {given} is no method ive can name: {error}") from None
    identity = identity_fields(type(agent))
    differ = sorted(key for key in identity if getattr(back, key, None) != getattr(agent, key, None))
    if differ:
        raise MethodError(f"{method!r} with {given} reads back as {name!r}, which differs in {', '.join(differ)}")

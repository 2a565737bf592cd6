"""The worlds a run can explore, by kind: ive's PyBullet tabletop, and any simulator a user registers.

A world kind turns a `WorldConfig` and the run's seed into a `ive.world.GroundTruth`, and checks a
config before anything is built (so a bad preset fails before a run directory exists). A world
object can also be passed to `ive.methods.explore(robot=...)` directly, with no kind at all.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ive.registry import Registry
from ive.runs.config import ConfigError, WorldConfig
from ive.runs.recorder import episode_seed
from ive.world import GroundTruth


@dataclass(frozen=True)
class WorldKind:
    """One kind of world: `build(config, seed)` makes it (laid out for episode 0), `check(config)` raises
    `ConfigError` for a config it cannot build, without building anything."""

    name: str
    build: Callable[[WorldConfig, int], GroundTruth]
    check: Callable[[WorldConfig], None] = lambda config: None
    description: str = ""


WORLDS: Registry[WorldKind] = Registry("world kind", lambda kind: kind.description)
"""Every registered world kind, by name (`ive list worlds`)."""


def register_world(kind: WorldKind) -> WorldKind:
    """Make a world kind known by name (`WorldConfig.kind`, `ive explore --world`); a name registers once."""
    return WORLDS.register(kind.name, kind, stacklevel=2)


def world_kinds() -> dict[str, WorldKind]:
    return dict(WORLDS)


def check_world(config: WorldConfig) -> None:
    """ConfigError if no registered world kind can build `config`."""
    if config.kind not in WORLDS:
        raise ConfigError(WORLDS.unknown(config.kind))
    WORLDS[config.kind].check(config)


def make_world(config: WorldConfig, seed: int) -> GroundTruth:
    """The world `config` describes, for a run seeded `seed` (the caller closes it)."""
    check_world(config)
    return WORLDS[config.kind].build(config, seed)


# --- ive's tabletop --------------------------------------------------------------------------------------


def _check_tabletop(config: WorldConfig) -> None:
    from ive.sim.oracle import ORACLES
    from ive.sim.scene import MAX_OBJECTS, MIN_OBJECTS, PRESETS

    if config.preset is not None and config.preset not in PRESETS:
        raise ConfigError(f"preset must be one of {', '.join(PRESETS)} or none; got {config.preset!r}")
    if config.preset is None and not MIN_OBJECTS <= config.n_objects <= MAX_OBJECTS:
        raise ConfigError(f"n_objects must be between {MIN_OBJECTS} and {MAX_OBJECTS}, got {config.n_objects}")
    if config.oracle not in ORACLES:
        raise ConfigError(f"oracle must be one of {', '.join(ORACLES)}; got {config.oracle!r}")


def _build_tabletop(config: WorldConfig, seed: int) -> GroundTruth:
    """The tabletop. Without a preset the objects are drawn once from the run seed, so every episode
    re-lays the same objects (the agent's memory and the metrics are over one object set)."""
    from ive.sim import TabletopEnv
    from ive.sim.scene import choose_objects

    objects = None if config.preset else choose_objects(np.random.default_rng(seed), config.n_objects)
    return TabletopEnv(
        preset=config.preset,
        objects=objects,
        seed=episode_seed(seed, 0),
        oracle=config.oracle,
    )


register_world(
    WorldKind(
        "tabletop",
        _build_tabletop,
        _check_tabletop,
        "ive's PyBullet tabletop after VimaBench (ive.sim.TabletopEnv)",
    )
)

"""What `ive list` prints: every registry ive reads names from, by the word the command takes for it."""

from __future__ import annotations

from ive.models.specs import BACKENDS
from ive.perception.relations import VOCABULARIES
from ive.registry import Registry
from ive.sim.oracle import ORACLES
from ive.sim.scene import PRESETS
from ive.sim.shapes import SHAPE_SOURCES
from ive.tools.catalog import TOOLS

from .registry import METHODS
from .worlds import WORLDS


def registries() -> dict[str, Registry]:
    """The registries by what `ive list` calls them: methods, tools, the agent's relation vocabularies, worlds,
    oracles, models (the kinds of model backend), and the tabletop's presets and shapes, each with what the
    built-ins and the plugins loaded so far registered."""
    return {
        "methods": METHODS, "tools": TOOLS, "vocabularies": VOCABULARIES, "worlds": WORLDS, "oracles": ORACLES,
        "models": BACKENDS, "presets": PRESETS, "shapes": SHAPE_SOURCES,
    }  # fmt: skip

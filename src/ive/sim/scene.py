"""Which objects a tabletop scene holds and where they start: presets, random choice, seeded placement.

Pure NumPy over shape and colour names: this module knows nothing of PyBullet, cameras or agents.
The same seed always gives the same objects at the same poses (NumPy's PCG64 generator).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ive.registry import Registry
from ive.world import DEFAULT_WORKSPACE, Workspace

from .shapes import COLOURS, SHAPES, colour_rgb, shape_geometry

MIN_OBJECTS, MAX_OBJECTS = 3, 8


@dataclass(frozen=True)
class ObjectSpec:
    """One object: its shape and colour; its name is what the agent calls it (``"yellow block"``)."""

    shape: str
    colour: str

    def __post_init__(self) -> None:
        shape_geometry(self.shape)
        colour_rgb(self.colour)

    @property
    def name(self) -> str:
        return f"{self.colour} {self.shape}"


class SceneError(ValueError):
    """A scene that cannot be built: a bad preset, count or shape list, or no room to place it."""


@dataclass(frozen=True)
class Preset:
    """A named scene: its objects, one line on what it is, and what a run on it uses when it does not say: the
    agent's action tools by name (`tools`; empty: the paper's), its relation vocabulary (`vocabulary`, one of
    `ive.perception.VOCABULARIES`; None: the default) and the evaluation oracle (`oracle`; None: ``coarse``).
    Names only: the scene knows nothing of tools or agents."""

    objects: tuple[ObjectSpec, ...]
    description: str
    tools: tuple[str, ...] = ()
    vocabulary: str | None = None
    oracle: str | None = None


PRESETS: Registry[Preset] = Registry("preset", lambda preset: preset.description)
"""Named scenes (`--preset`, `ive list presets`): ``vima5`` is the paper's five objects; ``vima4`` a four-object
scene of the same kind; more join with `register_preset`."""


def register_preset(
    name: str,
    objects: Sequence[ObjectSpec],
    description: str,
    *,
    tools: Sequence[str] = (),
    vocabulary: str | None = None,
    oracle: str | None = None,
) -> Preset:
    """Make a scene of one's own known by name (`--preset NAME`); its objects must have distinct names. `tools`,
    `vocabulary` and `oracle` are what a run on it uses unless it names its own (`Preset`)."""
    specs = tuple(objects)
    names = [spec.name for spec in specs]
    if len(set(names)) != len(names) or not specs:
        raise SceneError(f"a preset needs objects with distinct names; {name!r} has {names}")
    return PRESETS.register(name, Preset(specs, description, tuple(tools), vocabulary, oracle), stacklevel=2)


register_preset(
    "vima5",
    [ObjectSpec("block", "yellow"), ObjectSpec("heart", "white"), ObjectSpec("ring", "blue"),
     ObjectSpec("round", "red"), ObjectSpec("star", "green")],
    "the paper's five objects (VimaBench's shapes and sizes)",
)  # fmt: skip
register_preset(
    "vima4",
    [ObjectSpec("block", "yellow"), ObjectSpec("bowl", "blue"), ObjectSpec("heart", "red"),
     ObjectSpec("cross", "green")],
    "four objects of the same kind, with a bowl",
)  # fmt: skip


@dataclass(frozen=True)
class PlacedObject:
    """An object and its start pose on the table: centre (x, y) and yaw (radians)."""

    spec: ObjectSpec
    x: float
    y: float
    yaw: float


def preset_objects(name: str) -> tuple[ObjectSpec, ...]:
    if name not in PRESETS:
        raise SceneError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name].objects


def choose_objects(
    rng: np.random.Generator,
    n_objects: int,
    shapes: Sequence[str] | None = None,
    colours: Sequence[str] | None = None,
) -> tuple[ObjectSpec, ...]:
    """`n_objects` distinct shape/colour pairs; distinct shapes while there are enough of them."""
    if not MIN_OBJECTS <= n_objects <= MAX_OBJECTS:
        raise SceneError(f"n_objects must be {MIN_OBJECTS}..{MAX_OBJECTS}, got {n_objects}")
    shapes = list(shapes) if shapes is not None else list(SHAPES)
    colours = list(colours) if colours is not None else list(COLOURS)
    if not shapes or not colours:
        raise SceneError("need at least one shape and one colour to choose from")
    if len(shapes) * len(colours) < n_objects:
        raise SceneError(f"{len(shapes)} shapes x {len(colours)} colours cannot give {n_objects} distinct objects")
    shape_order = [shapes[i] for i in rng.permutation(len(shapes))]
    colour_order = [colours[i] for i in rng.permutation(len(colours))]
    chosen: list[ObjectSpec] = []
    for i in range(len(shapes) * len(colours)):
        spec = ObjectSpec(shape_order[i % len(shape_order)], colour_order[(i + i // len(shapes)) % len(colour_order)])
        if spec not in chosen:
            chosen.append(spec)
        if len(chosen) == n_objects:
            break
    return tuple(chosen)


def place_objects(
    rng: np.random.Generator,
    objects: Sequence[ObjectSpec],
    workspace: Workspace = DEFAULT_WORKSPACE,
    gap: float = 0.01,
    margin: float = 0.02,
    attempts: int = 300,
    restarts: int = 30,
) -> tuple[PlacedObject, ...]:
    """Collision-free start poses: footprint circles at least `gap` apart, inside the workspace.

    Larger objects are placed first; each tries `attempts` uniform samples, and a layout that leaves
    no room for an object is started again (at most `restarts` times) before the scene is rejected.
    """
    for _ in range(restarts):
        layout = _try_layout(rng, objects, workspace, gap, margin, attempts)
        if layout is not None:
            return layout
    raise SceneError(f"no room for {[o.name for o in objects]} after {restarts} layouts; use fewer or smaller objects")


def _try_layout(
    rng: np.random.Generator,
    objects: Sequence[ObjectSpec],
    workspace: Workspace,
    gap: float,
    margin: float,
    attempts: int,
) -> tuple[PlacedObject, ...] | None:
    order = sorted(range(len(objects)), key=lambda i: -shape_geometry(objects[i].shape).footprint_radius)
    placed: dict[int, PlacedObject] = {}
    circles: list[tuple[float, float, float]] = []
    for i in order:
        radius = shape_geometry(objects[i].shape).footprint_radius
        spot = _sample_free(rng, radius, circles, workspace, gap, margin, attempts)
        if spot is None:
            return None
        x, y = spot
        circles.append((x, y, radius))
        placed[i] = PlacedObject(objects[i], x, y, float(rng.uniform(-math.pi, math.pi)))
    return tuple(placed[i] for i in range(len(objects)))


def _sample_free(
    rng: np.random.Generator,
    radius: float,
    circles: list[tuple[float, float, float]],
    workspace: Workspace,
    gap: float,
    margin: float,
    attempts: int,
) -> tuple[float, float] | None:
    lo_x, hi_x = workspace.x_min + margin + radius, workspace.x_max - margin - radius
    lo_y, hi_y = workspace.y_min + margin + radius, workspace.y_max - margin - radius
    if lo_x > hi_x or lo_y > hi_y:
        lo_x, hi_x = (lo_x + hi_x) / 2, (lo_x + hi_x) / 2
    for _ in range(attempts):
        x, y = float(rng.uniform(lo_x, hi_x)), float(rng.uniform(lo_y, hi_y))
        if all(math.hypot(x - cx, y - cy) >= radius + r + gap for cx, cy, r in circles):
            return x, y
    return None

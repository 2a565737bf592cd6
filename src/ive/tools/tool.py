"""One action tool as one object, and the tool box that explorers, the grammar and the executor ask.

A `Tool` holds everything about one skill form: its call syntax (`spec`, a `ToolSpec`), how it
plans a place point from perception (`place`) and checks the result (`check`), what it means to
do to the scene graph (`effect`, which the symbolic explorer imagines and the rule explorer writes
skills from), and which skills exist for an object (`skills`, `sample`, `candidates`, which the
random and symbolic explorers draw from). A `ToolBox` is an ordered set of tools; it is also the
`ToolRegistry` the parser and the prompt's action-types block read, so a tool added to a box
reaches every part of a run. Nobody outside a tool's own module branches on a tool's name.

This module knows nothing of robots, models or simulators: a tool plans from a `Perception` and
judges from two of them; `ive.tools.actions.ActionTools` does the acting.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ive.perception import DropPoint, ObjectGeometry, Perception
from ive.tools.outcomes import Failure
from ive.tools.skills import Skill, ToolRegistry, ToolSpec

# --- what a skill means to do ------------------------------------------------------------------------


@dataclass(frozen=True)
class OnTop:
    """The object ends Stacked On `target` (on the top of `target`'s stack)."""

    target: str


@dataclass(frozen=True)
class Beside:
    """The object ends next to `target`, in `direction` (one of the four direction relations)."""

    target: str
    direction: str


@dataclass(frozen=True)
class AtPoint:
    """The object ends on the table at about `xy` (m, workspace frame), e.g. a grid cell's centre."""

    xy: tuple[float, float]


@dataclass(frozen=True)
class Offset:
    """The object ends on the table displaced by (dx, dy) (m, workspace frame) from where it is."""

    dx: float
    dy: float


@dataclass(frozen=True)
class Touching:
    """The object ends on the table against `target`, an edge of one flush with an edge of the other."""

    target: str


@dataclass(frozen=True)
class Cleared:
    """The object ends alone on free table, away from the others (where exactly is not known ahead)."""


@dataclass(frozen=True)
class InPlace:
    """The object stays where it is (turned, say): its place in the scene graph is unchanged."""


Effect = OnTop | Beside | Touching | AtPoint | Offset | Cleared | InPlace
"""Where a skill means to put the object it moves, in the agent's own terms (no ground truth)."""


# --- one tool -----------------------------------------------------------------------------------------


class Tool(ABC):
    """One action tool: syntax, placement, check, imagined effect and the skills it offers.

    Implement `spec`, `place`, `check`, `effect` and `skills`; override `sample`, `candidates`,
    `kind` or `rotation` where the defaults do not fit. A tool with a random choice in its
    placement draws it from the `rng` it is given, so runs stay reproducible.
    """

    @property
    @abstractmethod
    def spec(self) -> ToolSpec:
        """The call form the model writes and the parser reads (its `name` is the tool's name)."""

    @property
    def name(self) -> str:
        return self.spec.name

    # --- acting ------------------------------------------------------------------------------------

    @abstractmethod
    def place(
        self, perception: Perception, moved: ObjectGeometry, skill: Skill, rng: np.random.Generator
    ) -> DropPoint | Failure:
        """Where the robot should put `moved` down for `skill`, planned in this view, or why nowhere."""

    @abstractmethod
    def check(self, before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> Failure | str | None:
        """After the pick-place: None if perception sees what `skill` meant, else what is wrong (a bare
        message is a `FailureKind.MISPLACED`)."""

    def rotation(self, skill: Skill) -> float:
        """How far (rad, about z, counter-clockwise seen from above) the object is turned on the way; a plan that
        chooses the turn from what it sees (the edge alignment's) sets `DropPoint.rotation` instead."""
        return 0.0

    # --- imagining -----------------------------------------------------------------------------------

    @abstractmethod
    def effect(self, skill: Skill) -> Effect:
        """What `skill` means to do to the scene, for explorers that imagine before acting."""

    def kind(self, skill: Skill) -> str:
        """The skill's kind for success statistics (e.g. the relation of a relation skill): the tool name."""
        return self.name

    # --- drawing skills -----------------------------------------------------------------------------

    @abstractmethod
    def skills(self, obj: str, objects: Sequence[str]) -> list[Skill]:
        """Every skill of this tool that moves `obj` in a scene of `objects`, in a fixed order."""

    def sample(self, obj: str, objects: Sequence[str], rng: np.random.Generator) -> Skill | None:
        """One skill moving `obj`, uniformly at random (None when the tool has none for it)."""
        options = self.skills(obj, objects)
        return options[int(rng.integers(len(options)))] if options else None

    def candidates(self, obj: str, objects: Sequence[str], rng: np.random.Generator) -> list[Skill]:
        """The skills moving `obj` worth imagining (default: all of them; a tool with many draws some)."""
        return self.skills(obj, objects)


# --- the tool box -------------------------------------------------------------------------------------


class ToolBox(ToolRegistry):
    """The tools a run's agent may use, in order; also their prompt text and parser (a `ToolRegistry`).

    Explorers ask the box, never a tool's name: `tool(skill)` for the tool of a skill, `sample` for
    the random tool selector's draw, `candidates` for what to imagine, `achieving` for skills with a
    given effect, `clearing_skill` for decluttering.
    """

    def __init__(self, tools: Iterable[Tool] = ()) -> None:
        self._tools: dict[str, Tool] = {}
        super().__init__()
        for tool in tools:
            self.add(tool)

    def add(self, tool: Tool) -> None:
        """Add a tool: its call form joins the prompt and the parser, its skills the explorers' choices."""
        super().register(tool.spec)
        self._tools[tool.name] = tool

    def register(self, spec: ToolSpec) -> None:
        """A box holds whole tools, not bare call forms: use `add`."""
        raise TypeError(f"a ToolBox holds whole tools: add a Tool for {spec.name!r} with ToolBox.add")

    @property
    def tools(self) -> tuple[Tool, ...]:
        return tuple(self._tools.values())

    def tool(self, skill_or_name: Skill | str) -> Tool:
        """The tool of a skill (or of a tool name); KeyError naming the tools held if there is none."""
        name = skill_or_name if isinstance(skill_or_name, str) else skill_or_name.tool
        try:
            return self._tools[name]
        except KeyError:
            raise KeyError(f"no tool {name!r} in the tool box; it holds {list(self._tools)}") from None

    def effect(self, skill: Skill) -> Effect | None:
        """What `skill` means to do, or None for a skill of a tool this box does not hold."""
        tool = self._tools.get(skill.tool)
        return tool.effect(skill) if tool is not None else None

    def kind(self, skill: Skill) -> str:
        tool = self._tools.get(skill.tool)
        return tool.kind(skill) if tool is not None else skill.tool

    def copy(self) -> ToolBox:
        return ToolBox(self.tools)

    # --- what explorers ask ---------------------------------------------------------------------------

    def sample(self, objects: Sequence[str], rng: np.random.Generator) -> Skill:
        """The random tool selector's draw: a uniform tool (by name), a uniform object, uniform arguments."""
        names = sorted(self._tools)
        objects = tuple(objects)
        while True:  # a tool may offer nothing for the object drawn (one needing a second object, say)
            tool = self._tools[names[int(rng.integers(len(names)))]]
            skill = tool.sample(objects[int(rng.integers(len(objects)))], objects, rng)
            if skill is not None:
                return skill

    def candidates(self, obj: str, objects: Sequence[str], rng: np.random.Generator) -> list[Skill]:
        """Every tool's skills worth imagining for `obj`, tool by tool in the box's order."""
        return [skill for tool in self._tools.values() for skill in tool.candidates(obj, objects, rng)]

    def achieving(self, effect: type, obj: str, objects: Sequence[str], target: str | None = None) -> list[Skill]:
        """The skills moving `obj` whose effect is of type `effect` (and, if given, about `target`)."""
        found = []
        for tool in self._tools.values():
            for skill in tool.skills(obj, objects):
                meant = tool.effect(skill)
                if isinstance(meant, effect) and (target is None or getattr(meant, "target", None) == target):
                    found.append(skill)
        return found

    def clearing_skill(self, obj: str, objects: Sequence[str]) -> Skill | None:
        """A skill that moves `obj` alone onto free table (the arranger's), or None if no tool does."""
        cleared = self.achieving(Cleared, obj, objects)
        return cleared[0] if cleared else None

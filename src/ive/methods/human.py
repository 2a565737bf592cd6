"""People as a method: the paper's human baselines (Expert, Novice, Moved by hand), recorded like any agent run.

A person explores at a browser page (`ive play`, in `ive.play`); this module is what that page drives,
and knows nothing of web servers. `HumanAgent` is the config (kind ``human``, its `mode`); the
methods ``human-novice`` (free use of the action tools), ``human-expert`` (the action tools, and a
seeded list of `Objective`s to reach: stacks, arrangements, regions) and ``human-hand`` (objects
moved by hand, `hand(obj, X, Y, DEGREES)`: lifted, carried, lowered and let go, no robot) register
over it. `HumanSession` is their session: it takes a person's commands (skill text, in the paper's
syntax) from a `HumanChannel`, executes them, records every interaction through the run's recorder
exactly as the IVE loop does (agent graphs from the perception describer, the action key from the
commanded points, one cycle per command), and publishes a `HumanState` for the page after each.

A person may stop before the run's budget (`ExploreConfig.steps`, a cap for a person): `finish()`
ends the session, the store's meta ``ended`` records how many interactions it had, and the metrics
are written as for any run. A session whose server stops (`pause`) or is killed keeps everything
recorded and continues with `ive.methods.resume`, which puts the world back as it was left.

A session is a study's sitting (`StudyProtocol`, one per mode: what the participant is told and shown).
Beside the interactions it records what a study needs in a `StudyLog`: every attempt, rejected inputs
with the parser's errors, the think time before each command, the sittings' starts, pauses, resumes and
the end. The config says what the page showed (`HumanAgent.shown`: ``study``, nothing computed by an
evaluation oracle; ``demo``, everything), who sat (a pseudonymous `participant`), the consent line, the
time limit and the size of the views the person sees (`image_size`; perception keeps the world's own).

A session finds its channel by run directory (`attach_channel(out)` before `explore(config, out)`):
without one (say `ive compare` asked to run a human method) it raises `RunError` at once rather than
wait for a person who is not there.
"""

from __future__ import annotations

import dataclasses
import math
import queue
import re
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ive.agent.symbolic import PerceptionDescriber
from ive.methods.registry import preset_of
from ive.perception import VOCABULARIES, perceive
from ive.runs.config import AgentConfig, ConfigError, WorldConfig, check_count, register_agent_config
from ive.runs.recorder import OnProgress, episode_seed, pick_place_key, put_world_back, robot_record
from ive.runs.store import RunStore
from ive.scene.graph import NEAR, STACKED_ON, SceneGraph
from ive.tools import PAPER_TOOLS, ActionTools, OnTop, known_tools, tool_box
from ive.tools.skills import CellParam, NumberParam, ObjectParam, ParsedSkills, Skill, ToolRegistry, ToolSpec
from ive.world import (
    DEFAULT_WORKSPACE,
    GRID_COLUMNS,
    GRID_ROWS,
    GroundTruth,
    Observation,
    RendersViews,
    Workspace,
    check_image_size,
    resize_view,
)

from .loop import action_key, outcome_record
from .registry import Method, RunContext, register_method
from .run import RunError

HUMAN_MODES = ("novice", "expert", "hand")
"""The paper's human baselines: Novice (the action tools, no instructions), Expert (the action tools and
objectives), Moved by hand (objects placed directly, no robot)."""

DEFAULT_CAP = 400
"""The default budget of a person's run: a cap, since a person may finish early."""

ENDED_META = "ended"
"""The store's meta key a finished human session writes: ``{"reason", "interactions", "cap", "at"}``."""

HUMAN_SOURCE = "human"
"""The ``source`` of a human session's cycle records (one cycle per command)."""

SHOWN = ("study", "demo")
"""What the page shows a person: ``study``, what the agent sees (the views, the grid, the tools, their own
history, the perceived graph where the mode's protocol says so) and nothing an evaluation oracle computes;
``demo``, everything (unique-graph counts, new-graph tags, the evaluation graph): not comparable."""

VIEW_SIZE = (256, 512)
"""The default size (height, width) of the views a person is shown: twice the simulator's 128 x 256."""

STUDY_LOG_META = "study_log"
"""The store's meta key counting a session's study events; event k is at ``study_log/0000k`` (`StudyLog`)."""

MAX_THINK_S = 24 * 3600.0
"""The longest think time taken from the page (s); anything else is not a think time."""

VIA = ("typed", "click", "drag")
"""How a person's command was made on the page: typed in the skill box, by clicks on the views, by a drag."""

_PARTICIPANT = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,39}")


def new_participant() -> str:
    """A pseudonymous participant id, ``p-`` and six random hex digits (``p-3fa9c1``)."""
    return f"p-{secrets.token_hex(3)}"


@dataclass(frozen=True)
class StudyProtocol:
    """What a participant in one mode is told on the start screen and shown while playing: the paper's three
    human baselines written down (Expert: explicit objectives, the action tools; Novice: the action tools, no
    instructions beyond "interact freely"; Moved by hand: objects moved directly).

    Attributes:
        mode: the mode (`HUMAN_MODES`).
        title: the start screen's heading.
        instructions: the start screen's paragraphs (the expert's objectives follow them).
        perceived_graph: whether the robot's perceived scene graph is on the page in a study session
            (the expert's objectives are judged on it, so the expert sees it; the others do not).
    """

    mode: str
    title: str
    instructions: tuple[str, ...]
    perceived_graph: bool

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "instructions": list(self.instructions)}


PROTOCOLS: dict[str, StudyProtocol] = {
    "novice": StudyProtocol(
        "novice",
        "Explore the table with the robot",
        (
            "The robot moves one object at a time. Tell it what to do by typing a skill (Tab completes the "
            "words) or by clicking: first an object, then another object and a relation, or a free spot of "
            "the table.",
            "There is no goal: interact freely, as you like, for as long as you like.",
        ),
        perceived_graph=False,
    ),
    "expert": StudyProtocol(
        "expert",
        "Reach the objectives with the robot",
        (
            "The robot moves one object at a time. Tell it what to do by typing a skill (Tab completes the "
            "words) or by clicking: first an object, then another object and a relation, or a free spot of "
            "the table.",
            "Your objectives are listed below and beside the views. One is ticked when one of your moves makes "
            "it hold as the robot perceives the scene (its scene graph is shown). Reach as many as you can, in "
            "any order; then go on exploring if you like.",
        ),
        perceived_graph=True,
    ),
    "hand": StudyProtocol(
        "hand",
        "Move the objects by hand",
        (
            "There is no robot: you move the objects yourself. Press on an object in either view, drag it to "
            "where it should go and let go; it is lifted, carried, turned by the angle under 'turn by' and put "
            "down there. You can also type hand(object, CELL, DEGREES), e.g. hand(green star, C7, 90).",
            "There is no goal: interact freely, as you like, for as long as you like.",
        ),
        perceived_graph=False,
    ),
}
"""The protocol of each mode (`StudyProtocol`); docs/play.md writes it down for researchers."""


class Paused(RunError):
    """A human session paused before it recorded anything: there is nothing to summarise, and nothing lost."""


@register_agent_config
@dataclass(frozen=True)
class HumanAgent(AgentConfig):
    """A person exploring at the browser page (`ive play`), and the study protocol of the sitting.

    Attributes:
        mode: ``novice``, ``expert`` or ``hand`` (`HUMAN_MODES`; `PROTOCOLS` says what each is told).
        objectives_seed: seeds the expert's objectives (`objectives_for`).
        tools: the action tools a novice or an expert may use, by name (`ive.tools.known_tools`).
        shown: ``study`` (the agent's view of the world and nothing an evaluation oracle computes) or
            ``demo`` (everything); `SHOWN`. A comparison marks demo sessions.
        participant: the pseudonymous participant id (`new_participant` makes one), or empty.
        consent: a line the participant must agree to before starting (empty: none asked).
        time_limit: minutes of play the participant has (None: no limit; the budget still caps it).
        image_size: (height, width) of the views the person is shown, rendered by the world at that size
            (as `--image-size` does for a model); perception and the tools keep the world's own size.
    """

    kind: ClassVar[str] = "human"

    mode: str = "novice"
    objectives_seed: int = 0
    tools: tuple[str, ...] = PAPER_TOOLS
    shown: str = "study"
    participant: str = ""
    consent: str = ""
    time_limit: float | None = None
    image_size: tuple[int, int] = VIEW_SIZE

    def __post_init__(self) -> None:
        if self.mode not in HUMAN_MODES:
            raise ConfigError(f"mode must be one of {', '.join(HUMAN_MODES)}; got {self.mode!r}")
        check_count("objectives_seed", self.objectives_seed, 0, 2**32 - 1)
        if not self.tools or not all(isinstance(t, str) for t in self.tools):
            raise ConfigError(f"tools must name at least one tool, got {self.tools!r}")
        if self.shown not in SHOWN:
            raise ConfigError(f"shown must be one of {', '.join(SHOWN)}; got {self.shown!r}")
        if not isinstance(self.participant, str) or (self.participant and not _PARTICIPANT.fullmatch(self.participant)):
            raise ConfigError(
                "participant must be a pseudonymous id of letters, digits, '.', '_' or '-' (at most 40, "
                f"e.g. p-3fa9c1), got {self.participant!r}"
            )
        if not isinstance(self.consent, str) or len(self.consent) > 2000 or "\n" in self.consent:
            raise ConfigError(f"consent must be one line of at most 2000 characters, got {self.consent[:60]!r}")
        limit = self.time_limit
        if limit is not None and (
            isinstance(limit, bool) or not isinstance(limit, int | float) or not 0 < limit <= 24 * 60
        ):
            raise ConfigError(f"time_limit must be minutes in (0, 1440] or none, got {limit!r}")
        try:
            object.__setattr__(self, "image_size", check_image_size(self.image_size))
        except ValueError as error:
            raise ConfigError(f"image_size: {error}") from None

    @classmethod
    def upgrade(cls, record: dict[str, Any]) -> dict[str, Any]:
        """A session recorded before study mode showed the evaluation oracle's feedback: it was a demo."""
        return {"shown": "demo", **record}

    @property
    def protocol(self) -> StudyProtocol:
        return PROTOCOLS[self.mode]

    def check(self, given: frozenset[str] = frozenset()) -> None:
        """Checked before a run starts: the tools exist (unless a tool box is ``given``)."""
        unknown = [t for t in self.tools if t not in known_tools()]
        if unknown and "tools" not in given:
            raise ConfigError(f"unknown tools {', '.join(unknown)}; known: {', '.join(known_tools())}")


# --- moving by hand ---------------------------------------------------------------------------------


def hand_tools(workspace: Workspace) -> ToolRegistry:
    """The skill forms of a hand, in the words the views show (never metres along the workspace's axes):

    - ``hand(obj_a, CELL, DEGREES)``: put the object down at the centre of a grid cell, turned DEGREES;
    - ``hand(obj_a, X, Y, DEGREES)``: put it down X cm right of the grid's left edge and Y cm down from its
      top edge, as the top view shows them (x to the right, y down, as in any image; a cell is 10 cm).
    """
    across, down = _table_cm(workspace)
    degrees = NumberParam("DEGREES", -180.0, 180.0)
    cell = ToolSpec(
        name="hand_cell",
        verb="hand",
        params=(ObjectParam("obj_a"), CellParam("CELL"), degrees),
        description=(
            "Moves an object by hand, no robot: lifted, carried over the centre of CELL, turned DEGREES, "
            "lowered until it touches, let go.",
        ),
        example=("green star", "C7", "90"),
    )
    point = ToolSpec(
        name="hand",
        verb="hand",
        params=(ObjectParam("obj_a"), NumberParam("X", 0.0, across), NumberParam("Y", 0.0, down), degrees),
        description=(
            f"The same at a point of the top view: X cm to the right of the grid's left edge (0-{across:g}), "
            f"Y cm down from its top edge (0-{down:g}); a grid cell is {100 * workspace.cell_size[1]:g} cm.",
        ),
        example=("green star", "62.5", "31", "0"),
    )
    return ToolRegistry([cell, point])


def _table_cm(workspace: Workspace) -> tuple[float, float]:
    """The grid's width (left to right in the top view) and height (top to bottom), in cm."""
    return round(100 * (workspace.y_max - workspace.y_min), 6), round(100 * (workspace.x_max - workspace.x_min), 6)


def hand_target(skill: Skill, workspace: Workspace) -> tuple[float, float, float]:
    """Where a hand skill puts its object: workspace (x, y) metres and the turn in degrees.

    The top view's x (to the right) runs along the workspace's y, its y (down) along the workspace's x."""
    if skill.tool == "hand_cell":
        cell, degrees = skill.args
        x, y = workspace.cell_center(cell)
        return x, y, float(degrees)
    right, down, turn = (float(v) for v in skill.args)
    return workspace.x_min + down / 100, workspace.y_min + right / 100, turn


def hand_point(x: float, y: float, workspace: Workspace) -> tuple[float, float]:
    """The workspace point (`x`, `y`) m as the (X, Y) cm a typed ``hand(obj_a, X, Y, DEGREES)`` takes."""
    return round(100 * (y - workspace.y_min), 1), round(100 * (x - workspace.x_min), 1)


def hand_outcome(obj: str, picked_at: Sequence[float], result: Any) -> dict[str, Any]:
    """A hand move's outcome as the store records outcomes (`outcome_record`'s fields)."""
    fell = obj in result.left_workspace
    others = sorted((set(result.moved) | set(result.toppled) | set(result.left_workspace)) - {obj})
    notes = [f"{obj!r} tilted over"] if obj in result.toppled else []
    notes += [f"{n!r} fell off the workspace" for n in result.left_workspace if n != obj]
    message = f"{obj!r} fell off the workspace" if fell else ("ok" if not notes else f"ok, but {', '.join(notes)}")
    rest = list(result.rest_position) if result.rest_position else [*result.place_xy, None]
    return {
        "succeeded": result.picked == obj and not fell,
        "failure": "object fell" if fell else None,
        "message": message,
        "pick_point": [float(v) for v in picked_at],
        "place_point": rest,
        **robot_record(result),
        "disturbed": others,
    }


# --- the expert's objectives ------------------------------------------------------------------------


@dataclass(frozen=True)
class Objective:
    """One goal of the expert, judged on what the agent perceives (its scene graph, and for a region the
    cell under each object's perceived footprint), never on the evaluation oracle.

    Attributes:
        kind: ``stack``, ``arrangement`` or ``region``.
        text: the goal in words, as the page lists it.
        relations: (subject, relation, object) triples the perceived graph must hold.
        obj, cells: for a region, the object and the cells its footprint's midpoint may lie in.
    """

    kind: str
    text: str
    relations: tuple[tuple[str, str, str], ...] = ()
    obj: str | None = None
    cells: tuple[str, ...] = ()

    def holds(self, graph: SceneGraph, cells: Mapping[str, str | None]) -> bool:
        """Whether the scene as perceived (`graph`, each object's `cells`) meets this objective now."""
        for subject, relation, other in self.relations:
            edge = graph.relation_between(subject, other)
            if edge is None or edge.relation != relation:
                return False
            if relation == STACKED_ON and edge.subject != subject:
                return False
        return self.obj is None or cells.get(self.obj) in self.cells

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "text": self.text}


def objectives_for(
    objects: Sequence[str], seed: int, stacking: bool = True, beside: str = NEAR
) -> tuple[Objective, ...]:
    """The expert's objectives over `objects`, drawn from `seed`: two stacks (a pair, a tower of three;
    only with `stacking`, a tool box that stacks: `can_stack`), two arrangements (a pair side by side, three
    in a chain, each `beside` the next: Near, or the tangram's Edge Contact) and two regions (a row of the
    grid, a 2 x 2 block of cells). Fewer objects give fewer objectives."""
    names = list(objects)
    rng = np.random.default_rng([seed, 16])
    found: list[Objective] = []
    if len(names) >= 2 and stacking:
        a, b = _draw(rng, names, 2)
        found.append(Objective("stack", f"Stack the {a} on the {b}", ((a, STACKED_ON, b),)))
    if len(names) >= 3 and stacking:
        a, b, c = _draw(rng, names, 3)
        text = f"Build a tower of three: the {a} on the {b} on the {c}"
        found.append(Objective("stack", text, ((a, STACKED_ON, b), (b, STACKED_ON, c))))
    if len(names) >= 2:
        a, b = _draw(rng, names, 2)
        text = f"Put the {a} next to the {b} (Near, not stacked)"
        if beside != NEAR:
            text = f"Put the {a} against the {b} ({beside}, not stacked)"
        found.append(Objective("arrangement", text, ((a, beside, b),)))
    if len(names) >= 3:
        a, b, c = _draw(rng, names, 3)
        text = f"Line up the {a}, the {b} and the {c}, each Near the next"
        if beside != NEAR:
            text = f"Line up the {a}, the {b} and the {c}, each in {beside} with the next"
        found.append(Objective("arrangement", text, ((a, beside, b), (b, beside, c))))
    if names:
        (a,) = _draw(rng, names, 1)
        row = GRID_ROWS[int(rng.integers(len(GRID_ROWS)))]
        cells = tuple(f"{row}{c}" for c in range(1, GRID_COLUMNS + 1))
        found.append(Objective("region", f"Put the {a} in row {row} (cells {row}1-{row}{GRID_COLUMNS})", (), a, cells))
        (b,) = _draw(rng, names, 1)
        top = int(rng.integers(len(GRID_ROWS) - 1))
        left = int(rng.integers(1, GRID_COLUMNS))
        block = tuple(f"{GRID_ROWS[i]}{j}" for i in (top, top + 1) for j in (left, left + 1))
        found.append(Objective("region", f"Put the {b} in one of the cells {', '.join(block)}", (), b, block))
    return tuple(found)


def scene_vocabulary(world: WorldConfig) -> str:
    """The agent's relation vocabulary on `world` (`ive.perception.VOCABULARIES`): its preset's (the tangram's
    edge contacts), else ``objects``."""
    preset = preset_of(world)
    return (preset.vocabulary if preset is not None else None) or "objects"


def expert_objectives(objects: Sequence[str], agent: HumanAgent, world: WorldConfig) -> tuple[Objective, ...]:
    """The expert's objectives of a session: stacks only with a stacking tool, arrangements in the relation
    the scene's vocabulary has for objects side by side (Near; the tangram's Edge Contact)."""
    relations = VOCABULARIES[scene_vocabulary(world)].model_relations.names
    beside = next(r for r in relations if r != STACKED_ON)
    return objectives_for(objects, agent.objectives_seed, can_stack(agent.tools), beside)


def can_stack(tools: Sequence[str]) -> bool:
    """Whether the action tools (by name) can put one object on another: the expert gets stack objectives
    only then (the tangram's align, grid and arrange cannot)."""
    return bool(tool_box(tools, DEFAULT_WORKSPACE).achieving(OnTop, "a", ("a", "b")))


def _draw(rng: np.random.Generator, names: Sequence[str], count: int) -> list[str]:
    return [names[i] for i in rng.choice(len(names), size=count, replace=False)]


def perceived_cells(observation: Observation, workspace: Workspace) -> dict[str, str | None]:
    """The grid cell under each visible object's perceived footprint midpoint (None off the grid or unseen)."""
    perception = perceive(observation, workspace)
    return {
        name: workspace.cell_at(*geometry.mask_midpoint) if geometry.visible else None
        for name, geometry in perception.objects.items()
    }


@dataclass(frozen=True)
class ObjectiveStatus:
    """An objective as the page shows it: whether it was ever reached in this run, and whether it holds now."""

    objective: Objective
    reached: bool
    holds: bool

    def to_dict(self) -> dict[str, Any]:
        return {**self.objective.to_dict(), "reached": self.reached, "holds": self.holds}


# --- what a study records beside the interactions ----------------------------------------------------


class StudyLog:
    """A session's study events in its run store, in order: ``start`` and ``resume`` (a sitting begins: the
    participant, what is shown, consent), ``attempt`` (every command: its text, how it was made (`VIA`),
    whether it was taken, the parser's errors when not, the think time before it, the cycle and interactions
    it made; also the clicks and drags the page refused itself, with what it told the person), ``pause`` (the
    server stopped) and ``end``. Each event carries ``at`` (UTC) and ``active_s`` (seconds of play so far,
    over every sitting). One meta row per event, so the 400th costs what the first did."""

    def __init__(self, store: RunStore) -> None:
        self.store = store
        self.count = int(store.get_meta(STUDY_LOG_META, 0) or 0)

    def append(self, event: str, **fields: Any) -> dict[str, Any]:
        record = {"event": event, "at": datetime.now(UTC).isoformat(timespec="milliseconds"), **fields}
        self.store.set_meta(f"{STUDY_LOG_META}/{self.count:05d}", record)
        self.count += 1
        self.store.set_meta(STUDY_LOG_META, self.count)
        return record

    def events(self) -> list[dict[str, Any]]:
        return study_log(self.store)


def study_log(store: RunStore) -> list[dict[str, Any]]:
    """Every study event of the person's run in `store` (`StudyLog`), oldest first; empty for an agent's run."""
    count = int(store.get_meta(STUDY_LOG_META, 0) or 0)
    events = (store.get_meta(f"{STUDY_LOG_META}/{i:05d}") for i in range(count))
    return [e for e in events if isinstance(e, dict)]


def study_counts(events: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """What the end screen says was recorded: attempts, rejected ones, sittings, pauses, seconds of play."""
    attempts = [e for e in events if e.get("event") == "attempt"]
    return {
        "attempts": len(attempts),
        "rejected": sum(1 for e in attempts if not e.get("accepted")),
        "sittings": sum(1 for e in events if e.get("event") in ("start", "resume")),
        "pauses": sum(1 for e in events if e.get("event") == "pause"),
        "active_s": float(events[-1].get("active_s", 0.0)) if events else 0.0,
    }


def _via(value: Any) -> str | None:
    return value if isinstance(value, str) and value in VIA else None


def think_seconds(value: Any) -> float | None:
    """A think time the page measured (s), or None when it is not one (not a number, negative, over a day)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value) if 0 <= value <= MAX_THINK_S else None


# --- the channel between a page and a session ------------------------------------------------------


@dataclass(frozen=True)
class CommandReply:
    """What became of one command: whether it was taken, the parser's (or the budget's) messages when it
    was not, and the outcome of each interaction it made (`outcome_record` dicts, with ``step``)."""

    accepted: bool
    errors: tuple[str, ...] = ()
    outcomes: tuple[dict[str, Any], ...] = ()
    dropped: tuple[str, ...] = ()
    steps_done: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "accepted": self.accepted,
            "errors": list(self.errors),
            "outcomes": list(self.outcomes),
            "dropped": list(self.dropped),
            "steps_done": self.steps_done,
        }


@dataclass(frozen=True)
class HumanState:
    """The session as the page sees it now, published after every interaction.

    Attributes:
        version: grows with every publication.
        status: ``waiting`` (for a command), ``executing``, ``finished`` (the person ended it, the budget
            is spent or the time is up), ``paused`` (the server stopped; resume continues) or ``failed``.
        steps_done, cap, episode: interactions recorded, the run's budget, the episode now.
        mode: the session's mode (`HUMAN_MODES`).
        observation: the latest camera views (for the page to find what a click falls on).
        objectives: the expert's objectives with their status (empty in other modes).
        message: what went wrong, for ``failed``; why it ended, for ``finished``.
        started: the participant has begun this sitting (the start screen is behind them).
        time_left: seconds of play left under the time limit (None: no limit).
        display: the latest scenes at the size the person is shown (`HumanAgent.image_size`), by frame
            stem (``step00012``, ``episode001_start``), then view name: RGB arrays.
        record: what the study has recorded so far (`study_counts`, and the participant).
    """

    version: int
    status: str
    steps_done: int
    cap: int
    episode: int
    mode: str
    observation: Observation | None = field(default=None, repr=False)
    objectives: tuple[ObjectiveStatus, ...] = ()
    message: str = ""
    started: bool = False
    time_left: float | None = None
    display: Mapping[str, Mapping[str, np.ndarray]] = field(default_factory=dict, repr=False)
    record: Mapping[str, Any] = field(default_factory=dict)


@dataclass
class _Pending:
    kind: str  # "skill", "rejected", "start", "finish" or "pause"
    text: str = ""
    reply: Future = field(default_factory=Future)
    think_s: float | None = None
    consented: bool = False
    via: str | None = None
    error: str = ""


class HumanChannel:
    """Thread-safe: a server's thread submits a person's commands, the session's thread takes them in
    order and publishes its state after each.

    - ``start(consented)``: begin the sitting (the start screen's button); a skill begins it too, unless
      the run asks for consent.
    - ``submit(text, think_s=..., via=...)``, ``finish()``: wait for the session's `CommandReply`.
    - ``reject(text, error, ...)``: record an input the page refused itself (a click off the grid, a drag of
      nothing), so a study has every attempt, not only those that reached the parser.
    - ``pause()``: ask the session to stop taking commands (a server shutting down), without waiting.
    - ``state()`` / ``wait(version, timeout)``: the latest `HumanState`, at once or once it is newer.
    """

    def __init__(self) -> None:
        self._commands: queue.Queue[_Pending] = queue.Queue()
        self._changed = threading.Condition()
        self._state: HumanState | None = None
        self._closed = False

    # --- the server's side -------------------------------------------------------------------------

    def start(self, consented: bool = False, timeout: float = 60.0) -> CommandReply:
        """Begin this sitting: the clock of the time limit runs, think times count from here."""
        return self._ask(_Pending("start", consented=bool(consented)), timeout)

    def submit(
        self, text: str, timeout: float = 60.0, think_s: float | None = None, via: str | None = None
    ) -> CommandReply:
        """Execute the skill text `text` (one or more skills) and wait for what became of it; `think_s` is
        the think time the page measured before it (from the scene on screen to the command), `via` how it
        was made (`VIA`; anything else is not recorded)."""
        return self._ask(_Pending("skill", text, think_s=think_seconds(think_s), via=_via(via)), timeout)

    def reject(
        self, text: str, error: str, timeout: float = 60.0, think_s: float | None = None, via: str | None = None
    ) -> CommandReply:
        """Record an attempt the page refused before it became a skill (`text`: what the person did, `error`:
        what the page told them); nothing is executed. The reply is not accepted and repeats `error`."""
        pending = _Pending("rejected", text, think_s=think_seconds(think_s), via=_via(via), error=error)
        return self._ask(pending, timeout)

    def finish(self, timeout: float = 60.0) -> CommandReply:
        """End the session here: the run is complete with the interactions it has."""
        return self._ask(_Pending("finish"), timeout)

    def pause(self) -> None:
        """Stop the session taking commands; what is recorded stays, `resume` continues it."""
        self._commands.put(_Pending("pause"))

    def state(self) -> HumanState | None:
        with self._changed:
            return self._state

    def wait(self, version: int, timeout: float) -> HumanState | None:
        """The state once its version exceeds `version`, or the latest after `timeout` seconds."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while self._state is None or self._state.version <= version:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(left)
            return self._state

    def _ask(self, pending: _Pending, timeout: float) -> CommandReply:
        if self._closed:
            return CommandReply(False, (f"the session is {self._state.status if self._state else 'gone'}",))
        self._commands.put(pending)
        try:
            return pending.reply.result(timeout)
        except FutureTimeout:
            return CommandReply(False, (f"the session did not answer within {timeout:g} s",))

    # --- the session's side ------------------------------------------------------------------------

    def next_command(self, timeout: float) -> _Pending | None:
        try:
            return self._commands.get(timeout=timeout)
        except queue.Empty:
            return None

    def publish(self, state: HumanState) -> None:
        with self._changed:
            self._state = state
            self._changed.notify_all()

    def close(self, status: str, message: str = "") -> None:
        """The session has ended: refuse what is still queued, and publish the final status (once: a
        second call changes nothing)."""
        if self._closed:
            return
        self._closed = True
        while True:
            try:
                pending = self._commands.get_nowait()
            except queue.Empty:
                break
            if not pending.reply.done():
                pending.reply.set_result(CommandReply(False, (f"the session is {status}",)))
        with self._changed:
            last = self._state or HumanState(0, status, 0, 0, 0, "")
            self._state = dataclasses.replace(
                last, version=last.version + 1, status=status, message=message or last.message
            )
            self._changed.notify_all()


_CHANNELS: dict[Path, HumanChannel] = {}
_CHANNELS_LOCK = threading.Lock()


def attach_channel(out: Path) -> HumanChannel:
    """A new channel for the human session that will run in the run directory `out` (one at a time)."""
    key = Path(out).resolve()
    with _CHANNELS_LOCK:
        if key in _CHANNELS:
            raise RunError(f"a person is already playing in {out}")
        channel = _CHANNELS[key] = HumanChannel()
    return channel


def detach_channel(out: Path) -> None:
    with _CHANNELS_LOCK:
        _CHANNELS.pop(Path(out).resolve(), None)


def channel_for(out: Path) -> HumanChannel | None:
    with _CHANNELS_LOCK:
        return _CHANNELS.get(Path(out).resolve())


def ended(store: RunStore) -> dict[str, Any] | None:
    """What a finished human session recorded in the store's meta (`ENDED_META`), or None if it has not ended."""
    record = store.get_meta(ENDED_META)
    return record if isinstance(record, dict) else None


# --- the session --------------------------------------------------------------------------------

DISPLAY_KEPT = 8
"""How many of the latest scenes a session keeps at the person's view size (`HumanState.display`)."""


class HumanSession:
    """One sitting of a person at the page: commands in, interactions recorded, state published."""

    poll_seconds = 0.2

    def __init__(self, context: RunContext) -> None:
        channel = channel_for(context.out)
        if channel is None:
            raise RunError(
                f"{context.out} is a person's run and needs one at the page: continue it with "
                f"`ive play --resume {context.out}`"
            )
        self.channel = channel
        self.context = context
        self.config = context.config
        self.agent: HumanAgent = context.config.agent  # type: ignore[assignment]
        self.store = context.store
        self.world: GroundTruth = context.world
        self.recorder = context.recorder
        self.workspace = self.world.workspace
        self.describer = PerceptionDescriber(
            self.world.objects, self.workspace, vocabulary=scene_vocabulary(self.config.world)
        )
        self.actions: ActionTools | None = None
        if self.agent.mode == "hand":
            if not callable(getattr(self.world, "hand_place", None)):
                raise RunError("this world cannot be moved by hand (it has no hand_place); use novice or expert")
            self.tools: ToolRegistry = hand_tools(self.workspace)
        else:
            box = context.tools if context.tools is not None else tool_box(self.agent.tools, self.workspace)
            self.actions = ActionTools(self.world, self.workspace, seed=self.config.seed, tools=box)
            self.tools = box
        objectives = expert_objectives(self.world.objects, self.agent, self.config.world)
        self.objectives = objectives if self.agent.mode == "expert" else ()
        self.reached: set[int] = set()
        self.holding: set[int] = set()
        self.graph: SceneGraph | None = None
        self.log = StudyLog(self.store)
        self.counts = study_counts(self.log.events())
        self.sitting_began: float | None = None  # monotonic, when this sitting started
        self.ready_at = time.monotonic()  # when the session last began waiting for a command
        self.display: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()
        self._version = 0
        self._status = "waiting"
        self._message = ""

    def __enter__(self) -> HumanSession:
        return self

    def __exit__(self, kind: object, error: object, traceback: object) -> None:
        if kind is not None:
            self.channel.close("failed", f"{getattr(kind, '__name__', kind)}: {error}")

    @property
    def objects(self) -> tuple[str, ...]:
        return tuple(self.world.objects)

    # --- resuming ---------------------------------------------------------------------------------

    def restore(self) -> None:
        """Put the world back where the last interaction left it, and recall the objectives reached."""
        steps = list(self.store.steps())
        for cycle in self.store.cycles():
            for status in cycle.record.get("objectives", []):
                if status.get("reached"):
                    self.reached.update(i for i, o in enumerate(self.objectives) if o.text == status.get("text"))
        done = len(steps)
        if done and done % self.config.episode_length:
            episode = (done - 1) // self.config.episode_length
            put_world_back(self.world, self.config.seed, episode, steps[-1].poses)
            relations = self.describer.vocabulary.model_relations  # what the describer writes (the tangram's too)
            self.graph = SceneGraph.parse(steps[-1].agent_graph, objects=self.objects, relations=relations)
        if self.store.get_meta(ENDED_META) is not None:
            self.store.set_meta(ENDED_META, None)  # playing on: the run is open again

    # --- the study's clock ---------------------------------------------------------------------------

    def active_s(self) -> float:
        """Seconds of play over every sitting: the earlier ones as the log has them, and this one so far."""
        now = time.monotonic() - self.sitting_began if self.sitting_began is not None else 0.0
        return float(self.counts["active_s"]) + now

    def time_left(self) -> float | None:
        """Seconds left under the time limit (None: no limit)."""
        if self.agent.time_limit is None:
            return None
        return self.agent.time_limit * 60.0 - self.active_s()

    def _log(self, event: str, **fields: Any) -> None:
        self.log.append(event, active_s=round(self.active_s(), 3), **fields)
        if event == "attempt":
            self.counts["attempts"] += 1
            self.counts["rejected"] += not fields.get("accepted")

    def _begin_sitting(self, consented: bool) -> CommandReply:
        """The start screen's button (or a first command): the sitting begins, the log says who and what."""
        if self.sitting_began is not None:
            return CommandReply(True, steps_done=self.recorder.steps_done)
        if self.agent.consent and not consented:
            return CommandReply(False, (f"the participant has not agreed yet to: {self.agent.consent}",))
        left = self.time_left()
        if left is not None and left <= 0:
            return CommandReply(False, ("the time limit was reached in an earlier sitting",))
        first = self.log.count == 0
        self._log(
            "start" if first else "resume",
            participant=self.agent.participant,
            mode=self.agent.mode,
            shown=self.agent.shown,
            consent=self.agent.consent or None,
            consented=bool(consented) if self.agent.consent else None,
            time_limit=self.agent.time_limit,
            interactions=self.recorder.steps_done,
        )
        self.counts["sittings"] += 1
        self.sitting_began = time.monotonic()
        self.ready_at = self.sitting_began
        return CommandReply(True, steps_done=self.recorder.steps_done)

    # --- running ----------------------------------------------------------------------------------

    def run(self, on_progress: OnProgress | None = None) -> None:
        """Take commands until the person finishes, the budget is spent, the time is up, or the server
        pauses the session."""
        config = self.config
        if on_progress:
            on_progress(self.recorder.progress())
        if self.recorder.steps_done < config.steps and self.recorder.steps_done % config.episode_length == 0:
            self._begin_episode(self.recorder.steps_done)
        else:
            observation = self.world.observe()
            self.graph = self.graph or self.describer.describe(observation)
            self._check_objectives(observation, reaching=False)
            self._render_display(f"step{self.recorder.steps_done - 1:05d}")
        self._publish("waiting")
        while self.recorder.steps_done < config.steps:
            left = self.time_left() if self.sitting_began is not None else None
            if left is not None and left <= 0:
                self._close_finished("the time limit is reached")
                return
            pending = self.channel.next_command(self.poll_seconds if left is None else min(self.poll_seconds, left))
            if pending is None:
                continue
            if pending.kind == "pause":
                if self.sitting_began is not None:
                    self._log("pause", interactions=self.recorder.steps_done)
                self.channel.close("paused")
                if not self.recorder.steps_done:
                    raise Paused("the session was paused before its first interaction: nothing to summarise")
                return
            if pending.kind == "start":
                reply = self._begin_sitting(pending.consented)
                self._publish("waiting")  # before the reply, so the page's answer holds the started state
                pending.reply.set_result(reply)
                continue
            if pending.kind == "finish":
                if not self.recorder.steps_done:
                    pending.reply.set_result(CommandReply(False, ("nothing to finish yet: issue a skill first",)))
                    continue
                self._close_finished("finished by the person")
                pending.reply.set_result(CommandReply(True, steps_done=self.recorder.steps_done))
                return
            if pending.kind == "rejected":
                pending.reply.set_result(self._refused(pending))
                continue
            try:
                reply = self._attempt(pending.text, pending.think_s, on_progress, pending.via)
            except BaseException as error:
                pending.reply.set_result(CommandReply(False, (f"{type(error).__name__}: {error}",)))
                raise
            pending.reply.set_result(reply)
        self._close_finished("the budget is spent")

    def _close_finished(self, reason: str) -> None:
        self._end(reason)
        self._message = reason
        self._publish("finished")
        self.channel.close("finished", reason)

    def _attempt(
        self, text: str, think_s: float | None, on_progress: OnProgress | None, via: str | None = None
    ) -> CommandReply:
        """One command of the person's, logged whatever becomes of it (with the think time before it)."""
        started = self._begin_sitting(consented=False)
        if not started.accepted:
            return dataclasses.replace(started, steps_done=self.recorder.steps_done)
        think = self._think(think_s)
        reply, cycle = self._command(text, think, on_progress)
        self._log(
            "attempt",
            text=text.strip()[:2000],
            via=via,
            accepted=reply.accepted,
            errors=list(reply.errors),
            cycle=cycle,
            steps=[o["step"] for o in reply.outcomes],
            succeeded=[bool(o.get("succeeded")) for o in reply.outcomes],
            dropped=list(reply.dropped),
            **think,
        )
        self.ready_at = time.monotonic()
        return reply

    def _refused(self, pending: _Pending) -> CommandReply:
        """An input the page refused itself (`HumanChannel.reject`), logged as a rejected attempt."""
        error = (pending.error.strip() or "refused by the page")[:500]
        if self.sitting_began is None:
            return CommandReply(False, ("the session has not started: nothing is recorded before Start",))
        self._log(
            "attempt",
            text=pending.text.strip()[:2000],
            via=pending.via,
            accepted=False,
            errors=[error],
            cycle=None,
            steps=[],
            succeeded=[],
            dropped=[],
            **self._think(pending.think_s),
        )
        self.ready_at = time.monotonic()
        self._publish("waiting")  # the end screen's counts follow
        return CommandReply(False, (error,), steps_done=self.recorder.steps_done)

    def _think(self, think_s: float | None) -> dict[str, float]:
        """The think time before a command: the page's measure when it sent one, else the server's wait."""
        waited = round(time.monotonic() - self.ready_at, 3)
        return {"think_s": think_s if think_s is not None else waited, "waited_s": waited}

    def _command(
        self, text: str, think: Mapping[str, float], on_progress: OnProgress | None
    ) -> tuple[CommandReply, int | None]:
        """Parse a person's skill text and execute its skills in order, recording each as one interaction;
        returns the reply and the cycle it made (None when it was refused)."""
        parsed: ParsedSkills = self.tools.parse(text, self.objects)
        if parsed.errors:
            errors = tuple(e.message for e in parsed.errors)
            return CommandReply(False, errors, steps_done=self.recorder.steps_done), None
        if not parsed.skills:
            forms = " or ".join(spec.signature for spec in self.tools.specs)
            return CommandReply(False, (f"expected a skill such as {forms}, got {text.strip()!r}",)), None
        config = self.config
        step = self.recorder.steps_done
        budget = min(config.episode_length - step % config.episode_length, config.steps - step)
        cycle = self.store.next_cycle()
        record: dict[str, Any] = {"source": HUMAN_SOURCE, "mode": self.agent.mode, "command": text.strip(),
                                  "attempts": [], "retrieved": [], "executed": [], "attempt": self.log.count,
                                  **think}  # fmt: skip
        outcomes: list[dict[str, Any]] = []
        dropped: list[str] = []
        start = time.perf_counter()
        self._publish("executing")
        for skill in parsed.skills:
            left = self.time_left()
            time_up = left is not None and left <= 0
            if len(outcomes) >= budget or (outcomes and not outcomes[-1]["succeeded"]) or time_up:
                dropped.append(str(skill))
                continue
            record["executed"].append(str(skill))
            outcome = self._interact(skill, cycle, record if not outcomes else None)
            outcomes.append({"step": self.recorder.steps_done - 1, "skill": str(skill), **outcome})
            if on_progress:
                on_progress(self.recorder.progress())
        record["dropped"] = dropped
        record["seconds"] = {"execute": time.perf_counter() - start}
        record["objectives"] = [s.to_dict() for s in self._objective_status()]
        self.store.update_cycle(cycle, record)
        done = self.recorder.steps_done
        if done < config.steps and done % config.episode_length == 0:
            self._begin_episode(done)
        self._publish("waiting")
        return CommandReply(True, outcomes=tuple(outcomes), dropped=tuple(dropped), steps_done=done), cycle

    def _interact(self, skill: Skill, cycle: int, new_cycle: dict[str, Any] | None) -> dict[str, Any]:
        """Execute one skill (or hand move) and record it; returns its outcome record."""
        step = self.recorder.steps_done
        before = self.graph
        if self.actions is not None:
            self.actions.rng = np.random.default_rng([self.config.seed, step, 2])
            result = self.actions.execute(skill)
            outcome, succeeded, action = outcome_record(result), result.succeeded, action_key(result, self.workspace)
        else:
            x, y, degrees = hand_target(skill, self.workspace)
            picked_at = self.world.object_poses()[skill.obj].position
            moved = self.world.hand_place(skill.obj, (x, y), math.radians(degrees))  # type: ignore[attr-defined]
            outcome = hand_outcome(skill.obj, picked_at, moved)
            succeeded = outcome["succeeded"]
            action = pick_place_key(moved.pick_xy, moved.place_xy, self.workspace)
        observation = self.world.observe()
        self.graph = self.describer.describe(observation)
        self._check_objectives(observation)
        self.recorder.record(
            step=step,
            cycle=cycle,
            skill=str(skill),
            outcome=outcome,
            succeeded=succeeded,
            action=action,
            observation=observation,
            agent_before=before,
            agent_after=self.graph,
            new_cycle=dict(new_cycle) if new_cycle is not None else None,
        )
        self._render_display(f"step{step:05d}")
        self._publish("executing")
        return outcome

    def _begin_episode(self, step: int) -> None:
        episode = step // self.config.episode_length
        seed = episode_seed(self.config.seed, episode)
        self.world.reset(seed)
        observation = self.world.observe()
        self.graph = self.describer.describe(observation)
        self._check_objectives(observation, reaching=False)
        self.recorder.begin_episode(episode, seed, step, self.graph)
        self._render_display(f"episode{episode:03d}_start")

    def _render_display(self, stem: str) -> None:
        """The scene now at the size the person is shown (the world renders it, else it is resampled)."""
        size = self.agent.image_size
        observation = self.world.observe()
        if all(view.shape == size for view in observation.views.values()):
            views = dict(observation.views)
        elif isinstance(self.world, RendersViews):
            views = dict(self.world.render_views(size))
        else:
            views = {name: resize_view(view, size) for name, view in observation.views.items()}
        self.display[stem] = {name: view.rgb for name, view in views.items()}
        self.display.move_to_end(stem)
        while len(self.display) > DISPLAY_KEPT:
            self.display.popitem(last=False)

    def _end(self, reason: str) -> None:
        done = self.recorder.steps_done
        self._log("end", reason=reason, interactions=done)
        self.store.set_meta(
            ENDED_META,
            {"reason": reason, "interactions": done, "cap": self.config.steps,
             "at": datetime.now(UTC).isoformat(timespec="seconds"), "participant": self.agent.participant,
             "active_s": round(self.active_s(), 3)},
        )  # fmt: skip

    # --- objectives and state ---------------------------------------------------------------------

    def _check_objectives(self, observation: Observation, reaching: bool = True) -> None:
        """Which objectives hold in the scene perceived now. One counts as reached when an interaction of
        the person's (`reaching`) makes it hold where it did not before, not when a layout happens to meet it."""
        if not self.objectives or self.graph is None:
            return
        cells = perceived_cells(observation, self.workspace)
        holding = {i for i, o in enumerate(self.objectives) if o.holds(self.graph, cells)}
        if reaching:
            self.reached |= holding - self.holding
        self.holding = holding

    def _objective_status(self) -> tuple[ObjectiveStatus, ...]:
        return tuple(ObjectiveStatus(o, i in self.reached, i in self.holding) for i, o in enumerate(self.objectives))

    def _publish(self, status: str) -> None:
        self._version += 1
        done = self.recorder.steps_done
        left = self.time_left()
        self.channel.publish(
            HumanState(
                version=self._version,
                status=status,
                steps_done=done,
                cap=self.config.steps,
                episode=min(done, self.config.steps - 1) // self.config.episode_length,
                mode=self.agent.mode,
                observation=self.world.observe(),
                objectives=self._objective_status(),
                message=self._message,
                started=self.sitting_began is not None,
                time_left=None if left is None else max(0.0, round(left, 3)),
                display=dict(self.display),
                record={
                    **self.counts,
                    "active_s": round(self.active_s(), 3),
                    "participant": self.agent.participant,
                    "interactions": done,
                },
            )
        )


def objective_statuses(objectives: Iterable[Objective], record: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The objectives' status as a cycle `record` of a human session stored it (all unreached if it has none)."""
    stored = {s.get("text"): s for s in record.get("objectives", [])}
    return [
        {**o.to_dict(), "reached": bool(stored.get(o.text, {}).get("reached")),
         "holds": bool(stored.get(o.text, {}).get("holds"))}
        for o in objectives
    ]  # fmt: skip


# --- the methods --------------------------------------------------------------------------------------

_DESCRIPTIONS = {
    "novice": "a person at the page, free use of the action tools (the paper's Novice)",
    "expert": "a person at the page with the action tools and objectives to reach (the paper's Expert)",
    "hand": "a person at the page moving objects by hand, no robot (the paper's Moved by hand)",
}

for _mode in HUMAN_MODES:
    register_method(
        Method(
            f"human-{_mode}",
            HumanAgent(mode=_mode),
            HumanSession,
            _DESCRIPTIONS[_mode],
            combines=False,
            unattended=False,
        )
    )

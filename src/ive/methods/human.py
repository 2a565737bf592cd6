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

A session finds its channel by run directory (`attach_channel(out)` before `explore(config, out)`):
without one (say `ive compare` asked to run a human method) it raises `RunError` at once rather than
wait for a person who is not there.
"""

from __future__ import annotations

import dataclasses
import math
import queue
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ive.agent.symbolic import PerceptionDescriber
from ive.perception import perceive
from ive.runs.config import AgentConfig, ConfigError, check_count, register_agent_config
from ive.runs.recorder import OnProgress, episode_seed, pick_place_key, put_world_back, robot_record
from ive.runs.store import RunStore
from ive.scene.graph import NEAR, STACKED_ON, SceneGraph
from ive.tools import PAPER_TOOLS, ActionTools, known_tools, tool_box
from ive.tools.skills import NumberParam, ObjectParam, ParsedSkills, Skill, ToolRegistry, ToolSpec
from ive.world import GRID_COLUMNS, GRID_ROWS, GroundTruth, Observation, Workspace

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


class Paused(RunError):
    """A human session paused before it recorded anything: there is nothing to summarise, and nothing lost."""


@register_agent_config
@dataclass(frozen=True)
class HumanAgent(AgentConfig):
    """A person exploring at the browser page (`ive play`).

    Attributes:
        mode: ``novice``, ``expert`` or ``hand`` (`HUMAN_MODES`).
        objectives_seed: seeds the expert's objectives (`objectives_for`).
        tools: the action tools a novice or an expert may use, by name (`ive.tools.known_tools`).
    """

    kind: ClassVar[str] = "human"

    mode: str = "novice"
    objectives_seed: int = 0
    tools: tuple[str, ...] = PAPER_TOOLS

    def __post_init__(self) -> None:
        if self.mode not in HUMAN_MODES:
            raise ConfigError(f"mode must be one of {', '.join(HUMAN_MODES)}; got {self.mode!r}")
        check_count("objectives_seed", self.objectives_seed, 0, 2**32 - 1)
        if not self.tools or not all(isinstance(t, str) for t in self.tools):
            raise ConfigError(f"tools must name at least one tool, got {self.tools!r}")

    def check(self, given: frozenset[str] = frozenset()) -> None:
        """Checked before a run starts: the tools exist (unless a tool box is ``given``)."""
        unknown = [t for t in self.tools if t not in known_tools()]
        if unknown and "tools" not in given:
            raise ConfigError(f"unknown tools {', '.join(unknown)}; known: {', '.join(known_tools())}")


# --- moving by hand ---------------------------------------------------------------------------------


def hand_tools(workspace: Workspace) -> ToolRegistry:
    """The one skill form of a hand: ``hand(obj_a, X, Y, DEGREES)``, X and Y within `workspace` (m)."""
    spec = ToolSpec(
        name="hand",
        verb="hand",
        params=(
            ObjectParam("obj_a"),
            NumberParam("X", workspace.x_min, workspace.x_max),
            NumberParam("Y", workspace.y_min, workspace.y_max),
            NumberParam("DEGREES", -180.0, 180.0),
        ),
        description=(
            "Moves an object by hand, no robot: lifted, carried over the point (X, Y) m of the workspace, "
            "turned DEGREES about z, lowered until it touches, let go.",
        ),
        example=("green star", "0.5", "0.2", "0"),
    )
    return ToolRegistry([spec])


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
            if relation != NEAR and edge.subject != subject:
                return False
        return self.obj is None or cells.get(self.obj) in self.cells

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "text": self.text}


def objectives_for(objects: Sequence[str], seed: int) -> tuple[Objective, ...]:
    """The expert's objectives over `objects`, drawn from `seed`: two stacks (a pair, a tower of three),
    two arrangements (a pair side by side, three in a chain, each Near the next) and two regions (a
    row of the grid, a 2 x 2 block of cells). Fewer objects give fewer objectives."""
    names = list(objects)
    rng = np.random.default_rng([seed, 16])
    found: list[Objective] = []
    if len(names) >= 2:
        a, b = _draw(rng, names, 2)
        found.append(Objective("stack", f"Stack the {a} on the {b}", ((a, STACKED_ON, b),)))
    if len(names) >= 3:
        a, b, c = _draw(rng, names, 3)
        text = f"Build a tower of three: the {a} on the {b} on the {c}"
        found.append(Objective("stack", text, ((a, STACKED_ON, b), (b, STACKED_ON, c))))
    if len(names) >= 2:
        a, b = _draw(rng, names, 2)
        found.append(Objective("arrangement", f"Put the {a} next to the {b} (Near, not stacked)", ((a, NEAR, b),)))
    if len(names) >= 3:
        a, b, c = _draw(rng, names, 3)
        text = f"Line up the {a}, the {b} and the {c}, each Near the next"
        found.append(Objective("arrangement", text, ((a, NEAR, b), (b, NEAR, c))))
    if names:
        (a,) = _draw(rng, names, 1)
        row = GRID_ROWS[int(rng.integers(len(GRID_ROWS)))]
        cells = tuple(f"{row}{c}" for c in range(1, GRID_COLUMNS + 1))
        found.append(Objective("region", f"Put the {a} in row {row} (cells {row}1-{row}{GRID_COLUMNS})", (), a, cells))
        (b,) = _draw(rng, names, 1)
        r = int(rng.integers(len(GRID_ROWS) - 1))
        c = int(rng.integers(1, GRID_COLUMNS))
        block = tuple(f"{GRID_ROWS[i]}{j}" for i in (r, r + 1) for j in (c, c + 1))
        found.append(Objective("region", f"Put the {b} in one of the cells {', '.join(block)}", (), b, block))
    return tuple(found)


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
        status: ``waiting`` (for a command), ``executing``, ``finished`` (the person ended it, or the
            budget is spent), ``paused`` (the server stopped; resume continues) or ``failed``.
        steps_done, cap, episode: interactions recorded, the run's budget, the episode now.
        mode: the session's mode (`HUMAN_MODES`).
        observation: the latest camera views (for the page to find what a click falls on).
        objectives: the expert's objectives with their status (empty in other modes).
        message: what went wrong, for ``failed``.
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


@dataclass
class _Pending:
    kind: str  # "skill", "finish" or "pause"
    text: str = ""
    reply: Future = field(default_factory=Future)


class HumanChannel:
    """Thread-safe: a server's thread submits a person's commands, the session's thread takes them in
    order and publishes its state after each.

    - ``submit(text)``, ``finish()``: wait for the session's `CommandReply`.
    - ``pause()``: ask the session to stop taking commands (a server shutting down), without waiting.
    - ``state()`` / ``wait(version, timeout)``: the latest `HumanState`, at once or once it is newer.
    """

    def __init__(self) -> None:
        self._commands: queue.Queue[_Pending] = queue.Queue()
        self._changed = threading.Condition()
        self._state: HumanState | None = None
        self._closed = False

    # --- the server's side -------------------------------------------------------------------------

    def submit(self, text: str, timeout: float = 60.0) -> CommandReply:
        """Execute the skill text `text` (one or more skills) and wait for what became of it."""
        return self._ask(_Pending("skill", text), timeout)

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
            self._state = dataclasses.replace(last, version=last.version + 1, status=status, message=message)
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
        self.describer = PerceptionDescriber(self.world.objects, self.workspace)
        self.actions: ActionTools | None = None
        if self.agent.mode == "hand":
            if not callable(getattr(self.world, "hand_place", None)):
                raise RunError("this world cannot be moved by hand (it has no hand_place); use novice or expert")
            self.tools: ToolRegistry = hand_tools(self.workspace)
        else:
            box = context.tools if context.tools is not None else tool_box(self.agent.tools, self.workspace)
            self.actions = ActionTools(self.world, self.workspace, seed=self.config.seed, tools=box)
            self.tools = box
        objectives = objectives_for(self.world.objects, self.agent.objectives_seed)
        self.objectives = objectives if self.agent.mode == "expert" else ()
        self.reached: set[int] = set()
        self.holding: set[int] = set()
        self.graph: SceneGraph | None = None
        self._version = 0
        self._status = "waiting"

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
            self.graph = SceneGraph.parse(steps[-1].agent_graph, objects=self.objects)
        if self.store.get_meta(ENDED_META) is not None:
            self.store.set_meta(ENDED_META, None)  # playing on: the run is open again

    # --- running ----------------------------------------------------------------------------------

    def run(self, on_progress: OnProgress | None = None) -> None:
        """Take commands until the person finishes, the budget is spent, or the server pauses the session."""
        config = self.config
        if on_progress:
            on_progress(self.recorder.progress())
        if self.recorder.steps_done < config.steps and self.recorder.steps_done % config.episode_length == 0:
            self._begin_episode(self.recorder.steps_done)
        else:
            observation = self.world.observe()
            self.graph = self.graph or self.describer.describe(observation)
            self._check_objectives(observation, reaching=False)
        self._publish("waiting")
        while self.recorder.steps_done < config.steps:
            pending = self.channel.next_command(self.poll_seconds)
            if pending is None:
                continue
            if pending.kind == "pause":
                self.channel.close("paused")
                if not self.recorder.steps_done:
                    raise Paused("the session was paused before its first interaction: nothing to summarise")
                return
            if pending.kind == "finish":
                if not self.recorder.steps_done:
                    pending.reply.set_result(CommandReply(False, ("nothing to finish yet: issue a skill first",)))
                    continue
                self._end("finished by the person")
                self.channel.close("finished")
                pending.reply.set_result(CommandReply(True, steps_done=self.recorder.steps_done))
                return
            try:
                reply = self._command(pending.text, on_progress)
            except BaseException as error:
                pending.reply.set_result(CommandReply(False, (f"{type(error).__name__}: {error}",)))
                raise
            pending.reply.set_result(reply)
        self._end("the budget is spent")
        self.channel.close("finished")

    def _command(self, text: str, on_progress: OnProgress | None) -> CommandReply:
        """Parse a person's skill text and execute its skills in order, recording each as one interaction."""
        parsed: ParsedSkills = self.tools.parse(text, self.objects)
        if parsed.errors:
            return CommandReply(False, tuple(e.message for e in parsed.errors), steps_done=self.recorder.steps_done)
        if not parsed.skills:
            forms = " or ".join(spec.signature for spec in self.tools.specs)
            return CommandReply(False, (f"expected a skill such as {forms}, got {text.strip()!r}",))
        config = self.config
        step = self.recorder.steps_done
        budget = min(config.episode_length - step % config.episode_length, config.steps - step)
        cycle = self.store.next_cycle()
        record: dict[str, Any] = {"source": HUMAN_SOURCE, "mode": self.agent.mode, "command": text.strip(),
                                  "attempts": [], "retrieved": [], "executed": []}  # fmt: skip
        outcomes: list[dict[str, Any]] = []
        dropped: list[str] = []
        start = time.perf_counter()
        self._publish("executing")
        for skill in parsed.skills:
            if len(outcomes) >= budget or (outcomes and not outcomes[-1]["succeeded"]):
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
        return CommandReply(True, outcomes=tuple(outcomes), dropped=tuple(dropped), steps_done=done)

    def _interact(self, skill: Skill, cycle: int, new_cycle: dict[str, Any] | None) -> dict[str, Any]:
        """Execute one skill (or hand move) and record it; returns its outcome record."""
        step = self.recorder.steps_done
        before = self.graph
        if self.actions is not None:
            self.actions.rng = np.random.default_rng([self.config.seed, step, 2])
            result = self.actions.execute(skill)
            outcome, succeeded, action = outcome_record(result), result.succeeded, action_key(result, self.workspace)
        else:
            x, y, degrees = (float(v) for v in skill.args)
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

    def _end(self, reason: str) -> None:
        done = self.recorder.steps_done
        self.store.set_meta(
            ENDED_META,
            {"reason": reason, "interactions": done, "cap": self.config.steps,
             "at": datetime.now(UTC).isoformat(timespec="seconds")},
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

"""Goals as target scene graphs, the ground-truth planner that reaches them, and the goal-blind chance policy.

A goal is a small structure of relations over a scene's objects (`GoalSpec`), drawn by `sample_spec` from the
object names and a seeded generator alone, so no explorer's data can shape the test. The kinds, drawn
uniformly (the space of evaluation graphs of the paper's tasks, from one relation to a stack and a third
object):

==================  ========================================================================
``beside``          a beside b (under the default oracle: <a, Near, b>)
``stack``           a on b (<a, Stacked On, b>)
``stack3``          b on c, then a on b: a stack of three
``two``             two relations (each beside or on) over four different objects
``stack-beside``    a on b, and c beside b: a stack and a third object
==================  ========================================================================

`GroundTruthPlanner` builds a spec one relation per pick-place from ground-truth poses and extents (the
simulator's, which no policy sees) and perception's suction point: on = the object's footprint centre onto
the support's; beside = next to it, a few millimetres apart, on a side with room. `make_goals` keeps a spec
as a goal only when the planner's result holds every relation of the spec and no relation that touches an
object outside it, under the world's oracle; the goal is the evaluation graph reached (success is equality
with it) and the top view there (what a goal-conditioned policy is shown). The same planner, re-run per trial
with its own generator, is the oracle-replay upper bound; `ChancePolicy` (a random object placed at a random
point) is the floor. Knows nothing of torch, explorers or learning.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ive.scene.graph import STACKED_ON, SceneGraph
from ive.world import CameraView, GroundTruth, ObjectPose

from .config import DownstreamError

ON, BESIDE = "on", "beside"
GOAL_KINDS = ("beside", "stack", "stack3", "two", "stack-beside")

Action = tuple[float, float, float, float, float]
"""One pick-place: pick x, y, place x, y (m, the cup's points) and the turn (rad)."""


@dataclass(frozen=True)
class GoalSpec:
    """What a goal asks for: `relations` (a, ``on`` | ``beside``, b), built in this order, one pick-place each."""

    kind: str
    relations: tuple[tuple[str, str, str], ...]

    @property
    def objects(self) -> frozenset[str]:
        return frozenset(name for a, _, b in self.relations for name in (a, b))

    def text(self) -> str:
        return "; ".join(f"{a} {relation} {b}" for a, relation, b in self.relations)


def sample_spec(objects: Sequence[str], rng: np.random.Generator, kinds: Sequence[str] = GOAL_KINDS) -> GoalSpec:
    """A spec of a uniformly drawn kind over objects drawn without replacement (DownstreamError if too few)."""
    kind = str(kinds[int(rng.integers(len(kinds)))])
    need = {"beside": 2, "stack": 2, "stack3": 3, "two": 4, "stack-beside": 3}[kind]
    if len(objects) < need:
        raise DownstreamError(f"a {kind!r} goal needs {need} objects; the scene has {len(objects)}")
    a, b, c, *rest = [str(objects[i]) for i in rng.permutation(len(objects))[:need]] + [""] * (4 - need)
    relations: tuple[tuple[str, str, str], ...]
    if kind == "beside":
        relations = ((a, BESIDE, b),)
    elif kind == "stack":
        relations = ((a, ON, b),)
    elif kind == "stack3":
        relations = ((b, ON, c), (a, ON, b))
    elif kind == "two":
        first, second = (ON if rng.random() < 0.5 else BESIDE for _ in range(2))
        relations = ((a, first, b), (c, second, rest[0]))
    else:
        relations = ((a, ON, b), (c, BESIDE, b))
    return GoalSpec(kind, relations)


def holds(spec: GoalSpec, graph: SceneGraph) -> bool:
    """Every relation of `spec` is in `graph`: on as <a, Stacked On, b>; beside as any other relation of a and b."""
    pairs = {(e.subject, e.relation, e.object) for e in graph.edges}
    for a, relation, b in spec.relations:
        if relation == ON and (a, STACKED_ON, b) not in pairs:
            return False
        if relation == BESIDE and not any(
            r != STACKED_ON and {s, o} == {a, b} for s, r, o in pairs
        ):  # fmt: skip
            return False
    return True


def only_intended(spec: GoalSpec, start: SceneGraph, graph: SceneGraph) -> bool:
    """No relation in `graph` touches an object outside `spec` unless it was already in `start` between
    objects the spec does not move: a goal reached without knocking into or landing beside anything else."""
    moved = {a for a, _, _ in spec.relations}
    kept = {(e.subject, e.relation, e.object) for e in start.edges if e.subject not in moved and e.object not in moved}
    for e in graph.edges:
        edge = (e.subject, e.relation, e.object)
        if edge in kept:
            continue
        if e.subject not in spec.objects or e.object not in spec.objects:
            return False
    return True


# --- the planner ------------------------------------------------------------------------------------------------


def _footprint_centre(pose: ObjectPose) -> tuple[float, float]:
    return ((pose.extent_min[0] + pose.extent_max[0]) / 2, (pose.extent_min[1] + pose.extent_max[1]) / 2)


def _half(pose: ObjectPose) -> tuple[float, float]:
    return ((pose.extent_max[0] - pose.extent_min[0]) / 2, (pose.extent_max[1] - pose.extent_min[1]) / 2)


class GroundTruthPlanner:
    """Builds relations with ground truth: where every object is and how large, which no policy is given.

    `gap` is how far apart (m) a beside placement leaves two footprints; `clearance` the room it keeps from
    every other object, so that nothing else ends up related to the moved one.
    """

    def __init__(self, world: GroundTruth, gap: float = 0.006, clearance: float = 0.035) -> None:
        self.world = world
        self.gap = gap
        self.clearance = clearance

    def plan(self, relation: tuple[str, str, str], rng: np.random.Generator) -> Action | None:
        """The pick-place that builds `relation` now, or None when there is no room or no grip."""
        from ive.perception import perceive
        from ive.tools.actions import cup_point

        a, kind, b = relation
        poses = self.world.object_poses()
        seen = perceive(self.world.observe(), self.world.workspace).objects.get(a)
        if seen is None or not seen.pickable or a not in poses or b not in poses:
            return None
        grip = seen.pick_point[:2]
        centre = _footprint_centre(poses[a])
        target = _footprint_centre(poses[b]) if kind == ON else self._beside(a, b, poses, rng)
        if target is None:
            return None
        cup = cup_point(target, grip, centre, 0.0)
        return (float(grip[0]), float(grip[1]), float(cup[0]), float(cup[1]), 0.0)

    def _beside(
        self, a: str, b: str, poses: dict[str, ObjectPose] | Any, rng: np.random.Generator
    ) -> tuple[float, float] | None:
        ha, hb = _half(poses[a]), _half(poses[b])
        cb = _footprint_centre(poses[b])
        ws = self.world.workspace
        for side in rng.permutation(4):
            axis, sign = divmod(int(side), 2)
            offset = [0.0, 0.0]
            offset[axis] = (1 if sign else -1) * (ha[axis] + hb[axis] + self.gap)
            target = (cb[0] + offset[0], cb[1] + offset[1])
            low = (target[0] - ha[0], target[1] - ha[1])
            high = (target[0] + ha[0], target[1] + ha[1])
            if low[0] < ws.x_min or high[0] > ws.x_max or low[1] < ws.y_min or high[1] > ws.y_max:
                continue
            if all(
                _box_gap(low, high, poses[o]) >= self.clearance for o in poses if o not in (a, b)
            ):  # fmt: skip
                return target
        return None

    def execute(self, spec: GoalSpec, rng: np.random.Generator) -> list[Action] | None:
        """Build `spec` from the scene now, one pick-place per relation; None as soon as one cannot be planned."""
        done = []
        for relation in spec.relations:
            action = self.plan(relation, rng)
            if action is None:
                return None
            _act(self.world, action)
            done.append(action)
        return done


def _box_gap(low: tuple[float, float], high: tuple[float, float], pose: ObjectPose) -> float:
    dx = max(0.0, pose.extent_min[0] - high[0], low[0] - pose.extent_max[0])
    dy = max(0.0, pose.extent_min[1] - high[1], low[1] - pose.extent_max[1])
    return float(np.hypot(dx, dy))


def _act(world: GroundTruth, action: Sequence[float]) -> None:
    """One pick-place; a command the robot refuses (out of reach: a ValueError) does nothing."""
    with contextlib.suppress(ValueError):
        world.pick_place((float(action[0]), float(action[1])), (float(action[2]), float(action[3])), float(action[4]))


# --- goals ---------------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Goal:
    """A goal from one scene: its spec, the layout seed it starts from, the evaluation graph that is success,
    the top view there (the policy's condition), and the planner's pick-places that reached it."""

    spec: GoalSpec
    layout: int
    start_graph: str
    graph: str
    view: CameraView = field(repr=False)
    front: np.ndarray = field(repr=False)
    actions: tuple[Action, ...]

    @property
    def steps(self) -> int:
        return len(self.actions)

    def record(self) -> dict[str, Any]:
        """What identifies the goal in results (printed with every table: the goal set a figure used)."""
        return {
            "kind": self.spec.kind, "spec": self.spec.text(), "layout": self.layout, "graph": self.graph,
            "steps": self.steps,
        }  # fmt: skip


def make_goals(world: GroundTruth, layout: int, count: int, rng: np.random.Generator, attempts: int = 60) -> list[Goal]:
    """`count` distinct goals from the scene laid out by `layout`, each reached by the planner (see the module).

    DownstreamError when `attempts` x `count` draws do not give that many (a scene with too little room).
    """
    start = world.reset(layout)
    del start
    start_graph = world.evaluation_graph()
    seen = {start_graph.to_text()}
    goals: list[Goal] = []
    planner = GroundTruthPlanner(world)
    for _ in range(attempts * count):
        if len(goals) == count:
            break
        spec = sample_spec(world.objects, rng)
        world.reset(layout)
        actions = planner.execute(spec, rng)
        if actions is None:
            continue
        graph = world.evaluation_graph()
        text = graph.to_text()
        if text in seen or not holds(spec, graph) or not only_intended(spec, start_graph, graph):
            continue
        seen.add(text)
        observation = world.observe()
        goals.append(
            Goal(
                spec, layout, start_graph.to_text(), text, observation.view("top"),
                np.array(observation.view("front").rgb), tuple(actions),
            )
        )  # fmt: skip
    if len(goals) < count:
        raise DownstreamError(f"only {len(goals)} of {count} goals reachable from layout {layout}")
    return goals


# --- rollouts --------------------------------------------------------------------------------------------------


class Controller(Protocol):
    """Acts towards a goal in a world: the next pick-place, or None to stop."""

    def act(self, world: GroundTruth, goal: Goal, step: int, rng: np.random.Generator) -> Action | None: ...


@dataclass(frozen=True)
class Rollout:
    """One trial of one goal: reached or not, after how many pick-places, and the graph it ended in."""

    goal: int
    trial: int
    success: bool
    actions: int
    final_graph: str


def max_actions(goal: Goal, slack: int = 1) -> int:
    """Pick-places a rollout may take: the planner's count and `slack` more."""
    return goal.steps + slack


def rollout(
    controller: Controller, world: GroundTruth, goal: Goal, index: int, trial: int, rng: np.random.Generator,
    slack: int = 1,
) -> Rollout:  # fmt: skip
    """Reset to the goal's layout and let `controller` act until the evaluation graph equals the goal's
    (success), it stops, or it has used `max_actions`."""
    world.reset(goal.layout)
    used = 0
    graph = world.evaluation_graph().to_text()
    while used < max_actions(goal, slack) and graph != goal.graph:
        action = controller.act(world, goal, used, rng)
        if action is None:
            break
        _act(world, action)
        used += 1
        graph = world.evaluation_graph().to_text()
    return Rollout(index, trial, graph == goal.graph, used, graph)


def evaluate(
    controller: Controller, world: GroundTruth, goals: Sequence[Goal], trials: int, seed: int,
    on_rollout: Callable[[int, int], None] | None = None, slack: int = 1,
) -> list[Rollout]:  # fmt: skip
    """`trials` rollouts of every goal, each trial with its own generator (a function of seed, goal, trial)."""
    results = []
    total = len(goals) * trials
    for g, goal in enumerate(goals):
        for trial in range(trials):
            rng = np.random.default_rng([seed, g, trial, 7331])
            results.append(rollout(controller, world, goal, g, trial, rng, slack))
            if on_rollout is not None:
                on_rollout(len(results), total)
    return results


class OracleReplay:
    """The planner re-run from the goal's spec with the trial's generator: what ground truth can do."""

    def __init__(self, world: GroundTruth) -> None:
        self.planner = GroundTruthPlanner(world)

    def act(self, world: GroundTruth, goal: Goal, step: int, rng: np.random.Generator) -> Action | None:
        if step >= len(goal.spec.relations):
            return None
        return self.planner.plan(goal.spec.relations[step], rng)


class ChancePolicy:
    """Goal-blind: a uniformly chosen object, picked at its suction point, placed at a uniform point of the
    workspace (5 cm from its edges) without turning. The floor every learned policy must clear."""

    margin = 0.05

    def act(self, world: GroundTruth, goal: Goal, step: int, rng: np.random.Generator) -> Action | None:
        from ive.perception import perceive

        objects = perceive(world.observe(), world.workspace).objects
        pickable = sorted(name for name, seen in objects.items() if seen.visible and seen.pickable)
        if not pickable:
            return None
        grip = objects[pickable[int(rng.integers(len(pickable)))]].pick_point
        ws = world.workspace
        x = rng.uniform(ws.x_min + self.margin, ws.x_max - self.margin)
        y = rng.uniform(ws.y_min + self.margin, ws.y_max - self.margin)
        return (float(grip[0]), float(grip[1]), float(x), float(y), 0.0)

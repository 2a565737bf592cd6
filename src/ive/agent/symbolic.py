"""The embedded default: an offline symbolic reasoner ("symbolic imagination") that needs no model.

It implements the three core modules of the paper without a VLM, so that `ive explore` explores
well out of the box and researchers have a model-free baseline to cite:

- `PerceptionDescriber`: the scene graph from segmentation + depth (`ive.perception`) in the agent's
  own vocabulary (Stacked On, directions, distance classes relative to the objects' size), never the
  simulator's evaluation oracle.
- `SymbolicExplorer`: imagines the graphs reachable by at most N skills with `SkillEffectModel`
  (rules for what each skill does, corrected by the transitions seen so far) and proposes the plan
  whose imagined graphs are new at the most resolutions of the agent's own relations, weighted by
  the predicted chance of success.
- `SymbolicVerifier`: physical rules (only the topmost object can be picked, stack height limit,
  no stacking on tops that keep failing) plus the empirical failure rate of the same skill from
  similar graphs in memory; recommends decluttering when recent transitions keep failing.

It sees only what the agent sees (observations, its own graphs, its memory); nothing of `ive.sim`.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter, defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ive.agent.types import ExplorerContext, Proposal, Verdict, VerifierContext
from ive.perception import RELATION_OFFSET, Perception, perceive
from ive.perception.relations import (
    DETAILED_RELATIONS,
    EDGE_CONTACT,
    VOCABULARIES,
    direction_of,
    distance_class,
    model_graph,
    projections,
    relations_from,
)
from ive.scene.graph import DEFAULT_RELATIONS, NEAR, STACKED_ON, Relation, SceneGraph
from ive.scene.memory import Memory
from ive.scene.stacks import above, below, is_topmost, stack_height, top_of_stack
from ive.tools import (
    DEFAULT_TOOLS,
    DIRECTIONS,
    AtPoint,
    Beside,
    Effect,
    InPlace,
    Offset,
    OnTop,
    Skill,
    SkillOutcome,
    ToolBox,
    Touching,
)
from ive.world import DEFAULT_WORKSPACE, Observation, Workspace

MAX_STACK_HEIGHT = 3
"""Most objects the verifier lets stand in one stack."""

DISTANCE_BONUS = 0.01
"""Novelty an imagined graph gains per unit of edit distance to its nearest stored graph (up to 5)."""


class PerceptionDescriber:
    """Scene Describer from perception in one of the agent's vocabularies by name (`ive.perception.VOCABULARIES`:
    ``objects``, directions and distance classes; ``tangram``, edge contacts): `detailed`, in all of it (for the
    offline reasoner), else in the relations a model reads (Stacked On / Near; the tangram's Edge Contact)."""

    def __init__(
        self,
        objects: Sequence[str],
        workspace: Workspace = DEFAULT_WORKSPACE,
        detailed: bool = False,
        vocabulary: str = "objects",
    ):
        self.objects = tuple(objects)
        self.workspace = workspace
        self.detailed = detailed
        self.vocabulary = VOCABULARIES[vocabulary]

    def describe(self, observation: Observation) -> SceneGraph:
        perception = perceive(observation, self.workspace)
        if self.detailed:
            return self.vocabulary.describe(perception, self.objects)
        if self.vocabulary.model_relations is not DEFAULT_RELATIONS:  # what a model reads: the tangram's contacts
            return model_graph(self.vocabulary.describe(perception, self.objects))
        return relations_from(perception, self.objects)


# --- the scene as the reasoner imagines it ------------------------------------------------------


@dataclass(frozen=True)
class Imagined:
    """A scene graph with the rough footprint of every object: enough to predict Near."""

    graph: SceneGraph
    centres: Mapping[str, tuple[float, float]]
    radii: Mapping[str, float]

    @classmethod
    def from_observation(cls, graph: SceneGraph, observation: Observation, workspace: Workspace) -> Imagined:
        perception = perceive(observation, workspace)
        centres, radii = {}, {}
        for name in graph.nodes:
            geometry = perception.objects.get(name)
            if geometry is not None and geometry.visible:
                centres[name] = geometry.mask_midpoint
                radii[name] = geometry.radius
        return cls(graph, centres, radii)


# --- what skills do -------------------------------------------------------------------------


@dataclass
class SkillEffectModel:
    """What each skill does to a scene graph: rules, corrected by the transitions observed.

    Rules, read from each skill's `effect` in the tool box: the moved object leaves all its relations;
    `OnTop` puts it on the top of the target's stack; `Beside` puts it `RELATION_OFFSET` beside the
    target; `AtPoint` (a grid cell) puts it there and `Offset` that far from where it was, on the table;
    `Cleared` (arrange) puts it alone; `InPlace` (a turn) changes nothing it can predict; `Touching` (an
    edge alignment) leaves it Near the target (in the tangram's vocabulary, in an `EDGE_CONTACT` of a kind
    not known ahead), where exactly not known ahead. From the
    imagined footprints it then takes its direction and distance class to every object (a detailed
    graph, `ive.perception.DETAILED_RELATIONS`) or is Near what it ends touching (a plain one).
    Corrections: a skill seen before from the same scene, the moved object lifted out (where it stood
    does not change where it lands), predicts the graph it most often led to; an object that mostly
    ended elsewhere when put on a surface (into a ring, slid off) is imagined there; whether a
    direction skill leaves the pair Near is the majority of what was observed (plain graphs).
    Success is the Laplace-smoothed rate of the skill kind onto the same surface, sharpened by the
    moving object's own record there.
    """

    tools: ToolBox = DEFAULT_TOOLS
    seen: dict[tuple[SceneGraph, str], Counter[SceneGraph]] = field(default_factory=lambda: defaultdict(Counter))
    near_counts: dict[tuple[str, str, str], list[int]] = field(default_factory=lambda: defaultdict(lambda: [0, 0]))
    success_counts: dict[tuple, list[int]] = field(default_factory=lambda: defaultdict(lambda: [0, 0]))
    landed: dict[tuple[str, str, str | None], Counter[str | None]] = field(default_factory=lambda: defaultdict(Counter))

    def observe(self, before: SceneGraph, skill: Skill, after: SceneGraph, succeeded: bool) -> None:
        """Learn from one executed skill."""
        self.seen[(_without(before, skill.obj), str(skill))][after] += 1
        surface = self._surface(before, skill)
        if isinstance(self.tools.effect(skill), OnTop):
            self.landed[(self.tools.kind(skill), skill.obj, surface)][below(after, skill.obj)] += 1
        for key in ((self.tools.kind(skill), surface), (self.tools.kind(skill), surface, skill.obj)):
            counts = self.success_counts[key]
            counts[0] += int(succeeded)
            counts[1] += 1
        effect = self.tools.effect(skill)
        if isinstance(effect, Beside) and succeeded:
            near = self.near_counts[(skill.obj, effect.direction, effect.target)]
            relation = after.relation_between(skill.obj, effect.target)
            near[0] += int(relation is not None and relation.relation == NEAR)
            near[1] += 1

    def _surface(self, graph: SceneGraph, skill: Skill) -> str | None:
        """What the object is put on or beside: the top of the target's stack for a stack."""
        if skill.target is not None and isinstance(self.tools.effect(skill), OnTop) and skill.target in graph.nodes:
            return top_of_stack(graph, skill.target)
        return skill.target

    def success_rate(self, skill: Skill, graph: SceneGraph | None = None) -> float:
        """Laplace-smoothed success of this skill kind onto the same surface, sharpened by this object's
        own record there (it backs off to the kind's rate where the object has none)."""
        surface = skill.target if graph is None else self._surface(graph, skill)
        kind = self.tools.kind(skill)
        ok, total = self.success_counts.get((kind, surface), (0, 0))
        prior = (ok + 1) / (total + 2)
        ok, total = self.success_counts.get((kind, surface, skill.obj), (0, 0))
        return (ok + 2 * prior) / (total + 2)

    def attempts(self, skill: Skill, graph: SceneGraph | None = None) -> tuple[int, int]:
        """(successes, tries) of this skill kind onto the same surface."""
        surface = skill.target if graph is None else self._surface(graph, skill)
        ok, total = self.success_counts.get((self.tools.kind(skill), surface), (0, 0))
        return ok, total

    def predict(self, state: Imagined, skill: Skill) -> Imagined:
        """The imagined scene after `skill` (unchanged if the object cannot be picked or stays in place)."""
        graph = state.graph
        effect = self.tools.effect(skill)
        if skill.obj not in graph.nodes or not is_topmost(graph, skill.obj) or isinstance(effect, InPlace):
            return state
        lifted = replace(state, graph=_without(graph, skill.obj))
        learned = self.seen.get((lifted.graph, str(skill)))
        outcome = learned.most_common(1)[0][0] if learned else None
        if isinstance(effect, OnTop) and outcome is None:
            effect = self._landing(state, skill, effect)
        centre = self._new_centre(state, skill.obj, effect)
        centres = dict(state.centres)
        if centre is not None:
            centres[skill.obj] = centre
        else:
            centres.pop(skill.obj, None)
        if outcome is not None:
            return replace(state, graph=outcome, centres=centres)
        edges = list(lifted.graph.edges) + self._new_edges(lifted, skill.obj, effect, centres)
        return replace(state, graph=graph.with_edges(edges), centres=centres)

    def _landing(self, state: Imagined, skill: Skill, effect: OnTop) -> Effect:
        """A stacking effect as experience corrects it: where this object mostly ended when put on this surface
        (another object, or the table about there: into a ring, or slid off)."""
        surface = self._surface(state.graph, skill)
        landed = self.landed.get((self.tools.kind(skill), skill.obj, surface))
        if not landed:
            return effect
        support = landed.most_common(1)[0][0]
        if support == surface:
            return effect
        if support is not None and support in state.graph.nodes and support != skill.obj:
            return OnTop(support)
        return AtPoint(state.centres[surface]) if surface is not None and surface in state.centres else effect

    @staticmethod
    def _new_centre(state: Imagined, moved: str, effect: object) -> tuple[float, float] | None:
        """Where the moved object's footprint will be centred, or None where that is not known ahead."""
        if isinstance(effect, AtPoint):
            return effect.xy
        if isinstance(effect, Offset) and moved in state.centres:
            x, y = state.centres[moved]
            return (x + effect.dx, y + effect.dy)
        if isinstance(effect, OnTop) and effect.target in state.centres:
            return state.centres[effect.target]
        if isinstance(effect, Beside) and effect.target in state.centres:
            tx, ty = state.centres[effect.target]
            reach = state.radii.get(effect.target, 0.05) + RELATION_OFFSET
            axis, sign = DIRECTIONS[effect.direction]
            return (tx + sign * reach, ty) if axis == 0 else (tx, ty + sign * reach)
        return None  # arranged: somewhere free, away from the others

    def _new_edges(
        self, state: Imagined, moved: str, effect: object, centres: Mapping[str, tuple[float, float]]
    ) -> list[Relation]:
        """Edges the moved object gains; `state` is the scene with it lifted out."""
        support = top_of_stack(state.graph, effect.target) if isinstance(effect, OnTop) else None
        edges = [Relation(moved, STACKED_ON, support)] if support is not None else []
        if state.graph.relations is DETAILED_RELATIONS:
            return edges + self._detailed_by_geometry(state, moved, centres, support)
        contacts = EDGE_CONTACT in state.graph.relations.names  # the tangram's: contacts only, made by aligning
        if isinstance(effect, Touching):  # against the target; where exactly (and which edges) not known ahead
            return [Relation(moved, EDGE_CONTACT if contacts else NEAR, effect.target)]
        if contacts:
            return edges
        if isinstance(effect, Beside):
            votes = self.near_counts.get((moved, effect.direction, effect.target))
            if votes and votes[1]:
                near_target = votes[0] * 2 >= votes[1]
                others = [n for n in self._near_by_geometry(state, moved, centres) if n != effect.target]
                return [Relation(moved, NEAR, n) for n in others + ([effect.target] if near_target else [])]
        if support is not None:
            return edges
        return [Relation(moved, NEAR, n) for n in self._near_by_geometry(state, moved, centres)]

    @staticmethod
    def _gap(state: Imagined, a: str, b: str, centres: Mapping[str, tuple[float, float]]) -> tuple[float, float]:
        """The imagined gap (m) between two footprints (squares of their radii about their centres), and
        the smaller radius."""
        (ax, ay), (bx, by) = centres[a], centres[b]
        ra, rb = state.radii.get(a, 0.05), state.radii.get(b, 0.05)
        return math.hypot(max(0.0, abs(ax - bx) - ra - rb), max(0.0, abs(ay - by) - ra - rb)), min(ra, rb)

    def _near_by_geometry(self, state: Imagined, moved: str, centres: Mapping[str, tuple[float, float]]) -> list[str]:
        if moved not in centres:
            return []
        near = []
        for other in centres:
            if other == moved or below(state.graph, other) is not None:
                continue  # only objects standing on the table end up beside the moved one
            if distance_class(*self._gap(state, moved, other, centres)) == "touching":
                near.append(other)
        return near

    def _detailed_by_geometry(
        self, state: Imagined, moved: str, centres: Mapping[str, tuple[float, float]], support: str | None
    ) -> list[Relation]:
        """The moved object's direction and distance class to every object not in its stack (as
        `ive.perception.detailed_relations_from` would see them, from imagined footprints)."""
        if moved not in centres:
            return []
        edges = []
        for other in centres:
            if other in (moved, support):
                continue
            distance = distance_class(*self._gap(state, moved, other, centres))
            if distance is None:
                continue
            first, second = sorted((moved, other))
            edges.append(Relation(first, f"{direction_of(centres[first], centres[second])} ({distance})", second))
        return edges


# --- the explorer -----------------------------------------------------------------------------

Feasibility = Callable[[Skill, Observation], str]
"""Why the action tools cannot plan a skill in an observation (no place point, object not pickable), or ""."""


class ToolFeasibility:
    """`Feasibility` from the action tools' own planner: a dry run that moves nothing.

    The tools plan from the same perception the real robot would use, so this is knowledge the agent
    has, not ground truth. Perception is computed once per observation (`perceive` memoises it).
    """

    def __init__(self, planner: Callable[[Skill, Perception], object], workspace: Workspace = DEFAULT_WORKSPACE):
        self.planner = planner
        self.workspace = workspace

    def __call__(self, skill: Skill, observation: Observation) -> str:
        plan = self.planner(skill, perceive(observation, self.workspace))
        return f"{plan.failure}: {plan.message}" if isinstance(plan, SkillOutcome) else ""


def candidate_skills(graph: SceneGraph, tools: ToolBox, rng: np.random.Generator) -> list[Skill]:
    """Skills worth imagining from `graph`: each topmost object's candidates from every tool of the box."""
    skills: list[Skill] = []
    for obj in graph.nodes:
        if is_topmost(graph, obj):
            skills.extend(tools.candidates(obj, graph.nodes, rng))
    return skills


@dataclass(frozen=True)
class _Plan:
    skills: tuple[Skill, ...]
    states: tuple[SceneGraph, ...]
    novelty: float
    success: float
    weight: float = 1.0  # the last skill's share of the novelty: its discount times the plan's success

    @property
    def score(self) -> tuple[float, float]:
        return (round(self.novelty, 9), self.success)


class SymbolicExplorer:
    """Explorer by symbolic imagination: beam search over imagined graphs, scored by expected novelty.

    It imagines plans of up to `lookahead` skills (at most N = `max_skills`) with the effect model.
    Novelty is measured in the agent's own space, not the evaluation's: an imagined graph counts once
    for every resolution at which it is new (`ive.perception.relations.RESOLUTIONS`: stack structure,
    Near at each of the agent's distance classes, directions, everything), so a plan is not tied to
    one threshold and a new stack (new at all of them) outweighs a nudge (new in its distances only).
    The i-th imagined graph is weighted by `discount`**i and by the predicted chance that the plan
    gets that far (a skill that fails finds nothing new), plus a small bonus for its edit distance to
    the nearest stored graph. It proposes the best plan that the Verifier has not rejected earlier in
    the step (the step's plans are ranked once) and, given `feasible`, whose first skill the action
    tools can plan in this view (asking about the best `feasibility_checks` only). The IVE loop leaves
    feasibility to its Verifier, where the paper puts physical checks, so that the ablation without a
    verifier measures what they are worth. Without memory (the ablation), only the current graph
    counts as seen.

    The default lookahead is 1: replan after every skill, from a fresh observation, rather than imagine
    further ahead (``lookahead``).
    """

    name = "symbolic"

    def __init__(
        self,
        objects: Sequence[str],
        effects: SkillEffectModel,
        memory: Memory | None,
        tools: ToolBox = DEFAULT_TOOLS,
        max_skills: int = 3,
        lookahead: int = 1,
        beam_width: int = 6,
        seed: int = 0,
        workspace: Workspace = DEFAULT_WORKSPACE,
        discount: float = 0.3,
        feasible: Feasibility | None = None,
        feasibility_checks: int = 12,
    ) -> None:
        self.objects = tuple(objects)
        self.feasible = feasible
        self.feasibility_checks = feasibility_checks
        self.effects = effects
        self.memory = memory
        self.tools = tools
        self.max_skills = max_skills
        self.lookahead = lookahead
        self.beam_width = beam_width
        self.workspace = workspace
        self.discount = discount
        self.rng = np.random.default_rng(seed)
        self._projected: dict[str, set[tuple]] = defaultdict(set)  # by resolution
        self._projected_rows = 0  # memory graphs already read into `_projected` (memory only grows)
        self._ranked: tuple[Observation, list[_Plan]] | None = None  # this step's plans, for re-proposals

    def reseed(self, seed: Sequence[int] | int) -> None:
        """Make the next proposal reproducible (the loop reseeds per interaction for resumes)."""
        self.rng = np.random.default_rng(seed)
        self._ranked = None

    def propose(self, context: ExplorerContext) -> Proposal:
        if self._ranked is None or self._ranked[0] is not context.observation:  # a new step: imagine afresh
            start = Imagined.from_observation(context.current, context.observation, self.workspace)
            self._ranked = (context.observation, self._search(start))
        rejected = {str(f.proposal.skills[0]) for f in context.feedback if f.proposal.skills}
        plan = self._first_feasible([p for p in self._ranked[1] if str(p.skills[0]) not in rejected], context)
        if plan is None:
            return Proposal(None, (), "no skill can change the scene", ("nothing to propose",))
        reasoning = (
            f"imagined {len(plan.skills)} skill(s) reaching {plan.novelty:.2f} new graph(s) "
            f"with predicted success {plan.success:.2f}"
        )
        return Proposal(plan.states[-1], plan.skills, reasoning)

    def _first_feasible(self, plans: Sequence[_Plan], context: ExplorerContext) -> _Plan | None:
        """The most novel plan whose first skill the action tools can plan in this view (asking about the
        first `feasibility_checks` only), else the most novel one."""
        if self.feasible is None:
            return plans[0] if plans else None
        for plan in plans[: self.feasibility_checks]:
            if not self.feasible(plan.skills[0], context.observation):
                return plan
        return plans[0] if plans else None

    def _search(self, start: Imagined) -> list[_Plan]:
        """Every plan the beam imagined, most novel first."""
        seen = self._seen_graphs(start.graph)
        beam: list[tuple[_Plan, Imagined]] = [(_Plan((), (start.graph,), 0.0, 1.0), start)]
        ranked: list[_Plan] = []
        for _ in range(min(self.lookahead, self.max_skills)):
            expanded: list[tuple[_Plan, Imagined]] = []
            for plan, state in beam:
                for skill in candidate_skills(state.graph, self.tools, self.rng):
                    child = self._extend(plan, state, skill, seen)
                    if child is not None:
                        expanded.append(child)
            if not expanded:
                break
            order = self.rng.permutation(len(expanded))  # random tie-breaking among equal scores
            expanded = self._with_distance_bonus([expanded[i] for i in order], seen)
            beam = expanded[: self.beam_width]
            ranked.extend(plan for plan, _ in expanded)
        return sorted(ranked, key=lambda plan: plan.score, reverse=True)  # stable: shorter plans win ties

    def _extend(self, plan: _Plan, state: Imagined, skill: Skill, seen: _Seen) -> tuple[_Plan, Imagined] | None:
        after = self.effects.predict(state, skill)
        if after.graph == state.graph:
            return None
        success = plan.success * self.effects.success_rate(skill, state.graph)
        new = seen.new_resolutions(after.graph, plan.states)
        weight = self.discount ** len(plan.skills) * success  # a skill that fails finds nothing new
        novelty = plan.novelty + weight * new
        return _Plan(plan.skills + (skill,), plan.states + (after.graph,), novelty, success, weight), after

    @staticmethod
    def _with_distance_bonus(expanded: list[tuple[_Plan, Imagined]], seen: _Seen) -> list[tuple[_Plan, Imagined]]:
        """`expanded` sorted by score, the last imagined graph's edit distance to memory added as a small
        bonus (at most `DISTANCE_BONUS` x 5) to the plans it could reorder: those close enough to the best."""
        expanded.sort(key=lambda item: item[0].score, reverse=True)
        floor = expanded[0][0].novelty - 5 * DISTANCE_BONUS
        close = 0
        while close < len(expanded) and expanded[close][0].novelty >= floor:
            plan, state = expanded[close]
            bonus = plan.weight * DISTANCE_BONUS * seen.distance(plan.states[-1])
            expanded[close] = (replace(plan, novelty=plan.novelty + bonus), state)
            close += 1
        expanded[:close] = sorted(expanded[:close], key=lambda item: item[0].score, reverse=True)
        return expanded

    def _seen_graphs(self, current: SceneGraph) -> _Seen:
        if self.memory is None:
            return _Seen(None, current, {r: {view} for r, view in _views(current).items()})
        for graph in itertools.islice(self.memory, self._projected_rows, None):  # what memory gained since
            for resolution, view in _views(graph).items():
                self._projected[resolution].add(view)
        self._projected_rows = len(self.memory)
        return _Seen(self.memory, current, self._projected)


def _without(graph: SceneGraph, obj: str) -> SceneGraph:
    """`graph` with `obj` lifted out: none of its relations."""
    return graph.with_edges(e for e in graph.edges if obj not in (e.subject, e.object))


def _views(graph: SceneGraph) -> dict[str, tuple]:
    """A hashable key of `graph` read at each resolution (`ive.perception.project`), memoised."""
    views = _VIEWS.get(graph)
    if views is None:
        if len(_VIEWS) > 100_000:
            _VIEWS.clear()
        views = _VIEWS[graph] = {r: (graph.nodes, edges) for r, edges in projections(graph).items()}
    return views


_VIEWS: dict[SceneGraph, dict[str, tuple]] = {}


class _Seen:
    """What counts as already seen, at every resolution of the agent's graphs: memory's graphs read at
    that resolution (`ive.perception.project`), or only the current graph's without memory."""

    def __init__(self, memory: Memory | None, current: SceneGraph, projected: Mapping[str, set[tuple]]) -> None:
        self.memory = memory if memory is not None and len(memory) else None
        self.current = current
        self.projected = projected
        self._cache: dict[SceneGraph, int] = {}

    def new_resolutions(self, graph: SceneGraph, plan_states: Sequence[SceneGraph]) -> int:
        """At how many resolutions `graph` is new: in neither memory nor earlier in the plan."""
        count = 0
        earlier = [_views(s) for s in plan_states]
        for resolution, view in _views(graph).items():
            if view not in self.projected.get(resolution, ()) and all(e[resolution] != view for e in earlier):
                count += 1
        return count

    def distance(self, graph: SceneGraph) -> float:
        if graph not in self._cache:
            if self.memory is None:
                from ive.scene.distance import edit_distance

                self._cache[graph] = edit_distance(graph, self.current)
            else:
                self._cache[graph] = int(self.memory.distances(graph).min())
        return float(min(self._cache[graph], 5))


# --- the verifier ----------------------------------------------------------------------------


class SymbolicVerifier:
    """Verifier by physical rules and the empirical outcomes of similar transitions.

    Rejects a plan when its first skill cannot be planned by the action tools in the current view
    (`feasible`: no free place point, target out of reach, object covered), or when, imagining it
    skill by skill: an object is not the topmost of its stack
    (suction only picks the topmost exposed surface); a stack would exceed `max_stack`; the same
    skill kind onto the same target failed at least `min_evidence` times at a rate above
    `max_failure_rate`. Recommends decluttering when at least half of the last h transitions failed
    (`declutter_after` of them at least).
    """

    name = "symbolic"

    def __init__(
        self,
        effects: SkillEffectModel,
        max_stack: int = MAX_STACK_HEIGHT,
        max_failure_rate: float = 0.6,
        min_evidence: int = 2,
        declutter_after: int = 3,
        workspace: Workspace = DEFAULT_WORKSPACE,
        feasible: Feasibility | None = None,
    ) -> None:
        self.effects = effects
        self.feasible = feasible
        self.max_stack = max_stack
        self.max_failure_rate = max_failure_rate
        self.min_evidence = min_evidence
        self.declutter_after = declutter_after
        self.workspace = workspace

    def verify(self, context: VerifierContext) -> Verdict:
        failures = sum(1 for t in context.transitions if t.outcome != "ok")
        if failures >= max(self.declutter_after, (len(context.transitions) + 1) // 2) and context.transitions:
            reason = f"{failures} of the last {len(context.transitions)} transitions failed"
            return Verdict(False, reason, declutter=True)
        if not context.proposal.skills:
            return Verdict(False, "the plan has no skills")
        first = context.proposal.skills[0]
        if self.feasible is not None and (why := self.feasible(first, context.observation)):
            return Verdict(False, f"skill 1 {first}: the action tools cannot carry it out here ({why})")
        state = Imagined.from_observation(context.current, context.observation, self.workspace)
        for index, skill in enumerate(context.proposal.skills, start=1):
            problem = self._problem(state.graph, skill)
            if problem:
                return Verdict(False, f"skill {index} {skill}: {problem}")
            state = self.effects.predict(state, skill)
        return Verdict(True)

    def _problem(self, graph: SceneGraph, skill: Skill) -> str:
        if skill.obj not in graph.nodes:
            return f"{skill.obj} is not in the scene"
        if not is_topmost(graph, skill.obj):
            return f"{above(graph, skill.obj)} is stacked on {skill.obj}; only the topmost object can be picked"
        if isinstance(self.effects.tools.effect(skill), OnTop) and skill.target is not None:
            if skill.target == skill.obj or top_of_stack(graph, skill.target) == skill.obj:
                return "cannot stack an object on itself"
            if stack_height(graph, skill.target) + 1 > self.max_stack:
                return f"the stack under {skill.target} would exceed {self.max_stack} objects"
        ok, total = self.effects.attempts(skill, graph)
        if total >= self.min_evidence and (total - ok) / total > self.max_failure_rate:
            kind = self.effects.tools.kind(skill)
            return f"{kind} onto {skill.target or 'free space'} failed {total - ok} of {total} times"
        return ""

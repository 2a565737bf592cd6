"""The embedded default: an offline symbolic reasoner ("symbolic imagination") that needs no model.

It implements the three core modules of the paper without a VLM, so that `ive explore` explores
well out of the box and researchers have a model-free baseline to cite:

- `PerceptionDescriber`: the scene graph from segmentation + depth (`ive.perception`), the agent's
  own Stacked On / Near, never the simulator's evaluation oracle.
- `SymbolicExplorer`: imagines the graphs reachable by at most N skills with `SkillEffectModel`
  (rules for what each skill does, corrected by the transitions seen so far) and proposes the plan
  whose imagined graphs are most novel by edit distance to memory, ties broken by predicted success.
- `SymbolicVerifier`: physical rules (only the topmost object can be picked, stack height limit,
  no stacking on tops that keep failing) plus the empirical failure rate of the same skill from
  similar graphs in memory; recommends decluttering when recent transitions keep failing.

It sees only what the agent sees (observations, its own graphs, its memory); nothing of `ive.sim`.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ive.agent.types import ExplorerContext, Proposal, Verdict, VerifierContext
from ive.perception import RELATION_OFFSET, Perception, perceive
from ive.perception.relations import NEAR_GAP, relations_from
from ive.scene.graph import NEAR, STACKED_ON, Relation, SceneGraph
from ive.scene.memory import Memory
from ive.scene.stacks import above, below, is_topmost, stack_height, top_of_stack
from ive.tools import DEFAULT_TOOLS, DIRECTIONS, AtPoint, Beside, InPlace, Offset, OnTop, Skill, SkillOutcome, ToolBox
from ive.world import DEFAULT_WORKSPACE, Observation, Workspace

MAX_STACK_HEIGHT = 3
"""Most objects the verifier lets stand in one stack."""


class PerceptionDescriber:
    """Scene Describer from perception: Stacked On / Near measured in the top RGB-D view."""

    def __init__(self, objects: Sequence[str], workspace: Workspace = DEFAULT_WORKSPACE) -> None:
        self.objects = tuple(objects)
        self.workspace = workspace

    def describe(self, observation: Observation) -> SceneGraph:
        return relations_from(perceive(observation, self.workspace), self.objects)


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
    target, and it is Near whatever ends within `NEAR_GAP` of it; `AtPoint` (a grid cell) puts it
    there and `Offset` that far from where it was, on the table; `Cleared` (arrange) puts it alone;
    `InPlace` (a turn) changes nothing it can predict.
    Corrections: a (graph, skill) pair seen before predicts the graph it most often led to; whether
    a direction skill leaves the pair Near is the majority of what was observed for that pair.
    Success is the Laplace-smoothed rate of the same skill kind on the same target.
    """

    tools: ToolBox = DEFAULT_TOOLS
    seen: dict[tuple[SceneGraph, str], Counter[SceneGraph]] = field(default_factory=lambda: defaultdict(Counter))
    near_counts: dict[tuple[str, str, str], list[int]] = field(default_factory=lambda: defaultdict(lambda: [0, 0]))
    success_counts: dict[tuple[str, str | None], list[int]] = field(default_factory=lambda: defaultdict(lambda: [0, 0]))

    def observe(self, before: SceneGraph, skill: Skill, after: SceneGraph, succeeded: bool) -> None:
        """Learn from one executed skill."""
        self.seen[(before, str(skill))][after] += 1
        counts = self.success_counts[(self.tools.kind(skill), skill.target)]
        counts[0] += int(succeeded)
        counts[1] += 1
        effect = self.tools.effect(skill)
        if isinstance(effect, Beside) and succeeded:
            near = self.near_counts[(skill.obj, effect.direction, effect.target)]
            relation = after.relation_between(skill.obj, effect.target)
            near[0] += int(relation is not None and relation.relation == NEAR)
            near[1] += 1

    def success_rate(self, skill: Skill) -> float:
        ok, total = self.attempts(skill)
        return (ok + 1) / (total + 2)

    def attempts(self, skill: Skill) -> tuple[int, int]:
        ok, total = self.success_counts.get((self.tools.kind(skill), skill.target), (0, 0))
        return ok, total

    def predict(self, state: Imagined, skill: Skill) -> Imagined:
        """The imagined scene after `skill` (unchanged if the object cannot be picked or stays in place)."""
        graph = state.graph
        effect = self.tools.effect(skill)
        if skill.obj not in graph.nodes or not is_topmost(graph, skill.obj) or isinstance(effect, InPlace):
            return state
        learned = self.seen.get((graph, str(skill)))
        centre = self._new_centre(state, skill.obj, effect)
        centres = dict(state.centres)
        if centre is not None:
            centres[skill.obj] = centre
        else:
            centres.pop(skill.obj, None)
        if learned:
            return replace(state, graph=learned.most_common(1)[0][0], centres=centres)
        lifted = replace(
            state, graph=graph.with_edges(e for e in graph.edges if skill.obj not in (e.subject, e.object))
        )
        edges = list(lifted.graph.edges) + self._new_edges(lifted, skill.obj, effect, centres)
        return replace(state, graph=graph.with_edges(edges), centres=centres)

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
        if isinstance(effect, OnTop):
            return [Relation(moved, STACKED_ON, top_of_stack(state.graph, effect.target))]
        if isinstance(effect, Beside):
            votes = self.near_counts.get((moved, effect.direction, effect.target))
            if votes and votes[1]:
                near_target = votes[0] * 2 >= votes[1]
                others = [n for n in self._near_by_geometry(state, moved, centres) if n != effect.target]
                return [Relation(moved, NEAR, n) for n in others + ([effect.target] if near_target else [])]
        return [Relation(moved, NEAR, n) for n in self._near_by_geometry(state, moved, centres)]

    @staticmethod
    def _near_by_geometry(state: Imagined, moved: str, centres: Mapping[str, tuple[float, float]]) -> list[str]:
        if moved not in centres:
            return []
        mx, my = centres[moved]
        mr = state.radii.get(moved, 0.05)
        near = []
        for other, (ox, oy) in centres.items():
            if other == moved or below(state.graph, other) is not None:
                continue  # only objects standing on the table end up beside the moved one
            gap = max(abs(mx - ox), abs(my - oy)) - mr - state.radii.get(other, 0.05)
            if gap < NEAR_GAP:
                near.append(other)
        return near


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

    @property
    def score(self) -> tuple[float, float]:
        return (round(self.novelty, 9), self.success)


class SymbolicExplorer:
    """Explorer by symbolic imagination: beam search over imagined graphs, scored by novelty.

    It imagines plans of up to `lookahead` skills (at most N = `max_skills`) with the effect model
    and proposes the most novel one. A plan's novelty counts the imagined graphs along it that are
    new (in neither memory nor earlier in the plan), the i-th weighted by `discount`**i since later
    imagined graphs are less certain, plus a small bonus for each one's edit distance to its nearest
    stored graph; ties are broken by the predicted chance that every skill succeeds. First skills
    the Verifier rejected earlier in the step are not proposed again. Without memory (the
    ablation), only the current graph counts as seen.

    The default lookahead is 1 (replan after every skill from a fresh observation), which explored
    better and faster than imagining further ahead (BENCHMARKS.md, design measurements).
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
    ) -> None:
        self.objects = tuple(objects)
        self.effects = effects
        self.memory = memory
        self.tools = tools
        self.max_skills = max_skills
        self.lookahead = lookahead
        self.beam_width = beam_width
        self.workspace = workspace
        self.discount = discount
        self.rng = np.random.default_rng(seed)

    def reseed(self, seed: Sequence[int] | int) -> None:
        """Make the next proposal reproducible (the loop reseeds per interaction for resumes)."""
        self.rng = np.random.default_rng(seed)

    def propose(self, context: ExplorerContext) -> Proposal:
        start = Imagined.from_observation(context.current, context.observation, self.workspace)
        rejected = {tuple(str(s) for s in f.proposal.skills[:1]) for f in context.feedback}
        plan = self._search(start, rejected)
        if plan is None:
            return Proposal(None, (), "no skill can change the scene", ("nothing to propose",))
        reasoning = (
            f"imagined {len(plan.skills)} skill(s) reaching {plan.novelty:.2f} new graph(s) "
            f"with predicted success {plan.success:.2f}"
        )
        return Proposal(plan.states[-1], plan.skills, reasoning)

    def _search(self, start: Imagined, rejected: set[tuple[str, ...]]) -> _Plan | None:
        seen = self._seen_graphs(start.graph)
        beam: list[tuple[_Plan, Imagined]] = [(_Plan((), (start.graph,), 0.0, 1.0), start)]
        best: _Plan | None = None
        for depth in range(min(self.lookahead, self.max_skills)):
            expanded: list[tuple[_Plan, Imagined]] = []
            for plan, state in beam:
                for skill in candidate_skills(state.graph, self.tools, self.rng):
                    if depth == 0 and (str(skill),) in rejected:
                        continue
                    child = self._extend(plan, state, skill, seen)
                    if child is not None:
                        expanded.append(child)
            if not expanded:
                break
            order = self.rng.permutation(len(expanded))  # random tie-breaking among equal scores
            expanded = sorted((expanded[i] for i in order), key=lambda item: item[0].score, reverse=True)
            beam = expanded[: self.beam_width]
            if best is None or beam[0][0].score > best.score:
                best = beam[0][0]
        return best

    def _extend(self, plan: _Plan, state: Imagined, skill: Skill, seen: _Seen) -> tuple[_Plan, Imagined] | None:
        after = self.effects.predict(state, skill)
        if after.graph == state.graph:
            return None
        success = plan.success * self.effects.success_rate(skill)
        new = after.graph not in plan.states and not seen.contains(after.graph)
        weight = self.discount ** len(plan.skills)
        novelty = plan.novelty + weight * ((1.0 if new else 0.0) + 0.01 * seen.distance(after.graph))
        child = _Plan(plan.skills + (skill,), plan.states + (after.graph,), novelty, success)
        return child, after

    def _seen_graphs(self, current: SceneGraph) -> _Seen:
        return _Seen(self.memory, current)


class _Seen:
    """What counts as already seen: memory, or only the current graph without it."""

    def __init__(self, memory: Memory | None, current: SceneGraph) -> None:
        self.memory = memory if memory is not None and len(memory) else None
        self.current = current
        self._cache: dict[SceneGraph, int] = {}

    def contains(self, graph: SceneGraph) -> bool:
        if self.memory is None:
            return graph == self.current
        return graph in self.memory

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
        ok, total = self.effects.attempts(skill)
        if total >= self.min_evidence and (total - ok) / total > self.max_failure_rate:
            kind = self.effects.tools.kind(skill)
            return f"{kind} onto {skill.target or 'free space'} failed {total - ok} of {total} times"
        return ""

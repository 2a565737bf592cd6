"""The IVE loop (paper, Figure 3): describe, retrieve, imagine, verify, execute, remember.

One `cycle` describes the scene, retrieves similar graphs from memory (edit distance < tau), asks
the Explorer for a desired graph and at most N skills, has the Verifier judge them against the last
h transitions (replanning with its reason on NO, a bounded number of times), and executes the
skills one by one with the action tools. Each executed skill is one *interaction*: it is learned
from (memory, effect model) and handed to `on_interaction`, where the run store records it with the
evaluation graph the loop itself never sees.

Ablations are configurations of this loop, never copies: `use_memory=False` retrieves nothing and
learns no corrections; `use_verifier=False` executes the first proposal unverified. The loop knows
nothing of simulators, model backends or how runs are stored.
"""

from __future__ import annotations

import itertools
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ive.agent.types import (
    Describer,
    Explorer,
    ExplorerContext,
    Feedback,
    LearnsFromSkills,
    ModelCall,
    ModuleFailed,
    Proposal,
    RecordsCalls,
    Transition,
    Verdict,
    Verifier,
    VerifierContext,
    check_is_explorer,
)
from ive.perception import perceive
from ive.scene.graph import SceneGraph
from ive.scene.memory import Memory, Retrieved
from ive.scene.stacks import below, is_topmost, stack_height
from ive.tools import ActionTools, Skill, SkillOutcome, ToolBox
from ive.world import Observation, Robot


@dataclass(frozen=True)
class LoopConfig:
    """The loop's knobs, with the defaults `ive explore` uses.

    Attributes:
        max_skills: N, the most skills one proposal may hold.
        history: h, how many recent transitions the Verifier sees.
        tau: retrieval threshold: graphs with edit distance < tau are shown to the Explorer.
        retrieve_limit: at most this many retrieved graphs are shown (nearest first).
        max_replans: how many times the Explorer may replan after a NO before the fallback.
        use_memory: False for the w/o-memory ablation.
        use_verifier: False for the w/o-verifier ablation.
        stop_on_failure: drop the rest of a plan once one of its skills fails: the later skills were
            imagined from a scene that did not come about.
    """

    max_skills: int = 3
    history: int = 5
    tau: float = 3.0
    retrieve_limit: int = 10
    max_replans: int = 2
    use_memory: bool = True
    use_verifier: bool = True
    stop_on_failure: bool = True

    def __post_init__(self) -> None:
        for name in ("max_skills", "history", "retrieve_limit"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.max_replans < 0:
            raise ValueError(f"max_replans must be non-negative, got {self.max_replans}")
        if self.tau <= 0:
            raise ValueError(f"tau must be positive, got {self.tau}")


@dataclass(frozen=True)
class Attempt:
    """One proposal of a cycle and what the Verifier said of it (or why there was none)."""

    proposal: Proposal | None
    verdict: Verdict | None = None
    error: str = ""

    def to_dict(self) -> dict[str, Any]:
        proposal = self.proposal
        return {
            "desired_graph": proposal.desired.to_text() if proposal and proposal.desired else None,
            "skills": [str(s) for s in proposal.skills] if proposal else [],
            "reasoning": proposal.reasoning if proposal else "",
            "problems": list(proposal.problems) if proposal else [],
            "verdict": None
            if self.verdict is None
            else {
                "approved": self.verdict.approved,
                "reason": self.verdict.reason,
                "suggestion": self.verdict.suggestion,
                "declutter": self.verdict.declutter,
            },
            "error": self.error,
        }


@dataclass(frozen=True)
class CyclePlan:
    """What a cycle decided to execute, and how it got there.

    `source` is ``"approved"``, ``"unverified"`` (no verifier), ``"declutter"``,
    ``"fallback:arrange"`` (every plan rejected) or ``"failed:arrange"`` (no usable plan at all: the
    modules' failures are recorded in `attempts`, and the robot arranges one object so the run goes on).
    """

    current: SceneGraph
    retrieved: tuple[Retrieved, ...]
    attempts: tuple[Attempt, ...]
    skills: tuple[Skill, ...]
    source: str
    calls: tuple[ModelCall, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "retrieved": [{"graph": r.graph.to_text(), "distance": r.distance} for r in self.retrieved],
            "attempts": [a.to_dict() for a in self.attempts],
            "executed": [str(s) for s in self.skills],
            "source": self.source,
        }


@dataclass(frozen=True, eq=False)
class Interaction:
    """One executed skill: the graphs before and after it, its outcome and the new observation."""

    index: int
    skill: Skill
    before: SceneGraph
    after: SceneGraph
    outcome: SkillOutcome
    observation: Observation
    calls: tuple[ModelCall, ...] = ()


class Timings:
    """Seconds spent per phase of the loop (plan, execute, describe, learn), for the benchmarks."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def measure(self, phase: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] = self.seconds.get(phase, 0.0) + time.perf_counter() - start


@dataclass
class _History:
    """Short-term context: recent transitions for the Verifier, recent plans for the Explorer."""

    transitions: deque[Transition]
    actions: deque[tuple[Skill, ...]]


class ExplorationLoop:
    """The imagine-verify-execute loop over one robot, with interchangeable modules.

    Use `cycle(budget)` repeatedly; each call executes at most `budget` skills and reports each to
    `on_interaction`. `learn` feeds a past interaction back (what `--resume` uses to rebuild state).
    """

    def __init__(
        self,
        robot: Robot,
        describer: Describer,
        explorer: Explorer,
        verifier: Verifier | None,
        tools: ActionTools,
        memory: Memory,
        config: LoopConfig = LoopConfig(),
        effects: LearnsFromSkills | None = None,
        seed: int = 0,
    ) -> None:
        check_is_explorer(explorer)
        self.robot = robot
        self.describer = describer
        self.explorer = explorer
        self.verifier = verifier if config.use_verifier else None
        self.tools = tools
        self.memory = memory
        self.config = config
        self.effects = effects
        self.seed = seed
        self.history = _History(deque(maxlen=config.history), deque(maxlen=config.history))
        self._current: SceneGraph | None = None
        self._observation: Observation | None = None
        self._calls: list[ModelCall] = []
        self.timings = Timings()

    # --- one cycle -------------------------------------------------------------------------------

    def cycle(self, budget: int, on_interaction: Callable[[Interaction, CyclePlan], None], step: int = 0) -> CyclePlan:
        """Plan once and execute up to `budget` skills; `step` numbers the first interaction.

        The tools' random choices (arrange's drop point) are reseeded from `(seed, step)`, as the
        explorer is in `plan`, so a resumed run repeats them.
        """
        self.tools.rng = np.random.default_rng([self.seed, step, 2])
        observation, current = self.observe()
        with self.timings.measure("plan"):
            plan = self.plan(observation, current, step)
        before = current
        for index, skill in enumerate(plan.skills[:budget]):
            with self.timings.measure("execute"):
                outcome = self.tools.execute(skill)
                observation = self.robot.observe()
            with self.timings.measure("describe"):
                after = self._describe(observation, fallback=before)
            with self.timings.measure("learn"):
                self.learn(before, skill, after, outcome.succeeded, outcome.message)
            calls = tuple(self._take_calls())
            on_interaction(Interaction(step + index, skill, before, after, outcome, observation, calls), plan)
            before = after
            if not outcome.succeeded and self.config.stop_on_failure:
                break
        self._observation, self._current = observation, before
        return plan

    def observe(self) -> tuple[Observation, SceneGraph]:
        """The current observation and its scene graph (described once, then carried over)."""
        if self._observation is None or self._current is None:
            self._observation = self.robot.observe()
            self._current = self._describe(self._observation, fallback=None)
        return self._observation, self._current

    def forget_scene(self) -> None:
        """Drop the carried-over scene (after the world was reset or restored from outside)."""
        self._observation = None
        self._current = None

    def carry_scene(self, graph: SceneGraph, observation: Observation | None = None) -> None:
        """Carry `graph` into the next cycle as the current scene (a resumed run's last graph), with the
        robot's view now unless `observation` is given; nothing is described again."""
        self._observation = observation if observation is not None else self.robot.observe()
        self._current = graph

    def describe(self, observation: Observation, fallback: SceneGraph | None) -> SceneGraph:
        """The describer's graph of `observation`; `fallback` (or an empty graph) when it fails. Its model
        calls wait for `take_calls`."""
        return self._describe(observation, fallback)

    def take_calls(self) -> list[ModelCall]:
        """The model calls made since the last take (the describer's and the cycle's), handed over once."""
        return self._take_calls()

    def plan(self, observation: Observation, current: SceneGraph, step: int = 0) -> CyclePlan:
        """Retrieve, propose, verify and replan: decide which skills this cycle executes."""
        self.explorer.reseed([self.seed, step])
        retrieved = self._retrieve(current)
        attempts: list[Attempt] = []
        feedback: list[Feedback] = []
        for _ in range(self.config.max_replans + 1):
            attempt = self._attempt(observation, current, retrieved, feedback)
            attempts.append(attempt)
            if attempt.proposal is None or not attempt.proposal.skills:
                continue
            if attempt.verdict is None:
                return self._plan(current, retrieved, attempts, attempt.proposal.skills, "unverified")
            if attempt.verdict.approved:
                return self._plan(current, retrieved, attempts, attempt.proposal.skills, "approved")
            if attempt.verdict.declutter:
                return self._plan(current, retrieved, attempts, self._declutter(current, step), "declutter")
            feedback.append(Feedback(attempt.proposal, attempt.verdict))
        source = "fallback:arrange" if feedback else "failed:arrange"
        return self._plan(current, retrieved, attempts, self._fallback(current, step), source)

    def _attempt(
        self, observation: Observation, current: SceneGraph, retrieved: Sequence[Retrieved], feedback: list[Feedback]
    ) -> Attempt:
        context = ExplorerContext(
            current=current,
            observation=observation,
            retrieved=tuple((r.graph, float(r.distance)) for r in retrieved),
            action_history=tuple(self.history.actions),
            feedback=tuple(feedback),
        )
        try:
            proposal = self.explorer.propose(context)
        except ModuleFailed as failure:
            self._collect(failure.calls)
            return Attempt(None, error=str(failure))
        self._collect_from(self.explorer)
        proposal = replace(proposal, skills=proposal.skills[: self.config.max_skills])
        if self.verifier is None or not proposal.skills:
            return Attempt(proposal, error="" if proposal.skills else "the proposal has no usable skills")
        try:
            verdict = self.verifier.verify(
                VerifierContext(current, observation, proposal, tuple(self.history.transitions))
            )
        except ModuleFailed as failure:
            self._collect(failure.calls)
            verdict = Verdict(False, f"verifier failed: {failure}")
        else:
            self._collect_from(self.verifier)
        return Attempt(proposal, verdict)

    def _plan(self, current, retrieved, attempts, skills, source) -> CyclePlan:
        self.history.actions.append(tuple(skills))
        return CyclePlan(current, tuple(retrieved), tuple(attempts), tuple(skills), source, tuple(self._take_calls()))

    def _retrieve(self, current: SceneGraph) -> tuple[Retrieved, ...]:
        if not self.config.use_memory:
            return ()
        return tuple(self.memory.retrieve(current, self.config.tau, limit=self.config.retrieve_limit))

    def _declutter(self, current: SceneGraph, step: int) -> tuple[Skill, ...]:
        skills = declutter_skills(current, self.config.max_skills, self.tools.tools, self._plannable)
        return skills or self._fallback(current, step)

    def _fallback(self, current: SceneGraph, step: int) -> tuple[Skill, ...]:
        """Every plan was rejected: clear away one topmost object (chosen reproducibly) with the tool
        box's clearing skill (the arranger's), preferring those the tools can plan here (an object the
        graph shows free may still be hidden under another); nothing when the box has no such tool."""
        movable = [n for n in current.nodes if is_topmost(current, n)] or list(current.nodes)
        clearing = {n: skill for n in movable if (skill := self.tools.tools.clearing_skill(n, current.nodes))}
        if not clearing:
            return ()
        choices = [n for n, skill in clearing.items() if self._plannable(skill)] or list(clearing)
        rng = np.random.default_rng([self.seed, step, 1])
        return (clearing[choices[int(rng.integers(len(choices)))]],)

    def _plannable(self, skill: Skill) -> bool:
        """Whether the action tools can plan `skill` in the current view (a dry run: nothing moves)."""
        observation = self._observation or self.robot.observe()
        return not isinstance(self.tools.plan(skill, perceive(observation, self.tools.workspace)), SkillOutcome)

    # --- learning ------------------------------------------------------------------------------

    def learn(self, before: SceneGraph, skill: Skill, after: SceneGraph, succeeded: bool, message: str) -> None:
        """Remember one executed skill: memory, the effect model, the Verifier's history."""
        outcome = "ok" if succeeded else f"failed: {message}"
        self.memory.add(after)
        self.memory.add_transition(before, (str(skill),), after, outcome)
        if self.effects is not None and self.config.use_memory:
            self.effects.observe(before, skill, after, succeeded)
        self.history.transitions.append(Transition(before, (skill,), after, outcome))

    def remember_start(self, graph: SceneGraph) -> None:
        """Record the first graph of an episode as visited."""
        self.memory.add(graph)

    # --- modules that fail or call models ---------------------------------------------------------

    def _describe(self, observation: Observation, fallback: SceneGraph | None) -> SceneGraph:
        try:
            graph = self.describer.describe(observation)
        except ModuleFailed as failure:
            self._collect(failure.calls)
            graph = fallback if fallback is not None else SceneGraph(self.robot.objects)
        else:
            self._collect_from(self.describer)
        return graph

    def _collect_from(self, module: object) -> None:
        if isinstance(module, RecordsCalls):
            self._collect(module.last_calls)

    def _collect(self, calls: Sequence[ModelCall]) -> None:
        self._calls.extend(calls)

    def _take_calls(self) -> list[ModelCall]:
        calls, self._calls = self._calls, []
        return calls


def declutter_skills(
    graph: SceneGraph, limit: int, tools: ToolBox, feasible: Callable[[Skill], bool] = lambda skill: True
) -> tuple[Skill, ...]:
    """Decluttering mode: clear away the topmost objects of the tallest stacks, then of the most crowded
    ones, at most `limit` skills, each the tool box's clearing skill (none when it has no such tool)
    that `feasible` lets through."""
    crowd = Counter(itertools.chain.from_iterable((e.subject, e.object) for e in graph.edges))
    stacked = [n for n in graph.nodes if below(graph, n) is not None and is_topmost(graph, n)]
    stacked.sort(key=lambda n: -stack_height(graph, n))
    crowded = [n for n, _ in crowd.most_common() if n not in stacked and is_topmost(graph, n)]
    skills = (tools.clearing_skill(n, graph.nodes) for n in stacked + crowded)
    return tuple(itertools.islice((s for s in skills if s is not None and feasible(s)), limit))

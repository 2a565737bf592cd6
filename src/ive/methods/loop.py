"""The imagine-verify-execute loop as a method: its config (`LoopAgent`), how it is built, and its session.

`LoopAgent` holds every knob of the loop and its ablations (which explorer, which model, the tools,
N, h, tau, replans, memory, verifier); the random tool selector and the rule-based explorer are
explorers of the same loop. `build_loop` wires the modules a config names over a world; `LoopSession`
runs it, records every interaction and rebuilds the agent's knowledge on resume.

Resuming continues exactly as the uninterrupted run would have. The agent is fed every recorded
interaction again, in the order it first learnt them (memory, effect model, recent history); the world
is restored from the exact state saved with the last interaction (`ive.world.RestorableWorld`; a world
without one gets the recorded poses, which is close, not exact); the agent's scene is the graph it had
then (no new describe call); a cycle interrupted part-way executes the rest of its plan with the
tools' random generator as it was; the explorer, the tools and the fallback are reseeded from
`(seed, step)` anyway; and the run's model cache is cut back to the calls the store kept
(`CachedChatModel.resume_after`), so a resumed live run replays like an uninterrupted one.

A run stops (`RunError`) when a module produced nothing usable in `LoopAgent.max_failed_cycles`
cycles in a row (a model that never answers usably must not look like a run that explored), and
when a replay diverges from its recording, before the fallback's interaction is written.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ive.agent.baselines import RandomExplorer, RuleExplorer
from ive.agent.loop import CyclePlan, ExplorationLoop, Interaction, LoopConfig
from ive.agent.symbolic import (
    PerceptionDescriber,
    SkillEffectModel,
    SymbolicExplorer,
    SymbolicVerifier,
    ToolFeasibility,
)
from ive.agent.types import Explorer, ModelCall, ModuleFailed, RecordsCalls
from ive.models.accounting import ModelCallRecord
from ive.models.base import ChatModel
from ive.perception import DETAILED_RELATIONS as AGENT_RELATIONS
from ive.runs.config import AgentConfig, ConfigError, check_count, check_number, register_agent_config
from ive.runs.recorder import OnProgress, episode_seed, pick_place_key, put_world_back, robot_record
from ive.runs.store import CallRecord, CycleRecord, StepRecord
from ive.scene.graph import RelationVocabulary, SceneGraph, SceneGraphError, parse_recorded
from ive.scene.memory import Memory
from ive.tools import PAPER_TOOLS, ActionTools, Skill, SkillOutcome, ToolBox, known_tools, tool_box
from ive.world import GroundTruth, Workspace

from .registry import RunContext
from .run import RunError

logger = logging.getLogger(__name__)

EXPLORERS = ("auto", "symbolic", "vlm", "rule", "random")
"""`auto` is `vlm` when a model is configured and `symbolic` otherwise; `rule` is the rule-based
ablation; `random` the random tool selector (one uniform skill per cycle, nothing verified)."""

VLM_REPLANS = 2
SYMBOLIC_REPLANS = 10
MAX_EMPTY_CYCLES = 5
"""Consecutive cycles that execute nothing (every plan unusable) before the run stops with an error."""
MAX_FAILED_CYCLES = 3
"""`LoopAgent.max_failed_cycles`' default: consecutive cycles in which a module produced nothing usable."""
MODEL_TIMEOUT_S = 60.0
MODEL_RETRIES = 2
"""`LoopAgent.model_timeout` and `model_retries`' defaults: a server that hangs costs at most
``60 s x (1 + 2)`` per request."""
MODEL_CACHE_FILE = "model_cache.sqlite"
REPLAY_MISS = "model error: replay miss"
"""How a call's error starts when a replay had no recording for its request."""
MODULES = ("describer", "explorer", "verifier")

ExplorerFactory = Callable[[Sequence[str], ToolBox, int], Explorer]
"""Builds an Explorer of a method's own from the scene's objects, the run's tool box and its seed."""


@register_agent_config
@dataclass(frozen=True)
class LoopAgent(AgentConfig):
    """The IVE loop's knobs (defaults are `ive explore`'s).

    Attributes:
        explorer: see `EXPLORERS`.
        model: model backend spec (see `ive.models.from_spec`), or None to run offline.
        tools: the action tools the agent may use, by name (`ive.tools.known_tools`).
        max_skills: N, the most skills per proposal.
        lookahead: skills the offline symbolic explorer imagines ahead (at most N); 1 replans after
            every skill, which explored best (see `ive.agent.symbolic.SymbolicExplorer`).
        history: h, transitions the Verifier sees.
        tau: retrieval threshold on graph edit distance (graphs with distance < tau are retrieved).
        max_replans: replans after a Verifier NO before the fallback; None picks by explorer:
            `VLM_REPLANS` for a model (each replan is a model call), `SYMBOLIC_REPLANS` offline (each
            costs milliseconds, and the symbolic explorer learns which skills the tools refuse only
            from the Verifier's NO).
        use_memory: False for the w/o-memory ablation.
        use_verifier: False for the w/o-verifier ablation.
        max_failed_cycles: K: the run stops with an error naming the module, the backend and the last
            error after K cycles in a row in which a module produced nothing usable (every call of it
            failed or was unusable), instead of exploring on the fallback alone.
        model_timeout: seconds one model request may take (servers only; `--timeout`).
        model_retries: further attempts after a transient failure of a request (servers only; `--retries`).
    """

    kind: ClassVar[str] = "loop"

    explorer: str = "auto"
    model: str | None = None
    tools: tuple[str, ...] = PAPER_TOOLS
    max_skills: int = 3
    lookahead: int = 1
    history: int = 5
    tau: float = 3.0
    max_replans: int | None = None
    use_memory: bool = True
    use_verifier: bool = True
    max_failed_cycles: int = MAX_FAILED_CYCLES
    model_timeout: float = MODEL_TIMEOUT_S
    model_retries: int = MODEL_RETRIES

    def __post_init__(self) -> None:
        if self.explorer not in EXPLORERS:
            raise ConfigError(f"explorer must be one of {', '.join(EXPLORERS)}; got {self.explorer!r}")
        if self.explorer == "vlm" and self.model is None:
            raise ConfigError("--explorer vlm needs a model: pass --model (e.g. gpt-4o, replay:DIR)")
        if self.explorer == "random" and self.model is not None:
            raise ConfigError("the random tool selector uses no model; drop --model")
        if self.model is not None and (not isinstance(self.model, str) or not self.model.strip()):
            raise ConfigError(f"model must be a backend spec, got {self.model!r}")
        if not self.tools or not all(isinstance(t, str) for t in self.tools):
            raise ConfigError(f"tools must name at least one tool, got {self.tools!r}")
        for name in ("max_skills", "history", "lookahead"):
            check_count(name, getattr(self, name), 1, 100)
        if self.max_replans is not None:
            check_count("max_replans", self.max_replans, 0, 100)
        check_number("tau", self.tau, positive=True)
        check_count("max_failed_cycles", self.max_failed_cycles, 1, 1000)
        check_number("model_timeout", self.model_timeout, positive=True)
        if self.model_timeout > 3600:
            raise ConfigError(f"model_timeout must be at most 3600 s, got {self.model_timeout}")
        check_count("model_retries", self.model_retries, 0, 20)

    def check(self, given: frozenset[str] = frozenset()) -> None:
        """What is checked before a run starts and not at construction: the tools exist (unless a tool
        box is ``given``), the model spec reads (`ive.models.parse_spec`; unless ``models`` are given).
        Whether its backend can be set up on this machine is `ive.methods.run.check_models`' business."""
        unknown = [t for t in self.tools if t not in known_tools()]
        if unknown and "tools" not in given:
            raise ConfigError(f"unknown tools {', '.join(unknown)}; known: {', '.join(known_tools())}")
        if self.model is not None and "models" not in given:
            from ive.models.specs import ModelSpecError, parse_spec

            try:
                parse_spec(self.model)
            except ModelSpecError as error:
                raise ConfigError(str(error)) from None

    @property
    def models(self) -> tuple[str, ...]:
        return (self.model,) if self.model else ()

    @property
    def model_label(self) -> str | None:
        return self.model

    @property
    def resolved_explorer(self) -> str:
        """The explorer actually used: `auto` resolved by whether a model is configured."""
        if self.explorer == "auto":
            return "vlm" if self.model else "symbolic"
        return self.explorer


# --- building the agent -----------------------------------------------------------------------


def build_loop(
    agent: LoopAgent,
    world: GroundTruth,
    memory: Memory,
    seed: int = 0,
    out: Path | None = None,
    tools: ToolBox | None = None,
    models: ChatModel | Mapping[str, ChatModel] | None = None,
    explorer: ExplorerFactory | None = None,
) -> ExplorationLoop:
    """The loop `agent` describes, over `world`: which describer, explorer and verifier, and their knobs.

    `tools` replaces the tool box the config names; `models` the backend it names (one chat model for
    every module, or one per module by name: ``describer``, ``explorer``, ``verifier``); `explorer`
    builds an Explorer of your own (``explorer(objects, tool_box, seed)``) in place of the config's.
    """
    objects = world.objects
    box = tools if tools is not None else tool_box(agent.tools, world.workspace)
    actions = ActionTools(world, world.workspace, seed=seed, tools=box)
    describer = PerceptionDescriber(objects, world.workspace)
    if agent.explorer == "random":
        selector = RandomExplorer(objects, box, seed=seed)
        loop_config = LoopConfig(max_skills=1, history=agent.history, use_memory=False, use_verifier=False)
        return ExplorationLoop(world, describer, selector, None, actions, memory, loop_config, None, seed=seed)
    chosen = _models_of(agent, models, out)
    name = agent.explorer if agent.explorer != "auto" else ("vlm" if "explorer" in chosen else "symbolic")
    if name == "vlm" and "explorer" not in chosen:
        raise ConfigError("the VLM explorer needs a model: pass --model (e.g. gpt-4o, replay:DIR)")
    replans = agent.max_replans
    if replans is None:
        replans = VLM_REPLANS if name == "vlm" else SYMBOLIC_REPLANS
    loop_config = LoopConfig(
        max_skills=agent.max_skills,
        history=agent.history,
        tau=agent.tau,
        max_replans=replans,
        use_memory=agent.use_memory,
        use_verifier=agent.use_verifier,
    )
    effects = SkillEffectModel(box)
    detailed = name != "vlm"  # the offline reasoner reads the agent's finer relations; a VLM is prompted with its own
    describer, verifier, vlm_explorer = _vlm_modules(agent, chosen, objects, box, world.workspace, detailed)
    feasible = ToolFeasibility(actions.plan, world.workspace)
    if verifier is None:
        verifier = SymbolicVerifier(effects, workspace=world.workspace, feasible=feasible)
    if explorer is not None:
        chosen_explorer = explorer(objects, box, seed)
    elif name == "rule":
        chosen_explorer = RuleExplorer(objects, seed=seed, tools=box)
    elif name == "vlm":
        chosen_explorer = vlm_explorer
    else:
        chosen_explorer = SymbolicExplorer(
            objects,
            effects,
            memory if agent.use_memory else None,
            box,
            max_skills=agent.max_skills,
            lookahead=agent.lookahead,
            seed=seed,
            workspace=world.workspace,
            feasible=feasible,
        )
    return ExplorationLoop(world, describer, chosen_explorer, verifier, actions, memory, loop_config, effects, seed)


def _models_of(
    agent: LoopAgent, models: ChatModel | Mapping[str, ChatModel] | None, out: Path | None
) -> dict[str, ChatModel]:
    """The chat model of each VLM module: the ones passed in, else the config's backend (recorded)."""
    if models is not None:
        if isinstance(models, Mapping):
            unknown = sorted(set(models) - {"describer", "explorer", "verifier"})
            if unknown:
                raise ConfigError(f"models are given per module (describer, explorer, verifier), not {unknown}")
            return dict(models)
        return {"describer": models, "explorer": models, "verifier": models}
    if agent.model is None:
        return {}
    model = open_model(agent.model, out, timeout=agent.model_timeout, retries=agent.model_retries)
    return {"describer": model, "explorer": model, "verifier": model}


def _vlm_modules(
    agent: LoopAgent, models: Mapping[str, ChatModel], objects, box: ToolBox, workspace: Workspace, detailed: bool
):
    """The VLM describer, verifier and explorer over `models`: the perception describer (`detailed` or
    not) where no model describes, None for a module without a model."""
    describer = PerceptionDescriber(objects, workspace, detailed=detailed)
    if not models:
        return describer, None, None
    from ive.agent import VLMDescriber, VLMExplorer, VLMVerifier
    from ive.agent.grammar import describer_grammar, explorer_grammar, verifier_grammar
    from ive.models import accepts_grammar
    from ive.sim import grid_overlay

    if "describer" in models:
        grammar = describer_grammar(objects) if accepts_grammar(models["describer"]) else None
        describer = VLMDescriber(models["describer"], objects, grammar=grammar)
    verifier = None
    if "verifier" in models:
        grammar = verifier_grammar() if accepts_grammar(models["verifier"]) else None
        verifier = VLMVerifier(models["verifier"], objects, box, history=agent.history, grammar=grammar)
    explorer = None
    if "explorer" in models:
        model = models["explorer"]
        grammar = explorer_grammar(objects, tools=box, max_skills=agent.max_skills) if accepts_grammar(model) else None

        def grid(observation):
            return grid_overlay(observation.top, workspace)

        explorer = VLMExplorer(model, objects, box, agent.max_skills, grid_renderer=grid, grammar=grammar)
    return describer, verifier, explorer


def open_model(spec: str, out: Path | None, *, timeout: float | None = None, retries: int | None = None) -> ChatModel:
    """The model backend of `spec` (with a request `timeout` and `retries` where the backend takes them);
    live backends record every call into the run's cache."""
    from ive.models import CachedChatModel, from_spec, parse_spec
    from ive.models.specs import connection_options

    parsed = parse_spec(spec)
    model = from_spec(parsed, **connection_options(parsed, timeout=timeout, retries=retries))
    if parsed.kind == "replay" or out is None:
        return model
    return CachedChatModel(model, out / MODEL_CACHE_FILE, mode="record")


# --- the session ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Unfinished:
    """A cycle the interrupted process left part-way: its number, the skills of its plan still to execute
    (from interaction `step` on), its record, and the tools' random generator state after its last
    interaction."""

    cycle: int
    step: int
    skills: tuple[Skill, ...]
    record: dict[str, Any]
    tools_rng: dict[str, Any]


class _Diverged(Exception):
    """A replay asked for a request its recording lacks; raised before the interaction is recorded.

    `calls` are the interaction's calls (with no step: it is not recorded), `plan` its cycle's record.
    """

    def __init__(self, message: str, calls: Sequence[CallRecord], plan: dict[str, Any] | None) -> None:
        super().__init__(message)
        self.calls = tuple(replace(c, step=None) for c in calls)
        self.plan = plan


class LoopSession:
    """One process's share of a run of the IVE loop (or an ablation, or the random tool selector).

    `explorer` builds an Explorer of a method's own in place of the one the config names (see
    `build_loop`): a method that is the loop with a new explorer is ``lambda context:
    LoopSession(context, explorer=MyExplorer)``.
    """

    def __init__(self, context: RunContext, explorer: ExplorerFactory | None = None) -> None:
        self.context = context
        self.config = context.config
        self.agent: LoopAgent = context.config.agent  # type: ignore[assignment]
        self.store = context.store
        self.world = context.world
        self.recorder = context.recorder
        self.memory = Memory(relations=AGENT_RELATIONS)  # every vocabulary a describer of the loop writes
        models = context.models
        self._opened: ChatModel | None = None
        if models is None and self.agent.model is not None:
            agent = self.agent
            self._opened = open_model(
                agent.model, context.out, timeout=agent.model_timeout, retries=agent.model_retries
            )
            models = self._opened
        self.backend = self.agent.model or _models_label(models)
        """How the stop message names the model backend (the config's spec, or the names of models passed in)."""
        self.loop = build_loop(
            self.agent, self.world, self.memory, self.config.seed, context.out, context.tools, models, explorer
        )
        self.exact_resume = True
        """False once a resume could not continue exactly (a world that saves no state, an old store)."""
        self._unfinished: _Unfinished | None = None
        self._vocabulary: RelationVocabulary | None = None
        self._failed_cycles = 0
        self._empty_cycles = 0

    def __enter__(self) -> LoopSession:
        return self

    def __exit__(self, *exc: object) -> None:
        close = getattr(self._opened, "close", None)
        if callable(close):
            close()

    # --- resuming ----------------------------------------------------------------------------

    def restore(self) -> None:
        """Rebuild the agent's knowledge from the store, put the world (and the agent's view of it) back
        exactly where the last interaction left them, and find the cycle it left part-way, if any."""
        steps = list(self.store.steps())
        cycles = list(self.store.cycles())
        self._vocabulary = self._describer_vocabulary()
        self._relearn(steps)
        for cycle in cycles[-self.agent.history :]:
            self.loop.history.actions.append(self._skills(cycle.record.get("executed", []), cycle.first_step))
        self._cut_model_cache()
        done = len(steps)
        if not done or done % self.config.episode_length == 0:
            self._count_cycles(cycles, ())
            return  # the next cycle begins a new episode from its seeded layout
        last = steps[-1]
        snapshot = self.store.snapshot()
        if snapshot is not None and snapshot.step != last.step:
            snapshot = None
        episode = (done - 1) // self.config.episode_length
        if not put_world_back(self.world, self.config.seed, episode, last.poses, snapshot and snapshot.world):
            self._inexact(done, "from the recorded poses: no exact state of the world was saved")
        if last.agent_graph:  # the graph the agent carried into its next cycle, and the view of the world now
            self.loop._current = self._graph(last.agent_graph)
            self.loop._observation = self.world.observe()
        else:
            self.loop.forget_scene()
        self._unfinished = self._unfinished_cycle(cycles, steps, snapshot.agent if snapshot is not None else None)
        self._count_cycles(cycles, (self._unfinished.cycle,) if self._unfinished is not None else ())

    def _inexact(self, step: int, why: str) -> None:
        """Say (a warning, and the store's meta ``inexact_resumes``) that this resume is not exact, and why."""
        self.exact_resume = False
        logger.warning(
            "resuming %s at interaction %d %s; the run goes on, but not as it would have", self.context.out, step, why
        )
        earlier = self.store.get_meta("inexact_resumes", [])
        self.store.set_meta("inexact_resumes", [*earlier, {"step": step, "why": why}])

    def _relearn(self, steps: Sequence[StepRecord]) -> None:
        """Feed the recorded interactions to the agent in the order it learnt them: each episode's first
        graph just before that episode's first interaction."""
        starts = {e.episode: e for e in self.store.episodes()}
        started: set[int] = set()
        for step in steps:
            if step.episode not in started:
                started.add(step.episode)
                episode = starts.get(step.episode)
                if episode is not None and episode.agent_graph:
                    self.loop.remember_start(self._graph(episode.agent_graph))
            skill = self._skills([step.skill], step.step)[0]
            before = self._graph(step.agent_before)
            after = self._graph(step.agent_graph)
            self.loop.learn(before, skill, after, step.succeeded, step.outcome.get("message", ""))

    def _graph(self, text: str) -> SceneGraph:
        """A recorded agent graph read back as the agent had it: in its describer's relation vocabulary (the
        very object: modules may tell vocabularies apart by identity), else in the one the text uses."""
        if self._vocabulary is not None:
            try:
                return SceneGraph.parse(text, self.world.objects, self._vocabulary)
            except SceneGraphError:
                pass
        return parse_recorded(text, self.world.objects)

    def _describer_vocabulary(self) -> RelationVocabulary | None:
        """The relation vocabulary the describer writes: its `relations`, or (for one that calls no model)
        that of a graph it describes now."""
        describer = self.loop.describer
        vocabulary = getattr(describer, "relations", None)
        if isinstance(vocabulary, RelationVocabulary):
            return vocabulary
        if isinstance(describer, RecordsCalls):
            return None  # describing would be a model call the uninterrupted run never made
        try:
            return describer.describe(self.world.observe()).relations
        except ModuleFailed:
            return None

    def _skills(self, texts: Iterable[str], step: int) -> tuple[Skill, ...]:
        """The recorded skills `texts`, read with the run's tools; RunError for one that does not read."""
        tools = self.loop.tools.tools
        skills = []
        for text in texts:
            parsed = tools.parse(text, self.world.objects)
            if not parsed.skills:
                problem = parsed.errors[0].message if parsed.errors else "no skill in it"
                raise RunError(
                    f"cannot resume: step {step}'s skill {text!r} does not read with the run's tools "
                    f"({problem}); is the plugin that registers its tool imported?"
                )
            skills.append(parsed.skills[0])
        return tuple(skills)

    def _unfinished_cycle(
        self, cycles: Sequence[CycleRecord], steps: Sequence[StepRecord], agent_state: Mapping[str, Any] | None
    ) -> _Unfinished | None:
        """The last cycle, when the process was killed before it executed all it would have: its record has
        no timings yet, its last interaction did not end the plan (a failure does) and skills within its
        budget remain."""
        last = steps[-1]
        if not cycles or cycles[-1].cycle != last.cycle or "seconds" in cycles[-1].record:
            return None
        cycle = cycles[-1]
        first = cycle.first_step
        budget = min(self.config.episode_length - first % self.config.episode_length, self.config.steps - first)
        planned = list(cycle.record.get("executed", []))[:budget]
        executed = sum(1 for s in steps if s.cycle == cycle.cycle)
        if executed >= len(planned) or (not last.succeeded and self.loop.config.stop_on_failure):
            return None
        rng = (agent_state or {}).get("tools_rng")
        if not isinstance(rng, dict):
            self._inexact(len(steps), f"with cycle {cycle.cycle} cut short: its tools' random state was not saved")
            return None
        skills = self._skills(planned[executed:], last.step + 1)
        return _Unfinished(cycle.cycle, last.step + 1, skills, cycle.record, rng)

    def _cut_model_cache(self) -> None:
        """Cut the run's own model cache back to the answered calls its store holds
        (`CachedChatModel.resume_after`): a replay of the resumed run then finds what the run used."""
        from ive.models.cache import CachedChatModel

        cache = self._opened
        if not isinstance(cache, CachedChatModel):
            return
        if cache.mode == "record" and cache.path != self.context.out / MODEL_CACHE_FILE:
            return
        answered = sum(1 for call in self.store.model_calls() if call.model)
        dropped = cache.resume_after(answered)
        if cache.mode == "record" and dropped:
            logger.info("dropped %d model calls recorded after the last stored interaction", dropped)

    def _count_cycles(self, cycles: Sequence[CycleRecord], skip: Sequence[int]) -> None:
        """The counters `run` stops on, as the uninterrupted run had them after the cycles in the store
        (`skip`: a cycle still to finish, counted when it ends)."""
        calls: dict[int, list[tuple[str, str]]] = {}
        for call in self.store.model_calls():
            calls.setdefault(call.cycle, []).append((call.module, call.error))
        for cycle in cycles:
            if cycle.cycle in skip:
                continue
            self._empty_cycles = 0 if cycle.record.get("executed") else self._empty_cycles + 1
            self._failed_cycles = self._failed_cycles + 1 if _failed_modules(calls.get(cycle.cycle, [])) else 0

    # --- running -------------------------------------------------------------------------------

    def run(self, on_progress: OnProgress | None = None) -> None:
        config = self.config
        if on_progress:
            on_progress(self.recorder.progress())
        if self._unfinished is not None:
            unfinished, self._unfinished = self._unfinished, None
            self._finish_cycle(unfinished, on_progress)
        step = self.recorder.steps_done
        while step < config.steps:
            if step % config.episode_length == 0:
                self._begin_episode(step)
            budget = min(config.episode_length - step % config.episode_length, config.steps - step)
            plan = self._cycle(step, budget, on_progress)
            self._empty_cycles = 0 if plan.skills else self._empty_cycles + 1
            if self._empty_cycles >= MAX_EMPTY_CYCLES:
                raise RunError(
                    f"{self._empty_cycles} cycles in a row produced nothing to execute (last attempts: "
                    f"{[a.error for a in plan.attempts]}); the run store keeps every attempt and model call"
                )
            step = self.recorder.steps_done

    def _cycle(self, step: int, budget: int, on_progress: OnProgress | None) -> CyclePlan:
        """Plan once and execute up to `budget` skills, recording each interaction as it happens."""
        store = self.store
        cycle = store.next_cycle()
        before = dict(self.loop.timings.seconds)
        recorded = False  # whether an interaction (and so the cycle with it) is in the store
        made: list[tuple[str, str]] = []  # (module, error) of every call of the cycle

        def on_interaction(interaction: Interaction, plan: CyclePlan) -> None:
            nonlocal recorded
            first = not recorded
            made_now = (*(plan.calls if first else ()), *interaction.calls)
            calls = [call_record(c, cycle, interaction.index) for c in made_now]
            self._record(interaction, cycle, plan.to_dict() if first else None, calls, on_progress)
            recorded = True
            made.extend((c.module, c.error) for c in calls)

        try:
            plan = self.loop.cycle(budget, on_interaction, step)
        except _Diverged as diverged:
            if recorded:
                store.add_calls(diverged.calls)
            else:
                record = {**(diverged.plan or {}), "source": "replay diverged"}
                store.record_cycle(CycleRecord(cycle, step, record), diverged.calls)
            raise RunError(str(diverged)) from None
        seconds = {k: v - before.get(k, 0.0) for k, v in self.loop.timings.seconds.items()}
        record = {**plan.to_dict(), "seconds": seconds}
        if recorded:
            store.update_cycle(cycle, record)
        else:
            calls = [call_record(c, cycle, None) for c in plan.calls]
            store.record_cycle(CycleRecord(cycle, step, record), calls)
            made.extend((c.module, c.error) for c in calls)
            misses = [c.error for c in calls if c.error.startswith(REPLAY_MISS)]
            if misses:
                raise RunError(_diverged_message(misses[0]))
        self._check_models(made)
        return plan

    def _record(
        self,
        interaction: Interaction,
        cycle: int,
        new_cycle: dict[str, Any] | None,
        calls: Sequence[CallRecord],
        on_progress: OnProgress | None,
    ) -> None:
        """Record one interaction with its calls and the tools' generator state, unless one of its calls
        missed its replay: then `_Diverged`, and nothing of the interaction is written."""
        misses = [c.error for c in calls if c.error.startswith(REPLAY_MISS)]
        if misses:
            raise _Diverged(_diverged_message(misses[0]), calls, new_cycle)
        self.recorder.record(
            step=interaction.index,
            cycle=cycle,
            skill=str(interaction.skill),
            outcome=outcome_record(interaction.outcome),
            succeeded=interaction.outcome.succeeded,
            action=action_key(interaction.outcome, self.world.workspace),
            observation=interaction.observation,
            agent_before=interaction.before,
            agent_after=interaction.after,
            new_cycle=new_cycle,
            calls=calls,
            agent_state={"tools_rng": self.loop.tools.rng.bit_generator.state},
        )
        if on_progress:
            on_progress(self.recorder.progress())

    def _finish_cycle(self, unfinished: _Unfinished, on_progress: OnProgress | None) -> None:
        """Execute the rest of the plan of the cycle the interrupted process left part-way, as
        `ExplorationLoop.cycle` would have: skill, observe, describe, learn, record, stop at a failure."""
        loop = self.loop
        rng = np.random.default_rng()
        rng.bit_generator.state = unfinished.tools_rng
        loop.tools.rng = rng
        observation, before = loop.observe()
        timings = dict(loop.timings.seconds)
        made = [(c.module, c.error) for c in self.store.model_calls() if c.cycle == unfinished.cycle]
        for offset, skill in enumerate(unfinished.skills):
            with loop.timings.measure("execute"):
                outcome = loop.tools.execute(skill)
                observation = loop.robot.observe()
            with loop.timings.measure("describe"):
                after = loop._describe(observation, fallback=before)
            with loop.timings.measure("learn"):
                loop.learn(before, skill, after, outcome.succeeded, outcome.message)
            index = unfinished.step + offset
            interaction = Interaction(index, skill, before, after, outcome, observation, tuple(loop._take_calls()))
            calls = [call_record(c, unfinished.cycle, index) for c in interaction.calls]
            try:
                self._record(interaction, unfinished.cycle, None, calls, on_progress)
            except _Diverged as diverged:
                self.store.add_calls(diverged.calls)
                raise RunError(str(diverged)) from None
            made.extend((c.module, c.error) for c in calls)
            before = after
            if not outcome.succeeded and loop.config.stop_on_failure:
                break
        loop._observation, loop._current = observation, before
        seconds = {k: v - timings.get(k, 0.0) for k, v in loop.timings.seconds.items()}
        self.store.update_cycle(unfinished.cycle, {**unfinished.record, "seconds": seconds})
        self._empty_cycles = 0
        self._check_models(made)

    def _check_models(self, calls: Sequence[tuple[str, str]]) -> None:
        """Count a cycle in which a module produced nothing usable (`calls`: its (module, error) pairs);
        RunError naming the module, the backend and the last error after `max_failed_cycles` in a row."""
        failed = _failed_modules(calls)
        self._failed_cycles = self._failed_cycles + 1 if failed else 0
        if not failed or self._failed_cycles < self.agent.max_failed_cycles:
            return
        modules = " and ".join(f"the {m}" for m in failed)
        last = next(error for module, error in reversed(calls) if module in failed and error)
        if len(last) > 400:
            last = last[:400] + "..."
        raise RunError(
            f"{modules} produced nothing usable in {self._failed_cycles} cycles in a row (model "
            f"{self.backend or '?'}); last error: {last} (every call is in the run store; check the model server, "
            "or raise --max-failed-cycles)"
        )

    def _begin_episode(self, step: int) -> None:
        episode = step // self.config.episode_length
        seed = episode_seed(self.config.seed, episode)
        self.world.reset(seed)
        self.loop.forget_scene()
        _, graph = self.loop.observe()
        self.loop.remember_start(graph)
        self.recorder.begin_episode(episode, seed, step, graph)


def _failed_modules(calls: Sequence[tuple[str, str]]) -> list[str]:
    """The modules (in the loop's order) that made calls in a cycle and got nothing usable from any."""
    usable: dict[str, bool] = {}
    for module, error in calls:
        usable[module] = usable.get(module, False) or not error
    order = {m: i for i, m in enumerate(MODULES)}
    return sorted((m for m, ok in usable.items() if not ok), key=lambda m: order.get(m, len(order)))


def _diverged_message(error: str) -> str:
    what = error.removeprefix("model error: ")
    return f"the replay diverged from its recording ({what}); nothing of this interaction was recorded"


def _models_label(models: ChatModel | Mapping[str, ChatModel] | None) -> str:
    """How the stop message names models passed in: by their names."""
    if models is None:
        return ""
    if isinstance(models, Mapping):
        return ", ".join(f"{module} {getattr(m, 'name', m)}" for module, m in models.items())
    return str(getattr(models, "name", models))


# --- records ----------------------------------------------------------------------------------


def action_key(outcome: SkillOutcome, workspace: Workspace) -> str:
    """The discrete action the metrics count: pick cell > place cell (``"noop"`` if nothing was executed)."""
    result = outcome.result
    if result is None:
        return "noop"
    return pick_place_key(result.pick_xy, result.place_xy, workspace)


def outcome_record(outcome: SkillOutcome) -> dict[str, Any]:
    """A skill outcome as JSON: success, failure kind, message, points and what the robot reported."""
    return {
        "succeeded": outcome.succeeded,
        "failure": str(outcome.failure) if outcome.failure is not None else None,
        "message": outcome.message,
        "pick_point": list(outcome.pick_point) if outcome.pick_point is not None else None,
        "place_point": list(outcome.place_point) if outcome.place_point is not None else None,
        **robot_record(outcome.result),
        "disturbed": list(outcome.disturbed),
    }


def call_record(call: ModelCall, cycle: int, step: int | None) -> CallRecord:
    """One model call as the store accounts it: prompt text, image hashes, reply, tokens, latency, cost
    (a failed call's latency too: `ive.agent.conversation.FailedModelCall`)."""
    record = ModelCallRecord.of(call)
    latency = getattr(call, "latency_s", None)
    if call.completion is None and isinstance(latency, int | float):
        record = replace(record, latency_s=float(latency))
    return CallRecord.at(record, cycle, step)

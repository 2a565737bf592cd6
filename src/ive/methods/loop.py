"""The imagine-verify-execute loop as a method: its config (`LoopAgent`), how it is built, and its session.

`LoopAgent` holds every knob of the loop and its ablations (which explorer, which model, the tools,
N, h, tau, replans, memory, verifier); the random tool selector and the rule-based explorer are
explorers of the same loop. `build_loop` wires the modules a config names over a world; `LoopSession`
runs it, records every interaction and rebuilds the agent's knowledge on resume.

Resuming feeds every recorded interaction to the agent again (memory, effect model, recent history),
puts the objects back where the last interaction left them, and goes on with a new cycle: a cycle
interrupted part-way is cut short there, never replayed. Per-interaction seeds (explorer and tools
reseeded from `(seed, step)`) keep a resumed run reproducible.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from ive.agent.baselines import RandomExplorer, RuleExplorer
from ive.agent.loop import CyclePlan, ExplorationLoop, Interaction, LoopConfig
from ive.agent.symbolic import (
    PerceptionDescriber,
    SkillEffectModel,
    SymbolicExplorer,
    SymbolicVerifier,
    ToolFeasibility,
)
from ive.agent.types import Explorer, ModelCall
from ive.models.accounting import ModelCallRecord
from ive.models.base import ChatModel
from ive.runs.config import AgentConfig, ConfigError, check_count, check_number, register_agent_config
from ive.runs.recorder import OnProgress, episode_seed, pick_place_key, put_world_back, robot_record
from ive.runs.store import CallRecord, CycleRecord
from ive.scene.graph import parse_recorded
from ive.scene.memory import Memory
from ive.tools import PAPER_TOOLS, ActionTools, SkillOutcome, ToolBox, known_tools, tool_box
from ive.world import GroundTruth, Workspace

from .registry import RunContext
from .run import RunError

EXPLORERS = ("auto", "symbolic", "vlm", "rule", "random")
"""`auto` is `vlm` when a model is configured and `symbolic` otherwise; `rule` is the rule-based
ablation; `random` the random tool selector (one uniform skill per cycle, nothing verified)."""

VLM_REPLANS = 2
SYMBOLIC_REPLANS = 10
MAX_EMPTY_CYCLES = 5
"""Consecutive cycles that execute nothing (every plan unusable) before the run stops with an error."""
MODEL_CACHE_FILE = "model_cache.sqlite"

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

    def check(self, given: frozenset[str] = frozenset()) -> None:
        """What is checked before a run starts and not at construction: the tools exist (unless a tool
        box is ``given``), the model spec reads (`ive.models.parse_spec`; unless ``models`` are given)."""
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
    describer, verifier, vlm_explorer = _vlm_modules(agent, chosen, objects, box, world.workspace)
    if verifier is None:
        feasible = ToolFeasibility(actions.plan, world.workspace)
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
    model = open_model(agent.model, out)
    return {"describer": model, "explorer": model, "verifier": model}


def _vlm_modules(agent: LoopAgent, models: Mapping[str, ChatModel], objects, box: ToolBox, workspace: Workspace):
    """The VLM describer, verifier and explorer over `models`: the perception describer where no model
    describes, None for a module without a model."""
    describer = PerceptionDescriber(objects, workspace)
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


def open_model(spec: str, out: Path | None) -> ChatModel:
    """The model backend of `spec`; live backends record every call into the run's cache."""
    from ive.models import CachedChatModel, from_spec, parse_spec

    parsed = parse_spec(spec)
    model = from_spec(parsed)
    if parsed.kind == "replay" or out is None:
        return model
    return CachedChatModel(model, out / MODEL_CACHE_FILE, mode="record")


# --- the session ------------------------------------------------------------------------------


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
        self.memory = Memory()
        self.loop = build_loop(
            self.agent, self.world, self.memory, self.config.seed, context.out, context.tools, context.models, explorer
        )

    def __enter__(self) -> LoopSession:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    # --- resuming ----------------------------------------------------------------------------

    def restore(self) -> None:
        """Rebuild the agent's knowledge from the store and put the world back where it was left."""
        objects = self.world.objects
        tools = self.loop.tools.tools
        steps = list(self.store.steps())
        for episode in self.store.episodes():
            if episode.agent_graph and (not steps or episode.first_step <= steps[-1].step):
                self.loop.remember_start(parse_recorded(episode.agent_graph, objects))
        for step in steps:
            parsed = tools.parse(step.skill, objects)
            if not parsed.skills:
                problem = parsed.errors[0].message if parsed.errors else "no skill in it"
                raise RunError(
                    f"cannot resume: step {step.step}'s skill {step.skill!r} does not read with the run's tools "
                    f"({problem}); is the plugin that registers its tool imported?"
                )
            before = parse_recorded(step.agent_before, objects)
            after = parse_recorded(step.agent_graph, objects)
            self.loop.learn(before, parsed.skills[0], after, step.succeeded, step.outcome.get("message", ""))
        for cycle in list(self.store.cycles())[-self.agent.history :]:
            executed = tools.parse("\n".join(cycle.record.get("executed", [])), objects)
            self.loop.history.actions.append(executed.skills)
        done = len(steps)
        if done and done % self.config.episode_length:
            episode = (done - 1) // self.config.episode_length
            put_world_back(self.world, self.config.seed, episode, steps[-1].poses)
            self.loop.forget_scene()

    # --- running -------------------------------------------------------------------------------

    def run(self, on_progress: OnProgress | None = None) -> None:
        config = self.config
        step = self.recorder.steps_done
        empty_cycles = 0
        if on_progress:
            on_progress(self.recorder.progress())
        while step < config.steps:
            if step % config.episode_length == 0:
                self._begin_episode(step)
            budget = min(config.episode_length - step % config.episode_length, config.steps - step)
            plan = self._cycle(step, budget, on_progress)
            empty_cycles = 0 if plan.skills else empty_cycles + 1
            if empty_cycles >= MAX_EMPTY_CYCLES:
                raise RunError(
                    f"{empty_cycles} cycles in a row produced nothing to execute (last attempts: "
                    f"{[a.error for a in plan.attempts]}); the run store keeps every attempt and model call"
                )
            step = self.recorder.steps_done

    def _cycle(self, step: int, budget: int, on_progress: OnProgress | None) -> CyclePlan:
        """Plan once and execute up to `budget` skills, recording each interaction as it happens."""
        store = self.store
        cycle = store.next_cycle()
        before = dict(self.loop.timings.seconds)
        recorded = False  # whether an interaction (and so the cycle with it) is in the store
        errors: list[str] = []

        def on_interaction(interaction: Interaction, plan: CyclePlan) -> None:
            nonlocal recorded
            first = not recorded
            calls = [*(plan.calls if first else ()), *interaction.calls]
            errors.extend(c.error for c in calls)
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
                new_cycle=plan.to_dict() if first else None,
                calls=[call_record(c, cycle, interaction.index) for c in calls],
            )
            recorded = True
            if on_progress:
                on_progress(self.recorder.progress())

        plan = self.loop.cycle(budget, on_interaction, step)
        seconds = {k: v - before.get(k, 0.0) for k, v in self.loop.timings.seconds.items()}
        record = {**plan.to_dict(), "seconds": seconds}
        if recorded:
            store.update_cycle(cycle, record)
        else:
            calls = [call_record(c, cycle, None) for c in plan.calls]
            store.record_cycle(CycleRecord(cycle, step, record), calls)
            errors.extend(c.error for c in plan.calls)
        misses = [e for e in errors if e.startswith("model error: replay miss")]
        if misses:
            raise RunError(f"the replay diverged from its recording ({misses[0].removeprefix('model error: ')})")
        return plan

    def _begin_episode(self, step: int) -> None:
        episode = step // self.config.episode_length
        seed = episode_seed(self.config.seed, episode)
        self.world.reset(seed)
        self.loop.forget_scene()
        _, graph = self.loop.observe()
        self.loop.remember_start(graph)
        self.recorder.begin_episode(episode, seed, step, graph)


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
    """One model call as the store accounts it: prompt text, image hashes, reply, tokens, latency, cost."""
    return CallRecord.at(ModelCallRecord.of(call), cycle, step)

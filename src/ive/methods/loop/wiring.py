"""How a `LoopAgent` becomes a running loop: `build_loop` wires the modules a config names over a world
(one model backend per spec, shared by the modules that name it)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any, overload

from ive.agent.baselines import RandomExplorer, RuleExplorer
from ive.agent.loop import ExplorationLoop, LoopConfig
from ive.agent.symbolic import (
    PerceptionDescriber,
    SkillEffectModel,
    SymbolicExplorer,
    SymbolicVerifier,
    ToolFeasibility,
)
from ive.agent.types import Describer, ModelCall, Transition, Verdict, Verifier, VerifierContext
from ive.models.base import ChatModel
from ive.perception.relations import VOCABULARIES, model_graph
from ive.runs.config import ConfigError
from ive.scene.graph import SceneGraph
from ive.scene.memory import Memory
from ive.tools import ActionTools, ToolBox, tool_box
from ive.world import GroundTruth, ModelViewRobot, Workspace

from .config import GIVEN, MODEL_CACHE_FILE, SYMBOLIC_REPLANS, VLM_REPLANS, ExplorerFactory, LoopAgent, module_models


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

    `tools` replaces the tool box the config names; `models` the backends it names (one chat model, or one
    per module by name: ``describer``, ``explorer``, ``verifier``; see `module_models`), the other modules'
    specs are opened here (`open_models`, recording into `out`); `explorer` builds an Explorer of your own
    (``explorer(objects, tool_box, seed)``) in place of the config's.

    Graphs are in the paper's vocabulary (Stacked On, Near) wherever a model reads them: the perception
    describer writes the agent's detailed relations only for an offline explorer, and a model verifier over
    one sees those graphs read back in the paper's vocabulary (`PaperGraphs`).
    """
    objects = world.objects
    box = tools if tools is not None else tool_box(agent.tools, world.workspace)
    actions = ActionTools(world, world.workspace, seed=seed, tools=box)
    if agent.explorer == "random":
        describer = PerceptionDescriber(objects, world.workspace)
        selector = RandomExplorer(objects, box, seed=seed)
        loop_config = LoopConfig(max_skills=1, history=agent.history, use_memory=False, use_verifier=False)
        return ExplorationLoop(world, describer, selector, None, actions, memory, loop_config, None, seed=seed)
    served = module_models(agent, models) if models is not None else {}
    chosen = {**open_models(agent, out, skip=served), **served}
    vlm_explorer = "explorer" in chosen and explorer is None
    replans = agent.max_replans
    if replans is None:
        replans = VLM_REPLANS if vlm_explorer else SYMBOLIC_REPLANS
    loop_config = LoopConfig(
        max_skills=agent.max_skills,
        history=agent.history,
        tau=agent.tau,
        max_replans=replans,
        use_memory=agent.use_memory,
        use_verifier=agent.use_verifier,
    )
    effects = SkillEffectModel(box)
    detailed = not vlm_explorer  # the offline reasoner reads the agent's finer relations; a VLM the paper's
    describer, verifier, model_explorer = _vlm_modules(agent, chosen, objects, box, world.workspace, detailed)
    feasible = ToolFeasibility(actions.plan, world.workspace)
    if verifier is None:
        verifier = SymbolicVerifier(effects, workspace=world.workspace, feasible=feasible)
    if explorer is not None:
        chosen_explorer = explorer(objects, box, seed)
    elif model_explorer is not None:
        chosen_explorer = model_explorer
    elif agent.explorer == "rule":
        chosen_explorer = RuleExplorer(objects, seed=seed, tools=box)
    else:
        chosen_explorer = SymbolicExplorer(
            objects,
            effects,
            memory if agent.use_memory else None,
            box,
            max_skills=agent.max_skills,
            lookahead=agent.lookahead,
            seed=seed,
            workspace=world.workspace,  # feasibility is the verifier's: the ablation without one measures it
        )
    robot = ModelViewRobot(world, agent.image_size) if agent.image_size and chosen else world
    return ExplorationLoop(robot, describer, chosen_explorer, verifier, actions, memory, loop_config, effects, seed)


def open_models(agent: LoopAgent, out: Path | None, skip: Iterable[str] = ()) -> dict[str, ChatModel]:
    """The backend of each module that calls a model (but those in `skip`): one object per spec, shared by the
    modules that name it, each live one recording into ``out/model_cache.sqlite`` (`open_model`)."""
    opened: dict[str, ChatModel] = {}
    chosen = {}
    for module, spec in agent.backends.items():
        if module in skip:
            continue
        if spec.startswith(GIVEN):
            raise ConfigError(
                f"the {module} was a chat model passed to explore() ({spec.removeprefix(GIVEN)}): pass models= again"
            )
        if spec not in opened:
            opened[spec] = open_model(spec, out, timeout=agent.model_timeout, retries=agent.model_retries)
        chosen[module] = opened[spec]
    return chosen


def _vlm_modules(
    agent: LoopAgent, models: Mapping[str, ChatModel], objects, box: ToolBox, workspace: Workspace, detailed: bool
):
    """The VLM describer, verifier and explorer over `models`: the perception describer (`detailed` or
    not) where no model describes, None for a module without a model."""
    describer: Describer = PerceptionDescriber(objects, workspace, detailed=detailed, vocabulary=agent.vocabulary)
    if not models:
        return describer, None, None
    from ive.agent import VLMDescriber, VLMExplorer, VLMVerifier
    from ive.agent.grammar import describer_grammar, explorer_grammar, verifier_grammar
    from ive.agent.scene_text import SceneText
    from ive.models import accepts_grammar
    from ive.sim import grid_overlay

    text = SceneText(objects, workspace) if agent.scene_as_text else None  # a text-only model: no images
    relations = VOCABULARIES[agent.vocabulary].model_relations  # what a model is asked for: Stacked On, Near, ...
    if "describer" in models:
        grammar = describer_grammar(objects, relations.names) if accepts_grammar(models["describer"]) else None
        describer = VLMDescriber(models["describer"], objects, relations, grammar=grammar, scene_text=text)
    verifier: Verifier | None = None
    if "verifier" in models and agent.use_verifier:
        grammar = verifier_grammar() if accepts_grammar(models["verifier"]) else None
        verifier = VLMVerifier(
            models["verifier"], objects, box, history=agent.history, grammar=grammar, scene_text=text
        )
        if detailed:
            verifier = PaperGraphs(verifier)
    explorer = None
    if "explorer" in models:
        model = models["explorer"]
        grammar = None
        if accepts_grammar(model):
            grammar = explorer_grammar(objects, relations.names, tools=box, max_skills=agent.max_skills)

        def grid(observation):  # over the top view as the model is shown it (`image_size`), lines scaled to it
            return grid_overlay(observation.model_view("top"), workspace)

        explorer = VLMExplorer(
            model, objects, box, agent.max_skills, relations, grid_renderer=grid, grammar=grammar, scene_text=text
        )
    return describer, verifier, explorer


class PaperGraphs:
    """A model Verifier shown the paper's graphs (Stacked On, Near) in a loop whose graphs are the agent's
    detailed ones (an offline explorer's, described by perception): each graph of its context (current,
    desired, every transition's) is read as a model reads graphs (`paper_graph`: for the objects' vocabulary
    at the ``touching`` resolution, exactly what the plain perception describer writes). Its calls are the
    wrapped verifier's."""

    def __init__(self, verifier: Any) -> None:
        self.verifier = verifier
        self.module = getattr(verifier, "module", "verifier")

    @property
    def last_calls(self) -> tuple[ModelCall, ...]:
        return self.verifier.last_calls

    def verify(self, context: VerifierContext) -> Verdict:
        proposal = replace(context.proposal, desired=paper_graph(context.proposal.desired))
        transitions = tuple(
            replace(t, before=paper_graph(t.before), after=paper_graph(t.after)) if isinstance(t, Transition) else t
            for t in context.transitions
        )
        return self.verifier.verify(replace(context, current=paper_graph(context.current), proposal=proposal,
                                            transitions=transitions))  # fmt: skip


@overload
def paper_graph(graph: SceneGraph) -> SceneGraph: ...
@overload
def paper_graph(graph: None) -> None: ...


def paper_graph(graph: SceneGraph | None) -> SceneGraph | None:
    """`graph` in the relations a model reads (`ive.perception.model_graph`): a detailed graph read at the
    ``touching`` resolution (Stacked On, and Near for touching pairs), a tangram graph as Stacked On and Edge
    Contact, any other graph as it is."""
    return None if graph is None else model_graph(graph)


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

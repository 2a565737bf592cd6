"""The imagine-verify-execute loop as a method: its config (`LoopAgent`), how it is built, and its session.

`LoopAgent` holds every knob of the loop and its ablations (each module's implementation, offline or a
model backend of its own, the tools, N, h, tau, replans, memory, verifier, limits on the model calls);
the random tool selector and the rule-based explorer are explorers of the same loop. `build_loop` wires
the modules a config names over a world (one backend per spec, shared by the modules that name it);
`LoopSession` runs it, records every interaction and rebuilds the agent's knowledge on resume.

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
when a replay diverges from its recording, before the fallback's interaction is written. It stops
cleanly, as asked, after the interaction in which its model calls reach `LoopAgent.max_calls` or their
cost `max_cost` (the store's meta ``stopped`` says which); a resume with a higher limit goes on from there
as the uninterrupted run would have, the rest of a plan cut short included.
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
from ive.agent.types import Explorer, ModelCall, ModuleFailed, RecordsCalls, Transition, Verdict, VerifierContext
from ive.models.accounting import CallTotals, ModelCallRecord
from ive.models.base import ChatModel
from ive.perception import DETAILED_RELATIONS as AGENT_RELATIONS
from ive.perception.relations import projected_edges
from ive.runs.config import AgentConfig, ConfigError, check_count, check_number, register_agent_config
from ive.runs.recorder import OnProgress, episode_seed, pick_place_key, put_world_back, robot_record
from ive.runs.store import CallRecord, CycleRecord, StepRecord
from ive.scene.graph import RelationVocabulary, SceneGraph, SceneGraphError, parse_recorded
from ive.scene.memory import Memory
from ive.tools import PAPER_TOOLS, ActionTools, Skill, SkillOutcome, ToolBox, known_tools, tool_box
from ive.world import GroundTruth, ModelViewRobot, Workspace, check_image_size

from .registry import RunContext
from .run import RunError

logger = logging.getLogger(__name__)

OFFLINE: dict[str, tuple[str, ...]] = {
    "describer": ("perception",),
    "explorer": ("symbolic", "rule", "random"),
    "verifier": ("symbolic",),
}
"""Each module's offline implementations, by name (the first is its default); any other value of the module's
field is a model backend spec (`ive.models.parse_spec`). ``perception`` describes Stacked On / Near in the top
RGB-D view (the agent's detailed relations when the explorer is offline too); the explorer ``symbolic``
imagines with its learned effect model, ``rule`` is the rule-based ablation, ``random`` the random tool
selector (one uniform skill per cycle, nothing verified, no model anywhere); the verifier ``symbolic``
checks plans with physical rules, failure rates and a dry run of the tools' planner."""
DEFAULT_MODULES = {module: names[0] for module, names in OFFLINE.items()}
EXPLORERS = OFFLINE["explorer"]
GIVEN = "given:"
"""How a config names a chat model object passed to `explore(models=...)` for a module: ``given:NAME``. Such
a run resumes only with the same objects passed again."""
ALIASES = {"explorer": ("auto", "vlm"), "verifier": ("none",)}
"""Values `LoopAgent.replace` (so `config_for` and the CLI) also takes: explorer ``auto`` (the ``model``'s if
one is given, else symbolic), ``vlm`` (the ``model``'s; an error without one), verifier ``none`` (no verifier:
``use_verifier=False``)."""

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
MAX_CALLS_LIMIT = 1_000_000_000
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
        describer, explorer, verifier: each module's implementation: an offline one by name (`OFFLINE`:
            describer ``perception``; explorer ``symbolic``, ``rule`` or ``random``; verifier ``symbolic``)
            or a model backend spec (``gpt-4o``, ``ollama:qwen2.5vl``, ``replay:DIR``; `ive.models.from_spec`)
            for the paper's VLM module. Modules on the same spec share one backend and one recording.
            ``replace(model=SPEC)`` (`config_for`'s ``model=``, ``--model``) gives SPEC to every module left
            at its default; ``replace`` also takes the `ALIASES`.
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
        use_verifier: False for the w/o-verifier ablation (a verifier spec is then left unused).
        max_failed_cycles: K: the run stops with an error naming the module, the backend and the last
            error after K cycles in a row in which a module produced nothing usable (every call of it
            failed or was unusable), instead of exploring on the fallback alone.
        model_timeout: seconds one model request may take (servers only; `--timeout`).
        model_retries: further attempts after a transient failure of a request (servers only; `--retries`).
        max_calls: stop the run, resumably, after the interaction in which its model calls (every request
            sent, failed ones and replayed ones too) reach this many; None: no limit (`--max-calls`).
        max_cost: stop it likewise once what its live calls cost at list price (`ive.models.accounting`)
            reaches this many US dollars; None: no limit (`--max-cost`). Backends without a price cost $0.
        scene_as_text: a text-only model: no module is sent images; each gets the scene as text instead
            (`ive.agent.scene_text`): a model describer the views' measured geometry (no relations), a model
            explorer and verifier the objects' places, the occupied grid cells and the perceived scene graph
            (`--scene-as-text`).
        image_size: (height, width) of the camera views (and the grid overlay) a model is shown, rendered by
            the world at that size (upsampled from its own where it cannot render; perception and the tools
            keep the world's own views); None: the world's own size (`--image-size`).
    """

    kind: ClassVar[str] = "loop"
    module_fields: ClassVar[tuple[str, ...]] = MODULES
    limit_fields: ClassVar[tuple[str, ...]] = ("max_calls", "max_cost")

    describer: str = "perception"
    explorer: str = "symbolic"
    verifier: str = "symbolic"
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
    max_calls: int | None = None
    max_cost: float | None = None
    scene_as_text: bool = False
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.explorer == "auto":  # an older config's word for the default
            object.__setattr__(self, "explorer", DEFAULT_MODULES["explorer"])
        if self.verifier == "none":
            object.__setattr__(self, "verifier", DEFAULT_MODULES["verifier"])
            object.__setattr__(self, "use_verifier", False)
        for module in MODULES:
            _check_module(module, getattr(self, module))
        if self.explorer == "random" and (self.describer, self.verifier) != ("perception", "symbolic"):
            raise ConfigError("the random tool selector uses no model; drop --model (and --describer, --verifier)")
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
        if self.max_calls is not None:
            check_count("max_calls", self.max_calls, 1, MAX_CALLS_LIMIT)
        if self.max_cost is not None:
            check_number("max_cost", self.max_cost, positive=True)
        _check_model_views(self)

    def check(self, given: frozenset[str] = frozenset()) -> None:
        """What is checked before a run starts and not at construction: the tools exist (unless a tool
        box is ``given``), each model spec reads (`ive.models.parse_spec`) and a ``given:`` model is
        passed again (unless ``models`` are given). Whether a backend can be set up on this machine is
        `ive.methods.run.check_models`' business."""
        unknown = [t for t in self.tools if t not in known_tools()]
        if unknown and "tools" not in given:
            raise ConfigError(f"unknown tools {', '.join(unknown)}; known: {', '.join(known_tools())}")
        if (self.scene_as_text or self.image_size) and not self.backends and "models" not in given:
            flag = "--scene-as-text" if self.scene_as_text else "--image-size"
            raise ConfigError(f"{flag} sets what a model is shown, and no module of this run calls a model")
        if "models" in given:
            return
        from ive.models.specs import ModelSpecError, parse_spec

        for module, spec in self.backends.items():
            if spec.startswith(GIVEN):
                raise ConfigError(
                    f"the {module} was a chat model passed to explore() ({spec.removeprefix(GIVEN)}), not a "
                    f"backend spec: pass the same models= to resume it, or name a backend with --{module}"
                )
            try:
                parse_spec(spec)
            except ModelSpecError as error:
                raise ConfigError(str(error)) from None

    def replace(self, **changes: Any) -> LoopAgent:
        """A copy with `changes`, which may also hold ``model`` (a spec for every module left at its default,
        applied before the modules `changes` name; None changes nothing) and the `ALIASES`."""
        return super().replace(**_concrete(self, changes))  # type: ignore[return-value]

    @classmethod
    def upgrade(cls, record: dict[str, Any]) -> dict[str, Any]:
        """An older loop config (one ``model`` for every VLM module, explorer ``auto``/``vlm``/``symbolic``/``rule``
        beside it) in per-module fields: the model goes to each module it served then. A record that has
        per-module fields and a ``model`` (edited by hand) gives it to the modules left at their defaults."""
        if "model" not in record and record.get("explorer") not in ALIASES["explorer"]:
            return record
        record = dict(record)
        if any(module in record for module in ("describer", "verifier")):
            record = {k: v for k, v in record.items() if k not in MODULES or v != DEFAULT_MODULES[k]}
        return _concrete(cls(), record)

    @property
    def modules(self) -> dict[str, str]:
        """Each module's implementation: its offline name or model spec (``none`` for a verifier switched off)."""
        modules = {module: getattr(self, module) for module in MODULES}
        return {**modules, "verifier": "none"} if not self.use_verifier else modules

    @property
    def backends(self) -> dict[str, str]:
        """The modules that call a model, and each one's spec (an unused verifier's left out)."""
        return {m: v for m, v in self.modules.items() if v not in (*OFFLINE[m], "none")}

    @property
    def models(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(self.backends.values()))

    @property
    def model(self) -> str | None:
        """The one spec every module that calls a model uses (``--model``'s), or None: none calls one, or several
        backends are used."""
        models = self.models
        return models[0] if len(models) == 1 else None

    @property
    def model_label(self) -> str | None:
        """The backend (``gpt-4o``), or which module uses which (``describer=A,explorer=B``); None offline."""
        if not self.backends:
            return None
        return self.model or ",".join(f"{m}={v}" for m, v in self.backends.items())

    @property
    def model_views_label(self) -> str:
        """What the models are shown, for the banner: the scene as text, the image size, or nothing (the default)."""
        if self.scene_as_text:
            reads = ["the describer reads the views' measured geometry"] if "describer" in self.backends else []
            others = [module for module in ("explorer", "verifier") if module in self.backends]
            if others:
                reads.append(f"the {' and '.join(others)} the objects' places, occupied grid cells and perceived graph")
            return f"scene as text, no images ({'; '.join(reads)})" if reads else "scene as text, no images"
        if self.image_size:
            return f"model images {self.image_size[0]}x{self.image_size[1]} (perception keeps the world's own)"
        return ""

    @property
    def resolved_explorer(self) -> str:
        """The explorer's kind: ``vlm`` for a model, else its offline name."""
        return "vlm" if "explorer" in self.backends else self.explorer

    def with_models_given(self, models: ChatModel | Mapping[str, ChatModel]) -> LoopAgent:
        """This agent with ``given:NAME`` for each module `models` serve (see `module_models`): what a config
        records of chat model objects passed to `explore`."""
        served = module_models(self, models)
        return self.replace(**{module: GIVEN + _model_name(model) for module, model in served.items()})


def _check_model_views(agent: LoopAgent) -> None:
    """ConfigError for a bad `image_size`, a non-boolean `scene_as_text`, or both (a text-only model sees no image)."""
    if not isinstance(agent.scene_as_text, bool):
        raise ConfigError(f"scene_as_text must be true or false, got {agent.scene_as_text!r}")
    if agent.image_size is None:
        return
    try:
        object.__setattr__(agent, "image_size", check_image_size(agent.image_size))
    except ValueError as error:
        raise ConfigError(f"image_size: {error}") from None
    if agent.scene_as_text:
        raise ConfigError("--image-size sets the images a model is shown, and --scene-as-text shows it none: pick one")


def _check_module(module: str, value: object) -> None:
    """ConfigError unless `value` is one of the module's offline names or could be a model spec."""
    choices = " or ".join(repr(name) for name in OFFLINE[module])
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"the {module} must be {choices} or a model backend spec, got {value!r}")
    if value in OFFLINE[module]:
        return
    if module == "explorer" and value == "vlm":
        raise ConfigError("--explorer vlm needs a model: pass --model (e.g. gpt-4o, replay:DIR)")
    others = [other for other, names in OFFLINE.items() if other != module and value in names]
    if others or any(value in aliases for aliases in ALIASES.values()):
        owners = " and the ".join(f"{other}'s" for other in others)
        what = f"the {owners} offline implementation" if others else "no choice here"
        raise ConfigError(
            f"{value!r} is {what}: the {module} is {choices} (offline) or a model backend spec "
            "(gpt-4o, ollama:MODEL, vllm:MODEL@URL, llamacpp:PATH, replay:DIR)"
        )


def _concrete(agent: LoopAgent, changes: Mapping[str, Any]) -> dict[str, Any]:
    """`changes` in `LoopAgent`'s own fields: ``model`` given to each module at its default that `changes` do
    not set, explorer ``auto`` (the default, then the model's) and ``vlm`` (the model's), verifier ``none``."""
    changes = dict(changes)
    model = changes.pop("model", None)
    if model is not None and (not isinstance(model, str) or not model.strip()):
        raise ConfigError(f"model must be a backend spec, got {model!r}")
    auto = changes.get("explorer") == "auto"
    if auto:
        del changes["explorer"]
    if changes.get("explorer") == "vlm":
        spec = model or agent.model
        if spec is None:
            raise ConfigError("--explorer vlm needs a model: pass --model (e.g. gpt-4o, replay:DIR)")
        changes["explorer"] = spec.strip()
    if changes.get("verifier") == "none":
        changes["verifier"] = DEFAULT_MODULES["verifier"]
        changes["use_verifier"] = False
    if model is not None:
        for module in MODULES:  # a module `changes` set explicitly keeps its choice, an offline one too
            at_default = getattr(agent, module) == DEFAULT_MODULES[module] or (module == "explorer" and auto)
            if module not in changes and at_default:
                changes[module] = model.strip()
    if auto and "explorer" not in changes:
        changes["explorer"] = DEFAULT_MODULES["explorer"]
    return changes


def module_models(agent: LoopAgent, models: ChatModel | Mapping[str, ChatModel]) -> dict[str, ChatModel]:
    """The modules chat model objects serve: a mapping names them (``describer``, ``explorer``, ``verifier``);
    one model serves every module whose config names a model, or, when it names none, every module left at its
    default (as ``model=`` does)."""
    if isinstance(models, Mapping):
        unknown = sorted(set(models) - set(MODULES))
        if unknown:
            raise ConfigError(f"models are given per module (describer, explorer, verifier), not {unknown}")
        return dict(models)
    modules = list(agent.backends) or [m for m in MODULES if getattr(agent, m) == DEFAULT_MODULES[m]]
    return {module: models for module in modules}


def _model_name(model: ChatModel) -> str:
    return str(getattr(model, "name", "") or type(model).__name__)


def limit_reached(agent: LoopAgent, totals: CallTotals) -> tuple[str, str] | None:
    """(the limit's flag, why) when the run's model calls so far (`totals`) reach a limit of `agent`, else None:
    ``("max-cost", "max-cost reached: $0.51 of $0.50")``."""
    if agent.max_calls is not None and totals.calls >= agent.max_calls:
        return "max-calls", f"max-calls reached: {totals.calls} of {agent.max_calls} model calls"
    if agent.max_cost is not None and totals.cost_usd >= agent.max_cost:
        return "max-cost", f"max-cost reached: {usd(totals.cost_usd)} of {usd(agent.max_cost)}"
    return None


def usd(value: float) -> str:
    """Dollars as a person reads them: ``$0.51``, ``$0.0035`` below ten cents."""
    return f"${value:,.2f}" if value >= 0.1 else f"${value:.4f}"


def unenforced_limits(agent: AgentConfig) -> list[str]:
    """What `agent`'s limits cannot stop, in words (warnings, not errors): ``max_cost`` over backends without
    a price (local servers, llama.cpp, replays) or with no model at all, ``max_calls`` with no model."""
    if not isinstance(agent, LoopAgent):
        return []
    notes = []
    if not agent.backends and (agent.max_cost is not None or agent.max_calls is not None):
        notes.append("no module calls a model, so --max-cost and --max-calls have nothing to limit")
        return notes
    if agent.max_cost is not None:
        from ive.models.accounting import price_of
        from ive.models.specs import ModelSpecError, has_price

        def priced(spec: str) -> bool:
            if spec.startswith(GIVEN):
                return price_of(spec.removeprefix(GIVEN)) is not None
            try:
                return has_price(spec)
            except ModelSpecError:
                return False

        free = {m: spec for m, spec in agent.backends.items() if not priced(spec)}
        if len(free) == len(agent.backends):
            notes.append(
                f"--max-cost {usd(agent.max_cost)} cannot be enforced: no backend here has a price "
                f"({', '.join(sorted(set(free.values())))} cost $0 as ive counts); --max-calls can bound the run"
            )
        elif free:
            notes.append(
                "--max-cost counts only the priced backends: "
                + ", ".join(f"the {m}'s {spec}" for m, spec in free.items())
                + " cost $0 as ive counts"
            )
    return notes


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
    describer = PerceptionDescriber(objects, workspace, detailed=detailed)
    if not models:
        return describer, None, None
    from ive.agent import VLMDescriber, VLMExplorer, VLMVerifier
    from ive.agent.grammar import describer_grammar, explorer_grammar, verifier_grammar
    from ive.agent.scene_text import SceneText
    from ive.models import accepts_grammar
    from ive.sim import grid_overlay

    text = SceneText(objects, workspace) if agent.scene_as_text else None  # a text-only model: no images
    if "describer" in models:
        grammar = describer_grammar(objects) if accepts_grammar(models["describer"]) else None
        describer = VLMDescriber(models["describer"], objects, grammar=grammar, scene_text=text)
    verifier = None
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
        grammar = explorer_grammar(objects, tools=box, max_skills=agent.max_skills) if accepts_grammar(model) else None

        def grid(observation):  # over the top view as the model is shown it (`image_size`), lines scaled to it
            return grid_overlay(observation.model_view("top"), workspace)

        explorer = VLMExplorer(
            model, objects, box, agent.max_skills, grid_renderer=grid, grammar=grammar, scene_text=text
        )
    return describer, verifier, explorer


class PaperGraphs:
    """A model Verifier shown the paper's graphs (Stacked On, Near) in a loop whose graphs are the agent's
    detailed ones (an offline explorer's, described by perception): each graph of its context (current,
    desired, every transition's) is read at the ``touching`` resolution (`ive.perception.relations.project`),
    which is exactly what the plain perception describer writes. Its calls are the wrapped verifier's."""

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


def paper_graph(graph: SceneGraph | None) -> SceneGraph | None:
    """`graph` in the paper's vocabulary: a detailed graph read at the ``touching`` resolution (Stacked On, and
    Near for touching pairs), any other graph as it is."""
    if graph is None or graph.relations is not AGENT_RELATIONS:
        return graph
    return SceneGraph(graph.nodes, projected_edges(graph, "touching"))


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


class _LimitReached(Exception):
    """A limit of the run (`LoopAgent.max_calls`, `max_cost`) is reached: the run stops, cleanly, after the
    interaction recorded last. `limit` is its flag (``max-cost``), the message says by how much."""

    def __init__(self, limit: str, message: str) -> None:
        super().__init__(message)
        self.limit = limit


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
        served = module_models(self.agent, context.models) if context.models is not None else {}
        opened = open_models(self.agent, context.out, skip=served)
        self._opened: dict[int, tuple[ChatModel, set[str]]] = {}
        """The backends this session opened (it closes them): by object, with the modules each one serves."""
        for module, model in opened.items():
            self._opened.setdefault(id(model), (model, set()))[1].add(module)
        self.backends = {m: self.agent.backends.get(m) or _model_name(model) for m, model in served.items()}
        """How the stop message names each module's backend: its spec, or the name of a model passed in."""
        self.backends.update({m: self.agent.backends[m] for m in opened})
        self.loop = build_loop(
            self.agent, self.world, self.memory, self.config.seed, context.out, context.tools,
            {**opened, **served}, explorer,
        )  # fmt: skip
        for note in unenforced_limits(self.agent):  # the CLI prints them before the run starts
            logger.info(note)
        self.exact_resume = True
        """False once a resume could not continue exactly (a world that saves no state, an old store)."""
        self._unfinished: _Unfinished | None = None
        self._vocabulary: RelationVocabulary | None = None
        self._failed_cycles = 0
        self._empty_cycles = 0

    def __enter__(self) -> LoopSession:
        return self

    def __exit__(self, *exc: object) -> None:
        for model, _ in self._opened.values():
            close = getattr(model, "close", None)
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
            self.loop.carry_scene(self._graph(last.agent_graph))  # the view now, as a model is shown it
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
        (`CachedChatModel.resume_after`): a replay of the resumed run then finds what the run used. Caches on
        one file (several backends record into the run's one) count the answered calls of the modules they
        serve together."""
        from ive.models.cache import CachedChatModel

        by_path: dict[Path, list[tuple[CachedChatModel, set[str]]]] = {}
        for cache, modules in self._opened.values():
            if not isinstance(cache, CachedChatModel):
                continue
            if cache.mode == "record" and cache.path != self.context.out / MODEL_CACHE_FILE:
                continue
            by_path.setdefault(cache.path, []).append((cache, modules))
        if not by_path:
            return
        calls = [call for call in self.store.model_calls() if call.model]
        for caches in by_path.values():
            served = set().union(*(modules for _, modules in caches))
            answered = sum(1 for call in calls if call.module in served)
            for cache, _ in caches:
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
        """Explore until the budget is spent, or a limit (`LoopAgent.max_calls`, `max_cost`) is reached: then the
        store's meta ``stopped`` says which and why, and the run can be resumed with a higher one."""
        self.store.set_meta("stopped", None)
        try:
            self._run(on_progress)
        except _LimitReached as reached:
            totals = self.recorder.calls
            self.store.set_meta(
                "stopped",
                {
                    "limit": reached.limit,
                    "message": str(reached),
                    "step": self.recorder.steps_done,
                    "model_calls": totals.calls,
                    "cost_usd": totals.cost_usd if totals.priced_calls else None,
                },
            )
            logger.info("%s stopped after %d interactions: %s", self.context.out, self.recorder.steps_done, reached)

    def _run(self, on_progress: OnProgress | None) -> None:
        config = self.config
        if on_progress:
            on_progress(self.recorder.progress())
        if self._unfinished is not None:
            unfinished, self._unfinished = self._unfinished, None
            self._finish_cycle(unfinished, on_progress)
        step = self.recorder.steps_done
        while step < config.steps:
            self._check_limits()
            if step % config.episode_length == 0:
                self._begin_episode(step)
            budget = min(config.episode_length - step % config.episode_length, config.steps - step)
            plan = self._cycle(step, budget, on_progress)
            self._empty_cycles = 0 if plan.skills else self._empty_cycles + 1
            if self._empty_cycles >= MAX_EMPTY_CYCLES:
                raise RunError(
                    f"{_cycles(self._empty_cycles)} in a row produced nothing to execute (last attempts: "
                    f"{[a.error for a in plan.attempts]}); the run store keeps every attempt and model call"
                )
            step = self.recorder.steps_done

    def _check_limits(self) -> None:
        """`_LimitReached` once the run's model calls (all the store holds) reach a limit of its agent."""
        if self.recorder.steps_done >= self.config.steps:
            return  # the run is complete: nothing to stop
        reached = limit_reached(self.agent, self.recorder.calls)
        if reached is not None:
            raise _LimitReached(*reached)

    def _cycle(self, step: int, budget: int, on_progress: OnProgress | None) -> CyclePlan:
        """Plan once and execute up to `budget` skills, recording each interaction as it happens; a limit
        reached by an interaction stops the cycle after it (the rest of its plan is what a resume executes)."""
        store = self.store
        cycle = store.next_cycle()
        before = dict(self.loop.timings.seconds)
        recorded = False  # whether an interaction (and so the cycle with it) is in the store
        made: list[tuple[str, str]] = []  # (module, error) of every call of the cycle
        done: list[Interaction] = []
        latest: list[CyclePlan] = []

        def on_interaction(interaction: Interaction, plan: CyclePlan) -> None:
            nonlocal recorded
            first = not recorded
            made_now = (*(plan.calls if first else ()), *interaction.calls)
            calls = [call_record(c, cycle, interaction.index) for c in made_now]
            self._record(interaction, cycle, plan.to_dict() if first else None, calls, on_progress)
            recorded = True
            made.extend((c.module, c.error) for c in calls)
            done.append(interaction)
            latest[:] = [plan]
            self._check_limits()

        try:
            plan = self.loop.cycle(budget, on_interaction, step)
        except _Diverged as diverged:
            if recorded:
                self.recorder.add_calls(diverged.calls)
            else:
                record = {**(diverged.plan or {}), "source": "replay diverged"}
                self.recorder.record_cycle(CycleRecord(cycle, step, record), diverged.calls)
            raise RunError(str(diverged)) from None
        except _LimitReached:
            plan = latest[0]
            ended = len(done) >= min(len(plan.skills), budget) or (
                not done[-1].outcome.succeeded and self.loop.config.stop_on_failure
            )
            if ended:  # nothing of the plan is left for a resume: the cycle is complete, timings and all
                seconds = {k: v - before.get(k, 0.0) for k, v in self.loop.timings.seconds.items()}
                store.update_cycle(cycle, {**plan.to_dict(), "seconds": seconds})
            raise
        seconds = {k: v - before.get(k, 0.0) for k, v in self.loop.timings.seconds.items()}
        record = {**plan.to_dict(), "seconds": seconds}
        if recorded:
            store.update_cycle(cycle, record)
        else:
            calls = [call_record(c, cycle, None) for c in plan.calls]
            self.recorder.record_cycle(CycleRecord(cycle, step, record), calls)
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
                after = loop.describe(observation, fallback=before)
            with loop.timings.measure("learn"):
                loop.learn(before, skill, after, outcome.succeeded, outcome.message)
            index = unfinished.step + offset
            interaction = Interaction(index, skill, before, after, outcome, observation, tuple(loop.take_calls()))
            calls = [call_record(c, unfinished.cycle, index) for c in interaction.calls]
            try:
                self._record(interaction, unfinished.cycle, None, calls, on_progress)
            except _Diverged as diverged:
                self.recorder.add_calls(diverged.calls)
                raise RunError(str(diverged)) from None
            made.extend((c.module, c.error) for c in calls)
            before = after
            if not outcome.succeeded and loop.config.stop_on_failure:
                break
            if offset + 1 < len(unfinished.skills):
                self._check_limits()  # the rest of the plan is then what the next resume executes
        loop.carry_scene(before, observation)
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
        backends = list(dict.fromkeys(self.backends.get(m, "?") for m in failed))
        named = (
            f"model {backends[0]}"
            if len(backends) == 1
            else "models " + ", ".join(f"the {m}'s {self.backends.get(m, '?')}" for m in failed)
        )
        raise RunError(
            f"{modules} produced nothing usable in {_cycles(self._failed_cycles)} in a row ({named}); last error: "
            f"{last} (every call is in the run store; check the model server, or raise --max-failed-cycles)"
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


def _cycles(count: int) -> str:
    return f"{count} cycle" if count == 1 else f"{count} cycles"

"""The IVE loop's config: `LoopAgent` (every knob of the loop and its ablations), the module choices it
accepts, and the limits on its model calls."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from ive.agent.types import Explorer
from ive.models.accounting import CallTotals
from ive.models.base import ChatModel
from ive.perception import VOCABULARIES
from ive.runs.config import AgentConfig, ConfigError, check_count, check_number, register_agent_config
from ive.tools import PAPER_TOOLS, ToolBox, known_tools
from ive.world import check_image_size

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
        vocabulary: the agent's relations, by name (`ive list vocabularies`): ``objects`` (directions and
            distance classes) or ``tangram`` (edge contacts and their kinds); an offline explorer reads them
            all, a model their coarser form. Default: the preset's (``tangram`` for the tangram), else objects.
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
    vocabulary: str = "objects"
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
        if self.vocabulary not in VOCABULARIES:
            known = ", ".join(VOCABULARIES)
            raise ConfigError(f"unknown vocabulary {self.vocabulary!r}; known: {known} (`ive list vocabularies`)")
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
        return self.replace(**{module: GIVEN + chat_model_name(model) for module, model in served.items()})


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


def chat_model_name(model: ChatModel) -> str:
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

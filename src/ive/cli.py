"""The `ive` command: a thin layer over library calls, one function per command.

Every command turns its options into a library call and renders the result with Rich; errors from
bad input become a one-line message and exit code 2, never a traceback.
"""

from __future__ import annotations

import json
import sqlite3
import sys
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

app = typer.Typer(
    name="ive",
    help="Imagine, Verify, Execute: VLM-guided exploration of tabletop scenes, and its metrics.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
runs_app = typer.Typer(help="Read recorded runs.", no_args_is_help=True)
sim_app = typer.Typer(help="The tabletop simulator.", no_args_is_help=True)
app.add_typer(runs_app, name="runs")
app.add_typer(sim_app, name="sim")

console = Console(stderr=True)


def _fail(message: str) -> None:
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)  # one line, unwrapped
    raise typer.Exit(code=2)


def _limits(max_calls: str | None, max_cost: float | None) -> dict[str, float]:
    """The run limits the options set (``max_calls``, ``max_cost``), leaving out those not given."""
    from ive.methods.loop import MAX_CALLS_LIMIT

    limits: dict[str, float] = {}
    if max_calls is not None:
        limits["max_calls"] = _whole("max-calls", max_calls, 1, MAX_CALLS_LIMIT)
    if max_cost is not None:
        limits["max_cost"] = max_cost
    return limits


def _whole(name: str, text: str, low: int = 1, high: int = 1_000_000) -> int:
    """A count option read as text, so that `1e20` or `ten` get ive's one-line error, not a usage box."""
    from ive.runs.config import ConfigError, check_count

    value: object = text
    try:
        value = int(text)
    except ValueError:
        try:
            number = float(text)
        except ValueError:
            raise ConfigError(f"--{name} must be a whole number, got {text!r}") from None
        if number != number or number in (float("inf"), float("-inf")) or number != int(number):
            raise ConfigError(f"--{name} must be a whole number, got {text!r}") from None
        if not low <= number <= high:
            raise ConfigError(f"{name.replace('-', '_')} must be between {low} and {high:,}, got {text}") from None
        value = int(number)
    check_count(name.replace("-", "_"), value, low, high)
    return int(value)


def explore(
    out: Annotated[str | None, typer.Option(help="Run directory (default: runs/<date>-<method>).")] = None,
    steps: Annotated[
        str,
        typer.Option(
            help="Interaction budget: one interaction is one attempted skill (1-1,000,000).", metavar="INTEGER"
        ),
    ] = "30",
    preset: Annotated[
        str | None,
        typer.Option(help="Scene preset: one of `ive list presets` (vima5, vima4, tangram), or 'none': random."),
    ] = "vima5",
    n_objects: Annotated[int, typer.Option(help="Objects in a random scene (no preset), 3-8.")] = 5,
    seed: Annotated[int, typer.Option(help="Seeds scene layouts, the agent and the tools.")] = 0,
    world: Annotated[
        str, typer.Option(help="The world: 'tabletop' (ive's simulator) or a registered world kind.")
    ] = "tabletop",
    agent: Annotated[
        str,
        typer.Option(
            help="The method: ive (imagine-verify-execute), random (random tool selector), rule, no-memory, "
            "no-verifier (ablations, combined with '+'), sac-rnd, sac-re3 (RL baselines, extra 'rl'), or any "
            "registered method; backends may follow '@' as in ive compare (ive@gpt-4o, ive@explorer=gpt-4o)."
        ),
    ] = "ive",
    model: Annotated[
        str | None,
        typer.Option(
            help="Model backend spec for every module (the paper's VLM describer, explorer and verifier): gpt-4o, "
            "ollama:qwen2.5vl, vllm:M@URL, llama-server:M, openai-compat:M@URL, llamacpp:PATH, replay:DIR. "
            "--describer, --explorer and --verifier override it per module."
        ),
    ] = None,
    describer: Annotated[
        str | None,
        typer.Option(help="The scene describer: 'perception' (offline, the default) or a model spec (as --model)."),
    ] = None,
    explorer: Annotated[
        str | None,
        typer.Option(
            help="The explorer: 'symbolic' (offline, the default), 'rule', 'random' (the random tool selector) or a "
            "model spec (as --model; 'vlm' is --model's)."
        ),
    ] = None,
    verifier: Annotated[
        str | None,
        typer.Option(
            help="The verifier: 'symbolic' (offline, the default), a model spec (as --model), or 'none' "
            "(= --no-verifier)."
        ),
    ] = None,
    tools: Annotated[
        str | None,
        typer.Option(
            help="Action tools, comma-separated (default: the preset's, e.g. align,grid,arrange for the tangram; "
            "else relation,grid,arrange; also rotate)."
        ),
    ] = None,
    no_memory: Annotated[
        bool, typer.Option("--no-memory", help="Ablation: no retrieval, no learned corrections.")
    ] = False,
    no_verifier: Annotated[bool, typer.Option("--no-verifier", help="Ablation: execute proposals unverified.")] = False,
    max_skills: Annotated[int | None, typer.Option(help="N: most skills per proposal (default 3).")] = None,
    lookahead: Annotated[
        int | None, typer.Option(help="Skills the offline symbolic explorer imagines ahead, at most N (default 1).")
    ] = None,
    history: Annotated[int | None, typer.Option(help="h: recent transitions the Verifier sees (default 5).")] = None,
    tau: Annotated[float | None, typer.Option(help="Retrieval threshold on graph edit distance (default 3).")] = None,
    replans: Annotated[
        int | None,
        typer.Option(help="Replans after a Verifier NO before falling back (default: 2 with a model, 10 offline)."),
    ] = None,
    episode_length: Annotated[
        str, typer.Option(help="Interactions per episode before a new seeded layout.", metavar="INTEGER")
    ] = "100",
    oracle: Annotated[
        str | None,
        typer.Option(
            help="Evaluation oracle (`ive list oracles`): the preset's (tangram for --preset tangram), else coarse.",
            show_default=False,
        ),
    ] = None,
    frames: Annotated[bool, typer.Option(help="Save both camera views of every interaction as PNG.")] = True,
    pretrain_steps: Annotated[
        int | None, typer.Option(help="RL agents only: reward-free training steps before the recorded budget.")
    ] = None,
    timeout: Annotated[
        float | None,
        typer.Option(help="Seconds one model request may take, connect to last byte (model servers; default 60)."),
    ] = None,
    retries: Annotated[
        int | None, typer.Option(help="Retries of a model request after a transient failure (default 2).")
    ] = None,
    max_failed_cycles: Annotated[
        int | None,
        typer.Option(help="Stop after this many cycles in a row in which a model module produced nothing usable (3)."),
    ] = None,
    max_calls: Annotated[
        str | None,
        typer.Option(
            help="Stop the run, resumably, after the interaction in which its model calls reach N (every request "
            "counts, failed and replayed ones too).",
            metavar="N",
        ),
    ] = None,
    max_cost: Annotated[
        float | None,
        typer.Option(
            help="Stop the run, resumably, after the interaction in which its model calls' cost at OpenAI's list "
            "prices reaches USD (backends without a price, e.g. local servers, cost 0: a warning says so).",
            metavar="USD",
        ),
    ] = None,
    scene_as_text: Annotated[
        bool,
        typer.Option(
            "--scene-as-text",
            help="For a text-only model (e.g. llamacpp:gemma3-270m): send no images; a model describer reads the "
            "views' measured geometry as text, a model explorer and verifier the objects' places, occupied grid "
            "cells and the perceived scene graph.",
        ),
    ] = False,
    image_size: Annotated[
        str | None,
        typer.Option(
            help="Size of the camera views (and grid overlay) a model is shown: HEIGHTxWIDTH (512x1024) or a scale "
            "of the simulator's 128x256 (4x); perception keeps the simulator's own.",
            metavar="HxW",
        ),
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option(
            help="Continue the interrupted or stopped run in this directory with its own settings (other options "
            "ignored), except --max-cost and --max-calls, which set new limits."
        ),
    ] = None,
    knobs: dict[str, str] | None = None,
) -> None:
    """Explore a tabletop scene and record the run: store, frames, metrics.json and plots.

    With no model configured this runs the embedded offline symbolic reasoner (no API key, no server,
    no GPU). Interrupt with Ctrl-C at any time and continue with --resume DIR: the run goes on exactly
    as it would have. A run whose model produces nothing usable for --max-failed-cycles cycles stops
    with exit code 1. A run that reaches --max-calls or --max-cost stops after that interaction with
    exit code 0, saying so; continue it with --resume DIR and a higher limit.
    """
    from ive.methods import DiskFullError, RunError, check_config, config_for, method_name
    from ive.methods import explore as run_explore
    from ive.methods import resume as run_resume
    from ive.methods.knobs import comma_list
    from ive.methods.loop import unenforced_limits
    from ive.methods.run import check_models, check_out, resumed_config
    from ive.models.base import ModelError
    from ive.runs.config import ConfigError
    from ive.runs.store import RunStoreError

    target: Path | None = resume
    try:
        limits = _limits(max_calls, max_cost)
        if resume is not None:
            target = resume
            if knobs:
                raise ConfigError(
                    f"--resume continues a run with its own settings; drop {', '.join(map(_flag, knobs))}"
                )
            config = resumed_config(resume, limits)
        else:
            chosen = {
                "model": model,
                "describer": describer,
                "explorer": explorer,
                "verifier": verifier,
                "tools": comma_list(tools) if tools is not None else None,
                "max_skills": max_skills,
                "lookahead": lookahead,
                "history": history,
                "tau": tau,
                "max_replans": replans,
                "use_memory": False if no_memory else None,
                "use_verifier": False if no_verifier else None,
                "pretrain_steps": pretrain_steps,
                "model_timeout": timeout,
                "model_retries": retries,
                "max_failed_cycles": max_failed_cycles,
                **limits,
                **_model_views(scene_as_text, image_size),
                **_read_knobs(knobs or {}),
            }
            chosen = {k: v for k, v in chosen.items() if v is not None or k in (knobs or {})}
            _check_knobs_apply(agent, chosen)
            config = config_for(
                agent,
                kind=world,
                preset=None if preset in (None, "none") else preset,
                n_objects=n_objects,
                seed=seed,
                steps=_whole("steps", steps),
                episode_length=_whole("episode-length", episode_length),
                save_frames=frames,
                **({"oracle": oracle} if oracle is not None else {}),
                **chosen,
            )
            if out is not None:
                target = check_out(out)
            else:
                stem = method_name(config.agent).replace("@", "-").replace(":", "-").replace("/", "-")
                target = Path("runs") / f"{datetime.now():%Y%m%d-%H%M%S}-{stem}"
        check_config(config)  # before the banner: a run that cannot start says so first, and creates nothing
        check_models(config)
        for note in unenforced_limits(config.agent):
            console.print(f"[bold yellow]warning:[/] {escape(note)}", highlight=False, soft_wrap=True)
        _banner(config, target, resuming=resume is not None)
        with _progress(config.steps, models=not config.offline) as update:
            if resume is not None:
                result = run_resume(target, update, limits=limits)
            else:
                result = run_explore(config, target, update)
    except (ConfigError, RunStoreError, ValueError) as error:
        _fail(str(error))
    except DiskFullError as error:  # one line: what is stored and how to go on
        console.print(f"[bold red]error:[/] {escape(str(error))}", highlight=False, soft_wrap=True)
        raise typer.Exit(code=1) from None
    except (RunError, ModelError) as error:
        console.print(f"[bold red]run stopped:[/] {escape(str(error))}", highlight=False, soft_wrap=True)
        counts = _failure_counts(target)
        if counts is not None:
            console.print(f"recorded: {_failures_line(counts)}", highlight=False, soft_wrap=True)
        console.print(f"continue with: ive explore --resume {target}", highlight=False, soft_wrap=True)
        raise typer.Exit(code=1) from None
    except KeyboardInterrupt:
        resumable = f"; continue with: ive explore --resume {target}" if target is not None else ""
        console.print(f"\ninterrupted{resumable}")
        raise typer.Exit(code=130) from None
    _print_result(result, config)


_KNOB_FLAGS = {
    "max_replans": "--replans",
    "use_memory": "--no-memory",
    "use_verifier": "--no-verifier",
    "model_timeout": "--timeout",
    "model_retries": "--retries",
    "model": "--model",
}
"""The agent fields whose hand-written flag is not the field's name."""

KNOB_PREFIX = "knob__"
"""What the parameters of the generated knob options are called (``knob__min_height`` for ``--min-height``)."""


def _flag(field: str) -> str:
    """The flag that sets an agent field: its hand-written one (`_KNOB_FLAGS`) or the field's own name."""
    from ive.methods.knobs import flag_of

    return _KNOB_FLAGS.get(field, flag_of(field))


def _read_knobs(given: dict[str, str]) -> dict:
    """The generated knob options as given (their text), read into their fields' values."""
    from ive.methods.knobs import agent_knobs, read_knob

    known = {knob.field: knob for knob in agent_knobs()}
    return {name: read_knob(known[name], text) for name, text in given.items()}


def _check_knobs_apply(method: str, knobs: dict) -> None:
    """ConfigError for a knob the method does not take (`ive.methods.knobs.check_knobs`), named by its flag."""
    from ive.methods.knobs import check_knobs

    check_knobs(method, knobs, _flag)


def _with_knobs(command, panels: dict[str, str], skip: tuple[str, ...]):
    """`command` as Typer sees it: its own options, each in its help panel (`panels`: parameter -> panel,
    default "Method"), and one option per knob of every registered agent config (`ive.methods.knobs`) that it
    does not offer already (`skip`: the fields its own options set), handed to it as ``knobs``: the text given
    per field. A plugin method's fields so become flags, with their docstrings as help, in the panel "Method
    knobs"."""
    import functools
    import inspect
    import typing
    from copy import copy

    from ive.methods.knobs import agent_knobs

    hints = typing.get_type_hints(command, include_extras=True)
    own = []
    for param in inspect.signature(command).parameters.values():
        if param.name == "knobs":
            continue
        hint = hints[param.name]
        base, *extras = typing.get_args(hint)
        extras = [copy(extra) for extra in extras]
        for extra in extras:
            extra.rich_help_panel = panels.get(param.name, "Method")
        own.append(param.replace(annotation=Annotated[(base, *extras)]))
    taken = {name for p in own for extra in typing.get_args(p.annotation)[1:] for name in (extra.param_decls or ())}
    taken |= {"--" + p.name.replace("_", "-") for p in own}
    generated = []
    for knob in agent_knobs(skip=skip):
        if knob.flag in taken:
            continue
        kinds = ", ".join(kind for kind, _ in knob.configs)
        help_text = f"{knob.help or knob.field} (default {knob.default_text()}; {kinds} agents)"
        annotation: Any
        if knob.kind == "bool":
            flag = f"{knob.flag}/--no-{knob.flag[2:]}"
            option = typer.Option(flag, help=help_text, rich_help_panel="Method knobs", show_default=False)
            annotation = Annotated[bool | None, option]
        else:
            metavar = {"int": "INTEGER", "float": "NUMBER", "ints": "N,N,..", "strs": "A,B,.."}.get(knob.kind, "TEXT")
            option = typer.Option(
                knob.flag, help=help_text, rich_help_panel="Method knobs", metavar=metavar, show_default=False
            )
            annotation = Annotated[str | None, option]
        generated.append(
            inspect.Parameter(
                KNOB_PREFIX + knob.field, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=annotation
            )
        )

    @functools.wraps(command)
    def wrapper(**options):
        given = {name: options.pop(name) for name in list(options) if name.startswith(KNOB_PREFIX)}
        knobs = {name.removeprefix(KNOB_PREFIX): str(v) for name, v in given.items() if v is not None}
        return command(**options, knobs=knobs)

    wrapper.__signature__ = inspect.Signature([*own, *generated])  # type: ignore[attr-defined]
    wrapper.__annotations__ = {}
    return wrapper


_EXPLORE_PANELS = {
    **dict.fromkeys(
        ("out", "steps", "preset", "n_objects", "seed", "world", "episode_length", "oracle", "frames", "resume"), "Run"
    ),
    **dict.fromkeys(
        ("model", "describer", "explorer", "verifier", "timeout", "retries", "scene_as_text", "image_size"), "Model"
    ),
    **dict.fromkeys(("max_failed_cycles", "max_calls", "max_cost"), "Limits"),
}
_EXPLORE_FIELDS = (
    "model", "describer", "explorer", "verifier", "tools", "use_memory", "use_verifier", "max_skills", "lookahead",
    "history", "tau", "max_replans", "pretrain_steps", "model_timeout", "model_retries", "max_failed_cycles",
    "max_calls", "max_cost", "scene_as_text", "image_size",
)  # fmt: skip
"""The agent fields `ive explore`'s own options set."""

app.command("explore")(_with_knobs(explore, _EXPLORE_PANELS, _EXPLORE_FIELDS))


def _failure_counts(target: Path | None) -> dict | None:
    """What the run in `target` recorded of its failures (`ive.runs.summary.failure_counts`), or None."""
    from ive.runs.recorder import STORE_FILE
    from ive.runs.store import RunStore, RunStoreError
    from ive.runs.summary import failure_counts

    if target is None or not (target / STORE_FILE).is_file():
        return None
    try:
        with RunStore.open(target / STORE_FILE) as store:
            return failure_counts(store)
    except RunStoreError:
        return None


def _failures_line(m) -> str:
    """Skill failures and, when there were model calls, model failures beside them."""
    line = f"{m['interactions']} interactions, {m['failures']} failed skills"
    if m.get("model_calls"):
        line += (
            f"; model: {m['model_calls']} calls, {m['failed_model_calls']} failed, "
            f"{m.get('model_fallback_cycles', 0)} fallback cycles (no usable plan)"
        )
    return line


def _banner(config, target: Path, resuming: bool) -> None:
    from ive.methods import LoopAgent, method_for, method_name

    verb = "resuming" if resuming else "exploring"
    agent = config.agent
    limits = ""
    if isinstance(agent, LoopAgent) and agent.explorer == "random":
        brain = "random tool selector"
    elif isinstance(agent, LoopAgent) and agent.backends:
        used = {m: v for m, v in agent.modules.items() if v != "none"}
        if agent.model and set(agent.backends) == set(used):
            brain = f"model [cyan]{escape(agent.model)}[/]"
        else:
            brain = ", ".join(
                f"{m} [cyan]{escape(v)}[/]" if m in agent.backends else f"{m} {v} (offline)" for m, v in used.items()
            )
        stops = [f"{agent.max_calls:,} model calls" if agent.max_calls else "", _usd(agent.max_cost)]
        limits = f"; stops at {' or '.join(x for x in stops if x)}" if any(stops) else ""
    elif type(agent) is LoopAgent and agent.explorer == "symbolic":
        brain = "[yellow]offline symbolic reasoner (no VLM)[/]"
    elif type(agent) is LoopAgent:
        brain = f"offline {agent.explorer} explorer (no VLM)"
    elif not config.offline:
        brain = f"model [cyan]{escape(str(agent.model_label))}[/]"
    elif agent.kind == "rl":
        brain = "SAC with an intrinsic reward (no VLM)"
    else:  # a plugin's method (a loop of its own, or no loop at all): what its registration says it is
        brain = f"{escape(method_for(agent).description or agent.kind)} (offline, no VLM)"
    views = f"; {agent.model_views_label}" if getattr(agent, "model_views_label", "") else ""
    console.print(
        f"ive: {verb} [bold]{escape(method_name(agent))}[/] on {config.world.scene}, {config.steps} interactions, "
        f"seed {config.seed}; {brain}{limits}{views}\nrun directory: {target}",
        highlight=False,
        soft_wrap=True,
    )


def _model_views(scene_as_text: bool, image_size: str | None) -> dict:
    """The loop's knobs for what a model is shown (`LoopAgent.scene_as_text`, `image_size`), as given."""
    from ive.runs.config import ConfigError
    from ive.world import parse_image_size

    knobs: dict = {"scene_as_text": True} if scene_as_text else {}
    if image_size is not None:
        try:
            knobs["image_size"] = parse_image_size(image_size)
        except ValueError as error:
            raise ConfigError(f"--image-size: {error}") from None
    return knobs


def _usd(value: float | None) -> str:
    from ive.methods.loop import usd

    return "" if value is None else usd(value)


class _progress:
    """A Rich progress bar fed by the library's progress callback (with model calls, tokens and cost so far
    for a run with a model)."""

    def __init__(self, total: int, models: bool = False) -> None:
        columns = [TextColumn("[bold]steps"), BarColumn(), MofNCompleteColumn()]
        columns.append(TextColumn("unique graphs {task.fields[unique]}  failures {task.fields[failures]}"))
        if models:
            columns.append(
                TextColumn("model calls {task.fields[calls]}  tokens {task.fields[tokens]}  {task.fields[cost]}")
            )
        self.bar = Progress(
            *columns, TimeElapsedColumn(), TimeRemainingColumn(), console=console, disable=not sys.stderr.isatty()
        )
        self.task = self.bar.add_task("explore", total=total, unique=0, failures=0, calls=0, tokens=0, cost="")

    def __enter__(self):
        self.bar.start()
        return self.update

    def __exit__(self, *exc: object) -> None:
        self.bar.stop()

    def update(self, progress) -> None:
        self.bar.update(
            self.task,
            completed=progress.step,
            unique=progress.unique_graphs,
            failures=progress.failures,
            calls=f"{progress.model_calls:,}",
            tokens=f"{progress.tokens:,}",
            cost="cost " + _usd(progress.cost_usd) if progress.cost_usd is not None else "",
        )


def _print_result(result, config=None) -> None:
    m = result.metrics
    model = ""
    if m.get("model_calls"):
        cost = m.get("cost_usd")
        model = (
            f"; model: {m['model_calls']} calls, {m['failed_model_calls']} failed, "
            f"{m.get('model_fallback_cycles', 0)} fallback cycles (no usable plan), "
            f"{m.get('prompt_tokens', 0) + m.get('completion_tokens', 0):,} tokens"
            + (f", {_usd(cost)}" if cost is not None else "")
        )
    if result.stopped:
        which = "cost" if result.stopped.startswith("max-cost") else "call"
        total = f" of {config.steps}" if config is not None else ""
        console.print(
            f"[bold yellow]stopped at the {which} limit:[/] {escape(result.stopped)}, after "
            f"{m['interactions']}{total} interactions",
            highlight=False,
            soft_wrap=True,
        )
    console.print(
        f"{'stopped' if result.stopped else 'done'}: {m['interactions']} interactions, "
        f"{m['unique_scene_graphs']} unique scene graphs, entropy {m['state_entropy']:.2f} nats, "
        f"{m['failures']} failed skills{model}, {m['wall_s']:.1f} s",
        highlight=False,
        soft_wrap=True,
    )
    typer.echo(f"run:     {result.out}")
    typer.echo(f"metrics: {result.out / 'metrics.json'}")
    for plot in result.plots:
        typer.echo(f"plot:    {plot}")
    if result.stopped:
        flag = "--max-cost" if result.stopped.startswith("max-cost") else "--max-calls"
        console.print(
            f"continue with: ive explore --resume {result.out} {flag} HIGHER", highlight=False, soft_wrap=True
        )


def compare(
    out: Annotated[
        Path, typer.Option(help="Comparison directory; each run goes to OUT/<method>/seed<k>/. Rerun to resume.")
    ],
    methods: Annotated[
        str,
        typer.Option(
            help="Comma-separated methods: ive, random, no-memory, no-verifier, rule, sac-rnd, sac-re3 (extra 'rl'); "
            "ablations combine with '+'; model backends follow '@', one for every module (ive@gpt-4o, "
            "ive@ollama:qwen2.5vl, ive@replay:DIR) or per module (ive@explorer=gpt-4o, "
            "ive@describer=ollama:qwen2.5vl,explorer=gpt-4o)."
        ),
    ] = "ive,random",
    seeds: Annotated[str, typer.Option(help="A count (3: seeds 0-2), a list (0,4,7) or a range (5-9).")] = "3",
    steps: Annotated[int, typer.Option(help="Interactions per run (the paper: 400 for vima5, 250 for vima4).")] = 400,
    preset: Annotated[
        str, typer.Option(help="Scene preset: one of `ive list presets` (vima5, vima4, tangram), or 'none': random.")
    ] = "vima5",
    workers: Annotated[int, typer.Option(help="Runs in parallel in local processes (0: one by one in this one).")] = 2,
    ray: Annotated[
        bool, typer.Option("--ray", help="Run the jobs as Ray tasks (extra 'ray'): local, or at --ray-address.")
    ] = False,
    ray_address: Annotated[
        str | None, typer.Option(help="Ray cluster address (e.g. 'auto', ray://HOST:10001); implies --ray.")
    ] = None,
    frames: Annotated[bool, typer.Option(help="Save both camera views of every interaction (for reports).")] = False,
    episode_length: Annotated[int, typer.Option(help="Interactions per episode before a new seeded layout.")] = 100,
    n_objects: Annotated[int, typer.Option(help="Objects in a random scene (preset 'none'), 3-8.")] = 5,
    oracle: Annotated[
        str | None,
        typer.Option(
            help="Evaluation oracle (`ive list oracles`): the preset's (tangram for --preset tangram), else coarse.",
            show_default=False,
        ),
    ] = None,
    pretrain_steps: Annotated[
        int, typer.Option(help="RL baselines only: reward-free training steps before the recorded budget.")
    ] = 0,
    report: Annotated[bool, typer.Option(help="Write OUT/report.html when done.")] = True,
    runs: Annotated[
        list[Path] | None,
        typer.Option(
            "--runs",
            help="A finished run directory to include as it is (e.g. a person's `ive play` session), or a study "
            "directory (`ive play --study`: its finished sessions, grouped by mode); repeat it.",
        ),
    ] = None,
    oracles: Annotated[
        bool, typer.Option(help="Evaluate every run under every evaluation oracle, with sampled empowerment.")
    ] = True,
    empowerment_states: Annotated[
        int, typer.Option(help="Visited states per run to sample empowerment from (0 skips it).")
    ] = 16,
    max_calls: Annotated[
        str | None,
        typer.Option(
            help="Per run of a method with a model: stop it after the interaction in which its model calls reach N.",
            metavar="N",
        ),
    ] = None,
    max_cost: Annotated[
        float | None,
        typer.Option(
            help="Per run of a method with a model: stop it after the interaction in which its calls' cost at list "
            "price reaches USD.",
            metavar="USD",
        ),
    ] = None,
    scene_as_text: Annotated[
        bool, typer.Option("--scene-as-text", help="Methods with a model: text-only, no images (as ive explore).")
    ] = False,
    image_size: Annotated[
        str | None,
        typer.Option(help="Methods with a model: the size of the views they are shown (as explore).", metavar="HxW"),
    ] = None,
    downstream: Annotated[
        bool,
        typer.Option(
            "--downstream",
            help="Then run the downstream protocol (world models, goal-conditioned policies, baselines) on the runs "
            "(extra 'learn'), into OUT/downstream; as `ive downstream compare OUT`.",
        ),
    ] = False,
    downstream_tiny: Annotated[
        bool, typer.Option("--downstream-tiny", help="With --downstream: the CI sizes (about a minute per run).")
    ] = False,
    knobs: dict[str, str] | None = None,
) -> None:
    """Run several methods over several seeds, then write a table (Markdown, CSV) and the paper's figures.

    Finished runs are skipped and interrupted ones resumed, so rerunning the same command resumes a
    comparison. A failed run is reported and leaves the others be. A run stopped at --max-calls or
    --max-cost is left out of the table; rerun with a higher limit to finish it. With --downstream the
    downstream models are trained after the runs (resumable too) and join the table and the report.
    """
    from ive.compare import CompareError, parse_methods, parse_seeds
    from ive.compare import compare as run_compare
    from ive.runs.config import ConfigError

    if downstream:  # the extra is checked before hours of runs, not after them
        from ive.downstream import DownstreamError
        from ive.downstream.config import require

        try:
            require()
        except DownstreamError as error:
            _fail(f"--downstream: {error}")
    try:
        limits = _limits(max_calls, max_cost)
        method_list = parse_methods(methods)
        seed_spec = parse_seeds(seeds)
        _warn_unenforced(method_list, limits)
        with _JobProgress() as update:
            result = run_compare(
                method_list,
                seed_spec,
                steps,
                preset=None if preset == "none" else preset,
                out=out,
                workers=workers,
                use_ray=ray or ray_address is not None,
                ray_address=ray_address,
                save_frames=frames,
                episode_length=episode_length,
                on_progress=update,
                options={
                    "n_objects": n_objects,
                    **({"oracle": oracle} if oracle is not None else {}),
                    **limits,
                    **_model_views(scene_as_text, image_size),
                    **_read_knobs(knobs or {}),
                },
                rl_pretrain_steps=pretrain_steps,
                oracles=oracles,
                empowerment_states=empowerment_states,
                runs=runs or (),
            )
    except (CompareError, ConfigError) as error:
        _fail(str(error))
    except KeyboardInterrupt:
        console.print("\ninterrupted; rerun the same command to resume")
        raise typer.Exit(code=130) from None
    typer.echo(result.table_md.read_text())
    for path in (result.table_md, result.table_csv, *result.figures):
        typer.echo(f"wrote:   {path}")
    if downstream and not result.failed:
        _compare_downstream(out, downstream_tiny)
    if report:
        from ive.report import write_report

        typer.echo(f"report:  {write_report(out)}")
    for job in (j for j in result.jobs if j.status == "stopped"):
        console.print(f"[bold yellow]stopped:[/] {job.method} seed {job.seed}: {escape(job.error)}", highlight=False)
    if result.failed:
        for job in result.failed:
            first_line = (job.error or "failed").splitlines()[0]
            console.print(f"[bold red]failed:[/] {job.method} seed {job.seed}: {first_line}", highlight=False)
        console.print(f"rerun to retry; details in {out / 'comparison.json'}")
        raise typer.Exit(code=1)


_COMPARE_PANELS = {
    **dict.fromkeys(("out", "methods", "seeds", "runs"), "What to compare"),
    **dict.fromkeys(("steps", "preset", "episode_length", "n_objects", "oracle", "frames"), "Each run"),
    **dict.fromkeys(("workers", "ray", "ray_address"), "Where it runs"),
    **dict.fromkeys(("max_calls", "max_cost", "scene_as_text", "image_size"), "Methods with a model"),
    **dict.fromkeys(("report", "oracles", "empowerment_states", "downstream", "downstream_tiny"), "Afterwards"),
}
_COMPARE_FIELDS = ("pretrain_steps", "max_calls", "max_cost", "scene_as_text", "image_size")
"""The agent fields `ive compare`'s own options set."""


def _register_compare() -> None:
    """`ive compare`, offering no knob that tells methods apart (`identity_fields`): a comparison names those
    in its methods (``rule``, ``no-memory``, ``ive@gpt-4o``), not as options."""
    from ive.methods.registry import identity_fields

    app.command("compare")(_with_knobs(compare, _COMPARE_PANELS, (*_COMPARE_FIELDS, *sorted(identity_fields()))))


_register_compare()


def _compare_downstream(out: Path, tiny: bool) -> None:
    """`ive compare --downstream`: the downstream models of every finished run of the comparison in `out`."""
    from ive.downstream.cli import downstream_compare

    downstream_compare(out, tiny=tiny)


def _warn_unenforced(methods: list[str], limits: dict) -> None:
    """A warning for each method with a model whose limits `ive.methods.loop.unenforced_limits` cannot enforce."""
    from ive.compare import method_agent
    from ive.methods.loop import unenforced_limits

    for method in methods if limits else ():
        agent = method_agent(method)
        if getattr(agent, "models", ()):
            for note in unenforced_limits(agent.replace(**limits)):
                console.print(
                    f"[bold yellow]warning:[/] {escape(method)}: {escape(note)}", highlight=False, soft_wrap=True
                )


class _JobProgress:
    """One Rich progress task per (method, seed) job, fed by `ive.compare`'s job updates."""

    def __init__(self) -> None:
        self.bar = Progress(
            TextColumn("{task.description:<24}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            console=console,
            disable=not sys.stderr.isatty(),
        )
        self.tasks: dict[tuple[str, int], TaskID] = {}

    def __enter__(self):
        self.bar.start()
        return self.update

    def __exit__(self, *exc: object) -> None:
        self.bar.stop()

    def update(self, job) -> None:
        key = (job.method, job.seed)
        if key not in self.tasks:
            self.tasks[key] = self.bar.add_task(f"{job.method} seed {job.seed}", total=job.total or None, status="")
        self.bar.update(self.tasks[key], completed=job.step, total=job.total or None, status=job.status)


@app.command("report")
def report_command(
    path: Annotated[
        Path,
        typer.Argument(
            help="A run directory (ive explore), a comparison one (ive compare) or a study (ive play --study)."
        ),
    ],
    runs: Annotated[bool, typer.Option(help="For a comparison, also write each run's report and link it.")] = False,
) -> None:
    """Write a self-contained HTML report (metrics, figures, step-by-step timeline) that opens from disk.

    A study directory (`ive play --study`: STUDY/<mode>/<participant>/) has its table rewritten from the
    sessions now on disk first, so its report groups every participant by mode."""
    from ive.compare import CompareError
    from ive.play.study import is_study, write_study_index
    from ive.report import ReportError, write_report

    try:
        if is_study(path):
            write_study_index(path)
        typer.echo(str(write_report(path, runs=runs)))
    except (ReportError, CompareError, OSError) as error:
        _fail(str(error))


@runs_app.command("steps")
def runs_steps(run_dir: Annotated[Path, typer.Argument(help="A run directory written by `ive explore`.")]) -> None:
    """Print a run's interactions as JSON lines (step, episode, graphs, poses, skills, outcomes; for a person's
    run, think_s: the seconds they thought before the command whose first interaction this is)."""
    from ive.runs.recorder import STORE_FILE
    from ive.runs.store import RunStore, RunStoreError

    try:
        with RunStore.open(run_dir / STORE_FILE) as store:
            steps = list(store.steps())
            think = {cycle.cycle: cycle.record.get("think_s") for cycle in store.cycles()}
    except RunStoreError as error:
        _fail(str(error))
    except (sqlite3.DatabaseError, ValueError) as error:  # rows that do not read: a damaged store
        _fail(f"{run_dir / STORE_FILE} is damaged: {error}")
    for step in steps:
        record = {
            "step": step.step,
            "episode": step.episode,
            "cycle": step.cycle,
            "agent_graph": step.agent_graph,
            "eval_graph": step.eval_graph,
            "poses": {name: pose.to_dict() for name, pose in step.poses.items()},
            "skills": [step.skill],
            "outcomes": [step.outcome],
            "action": step.action_key,
            "think_s": think.pop(step.cycle, None),  # once per command: its first interaction
        }
        typer.echo(json.dumps(record))


@runs_app.command("attempts")
def runs_attempts(
    run_dir: Annotated[Path, typer.Argument(help="A person's run directory written by `ive play`.")],
) -> None:
    """Print a person's study log as JSON lines: every attempt (rejected ones with their error, the think time
    before each, typed or clicked), every start, pause, resume and the end, with seconds of play so far."""
    from ive.methods.human import study_log
    from ive.runs.recorder import STORE_FILE
    from ive.runs.store import RunStore, RunStoreError

    try:
        with RunStore.open(run_dir / STORE_FILE) as store:
            events = study_log(store)
    except RunStoreError as error:
        _fail(str(error))
    except (sqlite3.DatabaseError, ValueError) as error:  # rows that do not read: a damaged store
        _fail(f"{run_dir / STORE_FILE} is damaged: {error}")
    if not events:
        _fail(f"{run_dir} holds no study log: it is not a person's session of `ive play` (or it never started)")
    for event in events:
        typer.echo(json.dumps(event))


@runs_app.command("evaluate")
def runs_evaluate(
    run_dir: Annotated[Path, typer.Argument(help="A run directory written by `ive explore` (finished or not).")],
    oracle: Annotated[
        list[str] | None,
        typer.Option(help="Oracle to evaluate under (repeat it; default: every one that applies to the run's scene)."),
    ] = None,
    empowerment_states: Annotated[
        int, typer.Option(help="Visited states to estimate sampled empowerment from (0 skips it).")
    ] = 16,
    empowerment_skills: Annotated[int, typer.Option(help="Skills executed from each sampled state.")] = 12,
) -> None:
    """Recompute a run's metrics under other evaluation oracles, and its sampled empowerment, from its logged poses.

    Nothing is rerun: each logged state is put back in a world of the run's kind. The results go into
    the run's metrics.json (keys "oracles" and "empowerment_sampled") and are printed as a table.
    """
    from ive.methods.evaluate import EvaluationError, evaluate
    from ive.runs.config import ConfigError
    from ive.runs.store import RunStoreError

    if empowerment_states < 0 or empowerment_skills < 1:
        _fail("--empowerment-states must be at least 0 and --empowerment-skills at least 1")
    try:
        result = evaluate(
            run_dir, oracle or None, empowerment_states=empowerment_states, empowerment_skills=empowerment_skills
        )
    except (EvaluationError, ConfigError, RunStoreError, ValueError) as error:
        _fail(str(error))
    sampled = result.get("empowerment_sampled", {}).get("by_oracle", {})
    typer.echo("| oracle | unique scene graphs | entropy (nats) | empowerment, count-based | empowerment, sampled |")
    typer.echo("|---|---:|---:|---:|---:|")
    for name, metrics in result["oracles"].items():
        count = metrics["empowerment"]
        cells = [
            str(metrics["unique_scene_graphs"]),
            f"{metrics['state_entropy']:.3f}",
            "-" if count is None else f"{count:.3f}",
            "-" if sampled.get(name) is None else f"{sampled[name]:.3f}",
        ]
        typer.echo(f"| {name} | " + " | ".join(cells) + " |")
    if sampled:
        done = result["empowerment_sampled"]
        typer.echo(f"sampled empowerment: {done['states']} states x {done['skills_per_state']} skills each")


@sim_app.command("snapshot")
def sim_snapshot(
    out: Annotated[Path, typer.Option(help="Directory for the PNG files.")] = Path("snapshot"),
    preset: Annotated[str, typer.Option(help="Scene preset, one of `ive list presets`.")] = "vima5",
    seed: Annotated[int, typer.Option(help="Layout seed.")] = 0,
) -> None:
    """Save the top and front views (and the labelled grid overlay) of a scene as PNG."""
    from ive.sim import SceneError, save_snapshot

    try:
        paths = save_snapshot(out, preset=preset, seed=seed)
    except (SceneError, ValueError) as error:
        _fail(str(error))
    for path in paths:
        typer.echo(str(path))


def _register_play_commands() -> None:
    from ive.play.cli import play, view

    app.command("play")(play)
    app.command("view")(view)


_register_play_commands()


def _register_downstream_commands() -> None:
    from ive.downstream.cli import downstream_app, export

    app.command("export")(export)
    app.add_typer(downstream_app, name="downstream")


_register_downstream_commands()


@app.command("list")
def list_command(
    what: Annotated[
        str | None,
        typer.Argument(help="methods, tools, vocabularies, worlds, oracles, models, presets or shapes (default: all)."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per entry instead of tables.")] = False,
) -> None:
    """List what ive knows by name: the methods, tools, the agent's relation vocabularies, worlds, oracles, model
    backends, tabletop presets and shapes a command or config can name, where each came from (built in, or the
    plugin that registered it) and what it is, in one line.

    Plugins (IVE_PLUGINS, `ive.plugins` entry points) are loaded first, so what they add is listed too."""
    from rich.table import Table

    from ive.methods.listing import registries

    known = registries()
    if what is not None and what not in known:
        _fail(f"ive list takes one of {', '.join(known)}; got {what!r}")
    chosen = {what: known[what]} if what is not None else known
    if as_json:
        for name, registry in chosen.items():
            for entry in registry.entries():
                typer.echo(json.dumps({"registry": name, "name": entry.name, "origin": entry.origin, "doc": entry.doc}))
        return
    out = Console()
    for name, registry in chosen.items():
        table = Table(title=f"{name} ({len(registry)})", title_justify="left", show_edge=False)
        table.add_column("name", style="bold", no_wrap=True)
        table.add_column("from", no_wrap=True)
        table.add_column(registry.kind if name != "models" else "spec")
        for entry in registry.entries():
            table.add_row(escape(entry.name), escape(entry.origin), escape(entry.doc))
        out.print(table)
        out.print()


@app.command()
def version() -> None:
    """Print the installed version."""
    from ive import __version__

    typer.echo(__version__)


def _prose(doc: str) -> str:
    """A command's docstring as help text: each paragraph of prose on one line, so the terminal wraps it at its
    width (a paragraph holding a list or indented lines, an example, keeps its lines)."""
    import inspect

    paragraphs = inspect.cleandoc(doc).split("\n\n")
    kept = ("-", "*", " ", "$", "ive ")
    return "\n\n".join(
        p if any(line.startswith(kept) for line in p.splitlines()[1:]) else " ".join(p.split()) for p in paragraphs
    )


def _unwrap_help(typer_app: typer.Typer) -> None:
    for info in typer_app.registered_commands:
        doc = info.help or (info.callback.__doc__ if info.callback else None)
        if doc:
            info.help = _prose(doc)
    for group in typer_app.registered_groups:
        if group.typer_instance is not None:
            _unwrap_help(group.typer_instance)


_unwrap_help(app)


if __name__ == "__main__":
    app()

"""The downstream commands: `export` (``ive export RUN_DIR --format lerobot``) and the `downstream_app` Typer app
(``ive downstream run | wm | bc | compare``), each a thin layer over one library call, drawn with Rich.

`ive.cli` registers them (``ive export``, ``ive downstream``); ``ive compare --downstream`` calls
`downstream_compare`. Bad input is a one-line error and exit code 2; Ctrl-C says how to resume (rerun).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console(stderr=True)

downstream_app = typer.Typer(
    help="Learn from explorers' experience: a world model and a goal-conditioned policy (extra 'learn').",
    no_args_is_help=True,
)


def _fail(message: str) -> None:
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False)
    raise typer.Exit(code=2)


@contextmanager
def _errors() -> Iterator[None]:
    from ive.runs.config import ConfigError

    from .config import DownstreamError

    try:
        yield
    except (DownstreamError, ConfigError) as error:
        _fail(str(error))
    except KeyboardInterrupt:
        console.print("\ninterrupted; rerun the same command to resume from the last checkpoint")
        raise typer.Exit(code=130) from None


class _Stages:
    """One Rich progress bar per stage (encoder, each explorer's predictor, decoder, policies, tests)."""

    def __init__(self) -> None:
        self.bar = Progress(
            TextColumn("{task.description:<30}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[unit]} {task.fields[loss]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            disable=not sys.stderr.isatty(),
        )
        self.tasks: dict[str, Any] = {}

    def __enter__(self):
        self.bar.start()
        return self.update

    def __exit__(self, *exc: object) -> None:
        self.bar.stop()

    def update(self, progress) -> None:
        loss = f"loss {progress.loss:.4f}" if progress.loss is not None else ""
        if progress.stage not in self.tasks:
            self.tasks[progress.stage] = self.bar.add_task(progress.stage, total=progress.total, unit="", loss="")
        self.bar.update(
            self.tasks[progress.stage], completed=progress.done, total=progress.total, unit=progress.unit, loss=loss
        )


def _train_dirs(train: list[Path] | None, runs: list[Path] | None) -> list[Path]:
    dirs = [*(train or []), *(runs or [])]
    if not dirs:
        _fail("no run directory: pass --train RUN_DIR [RUN_DIR ...]")
    return dirs


TRAIN_HELP = "Run directories (ive explore / ive compare), one model each; --train A B C or repeat --train."


# --- ive export ---------------------------------------------------------------------------------------------


def export(
    run_dir: Annotated[Path, typer.Argument(help="A run directory written by `ive explore`.")],
    out: Annotated[Path, typer.Option(help="Dataset root to write (must be empty or new).")],
    format: Annotated[str, typer.Option("--format", help="Dataset format: lerobot (LeRobot v3.0).")] = "lerobot",
    video: Annotated[bool, typer.Option("--video", help="Store the views as AV1 videos instead of PNGs.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace what is in --out.")] = False,
) -> None:
    """Export a run as a LeRobot v3.0 dataset: both views, the pick-place action, the skill as the task, scene
    graphs and success flags (frames are rendered from the logged poses when the run saved none)."""
    from .export import export_lerobot

    if format != "lerobot":
        _fail(f"unknown export format {format!r}; expected 'lerobot'")
    with _errors(), _Stages() as update:
        result = export_lerobot(run_dir, out, video=video, overwrite=overwrite, on_progress=update)
    typer.echo(f"wrote {result.episodes} episodes, {result.frames} frames, {result.tasks} tasks to {result.out}")
    backend = ', video_backend="pyav"' if video else ""
    typer.echo(f'load it: LeRobotDataset("ive/{result.out.name}", root="{result.out}"{backend})')


# --- ive downstream run | wm | bc | compare ------------------------------------------------------------------

METHODS_HELP = "Explorers to run (ive compare names), comma-separated; '' for none (then give --runs or --comparison)."


def _protocol_config(
    tiny: bool, config_file: Path | None, changes: dict[str, Any], learners: tuple[str, ...] | None = None
) -> Any:
    from dataclasses import replace

    from .protocol import ProtocolConfig

    if config_file is not None:
        try:
            record = json.loads(config_file.read_text())
        except (OSError, json.JSONDecodeError) as error:
            _fail(f"cannot read {config_file}: {error}")
        base = ProtocolConfig(**record.get("config", record))
    else:
        base = ProtocolConfig.tiny() if tiny else ProtocolConfig()
    changes = {k: v for k, v in changes.items() if v is not None}
    if learners is not None:
        changes["bc"] = replace(base.bc, learners=learners)
    return replace(base, **changes) if changes else base


def _run(
    config: Any, out: Path, runs: list[Path] | None = None, comparison: Path | None = None, report_only: bool = False
) -> None:
    from .config import require
    from .protocol import run_protocol

    with _errors():
        require()  # before anything runs: a missing extra is named with its install command
        with _Stages() as update:
            result = run_protocol(config, out, runs or (), comparison, update, report_only=report_only)
    typer.echo((result.out / "downstream.md").read_text())
    for path in result.files:
        typer.echo(f"wrote:   {path}")
    if result.failed:
        for key, error in result.failed.items():
            console.print(f"[bold red]failed:[/] {key}: {escape(error.splitlines()[0] if error else '')}")
        console.print(f"{len(result.failed)} jobs failed; rerun the same command to retry them")
        raise typer.Exit(code=1)


@downstream_app.command("run")
def run(
    out: Annotated[Path, typer.Option(help="Output directory (rerun with the same one to resume).")],
    methods: Annotated[str | None, typer.Option(help=METHODS_HELP)] = None,
    seeds: Annotated[int | None, typer.Option(help="Explorer seeds 0..N-1.")] = None,
    train_seeds: Annotated[int | None, typer.Option(help="Training seeds per explorer run and budget.")] = None,
    steps: Annotated[int | None, typer.Option(help="Interactions per explorer run.")] = None,
    budget: Annotated[
        int | None, typer.Option(help="Executed transitions per explorer (capped by the fewest).")
    ] = None,
    runs: Annotated[
        list[Path] | None, typer.Option("--runs", help="More run directories (people's ive play sessions, ...).")
    ] = None,
    comparison: Annotated[Path | None, typer.Option(help="Use this comparison's runs instead of running.")] = None,
    tasks: Annotated[str | None, typer.Option(help="wm, bc or wm,bc.")] = None,
    learners: Annotated[
        str | None, typer.Option(help="Policies to train, some of spatial,diffusion,retrieval (default: all).")
    ] = None,
    workers: Annotated[int | None, typer.Option(help="Processes that run jobs (both cores: 2).")] = None,
    test_seed: Annotated[int | None, typer.Option(help="Fixes every test set (independent of other seeds).")] = None,
    control: Annotated[
        bool | None, typer.Option("--control/--no-control", help="Train on the planner's demonstrations too.")
    ] = None,
    tiny: Annotated[bool, typer.Option("--tiny", help="CI sizes: every path in a few minutes.")] = False,
    report_only: Annotated[
        bool, typer.Option("--report-only", help="Train nothing: the tables of the jobs finished so far.")
    ] = False,
    config_file: Annotated[Path | None, typer.Option("--config", help="A protocol.json (or its config).")] = None,
) -> None:
    """The downstream protocol (the paper's Tables 1 and 2): run the explorers, fix the test sets, train a world
    model and the policies on every run at equal budgets over seeds, test them beside chance, oracle replay and
    the positive control, and write the tables (OUT/downstream.md) and figures. Resumable."""
    from ive.methods.knobs import comma_list

    changes = {
        "methods": comma_list(methods) if methods is not None else None, "seeds": seeds, "train_seeds": train_seeds,
        "steps": steps, "budget": budget, "tasks": comma_list(tasks) if tasks else None, "workers": workers,
        "test_seed": test_seed, "control": control,
    }  # fmt: skip
    with _errors():
        config = _protocol_config(tiny, config_file, changes, comma_list(learners) if learners is not None else None)
    _run(config, out, runs, comparison, report_only)


def _half(task: str, doc: str) -> None:
    """Register ``ive downstream TASK``: the `task` half of the protocol on given run directories."""

    def command(
        out: Annotated[Path, typer.Option(help="Output directory (rerun with the same one to resume).")],
        train: Annotated[list[Path] | None, typer.Option("--train", help=TRAIN_HELP)] = None,
        runs: Annotated[list[Path] | None, typer.Argument(help="More run directories.", show_default=False)] = None,
        tiny: Annotated[bool, typer.Option("--tiny", help="CI sizes: trains and tests in about a minute.")] = False,
        budget: Annotated[
            int | None, typer.Option(help="Executed transitions per explorer (capped by the fewest).")
        ] = None,
        train_seeds: Annotated[int | None, typer.Option(help="Training seeds per run.")] = None,
        workers: Annotated[int | None, typer.Option(help="Processes that run jobs.")] = None,
    ) -> None:
        dirs = _train_dirs(train, runs)
        changes = {"budget": budget, "train_seeds": train_seeds, "workers": workers}
        with _errors():
            config = _protocol_config(tiny, None, {"methods": (), "tasks": (task,), **changes})
        _run(config, out, dirs)

    command.__doc__ = doc
    downstream_app.command(task)(command)


_half(
    "wm",
    """The world-model half of the protocol on given runs: one shared encoder and decoder, a predictor per run and
    training seed, tested on the neutral, structured and held-out-behaviour sets beside copying and shuffled
    actions.""",
)
_half(
    "bc",
    """The policy half of the protocol on given runs: spatial action maps, the Diffusion Policy and retrieval,
    goal-conditioned and goal-free, tested on each run's fixed initial scene and on unseen layouts beside chance,
    oracle replay and the planner-demonstration control.""",
)


@downstream_app.command("compare")
def compare(
    comparison: Annotated[Path, typer.Argument(help="A comparison directory written by `ive compare`.")],
    tasks: Annotated[str, typer.Option(help="wm, bc or wm,bc.")] = "wm,bc",
    tiny: Annotated[bool, typer.Option("--tiny", help="CI sizes.")] = False,
    out: Annotated[Path | None, typer.Option(help="Where to write (default COMPARISON/downstream).")] = None,
) -> None:
    """The protocol on every finished run of a comparison; tables per method."""
    downstream_compare(comparison, tasks, tiny, out)


def downstream_compare(comparison: Path, tasks: str = "wm,bc", tiny: bool = False, out: Path | None = None) -> None:
    """`ive downstream compare` (and ``ive compare --downstream``): the protocol on a comparison's runs."""
    from ive.methods.knobs import comma_list

    with _errors():
        config = _protocol_config(tiny, None, {"methods": (), "tasks": comma_list(tasks)})
    _run(config, out or Path(comparison) / "downstream", comparison=Path(comparison))

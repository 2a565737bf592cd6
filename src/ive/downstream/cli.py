"""The downstream commands: `export` (``ive export RUN_DIR --format lerobot``) and the `downstream_app` Typer app
(``ive downstream wm | bc | compare``), each a thin layer over one library call, drawn with Rich.

`ive.cli` registers them (``ive export``, ``ive downstream``); ``ive compare --downstream`` calls
`downstream_compare`. Bad input is a one-line error and exit code 2; Ctrl-C says how to resume (rerun).
"""

from __future__ import annotations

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


def _config(kind: type, tiny: bool, config_file: Path | None, changes: dict[str, Any]) -> Any:
    from dataclasses import replace

    from .config import load_config

    base = load_config(kind, config_file) if config_file else (kind.tiny() if tiny else kind())
    changes = {k: v for k, v in changes.items() if v is not None}
    return replace(base, **changes) if changes else base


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


# --- ive downstream wm ------------------------------------------------------------------------------------------


@downstream_app.command("wm")
def wm(
    out: Annotated[Path, typer.Option(help="Output directory (rerun with the same one to resume).")],
    train: Annotated[list[Path] | None, typer.Option("--train", help=TRAIN_HELP)] = None,
    runs: Annotated[list[Path] | None, typer.Argument(help="More run directories.", show_default=False)] = None,
    tiny: Annotated[bool, typer.Option("--tiny", help="CI sizes: trains and tests in about a minute.")] = False,
    config_file: Annotated[Path | None, typer.Option("--config", help="A WMConfig as JSON (config.json).")] = None,
    budget: Annotated[int | None, typer.Option(help="Executed transitions per explorer (default: fewest).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seeds the neutral sets, initialisation and batches.")] = None,
    predictor_steps: Annotated[int | None, typer.Option(help="Predictor training steps.")] = None,
    decoder_steps: Annotated[int | None, typer.Option(help="Decoder training steps.")] = None,
    encoder_weights: Annotated[
        Path | None, typer.Option(help="An encoder.pt to reuse, or with --encoder dinov2 a dinov2_vits14 checkpoint.")
    ] = None,
    encoder: Annotated[str | None, typer.Option(help="Encoder kind: patch (pre-trained here) or dinov2.")] = None,
    lpips_weights: Annotated[Path | None, typer.Option(help="torchvision VGG16 weights, for LPIPS.")] = None,
    lpips_linear: Annotated[Path | None, typer.Option(help="LPIPS v0.1 linear layers (vgg.pth).")] = None,
) -> None:
    """Train a DINO-WM-style world model on each explorer's data and test them on one neutral held-out set:
    SSIM, PSNR, token MSE, the copy-the-frame-before baseline, the decoder's ceiling and a skill score."""
    from dataclasses import replace

    from .config import WMConfig, require

    dirs = _train_dirs(train, runs)
    with _errors():
        require()  # before importing torch: a missing extra is named with its install command
        from .wm import train_world_models

        config = _config(
            WMConfig, tiny, config_file,
            {"budget": budget, "seed": seed, "predictor_steps": predictor_steps, "decoder_steps": decoder_steps,
             "lpips_weights": _text(lpips_weights), "lpips_linear": _text(lpips_linear)},
        )  # fmt: skip
        if encoder is not None or encoder_weights is not None:
            kind = encoder or config.encoder.kind
            config = replace(config, encoder=replace(config.encoder, kind=kind, weights=_text(encoder_weights)))
        with _Stages() as update:
            result = train_world_models(dirs, out, config, update)
    typer.echo(result.table.read_text())
    typer.echo(f"figure:  {result.figure}")
    typer.echo(f"results: {result.out / 'wm_results.json'}")


# --- ive downstream bc ------------------------------------------------------------------------------------------


@downstream_app.command("bc")
def bc(
    out: Annotated[Path, typer.Option(help="Output directory (rerun with the same one to resume).")],
    train: Annotated[list[Path] | None, typer.Option("--train", help=TRAIN_HELP)] = None,
    runs: Annotated[list[Path] | None, typer.Argument(help="More run directories.", show_default=False)] = None,
    tiny: Annotated[bool, typer.Option("--tiny", help="CI sizes: trains and tests in about a minute.")] = False,
    config_file: Annotated[Path | None, typer.Option("--config", help="A BCConfig as JSON (config.json).")] = None,
    budget: Annotated[int | None, typer.Option(help="Executed transitions per explorer (default: fewest).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seeds the test scene, goals, training, sampling.")] = None,
    steps: Annotated[int | None, typer.Option(help="Training steps of each policy.")] = None,
    variants: Annotated[
        str | None, typer.Option(help="Policies to train: goal (goal-conditioned), free (no goal), or goal,free.")
    ] = None,
) -> None:
    """Train a goal-conditioned Diffusion Policy (and its goal-free variant) on each explorer's data and test
    them in the simulator: six goal images from one fixed scene, two trials each; achieved tasks without a goal."""
    from .bc_config import BCConfig
    from .config import require

    dirs = _train_dirs(train, runs)
    with _errors():
        require()
        from .bc import train_policies

        chosen = tuple(v.strip() for v in variants.split(",") if v.strip()) if variants else None
        config = _config(
            BCConfig, tiny, config_file, {"budget": budget, "seed": seed, "train_steps": steps, "variants": chosen}
        )
        with _Stages() as update:
            result = train_policies(dirs, out, config, update)
    typer.echo(result.table.read_text())
    typer.echo(f"figure:  {result.figure}")
    typer.echo(f"results: {result.out / 'bc_results.json'}")


# --- ive downstream compare -------------------------------------------------------------------------------------


@downstream_app.command("compare")
def compare(
    comparison: Annotated[Path, typer.Argument(help="A comparison directory written by `ive compare`.")],
    tasks: Annotated[str, typer.Option(help="wm, bc or wm,bc.")] = "wm,bc",
    tiny: Annotated[bool, typer.Option("--tiny", help="CI sizes.")] = False,
    out: Annotated[Path | None, typer.Option(help="Where to write (default COMPARISON/downstream).")] = None,
) -> None:
    """Train and test both downstream models on every finished run of a comparison; one table per method."""
    downstream_compare(comparison, tasks, tiny, out)


def downstream_compare(comparison: Path, tasks: str = "wm,bc", tiny: bool = False, out: Path | None = None) -> None:
    """`ive downstream compare` (and ``ive compare --downstream``): train, test, print the table and the files."""
    from .bc_config import BCConfig
    from .comparison import compare_downstream
    from .config import WMConfig

    chosen = [t.strip() for t in tasks.split(",") if t.strip()]
    with _errors(), _Stages() as update:
        wm_config = WMConfig.tiny() if tiny else WMConfig()
        bc_config = BCConfig.tiny() if tiny else BCConfig()
        result = compare_downstream(comparison, out, chosen, wm_config, bc_config, update)
    typer.echo(result.table.read_text())
    for path in result.files:
        typer.echo(f"wrote:   {path}")


def _text(path: Path | None) -> str | None:
    return str(path) if path is not None else None

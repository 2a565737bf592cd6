"""The `ive play` and `ive view` commands: plain Typer command functions, registered by `ive.cli`.

Each turns its options into library calls (`PlaySession`, `create_app`, `PlayServer`) and prints the
page's address; errors from bad input are one line and exit code 2. The server binds 127.0.0.1 only.
"""

from __future__ import annotations

import webbrowser
from datetime import datetime
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

console = Console(stderr=True)

DEFAULT_PORT = 8765


def _fail(message: str) -> None:
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False)
    raise typer.Exit(code=2)


def _check_port(port: int) -> None:
    from .server import check_port

    try:
        check_port(port)
    except ValueError as error:
        _fail(f"--port: {error}")


def play(
    mode: Annotated[
        str,
        typer.Option(
            help="novice: the action tools, free; expert: the action tools and objectives to reach; "
            "hand: objects moved by hand, no robot (the paper's three human baselines)."
        ),
    ] = "novice",
    out: Annotated[Path | None, typer.Option(help="Run directory (default: runs/<date>-human-<mode>).")] = None,
    preset: Annotated[str | None, typer.Option(help="Scene preset: vima5, vima4, or 'none' for random.")] = "vima5",
    n_objects: Annotated[int, typer.Option(help="Objects in a random scene (no preset), 3-8.")] = 5,
    seed: Annotated[int, typer.Option(help="Seeds the scene layouts.")] = 0,
    steps: Annotated[int, typer.Option(help="The most interactions (a cap: finish on the page at any time).")] = 400,
    episode_length: Annotated[int, typer.Option(help="Interactions per episode before a new seeded layout.")] = 100,
    objectives_seed: Annotated[int, typer.Option(help="Expert mode: seeds the list of objectives.")] = 0,
    frames: Annotated[bool, typer.Option(help="Save both camera views of every interaction as PNG.")] = True,
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1 (0: any free one).")] = DEFAULT_PORT,
    open_browser: Annotated[bool, typer.Option("--open", help="Open the page in the default browser.")] = False,
    resume: Annotated[
        Path | None, typer.Option(help="Continue the person's run in this directory (other options ignored).")
    ] = None,
) -> None:
    """Explore in the browser: a person's run (human-novice, human-expert, human-hand), recorded like any method's.

    Prints the page's address. Finish on the page when done; Ctrl-C (or closing the browser, or killing
    this process) loses nothing recorded, and `ive play --resume DIR` continues.
    """
    from ive.methods import config_for
    from ive.methods.human import HUMAN_MODES
    from ive.runs.config import ConfigError
    from ive.runs.store import RunStoreError

    from .server import PlayServer, create_app
    from .session import PlaySession

    _check_port(port)
    try:
        if resume is not None:
            target = resume
            session = PlaySession.resume(target)
        else:
            if mode not in HUMAN_MODES:
                raise ConfigError(f"--mode must be one of {', '.join(HUMAN_MODES)}; got {mode!r}")
            config = config_for(
                f"human-{mode}",
                preset=None if preset in (None, "none") else preset,
                n_objects=n_objects,
                seed=seed,
                steps=steps,
                episode_length=episode_length,
                save_frames=frames,
                objectives_seed=objectives_seed,
            )
            target = out or Path("runs") / f"{datetime.now():%Y%m%d-%H%M%S}-human-{mode}"
            session = PlaySession.start(config, target)
    except (ConfigError, RunStoreError, ValueError) as error:
        _fail(str(error))
    try:
        session.wait_ready()
        server = PlayServer(create_app(target, session), port)
    except OSError as error:
        session.close()
        _fail(f"cannot serve on 127.0.0.1:{port} ({error.strerror or error}); pass --port 0 for any free port")
    except Exception as error:
        session.close()
        _fail(f"the session could not start: {error}")
    session.on_done = server.request_stop
    if session.done.is_set():
        server.request_stop()
    console.print(f"[bold]ive play[/]: a person's run ({escape(session.channel.state().mode or mode)}) in {target}")
    console.print("finish on the page; Ctrl-C pauses (nothing recorded is lost), `ive play --resume DIR` continues")
    typer.echo(server.url)
    if open_browser:
        webbrowser.open(server.url)
    try:
        server.run()
    except KeyboardInterrupt:  # uvicorn shuts down on Ctrl-C, then raises it again: the session pauses
        pass
    finally:
        session.close()
    _report(session, target)


def _report(session, target: Path) -> None:
    from ive.runs.recorder import STORE_FILE
    from ive.runs.store import RunStore

    if session.error is not None:
        console.print(f"[bold red]the session stopped:[/] {escape(str(session.error))}", highlight=False)
        console.print(f"continue with: ive play --resume {target}")
        raise typer.Exit(code=1)
    with RunStore.open(target / STORE_FILE) as store:
        done = store.count_steps()
        ended = store.get_meta("ended")
    if isinstance(ended, dict):
        console.print(f"finished: {done} interactions ({ended.get('reason')}); metrics in {target / 'metrics.json'}")
    else:
        noun = "interaction" if done == 1 else "interactions"
        console.print(f"paused after {done} {noun}; continue with: ive play --resume {target}")


def view(
    run_dir: Annotated[Path, typer.Argument(help="A run directory (any method's), finished or still being written.")],
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1 (0: any free one).")] = DEFAULT_PORT,
    open_browser: Annotated[bool, typer.Option("--open", help="Open the page in the default browser.")] = False,
) -> None:
    """Watch a run in the browser, read-only: both views, the graphs and the history, with a step slider;
    a run still being written is followed as its interactions are stored."""
    from ive.runs.config import ConfigError
    from ive.runs.store import RunStoreError

    from .server import PlayServer, create_app

    _check_port(port)
    try:
        app = create_app(run_dir)
        server = PlayServer(app, port)
    except (ConfigError, RunStoreError) as error:
        _fail(str(error))
    except OSError as error:
        _fail(f"cannot serve on 127.0.0.1:{port} ({error.strerror or error}); pass --port 0 for any free port")
    console.print(f"[bold]ive view[/]: {run_dir} (read-only; Ctrl-C stops the server)")
    typer.echo(server.url)
    if open_browser:
        webbrowser.open(server.url)
    try:
        server.run()
    except KeyboardInterrupt:
        pass
    finally:
        app.state.play.close()

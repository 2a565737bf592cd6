"""The `ive play` and `ive view` commands: plain Typer command functions, registered by `ive.cli`.

Each turns its options into library calls (`PlaySession`, `create_app`, `PlayServer`) and prints the
page's address; errors from bad input are one line and exit code 2. The server binds 127.0.0.1 only, and
`ive play` binds it before it creates anything, so a busy port leaves no half-made run directory.
"""

from __future__ import annotations

import threading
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
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)  # one line, unwrapped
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
    out: Annotated[
        Path | None, typer.Option(help="Run directory (default: runs/<date>-human-<mode>-<participant>).")
    ] = None,
    study: Annotated[
        Path | None,
        typer.Option(
            help="A study directory: the session goes to STUDY/<mode>/<participant>/, and STUDY's table "
            "(`ive report STUDY`) is rewritten when it ends."
        ),
    ] = None,
    participant: Annotated[
        str | None, typer.Option(help="Pseudonymous participant id, stored in the run (default: one is made up).")
    ] = None,
    demo: Annotated[
        bool,
        typer.Option(
            "--demo",
            help="Also show what the evaluation oracle computes (unique graphs, new-graph tags, the evaluation "
            "graph); recorded in config.json, and `ive compare` marks such runs: not a study session.",
        ),
    ] = False,
    consent: Annotated[
        str | None, typer.Option(help="A consent line the participant must agree to on the start screen.")
    ] = None,
    time_limit: Annotated[
        float | None, typer.Option(help="Minutes of play the participant has (default: no limit).", metavar="MINUTES")
    ] = None,
    image_size: Annotated[
        str | None,
        typer.Option(
            help="The size of the views the person sees, HxW or a scale of 128x256 (default 2x: 256x512); "
            "perception and the tools keep the simulator's.",
            metavar="HxW",
        ),
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option(help="Scene preset: one of `ive list presets` (vima5, vima4, tangram), or 'none': random."),
    ] = "vima5",
    n_objects: Annotated[int, typer.Option(help="Objects in a random scene (no preset), 3-8.")] = 5,
    tools: Annotated[
        str | None,
        typer.Option(
            help="Novice and expert: the action tools offered, comma-separated (`ive list tools`; default: the "
            "preset's, align,grid,arrange for the tangram, else the paper's relation,grid,arrange)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seeds the scene layouts.")] = 0,
    steps: Annotated[
        int, typer.Option(help="The interaction budget: at most this many (finish on the page at any time).")
    ] = 400,
    episode_length: Annotated[int, typer.Option(help="Interactions per episode before a new seeded layout.")] = 100,
    objectives_seed: Annotated[int, typer.Option(help="Expert mode: seeds the list of objectives.")] = 0,
    frames: Annotated[bool, typer.Option(help="Save both camera views of every interaction as PNG.")] = True,
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1 (0: any free one).")] = DEFAULT_PORT,
    open_browser: Annotated[bool, typer.Option("--open", help="Open the page in the default browser.")] = False,
    resume: Annotated[
        Path | None,
        typer.Option(
            help="Continue the person's run in this directory (its own options hold; not with --out/--study)."
        ),
    ] = None,
) -> None:
    """Explore in the browser: a person's run (human-novice, human-expert, human-hand), recorded like any method's.

    Prints the page's address. The page opens on the mode's start screen (its instructions, the participant
    id, the consent line, the budget and the time limit) and ends on a thank-you. Finish on the page when
    done; Ctrl-C (or closing the browser, or killing this process) loses nothing recorded, and
    `ive play --resume DIR` continues. Nothing is created until the server listens.
    """
    from ive.methods import config_for
    from ive.methods.human import HUMAN_MODES, new_participant
    from ive.methods.knobs import comma_list
    from ive.runs.config import ConfigError
    from ive.runs.store import RunStoreError
    from ive.world import parse_image_size

    from .server import PlayServer, create_app, listen
    from .session import PlaySession
    from .study import is_study, session_dir, study_of

    _check_port(port)
    if out is not None and study is not None:
        _fail("--out and --study name the run directory both: give one")
    if study is not None and not is_study(study) and (study / "comparison.json").is_file():
        _fail(f"{study} holds a comparison of `ive compare`, not a study: give another --study directory")
    if resume is not None and (study is not None or out is not None):
        _fail("--resume continues the session in its own directory (its study is found from it): drop --out/--study")
    try:
        listener = listen(port)
    except OSError as error:
        _fail(f"cannot serve on 127.0.0.1:{port} ({error.strerror or error}); pass --port 0 for any free port")
    try:
        if resume is not None:
            target = resume
            session = PlaySession.resume(target)
        else:
            if mode not in HUMAN_MODES:
                raise ConfigError(f"--mode must be one of {', '.join(HUMAN_MODES)}; got {mode!r}")
            who = participant if participant is not None else new_participant()
            knobs: dict[str, object] = {"image_size": parse_image_size(image_size)} if image_size is not None else {}
            if tools is not None:
                knobs["tools"] = comma_list(tools)
            config = config_for(
                f"human-{mode}",
                preset=None if preset in (None, "none") else preset,
                n_objects=n_objects,
                seed=seed,
                steps=steps,
                episode_length=episode_length,
                save_frames=frames,
                objectives_seed=objectives_seed,
                shown="demo" if demo else "study",
                participant=who,
                consent=consent or "",
                time_limit=time_limit,
                **knobs,
            )
            if study is not None:
                target = session_dir(study, mode, who)
            else:
                target = out or Path("runs") / f"{datetime.now():%Y%m%d-%H%M%S}-human-{mode}-{who}"
            session = PlaySession.start(config, target)
    except (ConfigError, RunStoreError, ValueError) as error:
        listener.close()
        _fail(str(error))
    try:
        session.wait_ready()
        server = PlayServer(create_app(target, session), sock=listener)
    except Exception as error:
        session.close()
        listener.close()
        _fail(f"the session could not start: {error}")

    def stop_soon() -> None:  # the page's last requests (its end screen's) are answered before the server goes
        threading.Timer(STOP_GRACE, server.request_stop).start()

    session.on_done = stop_soon
    if session.done.is_set():
        server.request_stop()
    agent = session.channel.state()
    shown = "demo: everything, evaluation included" if demo else "study: no evaluation feedback"
    console.print(
        f"[bold]ive play[/]: a person's run ({escape(agent.mode if agent else mode)}) in {target} ({shown})",
        highlight=False,
    )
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
    _report(session, target, study if study is not None else study_of(target))


STOP_GRACE = 1.5
"""Seconds the server goes on answering after a session ends, so the page can show its end screen."""


def _report(session, target: Path, study: Path | None) -> None:
    from ive.methods.human import study_counts, study_log
    from ive.runs.recorder import STORE_FILE
    from ive.runs.store import RunStore

    if session.error is not None:
        console.print(f"[bold red]the session stopped:[/] {escape(str(session.error))}", highlight=False)
        console.print(f"continue with: ive play --resume {target}")
        raise typer.Exit(code=1)
    if not (target / STORE_FILE).is_file():
        console.print("stopped before the session began: nothing was recorded")
        return
    with RunStore.open(target / STORE_FILE) as store:
        done = store.count_steps()
        ended = store.get_meta("ended")
        counts = study_counts(study_log(store))
    minutes = counts["active_s"] / 60
    recorded = f"{counts['attempts']} attempts ({counts['rejected']} rejected), {minutes:.1f} min of play"
    if isinstance(ended, dict):
        console.print(f"finished: {done} interactions ({ended.get('reason')}); {recorded}")
        console.print(f"metrics in {target / 'metrics.json'}")
    else:
        noun = "interaction" if done == 1 else "interactions"
        console.print(f"paused after {done} {noun}; continue with: ive play --resume {target}")
    if study is not None:
        from ive.compare import CompareError

        from .study import write_study_index

        try:
            console.print(f"the study's table: {write_study_index(study)} (`ive report {study}`)")
        except (CompareError, OSError) as error:
            console.print(f"[bold yellow]warning:[/] the study's table was not written: {escape(str(error))}")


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

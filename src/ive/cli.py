"""The `ive` command: a thin layer over library calls, one function per command."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="ive",
    help="Imagine, Verify, Execute: VLM-guided exploration of tabletop scenes, and its metrics.",
    no_args_is_help=True,
    add_completion=False,
)


@app.command()
def explore() -> None:
    """Run an exploration (not built yet: the IVE loop is issue 6)."""
    typer.echo("ive explore: the exploration loop is not built yet (see the IVE loop issue).")
    raise typer.Exit(code=2)


@app.command()
def version() -> None:
    """Print the installed version."""
    from ive import __version__

    typer.echo(__version__)

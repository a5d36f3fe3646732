"""Typer sub-apps of the ``exoapp`` command line (``calibrate``, ``eval``), each thin over a library call."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import typer

from exoapp.errors import ExoappError


def fail(e: ExoappError) -> None:
    """Print one clear error line and exit with status 2."""
    typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


@contextlib.contextmanager
def session_bars(quiet: bool) -> Iterator[Callable[[str, float, float], None] | None]:
    """Rich progress bars, one per session (``(what, control time s, duration s)`` callback);
    ``None`` when quiet."""
    if quiet:
        yield None
        return
    from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeRemainingColumn

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.1f}/{task.total:.1f} s"),
        TimeRemainingColumn(),
        transient=True,
    ) as bar:
        tasks: dict[str, TaskID] = {}

        def update(what: str, t: float, total: float) -> None:
            if what not in tasks:
                tasks[what] = bar.add_task(what, total=total)
            bar.update(tasks[what], completed=t, total=total)

        yield update

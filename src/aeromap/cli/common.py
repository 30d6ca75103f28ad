"""Shared CLI helpers: error reporting and progress bars."""

from __future__ import annotations

import contextlib
import sys

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn, TransferSpeedColumn

from aeromap.errors import AeromapError

console = Console(stderr=True)


@contextlib.contextmanager
def reported_errors():
    """Turn aeromap errors into a one-line message and exit code 2."""
    try:
        yield
    except AeromapError as e:
        console.print(f"[red]error:[/red] {escape(str(e))}", highlight=False)
        raise typer.Exit(2) from None


def byte_progress(total: int, description: str):
    """A rich progress bar over bytes; disabled when stderr is not a terminal."""
    return Progress(TextColumn("{task.description}"), BarColumn(), DownloadColumn(), TransferSpeedColumn(),
                    TimeRemainingColumn(), console=console, disable=not sys.stderr.isatty() or total < 50_000_000,
                    transient=True)

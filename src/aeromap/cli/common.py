"""Shared CLI helpers: the one-line error report, option checks, warnings, progress bars.

Errors are reported in one place, :class:`aeromap.cli.main.AeromapGroup`: every command
may simply raise :class:`~aeromap.errors.AeromapError` (or let an ``OSError`` through); the
user sees ``error: ...`` on one line and the exit code 2. Option values are checked at the
edge with the ``parser=`` helpers below (:func:`number`, :func:`port`, :func:`choice`,
:func:`rig_value`), whose messages name the option's value and what is allowed; every float
option of every command is also refused when it is not finite (``nan``, ``inf``).
"""

from __future__ import annotations

import math
import sys

import typer
from rich.console import Console
from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn, TransferSpeedColumn

from aeromap import schema
from aeromap.errors import AeromapError, ConfigError

console = Console(stderr=True)


def error_line(exc: BaseException) -> str:
    """The one line shown for an error: ``error: ...`` naming the file or option, without a traceback."""
    if isinstance(exc, AeromapError):
        text = str(exc)
    elif isinstance(exc, OSError):
        names = [str(n) for n in (exc.filename, exc.filename2) if n is not None]
        reason = "is a folder; expected a file" if isinstance(exc, IsADirectoryError) else \
            exc.strerror or exc.__class__.__name__
        text = f"{' -> '.join(names)}: {reason}" if names else f"{reason}"
    else:
        text = f"{exc.__class__.__name__}: {exc}"
    return "error: " + " ".join(text.split())


def count(n: int, noun: str) -> str:
    """``1 flight line``, ``3 flight lines``."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def say(line: str) -> None:
    """One line on stderr, unwrapped (rich would fold long paths over several lines)."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


def warn(message: str) -> None:
    """A value that is legal but surprising: ``warning: ...`` on stderr."""
    say("warning: " + " ".join(message.split()))


def number(*, gt=None, ge=None, lt=None, le=None, integer: bool = False, unit: str = ""):
    """A ``parser=`` for a number option: finite, inside the bounds (``gt`` > , ``ge`` >= ...)."""
    meta = {k: v for k, v in (("gt", gt), ("ge", ge), ("lt", lt), ("le", le)) if v is not None}
    if unit:
        meta["unit"] = unit
    return _checked(int if integer else float, meta)


def _checked(annotation, meta: dict):
    """A ``parser=`` converting the option's text to ``annotation`` and checking it as
    :mod:`aeromap.schema` checks a field with this metadata."""

    def parse(text):
        if not isinstance(text, str):  # a default value
            return text
        try:
            value = int(text) if annotation is int else float(text) if annotation is float else text
        except ValueError:
            value = text
        converted, wrong = schema.problem(annotation, meta, value)
        if wrong:
            raise typer.BadParameter(f"{wrong}; allowed: {schema.allowed(annotation, meta)}")
        return converted

    parse.__name__ = {int: "INTEGER", float: "NUMBER"}.get(annotation, "VALUE")
    return parse


def port():
    """A ``parser=`` for a TCP/UDP port option (1-65535)."""
    parse = number(integer=True, ge=1, le=65535)
    parse.__name__ = "PORT"
    return parse


def choice(*words: str, note: str = ""):
    """A ``parser=`` for an option taking one of ``words`` (``note``: why others are not, in the message)."""

    def parse(text):
        if text not in words:
            raise typer.BadParameter(f"not allowed; allowed: one of {', '.join(words)}" + (f" ({note})" if note else ""))
        return text

    parse.__name__ = "|".join(words).upper() if len(words) <= 4 else "WORD"
    return parse


def rig_value(klass, name: str):
    """A ``parser=`` checking an option against the rig field it sets (one range for both)."""
    annotation, meta = schema.field_spec(klass, name)
    return _checked(float if annotation in (float, float | None) else annotation, meta)


def check_range_pair(min_range: float, max_range: float) -> None:
    """``--min-range`` must be below ``--max-range``."""
    if min_range >= max_range:
        raise ConfigError(f"--min-range {min_range:g} --max-range {max_range:g}: allowed: --min-range below "
                          "--max-range")


def is_finite_number(value) -> bool:
    return not isinstance(value, float) or math.isfinite(value)


def byte_progress(total: int, description: str):
    """A rich progress bar over bytes; disabled when stderr is not a terminal."""
    return Progress(TextColumn("{task.description}"), BarColumn(), DownloadColumn(), TransferSpeedColumn(),
                    TimeRemainingColumn(), console=console, disable=not sys.stderr.isatty() or total < 50_000_000,
                    transient=True)

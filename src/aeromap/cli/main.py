"""The ``aeromap`` command, and the single place where its errors become one line.

:class:`AeromapGroup` runs every command (also under ``typer.testing.CliRunner``): an
:class:`~aeromap.errors.AeromapError` or ``OSError`` from anywhere becomes ``error: ...`` on one
line of stderr and exit code 2, as does a usage error (unknown option, bad value); SIGTERM is
handled like Ctrl-C (outputs being written are removed) with exit codes 143 and 130. A bug
(any other exception) is one line and exit code 1; ``AEROMAP_DEBUG=1`` shows its traceback.
Before a command runs, every float option it was given must be finite. Commands and groups
added to ``app`` are covered without more code.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

import typer
from typer.core import TyperGroup

from aeromap import __version__
from aeromap.cli import (calibrate, cloud, demo, evaluate, field, importers, inspect, lidar, noise, process, serve,
                         simulate, stats, trajectory)
from aeromap.cli.common import error_line, is_finite_number, say
from aeromap.errors import AeromapError, ConfigError

USAGE_ERROR, BUG = 2, 1


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that every ``finally`` and temp-file cleanup runs (not an
    ``Exception``, so that nothing on the way catches it as an error)."""


class AeromapGroup(TyperGroup):
    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        argv = list(sys.argv[1:] if args is None else args)
        _guard_numbers(self)
        _plain_helps(self)
        previous = _terminate_as_interrupt()
        try:
            code = self._run(argv, prog_name, complete_var, **extra)
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
        if standalone_mode:
            sys.exit(code)
        return code

    def _run(self, argv, prog_name, complete_var, **extra) -> int:
        try:
            rv = super().main(argv, prog_name, complete_var, standalone_mode=False, **extra)
            return rv if isinstance(rv, int) and not isinstance(rv, bool) else 0
        except typer.Exit as e:
            return e.exit_code
        except Terminated:
            say("error: terminated (SIGTERM); outputs being written were removed")
            return 143
        except (KeyboardInterrupt, typer.Abort):
            say("error: interrupted; outputs being written were removed")
            return 130
        except typer.TyperException as e:  # click's usage errors: unknown option, bad or missing value
            if type(e).__name__ == "NoArgsIsHelpError":
                e.show()
                return e.exit_code
            say(_usage_line(e, argv))
            return e.exit_code
        except (AeromapError, OSError) as e:
            if os.environ.get("AEROMAP_DEBUG"):
                raise
            say(error_line(e))
            return USAGE_ERROR
        except Exception as e:  # noqa: BLE001 (a bug: one line, and the traceback on request)
            if os.environ.get("AEROMAP_DEBUG"):
                raise
            say(f"{error_line(e)} (internal error: please report it; AEROMAP_DEBUG=1 shows the traceback)")
            return BUG


def _usage_line(e, argv: list[str]) -> str:
    message = " ".join(e.format_message().replace("Value error, ", "").split())
    param = getattr(e, "param", None)
    opts = getattr(param, "opts", None) or []
    if opts and message.startswith("Invalid value for"):
        value = _given(argv, opts)
        message = message.split(": ", 1)[-1]
        return f"error: {opts[0]}{'' if value is None else ' ' + value}: {message}"
    ctx = getattr(e, "ctx", None)
    return f"error: {message}" + (f" (see: {ctx.command_path} --help)" if ctx is not None else "")


def _given(argv: list[str], opts: list[str]) -> str | None:
    """The value given on the command line for an option (``--opt V`` or ``--opt=V``), last one wins."""
    found = None
    for i, token in enumerate(argv):
        for opt in opts:
            if token == opt and i + 1 < len(argv):
                found = argv[i + 1]
            elif token.startswith(opt + "="):
                found = token[len(opt) + 1:]
    return found


def _plain_helps(group) -> None:
    """Commands' help from their docstrings as prose the terminal re-wraps: the source's line
    breaks inside a paragraph and the docstrings' ``code`` quoting removed; the command list
    shows the first sentence."""
    for cmd in getattr(group, "commands", {}).values():
        _plain_helps(cmd)
        if not cmd.help or getattr(cmd, "_plain_help", False):
            continue
        paragraphs = [" ".join(p.split()).replace("``", "`") for p in cmd.help.split("\n\n")]
        cmd.help = "\n\n".join(p for p in paragraphs if p)
        if cmd.short_help is None:
            first = paragraphs[0]
            cut = first.find(". ")
            cmd.short_help = first if cut < 0 else first[:cut + 1]
        cmd._plain_help = True


def _guard_numbers(group) -> None:
    """Wrap every command's callback so that a non-finite float option (nan, inf) is refused."""
    for cmd in getattr(group, "commands", {}).values():
        _guard_numbers(cmd)
        callback = getattr(cmd, "callback", None)
        if callback is None or getattr(callback, "_finite_guard", False):
            continue
        names = {p.name: (p.opts[0] if getattr(p, "opts", None) else p.name) for p in cmd.params}

        def guarded(*args, _callback=callback, _names=names, **kwargs):
            for name, value in kwargs.items():
                for v in value if isinstance(value, (list, tuple)) else [value]:
                    if not is_finite_number(v):
                        raise ConfigError(f"{_names.get(name, name)} {v}: not a finite number")
            return _callback(*args, **kwargs)

        guarded._finite_guard = True
        cmd.callback = guarded


def _terminate_as_interrupt():
    """Raise :class:`Terminated` on SIGTERM (main thread only); returns the previous handler or None."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise Terminated()

    return signal.signal(signal.SIGTERM, handler)


app = typer.Typer(name="aeromap", cls=AeromapGroup, no_args_is_help=True, add_completion=False,
                  pretty_exceptions_enable=False,
                  help="Lidar mapping from a multicopter: record raw sensor data, reconstruct the "
                       "trajectory, build georeferenced point clouds.")


def _version(value: bool):
    if value:
        typer.echo(f"aeromap {__version__}")
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="Print the version and exit.")):
    """aeromap: record, localize, map."""


app.command("inspect")(inspect.inspect_cmd)
app.command("demo")(demo.demo_cmd)
app.command("stats")(stats.stats_cmd)
app.command("simulate")(simulate.simulate_cmd)
app.command("cloud")(cloud.cloud_cmd)
app.command("calibrate")(calibrate.calibrate_cmd)
app.command("trajectory")(trajectory.trajectory_cmd)
app.add_typer(evaluate.app, name="evaluate")
app.command("record")(field.record_cmd)
app.command("serve")(serve.serve_cmd)
app.add_typer(field.imu_app, name="imu")
app.add_typer(field.emulate_app, name="emulate")
app.add_typer(lidar.app, name="lidar")
app.add_typer(importers.app, name="import")
app.add_typer(noise.app, name="noise")
app.command("process")(process.process_cmd)
app.command("process-day")(process.process_day_cmd)
app.command("report")(process.report_cmd)
app.add_typer(process.config_app, name="config")

if __name__ == "__main__":
    app()

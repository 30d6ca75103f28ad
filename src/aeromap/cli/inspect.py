"""``aeromap inspect FILE... [--json]``."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from aeromap.cli.common import error_line, say
from aeromap.errors import AeromapError
from aeromap.pipeline.inspect import inspect_file
from aeromap.timebase import format_gps


def inspect_cmd(files: list[Path] = typer.Argument(..., help="Raw files (pcap, MIP, NovAtel, RTKLIB .pos, NMEA, PX4 ULog, "
                                                              "ArduPilot DataFlash) or products (Parquet tables, "
                                                              "LAS/LAZ clouds)."),
                as_json: bool = typer.Option(False, "--json", help="One JSON object per file, one per line.")):
    """Autodetect the format of raw files and print what they hold. A file that cannot be read is
    reported (one line, or a JSON object with ``error``) and the others are still inspected."""
    failed = 0
    for path in files:
        try:
            summary = inspect_file(path)
        except (AeromapError, OSError) as e:
            failed += 1
            if as_json:
                typer.echo(json.dumps({"file": str(path), "format": None, "error": error_line(e)[len("error: "):]}))
            else:
                say(error_line(e))
            continue
        if as_json:
            typer.echo(json.dumps(summary))
        else:
            _print(summary)
    if failed:
        raise typer.Exit(2)


def _counted(name: str, v) -> str:
    """One line of a table of counts: a message type's (with its rate) or a series' gaps (with the longest)."""
    if not isinstance(v, dict):
        return f"{name}: {v:.6g}" if isinstance(v, float) else f"{name}: {v}"
    return (f"{name}: {v['count']}" + (f" @ {v['rate_hz']:.1f} Hz" if v.get("rate_hz") else "")
            + (f", the longest {v['max_s']:.2f} s at {v['max_at_s']:.1f} s" if "max_at_s" in v else ""))


def _print(s: dict) -> None:
    table = Table(title=f"{s['file']}  [{s['format']}]", show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    table.add_row("records", str(s["records"]))
    table.add_row("errors", f"{s['errors']}  {s.get('skipped') or ''}")
    if s.get("t_start_gps") is not None:
        table.add_row("time span", f"{format_gps(s['t_start_gps'])} .. {format_gps(s['t_end_gps'])}"
                      f"  ({s['t_end_gps'] - s['t_start_gps']:.3f} s)")
    for key, value in s.items():
        if key in ("file", "format", "records", "errors", "skipped", "t_start_gps", "t_end_gps"):
            continue
        if key == "columns":  # a table product: one line per column
            for name, info in value.items():
                table.add_row(f"  {name}", "  ".join(str(v) if k != "values" else f"values {v}"
                                                     for k, v in info.items()))
            continue
        if isinstance(value, float):
            value = f"{value:.6g}"
        elif isinstance(value, dict) and any(isinstance(v, dict) and "count" in v for v in value.values()) and \
                all(not isinstance(v, dict) or "count" in v for v in value.values()):
            value = "\n".join(_counted(name, v) for name, v in value.items())
        table.add_row(key.replace("_", " "), str(value))
    from rich.console import Console

    Console().print(table)

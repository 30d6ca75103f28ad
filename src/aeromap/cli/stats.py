"""``aeromap stats FLIGHT [--json]``."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from aeromap.pipeline.stats import flight_stats
from aeromap.timebase import format_gps


def stats_cmd(flight: Path = typer.Argument(..., help="Flight folder (with raw/)."),
              as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")):
    """After landing: records, valid records, rates and the valid-interval matching of a flight."""
    s = flight_stats(flight)
    if as_json:
        typer.echo(json.dumps(s))
        return
    table = Table(title=f"{s['flight']}  ({s['duration_s']:.1f} s)", title_justify="left")
    for col in ("sensor", "records", "valid", "rate (Hz)", "valid intervals"):
        table.add_column(col)
    for name, e in s["sensors"].items():
        rate = f"{e['rate_hz']:.2f}" if e.get("rate_hz") else "-"
        table.add_row(name, str(e["records"]), str(e["valid"]), rate,
                      "missing file" if e.get("missing") else str(len(e.get("valid_intervals", []))))
    con = Console()
    con.print(table)
    con.print(f"all three sensors valid: {100 * s['all_valid_fraction']:.1f} % of the flight, "
              f"IMU + GNSS (trajectory): {100 * s['trajectory_valid_fraction']:.1f} %")
    for a, b in s["all_valid_intervals"]:
        con.print(f"  valid {format_gps(a)} .. {format_gps(b)} ({b - a:.1f} s)")

"""``aeromap noise identify FLIGHT --out noise.toml``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from aeromap.pipeline.noise import identify_flight, write

app = typer.Typer(help="Measurement noise.", no_args_is_help=True)


@app.command("identify")
def identify_cmd(flight: Path = typer.Argument(..., help="Flight folder of a static recording."),
                 out: Path = typer.Option(..., "--out", help="TOML file for the identified noise (the filters' R).")):
    """Identify each sensor's measurement noise from a static recording (thesis 5.3.2)."""
    result = identify_flight(flight)
    write(result, flight, out)
    table = Table(title=f"noise of {flight} ({result['_duration_s']:.0f} s)", title_justify="left")
    for c in ("quantity", "unit", "samples", "sd x/n", "sd y/e", "sd z/d"):
        table.add_column(c)
    for name, value in result.items():
        if name.startswith("_"):
            continue
        est, unit = value
        table.add_row(name, unit, str(est["samples"]), *(f"{v:.3g}" for v in est["sd"]))
    Console().print(table)
    if "_gnss_spread_m" in result and result["_gnss_spread_m"] > 10 * np.max(result["_gnss_reported_sd_median"]):
        Console().print("[yellow]warning:[/yellow] the GNSS positions spread far more than their reported sigma: "
                        "was the recording really static?")

"""``aeromap import ...``: public data sets into flight folders."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import choice, warn
from aeromap.pipeline.importers import ACCEL_UNITS, GYRO_UNITS, CsvLayout, import_imu_csv
from aeromap.timebase import format_gps

app = typer.Typer(help="Import public GNSS/INS data into flight folders.", no_args_is_help=True)


@app.command("imu-csv")
def imu_csv_cmd(imu_csv: Path = typer.Argument(..., help="IMU CSV file."),
                gnss: Path = typer.Option(..., "--gnss", help="RTKLIB solution (.pos)."),
                rig: Path = typer.Option(..., "--rig", help="Rig TOML (mountings, lever arms, noise)."),
                out: Path = typer.Option(..., "--out", help="Flight folder to write."),
                tag: Path = typer.Option(None, "--tag", help="RTKLIB .tag file mapping device ticks to GPS time."),
                columns: str = typer.Option("ax,ay,az,gx,gy,gz,t", help="Column names in file order; '_' skips one."),
                accel_unit: str = typer.Option("g", parser=choice(*ACCEL_UNITS), help="g or mps2."),
                gyro_unit: str = typer.Option("dps", parser=choice(*GYRO_UNITS), help="dps or radps."),
                time_base: str = typer.Option(None, parser=choice("tag", "gps"),
                                              help="tag (ticks through --tag) or gps (GPS seconds); "
                                                   "default: tag when --tag is given."),
                time_offset: float = typer.Option(0.0, help="Seconds added to every IMU time (logging delay)."),
                no_trim: bool = typer.Option(False, "--no-trim", help="Keep the first and last rows."),
                force: bool = typer.Option(False, "--force", help="Replace OUT whole if it is not empty.")):
    """IMU CSV + RTKLIB solution -> a flight folder (raw/imu.mip, raw/gnss.pos, flight.toml).
    OUT must be new or empty (or give --force); nothing is left of a failed import."""
    layout = CsvLayout(tuple(c.strip() for c in columns.split(",")), accel_unit, gyro_unit,
                       time_base or ("tag" if tag else "gps"), time_offset, not no_trim)
    s = import_imu_csv(imu_csv, gnss, rig, out, layout, tag, force=force)
    con = Console()
    con.print(f"{s['imu_rows']} IMU rows at {s['imu_rate_hz']:.2f} Hz, {format_gps(s['imu_start_gps'])} .. "
              f"{format_gps(s['imu_end_gps'])}; {s['gnss_epochs']} GNSS epochs {format_gps(s['gnss_start_gps'])} .. "
              f"{format_gps(s['gnss_end_gps'])} -> {out}/" + (f"; skipped {s['skipped']}" if s["skipped"] else ""),
              highlight=False)
    if s["warning"]:
        warn(s["warning"])

"""``aeromap import ...``: public data sets into flight folders."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import reported_errors
from aeromap.pipeline.importers import CsvLayout, import_imu_csv
from aeromap.timebase import format_gps

app = typer.Typer(help="Import public GNSS/INS data into flight folders.", no_args_is_help=True)


@app.command("imu-csv")
def imu_csv_cmd(imu_csv: Path = typer.Argument(..., help="IMU CSV file."),
                gnss: Path = typer.Option(..., "--gnss", help="RTKLIB solution (.pos)."),
                rig: Path = typer.Option(..., "--rig", help="Rig TOML (mountings, lever arms, noise)."),
                out: Path = typer.Option(..., "--out", help="Flight folder to write."),
                tag: Path = typer.Option(None, "--tag", help="RTKLIB .tag file mapping device ticks to GPS time."),
                columns: str = typer.Option("ax,ay,az,gx,gy,gz,t", help="Column names in file order; '_' skips one."),
                accel_unit: str = typer.Option("g", help="g or mps2."),
                gyro_unit: str = typer.Option("dps", help="dps or radps."),
                time_base: str = typer.Option(None, help="tag (ticks through --tag) or gps (GPS seconds); "
                                                        "default: tag when --tag is given."),
                time_offset: float = typer.Option(0.0, help="Seconds added to every IMU time (logging delay)."),
                no_trim: bool = typer.Option(False, "--no-trim", help="Keep the first and last rows.")):
    """IMU CSV + RTKLIB solution -> a flight folder (raw/imu.mip, raw/gnss.pos, flight.toml)."""
    with reported_errors():
        layout = CsvLayout(tuple(c.strip() for c in columns.split(",")), accel_unit, gyro_unit,
                           time_base or ("tag" if tag else "gps"), time_offset, not no_trim)
        s = import_imu_csv(imu_csv, gnss, rig, out, layout, tag)
    con = Console()
    con.print(f"{s['imu_rows']} IMU rows at {s['imu_rate_hz']:.2f} Hz, {format_gps(s['imu_start_gps'])} .. "
              f"{format_gps(s['imu_end_gps'])}; {s['gnss_epochs']} GNSS epochs {format_gps(s['gnss_start_gps'])} .. "
              f"{format_gps(s['gnss_end_gps'])} -> {out}/" + (f"; skipped {s['skipped']}" if s["skipped"] else ""),
              highlight=False)
    if s["warning"]:
        con.print(f"[yellow]warning:[/yellow] {s['warning']}")


@app.command("novatel-ins")
def novatel_ins_cmd(source: Path = typer.Argument(..., help="NovAtel log stream, or a pcap/pcapng of the receiver's "
                                                            "TCP/UDP port, with INSPVAX (CORRIMUDATA, INSCOV)."),
                    out: Path = typer.Option(..., "--out", help="Reference trajectory .parquet or .csv "
                                                                "(+ .imu and .cov tables beside it)."),
                    lever_arm: str = typer.Option("0,0,0", help="Where SPAN's output point sits in the body frame: "
                                                                "X,Y,Z (m, FRD), removed with the attitude."),
                    all_states: bool = typer.Option(False, "--all-states",
                                                    help="Keep epochs whatever the INS status (default: good, "
                                                         "free or aligned only).")):
    """A SPAN receiver's own INS solution (INSPVAX) as a reference trajectory table (for
    ``evaluate trajectory --truth``), with its corrected IMU data and covariances."""
    from aeromap.errors import ConfigError
    from aeromap.pipeline.span import write_reference

    with reported_errors():
        try:
            lever = tuple(float(v) for v in lever_arm.split(","))
        except ValueError:
            lever = ()
        if len(lever) != 3:
            raise ConfigError(f"--lever-arm {lever_arm!r}: expected X,Y,Z in metres (FRD body)")
        s = write_reference(source, out, lever_arm_body=lever, usable_only=not all_states)
    Console().print(f"{s['epochs']} INS epochs {format_gps(s['t_start_gps'])} .. {format_gps(s['t_end_gps'])} "
                    f"({s['ins_status']}), {s['imu_records']} IMU records, {s['covariances']} covariances -> "
                    + ", ".join(s["written"]), highlight=False)

"""``aeromap import ...``: public data sets into flight folders."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import choice, warn
from aeromap.pipeline.importers import ACCEL_UNITS, GYRO_UNITS, CsvLayout, import_imu_csv
from aeromap.timebase import format_gps

app = typer.Typer(help="Import public GNSS/INS data and autopilot logs into flight folders.", no_args_is_help=True)

_FORCE_HELP = "Replace OUT whole if it is not empty."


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
                force: bool = typer.Option(False, "--force", help=_FORCE_HELP)):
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


def _autopilot_cmd(kind: str, log: Path, out: Path, rig: Path | None, imu_instance: int | None,
                   gnss_instance: int | None, force: bool) -> None:
    from aeromap.pipeline.autopilot.flight import import_dataflash, import_ulog

    run = import_ulog if kind == "ulog" else import_dataflash
    s = run(log, out, rig=rig, imu_instance=imu_instance, gnss_instance=gnss_instance, force=force)
    con = Console()
    con.print(f"{s['imu_rows']} IMU samples ({s['imu_source']}, {s['imu_rate_hz']:.1f} Hz), {s['gnss_epochs']} GNSS "
              f"epochs ({s['gnss_source']}), {format_gps(s['start_gps'])} .. {format_gps(s['end_gps'])} -> {out}/; "
              f"GNSS delay {s['gnss_delay_s'] * 1e3:.0f} ms ({s['gnss_delay_from']}) applied, clock drift "
              f"{s['clock_fit']['drift_ppm']:.1f} ppm, residual {s['clock_fit']['residual_rms_ms']:.1f} ms RMS",
              highlight=False)
    gaps = [f"{name.upper()} {g['count']} (the longest {g['max_s']:.2f} s, {g['max_at_s']:.1f} s after the start)"
            for name in ("imu", "gnss") if (g := s["dropouts"].get(name, {})).get("count")]
    if gaps:
        con.print(f"gaps in the data: {'; '.join(gaps)}", highlight=False)
    if s["yaw_resets"]:
        con.print(f"autopilot yaw resets: {len(s['yaw_resets'])}, the last at {format_gps(s['yaw_resets'][-1]['t_gps'])}",
                  highlight=False)
    for w in s["warnings"]:
        warn(w)


_RIG_HELP = "Rig TOML overriding the one read from the log's parameters."
_IMU_HELP = "IMU instance (default: the autopilot's selected/first IMU)."
_GNSS_HELP = "GNSS receiver instance (default: the autopilot's selected/first receiver)."


def _autopilot_command(kind: str, log_help: str, what: str) -> None:
    """Register ``aeromap import <kind>``: one autopilot log into a flight folder."""
    def command(log: Path = typer.Argument(..., help=log_help),
                out: Path = typer.Option(..., "--out", help="Flight folder to write."),
                rig: Path = typer.Option(None, "--rig", help=_RIG_HELP),
                imu_instance: int = typer.Option(None, "--imu-instance", help=_IMU_HELP),
                gnss_instance: int = typer.Option(None, "--gnss-instance", help=_GNSS_HELP),
                force: bool = typer.Option(False, "--force", help=_FORCE_HELP)):
        _autopilot_cmd(kind, log, out, rig, imu_instance, gnss_instance, force)

    command.__doc__ = (f"{what} flight log -> a flight folder (raw/imu.mip, raw/gnss.pos, "
                       "reference/autopilot.parquet, flight.toml). OUT must be new or empty (or give --force); "
                       "nothing is left of a failed import.")
    app.command(kind)(command)


_autopilot_command("ulog", "PX4 ULog (.ulg).", "PX4")
_autopilot_command("dataflash", "ArduPilot DataFlash log (.bin, or its text form .log).", "ArduPilot")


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

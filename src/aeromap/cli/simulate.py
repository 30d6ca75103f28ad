"""``aeromap simulate OUTDIR ...``: a virtual flight of the rig, written as a flight folder."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from aeromap.cli.common import choice, number, rig_value, warn
from aeromap.errors import ConfigError
from aeromap.rig import GnssConfig, ImuConfig, LidarConfig, Rig, load_flight_toml
from aeromap.sim import MAX_DURATION_S, MAX_SEED
from aeromap.sim.scene import SCENES


def _windows(text: list[str], what: str) -> list[tuple[float, float]]:
    out = []
    for item in text:
        try:
            a, b = (float(v) for v in item.split(":"))
        except ValueError:
            raise ConfigError(f"--{what} {item!r}: allowed: START:END in seconds") from None
        if not 0 <= a < b < float("inf"):
            raise ConfigError(f"--{what} {item}: allowed: START:END with 0 <= START < END (s)")
        out.append((a, b))
    return out


def _numbers(text: str, what: str, counts: tuple[int, ...], meaning: str) -> tuple[float, ...]:
    """Comma-separated numbers, as many as one of ``counts``, each within -360..360."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) not in counts or not all(abs(v) <= 360 for v in values):
        raise ConfigError(f"--{what} {text!r}: allowed: {meaning} (-360..360)")
    return values


def simulate_cmd(outdir: Path = typer.Argument(..., help="Flight folder to write."),
                 mission: str = typer.Option("survey", help="survey, cross-survey (boresight calibration: cross "
                                                            "lines at two heights), hover, static, crab (the survey "
                                                            "flown sideways), walk (hand-held), vehicle (a car that "
                                                            "reverses) or a waypoint CSV file (n,e,d[,yaw_deg])."),
                 duration: float = typer.Option(None, parser=number(gt=0, le=MAX_DURATION_S, unit="s"),
                                                help="Seconds to fly (default: one circuit of the mission)."),
                 seed: int = typer.Option(0, parser=number(integer=True, ge=0, le=MAX_SEED),
                                          help="Seed of every random process."),
                 no_lidar: bool = typer.Option(False, "--no-lidar", help="Skip the lidar (fast)."),
                 rig_file: Path = typer.Option(None, "--rig", help="Rig TOML to simulate (default: BRUS)."),
                 return_mode: str = typer.Option(None, parser=choice("strongest", "last", "dual"),
                                                 help="strongest, last or dual."),
                 calm: bool = typer.Option(False, "--calm", help="No wind and no disturbance torque."),
                 gnss_float_per_min: float = typer.Option(None, parser=rig_value(GnssConfig, "float_rate_per_min"),
                                                          help="RTK fixed->float switches per minute."),
                 gnss_outlier_rate: float = typer.Option(None, parser=rig_value(GnssConfig, "outlier_rate"),
                                                         help="Fraction of GNSS epochs with a gross error."),
                 gnss_outage: list[str] = typer.Option(None, help="GNSS outage START:END (s), repeatable."),
                 gnss_latency: float = typer.Option(None, parser=rig_value(GnssConfig, "latency_s"),
                                                    help="GNSS solution latency (s)."),
                 pps_lost: list[str] = typer.Option(None, help="Lidar PPS lost START:END (s), repeatable."),
                 heading_offset: float = typer.Option(None, parser=rig_value(ImuConfig, "heading_offset_deg"),
                                                      help="Constant yaw error of the IMU's filter (deg)."),
                 reorder_fraction: float = typer.Option(None, parser=rig_value(LidarConfig, "reorder_fraction"),
                                                        help="Fraction of UDP packets delayed 1-4 ms."),
                 imu_mounting: str = typer.Option(None, help="IMU mounted rotated: ROLL,PITCH,YAW (deg, sensor to "
                                                             "body; the rig file says so)."),
                 imu_noise_factor: float = typer.Option(1.0, parser=number(gt=0, le=1000),
                                                        help="The IMU's noise is this many times the rig's "
                                                             "(flight.toml keeps the rig's: a datasheet-only rig)."),
                 no_imu_attitude: bool = typer.Option(False, "--no-imu-attitude",
                                                      help="The IMU outputs no attitude of its own (no MIP 0x82)."),
                 lidar_mount_error: str = typer.Option(None, help="R,P,Y[,DX,DY,DZ]: the lidar's true mounting is the "
                                                                  "rig file's turned by R,P,Y (deg, body frame) and "
                                                                  "moved by DX,DY,DZ (m); truth/rig.toml has it."),
                 lidar_time_offset: float = typer.Option(0.0, parser=number(ge=-1, le=1, unit="s"),
                                                         help="The lidar's clock runs this many seconds behind GPS "
                                                              "time (true = stamp + offset)."),
                 scene: str = typer.Option(None, parser=choice(*SCENES),
                                           help="survey (buildings, trees, plates) or calibration (plus gable-roofed "
                                                "houses); default: calibration for the cross-survey, else survey."),
                 force: bool = typer.Option(False, "--force", help="Replace OUTDIR whole if it is not empty.")):
    """Simulate a flight of the thesis's hexacopter; raw files as a real rig records them, plus the truth.
    OUTDIR must be new or empty (or give --force); nothing is left of a failed run."""
    from aeromap.pipeline.simulate import SimulationSpec, run, with_faults
    from aeromap.sim.environment import CALM, Environment

    rig = load_flight_toml(rig_file)[0] if rig_file else Rig()
    rig = with_faults(rig, gnss_float_per_min=gnss_float_per_min, gnss_outlier_rate=gnss_outlier_rate,
                      gnss_outages=_windows(gnss_outage or [], "gnss-outage") or None, gnss_latency=gnss_latency,
                      pps_lost=_windows(pps_lost or [], "pps-lost") or None, return_mode=return_mode,
                      heading_offset_deg=heading_offset, reorder_fraction=reorder_fraction,
                      imu_mounting_rpy_deg=_numbers(imu_mounting, "imu-mounting", (3,), "ROLL,PITCH,YAW in degrees")
                      if imu_mounting else None)
    mount_error = (_numbers(lidar_mount_error, "lidar-mount-error", (3, 6), "ROLL,PITCH,YAW[,DX,DY,DZ] in deg, m")
                   if lidar_mount_error else (0.0,) * 6)
    spec = SimulationSpec(mission=mission, duration_s=duration, seed=seed, with_lidar=not no_lidar, rig=rig,
                          env=CALM if calm else Environment(), imu_noise_factor=imu_noise_factor,
                          imu_attitude=not no_imu_attitude, lidar_mount_error=mount_error,
                          lidar_time_offset_s=lidar_time_offset, scene=scene)
    con = Console(stderr=True)
    with Progress(TextColumn("simulating lidar"), BarColumn(), TimeRemainingColumn(), console=con,
                  transient=True, disable=not con.is_terminal) as bar:
        task = bar.add_task("lidar", total=1.0)
        result = run(spec, outdir, progress=lambda f: bar.update(task, completed=f), force=force)
    for what, windows in (("--gnss-outage", rig.gnss.outages), ("--pps-lost", rig.lidar.pps_lost)):
        for a, b in windows:
            if a >= result.duration_s:
                warn(f"{what} {a:g}:{b:g} starts after the flight's end ({result.duration_s:.1f} s): no effect")
    c = result.counts
    Console().print(f"simulated {result.duration_s:.1f} s of '{mission}' (seed {seed}) -> {outdir}/\n"
                    f"  raw/imu.mip {c['imu_samples']} IMU samples; raw/gnss.novatel + raw/gnss.pos "
                    f"{c['gnss_epochs']} epochs ({c['gnss_float_epochs']} float, {c['gnss_outliers']} outliers)"
                    + (f"; raw/lidar.pcap {c['lidar_data_packets']} data + {c['lidar_position_packets']} position "
                       f"packets ({c['lidar_delayed_packets']} delayed)" if 'lidar_data_packets' in c else "")
                    + "\n  truth/trajectory.parquet, truth/scene.json, truth/rig.toml, flight.toml", highlight=False)

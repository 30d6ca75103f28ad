"""``aeromap trajectory FLIGHT``: the filtered trajectory of a flight folder."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import choice, number
from aeromap.errors import ConfigError
from aeromap.pipeline import trajectory as traj
from aeromap.pipeline.tables import table_kind


def heading_value(text: str) -> str:
    """``--heading``: auto, imu, gnss or a yaw in degrees (-360..360)."""
    if text in ("auto", "imu", "gnss"):
        return text
    number(ge=-360, le=360, unit="deg, or auto, imu, gnss")(text)
    return text


def trajectory_cmd(flight: Path = typer.Argument(..., help="Flight folder."),
                   filter: str = typer.Option("ins", "--filter", parser=choice(*traj.FILTERS),
                                              help="ins (error-state INS + RTS smoother), "
                                                   "kf12 or kf18 (the thesis's filters)."),
                   no_smooth: bool = typer.Option(False, "--no-smooth", help="Forward filter only (ins)."),
                   out: Path = typer.Option(None, "--out", help="Output .parquet or .csv "
                                                                "(default FLIGHT/products/trajectory_<filter>.parquet)."),
                   outages: str = typer.Option(None, "--outages", help="Withhold GNSS in windows "
                                                                       "FIRST:EVERY:LENGTH[:MARGIN] s after the first epoch."),
                   heading: str = typer.Option("auto", parser=heading_value,
                                               help="Initial heading: auto, imu (IMU filter), gnss (course "
                                                    "once moving) or degrees."),
                   rate: float = typer.Option(None, parser=number(gt=0, unit="Hz"),
                                              help="Output rate (Hz); default: the IMU's samples."),
                   gnss: str = typer.Option("auto", parser=choice("auto", "pos", "novatel", "nmea"),
                                            help="GNSS source: auto, pos, novatel, nmea."),
                   attitude: str = typer.Option(None, parser=choice("off", "tilt", "full"),
                                                help="ins: updates from the IMU's own attitude: off, tilt, full "
                                                     "(default full when the IMU has an attitude output)."),
                   zupt: bool = typer.Option(False, "--zupt", help="ins: zero-velocity and zero-rate updates at rest."),
                   nhc: bool = typer.Option(False, "--nhc", help="ins: non-holonomic constraint (wheeled vehicles)."),
                   predict_rate: float = typer.Option(None, parser=number(gt=0, le=100_000, unit="Hz"),
                                                      help="kf12/kf18: prediction rate (Hz), default 500.")):
    """Fuse IMU and GNSS into the body-origin trajectory; writes the table, the per-epoch GNSS table
    (innovation, NIS, accept/reject flag) and a JSON summary beside it."""
    path = out or traj.default_path(flight, filter)
    if table_kind(path) not in ("parquet", "csv"):
        raise ConfigError(f"--out {path}: allowed: a .parquet or .csv file")
    spec = traj.Outages.parse(outages) if outages else None
    product = traj.compute(flight, filter=filter, smooth=not no_smooth, outages=spec, heading=heading,
                           rate_hz=rate, gnss_source=gnss, attitude=attitude, zupt=zupt or None,
                           nhc=nhc or None, predict_rate_hz=predict_rate)
    path = traj.write(product, path)
    m = product.meta
    counts = ", ".join(f"{v} {k}" for k, v in m["epoch_counts"].items() if v)
    Console().print(f"{filter}{'' if m['smoothed'] or filter != 'ins' else ' (forward only)'}: {m['samples']} samples "
                    f"-> {path}; GNSS epochs: {counts}; {m['wall_time_s']:.2f} s", highlight=False)

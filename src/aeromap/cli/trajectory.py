"""``aeromap trajectory FLIGHT``: the filtered trajectory of a flight folder."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import choice, number, reported_errors
from aeromap.errors import ConfigError
from aeromap.pipeline import trajectory as traj
from aeromap.pipeline.tables import table_kind


def heading_value(text: str) -> str:
    """``--heading``: auto, imu, gnss or a yaw in degrees (-360..360)."""
    if text in ("auto", "imu", "gnss"):
        return text
    number(ge=-360, le=360, unit="deg, or auto, imu, gnss")(text)
    return text


def outages_value(text: str) -> str:
    """``--outages``: FIRST:EVERY:LENGTH[:MARGIN] seconds."""
    try:
        traj.Outages.parse(text)
    except ConfigError:
        raise typer.BadParameter("allowed: FIRST:EVERY:LENGTH[:MARGIN] seconds, EVERY and LENGTH > 0") from None
    return text


def trajectory_cmd(flight: Path = typer.Argument(..., help="Flight folder."),
                   filter: str = typer.Option(None, "--filter", parser=choice(*traj.FILTERS),
                                              help="ins (error-state INS + RTS smoother, the default), kf12 or "
                                                   "kf18 (the thesis's filters)."),
                   no_smooth: bool = typer.Option(False, "--no-smooth", help="Forward filter only (ins)."),
                   out: Path = typer.Option(None, "--out", help="Output .parquet or .csv "
                                                                "(default FLIGHT/products/trajectory_<filter>.parquet)."),
                   outages: str = typer.Option(None, "--outages", parser=outages_value, help="Withhold GNSS in windows "
                                                                       "FIRST:EVERY:LENGTH[:MARGIN] s after the first epoch."),
                   heading: str = typer.Option(None, parser=heading_value,
                                               help="Initial heading: auto, imu (IMU filter), gnss (course "
                                                    "once moving) or degrees."),
                   rate: float = typer.Option(None, parser=number(gt=0, unit="Hz"),
                                              help="Output rate (Hz); default: the IMU's samples."),
                   gnss: str = typer.Option(None, parser=choice("auto", "pos", "novatel", "nmea"),
                                            help="GNSS source: auto (the default), pos, novatel, nmea."),
                   attitude: str = typer.Option(None, parser=choice("off", "tilt", "full"),
                                                help="ins: updates from the IMU's own attitude: off, tilt, full "
                                                     "(default full when the IMU has an attitude output)."),
                   zupt: bool = typer.Option(False, "--zupt", help="ins: zero-velocity and zero-rate updates at rest."),
                   nhc: bool = typer.Option(False, "--nhc", help="ins: non-holonomic constraint (wheeled vehicles)."),
                   predict_rate: float = typer.Option(None, parser=number(gt=0, le=100_000, unit="Hz"),
                                                      help="kf12/kf18: prediction rate (Hz), default 500."),
                   force: bool = typer.Option(False, "--force", help="Recompute even if the product is current.")):
    """Fuse IMU and GNSS into the body-origin trajectory; writes the table, the per-epoch GNSS table
    (innovation, NIS, accept/reject flag) and a JSON summary beside it. Without --out it is the
    flight's product (FLIGHT/products/trajectory_<filter>.parquet), reused while its inputs, options
    (these flags over FLIGHT/aeromap.toml) and code are unchanged."""
    from aeromap.pipeline import products
    from aeromap.pipeline.config import load_config
    from aeromap.pipeline.flight import Flight

    if out is not None and table_kind(out) not in ("parquet", "csv"):
        raise ConfigError(f"--out {out}: allowed: a .parquet or .csv file")
    overrides = {}
    for key, value in (("filter", filter), ("heading", heading), ("gnss", gnss), ("smooth", False if no_smooth else None), ("outages", outages), ("rate_hz", rate),
                       ("attitude", attitude), ("zupt", True if zupt else None), ("nhc", True if nhc else None),
                       ("predict_rate_hz", predict_rate)):
        if value is not None:
            overrides[key] = value
    with reported_errors():
        f = Flight(flight)
        section = load_config(f.path, overrides={"trajectory": overrides}).section("trajectory")
        if out is None:
            made = products.trajectory(f, section, force=force)
            path = made.files[0]
            m = json.loads(Path(str(path) + ".json").read_text())
            how = "reused: inputs, options and code unchanged (--force to recompute)" if made.reused else \
                f"{m['wall_time_s']:.2f} s"
        else:
            product = traj.compute(f, **products.compute_options(section))
            path = traj.write(product, out)
            m = product.meta
            how = f"{m['wall_time_s']:.2f} s"
    counts = ", ".join(f"{v} {k}" for k, v in m["epoch_counts"].items() if v)
    name = section["filter"]
    Console().print(f"{name}{'' if m['smoothed'] or name != 'ins' else ' (forward only)'}: {m['samples']} samples "
                    f"-> {path}; GNSS epochs: {counts}; {how}", highlight=False)

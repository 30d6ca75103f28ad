"""``aeromap trajectory FLIGHT``: the filtered trajectory of a flight folder."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import reported_errors
from aeromap.nav.config import parse_time_offset
from aeromap.pipeline import trajectory as traj


def trajectory_cmd(flight: Path = typer.Argument(..., help="Flight folder."),
                   filter: str = typer.Option("ins", "--filter", help="ins (error-state INS + RTS smoother), "
                                                                      "kf12 or kf18 (the thesis's filters)."),
                   no_smooth: bool = typer.Option(False, "--no-smooth", help="Forward filter only (ins)."),
                   out: Path = typer.Option(None, "--out", help="Output .parquet or .csv "
                                                                "(default FLIGHT/products/trajectory_<filter>.parquet)."),
                   outages: str = typer.Option(None, "--outages", help="Withhold GNSS in windows "
                                                                       "FIRST:EVERY:LENGTH[:MARGIN] s after the first epoch."),
                   heading: str = typer.Option("auto", help="Initial heading: auto (the IMU filter's when it agrees "
                                                            "with the data, else aligned from the data), align "
                                                            "(from the data: velocity matching over heading "
                                                            "hypotheses), imu, gnss (course = heading) or degrees."),
                   time_offset: str = typer.Option("auto", "--time-offset",
                                                   help="IMU-GNSS time offset: auto (estimated), off, or seconds "
                                                        "added to the IMU's times."),
                   time_scale: str = typer.Option("gnss", "--time-scale", help="Times of the output: gnss (the "
                                                                              "GNSS solution's) or imu."),
                   rate: float = typer.Option(None, help="Output rate (Hz); default: the IMU's samples."),
                   gnss: str = typer.Option("auto", help="GNSS source: auto, pos, novatel, nmea."),
                   attitude: str = typer.Option(None, help="ins: updates from the IMU's own attitude: auto, off, tilt, "
                                                           "full (default auto: full when its yaw agrees with the "
                                                           "data, else tilt)."),
                   zupt: bool = typer.Option(None, "--zupt/--no-zupt", help="ins: zero-velocity and zero-rate "
                                                                            "updates at rest (default: on)."),
                   nhc: bool = typer.Option(None, "--nhc/--no-nhc", help="ins: non-holonomic constraint (default: "
                                                                         "from the rig's platform kind)."),
                   noise: str = typer.Option(None, help="ins: IMU noise: auto (the flight's in motion, at least the "
                                                        "rig's) or rig."),
                   predict_rate: float = typer.Option(None, help="kf12/kf18: prediction rate (Hz), default 500.")):
    """Fuse IMU and GNSS into the body-origin trajectory; writes the table, the per-epoch GNSS table
    (innovation, NIS, accept/reject flag) and a JSON summary beside it (time offset, heading found,
    constraints, noise used, health)."""
    with reported_errors():
        spec = traj.Outages.parse(outages) if outages else None
        product = traj.compute(flight, filter=filter, smooth=not no_smooth, outages=spec, heading=heading,
                               rate_hz=rate, gnss_source=gnss, attitude=attitude, zupt=zupt, nhc=nhc, noise=noise,
                               time_offset=parse_time_offset(time_offset), time_scale=time_scale,
                               predict_rate_hz=predict_rate)
        path = traj.write(product, out or traj.default_path(flight, filter))
        product.close()
    m = product.meta
    con = Console()
    notice = m.get("platform", {}).get("notice")
    if notice:
        con.print(f"notice: {notice}", highlight=False, markup=False)
    counts = ", ".join(f"{v} {k}" for k, v in m["epoch_counts"].items() if v)
    extra = ""
    if filter == "ins":
        h = m["heading_init"]
        sd = f" ± {h['sd_deg']:.2f}" if h.get("sd_deg") is not None else ""
        extra = (f"; heading {h['yaw_deg']:.2f}{sd} deg ({h['method']}); time offset {m['time_offset_s'] * 1e3:.1f} "
                 f"± {m['time_offset_sd_s'] * 1e3:.1f} ms; health {m['health']['status']}")
    con.print(f"{filter}{'' if m['smoothed'] or filter != 'ins' else ' (forward only)'}: {m['samples']} samples "
              f"-> {path}; GNSS epochs: {counts}{extra}; "
              f"{m['wall_time_s'] + m.get('write_time_s', 0.0):.2f} s", highlight=False, markup=False)

"""``aeromap trajectory FLIGHT``: the filtered trajectory of a flight folder."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import choice, number
from aeromap.errors import ConfigError
from aeromap.nav.config import parse_time_offset
from aeromap.pipeline import trajectory as traj
from aeromap.pipeline.tables import table_kind


def heading_value(text: str) -> str:
    """``--heading``: auto, align, imu, gnss or a yaw in degrees (-360..360)."""
    if text in ("auto", "align", "imu", "gnss"):
        return text
    number(ge=-360, le=360, unit="deg, or auto, align, imu, gnss")(text)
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
                   outages: str = typer.Option(None, "--outages", parser=outages_value,
                                               help="Withhold GNSS in windows FIRST:EVERY:LENGTH[:MARGIN] s after "
                                                    "the first epoch (no window starts within MARGIN s of the "
                                                    "last epoch; default 30)."),
                   heading: str = typer.Option(None, parser=heading_value,
                                               help="Initial heading: auto (the default: the IMU filter's when it "
                                                    "agrees with the data, else aligned from the data), align "
                                                    "(velocity matching over heading hypotheses), imu, gnss "
                                                    "(course = heading) or degrees."),
                   time_offset: str = typer.Option(None, "--time-offset",
                                                   help="ins: IMU-GNSS time offset: auto (the default: estimated), "
                                                        "off, or seconds added to the IMU's times."),
                   time_scale: str = typer.Option(None, "--time-scale", parser=choice("gnss", "imu"),
                                                  help="ins: times of the output: gnss (the default: the GNSS "
                                                       "solution's) or imu."),
                   rate: float = typer.Option(None, parser=number(gt=0, unit="Hz"),
                                              help="Output rate (Hz); default: the IMU's samples."),
                   gnss: str = typer.Option(None, parser=choice("auto", "pos", "novatel", "nmea"),
                                            help="GNSS source: auto (the default), pos, novatel, nmea."),
                   attitude: str = typer.Option(None, parser=choice("auto", "off", "tilt", "full"),
                                                help="ins: updates from the IMU's own attitude: auto (the default: "
                                                     "full when its yaw agrees with the data, else tilt), off, "
                                                     "tilt, full."),
                   zupt: bool = typer.Option(None, "--zupt/--no-zupt", help="ins: zero-velocity and zero-rate "
                                                                            "updates at rest (default: on)."),
                   nhc: bool = typer.Option(None, "--nhc/--no-nhc", help="ins: non-holonomic constraint (default: "
                                                                         "from the rig's platform kind)."),
                   noise: str = typer.Option(None, parser=choice("auto", "rig"),
                                             help="ins: IMU noise: auto (the default: the flight's in motion, at "
                                                  "least the rig's) or rig."),
                   predict_rate: float = typer.Option(None, parser=number(gt=0, le=100_000, unit="Hz"),
                                                      help="kf12/kf18: prediction rate (Hz), default 500."),
                   force: bool = typer.Option(False, "--force", help="Recompute even if the product is current.")):
    """Fuse IMU and GNSS into the body-origin trajectory; writes the table, the per-epoch GNSS table
    (innovation, NIS, accept/reject flag) and a JSON summary beside it (time offset, heading found,
    constraints, noise used, health). Without --out it is the flight's product
    (FLIGHT/products/trajectory_<filter>.parquet), reused while its inputs, options (these flags over
    FLIGHT/aeromap.toml) and code are unchanged."""
    from aeromap.pipeline import products
    from aeromap.pipeline.config import load_config
    from aeromap.pipeline.flight import Flight

    if out is not None and table_kind(out) not in ("parquet", "csv"):
        raise ConfigError(f"--out {out}: allowed: a .parquet or .csv file")
    overrides = {}
    for key, value in (("filter", filter), ("heading", heading), ("gnss", gnss),
                       ("smooth", False if no_smooth else None), ("outages", outages), ("rate_hz", rate),
                       ("attitude", attitude), ("zupt", zupt), ("nhc", nhc), ("noise", noise),
                       ("time_offset", parse_time_offset(time_offset)), ("time_scale", time_scale),
                       ("predict_rate_hz", predict_rate)):
        if value is not None:
            overrides[key] = value
    f = Flight(flight)
    section = load_config(f.path, overrides={"trajectory": overrides}).section("trajectory")
    if out is None:
        made = products.trajectory(f, section, force=force)
        path = made.files[0]
        m = json.loads(Path(str(path) + ".json").read_text())
        how = "reused: inputs, options and code unchanged (--force to recompute)" if made.reused else \
            f"{m['wall_time_s'] + m.get('write_time_s', 0.0):.2f} s"
    else:
        product = traj.compute(f, **products.compute_options(section))
        path = traj.write(product, out)
        product.close()
        m = product.meta
        how = f"{m['wall_time_s'] + m.get('write_time_s', 0.0):.2f} s"
    con = Console()
    notice = m.get("platform", {}).get("notice")
    if notice:
        con.print(f"notice: {notice}", highlight=False, markup=False)
    counts = ", ".join(f"{v} {k}" for k, v in m["epoch_counts"].items() if v)
    name = section["filter"]
    found = ""
    if name == "ins":
        h = m["heading_init"]
        sd = f" ± {h['sd_deg']:.2f}" if h.get("sd_deg") is not None else ""
        found = (f"; heading {h['yaw_deg']:.2f}{sd} deg ({h['method']}); time offset {m['time_offset_s'] * 1e3:.1f} "
                 f"± {m['time_offset_sd_s'] * 1e3:.1f} ms; health {m['health']['status']}")
    con.print(f"{name}{'' if m['smoothed'] or name != 'ins' else ' (forward only)'}: {m['samples']} samples "
              f"-> {path}; GNSS epochs: {counts}{found}; {how}", highlight=False, markup=False)

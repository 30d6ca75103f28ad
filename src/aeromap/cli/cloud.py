"""``aeromap cloud FLIGHT|PCAP --out cloud.laz``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import byte_progress, check_range_pair, choice, count, number, warn
from aeromap.errors import ConfigError
from aeromap.pipeline.cloud import RETURNS, build_cloud


def cloud_cmd(source: Path = typer.Argument(..., help="Flight folder, or a bare capture (.pcap/.pcapng)."),
              out: Path = typer.Option(..., "--out", help="cloud.las or cloud.laz (plus cloud.laz.json)."),
              trajectory: str = typer.Option("ins", help="ins, kf18, kf12 (computed, or reused from the flight's "
                                                         "products/), raw (GNSS + IMU attitude), truth (simulated "
                                                         "flights) or a trajectory file."),
              crs: str = typer.Option(None, help="utm (default: the flight's zone), ned, or any EPSG code / CRS "
                                                 "string (projected or geographic; a compound CRS brings its "
                                                 "own vertical)."),
              vertical: str = typer.Option("ellipsoidal", help="Heights: ellipsoidal (WGS84), EGM2008, EGM96 or "
                                                               "EPSG:XXXX of a vertical CRS (through PROJ's "
                                                               "geoid grid; an error if it is not installed)."),
              las_version: str = typer.Option("1.4", "--las-version", parser=choice("1.4", "1.2"),
                                              help="1.4 (point format 6) or 1.2 (point format 3, for LAS 1.2/1.3 "
                                                   "readers)."),
              wkt: str = typer.Option("WKT1", parser=choice("WKT1", "WKT2"),
                                      help="CRS record of LAS 1.4: WKT1 (the spec's, as PDAL writes) or WKT2."),
              t_u: float = typer.Option(0.05, "--confirm-window", parser=number(gt=0, le=10, unit="s"),
                                        help="Reorder confirmation window t_u (s)."),
              min_range: float = typer.Option(0.5, parser=number(ge=0, unit="m"),
                                              help="Drop returns nearer than this (m)."),
              max_range: float = typer.Option(130.0, parser=number(gt=0, unit="m"),
                                              help="Drop returns farther than this (m)."),
              returns: str = typer.Option("all", parser=choice(*RETURNS, note="the VLP-16 has no first return"),
                                          help="all, strongest or last (dual-return captures)."),
              chunk_seconds: float = typer.Option(None, parser=number(gt=0, unit="s"),
                                                  help="Capture seconds per processing chunk (memory)."),
              pose: str = typer.Option(None, help="Bare capture: static pose N,E,D,ROLL,PITCH,YAW (m, deg) "
                                                  "into a local frame; default: the sensor frame."),
              rig: Path = typer.Option(None, help="Rig file whose lidar mounting and time offset to use instead "
                                                  "of the flight's (e.g. FLIGHT/products/rig_calibrated.toml)."),
              strip_adjust: bool = typer.Option(False, "--strip-adjust", help="Apply the per-line strip "
                                                "corrections aeromap calibrate computed with --rig (products/"
                                                                  "strip_adjustment.json for the flight's own "
                                                                  "calibrated rig, RIG.strip_adjustment.json beside "
                                                                  "any other).")):
    """Georeference valid lidar returns along a trajectory and write LAS/LAZ with its CRS
    (a bare capture: in the sensor frame or with a static pose)."""
    check_range_pair(min_range, max_range)
    if pose is not None and source.is_dir():
        raise ConfigError(f"--pose {pose}: applies to a bare capture only; {source} is a flight folder, whose "
                          "trajectory places the points (--trajectory)")
    pcap = source / "raw/lidar.pcap" if source.is_dir() else source
    size = pcap.stat().st_size if pcap.exists() else 0
    with byte_progress(size, "cloud") as bar:
        task = bar.add_task("cloud", total=size)
        s = build_cloud(source, out, trajectory=trajectory, crs=crs, t_u=t_u, min_range=min_range,
                        max_range=max_range, returns=returns, chunk_seconds=chunk_seconds, pose=pose,
                        vertical=vertical, las_version=las_version, wkt=wkt, rig=rig,
                        strip_adjust=strip_adjust,
                        progress=lambda pos: bar.update(task, completed=pos))
    con = Console()
    if "trajectory" in s:
        con.print(f"{s['points_out']} of {s['points_in']} returns -> {out} ({s['crs']}, trajectory "
                  f"{s['trajectory']}, {count(s['flight_lines'], 'flight line')}); packets dropped {s['packets_dropped']}; "
                  f"summary {out}.json", highlight=False)
    else:
        con.print(f"{s['points_out']} of {s['points_in']} returns -> {out} ({s['frame']} frame, no map CRS; times: "
                  f"{s['time']}); summary {out}.json", highlight=False)
        for w in s["warnings"]:
            warn(w)

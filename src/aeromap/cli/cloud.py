"""``aeromap cloud FLIGHT --out cloud.laz``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import byte_progress, reported_errors
from aeromap.pipeline.cloud import build_cloud


def cloud_cmd(flight: Path = typer.Argument(..., help="Flight folder."),
              out: Path = typer.Option(..., "--out", help="cloud.las or cloud.laz (plus cloud.laz.json)."),
              trajectory: str = typer.Option("truth", help="raw (GNSS + IMU attitude), truth (simulated flights) "
                                                          "or a trajectory file; kf12/kf18/ins are not built yet."),
              crs: str = typer.Option(None, help="utm (default: the flight's zone), ned, or any EPSG code."),
              t_u: float = typer.Option(0.05, "--confirm-window", help="Reorder confirmation window t_u (s)."),
              min_range: float = typer.Option(0.5, help="Drop returns nearer than this (m)."),
              max_range: float = typer.Option(130.0, help="Drop returns farther than this (m).")):
    """Georeference a flight's valid lidar returns along a trajectory and write LAS/LAZ with its CRS."""
    with reported_errors():
        size = (flight / "raw/lidar.pcap").stat().st_size if (flight / "raw/lidar.pcap").exists() else 0
        with byte_progress(size, "cloud") as bar:
            task = bar.add_task("cloud", total=size)
            s = build_cloud(flight, out, trajectory=trajectory, crs=crs, t_u=t_u, min_range=min_range,
                            max_range=max_range, progress=lambda pos: bar.update(task, completed=pos))
    Console().print(f"{s['points_out']} of {s['points_in']} returns -> {out} ({s['crs']}, trajectory "
                    f"{s['trajectory']}); packets dropped {s['packets_dropped']}; summary {out}.json", highlight=False)

"""``aeromap demo``: make raw files of a static rig, inspect them, decode the lidar."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.console import Console

from aeromap.cli.inspect import _print
from aeromap.pipeline.inspect import inspect_file
from aeromap.pipeline.lidar import LidarCapture, write_decoded
from aeromap.pipeline.tables import read_table
from aeromap.sim import static_rig


def demo_cmd(out: Path = typer.Option(Path("demo-out"), "--out", help="Folder for the demo's files."),
             duration: float = typer.Option(5.0, help="Recording length (s)."),
             seed: int = typer.Option(1, help="Random seed.")):
    """End-to-end demo: a simulated static rig's raw files, inspected and decoded.

    Writes raw/lidar.pcap, raw/imu.mip, raw/gnss.novatel and raw/gnss.pos the way a rig
    records them, inspects each, decodes the lidar to lidar.parquet and checks the
    decoded ground against the simulated truth.
    """
    con = Console()
    rig = static_rig.StaticRig(seed=seed)
    raw = out / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    (raw / "lidar.pcap").write_bytes(static_rig.lidar_capture(rig, duration))
    (raw / "imu.mip").write_bytes(static_rig.imu_stream(rig, duration))
    novatel_bytes, pos_text = static_rig.gnss_solutions(rig, duration)
    (raw / "gnss.novatel").write_bytes(novatel_bytes)
    (raw / "gnss.pos").write_bytes(pos_text)
    con.print(f"[bold]1.[/bold] wrote {duration:g} s of a static rig (VLP-16 {rig.height} m above flat ground "
              f"inside a {rig.wall_radius} m wall, IMU at rest, RTK-fixed GNSS) to {raw}/")
    con.print("[bold]2.[/bold] inspecting the raw files")
    for name in ("lidar.pcap", "imu.mip", "gnss.novatel", "gnss.pos"):
        _print(inspect_file(raw / name))
    decoded = out / "lidar.parquet"
    summary = write_decoded(LidarCapture(raw / "lidar.pcap"), decoded)
    cols = read_table(decoded)
    ground = cols["intensity"] == 40
    dz = cols["z"][ground] + rig.height
    con.print(f"[bold]3.[/bold] decoded {summary.returns} returns ({summary.time_column}) -> {decoded}")
    con.print(f"   ground returns: {ground.sum()}, height error mean {dz.mean() * 1000:+.2f} mm, "
              f"RMS {np.sqrt(np.mean(dz ** 2)) * 1000:.2f} mm (range noise {rig.range_noise_m * 1000:.0f} mm)")
    wall_r = np.hypot(cols["x"][~ground], cols["y"][~ground])
    con.print(f"   wall returns: {(~ground).sum()}, radius {np.median(wall_r):.3f} m "
              f"(truth {rig.wall_radius} m)")
    con.print("Not yet in the demo: flight simulation, trajectory filtering, georeferenced clouds.")

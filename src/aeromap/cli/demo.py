"""``aeromap demo``: simulate a short survey flight, inspect its raw files, decode and check the lidar."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.console import Console

from aeromap.cli.inspect import _print
from aeromap.cloud.georef import georeference
from aeromap.pipeline.inspect import inspect_file
from aeromap.pipeline.lidar import LidarCapture, write_decoded
from aeromap.pipeline.simulate import SimulationSpec, run
from aeromap.pipeline.stats import flight_stats
from aeromap.pipeline.tables import read_table
from aeromap.rig import load_flight_toml
from aeromap.sim.scene import SURFACES, Scene, distance_to_scene


def demo_cmd(out: Path = typer.Option(Path("demo-out"), "--out", help="Folder for the demo's files."),
             duration: float = typer.Option(30.0, help="Seconds of survey flight to simulate."),
             seed: int = typer.Option(1, help="Random seed.")):
    """End to end: a simulated survey flight of the thesis's hexacopter, its raw files inspected,
    the lidar decoded and georeferenced with the true trajectory, and checked against the scene."""
    con = Console()
    flight_dir = out / "flight"
    result = run(SimulationSpec(duration_s=duration, seed=seed), flight_dir)
    c = result.counts
    con.print(f"[bold]1.[/bold] simulated {duration:g} s of a lawnmower survey at 30 m in wind (seed {seed}) "
              f"-> {flight_dir}/ ({c['imu_samples']} IMU samples, {c['gnss_epochs']} GNSS epochs, "
              f"{c['lidar_data_packets']} lidar packets)")
    con.print("[bold]2.[/bold] inspecting the raw files")
    for name in ("lidar.pcap", "imu.mip", "gnss.novatel", "gnss.pos"):
        _print(inspect_file(flight_dir / "raw" / name))
    s = flight_stats(flight_dir)
    con.print(f"[bold]3.[/bold] after-landing check: all sensors valid {100 * s['all_valid_fraction']:.1f} % of "
              f"the flight, IMU + GNSS {100 * s['trajectory_valid_fraction']:.1f} %")
    decoded = out / "lidar.parquet"
    summary = write_decoded(LidarCapture(flight_dir / "raw/lidar.pcap"), decoded)
    cols = read_table(decoded)
    truth = read_table(flight_dir / "truth/trajectory.parquet")
    rig = load_flight_toml(flight_dir / "flight.toml")[0]
    pts = georeference(cols["t_gps"], np.stack([cols["x"], cols["y"], cols["z"]], 1), truth["t_gps"],
                       np.stack([truth["n"], truth["e"], truth["d"]], 1),
                       np.stack([truth["roll"], truth["pitch"], truth["yaw"]], 1),
                       rig.lidar.mounting.C_sensor_to_body, rig.lidar.mounting.lever_arm_m)
    dist, surface = distance_to_scene(Scene.from_json((flight_dir / "truth/scene.json").read_text()), pts)
    con.print(f"[bold]4.[/bold] decoded {summary.returns} returns ({summary.time_column}) -> {decoded}; "
              f"georeferenced with the true trajectory:")
    for sid in np.unique(surface):
        sel = surface == sid
        con.print(f"   {SURFACES[int(sid)]:>6}: {sel.sum():>9} points, distance to the true surface RMS "
                  f"{np.sqrt(np.mean(dist[sel] ** 2)) * 100:.1f} cm")
    con.print(f"   all: RMS {np.sqrt(np.mean(dist ** 2)) * 100:.1f} cm (lidar range noise "
              f"{rig.lidar.range_noise_sd_m * 100:.0f} cm)")
    con.print("Not yet in the demo: trajectory filtering (kf12, kf18, ins), clouds from filtered trajectories.")

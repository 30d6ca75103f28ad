"""``aeromap demo``: a simulated survey flight end to end: raw files, trajectory filters, clouds, accuracy."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from aeromap.cli.common import number
from aeromap.cli.inspect import _print
from aeromap.pipeline import evaluate, plots
from aeromap.pipeline import trajectory as trajectories
from aeromap.pipeline.cloud import build_cloud
from aeromap.pipeline.cloud_accuracy import evaluate_cloud, read_cloud, to_ned
from aeromap.pipeline.inspect import inspect_file
from aeromap.pipeline.simulate import MAX_DURATION_S, MAX_SEED, SimulationSpec, run
from aeromap.pipeline.stats import flight_stats
from aeromap.rig import load_flight_toml
from aeromap.sim.scene import Scene, distance_to_scene

FILTERS = ("kf12", "kf18", "ins")


def demo_cmd(out: Path = typer.Option(Path("demo-out"), "--out", help="Folder for the demo's files."),
             duration: float = typer.Option(30.0, parser=number(gt=0, le=MAX_DURATION_S, unit="s"),
                                            help="Seconds of survey flight to simulate."),
             seed: int = typer.Option(1, parser=number(integer=True, ge=0, le=MAX_SEED), help="Random seed.")):
    """End to end: a simulated survey flight of the thesis's hexacopter, its raw files inspected, the
    trajectory filtered three ways and scored against the truth, clouds built from each trajectory
    and scored against the true scene, with figures."""
    con = Console()
    started = time.perf_counter()
    flight_dir = out / "flight"
    result = run(SimulationSpec(duration_s=duration, seed=seed), flight_dir, force=True)  # the demo's own folder
    c = result.counts
    con.print(f"[bold]1.[/bold] simulated {duration:g} s of a lawnmower survey at 30 m in wind (seed {seed}) "
              f"-> {flight_dir}/ ({c['imu_samples']} IMU samples, {c['gnss_epochs']} GNSS epochs, "
              f"{c['lidar_data_packets']} lidar packets)")
    con.print("[bold]2.[/bold] the raw files")
    for name in ("lidar.pcap", "imu.mip", "gnss.novatel", "gnss.pos"):
        _print(inspect_file(flight_dir / "raw" / name))
    s = flight_stats(flight_dir)
    con.print(f"   after-landing check: all sensors valid {100 * s['all_valid_fraction']:.1f} % of the flight, "
              f"IMU + GNSS {100 * s['trajectory_valid_fraction']:.1f} %")

    con.print("[bold]3.[/bold] trajectory: the thesis's kf12 and kf18, the error-state INS with RTS smoother")
    plot_dir = out / "plots"
    truth = flight_dir / "truth/trajectory.parquet"
    scores = {}
    for name in FILTERS:
        path = trajectories.write(trajectories.compute(flight_dir, filter=name),
                                  trajectories.default_path(flight_dir, name))
        r = evaluate.evaluate(path, truth)
        plots.truth_figures(r["_traj"], r["_truth"], r.get("_raw_series"), plot_dir, name)
        scores[name] = r
    t = Table(title="trajectory against the truth (RMS)")
    for col in ("", "3D m", "horiz. m", "vert. m", "roll °", "pitch °", "yaw °", "NEES"):
        t.add_column(col, justify="right")
    r0 = scores["ins"]
    t.add_row("raw", f"{r0['raw_gnss_pos_rmse_3d_m']:.3f}", f"{r0['raw_gnss_pos_rmse_h_m']:.3f}",
              f"{r0['raw_gnss_pos_rmse_v_m']:.3f}", f"{r0['raw_imu_roll_rmse_deg']:.3f}",
              f"{r0['raw_imu_pitch_rmse_deg']:.3f}", f"{r0['raw_imu_yaw_rmse_deg']:.3f}", "-")
    for name, r in scores.items():
        t.add_row(name, f"{r['pos_rmse_3d_m']:.3f}", f"{r['pos_rmse_h_m']:.3f}", f"{r['pos_rmse_v_m']:.3f}",
                  f"{r['roll_rmse_deg']:.3f}", f"{r['pitch_rmse_deg']:.3f}", f"{r['yaw_rmse_deg']:.3f}",
                  f"{r['nees_mean']:.2f}")
    con.print(t)
    con.print("   raw: GNSS positions moved to the body origin with the true attitude; the IMU filter's attitude")
    lo, hi = r0["nees_band95"]
    con.print(f"   ins: position {r0['ratio_pos_rmse_3d_m']:.2f}x the raw GNSS, roll {r0['ratio_roll_rmse_deg']:.2f}x "
              f"the raw IMU attitude; NEES 95 % band {lo:.2f}-{hi:.2f}; figures in {plot_dir}/")

    con.print("[bold]4.[/bold] point clouds from each trajectory, against the true scene")
    rig, meta = load_flight_toml(flight_dir / "flight.toml")
    scene = Scene.from_json((flight_dir / "truth/scene.json").read_text())
    origin = (np.radians(meta["origin_lat_deg"]), np.radians(meta["origin_lon_deg"]), meta["origin_h_m"])
    t = Table(title="map accuracy (distance of the points to the true surfaces)")
    for col in ("trajectory", "points", "RMS m", "p95 m", "plane thick. m", "line offset m"):
        t.add_column(col, justify="right")
    panels = {}
    for name in ("raw",) + FILTERS + ("truth",):
        cloud = out / f"cloud_{name}.las"
        build_cloud(flight_dir, cloud, trajectory=name)
        e = evaluate_cloud(cloud, flight_dir / "truth/scene.json")
        so = e.get("strip_offset_rmse_m")
        t.add_row(name, str(e["points"]), f"{e['dist_rmse_m']:.4f}", f"{e['dist_p95_m']:.4f}",
                  f"{e['plane_thickness_rmse_m']:.4f}", f"{so:.4f}" if so is not None else "-")
        if name in ("raw", "kf18", "ins"):
            xyz, _, crs = read_cloud(cloud)
            ned = to_ned(xyz[::10], crs, origin)
            panels[name] = (ned, distance_to_scene(scene, ned)[0])
    con.print(t)
    image = plots.topdown_figure(panels, plot_dir / "clouds_topdown.png")
    con.print(f"   lidar range noise {100 * rig.lidar.range_noise_sd_m:.0f} cm: the physical limit. Top-down comparison "
              f"-> {image}; clouds (UTM, LAS 1.4) in {out}/")
    con.print(f"done in {time.perf_counter() - started:.0f} s")

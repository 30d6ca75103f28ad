"""``aeromap demo``: a simulated survey flight end to end through ``aeromap process``."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from aeromap.cli.common import number
from aeromap.sim import MAX_DURATION_S, MAX_SEED
from aeromap.errors import ConfigError

FILTERS = ("kf12", "kf18", "ins")


def _folder_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def demo_cmd(out: Path = typer.Option(Path("demo-out"), "--out", help="Folder for the demo's files."),
             duration: float = typer.Option(25.0, parser=number(gt=6, le=MAX_DURATION_S, unit="s"),
                                            help="Seconds of survey flight to simulate."),
             seed: int = typer.Option(1, parser=number(integer=True, ge=0, le=MAX_SEED), help="Random seed.")):
    """End to end: a simulated survey flight of the thesis's hexacopter (GNSS fixed/float switches, a
    window without lidar PPS lock), its raw files inspected, then ``aeromap process`` with each
    filter (trajectory, LAZ cloud, report), every trajectory and cloud scored against the truth."""
    from aeromap.cli.inspect import _print
    from aeromap.pipeline import evaluate, plots
    from aeromap.pipeline.cloud import read_preview
    from aeromap.pipeline.cloud_accuracy import evaluate_cloud
    from aeromap.pipeline.config import load_config
    from aeromap.pipeline.flight import Flight
    from aeromap.pipeline.inspect import inspect_file
    from aeromap.pipeline.process import cloud_paths, process_flight
    from aeromap.pipeline.simulate import SimulationSpec, run, with_faults
    from aeromap.rig import Rig
    from aeromap.sim.scene import Scene, distance_to_scene

    con = Console()
    started = time.perf_counter()
    flight_dir = out / "flight"
    if duration <= 6:
        raise ConfigError(f"--duration {duration:g}: must be more than 6 s")
    pps_gap = (0.4 * duration, 0.4 * duration + 2.0)
    rig = with_faults(Rig(), gnss_float_per_min=2.0, pps_lost=[pps_gap])
    result = run(SimulationSpec(duration_s=duration, seed=seed, rig=rig), flight_dir, force=True)  # the demo's own
    c = result.counts
    con.print(f"[bold]1.[/bold] simulated {duration:g} s of a lawnmower survey at 30 m in wind (seed {seed}; GNSS "
              f"fixed->float switches 2/min, lidar PPS lost {pps_gap[0]:g}-{pps_gap[1]:g} s) -> {flight_dir}/ "
              f"({c['imu_samples']} IMU samples, {c['gnss_epochs']} GNSS epochs of which {c['gnss_float_epochs']} "
              f"float, {c['lidar_data_packets']} lidar packets)")
    con.print("[bold]2.[/bold] the raw files")
    for name in ("lidar.pcap", "imu.mip", "gnss.novatel", "gnss.pos"):
        _print(inspect_file(flight_dir / "raw" / name))

    con.print("[bold]3.[/bold] aeromap process with each filter: tables -> trajectory -> cloud (LAZ) -> report")
    flight = Flight(flight_dir)
    truth = flight_dir / "truth/trajectory.parquet"
    scene = Scene.from_json((flight_dir / "truth/scene.json").read_text())
    runs, scores = {}, {}
    for name in ("raw", "truth") + FILTERS:  # ins last: its report is the flight's report
        filt = name if name in FILTERS else "ins"
        cfg = load_config(flight_dir, overrides={"trajectory": {"filter": filt}, "cloud": {"trajectory": name}})
        runs[name] = process_flight(flight, config=cfg, until="report" if name == "ins" else "cloud")
        if name in FILTERS:
            scores[name] = evaluate.evaluate(runs[name]["stages"]["trajectory"]["files"][0], truth,
                                             flight=flight_dir)
            plots.truth_figures(scores[name]["_traj"], scores[name]["_truth"], scores[name].get("_raw_series"),
                                out / "plots", name)
    first = runs["raw"]
    con.print(f"   after-landing check: all sensors valid {100 * first['validity']['all_valid_fraction']:.1f} % "
              f"of the flight, IMU + GNSS {100 * first['validity']['trajectory_valid_fraction']:.1f} %")
    t = Table(title="trajectory against the truth (RMS)")
    for col in ("", "3D m", "horiz. m", "vert. m", "roll °", "pitch °", "yaw °", "NEES", "GNSS rejected"):
        t.add_column(col, justify="right")
    r0 = scores["ins"]
    t.add_row("raw", f"{r0['raw_gnss_pos_rmse_3d_m']:.3f}", f"{r0['raw_gnss_pos_rmse_h_m']:.3f}",
              f"{r0['raw_gnss_pos_rmse_v_m']:.3f}", f"{r0['raw_imu_roll_rmse_deg']:.3f}",
              f"{r0['raw_imu_pitch_rmse_deg']:.3f}", f"{r0['raw_imu_yaw_rmse_deg']:.3f}", "-", "-")
    for name, r in scores.items():
        t.add_row(name, f"{r['pos_rmse_3d_m']:.3f}", f"{r['pos_rmse_h_m']:.3f}", f"{r['pos_rmse_v_m']:.3f}",
                  f"{r['roll_rmse_deg']:.3f}", f"{r['pitch_rmse_deg']:.3f}", f"{r['yaw_rmse_deg']:.3f}",
                  f"{r['nees_mean']:.2f}", str(runs[name]["trajectory"]["gnss_rejected"]))
    con.print(t)
    lo, hi = r0["nees_band95"]
    con.print("   raw: GNSS positions moved to the body origin with the true attitude; the IMU filter's attitude")
    con.print(f"   ins: position {r0['ratio_pos_rmse_3d_m']:.2f}x the raw GNSS, roll {r0['ratio_roll_rmse_deg']:.2f}x "
              f"the raw IMU attitude; NEES 95 % band {lo:.2f}-{hi:.2f}; figures in {out / 'plots'}/")

    con.print("[bold]4.[/bold] point clouds from each trajectory, against the true scene")
    t = Table(title="map accuracy (distance of the points to the true surfaces)")
    for col in ("trajectory", "points", "RMS m", "p95 m", "plane thick. m", "line offset m", "file"):
        t.add_column(col, justify="right")
    panels = {}
    for name in ("raw",) + FILTERS + ("truth",):
        cloud = cloud_paths(flight, name, "laz")[0]
        e = evaluate_cloud(cloud, flight_dir / "truth/scene.json")
        so = e.get("strip_offset_rmse_m")
        t.add_row(name, f"{e['points']:,}", f"{e['dist_rmse_m']:.4f}", f"{e['dist_p95_m']:.4f}",
                  f"{e['plane_thickness_rmse_m']:.4f}", f"{so:.4f}" if so is not None else "-",
                  f"{cloud.stat().st_size / 1e6:.0f} MB")
        if name in ("raw", "kf18", "ins"):
            ned = read_preview(cloud_paths(flight, name, "laz")[2])["ned"]
            panels[name] = (ned, distance_to_scene(scene, ned)[0])
    con.print(t)
    image = plots.topdown_figure(panels, out / "plots/clouds_topdown.png", cell=1.0)
    con.print(f"   lidar range noise {100 * rig.lidar.range_noise_sd_m:.0f} cm: the physical limit. Top-down "
              f"comparison -> {image}")
    report = runs["ins"]["stages"]["report"]["files"][0]
    con.print(f"[bold]5.[/bold] report (self-contained HTML): {report}")
    con.print(f"done in {time.perf_counter() - started:.0f} s; {out}/ holds {_folder_mb(out):.0f} MB "
              f"(products in {flight_dir / 'products'}/)")

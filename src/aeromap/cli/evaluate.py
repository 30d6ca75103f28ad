"""``aeromap evaluate trajectory|cloud``: measured accuracy."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from aeromap.errors import ConfigError

app = typer.Typer(no_args_is_help=True, help="Score a trajectory or a point cloud against a truth.")


def _public(d: dict) -> dict:
    return {k: v for k, v in d.items() if not k.startswith("_")}


@app.command("trajectory")
def trajectory_cmd(traj: Path = typer.Argument(..., help="Trajectory table (.parquet/.csv)."),
                   truth: Path = typer.Option(None, "--truth", help="Truth trajectory table, or with --outages the "
                                                                    "GNSS solution (.pos) holding the held-out fixes "
                                                                    "(default there: the flight's raw/gnss.pos)."),
                   reference: Path = typer.Option(None, "--reference", help="An estimate to compare with instead of a "
                                                                            "truth, e.g. FLIGHT/reference/autopilot.parquet "
                                                                            "(yaw compared after its last yaw reset)."),
                   flight: Path = typer.Option(None, "--flight", help="Flight folder of the raw data (default: the "
                                                                      "one recorded in the trajectory's JSON)."),
                   outages: str = typer.Option(None, "--outages", help="FIRST:EVERY:LENGTH[:MARGIN]: score on the "
                                                                       "GNSS epochs withheld in these windows."),
                   held_out: str = typer.Option("best", "--held-out", help="With --outages, which held-out epochs to "
                                                                           "score: best (the most accurate quality "
                                                                           "among them), any, fix, float, ppp, dgps, "
                                                                           "sbas or single."),
                   as_json: bool = typer.Option(False, "--json", help="Print JSON."),
                   plots: Path = typer.Option(None, "--plots", help="Write PNG figures into this folder.")):
    """Position, velocity and attitude errors, NEES, and the raw data's errors for comparison."""
    from aeromap.pipeline import evaluate, plots as figures
    from aeromap.pipeline.trajectory import Outages

    if held_out != "best" and not outages:
        raise ConfigError(f"--held-out {held_out}: scores the epochs withheld by --outages; give --outages too")
    spec = Outages.parse(outages) if outages else None
    r = evaluate.evaluate(traj, truth, reference=reference, flight=flight, outages=spec, held_out=held_out)
    label = f"{r.get('filter') or traj.stem}{'_forward' if r.get('filter') == 'ins' and r.get('smoothed') is False else ''}"
    if plots is not None:
        if spec is not None:
            r["plots"] = [str(figures.outage_figure(r["_series"], r["windows"], plots / f"{label}_outages.png",
                                                    label))]
        else:
            r["plots"] = [str(p) for p in figures.truth_figures(r["_traj"], r["_truth"], r.get("_raw_series"),
                                                               plots, label)]
    if as_json:
        typer.echo(json.dumps(_public(r), indent=1))
        return
    con = Console()
    if spec is not None:
        con.print(f"{label}: {r['held_out_epochs']} held-out epochs ({r['held_out_quality']} quality; held out by "
                  f"quality: {r['held_out_by_quality']}) in {len(r['windows'])} windows: horizontal RMS "
                  f"{r['outage_h_rmse_m']:.3f} m, p95 {r['outage_h_p95_m']:.3f} m, max {r['outage_h_max_m']:.3f} m; "
                  f"vertical RMS {r['outage_v_rmse_m']:.3f} m; baseline (GNSS interpolated across the gaps) "
                  f"horizontal RMS {_m(r['baseline_h_rmse_m'])}", highlight=False)
        return
    against = f"the {r['reference']} reference" if "reference" in r else "truth"
    t = Table(title=f"{label} against {against} ({r['samples']} samples, {r['duration_s']:.0f} s)")
    for col in ("quantity", "RMS", "p95", "max", "raw RMS", "ratio"):
        t.add_column(col, justify="right")
    for name, unit, raw in [("pos_{}_3d_m", "m", "raw_gnss_pos_{}_3d_m"), ("pos_{}_h_m", "m", "raw_gnss_pos_{}_h_m"),
                            ("pos_{}_d_m", "m", "raw_gnss_pos_{}_d_m"), ("vel_{}_3d_mps", "m/s", None),
                            ("roll_{}_deg", "deg", "raw_imu_roll_{}_deg"), ("pitch_{}_deg", "deg", "raw_imu_pitch_{}_deg"),
                            ("yaw_{}_deg", "deg", "raw_imu_yaw_{}_deg")]:
        raw_v = r.get(raw.format("rmse")) if raw else None
        ratio = r[name.format("rmse")] / raw_v if raw_v else None
        t.add_row(name.format("").replace("__", "_").strip("_") + f" ({unit})", f"{r[name.format('rmse')]:.4f}",
                  f"{r[name.format('p95')]:.4f}", f"{r[name.format('max')]:.4f}",
                  f"{raw_v:.4f}" if raw_v else "-", f"{ratio:.3f}" if ratio else "-")
    con.print(t)
    if "reference" in r:
        con.print(f"{r['note']}; yaw compared "
                  + (f"after the reference's last yaw reset ({r['yaw_resets']} resets)" if r["yaw_compared_after_gps"]
                     else "over the whole flight (no yaw reset in the reference)"), highlight=False)
    if "nees_mean" in r:
        lo, hi = r["nees_band95"]
        con.print(f"NEES position {r['nees_mean']:.2f} (3 dof; 95 % band of the mean {lo:.2f}-{hi:.2f} for "
                  f"{r['nees_effective_samples']:.0f} independent of {r['nees_samples']} one-second samples), "
                  f"attitude {r['nees_att_mean']:.2f}", highlight=False)


def _m(v) -> str:
    return "-" if v is None else f"{v:.3f} m"


@app.command("cloud")
def cloud_cmd(cloud: Path = typer.Argument(..., help="Point cloud (.las/.laz) written by aeromap cloud."),
              scene: Path = typer.Option(None, "--scene", help="True scene (default: the cloud's flight's truth/scene.json when it has one)."),
              flight: Path = typer.Option(None, "--flight", help="Flight folder (default: the cloud's summary)."),
              as_json: bool = typer.Option(False, "--json", help="Print JSON.")):
    """Distance of the points to the true surfaces (per surface type), plane thickness, strip offsets."""
    from aeromap.pipeline.cloud_accuracy import evaluate_cloud

    r = evaluate_cloud(cloud, scene, flight=flight)
    if as_json:
        typer.echo(json.dumps(r, indent=1))
        return
    con = Console()
    if "dist_rmse_m" in r:
        t = Table(title=f"{cloud.name}: {r['points']} points against the scene")
        for col in ("surface", "points", "RMS (m)", "p95 (m)", "max (m)"):
            t.add_column(col, justify="right")
        for name, s in r["per_surface"].items():
            t.add_row(name, str(s["points"]), f"{s['rmse_m']:.4f}", f"{s['p95_m']:.4f}", f"{s['max_m']:.3f}")
        t.add_row("all", str(r["points"]), f"{r['dist_rmse_m']:.4f}", f"{r['dist_p95_m']:.4f}", f"{r['dist_max_m']:.3f}")
        con.print(t)
    pt = r.get("plane_thickness_rmse_m")
    so = r.get("strip_offset_rmse_m")
    con.print(f"plane thickness RMS {pt:.4f} m over {r['planar_cells']} planar cells" if pt is not None
              else "no planar patch found", highlight=False)
    con.print(f"flight-line offset RMS {so:.4f} m over {r['strip_pairs']} overlapping patches" if so is not None
              else "no overlap between flight lines on planar patches", highlight=False)

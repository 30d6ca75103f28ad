"""``aeromap calibrate FLIGHT``: the lidar's mounting and strip corrections from overlapping lines."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import number
from aeromap.pipeline.calibrate import DEFAULT_PACKETS, MAX_PACKETS, calibrate, parse_estimate


def calibrate_cmd(flight: Path = typer.Argument(..., help="Flight folder with raw/lidar.pcap and its trajectory."),
                  estimate: str = typer.Option("boresight", help="What to estimate, comma-separated: boresight "
                                                                 "(always), lever (lever arm), time (lidar-to-"
                                                                 "trajectory time offset)."),
                  out: Path = typer.Option(None, "--out", help="Calibrated rig TOML (default: "
                                                               "FLIGHT/products/rig_calibrated.toml); another "
                                                               "path gets its strip adjustment and report beside "
                                                               "it (RIG.strip_adjustment.json, RIG.calibration/)."),
                  trajectory: str = typer.Option("ins", help="ins, kf18, kf12 (computed or reused), truth "
                                                             "(simulated) or a trajectory file."),
                  drift: bool = typer.Option(False, "--drift", help="Strip adjustment with a drift per line "
                                                                   "(default: an offset per line)."),
                  packets: int = typer.Option(DEFAULT_PACKETS, parser=number(integer=True, gt=0),
                                              help=f"Lidar data packets to sample (random, valid, inside the trajectory; "
                                                   f"at most {MAX_PACKETS})."),
                  report: Path = typer.Option(None, help="Report folder (default: FLIGHT/products/calibration, "
                                                         "shown in the flight's HTML report; with --out RIG: "
                                                         "RIG.calibration beside it)."),
                  as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON.")):
    """Boresight self-calibration (and on request lever arm and time offset) from planes seen by
    several flight lines, and a per-line strip adjustment; writes the calibrated rig and a report."""
    s = calibrate(flight, estimate=parse_estimate(estimate), out=out, trajectory=trajectory, drift=drift,
                  packets=packets, report_dir=report)
    if as_json:
        typer.echo(json.dumps(s, indent=1))
        return
    con = Console()
    con.print(f"calibrated {flight} along {s['trajectory']} ({s['planes']['count']} planes, "
              f"{s['points']['on_planes']} points on them, {s['wall_time_s']:.1f} s)", highlight=False)
    for row in s["parameters"]:
        if row["value"] is None:
            con.print(f"  {row['parameter']:<12} [yellow]{row['note']}[/yellow]", highlight=False)
        else:
            note = f" [yellow]{row['note']}[/yellow]" if row["note"] else ""
            con.print(f"  {row['parameter']:<12} {row['value']:+.5f} ± {row['sd']:.5f} {row['unit']}{note}",
                      highlight=False)
    for t in s["tradeoffs"]:
        con.print(f"  [yellow]{t['a']} and {t['b']} trade off (correlation {t['correlation']:+.2f})[/yellow]")

    def cm(v):
        return "-" if v is None else f"{100 * v:.2f} cm"

    con.print(f"strip offsets RMS: rig file {cm(s['strip_offset_rmse_before_m'])}, calibrated "
              f"{cm(s['strip_offset_rmse_after_m'])}, + strip adjustment {cm(s['strip_offset_rmse_after_strip_adjust_m'])}",
              highlight=False)
    con.print(f"wrote {s['rig']}, {s['strip_adjustment']}, {s['report']}/report.md", highlight=False)
    for warning in s["warnings"]:
        con.print(f"[yellow]warning: {warning}[/yellow]", highlight=False)

"""``aeromap lidar ...``: Velodyne captures."""

from __future__ import annotations

from pathlib import Path

import typer

from aeromap.cli.common import byte_progress, check_range_pair, choice, console, number, port
from aeromap.formats import vlp16
from aeromap.pipeline.lidar import LidarCapture, write_decoded

app = typer.Typer(help="Velodyne lidar captures.", no_args_is_help=True)


@app.command("decode")
def decode_cmd(pcap_file: Path = typer.Argument(..., help="Velodyne capture (pcap or pcapng)."),
               out: Path = typer.Option(..., "--out", help="Output: .parquet, .csv, .las or .laz."),
               model: str = typer.Option("auto", parser=choice("auto", *vlp16.MODELS),
                                         help=f"auto or one of {', '.join(vlp16.MODELS)}."),
               time_ref: str = typer.Option("auto", "--time-ref", parser=choice("auto", "nmea", "host", "none"),
                                            help="Dating of the lidar clock: auto (GPRMC in position packets), "
                                                 "nmea (required), host (capture clock as UTC), none."),
               min_range: float = typer.Option(0.0, parser=number(ge=0, unit="m"),
                                               help="Drop returns nearer than this (m)."),
               max_range: float = typer.Option(1e9, parser=number(gt=0, unit="m"),
                                               help="Drop returns farther than this (m)."),
               keep_zero: bool = typer.Option(False, "--keep-zero", help="Keep zero-distance (no return) slots."),
               data_port: int = typer.Option(vlp16.DATA_PORT, parser=port(), help="UDP port of data packets."),
               position_port: int = typer.Option(vlp16.POSITION_PORT, parser=port(),
                                                 help="UDP port of position packets."),
               las_version: str = typer.Option("1.4", "--las-version", parser=choice("1.4", "1.2"),
                                               help="LAS output: 1.4 (point format 6) or 1.2 (point format 3)."),
               wkt: str = typer.Option("WKT1", parser=choice("WKT1", "WKT2"), help="LAS 1.4 CRS record: WKT1 or WKT2.")):
    """Decode every return of a capture (sensor frame) into a table or LAS/LAZ file."""
    check_range_pair(min_range, max_range)
    capture = LidarCapture(pcap_file, data_port=data_port, position_port=position_port)
    with byte_progress(capture.size, "decoding") as bar:
        task = bar.add_task("decoding", total=capture.size)
        summary = write_decoded(capture, out, model=model, time_ref=time_ref, min_range=min_range,
                                max_range=max_range, keep_zero=keep_zero, las_version=las_version, wkt=wkt,
                                progress=lambda pos: bar.update(task, completed=pos))
    skipped = summary.skipped.as_dict()
    console.print(f"{summary.returns} returns from {summary.packets} data packets ({summary.model}, "
                  f"time column {summary.time_column}: {summary.time_source}) -> {out}"
                  + (f"; skipped {skipped}" if skipped else ""), highlight=False)

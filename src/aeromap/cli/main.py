"""The ``aeromap`` command."""

from __future__ import annotations

import typer

from aeromap import __version__
from aeromap.cli import (calibrate, cloud, demo, evaluate, field, importers, inspect, lidar, noise, process, serve,
                         simulate, stats, trajectory)

app = typer.Typer(name="aeromap", no_args_is_help=True, add_completion=False,
                  help="Lidar mapping from a multicopter: record raw sensor data, reconstruct the "
                       "trajectory, build georeferenced point clouds.")


def _version(value: bool):
    if value:
        typer.echo(f"aeromap {__version__}")
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="Print the version and exit.")):
    """aeromap: record, localize, map."""


app.command("inspect")(inspect.inspect_cmd)
app.command("demo")(demo.demo_cmd)
app.command("stats")(stats.stats_cmd)
app.command("simulate")(simulate.simulate_cmd)
app.command("cloud")(cloud.cloud_cmd)
app.command("calibrate")(calibrate.calibrate_cmd)
app.command("trajectory")(trajectory.trajectory_cmd)
app.add_typer(evaluate.app, name="evaluate")
app.command("record")(field.record_cmd)
app.command("serve")(serve.serve_cmd)
app.add_typer(field.imu_app, name="imu")
app.add_typer(field.emulate_app, name="emulate")
app.add_typer(lidar.app, name="lidar")
app.add_typer(importers.app, name="import")
app.add_typer(noise.app, name="noise")
app.command("process")(process.process_cmd)
app.command("process-day")(process.process_day_cmd)
app.command("report")(process.report_cmd)
app.add_typer(process.config_app, name="config")

if __name__ == "__main__":
    app()

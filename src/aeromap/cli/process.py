"""``aeromap process``, ``process-day``, ``report`` and ``config show``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from aeromap.cli.common import count, error_line, number
from aeromap.errors import AeromapError, ConfigError

config_app = typer.Typer(no_args_is_help=True, help="The processing configuration.")
STATE_WORDS = {"current": "current", "stale": "out of date", "missing": "missing"}


class StageBars:
    """Per-stage progress bars plus an overall one whose ETA comes from the stages' estimated
    durations (from the input sizes) and the progress reported so far."""

    def __init__(self, console: Console, enabled: bool):
        self.progress = Progress(TextColumn("{task.description:<11}"), BarColumn(), TextColumn("{task.fields[msg]}"),
                                 TimeElapsedColumn(), TimeRemainingColumn(), console=console,
                                 disable=not enabled, transient=False)
        self.tasks = {}

    def __enter__(self):
        self.progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)

    def __call__(self, stage: str, fraction: float, message: str) -> None:
        if not self.tasks:
            from aeromap.pipeline.process import OVERALL

            self.tasks[OVERALL] = self.progress.add_task("all stages", total=1.0, msg="")
        if stage not in self.tasks:
            self.tasks[stage] = self.progress.add_task(stage, total=1.0, msg="")
        self.progress.update(self.tasks[stage], completed=fraction, msg=message)


def _print_summary(con: Console, s: dict) -> None:
    t = Table(title=f"{s['flight']}  ({s['wall_time_s']:.1f} s)", title_justify="left")
    for col in ("stage", "product", "state", "seconds", "files"):
        t.add_column(col)
    for name, st in s["stages"].items():
        t.add_row(name, st["product"], "reused" if st["reused"] else "made", f"{st['seconds']:.1f}",
                  "\n".join(Path(f).name for f in st["files"]))
    con.print(t)
    if "validity" in s:
        v = s["validity"]
        con.print(f"valid data: all sensors {100 * v['all_valid_fraction']:.1f} %, IMU + GNSS "
                  f"{100 * v['trajectory_valid_fraction']:.1f} % of {v['duration_s']:.1f} s", highlight=False)
    if "trajectory" in s:
        tr = s["trajectory"]
        epochs = ", ".join(f"{n} {k}" for k, n in tr["gnss_epochs"].items() if n)
        con.print(f"trajectory {tr['filter']}{' + RTS' if tr['smoothed'] else ''}: median sd horizontal "
                  f"{100 * tr['sd_h_median_m']:.1f} cm, vertical {100 * tr['sd_v_median_m']:.1f} cm, yaw "
                  f"{tr['sd_yaw_median_deg']:.3f}°; GNSS epochs: {epochs}; rejected {tr['gnss_rejected']}",
                  highlight=False)
    if "cloud" in s:
        c = s["cloud"]
        con.print(f"cloud: {c['points_out']:,} points written of {c['points_in']:,} decoded ({c['crs']}, "
                  f"{count(c['flight_lines'], 'flight line')}); lidar packets dropped: "
                  f"{', '.join(f'{n} {k}' for k, n in c['packets_dropped'].items() if n) or 'none'}", highlight=False)
    report = s["stages"].get("report")
    if report:
        con.print(f"report: {report['files'][0]}", highlight=False)


def process_cmd(flight: Path = typer.Argument(..., help="Flight folder."),
                config: Path = typer.Option(None, "--config", help="Processing configuration (TOML); "
                                                                   "FLIGHT/aeromap.toml is read when present."),
                force: bool = typer.Option(False, "--force", help="Rerun every stage even if its products are current."),
                from_stage: str = typer.Option(None, "--from", help="Rerun this stage and the ones after it: "
                                                                     "tables, trajectory, cloud, report."),
                until: str = typer.Option(None, "--until", help="Stop after this stage: tables, trajectory, cloud, "
                                                                "report."),
                as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
                dry_run: bool = typer.Option(False, "--dry-run", help="Only say which products are current, out of "
                                                                      "date or missing (what a run would make).")):
    """Raw flight -> tables -> trajectory -> cloud -> report: runs only what is missing or out of date
    (products keyed by their inputs' content, configuration and code), with progress and a summary."""
    from aeromap.pipeline.process import process_flight, status

    forced = True if force else (from_stage or False)
    if dry_run:
        states = status(flight, config, force=forced, until=until)
        if as_json:
            typer.echo(json.dumps(states, indent=1))
            return
        t = Table(title=f"{flight}: what `aeromap process` would do", title_justify="left")
        for col in ("stage", "product", "state", "a run would"):
            t.add_column(col)
        for stage, st in states.items():
            t.add_row(stage, st["product"], STATE_WORDS[st["state"]], f"{st['action']} it")
        Console().print(t)
        return
    con = Console(stderr=True)
    try:
        with StageBars(con, con.is_terminal and not as_json) as bars:
            s = process_flight(flight, config=config, force=forced, until=until, on_progress=bars)
    except AeromapError as e:
        if as_json:  # a script reading stdout gets an answer too (the one line still goes to stderr)
            failed = {"flight": str(flight), "status": "failed", "error": error_line(e).removeprefix("error: ")}
            typer.echo(json.dumps(failed, indent=1))
        raise
    if as_json:
        typer.echo(json.dumps(s, indent=1))
    else:
        _print_summary(Console(), s)


def process_day_cmd(day: Path = typer.Argument(..., help="Folder holding flight folders (at any depth)."),
                    workers: int = typer.Option(None, "--workers", parser=number(integer=True, ge=1, le=1024),
                                                help="Worker processes of the local Dask cluster (default: one "
                                                     "per core)."),
                    scheduler: str = typer.Option(None, "--scheduler", help="Address of an existing Dask scheduler "
                                                                            "(e.g. tcp://10.0.0.5:8786) instead of a "
                                                                            "local cluster."),
                    config: Path = typer.Option(None, "--config", help="Processing configuration for every flight."),
                    force: bool = typer.Option(False, "--force", help="Rerun every stage of every flight."),
                    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON.")):
    """Every flight under DAY in parallel on Dask (a local cluster, or an existing one); one broken
    flight never stops the others. Ends with a table of each flight's status and outputs."""
    from aeromap.pipeline.batch import process_day

    con = Console(stderr=True)
    progress = Progress(TextColumn("flights"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                        TimeElapsedColumn(), TimeRemainingColumn(), console=con,
                        disable=not con.is_terminal or as_json)
    with progress:
        task = progress.add_task("flights", total=None)

        def tell(done: int, total: int, result: dict | None) -> None:
            progress.update(task, completed=done, total=total)
            if result is not None and not as_json:
                progress.console.print(f"{'ok    ' if result['status'] == 'ok' else 'FAILED'} {result['flight']}"
                                       f" ({result['wall_time_s']:.1f} s)", highlight=False)

        results = process_day(day, workers=workers, scheduler=scheduler, config=config, force=force,
                              on_result=tell)
    if as_json:
        typer.echo(json.dumps(results, indent=1))
    else:
        t = Table(title=f"{day}: {sum(r['status'] == 'ok' for r in results['flights'])} of "
                        f"{len(results['flights'])} flights processed ({results['wall_time_s']:.1f} s, "
                        f"{results['workers']} workers)", title_justify="left")
        for col in ("flight", "status", "seconds", "points", "outputs / error"):
            t.add_column(col)
        for r in results["flights"]:
            detail = r["error"] if r["status"] != "ok" else "\n".join(Path(p).name for p in r["outputs"])
            t.add_row(r["flight"], r["status"], f"{r['wall_time_s']:.1f}",
                      f"{r.get('points', 0):,}" if r.get("points") else "-", detail)
        Console().print(t)
    if any(r["status"] != "ok" for r in results["flights"]):
        raise typer.Exit(1)


def report_cmd(flight: Path = typer.Argument(..., help="Flight folder."),
               config: Path = typer.Option(None, "--config", help="Processing configuration (TOML)."),
               out: Path = typer.Option(None, "--out", help="Also copy the report here (.html).")):
    """The flight's self-contained HTML report (products/report.html), making whatever it needs first."""
    import shutil

    from aeromap.pipeline.files import atomic_path
    from aeromap.pipeline.process import process_flight

    if out is not None and (out.is_dir() or out.suffix.lower() != ".html"):
        raise ConfigError(f"--out {out}: allowed: the path of an .html file")
    con = Console(stderr=True)
    with StageBars(con, con.is_terminal) as bars:
        s = process_flight(flight, config=config, on_progress=bars)
        if "report" not in s["stages"]:
            raise ConfigError("[report] enabled = false in the configuration: no report written")
        path = Path(s["stages"]["report"]["files"][0])
        if out is not None:
            with atomic_path(out) as tmp:
                shutil.copyfile(path, tmp)
            path = out
    Console().print(f"report: {path}", highlight=False)


@config_app.command("show")
def config_show_cmd(flight: Path = typer.Argument(None, help="Flight folder, or any folder with an aeromap.toml "
                                                              "(its aeromap.toml is read)."),
                    config: Path = typer.Option(None, "--config", help="Processing configuration (TOML)."),
                    as_json: bool = typer.Option(False, "--json", help="Print JSON: values and sources.")):
    """The effective processing configuration and where each value came from."""
    from aeromap.pipeline.config import FLIGHT_CONFIG_NAME, SCHEMA, load_config
    from aeromap.pipeline.flight import Flight

    if flight is not None and not (flight / FLIGHT_CONFIG_NAME).is_file():
        Flight.open(flight)  # a flight folder, or one line saying what it is not
    cfg = load_config(flight, config)
    if as_json:
        typer.echo(json.dumps({"values": cfg.to_dict(),
                               "sources": {f"{s}.{k}": v for (s, k), v in cfg.sources.items()}}, indent=1))
        return
    import tomli_w

    lines = []
    for section, keys in SCHEMA.items():
        lines.append(f"[{section}]")
        for key in keys:
            value = tomli_w.dumps({key: cfg.values[section][key]}).strip()
            lines.append(f"{value:<34} # {cfg.sources[(section, key)]}: {keys[key].help}")
        lines.append("")
    sys.stdout.write("\n".join(lines))

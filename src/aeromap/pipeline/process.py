"""``aeromap process``: one flight from raw files to trajectory, cloud and report.

Stages, each a pure function of its inputs and its configuration section, made or reused
through the flight's manifest (:mod:`.products`):

    tables      raw/* -> products/tables/ (statistics, lidar time reference and packet validity)
    trajectory  IMU + GNSS -> products/trajectory_<filter>.parquet (+ .gnss.parquet, .parquet.json)
    cloud       lidar + trajectory -> products/cloud_<trajectory>.laz (+ .laz.json, .preview.npz)
    report      everything above -> products/report.html

A lock stops two runs on one flight at once; every product is committed as a whole, so a
killed run leaves no half product and the next run finishes the job.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import numpy as np

from aeromap.errors import ConfigError
from aeromap.pipeline import products
from aeromap.pipeline.cloud import build_cloud
from aeromap.pipeline.config import ProcessingConfig, load_config
from aeromap.pipeline.flight import Flight
from aeromap.pipeline.files import remove_stale_partials
from aeromap.pipeline.manifest import processing_lock

STAGES = ("tables", "trajectory", "cloud", "report")
OVERALL = "overall"  # the progress of the whole run (stages weighted by their estimated durations)

Progress = Callable[[str, float, str], None]


def cloud_paths(flight: Flight, trajectory: str, fmt: str) -> list[Path]:
    laz = flight.products / f"cloud_{trajectory}.{fmt}"
    return [laz, laz.with_name(laz.name + ".json"), laz.with_name(f"cloud_{trajectory}.preview.npz")]


def cloud_plan(flight: Flight, config: ProcessingConfig) -> products.Plan:
    section = config.section("cloud")
    which = config.cloud_trajectory()
    if not flight.raw("lidar.pcap").exists():
        raise ConfigError(f"{flight.path}: no raw/lidar.pcap to build a cloud from")
    payload = {"config": {**section, "trajectory": which}, "trajectory": products.trajectory_key(flight, which, config),
               "tables": products.tables_plan(flight, section["confirm_window_s"]).key,
               "files": flight.manifest.digests([flight.raw("lidar.pcap")]), "lidar": flight.rig.to_dict()["lidar"],
               "origin": list(flight.origin(config.values["trajectory"]["gnss"]))}
    return products.plan("cloud", f"cloud_{which}", payload, cloud_paths(flight, which, section["format"]))


def cloud(flight: Flight, config: ProcessingConfig, *, force: bool = False, progress: Progress | None = None,
          threads: int | None = None) -> products.Made:
    """The ``cloud_<trajectory>`` product of the ``[cloud]`` configuration (its trajectory and the
    ``tables`` product made first when they are not current)."""
    section = config.section("cloud")
    p = cloud_plan(flight, config)
    size = flight.raw("lidar.pcap").stat().st_size

    def make(staged):
        traj = products.resolve_trajectory(flight, config.cloud_trajectory(), config)
        products.tables(flight, section["confirm_window_s"])
        cloud_path, json_path, preview_path = p.outputs
        summary = build_cloud(flight, staged[cloud_path], trajectory=traj, crs=section["crs"],
                              t_u=section["confirm_window_s"], min_range=section["min_range_m"],
                              max_range=section["max_range_m"], returns=section["returns"],
                              vertical=section["vertical"], las_version=section["las_version"], wkt=section["wkt"],
                              chunk_seconds=section["chunk_seconds"], threads=threads,
                              preview=staged[preview_path], preview_points=section["preview_points"],
                              progress=(lambda pos: progress("cloud", pos / size, "georeferencing")) if progress else None)
        written = Path(str(staged[cloud_path]) + ".json")
        summary["cloud"] = str(cloud_path)
        staged[json_path].write_text(json.dumps(summary, indent=1))
        written.unlink(missing_ok=True)
        return {k: summary[k] for k in ("points_in", "points_out", "dropped_invalid_time", "packets_dropped",
                                        "flight_lines", "crs") if k in summary}

    return products.ensure(flight, p, make, force=force)


REFERENCE_FILES = ("truth/trajectory.parquet", "truth/scene.json", "reference/autopilot.parquet")


def report_plan(flight: Flight, config: ProcessingConfig, upstream: dict) -> products.Plan:
    """``upstream``: the keys of the products the report shows (stage -> key)."""
    from aeromap.pipeline.calibration_report import SHOWN_FILES

    extra = [flight.path / rel for rel in REFERENCE_FILES + SHOWN_FILES if (flight.path / rel).exists()]
    payload = {"config": config.section("report"), "upstream": dict(upstream),
               "files": flight.manifest.digests(extra)}
    return products.plan("report", "report", payload, [flight.products / "report.html"])


def report(flight: Flight, config: ProcessingConfig, made: dict, *, force: bool = False) -> products.Made:
    """The ``report`` product: ``products/report.html`` from the products in ``made``."""
    from aeromap.pipeline.report import write_report

    p = report_plan(flight, config, {k: m.key for k, m in made.items()})

    def make(staged):
        return write_report(flight, config, made, staged[p.outputs[0]])

    return products.ensure(flight, p, make, force=force)


def stages_for(flight: Flight, config: ProcessingConfig, until: str | None = None) -> list[str]:
    """The stages ``process`` runs on this flight (no cloud without a capture, no report when off)."""
    wanted = list(STAGES[: (STAGES.index(until) if until else len(STAGES) - 1) + 1])
    if not flight.raw("lidar.pcap").exists() and "cloud" in wanted:
        wanted.remove("cloud")
    if not config.values["report"]["enabled"] and "report" in wanted:
        wanted.remove("report")
    return wanted


def _first_forced(force: bool | str, until: str | None) -> int:
    """Index of the first stage ``force`` reruns (past the last: none); checks the stage names."""
    for name, value in (("--until", until), ("--from", force if isinstance(force, str) else None)):
        if value is not None and value not in STAGES:
            raise ConfigError(f"{name} {value!r}: one of {', '.join(STAGES)}")
    if isinstance(force, str) and until is not None and STAGES.index(force) > STAGES.index(until):
        raise ConfigError(f"--from {force} comes after --until {until}: nothing would run")
    return 0 if force is True else (STAGES.index(force) if isinstance(force, str) else len(STAGES))


def status(flight_dir, config=None, *, force: bool | str = False, until: str | None = None,
           remember_hashes: bool = False) -> dict:
    """Each stage's product, its state (``current``, ``stale``: made under other inputs,
    options or code, or ``missing``) and what a run with these ``force`` and ``until``
    (as :func:`process_flight`'s) would do with it (``action``: reuse or make), computed from
    the keys without making anything, and without writing anything unless ``remember_hashes``
    (the manifest then keeps the input hashes and the origin, as a run would: for a caller that
    asks again and again, such as the web UI)."""
    flight = Flight.open(flight_dir, read_only=not remember_hashes)
    if not isinstance(config, ProcessingConfig):
        config = load_config(flight.path, config)
    first_forced = _first_forced(force, until)
    plans = {"tables": products.tables_plan(flight, config.values["cloud"]["confirm_window_s"]),
             "trajectory": products.trajectory_plan(flight, config.section("trajectory"))}
    wanted = stages_for(flight, config, until)
    if "cloud" in wanted:
        plans["cloud"] = cloud_plan(flight, config)
    if "report" in wanted:
        plans["report"] = report_plan(flight, config, {k: v.key for k, v in plans.items()})
    out = {}
    for stage in wanted:
        p = plans[stage]
        state = p.state(flight)
        action = "reuse" if state == "current" and STAGES.index(stage) < first_forced else "make"
        out[stage] = {"product": p.product, "state": state, "action": action, "files": [str(f) for f in p.outputs]}
    return out


def _estimated_seconds(flight: Flight, config: ProcessingConfig) -> dict:
    """Rough stage durations from the input sizes (for the ETA before anything has run)."""
    def size(p):
        return p.stat().st_size if p.exists() else 0

    pcap, imu = size(flight.raw("lidar.pcap")), size(flight.raw("imu.mip"))
    points = pcap / 1248 * 150  # returns kept per data packet, typical
    per_point = 1 / 2.0e6 if config.values["cloud"]["format"] == "laz" else 1 / 4.0e6
    return {"tables": 0.3 + pcap / 1.0e9, "trajectory": 0.5 + imu / 20e6,
            "cloud": (0.5 + points * per_point) if pcap else 0.0, "report": 2.0}


def process_flight(flight_dir, *, config=None, force: bool | str = False, until: str | None = None,
                   on_progress: Progress | None = None, threads: int | None = None) -> dict:
    """Run the stages of one flight; returns the summary (per stage: product, files, reused, seconds).

    ``on_progress(stage, fraction, message)`` is called as each stage advances, and with the stage
    :data:`OVERALL` for the whole run. ``config``: a :class:`ProcessingConfig`, a configuration
    file, or None (defaults and ``FLIGHT/aeromap.toml``). ``force``: True reruns every stage, a stage name reruns that
    stage and the ones after it. ``until``: stop after that stage."""
    started = time.perf_counter()
    flight = Flight.open(flight_dir)
    if not isinstance(config, ProcessingConfig):
        config = load_config(flight.path, config)
    first_forced = _first_forced(force, until)
    wanted = stages_for(flight, config, until)
    estimate = _estimated_seconds(flight, config)
    weights = {st: max(estimate[st], 0.1) for st in wanted}
    before = {st: sum(weights[w] for w in wanted[: wanted.index(st)]) for st in wanted}

    def tell(stage, fraction, message=""):
        if on_progress is not None:
            fraction = float(min(max(fraction, 0.0), 1.0))
            on_progress(stage, fraction, message)
            on_progress(OVERALL, (before[stage] + fraction * weights[stage]) / sum(weights.values()), stage)

    made: dict[str, products.Made] = {}
    flight.products.mkdir(parents=True, exist_ok=True)
    with processing_lock(flight.products):
        remove_stale_partials(flight.products, recursive=True)
        for stage in wanted:
            forced = STAGES.index(stage) >= first_forced
            tell(stage, 0.0, "starting")
            if stage == "tables":
                made[stage] = products.tables(flight, config.values["cloud"]["confirm_window_s"], force=forced)
            elif stage == "trajectory":
                made[stage] = products.trajectory(flight, config.section("trajectory"), force=forced)
            elif stage == "cloud":
                made[stage] = cloud(flight, config, force=forced, progress=tell, threads=threads)
            else:
                made[stage] = report(flight, config, made, force=forced)
            tell(stage, 1.0, "reused" if made[stage].reused else f"done in {made[stage].seconds:.1f} s")
    return summarize(flight, config, made, time.perf_counter() - started, estimate)


def summarize(flight: Flight, config: ProcessingConfig, made: dict, wall: float, estimate: dict) -> dict:
    out = {"flight": str(flight.path), "config": config.to_dict(), "wall_time_s": round(wall, 3),
           "estimated_seconds": {k: round(v, 1) for k, v in estimate.items()},
           "stages": {name: {"product": m.product, "reused": m.reused, "seconds": round(m.seconds, 3),
                             "files": [str(p) for p in m.files]} for name, m in made.items()}}
    if "tables" in made:
        out["validity"] = {k: made["tables"].summary.get(k) for k in ("all_valid_fraction",
                                                                      "trajectory_valid_fraction", "duration_s")}
    if "trajectory" in made:
        s = made["trajectory"].summary
        counts = s.get("epoch_counts", {})
        out["trajectory"] = {"filter": s.get("filter"), "smoothed": s.get("smoothed"), "samples": s.get("samples"),
                             "gnss_epochs": counts,
                             "gnss_rejected": int(counts.get("outlier", 0) + counts.get("jump", 0))}
        table = made["trajectory"].files[0] if made["trajectory"].files else None
        if table is not None and Path(table).exists():
            from aeromap.pipeline.tables import read_table

            t = read_table(table)
            out["trajectory"]["sd_h_median_m"] = float(np.median(np.hypot(t["sd_n"], t["sd_e"])))
            out["trajectory"]["sd_v_median_m"] = float(np.median(t["sd_d"]))
            out["trajectory"]["sd_yaw_median_deg"] = float(np.degrees(np.median(t["sd_yaw"])))
    if "cloud" in made:
        out["cloud"] = dict(made["cloud"].summary)
    out["outputs"] = [str(p) for m in made.values() for p in m.files]
    return out


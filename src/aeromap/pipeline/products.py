"""Products: the outputs of the stages, made once per key and reused through the manifest.

A stage is a pure function of its inputs and its configuration section. :func:`ensure`
computes the stage's key (stage name and version, code version, configuration section,
content hashes of the input files, keys of the upstream products, the flight's origin),
reuses the product when the manifest holds it under that key with its files intact, and
otherwise makes it into temporary files and commits them as one (:mod:`.manifest`).

This module holds the stages every verb needs: ``tables`` (after-landing statistics and the
lidar's time reference and packet validity, the capture passes a cloud would otherwise
repeat) and ``trajectory`` (one filter's table, per-epoch table and JSON). The ``cloud``
and ``report`` stages are in :mod:`.process`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from aeromap import frames
from aeromap.errors import ConfigError
from aeromap.formats.skips import SkipCounts
from aeromap.pipeline import trajectory as trajectories
from aeromap.pipeline.config import ProcessingConfig
from aeromap.pipeline.files import temp_path as staged_path
from aeromap.pipeline.flight import Flight, Origin
from aeromap.pipeline.lidar import LidarCapture, TimeReference, ValidityResult, capture_validity
from aeromap.pipeline.manifest import code_version, key_of
from aeromap.pipeline.stats import flight_stats
from aeromap.pipeline.tables import read_table

# Bump a stage's number when what it writes changes meaning without its code changing.
VERSIONS = {"tables": 1, "trajectory": 2, "cloud": 1, "report": 1}


@dataclass
class Made:
    """A product after :func:`ensure`: made now (``reused`` False) or found current."""

    stage: str
    product: str
    key: str
    files: list
    reused: bool
    summary: dict
    seconds: float = 0.0


@dataclass
class Plan:
    """What a stage would make and under which key, known before anything is made."""

    stage: str
    product: str
    key: str
    outputs: list
    config: dict

    def state(self, flight: Flight) -> str:
        """``current`` (in the manifest under this key, files intact), ``stale`` or ``missing``."""
        if flight.manifest.is_current(self.product, self.key):
            return "current"
        return "stale" if flight.manifest.entry(self.product) is not None else "missing"


def plan(stage: str, product: str, payload: dict, outputs: list) -> Plan:
    """The key of ``stage``'s product from its ``payload`` (configuration, input hashes, upstream keys)."""
    key = key_of({"stage": stage, "version": VERSIONS[stage], "code": code_version(), **payload})
    return Plan(stage, product, key, [Path(p) for p in outputs], payload.get("config", {}))


def ensure(flight: Flight, p: Plan, make: Callable[[dict], dict], *, force: bool = False) -> Made:
    """The product of plan ``p``, reused when current; else ``make(staged)`` writes the files
    ``staged`` (final path -> temp path; it may leave some unwritten) and returns the product's
    summary, and the files are committed as one."""
    manifest = flight.manifest
    if not force and manifest.is_current(p.product, p.key):
        entry = manifest.entry(p.product)
        files = [flight.path / rel for rel, _ in entry["files"]]
        return Made(p.stage, p.product, p.key, files, True, entry.get("summary", {}))
    started = time.perf_counter()
    flight.products.mkdir(parents=True, exist_ok=True)
    staged = {out: staged_path(out) for out in p.outputs}
    try:
        summary = make(staged)
        written = {final: tmp for final, tmp in staged.items() if tmp.exists()}
        manifest.commit(p.product, p.key, written, {"stage": p.stage, "summary": summary, "config": p.config})
    finally:
        for tmp in staged.values():
            tmp.unlink(missing_ok=True)
    return Made(p.stage, p.product, p.key, list(written), False, summary, time.perf_counter() - started)


def _digests(flight: Flight, paths) -> dict:
    return flight.manifest.digests([p for p in paths if Path(p).exists()])


def rig_payload(flight: Flight) -> dict:
    return flight.rig.to_dict()


# --- tables ------------------------------------------------------------------------------

@dataclass
class LidarTime:
    """A capture's time reference (position packets) and the validity of each data packet."""

    ref: TimeReference
    validity: ValidityResult


def _save_lidar_time(path: Path, lt: LidarTime) -> None:
    ref, v = lt.ref, lt.validity
    arrays = {"ts_ns": ref.ts_ns, "rmc_unix": ref.rmc_unix, "position_ts_ns": ref.position_ts_ns,
              "valid": v.valid, "intervals": v.intervals, "t_span": np.asarray(v.t_span, np.float64)}
    arrays.update({f"position.{k}": np.asarray(col) for k, col in ref.position.items()})
    meta = {"skipped": ref.skipped.as_dict(), "dropped": {k: int(n) for k, n in v.dropped.items()},
            "max_buffered": int(v.max_buffered)}
    with open(path, "wb") as f:
        np.savez(f, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)


def _load_lidar_time(path: Path) -> LidarTime:
    with np.load(path) as z:
        meta = json.loads(z["meta"].tobytes())
        position = {k.split(".", 1)[1]: z[k] for k in z.files if k.startswith("position.")}
        skipped = SkipCounts()
        for reason, n in meta["skipped"].items():
            if reason == "garbage_bytes":
                skipped.garbage_bytes = n
            else:
                skipped.add(reason, n)
        ref = TimeReference(z["ts_ns"], z["rmc_unix"], position, z["position_ts_ns"], skipped)
        validity = ValidityResult(z["valid"], meta["dropped"], z["intervals"], meta["max_buffered"],
                                  tuple(float(x) for x in z["t_span"]))
    return LidarTime(ref, validity)


def _tables_paths(flight: Flight) -> tuple[Path, Path]:
    folder = flight.products / "tables"
    return folder / "stats.json", folder / "lidar_time.npz"


def tables_plan(flight: Flight, t_u: float = 0.05) -> Plan:
    raw = sorted(p for p in (flight.path / "raw").glob("*") if p.is_file() and not p.name.endswith(".index"))
    payload = {"config": {"confirm_window_s": float(t_u)}, "files": _digests(flight, raw),
               "rig": rig_payload(flight)}
    return plan("tables", "tables", payload, list(_tables_paths(flight)))


def tables(flight: Flight, t_u: float = 0.05, *, force: bool = False) -> Made:
    """The ``tables`` product: ``products/tables/stats.json`` (the after-landing statistics,
    :mod:`.stats`) and ``products/tables/lidar_time.npz`` (time reference + packet validity)."""
    stats_path, time_path = _tables_paths(flight)
    stats_path.parent.mkdir(parents=True, exist_ok=True)

    def make(staged):
        lt = None
        pcap = flight.raw("lidar.pcap")
        if pcap.exists():
            capture = LidarCapture(pcap, data_port=flight.rig.lidar.data_port,
                                   position_port=flight.rig.lidar.position_port)
            ref = capture.time_reference()
            lt = LidarTime(ref, capture_validity(capture, t_u=t_u, ref=ref))
            _save_lidar_time(staged[time_path], lt)
        s = flight_stats(flight.path, (lt.ref, lt.validity) if lt else None)
        staged[stats_path].write_text(json.dumps(s, indent=1))
        return {"duration_s": s["duration_s"], "all_valid_fraction": s["all_valid_fraction"],
                "trajectory_valid_fraction": s["trajectory_valid_fraction"],
                "lidar_packets_dropped": (lt.validity.dropped if lt else {})}

    return ensure(flight, tables_plan(flight, t_u), make, force=force)


def lidar_time(flight: Flight, t_u: float = 0.05) -> LidarTime:
    """The capture's time reference and packet validity, from the current ``tables`` product."""
    made = tables(flight, t_u)
    path = _tables_paths(flight)[1]
    if path not in made.files:
        raise ConfigError(f"{flight.path}: no raw/lidar.pcap")
    return _load_lidar_time(path)


def statistics(flight: Flight, t_u: float = 0.05) -> dict:
    """The after-landing statistics of the current ``tables`` product (made if needed)."""
    tables(flight, t_u)
    return json.loads(_tables_paths(flight)[0].read_text())


# --- trajectory --------------------------------------------------------------------------

def compute_options(section: dict) -> dict:
    """``[trajectory]`` configuration -> keyword arguments of :func:`trajectory.compute`."""
    s = section
    auto = lambda v: None if v == "auto" else v  # noqa: E731 - "auto": the filter decides
    return {"filter": s["filter"], "smooth": s["smooth"], "heading": str(s["heading"]),
            "outages": trajectories.Outages.parse(s["outages"]) if s["outages"] else None,
            "rate_hz": s["rate_hz"] or None, "gnss_source": s["gnss"], "attitude": auto(s["attitude"]),
            "zupt": auto(s["zupt"]), "nhc": auto(s["nhc"]), "predict_rate_hz": s["predict_rate_hz"],
            "time_offset": s["time_offset"], "time_scale": s["time_scale"], "noise": s["noise"]}


def trajectory_paths(flight: Flight, filter: str) -> list[Path]:
    table = trajectories.default_path(flight.path, filter)
    return [table, *trajectories.sidecars(table)]


def trajectory_plan(flight: Flight, section: dict) -> Plan:
    source = section["gnss"]
    inputs = [flight.raw("imu.mip"), flight.gnss_path(source)]
    payload = {"config": dict(section), "files": _digests(flight, inputs), "rig": rig_payload(flight),
               "origin": list(flight.origin(source))}
    return plan("trajectory", f"trajectory_{section['filter']}", payload, trajectory_paths(flight, section["filter"]))


def trajectory(flight: Flight, section: dict, *, force: bool = False) -> Made:
    """The ``trajectory_<filter>`` product of the ``[trajectory]`` configuration ``section``."""
    options = compute_options(section)
    p = trajectory_plan(flight, section)
    paths = p.outputs

    def make(staged):
        product = trajectories.compute(flight, **options)
        trajectories.write_files(product, paths[0], {path: staged[path] for path in paths})
        m = product.meta
        return {"filter": m["filter"], "smoothed": m["smoothed"], "samples": m["samples"],
                "epoch_counts": m["epoch_counts"], "wall_time_s": m["wall_time_s"]}

    return ensure(flight, p, make, force=force)


@dataclass
class Trajectory:
    """A body-origin trajectory ready to georeference: NED at ``origin``, Euler angles (rad)."""

    t_gps: np.ndarray
    pos_ned: np.ndarray
    rpy: np.ndarray
    origin: Origin
    label: str
    key: str  # what identifies its content (a product key or a file digest)
    pos_sd: np.ndarray | None = None  # (n, 3) m N E D, when the filter gave them
    rpy_sd: np.ndarray | None = None  # (n, 3) rad


def _sd_columns(t: dict) -> dict:
    """The standard deviations of a trajectory table, when it has them (filtered trajectories)."""
    if not {"sd_n", "sd_e", "sd_d", "sd_roll", "sd_pitch", "sd_yaw"} <= set(t):
        return {}
    return {"pos_sd": np.stack([t["sd_n"], t["sd_e"], t["sd_d"]], 1),
            "rpy_sd": np.stack([t["sd_roll"], t["sd_pitch"], t["sd_yaw"]], 1)}


TRAJECTORIES = ("raw", "truth", "kf12", "kf18", "ins")


def _table_trajectory(path: Path, origin: Origin, label: str, key: str) -> Trajectory:
    t = read_table(path)
    pos = frames.geodetic_to_ned(t["lat"], t["lon"], t["h"], *origin)
    return Trajectory(t["t_gps"], pos, np.stack([t["roll"], t["pitch"], t["yaw"]], 1), origin, label, key,
                      **_sd_columns(t))


def _raw_key(flight: Flight, config: ProcessingConfig) -> str:
    gnss_file = flight.gnss_path(config.values["trajectory"]["gnss"])
    return key_of({"raw": _digests(flight, [flight.raw("imu.mip"), gnss_file]), "rig": rig_payload(flight)})


def _file_path(flight: Flight, which: str) -> Path:
    path = flight.path / "truth/trajectory.parquet" if which == "truth" else Path(which)
    if not path.is_file():
        raise ConfigError(f"--trajectory {which}: one of {', '.join(TRAJECTORIES)} or a trajectory file "
                          f"({path} does not exist)")
    return path


def _file_key(flight: Flight, path: Path) -> str:
    """A trajectory file's content, with its JSON sidecar (which may hold its origin)."""
    return key_of({"file": _digests(flight, [path, trajectories.sidecars(path)[1]])})


def trajectory_key(flight: Flight, which: str, config: ProcessingConfig) -> str:
    """The key of the trajectory :func:`resolve_trajectory` would give, without making it."""
    if which == "raw":
        return _raw_key(flight, config)
    if which in ("kf12", "kf18", "ins"):
        return trajectory_plan(flight, {**config.values["trajectory"], "filter": which}).key
    return _file_key(flight, _file_path(flight, which))


def resolve_trajectory(flight: Flight, which: str, config: ProcessingConfig) -> Trajectory:
    """``raw`` (GNSS + the IMU's attitude), ``truth`` (simulated flights), ``kf12``/``kf18``/``ins``
    (the trajectory product of ``config``'s ``[trajectory]`` with that filter, made if needed) or
    a trajectory table file (``lat``/``lon``/``h`` in rad/m, or ``n``/``e``/``d`` with its JSON
    sidecar's origin)."""
    if which == "raw":
        from aeromap.nav.raw_trajectory import raw_trajectory

        imu, g = flight.imu(), flight.gnss(config.values["trajectory"]["gnss"])
        if imu.rpy is None:
            raise ConfigError(f"{flight.path}: the raw trajectory needs the IMU's attitude output (MIP 0x82 Euler)")
        origin = flight.origin(config.values["trajectory"]["gnss"])
        ant = frames.geodetic_to_ned(g.llh[:, 0], g.llh[:, 1], g.llh[:, 2], *origin)
        ok = np.isfinite(imu.rpy).all(1)
        cols = raw_trajectory(imu.t[ok], np.unwrap(imu.rpy[ok], axis=0), g.t, ant, g.lever_body)
        return Trajectory(cols["t_gps"], np.stack([cols["n"], cols["e"], cols["d"]], 1),
                          np.stack([cols["roll"], cols["pitch"], cols["yaw"]], 1), origin, "raw",
                          _raw_key(flight, config))
    if which in ("kf12", "kf18", "ins"):
        section = {**config.values["trajectory"], "filter": which}
        made = trajectory(flight, section)
        table = made.files[0]
        meta = json.loads(trajectories.sidecars(table)[1].read_text())
        origin = tuple(meta["origin_lat_lon_rad_h_m"])
        t = read_table(table)
        return Trajectory(t["t_gps"], np.stack([t["n"], t["e"], t["d"]], 1),
                          np.stack([t["roll"], t["pitch"], t["yaw"]], 1), origin,
                          f"{which} ({'reused' if made.reused else 'computed'} {table})", made.key, **_sd_columns(t))
    path = _file_path(flight, which)
    cols = read_table(path)  # before its digest is recorded: a file that is no table leaves nothing
    key = _file_key(flight, path)
    if {"lat", "lon", "h"} <= set(cols):
        return _table_trajectory(path, flight.origin(), str(path), key)
    sidecar = trajectories.sidecars(path)[1]
    if not ({"n", "e", "d"} <= set(cols) and sidecar.is_file()):
        raise ConfigError(f"{path}: a trajectory file needs lat/lon/h columns, or n/e/d with the origin in "
                          f"{sidecar.name}")
    origin = tuple(json.loads(sidecar.read_text())["origin_lat_lon_rad_h_m"])
    return Trajectory(cols["t_gps"], np.stack([cols["n"], cols["e"], cols["d"]], 1),
                      np.stack([cols["roll"], cols["pitch"], cols["yaw"]], 1), origin, str(path), key,
                      **_sd_columns(cols))

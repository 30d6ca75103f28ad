"""Benchmark: ``aeromap process`` on a 10-minute flight, and ``process-day`` on 1 and 2 workers.

Run: ``python bench/process.py [--duration 600] [--flight FOLDER] [--day-flights 4] [--day-duration 60]``

1. Simulates a survey flight with lidar (or uses ``--flight``), warms the numba cache on a
   short flight, then times ``process`` (tables + ins trajectory + LAZ cloud + report) on a
   fresh copy (content hashes included), prints each stage's time and the real-time factor,
   then times the same stage functions called directly (no manifest, no hashing, no lock):
   their difference is the pipeline's own overhead. Wall times follow the machine's load (printed
   beside them); CPU times (user + sys of every thread) do not, so the overhead is given in both.
2. Copies a shorter flight into a day folder ``--day-flights`` times and times ``process-day``
   with one and with two local workers (every product remade): the speed-up.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def simulate(out: Path, duration: float, seed: int) -> None:
    from aeromap.pipeline.simulate import SimulationSpec, run

    t0 = time.perf_counter()
    run(SimulationSpec(duration_s=duration, seed=seed), out)
    print(f"[setup] simulated {duration:.0f} s with lidar in {time.perf_counter() - t0:.0f} s "
          f"({sum(p.stat().st_size for p in out.rglob('*') if p.is_file()) / 1e6:.0f} MB)")


def cpu_seconds() -> float:
    """User + system CPU time of this process (every thread) so far."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def load() -> str:
    """The machine's 1-minute load average (a shared machine: wall times depend on it)."""
    return Path("/proc/loadavg").read_text().split()[0]


def fresh_copy(flight: Path, dest: Path) -> Path:
    shutil.copytree(flight, dest, ignore=shutil.ignore_patterns("products", "aeromap.toml"))
    return dest


def time_process(flight: Path, duration: float) -> tuple[float, float]:
    from aeromap.pipeline.process import process_flight

    t0, c0 = time.perf_counter(), cpu_seconds()
    s = process_flight(flight)
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    stages = ", ".join(f"{k} {v['seconds']:.1f} s" for k, v in s["stages"].items())
    print(f"[process] {wall:.1f} s = {duration / wall:.1f}x real time ({s['cloud']['points_out'] / 1e6:.1f} M points "
          f"to LAZ; CPU {cpu:.1f} s, load {load()}); stages: {stages}")
    return wall, cpu


def time_stages_directly(flight: Path) -> tuple[float, float]:
    """The stage functions themselves, without the pipeline around them."""
    from aeromap.pipeline import trajectory as tr
    from aeromap.pipeline.cloud import build_cloud
    from aeromap.pipeline.config import load_config
    from aeromap.pipeline.flight import Flight
    from aeromap.pipeline.lidar import LidarCapture, capture_validity
    from aeromap.pipeline.products import Trajectory
    from aeromap.pipeline.report import write_report
    from aeromap.pipeline.stats import flight_stats
    from aeromap.pipeline.tables import read_table

    walls = {}
    c0 = cpu_seconds()
    t0 = time.perf_counter()
    cap = LidarCapture(flight / "raw/lidar.pcap")
    ref = cap.time_reference()
    validity = capture_validity(cap, ref=ref)
    flight_stats(flight, (ref, validity))
    walls["tables"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    f = Flight(flight)
    out = flight / "direct/trajectory_ins.parquet"
    tr.write(tr.compute(f, filter="ins"), out)
    walls["trajectory"] = time.perf_counter() - t0
    t = read_table(out)
    meta = json.loads(Path(str(out) + ".json").read_text())
    traj = Trajectory(t["t_gps"], np.stack([t["n"], t["e"], t["d"]], 1), np.stack([t["roll"], t["pitch"], t["yaw"]], 1),
                      tuple(meta["origin_lat_lon_rad_h_m"]), "direct", "direct")
    t0 = time.perf_counter()
    build_cloud(f, flight / "direct/cloud.laz", trajectory=traj, preview=flight / "direct/preview.npz",
                chunk_seconds=4.0)
    walls["cloud"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    made = _made_for_report(f)
    write_report(f, load_config(flight), made, flight / "direct/report.html")
    walls["report"] = time.perf_counter() - t0
    total, cpu = sum(walls.values()), cpu_seconds() - c0
    print(f"[stages called directly] {total:.1f} s (CPU {cpu:.1f} s, load {load()}): "
          + ", ".join(f"{k} {v:.1f} s" for k, v in walls.items()))
    return total, cpu


def _made_for_report(f):
    """The products of the process run, as the report stage receives them."""
    from aeromap.pipeline.products import Made

    made = {}
    for stage, name in (("tables", "tables"), ("trajectory", "trajectory_ins"), ("cloud", "cloud_ins")):
        e = f.manifest.entry(name)
        made[stage] = Made(stage, name, e["key"], [f.path / rel for rel, _ in e["files"]], True, e["summary"])
    return made


def time_day(flight: Path, n: int, tmp: Path) -> None:
    from aeromap.pipeline.batch import process_day

    day = tmp / "day"
    for i in range(n):
        fresh_copy(flight, day / f"flight{i}")
    walls = {}
    for workers in (1, 2):
        r = process_day(day, workers=workers, force=True)
        assert all(x["status"] == "ok" for x in r["flights"]), r
        walls[workers] = r["wall_time_s"]
        print(f"[process-day] {n} flights, {workers} worker(s): {r['wall_time_s']:.1f} s (load {load()}; per flight "
              + ", ".join(f"{x['wall_time_s']:.1f}" for x in r["flights"]) + " s)")
    print(f"[process-day] speed-up with 2 workers: {walls[1] / walls[2]:.2f}x")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--flight", type=Path)
    ap.add_argument("--day-flights", type=int, default=4)
    ap.add_argument("--day-duration", type=float, default=60.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        warm = tmp / "warm"
        simulate(warm, 5.0, 2)
        from aeromap.pipeline.process import process_flight

        process_flight(warm)  # numba cache
        flight = args.flight
        if flight is None:
            flight = tmp / "flight"
            simulate(flight, args.duration, 1)
        duration = tomllib.loads((flight / "flight.toml").read_text())["flight"].get("duration_s", args.duration)
        run = fresh_copy(flight, tmp / "run")
        wall, cpu = time_process(run, duration)
        direct, direct_cpu = time_stages_directly(run)
        print(f"[overhead] process {wall:.1f} s vs its stages called directly {direct:.1f} s: "
              f"{100 * (wall - direct) / direct:+.1f} % of wall time; CPU {cpu:.1f} s vs {direct_cpu:.1f} s: "
              f"{100 * (cpu - direct_cpu) / direct_cpu:+.1f} %")
        shutil.rmtree(run)
        short = tmp / "short"
        simulate(short, args.day_duration, 3)
        time_day(short, args.day_flights, tmp)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()

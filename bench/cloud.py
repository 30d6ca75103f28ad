"""Benchmark: flight folder -> georeferenced cloud, per stage, against plain laspy writing.

Run: ``python bench/cloud.py [--duration 600] [--flight FOLDER]``

Simulates a survey flight with lidar (or uses ``--flight``), computes its ins trajectory
once (not timed: the trajectory stage has its own benchmark), then times ``aeromap cloud``
to LAS and to LAZ (decode + validity + georeference + UTM projection + write, two cores),
prints points/s of each stage (from the run's own stage clock) and the real-time factor
against the flight's duration, with the run's CPU time (user + sys of every thread; on a
shared machine wall times follow the load, printed beside them), times the georeferencing
kernel alone (with the scan angle, as the cloud uses it) on one and on two cores, and writes
the same points with plain laspy (LAS, and LAZ with lazrs on one and on both cores) for
comparison; peak memory of each aeromap run is measured in a child process.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _run_cloud(flight: Path, out: Path) -> tuple[dict, float, float]:
    code = ("import json, resource, sys, time; sys.path.insert(0, %r); "
            "from aeromap.pipeline.cloud import build_cloud; t0 = time.perf_counter(); "
            "s = build_cloud(%r, %r, trajectory='ins'); s['wall'] = time.perf_counter() - t0; "
            "r = resource.getrusage(resource.RUSAGE_SELF); s['rss'] = r.ru_maxrss / 1024; "
            "s['cpu'] = r.ru_utime + r.ru_stime; s['load'] = open('/proc/loadavg').read().split()[0]; "
            "print(json.dumps(s))") % (str(ROOT / "src"), str(flight), str(out))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    s = json.loads(res.stdout.strip().splitlines()[-1])
    return s, s["wall"], s["rss"]


def georef_kernel(n: int = 10_000_000) -> None:
    import numba

    from aeromap.cloud.georef import PoseTrack, georeference_along

    rng = np.random.default_rng(0)
    t_traj = np.arange(0, 60, 0.004)
    pos = np.cumsum(rng.normal(0, 0.01, (len(t_traj), 3)), 0)
    rpy = np.cumsum(rng.normal(0, 1e-3, (len(t_traj), 3)), 0)
    track = PoseTrack.from_euler(t_traj, pos, rpy)
    t = np.sort(rng.uniform(0, 60, n))
    xyz = tuple(rng.normal(0, 30, n).astype(np.float32) for _ in range(3))  # as decoded: float32 columns
    elevation = rng.uniform(-0.27, 0.27, n).astype(np.float32)
    R, lever = np.eye(3), np.array([0.1, 0.0, 0.1])
    georeference_along(track, t[:1000], tuple(c[:1000] for c in xyz), R, lever, elevation=elevation[:1000])
    for threads in (1, 2):
        numba.set_num_threads(threads)
        t0, c0 = time.perf_counter(), time.process_time()
        georeference_along(track, t, xyz, R, lever, elevation=elevation)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        print(f"[georeference] {n / wall / 1e6:5.1f} M points/s on {threads} core(s), {n / cpu / 1e6:.1f} M points "
              f"per CPU second (load {Path('/proc/loadavg').read_text().split()[0]})")
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)


def plain_laspy(las_path: Path, tmp: Path) -> None:
    import laspy

    las = laspy.read(las_path)
    n = len(las.points)
    for label, kwargs in (("LAS", {}), ("LAZ lazrs 1 thread", {"laz_backend": laspy.LazBackend.Lazrs}),
                          ("LAZ lazrs parallel", {"laz_backend": laspy.LazBackend.LazrsParallel})):
        out = tmp / ("plain.laz" if "LAZ" in label else "plain.las")
        t0, c0 = time.perf_counter(), _cpu()
        las.write(out, **kwargs)
        wall, cpu = time.perf_counter() - t0, _cpu() - c0
        print(f"[plain laspy] {label:<20} {n / wall / 1e6:5.2f} M points/s, {n / cpu / 1e6:5.2f} M points per CPU "
              f"second, {out.stat().st_size / n:.1f} B/point")


def _cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--flight", type=Path)
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT / "src"))
    from aeromap.pipeline import products
    from aeromap.pipeline.config import load_config
    from aeromap.pipeline.flight import Flight
    from aeromap.pipeline.simulate import SimulationSpec, run
    from aeromap.rig import load_flight_toml

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        flight = args.flight
        if flight is None:
            flight = tmp / "flight"
            t0 = time.perf_counter()
            run(SimulationSpec(duration_s=args.duration, seed=1), flight)
            print(f"[setup] simulated {args.duration:.0f} s with lidar in {time.perf_counter() - t0:.0f} s")
        duration = load_flight_toml(flight / "flight.toml")[1].get("duration_s", args.duration)
        t0 = time.perf_counter()
        products.trajectory(Flight(flight), load_config(flight).section("trajectory"))
        print(f"[setup] ins trajectory in {time.perf_counter() - t0:.1f} s (reused by the cloud runs)")
        _run_cloud(flight, tmp / "warm.las")  # numba cache warm
        for suffix in (".las", ".laz"):
            s, wall, rss = _run_cloud(flight, tmp / f"cloud{suffix}")
            n = s["points_out"]
            stages = ", ".join(f"{k} {n / v / 1e6:.1f} M/s" for k, v in s["stage_seconds"].items() if v > 0)
            print(f"[aeromap cloud {suffix}] {n / 1e6:.1f} M points in {wall:.1f} s = {duration / wall:.1f}x real time "
                  f"({n / wall / 1e6:.2f} M points/s end to end; CPU {s['cpu']:.1f} s = {n / s['cpu'] / 1e6:.2f} M "
                  f"points per CPU second; load {s['load']}; peak RSS {rss:.0f} MB); per stage (main thread; "
                  f"writing overlaps it): {stages}")
        georef_kernel()
        plain_laspy(tmp / "cloud.las", tmp)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()

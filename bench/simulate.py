"""Benchmark: simulate a 10-minute survey flight with lidar and time it.

Run: ``python bench/simulate.py [--duration 600]``. Prints wall time, the real-time factor
(goal >= 5x on 2 cores), lidar rays per second, and the peak resident memory of the run
(the pcap is streamed to disk in chunks, so memory must not grow with the duration).
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main():
    sys.path.insert(0, str(ROOT / "src"))
    from aeromap.pipeline.simulate import SimulationSpec, run

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run(SimulationSpec(duration_s=5.0), Path(tmp) / "warm")  # compile the kernels outside the timing
        rss_warm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        t0 = time.perf_counter()
        result = run(SimulationSpec(duration_s=args.duration, seed=1), Path(tmp) / "flight")
        wall = time.perf_counter() - t0
        size = (Path(tmp) / "flight/raw/lidar.pcap").stat().st_size
        rays = result.counts["lidar_data_packets"] * 384
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"simulated {args.duration:.0f} s survey with lidar in {wall:.1f} s: {args.duration / wall:.1f}x real time")
    print(f"lidar: {rays / 1e6:.0f} M firings ({rays / wall / 1e6:.1f} M/s over the whole run), pcap {size / 1e9:.2f} GB")
    print(f"peak RSS {rss:.0f} MB (after warm-up {rss_warm:.0f} MB)")


if __name__ == "__main__":
    main()

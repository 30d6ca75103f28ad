"""Benchmark: decode the same VLP-16 pcap with aeromap and with velodyne-decoder.

Run: ``pip install -e ".[bench]" && python bench/lidar_decode.py [--repeat N] [--copies K]``

Both read the pcap from disk and decode every return (min range 0.1 m, max 200 m,
zero distances dropped). The public VLP-16 sample writes product id 0x21, which
velodyne-decoder rejects; the benchmark input is that sample with byte 1205
rewritten to 0x22, concatenated ``--copies`` times (timestamps shifted) so the
run is long enough to time. Prints returns/s of each, their ratio, and the peak
resident memory of aeromap's streaming decode of a larger capture.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "tests/data/vlp16/veloview_vlp16_90deg_50frames.pcap"


def build_input(copies: int, path: Path) -> int:
    from aeromap.formats import pcap

    raw = np.fromfile(SAMPLE, np.uint8)
    packets, _ = pcap.read_all(raw)
    payloads = [raw[o:o + n].tobytes() for o, n in zip(packets.payload_offset, packets.payload_len)]
    payloads = [p[:1205] + b"\x22" if len(p) == 1206 else p for p in payloads]
    span = int(packets.ts_ns[-1] - packets.ts_ns[0]) + 1_000_000
    with open(path, "wb") as f:
        f.write(pcap.capture_header("pcap"))
        for k in range(copies):
            f.write(pcap.serialize_udp(packets.ts_ns + k * span, payloads, packets.src_port, packets.dst_port,
                                       header=False))
    return path.stat().st_size


def run_aeromap(path: Path) -> int:
    from aeromap.pipeline.lidar import LidarCapture, decode_capture

    total = 0
    for cols, _ in decode_capture(LidarCapture(path), model="VLP-16", time_ref="none", min_range=0.1, max_range=200):
        total += len(cols["x"])
    return total


def run_velodyne_decoder(path: Path) -> int:
    import velodyne_decoder as vd

    config = vd.Config(model=vd.Model.VLP16, min_range=0.1, max_range=200)
    return sum(len(points) for _, points in vd.read_pcap(str(path), config))


def timed(fn, path, repeat):
    best, n = float("inf"), 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        n = fn(path)
        best = min(best, time.perf_counter() - t0)
    return n, best


def peak_rss_of_streaming_decode(path: Path) -> float:
    code = ("import resource,sys; sys.path.insert(0, %r); from bench.lidar_decode import run_aeromap; "
            "from pathlib import Path; run_aeromap(Path(%r)); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)") % (str(ROOT), str(path))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--copies", type=int, default=20, help="sample copies in the timed input (2.6 MB each)")
    ap.add_argument("--big-copies", type=int, default=400, help="copies in the memory test input (~1 GB)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.pcap"
        size = build_input(args.copies, path)
        run_aeromap(path)  # warm the numba cache outside the timing
        n_a, t_a = timed(run_aeromap, path, args.repeat)
        n_v, t_v = timed(run_velodyne_decoder, path, args.repeat)
        print(f"input: {size / 1e6:.1f} MB, {n_a} returns (velodyne-decoder: {n_v})")
        print(f"aeromap           read+decode: {n_a / t_a / 1e6:6.2f} M returns/s  ({t_a:.3f} s)")
        print(f"velodyne-decoder  read+decode: {n_v / t_v / 1e6:6.2f} M returns/s  ({t_v:.3f} s)")
        print(f"ratio aeromap / velodyne-decoder: {(n_a / t_a) / (n_v / t_v):.2f}x")
        if args.big_copies:
            big = Path(tmp) / "big.pcap"
            size = build_input(args.big_copies, big)
            rss = peak_rss_of_streaming_decode(big)
            print(f"streaming decode of a {size / 1e9:.2f} GB capture: peak RSS {rss:.0f} MB "
                  f"(the memory map's resident pages included)")


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "src"))
    main()

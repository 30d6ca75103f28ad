"""Viewer tiles of a big cloud: build time against a plain laspy read of the same file, and
(optionally) the viewer's frame rate on it in Debian's chromium.

    python bench/tiles.py [--points 20000000] [--format laz|las] [--browser]

A synthetic survey (lawnmower lines over sloped terrain with buildings, 1 km across) is
written once to a temporary folder, read back with laspy (the floor: every build reads the
whole file), then cut into tiles by ``aeromap.pipeline.tiles``. With ``--browser`` the cloud
viewer opens it at rest and orbiting, and prints frames/s and points drawn.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from aeromap.pipeline import tiles  # noqa: E402


def write_survey(path: Path, n: int, chunk: int = 5_000_000, seed: int = 0) -> None:
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001] * 3)
    header.offsets = np.array([456_000.0, 5_550_000.0, 0.0])
    rng = np.random.default_rng(seed)
    lines = 40
    with laspy.open(path, mode="w", header=header, do_compress=path.suffix == ".laz",
                    laz_backend=laspy.LazBackend.LazrsParallel if path.suffix == ".laz" else None) as w:
        for start in range(0, n, chunk):
            m = min(chunk, n - start)
            t = (start + np.arange(m)) / n  # flight fraction: lines flown one after another
            line = np.minimum((t * lines).astype(np.int64), lines - 1)
            along = (t * lines - line) * 1000.0
            x = 456_000 + np.where(line % 2 == 0, along, 1000 - along) + rng.normal(0, 1, m)
            y = 5_550_000 + line * 25.0 + rng.uniform(-30, 30, m)
            z = 150 + 0.02 * (x - 456_000) + 5 * np.sin((y - 5_550_000) / 80)
            roof = (np.abs((x - 456_000) % 100 - 50) < 12) & (np.abs((y - 5_550_000) % 120 - 60) < 15)
            z = z + np.where(roof, 8.0, 0.0) + rng.normal(0, 0.02, m)
            rec = laspy.ScaleAwarePointRecord.zeros(m, header=header)
            rec.x, rec.y, rec.z = x, y, z
            rec.intensity = rng.integers(0, 120, m).astype(np.uint16)
            rec.gps_time = 4.6e8 + t * 1800
            rec.point_source_id = (line + 1).astype(np.uint16)
            rec.return_number, rec.number_of_returns = np.ones(m, np.uint8), np.ones(m, np.uint8)
            w.write_points(rec)


def plain_read(path: Path) -> float:
    import laspy

    started = time.perf_counter()
    with laspy.open(path) as r:
        for chunk in r.chunk_iterator(2_000_000):
            _ = chunk.x, chunk.y, chunk.z, chunk["gps_time"]
    return time.perf_counter() - started


def browser_fps(cloud: Path) -> dict:
    from playwright.sync_api import sync_playwright

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "web"))
    from webtools import LiveServer

    from aeromap.web.app import create_app

    flight = cloud.parent.parent
    (flight / "raw").mkdir(exist_ok=True)
    server = LiveServer(create_app(flight.parent))
    args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync"]
    try:
        with sync_playwright() as p, tempfile.TemporaryDirectory() as profile:
            ctx = p.chromium.launch_persistent_context(profile, executable_path="/usr/bin/chromium", headless=True,
                                                       args=args, viewport={"width": 1280, "height": 800})
            page = ctx.new_page()
            started = time.perf_counter()
            page.goto(f"{server.url}/#/cloud/{flight.name}?c={cloud.name}")
            page.wait_for_function("window.aeromapViewer", timeout=60_000)
            page.evaluate("window.aeromapViewer.settled(60000)")
            first_view_s = time.perf_counter() - started
            still = page.evaluate("window.aeromapViewer.pixelStats()")[0]
            drawn = page.evaluate("window.aeromapViewer.views[0].visiblePoints")
            page.screenshot(path=str(cloud.parent / "bench_view_at_rest.png"))
            orbit = page.evaluate("window.aeromapViewer.measureOrbit(3, 1.5)")
            page.screenshot(path=str(cloud.parent / "bench_view_orbiting.png"))
            ctx.close()
    finally:
        server.close()
    return {"first_full_view_s": first_view_s, "points_drawn_at_rest": drawn, "drawn_fraction": still["drawn_fraction"],
            **orbit}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=20_000_000)
    ap.add_argument("--format", choices=("laz", "las"), default="laz")
    ap.add_argument("--browser", action="store_true", help="also measure the viewer in Debian's chromium")
    ap.add_argument("--keep", type=Path, help="work in this folder (kept) instead of a temporary one")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        flight = (a.keep or Path(tmp)) / "bench_flight"
        (flight / "products").mkdir(parents=True, exist_ok=True)
        cloud = flight / "products" / f"cloud_bench.{a.format}"
        if not cloud.exists():
            started = time.perf_counter()
            write_survey(cloud, a.points)
            print(f"wrote {a.points / 1e6:.0f} M points to {cloud.name} ({cloud.stat().st_size / 1e6:.0f} MB) "
                  f"in {time.perf_counter() - started:.1f} s")
        read_s = plain_read(cloud)
        print(f"laspy read (x, y, z, gps_time):  {read_s:6.1f} s  {a.points / read_s / 1e6:5.1f} M points/s")
        started = time.perf_counter()
        meta = tiles.build_tiles(cloud)
        build_s = time.perf_counter() - started
        bs = meta["build_seconds"]
        print(f"aeromap tiles (read + octree):  {build_s:6.1f} s  {a.points / build_s / 1e6:5.1f} M points/s "
              f"({', '.join(f'{k} {v:.1f} s' for k, v in bs.items() if k != 'total')}); "
              f"{len(meta['nodes'])} nodes, {meta['levels']} levels, "
              f"{meta['bytes'] / a.points:.1f} B/point")
        print(f"ratio tiles / plain read: {build_s / read_s:.2f}")
        if a.browser:
            r = browser_fps(cloud)
            print(f"viewer: first full view {r['first_full_view_s']:.1f} s, {r['points_drawn_at_rest']} points drawn at "
                  f"rest; orbiting {r['fps']:.0f} frames/s with {r['mean_points_drawn']} points drawn (budget while "
                  f"moving {r['motion_budget']})")


if __name__ == "__main__":
    main()

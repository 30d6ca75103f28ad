"""Benchmark autopilot logs as a source: the issue-14 goals measured on every real log, in one run.

Run: ``python bench/autopilot.py [LOG ...]`` (default: the logs in ``tests/data/autopilot``).

Per log, with defaults only (``aeromap import ulog|dataflash LOG --out F`` then
``aeromap trajectory F``):

1. Import time, beside the time of reading the same log with its library alone (pyulog /
   DFReader over the same topics or messages: the peer), and per minute of log.
2. ins + RTS against the autopilot's own estimate (``evaluate --reference``): roll, pitch,
   yaw (after the autopilot's last yaw reset) and horizontal / vertical position RMS.
3. GNSS withheld in 10-s windows (``15:20:10:10``) and 5-s windows (``15:20:5:10``), scored on
   the held-out epochs of any quality (``--held-out any``): forward-only and ins + RTS
   horizontal RMS beside the same windows' baseline (the GNSS left in, interpolated across
   each gap), and the forward pass's outage NEES with its 95 % band.

Logs without a GNSS-aided flight are listed with the reason they cannot be measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from aeromap.errors import AeromapError  # noqa: E402
from aeromap.pipeline import evaluate, trajectory  # noqa: E402
from aeromap.pipeline.autopilot.flight import import_dataflash, import_ulog  # noqa: E402

GOALS = {"roll/pitch ordinary": 0.5, "roll/pitch violent": 1.5, "pos h": 0.3, "pos v": 0.3, "yaw": 3.0,
         "10-s forward": 3.0, "10-s smoothed": 0.5, "5-s forward": 1.0}


def _peer_read(log: Path) -> float:
    started = time.perf_counter()
    if log.suffix.lower() == ".ulg":
        from pyulog import ULog

        from aeromap.pipeline.autopilot.ulog import TOPICS

        ULog(str(log), TOPICS)
    else:
        from aeromap.pipeline.autopilot.dataflash import TYPES, open_dataflash

        reader = open_dataflash(log)
        while reader.recv_match(type=TYPES) is not None:
            pass
    return time.perf_counter() - started


def _fmt(v, goal=None) -> str:
    if v is None or not np.isfinite(v):
        return "-"
    mark = "" if goal is None else (" ok" if v <= goal else " MISS")
    return f"{v:.3f}{mark}"


def _nees(o: dict) -> str:
    band = o.get("forward_nees_band")
    if o.get("forward_nees") is None or not band:
        return "-"
    inside = "ok" if band[0] <= o["forward_nees"] <= band[1] else "MISS"
    return f"{o['forward_nees']:.2f} ({band[0]:.2f}-{band[1]:.2f}) {inside}"


def measure(log: Path, tmp: Path) -> dict:
    flight = tmp / log.stem
    run = import_ulog if log.suffix.lower() == ".ulg" else import_dataflash
    started = time.perf_counter()
    try:
        s = run(log, flight)
    except AeromapError as e:
        return {"log": log.name, "skip": str(e)}
    t_import = time.perf_counter() - started
    t_peer = _peer_read(log)
    minutes = (s["end_gps"] - s["start_gps"]) / 60
    out = {"log": log.name, "import_s": t_import, "peer_read_s": t_peer, "minutes": minutes,
           "import_s_per_10_min": t_import / max(minutes, 1e-9) * 10, "imu_hz": s["imu_rate_hz"],
           "crash": bool(s["crash"]), "yaw_resets": len(s["yaw_resets"])}
    ref = flight / "reference/autopilot.parquet"
    try:
        smoothed = trajectory.write(trajectory.compute(flight), flight / "products/ins.parquet")
    except AeromapError as e:
        out["skip"] = f"trajectory: {e}"
        return out
    r = evaluate.evaluate(smoothed, reference=ref, flight=flight)
    found = json.loads(trajectory.sidecars(Path(smoothed))[1].read_text())
    out["time_offset_ms"] = found["time_offset_s"] * 1e3 if found.get("time_offset_s") is not None else None
    out.update(roll=r["roll_rmse_deg"], pitch=r["pitch_rmse_deg"], yaw=r["yaw_rmse_deg"], pos_h=r["pos_rmse_h_m"],
               pos_v=r["pos_rmse_d_m"], raw_gnss_h=r.get("raw_gnss_pos_rmse_h_m"),
               raw_gnss_v=r.get("raw_gnss_pos_rmse_d_m"))
    kf18 = trajectory.write(trajectory.compute(flight, filter="kf18"), flight / "products/kf18.parquet")
    k = evaluate.evaluate(kf18, reference=ref, flight=flight)
    out.update(kf18_h=k["pos_rmse_h_m"], kf18_v=k["pos_rmse_d_m"], kf18_roll=k["roll_rmse_deg"])
    for length in (10, 5):
        spec = trajectory.Outages.parse(f"15:20:{length}:10")
        try:
            fwd_p = trajectory.write(trajectory.compute(flight, smooth=False, outages=spec),
                                     flight / f"products/ins_fwd_out{length}.parquet")
            sm_p = trajectory.write(trajectory.compute(flight, outages=spec), flight / f"products/ins_out{length}.parquet")
            f = evaluate.evaluate(fwd_p, outages=spec, flight=flight, held_out="any")
            m = evaluate.evaluate(sm_p, outages=spec, flight=flight, held_out="any")
        except AeromapError as e:
            out[f"out{length}"] = str(e)
            continue
        out[f"out{length}"] = {"windows": len(f["windows"]), "epochs": f["held_out_epochs"],
                               "forward_h": f["outage_h_rmse_m"], "smoothed_h": m["outage_h_rmse_m"],
                               "baseline_h": f["baseline_h_rmse_m"], "quality": f["held_out_by_quality"],
                               "forward_nees": f.get("outage_nees_mean"), "forward_nees_band": f.get("outage_nees_band95")}
    return out


def report(rows: list) -> None:
    print("\n## Import (defaults)")
    print("| log | minutes | IMU Hz | import s | library read alone s | ratio | s per 10 min of log (goal 5) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if "import_s" in r:
            print(f"| {r['log']} | {r['minutes']:.2f} | {r['imu_hz']:.0f} | {r['import_s']:.2f} | {r['peer_read_s']:.2f} "
                  f"| {r['import_s'] / r['peer_read_s']:.2f} | "
                  f"{_fmt(r['import_s_per_10_min'], 5.0) if r['minutes'] >= 1 else '- (under a minute)'} |")
    print("\n## ins + RTS against the autopilot's EKF")
    print("| log | roll deg | pitch deg | yaw deg (after last reset) | h m | v m | raw GNSS h / v m | kf18 h / v m, "
          "roll deg | crash cut | yaw resets | time offset found ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "roll" in r:
            print(f"| {r['log']} | {_fmt(r['roll'], 0.5)} | {_fmt(r['pitch'], 0.5)} | {_fmt(r['yaw'], 3.0)} | "
                  f"{_fmt(r['pos_h'], 0.3)} | {_fmt(r['pos_v'], 0.3)} | {_fmt(r['raw_gnss_h'])} / {_fmt(r['raw_gnss_v'])} | "
                  f"{_fmt(r['kf18_h'])} / {_fmt(r['kf18_v'])}, {_fmt(r['kf18_roll'])} | {r['crash']} | "
                  f"{r['yaw_resets']} | {_fmt(r['time_offset_ms'])} |")
    print("\n## GNSS withheld (held-out epochs of any quality), horizontal RMS m")
    print("| log | windows | epochs | forward | ins + RTS | baseline (interpolated) | forward NEES (band) | qualities |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        for length, goal_f, goal_s in ((10, 3.0, 0.5), (5, 1.0, None)):
            o = r.get(f"out{length}")
            if isinstance(o, dict):
                print(f"| {r['log']} {length}-s | {o['windows']} | {o['epochs']} | {_fmt(o['forward_h'], goal_f)} | "
                      f"{_fmt(o['smoothed_h'], goal_s)} | {_fmt(o['baseline_h'])} | {_nees(o)} | {o['quality']} |")
            elif o:
                print(f"| {r['log']} {length}-s | - | - | not measurable: {o} | | | |")
    for r in rows:
        if "skip" in r:
            print(f"\n{r['log']}: not measured: {r['skip']}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="*", type=Path)
    args = ap.parse_args()
    logs = args.logs or sorted(p for p in (ROOT / "tests/data/autopilot").iterdir()
                               if p.suffix.lower() in (".ulg", ".bin"))
    with tempfile.TemporaryDirectory() as tmp:
        rows = [measure(log, Path(tmp)) for log in logs]
    report(rows)


if __name__ == "__main__":
    main()

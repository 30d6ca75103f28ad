"""Benchmark: boresight self-calibration of a simulated 10-minute cross-line survey.

Run: ``python bench/calibrate.py [--duration 600] [--flight FOLDER] [--zero-duration 300 | --zero-flight F]``

Simulates the ``cross-survey`` mission (lines along north at 30 m, across at 45 m, gable-roofed
houses) with the lidar's true mounting turned by (0.5, -0.3, 1.0) deg from the rig file's (or
uses ``--flight``), computes its ins trajectory once (not timed: the trajectory stage has its
own benchmark), then times ``aeromap calibrate`` (two cores) and prints:

- the angles found against the truth, each error and estimated sd, and the error in sds (goals:
  within 0.01 deg and within 3 sd);
- the cloud built with the calibrated rig (and strip adjustment) against the cloud built with the
  true mounting: RMS distance to the true surfaces (goal: calibrated <= 1.1x true), on 2 M points;
- strip offsets before / after calibration / after strip adjustment, against the lidar's range
  noise (goal: <= 1.5x);
- the wall time against the flight's duration (goal: a 10-minute flight in <= 60 s);
- with ``--zero-duration S`` a second flight without mounting error: what the calibration changes
  (goal: nothing beyond its own sd);
- the trajectory's own attitude sd and its mean attitude error against the truth (what a
  self-calibration along that trajectory cannot tell from a boresight error), and with
  ``--also-truth`` the angles found along the true trajectory (the method without the filter's errors).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ERROR = (0.5, -0.3, 1.0)


def simulate(out: Path, duration: float, error, seed: int) -> None:
    from aeromap.pipeline.simulate import SimulationSpec, run

    t0 = time.perf_counter()
    run(SimulationSpec(mission="cross-survey", duration_s=duration, seed=seed, lidar_mount_error=tuple(error) + (0, 0, 0)),
        out)
    print(f"[simulate] {duration:.0f} s cross-survey (seed {seed}, mounting error {error} deg) in "
          f"{time.perf_counter() - t0:.0f} s")


def trajectory(flight: Path) -> None:
    from aeromap.pipeline import products
    from aeromap.pipeline.config import load_config
    from aeromap.pipeline.flight import Flight

    t0 = time.perf_counter()
    traj = products.resolve_trajectory(Flight.open(flight), "ins", load_config(flight))
    print(f"[trajectory] {traj.label} in {time.perf_counter() - t0:.1f} s (not in the calibration's time)")


def numbers(values) -> np.ndarray:
    """A summary's per-angle list as floats, NaN for an angle not determined (None)."""
    return np.array([np.nan if v is None else v for v in values], float)


def angles(s: dict, truth) -> None:
    err = numbers(s["boresight_deg"]) - np.asarray(truth)
    sd, sd_adj, sd_traj = (numbers(s[k]) for k in ("boresight_sd_deg", "boresight_sd_adjustment_deg",
                                                   "boresight_sd_trajectory_deg"))
    for name, e, d, da, dt, f, t in zip(("roll", "pitch", "yaw"), err, sd, sd_adj, sd_traj, s["boresight_deg"], truth):
        flag = "ok" if abs(e) <= 0.01 and abs(e) <= 3 * d else "MISSED"
        print(f"[angles] {name:<5} found {f:+.5f} true {t:+.5f} error {e:+.5f} deg sd {d:.5f} ({e / d:+.1f} sd; "
              f"adjustment alone {da:.5f}: {e / da:+.1f} sd; trajectory attitude {dt:.5f}) "
              f"goal |error| <= 0.01 and <= 3 sd: {flag}")


def attitude_error(flight: Path, s: dict) -> None:
    """The trajectory's mean attitude error against the truth over the flight (deg), beside its sd."""
    from aeromap.pipeline.tables import read_table

    sd = s.get("trajectory_attitude_sd_deg")
    if s["trajectory_kind"] == "truth" or sd is None:
        return
    got = read_table(flight / f"products/trajectory_{s['trajectory_kind']}.parquet")
    truth = read_table(flight / "truth/trajectory.parquet")
    mean = [float(np.degrees(np.mean(np.angle(np.exp(1j * (got[k] - np.interp(got["t_gps"], truth["t_gps"],
                                                                                np.unwrap(truth[k]))))))))
            for k in ("roll", "pitch", "yaw")]
    lines = s["rounds"][-1]["lines"]
    print(f"[trajectory] attitude sd at the plane points (roll, pitch, yaw) {np.round(sd, 4).tolist()} deg "
          f"(/ sqrt({lines} lines): {np.round(np.asarray(sd) / np.sqrt(lines), 4).tolist()}); its mean error "
          f"against the truth {np.round(mean, 4).tolist()} deg")


def cloud_rms(flight: Path, rig: Path, strip: bool, out: Path) -> dict:
    from aeromap.pipeline.cloud import build_cloud
    from aeromap.pipeline.cloud_accuracy import evaluate_cloud

    t0 = time.perf_counter()
    build_cloud(flight, out, trajectory="ins", rig=rig, strip_adjust=strip)
    built = time.perf_counter() - t0
    e = evaluate_cloud(out, flight / "truth/scene.json", max_points=2_000_000)
    e["build_s"] = built
    return e


def main():
    sys.path.insert(0, str(ROOT / "src"))
    from aeromap.pipeline.calibrate import calibrate
    from aeromap.rig import load_flight_toml

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--flight", type=Path, help="an existing cross-survey flight folder (truth/rig.toml)")
    ap.add_argument("--zero-duration", type=float, default=0.0, help="also calibrate a flight without error")
    ap.add_argument("--zero-flight", type=Path, help="an existing flight without mounting error (instead of simulating "
                                                     "one for --zero-duration)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--also-truth", action="store_true", help="also calibrate along the true trajectory")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        flight = args.flight or tmp / "flight"
        if args.flight is None:
            simulate(flight, args.duration, ERROR, args.seed)
        truth_doc = load_flight_toml(flight / "truth/rig.toml")
        truth = truth_doc[1]["lidar_mount_error_deg"]
        duration = load_flight_toml(flight / "flight.toml")[1]["duration_s"]
        trajectory(flight)
        t0 = time.perf_counter()
        s = calibrate(flight, out=tmp / "rig_calibrated.toml", report_dir=tmp / "report")
        wall = time.perf_counter() - t0
        print(f"[memory] peak resident {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20:.2f} GiB after "
              f"the calibration ({s['points']['packets_decoded']} packets, {s['points']['returns']} returns)")
        print(f"[time] calibrate {duration:.0f} s flight: {wall:.1f} s on 2 cores (stages {s['stage_seconds']}); "
              f"goal <= 60 s for 600 s: {'ok' if wall * 600 / duration <= 60 else 'MISSED'}")
        print(f"[data] {s['points']['returns']} returns from {s['points']['packets_decoded']} of "
              f"{s['points']['packets_valid']} packets; {s['planes']}; on planes {s['points']['on_planes']}; "
              f"noise {s['noise']}")
        angles(s, truth)
        attitude_error(flight, s)
        noise = truth_doc[0].lidar.range_noise_sd_m
        after = s["strip_offset_rmse_after_strip_adjust_m"]
        print(f"[strips] RMS before {100 * s['strip_offset_rmse_before_m']:.2f} cm, calibrated "
              f"{100 * s['strip_offset_rmse_after_m']:.2f} cm, + strip adjustment {100 * after:.2f} cm = "
              f"{after / noise:.2f}x range noise (goal <= 1.5x: {'ok' if after <= 1.5 * noise else 'MISSED'})")
        true_cloud = cloud_rms(flight, flight / "truth/rig.toml", False, tmp / "true.las")
        cal_cloud = cloud_rms(flight, tmp / "rig_calibrated.toml", False, tmp / "cal.las")
        cal_strip = cloud_rms(flight, tmp / "rig_calibrated.toml", True, tmp / "cal_strip.las")
        rig_cloud = cloud_rms(flight, flight / "flight.toml", False, tmp / "rig.las")
        for label, e in (("rig file", rig_cloud), ("true mounting", true_cloud), ("calibrated", cal_cloud),
                         ("calibrated + strip adjustment", cal_strip)):
            print(f"[cloud] {label:<30} RMS to the true surfaces {100 * e['dist_rmse_m']:.2f} cm, strip offsets "
                  f"(evaluate cloud) {100 * (e['strip_offset_rmse_m'] or float('nan')):.2f} cm, plane thickness "
                  f"{100 * e['plane_thickness_rmse_m']:.2f} cm ({e['points']} points, built in {e['build_s']:.0f} s)")
        ratio = cal_cloud["dist_rmse_m"] / true_cloud["dist_rmse_m"]
        print(f"[cloud] calibrated / true mounting RMS = {ratio:.3f} (goal <= 1.1: {'ok' if ratio <= 1.1 else 'MISSED'}); "
              f"with strip adjustment {cal_strip['dist_rmse_m'] / true_cloud['dist_rmse_m']:.3f}")
        if args.also_truth:
            along = calibrate(flight, out=tmp / "rig_truth.toml", report_dir=tmp / "report_truth", trajectory="truth",
                              figures=False)
            print("[angles] along the true trajectory:")
            angles(along, truth)
        if args.zero_duration or args.zero_flight:
            zero = args.zero_flight or tmp / "zero"
            if args.zero_flight is None:
                simulate(zero, args.zero_duration, (0.0, 0.0, 0.0), args.seed + 1)
            trajectory(zero)
            z = calibrate(zero, out=tmp / "zero_rig.toml", report_dir=tmp / "zero_report")
            attitude_error(zero, z)
            for name, f, e, d, da in zip(("roll", "pitch", "yaw"), *(numbers(z[k]) for k in (
                    "boresight_deg", "boresight_estimate_deg", "boresight_sd_deg", "boresight_sd_adjustment_deg"))):
                print(f"[no error] {name:<5} rig changed by {f:+.5f} deg (estimate {e:+.5f}, sd {d:.5f}: {e / d:+.1f} sd; "
                      f"adjustment alone {da:.5f}: {e / da:+.1f} sd; goal: the change within 3 sd: "
                      f"{'ok' if abs(f) <= 3 * d else 'MISSED'}){' held: not significant' if name in z['not_significant'] else ''}")
        print(json.dumps({k: s[k] for k in ("boresight_deg", "boresight_sd_deg", "strip_offset_rmse_before_m",
                                             "strip_offset_rmse_after_m", "strip_offset_rmse_after_strip_adjust_m")}))


if __name__ == "__main__":
    main()

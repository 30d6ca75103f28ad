"""``aeromap stats``: after landing, is there enough valid data? (thesis 3.3.4)

Reads each raw file of a flight folder (never writes to it), counts records and valid
records, rates, gaps and key quantities, and matches the valid intervals: all three
sensors together (lidar with PPS lock and valid GPRMC, IMU with GPS time, GNSS with a
computed solution), and IMU + GNSS alone (enough for a trajectory).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aeromap import intervals, timebase
from aeromap.errors import AeromapError
from aeromap.formats import mip, novatel, rtklib_pos, vlp16
from aeromap.pipeline.files import map_file
from aeromap.pipeline.lidar import LidarCapture, TimeReference, ValidityResult, capture_validity
from aeromap.pipeline.navdata import pos_table
from aeromap.rig import Rig, load_flight_toml

GAP_FACTOR = 5.0  # a sensor is invalid across a step longer than this many nominal periods


def _rate(t) -> float | None:
    t = np.asarray(t, np.float64)
    t = t[np.isfinite(t)]
    if len(t) < 2:
        return None
    step = float(np.median(np.diff(np.sort(t))))
    return 1.0 / step if step > 0 else None


def _sample_intervals(t, rate):
    return intervals.from_samples(t, GAP_FACTOR / rate) if rate else np.empty((0, 2))


def _lo_mean_hi(x) -> dict:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"min": None, "mean": None, "max": None}
    return {"min": float(x.min()), "mean": float(x.mean()), "max": float(x.max())}


def lidar_stats(path: Path, ref: TimeReference | None = None, validity: ValidityResult | None = None, *,
                rig: Rig | None = None) -> tuple[dict, np.ndarray, tuple]:
    """``ref`` and ``validity``: the capture's time reference and packet validity when already known;
    ``rig``: the flight's (its lidar ports), else the VLP-16's default ports."""
    ports = {} if rig is None else {"data_port": rig.lidar.data_port, "position_port": rig.lidar.position_port}
    cap = LidarCapture(path, **ports)
    ref = cap.time_reference() if ref is None else ref
    pos = ref.position
    validity = capture_validity(cap, ref=ref) if validity is None else validity  # thesis 3.2.3, as the clouds
    n_data, n_valid = len(validity.valid), int(validity.valid.sum())
    span = validity.t_span
    time_source = "gprmc"
    if not n_data:  # undated: span from the capture clock
        time_source = "host_clock"
        ts = [chunk.data.ts_ns for chunk in cap.chunks() if len(chunk.data)]
        if ts:
            t = timebase.utc_to_gps(np.concatenate(ts) / 1e9)
            n_data, span = len(t), (float(t.min()), float(t.max()))
    rate = (n_data - 1) / (span[1] - span[0]) if n_data > 1 and span[1] > span[0] else None
    entry = {"file": str(path), "records": n_data + len(pos["pps"]), "data_packets": n_data,
             "position_packets": int(len(pos["pps"])), "valid": n_valid, "rate_hz": rate,
             "pps_locked_fraction": float((pos["pps"] == vlp16.PPS_LOCKED).mean()) if len(pos["pps"]) else 0.0,
             "gprmc_valid_fraction": float(pos["rmc_valid"].mean()) if len(pos["pps"]) else 0.0,
             "time_source": time_source, "dropped": validity.dropped,
             "valid_intervals": validity.intervals.tolist()}
    return entry, validity.intervals, span


def imu_stats(path: Path) -> tuple[dict, np.ndarray, tuple]:
    data = mip.parse(map_file(path))
    imu = data.tables.get("imu")
    if imu is None or "t_gps" not in imu:
        raise AeromapError(f"{path}: no IMU packets with GPS timestamps (0x80/0x12)")
    has_meas = imu.get("has_scaled_accel", False) & imu.get("has_scaled_gyro", False)
    ok = np.isfinite(imu["t_gps"]) & has_meas
    t = imu["t_gps"][ok]
    rate = _rate(t)
    acc = np.sqrt(imu["acc_x"] ** 2 + imu["acc_y"] ** 2 + imu["acc_z"] ** 2)[ok]
    gyro = np.sqrt(imu["gyro_x"] ** 2 + imu["gyro_y"] ** 2 + imu["gyro_z"] ** 2)[ok]
    iv = _sample_intervals(t, rate)
    entry = {"file": str(path), "records": int(len(imu["t_gps"])), "valid": int(ok.sum()), "rate_hz": rate,
             "errors": data.skipped.total, "gaps": int(max(len(iv) - 1, 0)),
             "specific_force_norm_mps2": _lo_mean_hi(acc), "angular_rate_norm_radps": _lo_mean_hi(gyro),
             "valid_intervals": iv.tolist()}
    return entry, iv, (float(np.nanmin(t)), float(np.nanmax(t))) if len(t) else (np.nan, np.nan)


def gnss_stats(path: Path) -> tuple[dict, np.ndarray, tuple]:
    if path.suffix == ".pos":
        g = pos_table(path, np.zeros(3), geoid_model=None)  # any layout; heights unused here
        t, ok, sd = g.t, (g.quality >= 1) & (g.quality <= 6), np.hypot(g.sd_ned[:, 0], g.sd_ned[:, 1])
        quality = {rtklib_pos.Q_NAMES.get(int(q), str(q)): int(n) for q, n in zip(*np.unique(g.quality, return_counts=True))}
        errors = 0
    else:
        data = novatel.parse(map_file(path))
        if "bestpos" not in data.logs:
            raise AeromapError(f"{path}: no BESTPOS log (the position solution) in {data.skipped.total} bytes skipped")
        bp = data.logs["bestpos"]
        t = bp["t_gps"]
        ok = (bp["sol_status"] == 0) & (bp["pos_type"] != 0) & np.isfinite(t)
        sd = np.hypot(bp["sd_lat"], bp["sd_lon"])
        quality = {novatel.POSITION_TYPE.get(int(q), str(q)): int(n)
                   for q, n in zip(*np.unique(bp["pos_type"], return_counts=True))}
        errors = data.skipped.total
    rate = _rate(t[ok])
    iv = _sample_intervals(t[ok], rate)
    entry = {"file": str(path), "records": int(len(t)), "valid": int(ok.sum()), "rate_hz": rate, "errors": errors,
             "gaps": int(max(len(iv) - 1, 0)), "solution_types": quality,
             "sd_horizontal_m": _lo_mean_hi(sd[ok]), "valid_intervals": iv.tolist()}
    tv = t[np.isfinite(t)]
    return entry, iv, (float(tv.min()), float(tv.max())) if len(tv) else (np.nan, np.nan)


def flight_stats(flight, lidar_time: tuple[TimeReference, ValidityResult] | None = None) -> dict:
    """Statistics of a flight folder's ``raw/`` files (see the module docstring). ``lidar_time``:
    the capture's (time reference, packet validity) when already known."""
    flight = Path(flight)
    raw = flight / "raw"
    if not raw.is_dir():
        raise AeromapError(f"{flight}: not a flight folder (no raw/ inside)")
    rig = load_flight_toml(flight / "flight.toml")[0] if (flight / "flight.toml").exists() else None
    sensors, valid, spans = {}, {}, []
    gnss_file = raw / "gnss.novatel" if (raw / "gnss.novatel").exists() else raw / "gnss.pos"
    lidar = lambda p: lidar_stats(p, *(lidar_time or ()), rig=rig)  # noqa: E731
    for name, path, fn in (("lidar", raw / "lidar.pcap", lidar), ("imu", raw / "imu.mip", imu_stats),
                           ("gnss", gnss_file, gnss_stats)):
        if not path.exists():
            sensors[name] = {"file": str(path), "records": 0, "valid": 0, "rate_hz": None, "missing": True}
            valid[name] = np.empty((0, 2))
            continue
        sensors[name], valid[name], span = fn(path)
        spans.append(span)
    starts = [s[0] for s in spans if np.isfinite(s[0])]
    ends = [s[1] for s in spans if np.isfinite(s[1])]
    t0, t1 = (min(starts), max(ends)) if starts else (np.nan, np.nan)
    duration = float(t1 - t0) if starts else 0.0
    traj = intervals.intersect(valid["imu"], valid["gnss"])
    both = intervals.intersect(traj, valid["lidar"])
    return {"flight": str(flight), "t_start_gps": float(t0) if starts else None,
            "t_end_gps": float(t1) if starts else None, "duration_s": duration, "sensors": sensors,
            "all_valid_fraction": intervals.total(both) / duration if duration > 0 else 0.0,
            "trajectory_valid_fraction": intervals.total(traj) / duration if duration > 0 else 0.0,
            "all_valid_intervals": both.tolist(), "trajectory_valid_intervals": traj.tolist()}

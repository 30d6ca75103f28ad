"""``aeromap noise identify``: measurement noise of a static flight, written as TOML."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aeromap import frames
from aeromap.errors import AeromapError
from aeromap.formats import mip, novatel
from aeromap.nav.noise import identify
from aeromap.pipeline.files import atomic_path, map_file
from aeromap.pipeline.navdata import pos_table


def _gnss_ned(raw: Path):
    if (raw / "gnss.pos").exists():
        g = pos_table(raw / "gnss.pos", np.zeros(3), geoid_model=None)  # any layout; relative heights only
        (lat, lon, h), sd, t = g.llh.T, g.sd_ned, g.t
    elif (raw / "gnss.novatel").exists():
        logs = novatel.parse(map_file(raw / "gnss.novatel")).logs
        if "bestpos" not in logs:
            return None
        bp = logs["bestpos"]
        lat, lon, h = np.radians(bp["lat_deg"]), np.radians(bp["lon_deg"]), bp["h"]
        sd, t = np.stack([bp["sd_lat"], bp["sd_lon"], bp["sd_h"]], 1), bp["t_gps"]
    else:
        return None
    ned = frames.geodetic_to_ned(lat, lon, h, np.median(lat), np.median(lon), np.median(h))
    return t, ned, sd


def identify_flight(flight) -> dict:
    """Noise of each measured quantity of a static flight folder."""
    raw = Path(flight) / "raw"
    out: dict = {}
    duration = 0.0
    if (raw / "imu.mip").exists():
        data = mip.parse(map_file(raw / "imu.mip"))
        imu = data.tables.get("imu", {})
        if "gyro_x" in imu:
            t = imu.get("t_gps", np.arange(len(imu["gyro_x"])))
            duration = max(duration, float(np.nanmax(t) - np.nanmin(t)))
            out["imu_gyro"] = (identify(np.stack([imu["gyro_x"], imu["gyro_y"], imu["gyro_z"]], 1)), "rad/s")
            out["imu_accel"] = (identify(np.stack([imu["acc_x"], imu["acc_y"], imu["acc_z"]], 1)), "m/s^2")
        ef = data.tables.get("filter", {})
        if "roll" in ef:
            out["imu_euler"] = (identify(np.unwrap(np.stack([ef["roll"], ef["pitch"], ef["yaw"]], 1), axis=0)), "rad")
    gnss = _gnss_ned(raw)
    if gnss is not None:
        t, ned, sd = gnss
        duration = max(duration, float(t.max() - t.min()))
        est = identify(ned)
        out["gnss_position_ned"] = (est, "m")
        spread = float(np.max(np.ptp(ned, axis=0)))
        out["_gnss_reported_sd_median"] = np.median(sd, axis=0)
        out["_gnss_spread_m"] = spread
    if not any(not k.startswith("_") for k in out):
        raise AeromapError(f"{flight}: no IMU or GNSS data in raw/")
    out["_duration_s"] = duration
    return out


def to_toml(result: dict, flight) -> str:
    import tomli_w

    doc = {"noise": {"flight": str(flight), "duration_s": result["_duration_s"],
                     "method": "static recording, linear trend removed, unbiased variance (thesis 5.3.2)"}}
    R = {}
    for name, value in result.items():
        if name.startswith("_"):
            continue
        est, unit = value
        doc["noise"][name] = {"unit": unit, "samples": est["samples"], "mean": est["mean"].tolist(),
                              "variance": est["variance"].tolist(), "sd": est["sd"].tolist(),
                              "covariance": est["covariance"].tolist(),
                              "drift_per_sample": est["drift_per_sample"].tolist()}
        R[f"{name}_variance"] = est["variance"].tolist()
    doc["R"] = R
    if "_gnss_spread_m" in result:
        doc["noise"]["gnss_check"] = {"position_spread_m": result["_gnss_spread_m"],
                                      "reported_sd_median_m": result["_gnss_reported_sd_median"].tolist()}
    return tomli_w.dumps(doc)


def write(result: dict, flight, out_path) -> None:
    with atomic_path(out_path) as tmp:
        tmp.write_text(to_toml(result, flight))

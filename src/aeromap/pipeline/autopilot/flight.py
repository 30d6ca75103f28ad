"""An :class:`AutopilotLog` -> a flight folder in aeromap's raw formats.

- ``raw/imu.mip``: the IMU at its full logged rate as MIP 0x80 packets (logged axes, SI
  values as float32, GPS time stamps), then the autopilot's attitude as the "IMU filter"
  (0x82 status, GPS time, Euler angles), so the filters that read an IMU's own attitude
  (kf12, kf18, the raw trajectory, the INS's attitude updates) work as with the 3DM-GX4-45.
- ``raw/gnss.pos``: the receiver's epochs with a 3D fix or better, on their own GPS time,
  with the receiver's accuracies as the position and velocity sds (RTKLIB layout).
- ``reference/autopilot.parquet``: the autopilot's own position and attitude estimate (a
  trajectory table), with ``autopilot.parquet.json`` naming its sources, the yaw resets
  and where the flight was cut.
- ``flight.toml``: the rig from the log's parameters, each value with its source.

Time: the boot clock is mapped onto GPS time by a line fitted to the GNSS epochs' own
times against their receive times less the log's GNSS delay (EKF2_GPS_DELAY, EK2/EK3
GPS delay, GPS_DELAY_MS): the import applies the autopilot's own delay model, and the
trajectory's time-offset estimate refines what remains from zero.

Noise: the rig's IMU noise is the in-flight noise of this log (high-pass sd of the IMU
while moving), not the motors-off rest noise, which is 30-100x smaller on a multicopter.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from aeromap import frames, geoid
from aeromap.errors import ConfigError, GeoidError
from aeromap.formats import mip, rtklib_pos
from aeromap.pipeline.autopilot import events
from aeromap.pipeline.autopilot.log import AutopilotLog, ClockFit, fit_boot_to_gps, series_gaps, series_rate
from aeromap.pipeline.files import atomic_path, staged_folder
from aeromap.pipeline.tables import write_table
from aeromap.rig import GnssConfig, ImuConfig, Mounting, PlatformConfig, Rig, dump_flight_toml, load_flight_toml
from aeromap.robust import robust_sd
from aeromap.timebase import gps_to_week_tow

FIX_TO_Q = {3: rtklib_pos.Q_SINGLE, 4: rtklib_pos.Q_DGPS, 5: rtklib_pos.Q_FLOAT, 6: rtklib_pos.Q_FIX}
CRASH_MARGIN_S = 1.0
LOW_IMU_RATE_HZ = 100.0
# Prior uncertainties of an autopilot-class MEMS IMU (not in the log): wider than the 3DM-GX4-45's.
MEMS_PRIORS = {"gyro_bias_sd": 0.005, "accel_bias_sd": 0.2, "gyro_bias_walk": 1e-4, "accel_bias_walk": 1e-3}
ASSUMED_ATTITUDE_SD_RAD = float(np.radians(1.0))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _increasing(t: np.ndarray) -> np.ndarray:
    """Indices of a strictly increasing subsequence (stable order, duplicates dropped)."""
    order = np.argsort(t, kind="stable")
    keep = np.concatenate([[True], np.diff(t[order]) > 0])
    return order[keep]


def in_flight_noise(t, x, moving_from: float | None, until: float) -> tuple[float, str]:
    """Per-sample sd of a (n, 3) IMU quantity while moving: 1.4826·MAD of first differences /√2,
    RMS over the axes (differences remove the motion, which is slow against the sample rate)."""
    sel = (t <= until) & (t >= (moving_from if moving_from is not None else -np.inf))
    how = "while moving" if moving_from is not None else "over the whole log (the vehicle never moved)"
    if sel.sum() < 10:
        sel = np.ones(len(t), bool)
        how = "over the whole log"
    d = np.diff(x[sel], axis=0)
    return float(np.sqrt(np.mean((robust_sd(d, axis=0) / np.sqrt(2)) ** 2))), how


def analyse(log: AutopilotLog, R_imu: np.ndarray) -> dict:
    """Resets, crash and the end of the usable flight, on the boot clock."""
    imu, att, gnss = log.imu, log.attitude, log.gnss
    fix = gnss.fix_type >= 3 if gnss is not None else None
    t_move = events.moving_since(gnss.t_boot[fix], gnss.vel_ned[fix], gnss.h[fix], gnss.sd_v[fix],
                                 gnss.sd_vel[fix]) if gnss is not None else None
    found = events.steps(att.t_boot, att.rpy, imu.t_boot, imu.gyro, R_imu) if att is not None else []
    crash = [(e.t_boot, e.source) for e in log.resets if e.kind == "crash"]
    if t_move is not None:
        crash += [(e.t_boot, e.source) for e in log.resets if e.kind == "attitude" and e.t_boot > t_move]
        crash += [(s.t, f"attitude reset of {np.degrees(s.tilt):.1f} deg tilt not measured by the gyros")
                  for s in found if s.tilt > events.TILT_FLOOR_RAD and s.t > t_move]
        tipped = events.tipped_at_rest(imu.t_boot, imu.gyro @ R_imu.T, imu.accel @ R_imu.T, t_move)
        if tipped is not None:
            crash.append((tipped, "came to rest tipped over (> 60 deg)"))
    crash.sort()
    t_end = float(imu.t_boot[-1])
    if crash:
        t_end = min(t_end, crash[0][0] - CRASH_MARGIN_S)
    yaw = [(e.t_boot, e.source, e.size) for e in log.resets if e.kind == "yaw" and e.t_boot <= t_end]
    yaw += [(s.t, "yaw step not measured by the gyros", s.yaw) for s in found
            if abs(s.yaw) > events.YAW_FLOOR_RAD and s.t <= t_end]
    yaw.sort(key=lambda r: r[0])
    merged = []
    for r in yaw:
        if merged and r[0] - merged[-1][0] < 0.5:
            continue
        merged.append(r)
    return {"t_move": t_move, "crash": crash, "t_end": t_end, "yaw_resets": merged}


def _mip_stream(t_gps, gyro, accel, att_t, att_rpy) -> bytes:
    week, tow = gps_to_week_tow(t_gps)
    flags = mip.GPS_TIME_TOW_VALID | mip.GPS_TIME_WEEK_VALID | mip.GPS_TIME_INITIALIZED
    stream = mip.serialize_imu(accel, gyro, week, tow, flags)
    if att_t is not None and len(att_t):
        m = len(att_t)
        w, s = gps_to_week_tow(att_t)
        stream += mip.serialize_data(mip.SET_EF, [0x10, 0x11, 0x05], {
            "filter_state": np.full(m, 2), "dynamics_mode": np.full(m, mip.DYNAMICS_AIRBORNE),
            "status_flags": np.zeros(m), "gps_tow": s, "gps_week": w, "gps_flags": np.ones(m),
            "roll": att_rpy[:, 0], "pitch": att_rpy[:, 1], "yaw": att_rpy[:, 2], "euler_valid": np.ones(m)})
    return stream


def _gnss_columns(log: AutopilotLog, until_boot: float) -> tuple[dict, dict]:
    g = log.gnss
    q = np.array([FIX_TO_Q.get(int(f), 0) for f in g.fix_type], np.int64)
    ok = (q > 0) & np.isfinite(g.t_gps) & np.isfinite(g.lat_deg) & (g.t_boot <= until_boot)
    ok &= (g.lat_deg != 0) | (g.lon_deg != 0)
    dropped = {"no_3d_fix": int(((q == 0) & (g.t_boot <= until_boot)).sum()),
               "no_gps_time": int(((q > 0) & ~np.isfinite(g.t_gps)).sum()),
               "after_end": int((g.t_boot > until_boot).sum())}
    idx = np.flatnonzero(ok)
    idx = idx[_increasing(g.t_gps[idx])]
    dropped["repeated_time"] = int(ok.sum() - len(idx))
    sd_h = np.where(np.isfinite(g.sd_h[idx]) & (g.sd_h[idx] > 0), g.sd_h[idx], 5.0)
    sd_v = np.where(np.isfinite(g.sd_v[idx]) & (g.sd_v[idx] > 0), g.sd_v[idx], 10.0)
    sd_vel = np.where(np.isfinite(g.sd_vel[idx]) & (g.sd_vel[idx] > 0), g.sd_vel[idx], 0.5)
    vel = g.vel_ned[idx]
    cols = {"t_gps": g.t_gps[idx], "lat_deg": g.lat_deg[idx], "lon_deg": g.lon_deg[idx], "h": g.h[idx],
            "q": q[idx], "ns": g.satellites[idx], "sdn": sd_h, "sde": sd_h, "sdu": sd_v,
            "age": np.zeros(len(idx)), "ratio": np.zeros(len(idx)),
            "vn": np.nan_to_num(vel[:, 0]), "ve": np.nan_to_num(vel[:, 1]), "vu": -np.nan_to_num(vel[:, 2]),
            "sdvn": np.where(np.isfinite(vel[:, 0]), sd_vel, 99.0), "sdve": np.where(np.isfinite(vel[:, 1]), sd_vel, 99.0),
            "sdvu": np.where(np.isfinite(vel[:, 2]), sd_vel, 99.0)}
    return cols, {"boot": g.t_boot[idx], **dropped}


MSL_GEOID = "EGM96"  # the geoid model GNSS receivers of this class report heights above mean sea level with


def msl_to_ellipsoidal(lat_rad, lon_rad, h_msl):
    """Receiver heights above mean sea level -> WGS84 ellipsoidal, through PROJ's EGM96 grid
    (:class:`~aeromap.errors.GeoidError` when it is not installed)."""
    return np.asarray(h_msl, np.float64) + geoid.undulation(lat_rad, lon_rad, MSL_GEOID)


# Which time scale each part of the autopilot's estimate follows. Its EKF fuses every GNSS fix at the
# fix's receive time less the GNSS delay it assumes, the delay this import applies to the boot clock:
# so its position sits on the GNSS epochs' time scale (on the real logs here it agrees with the fixes
# at zero lag however late the IMU turns out to be); its attitude follows the gyros and its velocity,
# between fixes, the accelerometers: the IMU's clock, which a trajectory's time offset moves onto
# GNSS time.
REFERENCE_CLOCKS = {"position": "gnss", "velocity": "imu", "attitude": "imu"}


def _reference(log: AutopilotLog, fit: ClockFit, t_end: float, origin, gnss_cols: dict, gnss_boot,
               heights_msl: bool = False) -> dict | None:
    att, pos = log.attitude, log.position
    if att is None:
        return None
    sel = att.t_boot <= t_end
    t_boot = att.t_boot[sel]
    rpy = att.rpy[sel]
    out = {"t_gps": fit.to_gps(t_boot)}
    llh = np.full((len(t_boot), 3), np.nan)
    vel = np.full((len(t_boot), 3), np.nan)
    how = {"position": None, "origin": None}
    if pos is not None and pos.valid.sum() >= 2:
        pv = pos.valid
        tp = pos.t_boot[pv]
        inside = (t_boot >= tp[0]) & (t_boot <= tp[-1])
        if pos.llh is not None:
            src_llh = pos.llh[pv].copy()
            if heights_msl:
                src_llh[:, 2] = msl_to_ellipsoidal(src_llh[:, 0], src_llh[:, 1], src_llh[:, 2])
            how["origin"] = pos.origin_source
        else:
            ned = pos.pos_ned[pv]
            origin_p = pos.origin
            how["origin"] = pos.origin_source
            if origin_p is None:
                origin_p, offset = _fit_origin(ned, tp, gnss_cols, gnss_boot)
                ned = ned + offset
                how["origin"] = f"not in the log: the GNSS's first fix plus the median offset of the GNSS from " \
                                f"the estimate ({offset.round(2).tolist()} m NED)"
            if heights_msl and pos.origin is not None:  # the log's origin height is AMSL, like its GNSS
                origin_p = (origin_p[0], origin_p[1], float(msl_to_ellipsoidal(origin_p[0], origin_p[1],
                                                                               origin_p[2])))
            lat, lon, h = frames.ned_to_geodetic(ned, *origin_p)
            src_llh = np.stack([lat, lon, h], 1)
        for k in range(3):
            llh[inside, k] = np.interp(t_boot[inside], tp, src_llh[:, k])
            vel[inside, k] = np.interp(t_boot[inside], tp, pos.vel_ned[pv, k])
        how["position"] = pos.source
    n, e, d = (frames.geodetic_to_ned(llh[:, 0], llh[:, 1], llh[:, 2], *origin).T if np.isfinite(llh).any()
               else (np.full(len(t_boot), np.nan),) * 3)
    out.update(lat=llh[:, 0], lon=llh[:, 1], h=llh[:, 2], n=n, e=e, d=d, vn=vel[:, 0], ve=vel[:, 1], vd=vel[:, 2],
               roll=rpy[:, 0], pitch=rpy[:, 1], yaw=rpy[:, 2])
    order = _increasing(out["t_gps"])
    return {"columns": {k: v[order] for k, v in out.items()}, "how": {"attitude": att.source, **how}}


def _fit_origin(ned, t_ned, gnss_cols, gnss_boot):
    """An origin for an estimate logged about an unknown one: the first GNSS fix, shifted by the
    median difference of the GNSS (about that fix) and the estimate at the GNSS times."""
    if len(gnss_cols["t_gps"]) == 0:
        raise ConfigError("the autopilot's position has no origin in the log and there is no GNSS fix to fit one")
    o = (np.radians(gnss_cols["lat_deg"][0]), np.radians(gnss_cols["lon_deg"][0]), float(gnss_cols["h"][0]))
    g = frames.geodetic_to_ned(np.radians(gnss_cols["lat_deg"]), np.radians(gnss_cols["lon_deg"]), gnss_cols["h"], *o)
    inside = (gnss_boot >= t_ned[0]) & (gnss_boot <= t_ned[-1])
    est = np.stack([np.interp(gnss_boot[inside], t_ned, ned[:, k]) for k in range(3)], 1)
    return o, np.median(g[inside] - est, axis=0) if inside.any() else np.zeros(3)


def _rig_from_log(log: AutopilotLog, imu_rate: float, gnss_rate: float | None, att_rate: float | None,
                  noise: dict) -> tuple[Rig, dict]:
    R = np.asarray(log.imu_rotation.value, np.float64)
    imu = ImuConfig(rate_hz=round(imu_rate, 3), filter_rate_hz=round(att_rate or imu_rate, 3),
                    mounting=Mounting(tuple(map(tuple, R.tolist())), tuple(log.imu_lever.value)),
                    accel_noise_sd=noise["accel"][0], gyro_noise_sd=noise["gyro"][0],
                    euler_noise_sd=ASSUMED_ATTITUDE_SD_RAD, **MEMS_PRIORS)
    gnss = GnssConfig(rate_hz=round(gnss_rate or 5.0, 3), antenna=Mounting(lever_arm_m=tuple(log.antenna_lever.value)))
    rig = Rig(name=f"{log.kind}: {log.path.name}", platform=PlatformConfig(log.platform.value), imu=imu, gnss=gnss)
    sources = {"platform.kind": log.platform.source, "imu.mounting": log.imu_rotation.source,
               "imu.lever_arm_m": log.imu_lever.source, "gnss.antenna_lever_arm_m": log.antenna_lever.source,
               "imu.rate_hz": f"median rate of {log.imu.source}",
               "imu.accel_noise_sd": f"noise of {log.imu.source} {noise['accel'][1]}",
               "imu.gyro_noise_sd": f"noise of {log.imu.source} {noise['gyro'][1]}",
               "imu.euler_noise_sd": "assumed 1 deg: the log gives no sd of the autopilot's attitude",
               "imu.bias priors": "autopilot-class MEMS IMU, not in the log",
               "gnss.rate_hz": "median rate of the GNSS epochs"}
    return rig, sources


def import_autopilot_log(log: AutopilotLog, out, rig_path=None, *, name: str | None = None) -> dict:
    """Write the flight folder ``out`` (named ``name``, default its own name) from a read log;
    returns a summary."""
    out = Path(out)
    delay = float(log.gnss_delay_s.value)
    fit = fit_boot_to_gps(log.gnss, delay, log.path)
    R_imu = np.asarray(log.imu_rotation.value, np.float64)
    found = analyse(log, R_imu)
    t_end = found["t_end"]
    imu = log.imu
    keep = _increasing(imu.t_boot)
    # The flight is the span of the autopilot's own attitude estimate: the IMU before it is the
    # autopilot booting (PX4 logs from boot; its estimator starts seconds later).
    t_start, t_stop = -np.inf, np.inf
    if log.attitude is not None and len(log.attitude.t_boot):
        t_start, t_stop = float(log.attitude.t_boot.min()), float(log.attitude.t_boot.max())
    keep = keep[(imu.t_boot[keep] <= min(t_end, t_stop)) & (imu.t_boot[keep] >= t_start)]
    keep = keep[np.all(np.isfinite(imu.gyro[keep]), 1) & np.all(np.isfinite(imu.accel[keep]), 1)]
    if len(keep) < 2:
        raise ConfigError(f"{log.path}: fewer than two IMU samples in {imu.source} before the end of the flight")
    skipped = log.skipped
    outside_estimate = {"before": int((imu.t_boot < t_start).sum()),
                        "after": int(((imu.t_boot > t_stop) & (imu.t_boot <= t_end)).sum())}
    skipped.add("imu_not_increasing", int(((imu.t_boot <= min(t_end, t_stop)) & (imu.t_boot >= t_start)).sum()
                                          - len(keep)))
    t_imu = fit.to_gps(imu.t_boot[keep])
    gyro, accel = imu.gyro[keep], imu.accel[keep]
    gnss_cols, gnss_info = _gnss_columns(log, t_end)
    if len(gnss_cols["t_gps"]) == 0:
        raise ConfigError(f"{log.path}: no GNSS epoch with a 3D fix and a GPS time in {log.gnss.source} "
                          f"before the end of the flight ({gnss_info})")
    heights = "ellipsoidal"
    if not log.gnss.h_ellipsoidal:
        try:
            gnss_cols["h"] = msl_to_ellipsoidal(np.radians(gnss_cols["lat_deg"]), np.radians(gnss_cols["lon_deg"]),
                                                gnss_cols["h"])
            heights = f"ellipsoidal: the log's heights above mean sea level plus the {MSL_GEOID} geoid (PROJ grid)"
        except GeoidError as e:
            heights = f"above mean sea level (no geoid grid to convert them: {e})"
    origin = (float(np.radians(gnss_cols["lat_deg"][0])), float(np.radians(gnss_cols["lon_deg"][0])),
              float(gnss_cols["h"][0]))
    att = log.attitude
    att_t = att_rpy = None
    if att is not None:
        sel = _increasing(att.t_boot)
        sel = sel[att.t_boot[sel] <= t_end]
        att_t, att_rpy = fit.to_gps(att.t_boot[sel]), att.rpy[sel]
    imu_rate = series_rate(t_imu) or 0.0
    noise = {name: in_flight_noise(imu.t_boot[keep], x, found["t_move"], t_end)
             for name, x in (("accel", accel @ R_imu.T), ("gyro", gyro @ R_imu.T))}
    rig, rig_sources = _rig_from_log(log, imu_rate, series_rate(gnss_cols["t_gps"]),
                                     series_rate(att_t) if att_t is not None else None, noise)
    if rig_path is not None:
        rig = load_flight_toml(rig_path)[0]
        rig_sources = {"all": f"--rig {rig_path}"}
    reference = _reference(log, fit, t_end, origin, gnss_cols, gnss_info["boot"],
                           heights_msl=not log.gnss.h_ellipsoidal and heights.startswith("ellipsoidal:"))
    (out / "raw").mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "raw/imu.mip") as tmp:
        tmp.write_bytes(_mip_stream(t_imu, gyro, accel, att_t, att_rpy))
    with atomic_path(out / "raw/gnss.pos") as tmp:
        tmp.write_bytes(rtklib_pos.serialize(gnss_cols, velocity=True, program=f"aeromap import {log.kind}"))
    to_gps = lambda t: float(fit.to_gps(t))  # noqa: E731
    yaw_resets = [{"t_gps": to_gps(t), "source": src, **({"size_deg": float(np.degrees(s))} if s is not None else {})}
                  for t, src, s in found["yaw_resets"]]
    crash = [{"t_gps": to_gps(t), "source": src} for t, src in found["crash"][:3]]  # the first: the cut
    end_gps = float(t_imu[-1])
    ref_meta = None
    if reference is not None:
        (out / "reference").mkdir(exist_ok=True)
        write_table(out / "reference/autopilot.parquet", reference["columns"])
        ref_meta = {"reference": "autopilot", "truth": False, "log": str(log.path), **reference["how"],
                    "yaw_resets": yaw_resets, "last_yaw_reset_gps": yaw_resets[-1]["t_gps"] if yaw_resets else None,
                    "crash": crash, "flight_end_gps": end_gps, "clocks": REFERENCE_CLOCKS,
                    "note": "the autopilot's own estimate, not a truth: agreement with it is not accuracy"}
        with atomic_path(out / "reference/autopilot.parquet.json") as tmp:
            tmp.write_text(json.dumps(ref_meta, indent=1))
    # the logger's own dropouts (ULog), and the gaps in the IMU and GNSS as imported (s after the start)
    dropouts = {**log.dropouts, "imu": series_gaps(t_imu, float(t_imu[0])),
                "gnss": series_gaps(gnss_cols["t_gps"], float(t_imu[0]))}
    warnings = []
    if imu_rate < LOW_IMU_RATE_HZ:
        warnings.append(f"{imu.source} is logged at {imu_rate:.1f} Hz: manoeuvres faster than "
                        f"{imu_rate / 2:.0f} Hz are not seen and the strapdown integration loses accuracy")
    if crash:
        warnings.append(f"flight limited to {end_gps - float(t_imu[0]):.1f} s: {crash[0]['source']} "
                        f"{crash[0]['t_gps'] - float(t_imu[0]):.1f} s into the log")
    if heights.startswith("above"):
        warnings.append("the log gives heights above mean sea level only and the EGM96 grid is not installed: "
                        "raw/gnss.pos heights are AMSL, not ellipsoidal")
    meta = {"name": name or out.name, "simulated": False, "imported": True, "source_format": log.kind,
            "start_gps": float(t_imu[0]), "duration_s": float(t_imu[-1] - t_imu[0]),
            "origin_lat_deg": float(np.degrees(origin[0])), "origin_lon_deg": float(np.degrees(origin[1])),
            "origin_h_m": origin[2],
            "sources": {"log": str(log.path), "log_sha256": _sha256(log.path), "imu": imu.source,
                        "imu_axes": imu.axes, "gnss": log.gnss.source, "gnss_accuracy": log.gnss.accuracy_source,
                        "gnss_height": heights,
                        **({"attitude": att.source} if att is not None else {}),
                        **({"reference": "reference/autopilot.parquet"} if reference is not None else {}),
                        **{k: str(v) for k, v in log.info.items() if v}},
            "import": {"gnss_delay_s": delay, "gnss_delay_from": log.gnss_delay_s.source,
                       "gnss_delay_applied": "IMU and attitude times are the boot clock mapped through the GNSS "
                                             "receive times less this delay; the trajectory's time offset is "
                                             "what remains",
                       "clock_fit": fit.to_dict(), "gnss_dropped": {k: v for k, v in gnss_info.items() if k != "boot"},
                       "dropouts": dropouts, "skipped": skipped.as_dict(),
                       "rest_vs_flight": f"IMU noise measured {noise['accel'][1]}", "yaw_resets": yaw_resets,
                       "crash": crash, "end_gps": end_gps,
                       "imu_outside_estimate": {**outside_estimate,
                                                "why": "IMU samples left out: before or after the autopilot's "
                                                       "attitude estimate (the autopilot booting, or logging "
                                                       "the IMU a little longer)"}},
            "rig_from": rig_sources}
    if warnings:
        meta["warnings"] = warnings
    with atomic_path(out / "flight.toml") as tmp:
        tmp.write_text(dump_flight_toml(rig, _toml_safe(meta)))
    return {"imu_rows": int(len(t_imu)), "imu_rate_hz": imu_rate, "imu_source": imu.source,
            "gnss_epochs": int(len(gnss_cols["t_gps"])), "gnss_source": log.gnss.source,
            "gnss_dropped": {k: v for k, v in gnss_info.items() if k != "boot"},
            "start_gps": float(t_imu[0]), "end_gps": end_gps, "clock_fit": fit.to_dict(), "gnss_delay_s": delay,
            "gnss_delay_from": log.gnss_delay_s.source, "yaw_resets": yaw_resets, "crash": crash,
            "reference": reference is not None, "platform": rig.platform.kind, "warnings": warnings,
            "skipped": skipped.as_dict(), "dropouts": dropouts,
            "noise": {"accel_sd": noise["accel"][0], "gyro_sd": noise["gyro"][0]}}


def _toml_safe(value):
    """Drop None (TOML has no null) and turn numpy scalars into Python ones."""
    if isinstance(value, dict):
        return {str(k): _toml_safe(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_toml_safe(v) for v in value if v is not None]
    if isinstance(value, np.generic):
        return value.item()
    return value


def import_ulog(path, out, *, rig=None, imu_instance=None, gnss_instance=None, force: bool = False) -> dict:
    """A PX4 log into the flight folder ``out`` (absent or empty, unless ``force``: then replaced
    whole; nothing is left of a failed import)."""
    from aeromap.pipeline.autopilot.ulog import read_ulog

    with staged_folder(out, force=force) as folder:
        log = read_ulog(path, imu_instance=imu_instance, gnss_instance=gnss_instance)
        return import_autopilot_log(log, folder, rig, name=Path(out).name)


def import_dataflash(path, out, *, rig=None, imu_instance=None, gnss_instance=None, force: bool = False) -> dict:
    """An ArduPilot log into the flight folder ``out`` (as :func:`import_ulog`)."""
    from aeromap.pipeline.autopilot.dataflash import read_dataflash

    with staged_folder(out, force=force) as folder:
        log = read_dataflash(path, imu_instance=imu_instance, gnss_instance=gnss_instance)
        return import_autopilot_log(log, folder, rig, name=Path(out).name)

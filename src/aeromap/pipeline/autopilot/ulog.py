"""PX4 ULog -> :class:`AutopilotLog`, read with pyulog.

IMU: ``sensor_combined`` (PX4's selected IMU, in body axes: PX4 applies SENS_BOARD_ROT and
SENS_BOARD_X/Y/Z_OFF before it); with ``imu_instance`` the richer of ``vehicle_imu[N]``
(delta angle and velocity over their intervals, body axes) and ``sensor_accel[N]`` +
``sensor_gyro[N]`` (sensor axes: the board rotation becomes the rig's mounting). GNSS:
``vehicle_gps_position`` (PX4's selected receiver), or ``sensor_gps[N]``; its eph/epv
and s_variance_m_s are the epoch's sds; its ``time_utc_usec`` the epoch's time.
Estimate: ``vehicle_attitude`` and ``vehicle_local_position`` (about ref_lat/ref_lon/ref_alt),
with their reset counters.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np

from aeromap import frames, timebase
from aeromap.errors import ConfigError
from aeromap.pipeline.autopilot.log import (MAV_TYPE_NAMES, PLATFORM_BY_MAV_TYPE, AttitudeSeries, AutopilotLog,
                                            GnssSeries, ImuSeries, PositionSeries, ResetEvent, Sourced,
                                            board_rotation, lever_from, param, series_rate)

TOPICS = ["sensor_combined", "vehicle_imu", "sensor_accel", "sensor_gyro", "vehicle_gps_position", "sensor_gps",
          "vehicle_attitude", "vehicle_local_position", "vehicle_status", "vehicle_land_detected"]
RELATIVE_TIMESTAMP_INVALID = 2147483647
PX4_DEFAULT_GPS_DELAY_MS = 110.0


def open_ulog(path, topics=None):
    """pyulog's reader over ``path``; a file pyulog cannot read raises :class:`ConfigError`. What
    pyulog prints about the file (it writes to stdout, where ``--json`` output goes) is kept out;
    a damaged file shows as the reader's ``file_corruption``."""
    from pyulog import ULog

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return ULog(str(path), topics, disable_str_exceptions=True)
    except Exception as e:  # pyulog raises plain exceptions for files it cannot read
        raise ConfigError(f"{path}: not readable as a PX4 ULog ({type(e).__name__}: {e})") from None


def topic_data(ulog) -> dict:
    out: dict = {}
    for d in ulog.data_list:
        out.setdefault(d.name, {})[d.multi_id] = d.data
    return out


def _vec(d: dict, prefix: str, names=("[0]", "[1]", "[2]")) -> np.ndarray:
    return np.stack([np.asarray(d[prefix + s], np.float64) for s in names], 1)


def _sample_time(d: dict) -> np.ndarray:
    t = d.get("timestamp_sample")
    return np.asarray(d["timestamp"] if t is None else t, np.float64) * 1e-6


def _imu(topics: dict, params: dict, instance: int | None, path, damaged: bool = False):
    """(ImuSeries, rotation to body)."""
    if instance is None and 0 in topics.get("sensor_combined", {}):
        d = topics["sensor_combined"][0]
        t = np.asarray(d["timestamp"], np.float64) * 1e-6
        gyro = _vec(d, "gyro_rad")
        acc = _vec(d, "accelerometer_m_s2")
        rel = np.asarray(d.get("accelerometer_timestamp_relative", np.zeros(len(t))), np.float64)
        ok = rel != RELATIVE_TIMESTAMP_INVALID
        if ok.any() and np.any(rel[ok] != 0):
            ta = t[ok] + rel[ok] * 1e-6
            acc = np.stack([np.interp(t, ta, acc[ok, k]) for k in range(3)], 1)
        return (ImuSeries(t, gyro, acc, "sensor_combined", "body (PX4 applied SENS_BOARD_ROT and SENS_BOARD_*_OFF)"),
                Sourced(np.eye(3).tolist(), "identity: sensor_combined is in body axes"))
    n = 0 if instance is None else instance
    vimu = topics.get("vehicle_imu", {}).get(n)
    acc_d, gyr_d = topics.get("sensor_accel", {}).get(n), topics.get("sensor_gyro", {}).get(n)
    rate_v = series_rate(_sample_time(vimu)) if vimu is not None else None
    rate_s = min(series_rate(_sample_time(acc_d)) or 0, series_rate(_sample_time(gyr_d)) or 0) \
        if acc_d is not None and gyr_d is not None else None
    if vimu is not None and (rate_s is None or (rate_v or 0) >= rate_s):
        t = _sample_time(vimu)
        dta = np.asarray(vimu["delta_angle_dt"], np.float64) * 1e-6
        dtv = np.asarray(vimu["delta_velocity_dt"], np.float64) * 1e-6
        ok = (dta > 0) & (dtv > 0)
        gyro = _vec(vimu, "delta_angle")[ok] / dta[ok, None]
        acc = _vec(vimu, "delta_velocity")[ok] / dtv[ok, None]
        return (ImuSeries(t[ok], gyro, acc, f"vehicle_imu[{n}]", "body (PX4 applied the board rotation)"),
                Sourced(np.eye(3).tolist(), f"identity: vehicle_imu[{n}] is in body axes"))
    if acc_d is not None and gyr_d is not None:
        tg, ta = _sample_time(gyr_d), _sample_time(acc_d)
        gyro = np.stack([np.asarray(gyr_d[k], np.float64) for k in "xyz"], 1)
        acc_raw = np.stack([np.asarray(acc_d[k], np.float64) for k in "xyz"], 1)
        acc = np.stack([np.interp(tg, ta, acc_raw[:, k]) for k in range(3)], 1)
        rot, src = board_rotation_from(params)
        return (ImuSeries(tg, gyro, acc, f"sensor_accel[{n}] + sensor_gyro[{n}]", "sensor (board rotation not applied)"),
                Sourced(rot.tolist(), src))
    have = sorted(f"{name}[{i}]" for name in ("vehicle_imu", "sensor_accel", "sensor_gyro", "sensor_combined")
                  for i in topics.get(name, {}))
    found = f"it has: {', '.join(have) or 'none'}{'; the file is damaged (pyulog found corruption)' if damaged else ''}"
    if instance is None:
        raise ConfigError(f"{path}: no IMU in the log: neither sensor_combined nor vehicle_imu[0] nor sensor_accel[0] + "
                          f"sensor_gyro[0] ({found})")
    raise ConfigError(f"--imu-instance {instance}: no such IMU in the log ({found})")


def board_rotation_from(params: dict):
    """SENS_BOARD_ROT followed by the fine trim SENS_BOARD_X/Y/Z_OFF (deg), sensor -> body."""
    code, name = param(params, "SENS_BOARD_ROT", default=0.0)
    R = board_rotation(code, "SENS_BOARD_ROT")
    offs = [param(params, f"SENS_BOARD_{a}_OFF", default=0.0)[0] for a in "XYZ"]
    trim = frames.euler_to_dcm(*np.radians(offs))
    return R @ trim, f"SENS_BOARD_ROT={int(code)}{'' if name else ' (absent: 0)'}, SENS_BOARD_X/Y/Z_OFF={offs} deg"


def gnss_series(topics: dict, instance: int | None) -> GnssSeries | None:
    name, n = ("vehicle_gps_position", 0) if instance is None else ("sensor_gps", instance)
    d = topics.get(name, {}).get(n)
    if d is None:
        if instance is None and 0 in topics.get("sensor_gps", {}):
            name, d = "sensor_gps", topics["sensor_gps"][0]
        elif instance is not None:
            have = sorted(f"sensor_gps[{i}]" for i in topics.get("sensor_gps", {}))
            raise ConfigError(f"--gnss-instance {instance}: no such receiver in the log "
                              f"(it has: {', '.join(have) or 'no sensor_gps'})")
        else:
            return None
    if "latitude_deg" in d:
        lat, lon = np.asarray(d["latitude_deg"], np.float64), np.asarray(d["longitude_deg"], np.float64)
        msl = np.asarray(d["altitude_msl_m"], np.float64)
        ell = np.asarray(d.get("altitude_ellipsoid_m", np.full(len(lat), np.nan)), np.float64)
    else:
        lat, lon = np.asarray(d["lat"], np.float64) * 1e-7, np.asarray(d["lon"], np.float64) * 1e-7
        msl = np.asarray(d["alt"], np.float64) * 1e-3
        ell = np.asarray(d["alt_ellipsoid"], np.float64) * 1e-3 if "alt_ellipsoid" in d else np.full(len(lat), np.nan)
    has_ell = bool(np.isfinite(ell).any() and np.any(ell != 0))
    utc = np.asarray(d["time_utc_usec"], np.float64)
    t_gps = np.where(utc > 0, timebase.utc_to_gps(utc * 1e-6), np.nan)
    vel = np.stack([np.asarray(d[k], np.float64) for k in ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")], 1)
    if "vel_ned_valid" in d:
        vel[np.asarray(d["vel_ned_valid"]) == 0] = np.nan
    return GnssSeries(t_boot=np.asarray(d["timestamp"], np.float64) * 1e-6, t_gps=t_gps, lat_deg=lat, lon_deg=lon,
                      h=ell if has_ell else msl, vel_ned=vel, sd_h=np.asarray(d["eph"], np.float64),
                      sd_v=np.asarray(d["epv"], np.float64), sd_vel=np.asarray(d["s_variance_m_s"], np.float64),
                      fix_type=np.asarray(d["fix_type"], np.int64),
                      satellites=np.asarray(d.get("satellites_used", np.zeros(len(lat))), np.int64),
                      h_ellipsoidal=has_ell, source=f"{name}[{n}]",
                      accuracy_source="eph/epv (position sd), s_variance_m_s (velocity sd)")


def _estimate(topics: dict, gnss: GnssSeries | None):
    att = pos = None
    resets = []
    d = topics.get("vehicle_attitude", {}).get(0)
    if d is not None:
        q = np.stack([np.asarray(d[f"q[{i}]"], np.float64) for i in range(4)], 1)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        roll, pitch, yaw = frames.quat_to_euler(q)
        t = _sample_time(d)
        att = AttitudeSeries(t, np.stack([roll, pitch, yaw], 1), "vehicle_attitude")
        if "quat_reset_counter" in d:
            dq = np.stack([np.asarray(d[f"delta_q_reset[{i}]"], np.float64) for i in range(4)], 1)
            for k in np.flatnonzero(np.diff(np.asarray(d["quat_reset_counter"], np.int64)) != 0) + 1:
                r = frames.quat_to_euler(dq[k] / max(np.linalg.norm(dq[k]), 1e-12))
                tilt = float(np.hypot(r[0], r[1]))
                resets.append(ResetEvent(float(t[k]), "attitude" if tilt > np.radians(1.0) else "yaw",
                                         "vehicle_attitude.quat_reset_counter", float(np.hypot(tilt, r[2]))))
    d = topics.get("vehicle_local_position", {}).get(0)
    if d is not None:
        t = _sample_time(d)
        valid = (np.asarray(d["xy_valid"]) > 0) & (np.asarray(d["z_valid"]) > 0)
        glob = (np.asarray(d.get("xy_global", valid)) > 0) & valid
        ref = np.stack([np.asarray(d["ref_lat"], np.float64), np.asarray(d["ref_lon"], np.float64),
                        np.asarray(d["ref_alt"], np.float64)], 1)
        pos_ned = _vec(d, "", ("x", "y", "z"))
        vel = _vec(d, "", ("vx", "vy", "vz"))
        origin, origin_src = None, "not in the log"
        if glob.any():
            k = np.flatnonzero(glob)[-1]
            h0 = ref[k, 2]
            origin_src = "vehicle_local_position.ref_lat/ref_lon/ref_alt (AMSL)"
            if gnss is not None and gnss.h_ellipsoidal:
                # ref_alt is above mean sea level; the GNSS heights are ellipsoidal
                d_msl = _undulation(topics, gnss)
                h0 += d_msl
                origin_src += f" + geoid undulation {d_msl:.2f} m from the GNSS (ellipsoid - MSL)"
            origin = (float(np.radians(ref[k, 0])), float(np.radians(ref[k, 1])), float(h0))
            changed = np.any(ref[glob] != ref[k], axis=1)
            if changed.any():
                valid = valid & glob & np.all(ref == ref[k], axis=1)
        pos = PositionSeries(t, pos_ned, None, vel, origin, valid & glob if origin else valid,
                             "vehicle_local_position", origin_src)
        for field, kind in (("heading_reset_counter", "yaw"), ("xy_reset_counter", "position")):
            if field in d:
                for k in np.flatnonzero(np.diff(np.asarray(d[field], np.int64)) != 0) + 1:
                    size = float(d["delta_heading"][k]) if kind == "yaw" and "delta_heading" in d else None
                    resets.append(ResetEvent(float(t[k]), kind, f"vehicle_local_position.{field}", size))
    return att, pos, resets


def _undulation(topics: dict, gnss: GnssSeries) -> float:
    name, n = gnss.source.rstrip("]").split("[")
    d = topics[name][int(n)]
    if "altitude_msl_m" in d:
        diff = np.asarray(d["altitude_ellipsoid_m"], np.float64) - np.asarray(d["altitude_msl_m"], np.float64)
    else:
        diff = (np.asarray(d["alt_ellipsoid"], np.float64) - np.asarray(d["alt"], np.float64)) * 1e-3
    ok = gnss.fix_type >= 3
    return float(np.median(diff[ok])) if ok.any() else 0.0


def _crash_flags(topics: dict) -> list:
    out = []
    d = topics.get("vehicle_land_detected", {}).get(0)
    if d is not None and "crash" in d:
        k = np.flatnonzero(np.asarray(d["crash"]) > 0)
        if len(k):
            out.append(ResetEvent(float(_sample_time(d)[k[0]]), "crash", "vehicle_land_detected.crash"))
    d = topics.get("vehicle_status", {}).get(0)
    if d is not None and "failure_detector_status" in d:
        k = np.flatnonzero((np.asarray(d["failure_detector_status"], np.int64) & 0b11) != 0)
        if len(k):
            out.append(ResetEvent(float(_sample_time(d)[k[0]]), "crash",
                                  "vehicle_status.failure_detector_status (roll/pitch)"))
    return out


def _platform(params: dict, topics: dict) -> Sourced:
    mav_type, _ = param(params, "MAV_TYPE")
    if mav_type is not None:
        kind = PLATFORM_BY_MAV_TYPE.get(int(mav_type))
        name = MAV_TYPE_NAMES.get(int(mav_type), f"type {int(mav_type)}")
        if kind:
            return Sourced(kind, f"MAV_TYPE={int(mav_type)} ({name})")
        return Sourced("multicopter", f"MAV_TYPE={int(mav_type)} ({name}) has no aeromap kind: multicopter assumed")
    return Sourced("multicopter", "no MAV_TYPE in the log: multicopter assumed")


def read_ulog(path, *, imu_instance: int | None = None, gnss_instance: int | None = None) -> AutopilotLog:
    path = Path(path)
    ulog = open_ulog(path, TOPICS)
    topics = topic_data(ulog)
    params = dict(ulog.initial_parameters)
    imu, rotation = _imu(topics, params, imu_instance, path, ulog.file_corruption)
    gnss = gnss_series(topics, gnss_instance)
    att, pos, resets = _estimate(topics, gnss)
    delay_ms, delay_name = param(params, "EKF2_GPS_DELAY")
    delay = Sourced(delay_ms / 1e3, "EKF2_GPS_DELAY") if delay_name else \
        Sourced(PX4_DEFAULT_GPS_DELAY_MS / 1e3, "EKF2_GPS_DELAY not in the log: PX4's default 110 ms")
    info = {k: ulog.msg_info_dict.get(k) for k in ("sys_name", "ver_hw", "ver_sw", "ver_sw_release", "sys_os_name")
            if k in ulog.msg_info_dict}
    drops = [(float(x.timestamp) * 1e-6, float(x.duration) * 1e-3) for x in ulog.dropouts]
    log = AutopilotLog(
        kind="ulog", path=path, imu=imu, gnss=gnss, attitude=att, position=pos, params=params,
        imu_rotation=rotation, imu_lever=lever_from(params, "EKF2_IMU_POS_"),
        antenna_lever=lever_from(params, "EKF2_GPS_POS_"), gnss_delay_s=delay, platform=_platform(params, topics),
        resets=sorted(resets + _crash_flags(topics), key=lambda e: e.t_boot), info=info,
        dropouts={"count": len(drops), "total_s": float(sum(d for _, d in drops)),
                  "max_s": float(max((d for _, d in drops), default=0.0))})
    if ulog.file_corruption:
        log.skipped.add("file_corruption", 1)
    return log

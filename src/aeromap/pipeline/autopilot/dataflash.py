"""ArduPilot DataFlash (``.bin``, or its text form ``.log``) -> :class:`AutopilotLog`, read with
pymavlink's DFReader.

IMU: ``IMU`` (instance field ``I``), or ``IMU``/``IMU2``/``IMU3`` in older logs; ArduPilot logs
it in the autopilot's board axes after AHRS_ORIENTATION, so the rig's mounting is the
level trim AHRS_TRIM_X/Y only (the vehicle body is the trimmed board). GNSS: ``GPS`` (week
``GWk`` + ``GMS``, or ``Week`` + ``TimeMS`` and boot time ``T`` in old logs) with the
accuracies of ``GPA`` (HAcc/VAcc/SAcc) or ``UBX3`` (hAcc/vAcc/sAcc), else HDOP-scaled
guesses. Estimate: ``ATT`` (attitude), position from ``POS`` (the AHRS's own global
position) or the EKF's ``XKF1``/``NKF1``/``EKF1`` about ``ORGN``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from aeromap import frames, timebase
from aeromap.errors import ConfigError
from aeromap.pipeline.autopilot.log import (AttitudeSeries, AutopilotLog, GnssSeries, ImuSeries, PositionSeries,
                                            Sourced, lever_from, param)

TYPES = ["IMU", "IMU2", "IMU3", "GPS", "GPS2", "GPA", "GPA2", "UBX3", "ATT", "POS", "ORGN", "XKF1", "NKF1", "EKF1",
         "MSG", "VER"]
DATAFLASH_HEAD = b"\xa3\x95"
NO_FIX_HDOP_SD_M = 2.0  # horizontal sd per unit HDOP when the log has no accuracy (as for NMEA GGA)


def open_dataflash(path):
    from pymavlink import DFReader

    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(2)
        if head == DATAFLASH_HEAD:
            return DFReader.DFReader_binary(str(path), zero_time_base=False)
        return DFReader.DFReader_text(str(path), zero_time_base=False)
    except Exception as e:  # DFReader raises plain exceptions for files it cannot read
        raise ConfigError(f"{path}: not readable as an ArduPilot DataFlash log ({type(e).__name__}: {e})") from None


class Messages:
    """The rows of chosen message types, as columns (DFReader's multipliers applied)."""

    def __init__(self, reader, types):
        self.rows: dict = {}
        self.fmt: dict = {}
        self.text: dict = {}
        self.read_error = None
        try:
            while True:
                m = reader.recv_match(type=types)
                if m is None:
                    break
                name = m.get_type()
                if name in ("MSG", "VER"):
                    self.text.setdefault(name, []).append(m.to_dict())
                    continue
                self.rows.setdefault(name, []).append(m._elements)
                self.fmt.setdefault(name, m.fmt)
        except Exception as e:  # a damaged tail: keep what was read, say so
            self.read_error = f"{type(e).__name__}: {e}"

    def columns(self, name: str) -> dict | None:
        rows = self.rows.get(name)
        if not rows:
            return None
        fmt = self.fmt[name]
        out = {}
        for i, col in enumerate(fmt.columns):
            if fmt.format[i] in "nNZaM":
                continue
            v = np.array([r[i] for r in rows], np.float64)
            mult = fmt.msg_mults[i]
            out[col] = v * mult if mult is not None else v
        return out

    def texts(self) -> list:
        """The log's MSG texts (firmware, board, GNSS hardware ...), in order."""
        return [str(m.get("Message", "")) for m in self.text.get("MSG", [])]

    def instance(self, name: str, n: int, numbered: str) -> tuple[dict | None, str]:
        """Instance ``n`` of a type: the instance field of a new-style message, else ``<numbered><n+1>``."""
        c = self.columns(name)
        if c is not None:
            field = self.fmt[name].instance_field or ("I" if "I" in c else None)
            if field and field in c:
                sel = c[field] == n
                return ({k: v[sel] for k, v in c.items()} if sel.any() else None), f"{name}[{field}={n}]"
            if n == 0:
                return c, name
        other = f"{numbered}{n + 1}"
        return self.columns(other) if n > 0 else None, other


def boot_s(c: dict) -> np.ndarray:
    """A message's boot time (s), from TimeUS or, in old logs, TimeMS."""
    if "TimeUS" in c:
        return c["TimeUS"] * 1e-6
    if "TimeMS" in c:
        return c["TimeMS"] * 1e-3
    raise ConfigError("a message without TimeUS/TimeMS: the log is older than aeromap can place in time")


LOG_BITMASK_IMU = 1 << 7  # the IMU bit of LOG_BITMASK (Copter, Plane, Rover and Sub alike)


def _imu(msgs: Messages, n: int, params: dict, path) -> ImuSeries:
    c, name = msgs.instance("IMU", n, "IMU")
    if c is None:
        have = sorted(k for k in msgs.rows if k.startswith("IMU"))
        bitmask, _ = param(params, "LOG_BITMASK")
        why = (f"; LOG_BITMASK={int(bitmask)} leaves IMU logging (bit 7, value {LOG_BITMASK_IMU}) off"
               if bitmask is not None and not int(bitmask) & LOG_BITMASK_IMU else "")
        raise ConfigError(f"{path}: IMU instance {n} is not in the log (it has: "
                          f"{', '.join(have) or 'no IMU messages'}{why})")
    gyro = np.stack([c["GyrX"], c["GyrY"], c["GyrZ"]], 1)
    acc = np.stack([c["AccX"], c["AccY"], c["AccZ"]], 1)
    return ImuSeries(boot_s(c), gyro, acc, name, "board (ArduPilot applied AHRS_ORIENTATION)")


def gnss_series(msgs: Messages, n: int) -> GnssSeries | None:
    c, name = msgs.instance("GPS", n, "GPS")
    if c is None:
        return None
    if "GMS" in c:
        t_boot = c["TimeUS"] * 1e-6
        week, ms = c["GWk"], c["GMS"]
    else:  # old layout: TimeMS is the GPS time of week, T the boot time
        if "T" not in c:
            raise ConfigError(f"{name}: no boot time (T) beside the GPS time of week")
        t_boot = c["T"] * 1e-3
        week, ms = c["Week"], c["TimeMS"]
    t_gps = np.where(week > 0, timebase.week_tow_to_gps(week, ms * 1e-3), np.nan)
    speed, course = c["Spd"], np.radians(c["GCrs"])
    vel = np.stack([speed * np.cos(course), speed * np.sin(course), c["VZ"]], 1)
    hdop = np.where(c["HDop"] > 0, c["HDop"], np.nan)
    sd_h, sd_v = NO_FIX_HDOP_SD_M * hdop, 2 * NO_FIX_HDOP_SD_M * hdop
    sd_vel = np.full(len(t_boot), 0.5)
    acc_src = f"none in the log: {NO_FIX_HDOP_SD_M} m x HDOP horizontal, twice that vertical, 0.5 m/s velocity"
    gpa, gpa_name = msgs.instance("GPA", n, "GPA")
    if gpa is not None:
        k = _nearest(gpa["TimeUS"] * 1e-6, t_boot, 0.05)
        ok = k >= 0
        sd_h[ok], sd_v[ok], sd_vel[ok] = gpa["HAcc"][k[ok]], gpa["VAcc"][k[ok]], gpa["SAcc"][k[ok]]
        if "SMS" in gpa:  # the driver's boot time of the fix, before logging
            t_boot[ok] = gpa["SMS"][k[ok]] * 1e-3
        acc_src = f"{gpa_name} HAcc/VAcc/SAcc"
    else:
        ubx = msgs.columns("UBX3")
        if ubx is not None:
            if "Instance" in ubx:
                ubx = {k: v[ubx["Instance"] == n] for k, v in ubx.items()}
            k = _nearest(boot_s(ubx), t_boot, 0.3)
            ok = k >= 0
            sd_h[ok], sd_v[ok], sd_vel[ok] = ubx["hAcc"][k[ok]], ubx["vAcc"][k[ok]], ubx["sAcc"][k[ok]]
            acc_src = "UBX3 hAcc/vAcc/sAcc"
    status = c["Status"].astype(np.int64)
    return GnssSeries(t_boot=t_boot, t_gps=t_gps, lat_deg=c["Lat"], lon_deg=c["Lng"], h=c["Alt"], vel_ned=vel,
                      sd_h=sd_h, sd_v=sd_v, sd_vel=sd_vel, fix_type=status, satellites=c["NSats"].astype(np.int64),
                      h_ellipsoidal=False, source=name, accuracy_source=acc_src)


def _nearest(t_from: np.ndarray, t_to: np.ndarray, tol: float) -> np.ndarray:
    """Index into ``t_from`` nearest each ``t_to`` (-1 when farther than ``tol`` s)."""
    if len(t_from) == 0:
        return np.full(len(t_to), -1)
    j = np.clip(np.searchsorted(t_from, t_to), 1, max(len(t_from) - 1, 1))
    j0 = np.clip(j - 1, 0, len(t_from) - 1)
    j = np.clip(j, 0, len(t_from) - 1)
    pick = np.where(np.abs(t_from[j0] - t_to) <= np.abs(t_from[j] - t_to), j0, j)
    return np.where(np.abs(t_from[pick] - t_to) <= tol, pick, -1)


def _estimate(msgs: Messages, params: dict):
    att = pos = None
    c = msgs.columns("ATT")
    if c is not None:
        att = AttitudeSeries(boot_s(c), np.radians(np.stack([c["Roll"], c["Pitch"], c["Yaw"]], 1)), "ATT")
    ekf_type, _ = param(params, "AHRS_EKF_TYPE", default=0.0)
    order = {3: ["XKF1", "NKF1", "EKF1"], 2: ["NKF1", "XKF1", "EKF1"]}.get(int(ekf_type), ["XKF1", "NKF1", "EKF1"])
    ekf_name = next((name for name in order if msgs.columns(name) is not None), None)
    ekf = None
    if ekf_name:
        ekf, ekf_name = msgs.instance(ekf_name, 0, ekf_name)
    p = msgs.columns("POS")
    if p is not None:
        t = boot_s(p)
        llh = np.stack([np.radians(p["Lat"]), np.radians(p["Lng"]), p["Alt"]], 1)
        vel = np.full((len(t), 3), np.nan)
        if ekf is not None:
            te = boot_s(ekf)
            vel = np.stack([np.interp(t, te, ekf[k]) for k in ("VN", "VE", "VD")], 1)
        valid = (p["Lat"] != 0) | (p["Lng"] != 0)
        pos = PositionSeries(t, None, llh, vel, None, valid, "POS" + (f" (velocity {ekf_name})" if ekf else ""),
                             "global (POS Lat/Lng/Alt AMSL)")
    elif ekf is not None:
        t = boot_s(ekf)
        ned = np.stack([ekf["PN"], ekf["PE"], ekf["PD"]], 1)
        vel = np.stack([ekf["VN"], ekf["VE"], ekf["VD"]], 1)
        origin, src = None, "not in the log (no ORGN): fitted to the GNSS at import"
        o = msgs.columns("ORGN")
        if o is not None and (o["Type"] == 0).any():
            k = np.flatnonzero(o["Type"] == 0)[-1]
            origin = (float(np.radians(o["Lat"][k])), float(np.radians(o["Lng"][k])), float(o["Alt"][k]))
            src = "ORGN type 0 (EKF origin, AMSL)"
        pos = PositionSeries(t, ned, None, vel, origin, np.ones(len(t), bool), ekf_name, src)
    return att, pos


def _platform(msgs: Messages) -> Sourced:
    for text in msgs.texts():
        for key, kind in (("Copter", "multicopter"), ("Plane", "fixed_wing"), ("Rover", "ground_vehicle"),
                          ("rover", "ground_vehicle")):
            if key in text:
                return Sourced(kind, f"firmware message {text!r}")
    return Sourced("multicopter", "no firmware message naming the vehicle: multicopter assumed")


# The lag ArduPilot's u-blox driver reports when GPS_DELAY_MS is 0 (AP_GPS_UBLOX::get_lag), by the
# hardware version the driver logs at start ("u-blox 1 HW: 00190000 SW: ..."): 7, M8, F9, M9, M10.
UBLOX_LAG_S = {"00070000": 0.12, "00080000": 0.12, "00190000": 0.12, "000A0000": 0.12}
UBLOX_OTHER_LAG_S = 0.22  # u-blox 5 and 6, and a generation the driver has not identified
DEFAULT_LAG_S = 0.2


def gnss_delay(params: dict, n: int, texts=()) -> Sourced:
    """The GNSS delay the autopilot assumed for receiver ``n``: GPS_DELAY_MS when set, else the
    EKF's own delay parameter (older firmware), else the u-blox driver's lag for the hardware the
    log's start-up messages (``texts``) name, else 200 ms."""
    lag, lag_name = param(params, f"GPS{n + 1}_DELAY_MS", "GPS_DELAY_MS" if n == 0 else "GPS_DELAY_MS2")
    if lag:
        return Sourced(lag / 1e3, lag_name)
    ekf_type, _ = param(params, "AHRS_EKF_TYPE", default=0.0)
    names = {3: ("EK3_GPS_DELAY", "EK3_POS_DELAY"), 2: ("EK2_GPS_DELAY", "EK2_POS_DELAY")}.get(int(ekf_type), ())
    value, name = param(params, *names, "EK3_GPS_DELAY", "EK2_GPS_DELAY", "EK3_POS_DELAY", "EK2_POS_DELAY",
                        "EKF_POS_DELAY")
    if value is not None:
        return Sourced(value / 1e3, name)
    zero = f"{lag_name}=0 (the GPS driver's own lag)" if lag_name else "no GNSS delay parameter in the log"
    hw = next((m.group(1) for t in texts if (m := re.match(rf"u-blox {n + 1} HW:\s*(\S*)", t))), None)
    if hw is not None:  # a message without a version: a generation the driver has not identified
        lag_s = UBLOX_LAG_S.get(hw, UBLOX_OTHER_LAG_S)
        return Sourced(lag_s, f"{zero}: {lag_s * 1e3:.0f} ms, ArduPilot's u-blox lag for hardware {hw} "
                              f"(the log's 'u-blox {n + 1} HW' message)")
    return Sourced(DEFAULT_LAG_S, f"{zero}, and no u-blox hardware message: 200 ms assumed")


def read_dataflash(path, *, imu_instance: int | None = None, gnss_instance: int | None = None) -> AutopilotLog:
    path = Path(path)
    reader = open_dataflash(path)
    msgs = Messages(reader, TYPES)
    params = dict(reader.params)
    n_imu, n_gnss = imu_instance or 0, gnss_instance or 0
    imu = _imu(msgs, n_imu, params, path)
    gnss = gnss_series(msgs, n_gnss)
    if gnss is None and gnss_instance is not None:
        raise ConfigError(f"--gnss-instance {gnss_instance}: no such GPS in {path}")
    att, pos = _estimate(msgs, params)
    trim_x, nx = param(params, "AHRS_TRIM_X", default=0.0)
    trim_y, ny = param(params, "AHRS_TRIM_Y", default=0.0)
    orient, _ = param(params, "AHRS_ORIENTATION", default=0.0)
    rotation = Sourced(frames.euler_to_dcm(trim_x, trim_y, 0.0).tolist(),
                       f"AHRS_TRIM_X={trim_x:.6g} rad, AHRS_TRIM_Y={trim_y:.6g} rad"
                       f"{'' if nx and ny else ' (absent ones 0)'}; AHRS_ORIENTATION={int(orient)} already applied "
                       f"by ArduPilot to the logged IMU")
    info = {"firmware": msgs.texts()[:4]}
    log = AutopilotLog(kind="dataflash", path=path, imu=imu, gnss=gnss, attitude=att, position=pos, params=params,
                       imu_rotation=rotation, imu_lever=lever_from(params, f"INS_POS{n_imu + 1}_"),
                       antenna_lever=lever_from(params, f"GPS_POS{n_gnss + 1}_", f"GPS{n_gnss + 1}_POS_"),
                       gnss_delay_s=gnss_delay(params, n_gnss, msgs.texts()),
                       platform=_platform(msgs), info=info)
    if msgs.read_error:
        log.skipped.add("read_error_at_tail", 1)
        log.info["read_error"] = msgs.read_error
    tail = truncated_tail(reader)
    if tail:
        log.skipped.add("truncated_last_message_bytes", tail)
    return log


def truncated_tail(reader) -> int:
    """Bytes of a last message cut off by the end of the file (0 for a complete binary log),
    from DFReader's index of message offsets and the formats' lengths."""
    offsets, formats = getattr(reader, "offsets", None), getattr(reader, "formats", {})
    if not offsets:
        return 0
    last = max(((o[-1], formats[t].len) for t, o in enumerate(offsets) if o and t in formats), default=None)
    if last is None:
        return 0
    start, length = last
    return int(reader.data_len - start) if start + length > reader.data_len else 0

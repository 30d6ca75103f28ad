"""The in-memory form of an autopilot log, shared by the ULog and DataFlash readers.

Every series is on the autopilot's boot clock (``t_boot``, float64 s) as logged; the
GNSS epochs also carry their own GPS time (``t_gps``, NaN where the receiver gave none).
:func:`fit_boot_to_gps` maps the boot clock onto GPS time. The rig values read from the
log's parameters are kept with the parameter each came from (:class:`Sourced`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aeromap import frames, intervals
from aeromap.errors import ConfigError
from aeromap.formats.skips import SkipCounts
from aeromap.robust import robust_sd


@dataclass
class Sourced:
    """A value and where it came from (a parameter name, a message, or a stated assumption)."""

    value: object
    source: str


@dataclass
class ImuSeries:
    t_boot: np.ndarray  # s
    gyro: np.ndarray  # (n, 3) rad/s, logged axes
    accel: np.ndarray  # (n, 3) m/s² specific force, logged axes
    source: str  # topic or message type (and instance)
    axes: str  # what frame the logged axes are in


@dataclass
class GnssSeries:
    t_boot: np.ndarray  # s, when the autopilot received the epoch
    t_gps: np.ndarray  # s, the receiver's own epoch time (NaN when none)
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    h: np.ndarray  # m; ellipsoidal when ``h_ellipsoidal`` else above mean sea level
    vel_ned: np.ndarray  # (n, 3) m/s, NaN when not reported
    sd_h: np.ndarray  # m, 1-sigma per horizontal axis
    sd_v: np.ndarray  # m
    sd_vel: np.ndarray  # m/s per axis
    fix_type: np.ndarray  # 0 none, 2 2D, 3 3D, 4 DGPS/SBAS, 5 RTK float, 6 RTK fixed
    satellites: np.ndarray
    h_ellipsoidal: bool
    source: str
    accuracy_source: str


@dataclass
class AttitudeSeries:
    t_boot: np.ndarray
    rpy: np.ndarray  # (n, 3) rad, vehicle body (FRD) to NED, ZYX
    source: str


@dataclass
class PositionSeries:
    """The autopilot's position estimate: geodetic, or NED about an origin."""

    t_boot: np.ndarray
    pos_ned: np.ndarray | None  # (n, 3) m about ``origin`` (None when geodetic is given)
    llh: np.ndarray | None  # (n, 3) lat, lon (rad), h (m, same datum as the GNSS h)
    vel_ned: np.ndarray  # (n, 3) m/s
    origin: tuple | None  # (lat rad, lon rad, h m) of ``pos_ned``; None: not in the log
    valid: np.ndarray  # bool
    source: str
    origin_source: str


@dataclass
class ResetEvent:
    t_boot: float
    kind: str  # "yaw", "attitude", "position", "crash"
    source: str
    size: float | None = None  # rad or m when known


@dataclass
class AutopilotLog:
    kind: str  # "ulog" | "dataflash"
    path: Path
    imu: ImuSeries
    gnss: GnssSeries | None
    attitude: AttitudeSeries | None
    position: PositionSeries | None
    params: dict
    imu_rotation: Sourced  # 3x3 logged IMU axes -> vehicle body
    imu_lever: Sourced  # IMU position in the body frame (m)
    antenna_lever: Sourced
    gnss_delay_s: Sourced
    platform: Sourced  # aeromap rig.platform kind
    resets: list = field(default_factory=list)  # ResetEvent logged by the autopilot
    info: dict = field(default_factory=dict)  # firmware, hardware, vehicle
    dropouts: dict = field(default_factory=dict)
    skipped: SkipCounts = field(default_factory=SkipCounts)


# Board rotations: the enumeration PX4 (SENS_BOARD_ROT) and ArduPilot (AHRS_ORIENTATION)
# share, as (roll, pitch, yaw) in degrees; the rotation maps sensor axes to body axes.
BOARD_ROTATIONS_DEG = {
    0: (0, 0, 0), 1: (0, 0, 45), 2: (0, 0, 90), 3: (0, 0, 135), 4: (0, 0, 180), 5: (0, 0, 225),
    6: (0, 0, 270), 7: (0, 0, 315), 8: (180, 0, 0), 9: (180, 0, 45), 10: (180, 0, 90),
    11: (180, 0, 135), 12: (0, 180, 0), 13: (180, 0, 225), 14: (180, 0, 270), 15: (180, 0, 315),
    16: (90, 0, 0), 17: (90, 0, 45), 18: (90, 0, 90), 19: (90, 0, 135), 20: (270, 0, 0),
    21: (270, 0, 45), 22: (270, 0, 90), 23: (270, 0, 135), 24: (0, 90, 0), 25: (0, 270, 0),
    26: (0, 180, 90), 27: (0, 180, 270), 28: (90, 90, 0), 29: (180, 90, 0), 30: (270, 90, 0),
    31: (90, 180, 0), 32: (270, 180, 0), 33: (90, 270, 0), 34: (180, 270, 0), 35: (270, 270, 0),
    36: (90, 180, 90), 37: (90, 0, 270), 38: (90, 68, 293), 39: (0, 315, 0), 40: (90, 315, 0),
}


def board_rotation(code, where: str) -> np.ndarray:
    """Sensor -> body rotation of a board-rotation code (``where`` names the parameter)."""
    key = int(round(float(code)))
    if key not in BOARD_ROTATIONS_DEG:
        raise ConfigError(f"{where} = {code}: not a known board rotation (known: 0-40)")
    return frames.euler_to_dcm(*np.radians(BOARD_ROTATIONS_DEG[key]))


def param(params: dict, *names, default=None):
    """(value, name) of the first parameter of ``names`` the log has, else (default, None)."""
    for name in names:
        if name in params and params[name] is not None:
            return float(params[name]), name
    return default, None


def lever_from(params: dict, *prefixes: str) -> Sourced:
    """A body-frame lever arm from the first ``<prefix>X/Y/Z`` parameters the log has (else zero)."""
    for prefix in prefixes:
        names = [f"{prefix}{axis}" for axis in "XYZ"]
        if all(n in params for n in names):
            return Sourced([float(params[n]) for n in names], "/".join(names))
    return Sourced([0.0, 0.0, 0.0], f"not in the log ({' or '.join(p + 'X/Y/Z' for p in prefixes)}): zero")


@dataclass
class ClockFit:
    """``t_gps = offset + (1 + drift) · (t_boot - t_ref)``, fitted on GNSS epochs; ``drift_sd``
    (s/s) is the fitted drift's standard deviation (None: too few epochs or too short a span to
    fit one, the drift taken as 0 and not known)."""

    t_ref: float
    offset: float
    drift: float
    epochs: int
    rejected: int
    residual_rms_s: float
    residual_max_s: float
    drift_sd: float | None = None

    def to_gps(self, t_boot) -> np.ndarray:
        return self.offset + (1.0 + self.drift) * (np.asarray(t_boot, np.float64) - self.t_ref)

    def to_dict(self) -> dict:
        return {"epochs": self.epochs, "rejected": self.rejected, "drift_ppm": self.drift * 1e6,
                "drift_sd_ppm": None if self.drift_sd is None else self.drift_sd * 1e6,
                "residual_rms_ms": self.residual_rms_s * 1e3, "residual_max_ms": self.residual_max_s * 1e3}


def fit_boot_to_gps(gnss: GnssSeries | None, delay_s: float, path) -> ClockFit:
    """Boot clock -> GPS time from the epochs' own GPS times and their receive times less the
    GNSS delay (the autopilot's own model of when the fix was measured). A straight line,
    fitted by least squares with epochs more than 5 robust sigmas (at least 20 ms) off
    rejected, twice; a single epoch gives the offset alone. The drift's sd is the least-squares
    slope's (the residuals' sd over the spread of the epochs' times)."""
    has_time = None if gnss is None else np.isfinite(gnss.t_gps) & np.isfinite(gnss.t_boot)
    if gnss is None or not has_time.any():
        what = "no GNSS messages" if gnss is None else f"{len(gnss.t_gps)} GNSS messages, none with a GPS time"
        raise ConfigError(f"{path}: no GNSS time in the log ({what}); the IMU cannot be placed on GPS time "
                          f"without at least one epoch that carries the receiver's time")
    tb = gnss.t_boot[has_time] - delay_s
    tg = gnss.t_gps[has_time]
    t_ref = float(np.median(tb))
    keep = np.ones(len(tb), bool)
    offset, drift = float(np.median(tg - tb) + t_ref), 0.0
    for _ in range(3):
        x, y = tb[keep] - t_ref, tg[keep]
        if keep.sum() >= 10 and np.ptp(x) > 10.0:
            A = np.stack([np.ones(len(x)), x], 1)
            (offset, slope), *_ = np.linalg.lstsq(A, y, rcond=None)
            drift = float(slope - 1.0)
        else:
            offset, drift = float(np.median(y - x)), 0.0
        res = tg - (offset + (1 + drift) * (tb - t_ref))
        sigma = robust_sd(res[keep])
        keep = np.abs(res) <= max(5 * sigma, 0.02)
        if not keep.any():
            keep = np.abs(res) <= np.abs(res).min() + 1e-9
    res = (tg - (offset + (1 + drift) * (tb - t_ref)))[keep]
    x = tb[keep]
    fitted = keep.sum() >= 10 and np.ptp(x) > 10.0
    drift_sd = float(np.sqrt(np.sum(res ** 2) / (len(x) - 2) / np.sum((x - x.mean()) ** 2))) if fitted else None
    return ClockFit(t_ref, float(offset), drift, int(keep.sum()), int((~keep).sum()),
                    float(np.sqrt(np.mean(res ** 2))), float(np.abs(res).max()), drift_sd)


def series_rate(t) -> float | None:
    """Median sample rate (Hz) of a time column."""
    t = np.asarray(t, np.float64)
    if len(t) < 2:
        return None
    dt = np.median(np.diff(t))
    return float(1.0 / dt) if dt > 0 else None


def series_gaps(t, t0: float) -> dict:
    """A series' gaps: the steps over twice its median step (as ``aeromap inspect`` counts a
    table's), in the schema of a ULog's dropouts: how many, their total and the longest (s, the
    whole step), and where the longest starts (s after ``t0``)."""
    dt, is_gap, _ = intervals.gap_steps(t)
    gap = np.flatnonzero(is_gap)
    if len(gap) == 0:
        return {"count": 0, "total_s": 0.0, "max_s": 0.0}
    k = gap[np.argmax(dt[gap])]
    return {"count": int(len(gap)), "total_s": float(dt[gap].sum()), "max_s": float(dt[k]),
            "max_at_s": float(t[k] - t0)}


PLATFORM_BY_MAV_TYPE = {1: "fixed_wing", 2: "multicopter", 3: "multicopter", 4: "multicopter",
                        10: "ground_vehicle", 11: "ground_vehicle", 13: "multicopter", 14: "multicopter",
                        15: "multicopter", 16: "fixed_wing", 19: "multicopter", 20: "multicopter",
                        21: "multicopter", 22: "multicopter", 23: "multicopter", 24: "multicopter",
                        25: "multicopter", 29: "multicopter"}
MAV_TYPE_NAMES = {1: "fixed wing", 2: "quadrotor", 3: "coaxial", 4: "helicopter", 10: "ground rover",
                  11: "surface boat", 13: "hexarotor", 14: "octorotor", 15: "tricopter", 16: "flapping wing",
                  19: "VTOL tailsitter (duo)", 20: "VTOL tailsitter (quad)", 21: "VTOL tiltrotor",
                  22: "VTOL fixed rotor", 23: "VTOL tailsitter", 24: "VTOL tiltwing", 25: "VTOL", 29: "dodecarotor"}

"""Initial alignment and motion detection for the INS: pure functions on arrays.

Roll and pitch come from the mean specific force at the start (gravity at rest), the
gyro bias from the mean rate when the start is stationary, heading from the IMU's own
filter, from the GNSS course once moving (the gyro-integrated heading change since the
start removes the vehicle's turns; the most common offset over many moving epochs is
taken, so epochs driven in reverse, 180° off, do not count), or as given.
"""

from __future__ import annotations

import numpy as np

from aeromap import frames
from aeromap.nav.strapdown import OMEGA_IE


def moving_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Centered moving mean over ``window`` samples, per column (edges use the nearest full window)."""
    x = np.asarray(x, np.float64)
    n = len(x)
    window = max(1, min(window, n))
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, 0)])
    lo = np.clip(np.arange(n) - window // 2, 0, n - window)
    return (c[lo + window] - c[lo]) / window


def rolling_std(x: np.ndarray, window: int) -> np.ndarray:
    """Centered moving standard deviation over ``window`` samples, per column."""
    x = np.asarray(x, np.float64)
    window = max(2, min(window, len(x)))
    mean = moving_mean(x, window)
    return np.sqrt(np.maximum(moving_mean(x * x, window) - mean ** 2, 0.0))


def detect_stationary(t, gyro, accel, *, window_s: float = 1.0, lowpass_s: float = 0.5,
                      gyro_sd_max: float = np.radians(0.15), accel_sd_max: float = 0.02,
                      gnss_t=None, gnss_speed=None, speed_max: float = 0.1) -> np.ndarray:
    """Per IMU sample: at rest.

    The gyro and accelerometer are first averaged over ``lowpass_s`` (an idling engine
    shakes a parked car by degrees per second at tens of Hz); at rest the averaged signals
    vary by less than the thresholds over ``window_s``. Where a GNSS speed is known within
    half a second it must also be below ``speed_max``.
    """
    rate = 1.0 / np.median(np.diff(t[: min(len(t), 2000)]))
    lp, w = max(1, int(round(lowpass_s * rate))), max(2, int(round(window_s * rate)))
    still = (rolling_std(moving_mean(gyro, lp), w).max(1) < gyro_sd_max) & \
            (rolling_std(moving_mean(accel, lp), w).max(1) < accel_sd_max)
    if gnss_t is not None and gnss_speed is not None and len(gnss_t):
        k = np.clip(np.searchsorted(gnss_t, t), 1, len(gnss_t) - 1)
        k = np.where(np.abs(gnss_t[k - 1] - t) < np.abs(gnss_t[k] - t), k - 1, k)
        near = np.abs(gnss_t[k] - t) < 0.5
        still &= ~near | (gnss_speed[k] < speed_max)
    return still


def level(accel_mean) -> tuple[float, float]:
    """(roll, pitch) rad from a mean specific force (body FRD) at rest: f = Cᵀ (0, 0, −g)."""
    fx, fy, fz = accel_mean
    return float(np.arctan2(-fy, -fz)), float(np.arctan2(fx, np.hypot(fy, fz)))


def earth_rate_body(lat: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    C = frames.euler_to_dcm(roll, pitch, yaw)
    return C.T @ np.array([OMEGA_IE * np.cos(lat), 0.0, -OMEGA_IE * np.sin(lat)])


def heading_from_course(t_imu, gyro, roll: float, pitch: float, gyro_bias, t_gnss, vel_ned, *,
                        min_speed: float = 3.0, span_s: float = 120.0) -> tuple[float, int]:
    """Heading (rad) at ``t_imu[0]`` from the GNSS course over the first ``span_s`` of motion.

    Returns (yaw, epochs used); raises ValueError when the vehicle never moves fast enough.
    """
    speed = np.hypot(vel_ned[:, 0], vel_ned[:, 1])
    moving = np.flatnonzero((speed > min_speed) & (t_gnss >= t_imu[0]) & (t_gnss <= t_imu[-1]))
    if len(moving) == 0:
        raise ValueError(f"the GNSS speed never exceeds {min_speed} m/s: no heading from the course")
    moving = moving[t_gnss[moving] <= t_gnss[moving[0]] + span_s]
    C_level = frames.euler_to_dcm(roll, pitch, 0.0)
    yaw_rate = (np.asarray(gyro) - gyro_bias) @ C_level.T[:, 2]
    dyaw = np.concatenate([[0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) * np.diff(t_imu))])
    turned = np.interp(t_gnss[moving], t_imu, dyaw)
    course = np.arctan2(vel_ned[moving, 1], vel_ned[moving, 0])
    offsets = frames.wrap_angle(course - turned)
    bins = np.linspace(-np.pi, np.pi, 181)
    hist, _ = np.histogram(offsets, bins)
    hist = hist + np.roll(hist, 1) + np.roll(hist, -1)
    centre = 0.5 * (bins[np.argmax(hist)] + bins[np.argmax(hist) + 1])
    near = np.abs(frames.wrap_angle(offsets - centre)) < np.radians(10)
    yaw = centre + np.arctan2(np.mean(np.sin(offsets[near] - centre)), np.mean(np.cos(offsets[near] - centre)))
    return float(frames.wrap_angle(yaw)), int(near.sum())


def circular_mean(a) -> float:
    a = np.asarray(a, np.float64)
    return float(np.arctan2(np.mean(np.sin(a)), np.mean(np.cos(a))))

"""The autopilot's estimate jumps: resets of its attitude and yaw, and a crash at the end.

An attitude estimate that follows its gyros changes between two samples by the rotation
the gyros measured. What it changes by beyond that is a reset: with the predicted
attitude ``C_pred = C[k-1] · exp(∫ω dt)`` the reset is ``R = C[k] · C_predᵀ``, a rotation
in the navigation frame whose component about the vertical is a yaw reset and whose
horizontal part is a tilt (attitude) reset. A step counts when it exceeds both a floor
(1 deg yaw, 3 deg tilt) and 10 robust sigmas of all steps, so filter corrections that
are part of normal operation do not. Intervals with a gap in the IMU or the attitude
(over 0.5 s) are not judged.

A crash ends the usable flight: the autopilot's own crash flags, a tilt reset once the
vehicle has moved, or coming to rest tipped over (over 60 deg for 1 s) after moving.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aeromap import frames
from aeromap.robust import robust_sd

YAW_FLOOR_RAD = np.radians(1.0)
TILT_FLOOR_RAD = np.radians(3.0)
ROBUST_SIGMAS = 10.0
MAX_GAP_S = 0.5
TIPPED_RAD = np.radians(60.0)


@dataclass
class Step:
    t: float  # time of the sample after the step (same clock as the inputs)
    yaw: float  # rad, about the vertical
    tilt: float  # rad, horizontal part


def gyro_integral(t_imu: np.ndarray, gyro: np.ndarray, t: np.ndarray) -> np.ndarray:
    """∫ω dt (trapezoid, body axes) from the first IMU sample to each time ``t``."""
    cum = np.zeros((len(t_imu), 3))
    if len(t_imu) > 1:
        cum[1:] = np.cumsum(0.5 * (gyro[1:] + gyro[:-1]) * np.diff(t_imu)[:, None], axis=0)
    return np.stack([np.interp(t, t_imu, cum[:, k]) for k in range(3)], 1)


def unexplained_steps(t_att, rpy, t_imu, gyro, C_imu_to_body=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per attitude interval k-1 -> k: (yaw step, tilt step, judged) in rad."""
    t_att = np.asarray(t_att, np.float64)
    n = len(t_att)
    if n < 3 or len(t_imu) < 3:
        return np.zeros(max(n - 1, 0)), np.zeros(max(n - 1, 0)), np.zeros(max(n - 1, 0), bool)
    w = gyro if C_imu_to_body is None else gyro @ np.asarray(C_imu_to_body).T
    integral = gyro_integral(t_imu, w, t_att)
    dphi = np.diff(integral, axis=0)
    C = frames.euler_to_dcm(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    C_pred = C[:-1] @ frames.quat_to_dcm(frames.rotvec_to_quat(dphi))
    R = C[1:] @ np.swapaxes(C_pred, 1, 2)
    q = frames.dcm_to_quat(R)
    angle = 2 * np.arctan2(np.linalg.norm(q[:, 1:], axis=1), q[:, 0])
    axis = q[:, 1:] / np.maximum(np.linalg.norm(q[:, 1:], axis=1, keepdims=True), 1e-12)
    rv = axis * angle[:, None]  # NED rotation vector of the reset
    imu_gap = np.diff(np.searchsorted(t_imu, t_att)) == 0
    dt_imu_max = _max_gap_between(t_imu, t_att)
    judged = (np.diff(t_att) <= MAX_GAP_S) & (dt_imu_max <= MAX_GAP_S) & ~imu_gap
    judged &= (t_att[1:] >= t_imu[0]) & (t_att[:-1] <= t_imu[-1])
    return rv[:, 2], np.hypot(rv[:, 0], rv[:, 1]), judged


def _max_gap_between(t_imu: np.ndarray, t_att: np.ndarray) -> np.ndarray:
    """Largest IMU sample gap inside each attitude interval (s)."""
    gaps = np.diff(t_imu)
    i = np.clip(np.searchsorted(t_imu, t_att), 1, len(t_imu) - 1)
    out = np.zeros(len(t_att) - 1)
    big = np.flatnonzero(gaps > MAX_GAP_S)
    for g in big:  # few gaps: a loop over them, not over samples
        inside = (i[:-1] - 1 <= g) & (i[1:] >= g)
        out[inside] = np.maximum(out[inside], gaps[g])
    return out


def steps(t_att, rpy, t_imu, gyro, C_imu_to_body=None) -> list[Step]:
    """The reset steps of an attitude series against the gyros."""
    yaw, tilt, judged = unexplained_steps(t_att, rpy, t_imu, gyro, C_imu_to_body)
    if not judged.any():
        return []
    out = []
    for values, floor in ((np.abs(yaw), YAW_FLOOR_RAD), (tilt, TILT_FLOOR_RAD)):
        v = values[judged]
        sigma = robust_sd(v)
        limit = max(floor, ROBUST_SIGMAS * sigma + np.median(v))
        for k in np.flatnonzero(judged & (values > limit)):
            out.append(Step(float(t_att[k + 1]), float(yaw[k]), float(tilt[k])))
    unique = {s.t: s for s in out}
    return [unique[t] for t in sorted(unique)]


def moving_since(t_gnss, vel_ned, h, sd_v=None, sd_vel=None, speed_mps: float = 1.0,
                 climb_m: float = 2.0) -> float | None:
    """First time the vehicle moves: GNSS speed over ``speed_mps`` or height ``climb_m`` away from
    its start, each also beyond 3 sigma of the epochs' own reported sds (``sd_v`` of the height,
    ``sd_vel`` per velocity axis, m and m/s), so a stationary receiver with a poor fix does not move."""
    t_gnss = np.asarray(t_gnss, np.float64)
    if len(t_gnss) == 0:
        return None
    n = len(t_gnss)
    sd_v = np.zeros(n) if sd_v is None else np.nan_to_num(np.asarray(sd_v, np.float64))
    sd_vel = np.zeros(n) if sd_vel is None else np.nan_to_num(np.asarray(sd_vel, np.float64))
    speed = np.linalg.norm(np.nan_to_num(vel_ned), axis=1)
    climb = np.abs(h - h[0])
    moved = (speed > np.maximum(speed_mps, 3 * np.sqrt(2) * sd_vel)) | \
            (climb > np.maximum(climb_m, 3 * np.hypot(sd_v, sd_v[0])))
    return float(t_gnss[np.argmax(moved)]) if moved.any() else None


def tipped_at_rest(t_imu, gyro, accel, since: float, rest_s: float = 1.0) -> float | None:
    """First time after ``since`` the IMU rests (|ω| < 0.2 rad/s, |f| within 1 m/s² of g)
    for ``rest_s`` with its body z axis over 60 deg from the vertical."""
    g = np.linalg.norm(accel, axis=1)
    tilt = np.arccos(np.clip(-accel[:, 2] / np.maximum(g, 1e-9), -1, 1))
    bad = (np.linalg.norm(gyro, axis=1) < 0.2) & (np.abs(g - 9.81) < 1.0) & (tilt > TIPPED_RAD) & (t_imu >= since)
    if not bad.any():
        return None
    edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    for a, b in zip(starts, ends):
        if t_imu[b] - t_imu[a] >= rest_s:
            return float(t_imu[a])
    return None

"""Virtual IMU and GNSS sampling a :class:`~aeromap.sim.flight.FlightTruth` (seeded noise and faults)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aeromap import frames
from aeromap.frames import OMEGA_EARTH
from aeromap.rig import GnssConfig, ImuConfig
from aeromap.sim.flight import FlightTruth


def sample_indices(truth: FlightTruth, rate_hz: float) -> np.ndarray:
    step = int(round(1.0 / (rate_hz * truth.dt)))
    if step < 1 or abs(step * truth.dt * rate_hz - 1) > 1e-6:
        raise ValueError(f"{rate_hz} Hz is not a whole divisor of the simulation rate {1 / truth.dt:g} Hz")
    return np.arange(0, len(truth.t), step)


def body_truth(truth: FlightTruth, idx: np.ndarray) -> dict:
    """Truth at sample indices: position/velocity NED, attitude, rates, accelerations."""
    s = truth.state[idx]
    q = s[:, 6:10]
    C = frames.quat_to_dcm(q)
    roll, pitch, yaw = frames.dcm_to_euler(C)
    vel_ned = np.einsum("nij,nj->ni", C, s[:, 3:6])
    return {"t": truth.t[idx], "pos_ned": s[:, 0:3], "vel_ned": vel_ned, "quat": q, "C_body_to_ned": C,
            "roll": roll, "pitch": pitch, "yaw": yaw, "omega_body": s[:, 10:13],
            "f_body": truth.specific_force_body[idx], "alpha_body": truth.angular_accel_body[idx]}


@dataclass
class ImuSamples:
    t: np.ndarray  # s from the flight start
    gyro: np.ndarray  # (n, 3) rad/s, sensor frame
    accel: np.ndarray  # (n, 3) m/s² specific force, sensor frame
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    euler: np.ndarray  # (n, 3) roll pitch yaw of the body from the IMU's own filter (rad)
    euler_sd: float


def imu(truth: FlightTruth, cfg: ImuConfig, rng: np.random.Generator, lat_rad: float | None = None) -> ImuSamples:
    """Gyro rate and specific force at the IMU's lever arm, in its axes, with bias and noise.

    f_imu = R^T (f_b + α × r + ω × (ω × r)), ω_imu = R^T ω, R = IMU-to-body rotation.
    With ``lat_rad`` the simulated NED frame is the local level of a rotating Earth: the
    gyro also senses Earth rotation, ω_b += C^T ω_ie, and the accelerometer the Coriolis
    term, f_b += C^T (2 ω_ie × v) (transport rate is negligible over a survey site).
    """
    idx = sample_indices(truth, cfg.rate_hz)
    b = body_truth(truth, idx)
    n = len(idx)
    dt = 1.0 / cfg.rate_hz
    r = np.asarray(cfg.mounting.lever_arm_m)
    R = cfg.mounting.C_sensor_to_body
    w, a = b["omega_body"], b["alpha_body"]
    f_at_imu = b["f_body"] + np.cross(a, r) + np.cross(w, np.cross(w, r))
    if lat_rad is not None:
        w_ie = OMEGA_EARTH * np.array([np.cos(lat_rad), 0.0, -np.sin(lat_rad)])
        Ct = np.swapaxes(b["C_body_to_ned"], 1, 2)
        w = w + Ct @ w_ie
        f_at_imu = f_at_imu + np.einsum("nij,nj->ni", Ct, np.cross(2.0 * w_ie, b["vel_ned"]))
    gyro_bias = rng.normal(0, cfg.gyro_bias_sd, 3) + np.cumsum(rng.normal(0, cfg.gyro_bias_walk * np.sqrt(dt), (n, 3)), 0)
    accel_bias = rng.normal(0, cfg.accel_bias_sd, 3) + np.cumsum(rng.normal(0, cfg.accel_bias_walk * np.sqrt(dt), (n, 3)), 0)
    gyro = w @ R + gyro_bias + rng.normal(0, cfg.gyro_noise_sd, (n, 3))
    accel = f_at_imu @ R + accel_bias + rng.normal(0, cfg.accel_noise_sd, (n, 3))
    euler = np.stack([b["roll"], b["pitch"], b["yaw"]], 1) + rng.normal(0, cfg.euler_noise_sd, (n, 3))
    euler[:, 2] = frames.wrap_angle(euler[:, 2] + np.radians(cfg.heading_offset_deg))
    return ImuSamples(b["t"], gyro, accel, gyro_bias, accel_bias, euler, cfg.euler_noise_sd)


@dataclass
class GnssSamples:
    t: np.ndarray  # time the solution is stamped with (s from start)
    antenna_ned: np.ndarray  # (n, 3) measured antenna position
    true_antenna_ned: np.ndarray
    sd_ned: np.ndarray  # (n, 3) reported 1-sigma
    fixed: np.ndarray  # bool: RTK fixed (else float)
    outlier: np.ndarray  # bool: a gross error was injected
    vel_ned: np.ndarray  # (n, 3) measured velocity


def gnss(truth: FlightTruth, cfg: GnssConfig, rng: np.random.Generator) -> GnssSamples:
    """Antenna positions with noise, fixed/float segments (with their offsets), outliers, outages."""
    idx = sample_indices(truth, cfg.rate_hz)
    b = body_truth(truth, idx)
    n = len(idx)
    lever = np.asarray(cfg.antenna.lever_arm_m)
    true_ant = b["pos_ned"] + np.einsum("nij,j->ni", b["C_body_to_ned"], lever)
    vel_ant = b["vel_ned"] + np.einsum("nij,nj->ni", b["C_body_to_ned"], np.cross(b["omega_body"], lever))
    sd_fixed = np.asarray(cfg.noise_sd_m, np.float64)
    fixed = np.ones(n, bool)
    offset = np.zeros((n, 3))
    if cfg.float_rate_per_min > 0:
        # float segments: Poisson starts, exponential lengths, one position offset each
        duration = n / cfg.rate_hz
        k = rng.poisson(cfg.float_rate_per_min * duration / 60.0)
        starts = np.sort(rng.uniform(0, duration, k))
        ends = starts + rng.exponential(cfg.float_mean_s, k)
        i0 = np.searchsorted(b["t"] - b["t"][0], starts)
        i1 = np.searchsorted(b["t"] - b["t"][0], ends)
        depth = np.zeros(n + 1, np.int64)
        np.add.at(depth, i0, 1)
        np.add.at(depth, i1, -1)
        fixed = np.cumsum(depth[:-1]) == 0
        segment = np.searchsorted(starts, b["t"] - b["t"][0], side="right") - 1  # latest start
        jumps = rng.normal(0, cfg.float_jump_sd_m, (max(k, 1), 3))
        offset = np.where(fixed[:, None], 0.0, jumps[np.clip(segment, 0, None)])
    sd = np.where(fixed[:, None], sd_fixed, sd_fixed * cfg.float_noise_factor)
    meas = true_ant + offset + rng.normal(size=(n, 3)) * sd
    outlier = rng.random(n) < cfg.outlier_rate
    if outlier.any():
        direction = rng.normal(size=(int(outlier.sum()), 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        meas[outlier] += direction * cfg.outlier_sigma * sd[outlier]
    keep = np.ones(n, bool)
    for start, end in cfg.outages:
        keep &= ~((b["t"] >= start) & (b["t"] < end))
    vel = vel_ant + rng.normal(0, 0.05, (n, 3))
    t = b["t"] + cfg.latency_s
    return GnssSamples(t[keep], meas[keep], true_ant[keep], sd[keep], fixed[keep], outlier[keep], vel[keep])

"""The INS filter's one configuration: built from the rig, then overridden by name.

:func:`build_config` is the only way options reach the filter: the rig gives the noise
(per-sample sds at the IMU rate, turned into densities), the lever arms, the GNSS noise
floor and the platform; the platform kind sets the default constraints; named overrides
(CLI flags, processing configuration) replace any field, and an unknown name is refused
with the list of known ones. :meth:`InsConfig.kernel` packs what the compiled kernels
read into one named tuple.

Platform profiles (``[rig.platform] kind``):

==============  =====================================  ===============================
kind            zero-velocity updates                  non-holonomic constraint
==============  =====================================  ===============================
multicopter     wherever the data show it at rest      no (it moves sideways)
ground_vehicle  wherever the data show it at rest      yes (wheels: no lateral, no vertical)
handheld        wherever the data show it at rest      no
fixed_wing      wherever the data show it at rest      no (it crabs in wind)
==============  =====================================  ===============================

No kind assumes that the platform points where it moves: the heading comes from the
alignment (:mod:`aeromap.nav.align`). A rig without a kind is treated as a multicopter
(the platform aeromap was designed for), and the configuration says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import NamedTuple

import numpy as np

from aeromap.errors import ConfigError
from aeromap.rig import PLATFORM_KINDS, Rig

DEFAULT_PLATFORM = "multicopter"
PLATFORM_NHC = {"multicopter": False, "ground_vehicle": True, "handheld": False, "fixed_wing": False}
HEADING_MODES = ("auto", "imu", "align", "gnss")
ATTITUDE_MODES = ("auto", "off", "tilt", "full")
NOISE_MODES = ("auto", "rig")
GNSS_ERROR_MODELS = ("auto", "white")


@dataclass(frozen=True)
class InsConfig:
    """Everything the INS needs besides the data. SI units; densities per √Hz."""

    # IMU noise: densities, one value or one per body axis
    gyro_arw: object = 4.2e-4  # rad/s/√Hz (angle random walk)
    accel_vrw: object = 4.2e-4  # m/s²/√Hz (velocity random walk)
    gyro_bias_walk: float = 1e-5  # rad/s/√s
    accel_bias_walk: float = 1e-4  # m/s²/√s
    noise: str = "auto"  # auto: the flight's in-motion noise when larger than the rig's; rig: the rig's as given
    # initial uncertainty
    gyro_bias_sd0: float = 1e-3  # rad/s
    accel_bias_sd0: float = 0.05  # m/s²
    pos_sd0: float = 0.5  # m
    vel_sd0: float = 0.3  # m/s
    tilt_sd0: float = float(np.radians(2.0))
    yaw_sd0: float = float(np.radians(5.0))
    # time offset between the IMU and the GNSS (GNSS time of an IMU sample = t_imu + τ)
    time_offset: object = "auto"  # auto (estimated as a filter state) | off (0) | seconds (fixed)
    time_offset_sd0_s: float = 0.3
    time_drift_sd0: float = 1e-3  # s/s: how far the IMU's clock rate may be off (estimated with the offset)
    gnss_velocity_lag: object = "auto"  # s the GNSS velocity lags its position's time tag: auto (from the GNSS) | s
    # heading at the start
    heading: str = "auto"  # auto | imu | align | gnss | degrees (as text)
    # schedule and robustness
    node_interval_s: float = 0.05
    gate_chi2: float = 17.73  # chi-square, 3 dof, p = 0.9995
    reset_after_s: float = 1.0
    quality_sd_factor: dict = field(default_factory=lambda: {1: 1.0, 2: 1.5, 3: 2.0, 4: 2.0, 5: 3.0, 6: 1.0})
    min_gnss_sd_m: float = 0.005
    gnss_floor_sd_m: tuple = (0.0, 0.0, 0.0)  # the rig's GNSS noise: no epoch is trusted more (N, E, D)
    not_fixed_correlation_s: float = 5.0  # float/DGNSS/single errors not modelled: correlation time for the update weight
    gnss_error_model: str = "auto"  # auto: white + Gauss-Markov where the data show a correlated part | white
    gnss_velocity: bool = True  # use the solution's velocities (with their sd) when it has them
    # constraints (None: the platform's default)
    platform: str = DEFAULT_PLATFORM
    platform_declared: bool = False
    zupt: bool | None = None
    zupt_vel_sd: float = 0.02  # m/s
    zaru_rate_sd: float = 2e-4  # rad/s of the interval's mean rate
    nhc: bool | None = None
    nhc_vel_sd: float = 0.1  # m/s
    nhc_lever_sd_m: float = 2.0  # how far the wheels' reference point may be from the IMU
    nhc_rate_hz: float = 10.0  # the constraint's errors (slip, lever arm) are correlated: apply it sparingly
    # the IMU's own attitude output
    attitude: str = "auto"  # auto: full when its yaw agrees with the data, tilt when not | off | tilt | full
    attitude_rate_hz: float = 20.0
    attitude_sd_factor: float = 1.0  # inflation of the IMU filter's reported sd
    # geometry (body frame, m)
    lever_gnss_body: tuple = (0.0, 0.0, 0.0)  # antenna minus IMU
    lever_imu_body: tuple = (0.0, 0.0, 0.0)  # IMU from the body origin

    @property
    def use_zupt(self) -> bool:
        return True if self.zupt is None else bool(self.zupt)

    @property
    def use_nhc(self) -> bool:
        return PLATFORM_NHC[self.platform] if self.nhc is None else bool(self.nhc)

    def constraints(self) -> dict:
        """Which constraints the filter applies, and why."""
        source = f"platform {self.platform}" + ("" if self.platform_declared else " (the rig declares none)")
        return {
            "zupt": {"used": self.use_zupt,
                     "why": ("zero velocity and zero angular rate wherever the data show rest: " + source)
                     if self.zupt is None else "set by the caller"},
            "nhc": {"used": self.use_nhc,
                    "why": (f"{'no lateral or vertical velocity of a wheeled vehicle' if self.use_nhc else 'not a wheeled vehicle'}: "
                            + source) if self.nhc is None else "set by the caller"},
            "course_is_heading": {"used": self.heading == "gnss",
                                  "why": "asked for (--heading gnss)" if self.heading == "gnss" else
                                  "no platform kind implies it: the heading comes from the data"},
        }

    def time_offset_mode(self) -> tuple[bool, float]:
        """(estimated, initial or fixed value in s)."""
        if self.time_offset == "auto":
            return True, 0.0
        if self.time_offset == "off":
            return False, 0.0
        return False, float(self.time_offset)

    def kernel(self, attitude_rows: int, attitude_sd: float, velocity_lag: float = 0.0) -> "KernelConfig":
        """The compiled kernels' view: variances, intervals and switches. The pseudo-measurements
        (rest: 6 dof, non-holonomic: 2 dof) are gated at the probability of the GNSS gate (3 dof)."""
        from scipy.special import gammainc, gammaincinv

        p = gammainc(1.5, self.gate_chi2 / 2.0)  # chi-square cdf, 3 dof, and its inverses below

        def gate(dof):
            return float(2.0 * gammaincinv(dof / 2.0, p))

        return KernelConfig(
            node_dt=self.node_interval_s,
            gyro_psd=np.broadcast_to(np.asarray(self.gyro_arw, np.float64) ** 2, 3).copy(),
            accel_psd=np.broadcast_to(np.asarray(self.accel_vrw, np.float64) ** 2, 3).copy(),
            gyro_walk_psd=self.gyro_bias_walk ** 2, accel_walk_psd=self.accel_bias_walk ** 2,
            gate=self.gate_chi2, gate_rest=gate(6), gate_nhc=gate(2),
            reset_after=self.reset_after_s,
            lever=np.asarray(self.lever_gnss_body, np.float64),
            zupt_var=self.zupt_vel_sd ** 2, zaru_var=self.zaru_rate_sd ** 2,
            nhc=self.use_nhc, nhc_var=self.nhc_vel_sd ** 2, nhc_every=1.0 / self.nhc_rate_hz,
            nhc_lever_sd=self.nhc_lever_sd_m,
            att_rows=attitude_rows, att_every=1.0 / self.attitude_rate_hz if self.attitude_rate_hz > 0 else np.inf,
            att_var=(attitude_sd * self.attitude_sd_factor) ** 2, vel_lag=float(velocity_lag))


class KernelConfig(NamedTuple):
    """What the compiled forward pass reads (:func:`aeromap.nav.ins.forward`)."""

    node_dt: float  # s: longest interval between covariance nodes
    gyro_psd: np.ndarray  # (3,) (rad/s)²/Hz per body axis
    accel_psd: np.ndarray  # (3,) (m/s²)²/Hz per body axis
    gyro_walk_psd: float  # (rad/s)²/s
    accel_walk_psd: float  # (m/s²)²/s
    gate: float  # chi-square gate of GNSS positions (and velocities)
    gate_rest: float  # of the zero-velocity + zero-rate pseudo-measurement (6 dof)
    gate_nhc: float  # of the non-holonomic one (2 dof)
    reset_after: float  # s of consecutive rejections before a reset
    lever: np.ndarray  # antenna minus IMU, body (m)
    zupt_var: float  # (m/s)²
    zaru_var: float  # (rad/s)²
    nhc: bool
    nhc_var: float  # (m/s)²
    nhc_every: float  # s
    nhc_lever_sd: float  # m
    att_rows: int  # 0 no attitude updates, 2 roll and pitch, 3 all three angles
    att_every: float  # s between attitude updates
    att_var: float  # rad²
    vel_lag: float  # s: the GNSS velocity's instant is this much before its position's


def _densities(rig: Rig) -> dict:
    root = np.sqrt(rig.imu.rate_hz)
    return dict(gyro_arw=rig.imu.gyro_noise_sd / root, accel_vrw=rig.imu.accel_noise_sd / root,
                gyro_bias_walk=max(rig.imu.gyro_bias_walk, 1e-7), accel_bias_walk=max(rig.imu.accel_bias_walk, 1e-6),
                gyro_bias_sd0=max(rig.imu.gyro_bias_sd, 1e-4), accel_bias_sd0=max(rig.imu.accel_bias_sd, 1e-3))


def build_config(rig: Rig, **overrides) -> InsConfig:
    """The filter configuration of ``rig`` with ``overrides`` by field name (None = not given)."""
    known = {f.name for f in fields(InsConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ConfigError(f"INS option {', '.join(map(repr, unknown))}: unknown (known: {', '.join(sorted(known))})")
    kind = rig.platform.kind
    base = InsConfig(**_densities(rig), platform=kind or DEFAULT_PLATFORM, platform_declared=kind is not None,
                     gnss_floor_sd_m=tuple(float(v) for v in np.broadcast_to(rig.gnss.noise_sd_m, 3)),
                     lever_gnss_body=tuple(float(v) for v in np.subtract(rig.gnss.antenna.lever_arm_m,
                                                                         rig.imu.mounting.lever_arm_m)),
                     lever_imu_body=tuple(float(v) for v in rig.imu.mounting.lever_arm_m))
    cfg = replace(base, **{k: v for k, v in overrides.items() if v is not None})
    _check(cfg)
    return cfg


def _check(cfg: InsConfig) -> None:
    if cfg.platform not in PLATFORM_KINDS:
        raise ConfigError(f"platform {cfg.platform!r}: one of {', '.join(PLATFORM_KINDS)}")
    if cfg.attitude not in ATTITUDE_MODES:
        raise ConfigError(f"--attitude {cfg.attitude!r}: one of {', '.join(ATTITUDE_MODES)}")
    if cfg.noise not in NOISE_MODES:
        raise ConfigError(f"--noise {cfg.noise!r}: one of {', '.join(NOISE_MODES)}")
    if cfg.gnss_error_model not in GNSS_ERROR_MODELS:
        raise ConfigError(f"gnss_error_model {cfg.gnss_error_model!r}: one of {', '.join(GNSS_ERROR_MODELS)}")
    heading = str(cfg.heading)
    if heading not in HEADING_MODES:
        try:
            float(heading)
        except ValueError:
            raise ConfigError(f"--heading {heading!r}: {', '.join(HEADING_MODES)} or degrees") from None
    if cfg.gnss_velocity_lag != "auto":
        try:
            lag = float(cfg.gnss_velocity_lag)
        except (TypeError, ValueError):
            raise ConfigError(f"gnss_velocity_lag {cfg.gnss_velocity_lag!r}: auto or seconds") from None
        if not abs(lag) <= 1.0:
            raise ConfigError(f"gnss_velocity_lag {cfg.gnss_velocity_lag!r}: seconds within ±1")
    if cfg.time_offset not in ("auto", "off"):
        try:
            value = float(cfg.time_offset)
        except (TypeError, ValueError):
            raise ConfigError(f"--time-offset {cfg.time_offset!r}: auto, off or seconds") from None
        if not np.isfinite(value) or abs(value) > 10.0:
            raise ConfigError(f"--time-offset {cfg.time_offset!r}: seconds within ±10")
    for name in ("node_interval_s", "gate_chi2", "reset_after_s", "time_offset_sd0_s", "pos_sd0", "vel_sd0"):
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"INS option {name} = {getattr(cfg, name)!r}: must be > 0")


def parse_time_offset(text: str | None):
    """``--time-offset`` text -> "auto" | "off" | float (None stays None)."""
    if text is None or text in ("auto", "off"):
        return text
    try:
        return float(text)
    except ValueError:
        raise ConfigError(f"--time-offset {text!r}: auto, off or seconds") from None

"""The rig: which sensors, how they are mounted, their rates and noise (one TOML file).

Mountings map sensor axes into the FRD body frame: ``v_body = rotation @ v_sensor``,
with the sensor origin at ``lever_arm_m`` (body frame, from the body origin). A rotation
is given either as ``mounting_rpy_deg`` (ZYX) or as ``mounting_matrix`` (3x3 rows).
Noise values are 1-sigma in SI units. The same file describes a real rig (ports, baud
rates) and the virtual one (noise and fault knobs).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from aeromap.errors import ConfigError
from aeromap.frames import dcm_to_euler, euler_to_dcm

# The VLP-16 on BRUS looks sideways at the ground: its spin axis (sensor z) along body x,
# so each revolution sweeps the across-track vertical plane.
SIDE_SCAN = ((0.0, 0.0, 1.0), (0.0, -1.0, 0.0), (1.0, 0.0, 0.0))


@dataclass
class Mounting:
    rotation: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    lever_arm_m: tuple = (0.0, 0.0, 0.0)

    @property
    def C_sensor_to_body(self) -> np.ndarray:
        return np.asarray(self.rotation, np.float64)

    @classmethod
    def from_dict(cls, d: dict, where: str) -> "Mounting":
        lever = tuple(float(v) for v in d.get("lever_arm_m", (0.0, 0.0, 0.0)))
        if "mounting_matrix" in d:
            R = np.asarray(d["mounting_matrix"], np.float64)
        else:
            R = euler_to_dcm(*np.radians(np.asarray(d.get("mounting_rpy_deg", (0, 0, 0)), np.float64)))
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ConfigError(f"{where}: mounting must be a proper rotation")
        if len(lever) != 3:
            raise ConfigError(f"{where}: lever_arm_m needs three values")
        return cls(tuple(map(tuple, R.tolist())), lever)

    def turned(self, rpy_body_rad=(0.0, 0.0, 0.0), lever_offset_m=(0.0, 0.0, 0.0)) -> "Mounting":
        """This mounting turned by a small rotation in the body frame and moved by an offset:
        ``rotation' = euler_to_dcm(roll, pitch, yaw) @ rotation``, ``lever' = lever + offset``
        (rad, m; body FRD). Roll turns about the body's forward axis. This is the convention of a
        boresight (mounting) error: the simulator's ``--lidar-mount-error`` and what ``aeromap
        calibrate`` finds."""
        R = euler_to_dcm(*np.asarray(rpy_body_rad, np.float64)) @ self.C_sensor_to_body
        lever = np.asarray(self.lever_arm_m, np.float64) + np.asarray(lever_offset_m, np.float64)
        return Mounting(tuple(map(tuple, R.tolist())), tuple(float(v) for v in lever))

    def to_dict(self) -> dict:
        out = {"mounting_matrix": [list(r) for r in self.rotation], "lever_arm_m": list(self.lever_arm_m)}
        roll, pitch, yaw = dcm_to_euler(self.C_sensor_to_body)
        out["mounting_rpy_deg_info"] = [round(float(np.degrees(a)), 6) for a in (roll, pitch, yaw)]
        return out


@dataclass
class ImuConfig:
    """3DM-GX4-45. Noise defaults are the thesis's (5.2.4): variance 1/22500 for rate and
    specific force, 1/14400 rad² for the internal filter's Euler angles."""

    rate_hz: float = 250.0
    filter_rate_hz: float = 250.0
    mounting: Mounting = field(default_factory=lambda: Mounting(lever_arm_m=(0.0, 0.0, -0.10)))
    accel_noise_sd: float = 1.0 / 150.0  # m/s²
    gyro_noise_sd: float = 1.0 / 150.0  # rad/s
    euler_noise_sd: float = 1.0 / 120.0  # rad
    accel_bias_sd: float = 0.02  # m/s², initial
    gyro_bias_sd: float = 5e-4  # rad/s, initial
    accel_bias_walk: float = 1e-4  # m/s² per sqrt(s)
    gyro_bias_walk: float = 1e-5  # rad/s per sqrt(s)
    heading_offset_deg: float = 0.0  # constant error of the internal filter's yaw (thesis 3.2.1)
    port: str = "/dev/ttyACM0"
    baud: int = 921600


@dataclass
class GnssConfig:
    """NovAtel OEM6, post-processed RTK at 20 Hz; noise default from the thesis (variance 1/9 m²)."""

    rate_hz: float = 20.0
    antenna: Mounting = field(default_factory=lambda: Mounting(lever_arm_m=(0.0, 0.0, -0.35)))
    noise_sd_m: tuple = (1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0)  # N, E, D when fixed
    float_noise_factor: float = 3.0
    float_rate_per_min: float = 0.0  # fixed->float switches per minute
    float_mean_s: float = 10.0
    float_jump_sd_m: float = 0.5  # offset of a float segment
    outlier_rate: float = 0.0  # fraction of epochs with a gross error
    outlier_sigma: float = 10.0  # size of a gross error in reported sigmas
    outages: tuple = ()  # ((start_s, end_s), ...) from the flight start
    latency_s: float = 0.0
    # the geoid of an RTKLIB solution written with geodetic heights (out-height=geodetic): "rtklib"
    # (RTKLIB's embedded model, its default out-geoid=internal), "EGM96", "EGM2008" or "EPSG:XXXX"
    pos_geoid: str = "rtklib"
    port: str = "/dev/ttyUSB0"
    baud: int = 115200


@dataclass
class LidarConfig:
    model: str = "VLP-16"
    mounting: Mounting = field(default_factory=lambda: Mounting(SIDE_SCAN, (0.15, 0.0, 0.10)))
    rpm: float = 600.0
    return_mode: str = "strongest"  # strongest | last | dual
    range_noise_sd_m: float = 0.03
    time_offset_s: float = 0.0  # added to the lidar's timestamps to give the trajectory's GPS time
    calibrated_utc: str = ""  # when the mounting / time offset were last calibrated (aeromap calibrate)
    calibrated_from: str = ""  # the flight they were calibrated from
    min_range_m: float = 0.5
    max_range_m: float = 100.0
    position_rate_hz: float = 145.0  # measured on real VLP-16 captures
    pps_lost: tuple = ()  # ((start_s, end_s), ...) without PPS lock
    reorder_fraction: float = 0.005  # packets delayed past a neighbour by the network
    address: str = "192.168.1.201"
    data_port: int = 2368
    position_port: int = 8308


PLATFORM_KINDS = ("multicopter", "ground_vehicle", "handheld", "fixed_wing")


@dataclass
class PlatformConfig:
    """What carries the rig; it sets the trajectory filter's default constraints.
    ``kind`` None means the rig file does not say (the filters then assume a multicopter)."""

    kind: str | None = None

    def __post_init__(self):
        if self.kind is not None and self.kind not in PLATFORM_KINDS:
            raise ConfigError(f"rig.platform.kind: {self.kind!r} is not one of {', '.join(PLATFORM_KINDS)}")


@dataclass
class Rig:
    name: str = "BRUS"
    platform: PlatformConfig = field(default_factory=PlatformConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)

    def to_dict(self) -> dict:
        def section(obj):
            out = {}
            for f in fields(obj):
                v = getattr(obj, f.name)
                if isinstance(v, Mounting):
                    out.update(v.to_dict()) if f.name == "mounting" else out.update(
                        {"antenna_lever_arm_m": list(v.lever_arm_m)})
                elif isinstance(v, tuple):
                    out[f.name] = [list(x) if isinstance(x, tuple) else x for x in v]
                else:
                    out[f.name] = v
            return out

        out = {"name": self.name, "imu": section(self.imu), "gnss": section(self.gnss), "lidar": section(self.lidar)}
        if self.platform.kind is not None:
            out["platform"] = {"kind": self.platform.kind}
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "Rig":
        def build(klass, sec: dict, where: str):
            kwargs = {}
            names = {f.name: f for f in fields(klass)}
            for key, value in sec.items():
                if key in ("mounting_matrix", "mounting_rpy_deg", "lever_arm_m", "mounting_rpy_deg_info",
                           "antenna_lever_arm_m"):
                    continue
                if key not in names:
                    raise ConfigError(f"{where}.{key}: unknown setting (known: {', '.join(sorted(names))})")
                kwargs[key] = tuple(tuple(v) if isinstance(v, list) else v for v in value) \
                    if isinstance(value, list) else value
            if "mounting" in names:
                kwargs["mounting"] = Mounting.from_dict(sec, where)
            if "antenna" in names and "antenna_lever_arm_m" in sec:
                kwargs["antenna"] = Mounting(lever_arm_m=tuple(float(v) for v in sec["antenna_lever_arm_m"]))
            return klass(**kwargs)

        return cls(name=d.get("name", "rig"), platform=build(PlatformConfig, d.get("platform", {}), "rig.platform"),
                   imu=build(ImuConfig, d.get("imu", {}), "rig.imu"),
                   gnss=build(GnssConfig, d.get("gnss", {}), "rig.gnss"),
                   lidar=build(LidarConfig, d.get("lidar", {}), "rig.lidar"))


def load_flight_toml(path) -> tuple[Rig, dict]:
    """(rig, flight metadata) from a flight/rig TOML file (``[rig]`` and ``[flight]`` tables)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: {e}") from None
    return Rig.from_dict(data.get("rig", {})), data.get("flight", {})


def dump_flight_toml(rig: Rig, flight: dict) -> str:
    import tomli_w

    return tomli_w.dumps({"flight": flight, "rig": rig.to_dict()})


__all__ = ["Rig", "PlatformConfig", "PLATFORM_KINDS", "ImuConfig", "GnssConfig", "LidarConfig", "Mounting", "load_flight_toml", "dump_flight_toml"]

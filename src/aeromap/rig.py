"""The rig: which sensors, how they are mounted, their rates and noise (one TOML file).

Mountings map sensor axes into the FRD body frame: ``v_body = rotation @ v_sensor``,
with the sensor origin at ``lever_arm_m`` (body frame, from the body origin). A rotation
is given either as ``mounting_rpy_deg`` (ZYX) or as ``mounting_matrix`` (3x3 rows).
Noise values are 1-sigma in SI units. The same file describes a real rig (ports, baud
rates) and the virtual one (noise and fault knobs).

Every value read is checked (:mod:`aeromap.schema`): a field's annotation is its type and
``field(metadata={"gt": 0, "unit": "Hz"})`` its allowed values, so a field added here is
checked without more code; unknown keys are refused. A rig changed in code is checked with
:func:`check_rig`.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from aeromap import schema
from aeromap.errors import ConfigError
from aeromap.formats import vlp16
from aeromap.frames import dcm_to_euler, euler_to_dcm

# The VLP-16 on BRUS looks sideways at the ground: its spin axis (sensor z) along body x,
# so each revolution sweeps the across-track vertical plane.
SIDE_SCAN = ((0.0, 0.0, 1.0), (0.0, -1.0, 0.0), (1.0, 0.0, 0.0))


Vector3 = tuple[float, float, float]
Windows = tuple[tuple[float, float], ...]  # ((start_s, end_s), ...) from the flight start


@dataclass
class Mounting:
    rotation: tuple[Vector3, Vector3, Vector3] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    lever_arm_m: Vector3 = field(default=(0.0, 0.0, 0.0), metadata={"unit": "m"})

    @property
    def C_sensor_to_body(self) -> np.ndarray:
        return np.asarray(self.rotation, np.float64)

    def check(self, where: str) -> None:
        R = self.C_sensor_to_body
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ConfigError(f"{where}: mounting {R.round(6).tolist()} is not a proper rotation; allowed: an "
                              "orthonormal 3x3 matrix with determinant +1 (mounting_matrix) or mounting_rpy_deg")

    @classmethod
    def from_dict(cls, d: dict, where: str) -> "Mounting":
        """From a sensor table's ``mounting_matrix`` or ``mounting_rpy_deg`` (ZYX, deg) and ``lever_arm_m``."""
        if "mounting_matrix" in d and "mounting_rpy_deg" in d:
            raise ConfigError(f"{where}: give mounting_matrix or mounting_rpy_deg, not both")
        lever = _vector(d, "lever_arm_m", (0.0, 0.0, 0.0), where)
        if "mounting_matrix" in d:
            rows = _value(d, "mounting_matrix", tuple[Vector3, Vector3, Vector3], where)
            R = np.asarray(rows, np.float64)
        else:
            R = euler_to_dcm(*np.radians(_vector(d, "mounting_rpy_deg", (0.0, 0.0, 0.0), where)))
        m = cls(tuple(map(tuple, R.tolist())), lever)
        schema.check(m, where)
        return m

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


def _value(d: dict, key: str, annotation, where: str, meta: dict | None = None):
    value, wrong = schema.problem(annotation, meta or {}, schema.as_tuples(d[key]))
    if wrong:
        raise ConfigError(f"{where}.{key} = {d[key]!r}: {wrong}; allowed: {schema.allowed(annotation, meta or {})}")
    return value


def _vector(d: dict, key: str, default, where: str) -> tuple:
    return _value(d, key, Vector3, where) if key in d else default


def _windows_check(windows: tuple, where: str) -> None:
    for a, b in windows:
        if not b > a >= 0:
            raise ConfigError(f"{where} = [{a:g}, {b:g}]: allowed: windows [start, end] with 0 <= start < end (s)")


@dataclass
class ImuConfig:
    """3DM-GX4-45. Noise defaults are the thesis's (5.2.4): variance 1/22500 for rate and
    specific force, 1/14400 rad² for the internal filter's Euler angles."""

    rate_hz: float = field(default=250.0, metadata={"gt": 0, "le": 100_000, "unit": "Hz"})
    filter_rate_hz: float = field(default=250.0, metadata={"gt": 0, "le": 100_000, "unit": "Hz"})
    mounting: Mounting = field(default_factory=lambda: Mounting(lever_arm_m=(0.0, 0.0, -0.10)))
    accel_noise_sd: float = field(default=1.0 / 150.0, metadata={"ge": 0, "unit": "m/s²"})
    gyro_noise_sd: float = field(default=1.0 / 150.0, metadata={"ge": 0, "unit": "rad/s"})
    euler_noise_sd: float = field(default=1.0 / 120.0, metadata={"ge": 0, "unit": "rad"})
    accel_bias_sd: float = field(default=0.02, metadata={"ge": 0, "unit": "m/s², initial"})
    gyro_bias_sd: float = field(default=5e-4, metadata={"ge": 0, "unit": "rad/s, initial"})
    accel_bias_walk: float = field(default=1e-4, metadata={"ge": 0, "unit": "m/s² per sqrt(s)"})
    gyro_bias_walk: float = field(default=1e-5, metadata={"ge": 0, "unit": "rad/s per sqrt(s)"})
    # constant error of the internal filter's yaw (thesis 3.2.1)
    heading_offset_deg: float = field(default=0.0, metadata={"ge": -180, "le": 180, "unit": "deg"})
    port: str = field(default="/dev/ttyACM0", metadata={"nonempty": True})
    baud: int = field(default=921600, metadata={"gt": 0, "unit": "bit/s"})


@dataclass
class GnssConfig:
    """NovAtel OEM6, post-processed RTK at 20 Hz; noise default from the thesis (variance 1/9 m²)."""

    rate_hz: float = field(default=20.0, metadata={"gt": 0, "le": 1000, "unit": "Hz"})
    antenna: Mounting = field(default_factory=lambda: Mounting(lever_arm_m=(0.0, 0.0, -0.35)))
    noise_sd_m: Vector3 = field(default=(1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0),
                                metadata={"ge": 0, "unit": "m, N E D when fixed"})
    float_noise_factor: float = field(default=3.0, metadata={"gt": 0})
    float_rate_per_min: float = field(default=0.0, metadata={"ge": 0, "unit": "fixed->float switches per minute"})
    float_mean_s: float = field(default=10.0, metadata={"gt": 0, "unit": "s"})
    float_jump_sd_m: float = field(default=0.5, metadata={"ge": 0, "unit": "m, offset of a float segment"})
    outlier_rate: float = field(default=0.0, metadata={"ge": 0, "le": 1, "unit": "fraction of epochs"})
    outlier_sigma: float = field(default=10.0, metadata={"ge": 0, "unit": "reported sigmas"})
    outages: Windows = field(default=(), metadata={"ge": 0, "unit": "s"})
    latency_s: float = field(default=0.0, metadata={"ge": 0, "le": 10, "unit": "s"})
    # the geoid of an RTKLIB solution written with geodetic heights (out-height=geodetic): "rtklib"
    # (RTKLIB's embedded model, its default out-geoid=internal), "EGM96", "EGM2008" or "EPSG:XXXX"
    pos_geoid: str = field(default="rtklib", metadata={"nonempty": True})
    port: str = field(default="/dev/ttyUSB0", metadata={"nonempty": True})
    baud: int = field(default=115200, metadata={"gt": 0, "unit": "bit/s"})

    def check(self, where: str) -> None:
        _windows_check(self.outages, f"{where}.outages")


@dataclass
class LidarConfig:
    model: str = field(default="VLP-16", metadata={"choices": tuple(vlp16.MODELS)})
    mounting: Mounting = field(default_factory=lambda: Mounting(SIDE_SCAN, (0.15, 0.0, 0.10)))
    rpm: float = field(default=600.0, metadata={"ge": 300, "le": 1200, "unit": "rev/min"})
    return_mode: str = field(default="strongest", metadata={"choices": ("strongest", "last", "dual")})
    range_noise_sd_m: float = field(default=0.03, metadata={"ge": 0, "unit": "m"})
    # added to the lidar's timestamps to give the trajectory's GPS time
    time_offset_s: float = field(default=0.0, metadata={"ge": -1, "le": 1, "unit": "s"})
    calibrated_utc: str = ""  # when the mounting / time offset were last calibrated (aeromap calibrate)
    calibrated_from: str = ""  # the flight they were calibrated from
    min_range_m: float = field(default=0.5, metadata={"ge": 0, "unit": "m"})
    max_range_m: float = field(default=100.0, metadata={"gt": 0, "unit": "m"})
    # measured on real VLP-16 captures
    position_rate_hz: float = field(default=145.0, metadata={"gt": 0, "unit": "Hz"})
    pps_lost: Windows = field(default=(), metadata={"ge": 0, "unit": "s"})  # windows without PPS lock
    # packets delayed past a neighbour by the network
    reorder_fraction: float = field(default=0.005, metadata={"ge": 0, "le": 1, "unit": "fraction of packets"})
    address: str = field(default="192.168.1.201", metadata={"nonempty": True})
    data_port: int = field(default=2368, metadata={"port": True})
    position_port: int = field(default=8308, metadata={"port": True})

    def check(self, where: str) -> None:
        if self.min_range_m >= self.max_range_m:
            raise ConfigError(f"{where}.min_range_m = {self.min_range_m:g}: allowed: less than max_range_m "
                              f"({self.max_range_m:g})")
        if self.data_port == self.position_port:
            raise ConfigError(f"{where}.position_port = {self.position_port}: allowed: a port other than data_port")
        _windows_check(self.pps_lost, f"{where}.pps_lost")


PLATFORM_KINDS = ("multicopter", "ground_vehicle", "handheld", "fixed_wing")


@dataclass
class PlatformConfig:
    """What carries the rig; it sets the trajectory filter's default constraints.
    ``kind`` None means the rig file does not say (the filters then assume a multicopter)."""

    kind: str | None = field(default=None, metadata={"choices": PLATFORM_KINDS})


MOUNTING_KEYS = ("mounting_matrix", "mounting_rpy_deg", "lever_arm_m", "mounting_rpy_deg_info")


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
        """A rig from its TOML table: every value checked against the dataclasses (unknown keys refused)."""
        if not isinstance(d, dict):
            raise ConfigError(f"rig = {d!r}: not a table; allowed: a [rig] table with [rig.imu], [rig.gnss], "
                              "[rig.lidar], [rig.platform]")
        built = {} if "name" in d else {"name": "rig"}
        for name, klass in (("imu", ImuConfig), ("gnss", GnssConfig), ("lidar", LidarConfig)):
            if name in d:
                built[name] = _sensor(klass, d[name], f"rig.{name}")
        return schema.from_table(cls, d, "rig", built=built)


def _sensor(klass, table, where: str):
    """A sensor section: its mounting keys (see :class:`Mounting`) made into the mounting, the rest checked."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where} = {table!r}: not a table; allowed: a table of settings")
    names = {f.name for f in fields(klass)}
    built = {}
    if "mounting" in names:
        built["mounting"] = Mounting.from_dict(table, where)
    elif any(k in table for k in MOUNTING_KEYS if k != "mounting_rpy_deg_info"):
        key = next(k for k in MOUNTING_KEYS if k in table)
        raise ConfigError(f"{where}.{key}: unknown key ({where} has antenna_lever_arm_m)")
    if "antenna" in names and "antenna_lever_arm_m" in table:
        built["antenna"] = Mounting(lever_arm_m=_vector(table, "antenna_lever_arm_m", None, where))
    rest = {k: v for k, v in table.items() if k not in MOUNTING_KEYS and k != "antenna_lever_arm_m"}
    return schema.from_table(klass, rest, where, built=built)


def check_rig(rig: Rig) -> Rig:
    """Check a rig made or changed in code (e.g. with ``dataclasses.replace``); returns it."""
    schema.check(rig, "rig")
    return rig


@dataclass
class FlightMeta:
    """The checked keys of a flight.toml's ``[flight]`` table (other keys are kept as they are)."""

    origin_lat_deg: float | None = field(default=None, metadata={"ge": -90, "le": 90, "unit": "deg"})
    origin_lon_deg: float | None = field(default=None, metadata={"ge": -180, "le": 180, "unit": "deg"})
    origin_h_m: float | None = field(default=None, metadata={"ge": -1000, "le": 10_000, "unit": "m, ellipsoidal"})
    start_gps: float | None = field(default=None, metadata={"ge": 0, "unit": "GPS s"})
    duration_s: float | None = field(default=None, metadata={"ge": 0, "unit": "s"})

    def check(self, where: str) -> None:
        origin = {"origin_lat_deg": self.origin_lat_deg, "origin_lon_deg": self.origin_lon_deg,
                  "origin_h_m": self.origin_h_m}
        given = [k for k, v in origin.items() if v is not None]
        if given and len(given) < 3:
            missing = ", ".join(k for k in origin if k not in given)
            raise ConfigError(f"{where}: has {', '.join(given)} but not {missing}; allowed: all three origin keys "
                              "or none (then the first GNSS epoch is the origin)")


# [calibration]: how the lidar mounting was found (aeromap calibrate's rig file); a record, not read back
FLIGHT_TOML_TABLES = ("flight", "rig", "calibration")


def load_flight_toml(path) -> tuple[Rig, dict]:
    """(rig, flight metadata) from a flight/rig TOML file (``[rig]`` and ``[flight]`` tables), both
    checked: a ConfigError names the file and the key."""
    path = Path(path)
    if path.is_dir() and (path / "flight.toml").is_file():
        path = path / "flight.toml"
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such rig/flight file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder without flight.toml; expected a rig/flight TOML file") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file; expected a rig/flight TOML file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    try:
        unknown = [k for k in data if k not in FLIGHT_TOML_TABLES]
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown table (a flight/rig file holds {', '.join(FLIGHT_TOML_TABLES)})")
        if "rig" not in data:
            raise ConfigError("no [rig] table (a rig file describes the sensors: see aeromap/rigs/brus.toml)")
        flight = data.get("flight", {})
        if not isinstance(flight, dict):
            raise ConfigError(f"flight = {flight!r}: not a table")
        if not isinstance(data.get("calibration", {}), dict):
            raise ConfigError(f"calibration = {data['calibration']!r}: not a table")
        schema.from_table(FlightMeta, flight, "flight", keep_unknown=True)
        return Rig.from_dict(data["rig"]), flight
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def dump_flight_toml(rig: Rig, flight: dict) -> str:
    import tomli_w

    return tomli_w.dumps({"flight": flight, "rig": rig.to_dict()})


__all__ = ["Rig", "PlatformConfig", "PLATFORM_KINDS", "ImuConfig", "GnssConfig", "LidarConfig", "Mounting", "FlightMeta",
           "check_rig", "load_flight_toml", "dump_flight_toml"]

"""The processing configuration: which filter, which GNSS source, which returns, which CRS...

One TOML file with a table per stage (``[trajectory]``, ``[cloud]``, ``[report]``). The
effective configuration of a flight is built in layers, later ones winning:

1. the defaults below (``SCHEMA``),
2. a file given with ``--config`` (a team's or a project's settings),
3. ``FLIGHT/aeromap.toml`` when present (this flight's own overrides),
4. explicit overrides (command-line options).

Every value is checked on load: unknown tables or keys, wrong types and values outside
what is allowed raise :class:`~aeromap.errors.ConfigError` naming the file, the key, the
value and what is allowed. :attr:`ProcessingConfig.sources` says where each value came from.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from aeromap.errors import ConfigError

FLIGHT_CONFIG_NAME = "aeromap.toml"


@dataclass(frozen=True)
class Key:
    """One configuration key: its default, the types it accepts and a check of its value.

    ``check`` returns None when the value is fine, else the text of what is allowed.
    """

    default: Any
    types: tuple
    help: str
    check: Callable[[Any], str | None] | None = None

    def allowed(self) -> str:
        names = {bool: "true/false", int: "an integer", float: "a number", str: "a string"}
        return " or ".join(names.get(t, t.__name__) for t in self.types)


def one_of(*choices) -> Callable[[Any], str | None]:
    """A check accepting only ``choices`` (kept as its ``choices`` attribute, for forms)."""
    def check(v) -> str | None:
        return None if v in choices else "one of " + ", ".join(map(str, choices))

    check.choices = list(choices)
    return check


def positive(v) -> str | None:
    return None if math.isfinite(v) and v > 0 else "a finite number > 0"


def non_negative(v) -> str | None:
    return None if math.isfinite(v) and v >= 0 else "a finite number >= 0"


def _auto_or_bool(v) -> str | None:
    return None if v is True or v is False or v == "auto" else "true, false or \"auto\""


def _heading(v) -> str | None:
    if isinstance(v, str) and v in ("auto", "imu", "align", "gnss"):
        return None
    try:
        return None if math.isfinite(float(v)) else "auto, imu, align, gnss or a heading in degrees"
    except (TypeError, ValueError):
        return "auto, imu, align, gnss or a heading in degrees"


def _time_offset(v) -> str | None:
    if v in ("auto", "off"):
        return None
    try:
        return None if abs(float(v)) <= 10.0 else "auto, off or seconds within ±10"
    except (TypeError, ValueError):
        return "auto, off or seconds within ±10"


def _outages(v) -> str | None:
    if v == "":
        return None
    from aeromap.pipeline.trajectory import Outages

    try:
        Outages.parse(v)
    except ConfigError:
        return "\"\" (none) or FIRST:EVERY:LENGTH[:MARGIN] seconds"
    return None


def _crs(v) -> str | None:
    if v in ("utm", "ned"):
        return None
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        CRS.from_user_input(v)
    except CRSError:
        return "utm, ned, or a CRS pyproj knows (e.g. EPSG:32633)"
    return None


def _vertical(v) -> str | None:
    if v in ("ellipsoidal", "EGM2008", "EGM96"):
        return None
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        if CRS.from_user_input(v).is_vertical:
            return None
    except CRSError:
        pass
    return "ellipsoidal, EGM2008, EGM96 or a vertical CRS such as EPSG:3855"


NUMBER = (int, float)

SCHEMA: dict[str, dict[str, Key]] = {
    "trajectory": {
        "filter": Key("ins", (str,), "ins (error-state INS + RTS smoother), kf18 or kf12 (the thesis's filters)",
                      one_of("ins", "kf18", "kf12")),
        "gnss": Key("auto", (str,), "GNSS source: auto (.pos, else NovAtel, else NMEA), pos, novatel, nmea",
                    one_of("auto", "pos", "novatel", "nmea")),
        "heading": Key("auto", (str, int, float), "initial heading: auto, imu, align (from the data), gnss "
                                                  "(course) or degrees", _heading),
        "time_offset": Key("auto", (str, int, float), "ins: IMU-GNSS time offset: auto (estimated), off or seconds",
                           _time_offset),
        "time_scale": Key("gnss", (str,), "ins: times of the output: gnss (the solution's) or imu",
                          one_of("gnss", "imu")),
        "noise": Key("auto", (str,), "ins: IMU noise: auto (the flight's in motion, at least the rig's) or rig",
                     one_of("auto", "rig")),
        "smooth": Key(True, (bool,), "ins: run the RTS smoother after the forward filter"),
        "attitude": Key("auto", (str,), "ins: updates from the IMU's own attitude output",
                        one_of("auto", "off", "tilt", "full")),
        "zupt": Key("auto", (bool, str), "ins: zero-velocity and zero-rate updates at rest (auto: the filter's "
                                         "default for the rig's platform)", _auto_or_bool),
        "nhc": Key("auto", (bool, str), "ins: non-holonomic constraint for wheeled vehicles (auto: the filter's "
                                        "default for the rig's platform)", _auto_or_bool),
        "rate_hz": Key(0.0, NUMBER, "output rate (Hz); 0: every IMU sample", non_negative),
        "predict_rate_hz": Key(500.0, NUMBER, "kf12/kf18: prediction rate (Hz)", positive),
        "outages": Key("", (str,), "withhold GNSS in windows FIRST:EVERY:LENGTH[:MARGIN] s (testing)", _outages),
    },
    "cloud": {
        "trajectory": Key("filter", (str,), "trajectory to georeference along: filter (the [trajectory] filter's), "
                                            "ins, kf18, kf12, raw or truth",
                          one_of("filter", "ins", "kf18", "kf12", "raw", "truth")),
        "min_range_m": Key(0.5, NUMBER, "drop returns nearer than this (m)", non_negative),
        "max_range_m": Key(130.0, NUMBER, "drop returns farther than this (m)", positive),
        "returns": Key("all", (str,), "all, strongest or last (dual-return captures)",
                       one_of("all", "strongest", "last")),
        "crs": Key("utm", (str,), "utm (the flight's zone), ned, or any CRS pyproj knows", _crs),
        "format": Key("laz", (str,), "laz or las", one_of("laz", "las")),
        "vertical": Key("ellipsoidal", (str,), "heights: ellipsoidal (WGS84), EGM2008, EGM96 or EPSG:XXXX of a "
                                               "vertical CRS (through PROJ's geoid grids)", _vertical),
        "las_version": Key("1.4", (str,), "1.4 (point format 6) or 1.2 (point format 3, for LAS 1.2/1.3 "
                                          "readers such as browser loaders)", one_of("1.4", "1.2")),
        "wkt": Key("WKT1", (str,), "LAS 1.4 CRS record: WKT1 (the spec's) or WKT2", one_of("WKT1", "WKT2")),
        "chunk_seconds": Key(4.0, NUMBER, "capture seconds per processing chunk (memory)", positive),
        "confirm_window_s": Key(0.05, NUMBER, "lidar reorder confirmation window t_u (s)", non_negative),
        "preview_points": Key(200_000, (int,), "points of the cloud's preview subsample (report image, quick looks)",
                              positive),
    },
    "report": {
        "enabled": Key(True, (bool,), "write products/report.html"),
    },
}


def _check(section: str, key: str, value, where: str) -> Any:
    spec = SCHEMA[section][key]
    # TOML booleans are ints to Python's isinstance: keep them apart
    type_ok = any(type(value) is t or (t is float and type(value) is int) for t in spec.types)
    if not type_ok:
        raise ConfigError(f"{where}: [{section}] {key} = {value!r}: must be {spec.allowed()}")
    if spec.check is not None:
        problem = spec.check(value)
        if problem is not None:
            raise ConfigError(f"{where}: [{section}] {key} = {value!r}: must be {problem}")
    if float in spec.types and type(value) is int:
        value = float(value)
    return value


def validate(data: dict, where: str) -> dict:
    """The checked ``{section: {key: value}}`` of one layer (a parsed TOML document)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected tables {', '.join(f'[{s}]' for s in SCHEMA)}")
    out = {}
    for section, values in data.items():
        if section not in SCHEMA:
            raise ConfigError(f"{where}: unknown table [{section}] (known: {', '.join(SCHEMA)})")
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: {section} must be a table [{section}]")
        out[section] = {}
        for key, value in values.items():
            if key not in SCHEMA[section]:
                raise ConfigError(f"{where}: unknown key [{section}] {key} (known: {', '.join(SCHEMA[section])})")
            out[section][key] = _check(section, key, value, where)
    return out


def read_layer(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such configuration file")
    try:
        data = tomllib.loads(path.read_text())
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a TOML text file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    return validate(data, str(path))


@dataclass
class ProcessingConfig:
    """The effective configuration: ``values[section][key]`` and where each came from."""

    values: dict
    sources: dict  # (section, key) -> "default" | file path | "option"

    def section(self, name: str) -> dict:
        return dict(self.values[name])

    def to_dict(self) -> dict:
        return {s: dict(v) for s, v in self.values.items()}

    def cloud_trajectory(self) -> str:
        which = self.values["cloud"]["trajectory"]
        return self.values["trajectory"]["filter"] if which == "filter" else which

    def to_toml(self) -> str:
        import tomli_w

        return tomli_w.dumps(self.to_dict())


def defaults() -> dict:
    return {s: {k: spec.default for k, spec in keys.items()} for s, keys in SCHEMA.items()}


def load_config(flight_dir=None, config_file=None, overrides: dict | None = None) -> ProcessingConfig:
    """The effective configuration of a flight (see the module docstring for the layers)."""
    values = defaults()
    sources = {(s, k): "default" for s, keys in SCHEMA.items() for k in keys}
    layers = []
    if config_file is not None:
        layers.append((read_layer(config_file), str(config_file)))
    if flight_dir is not None and (Path(flight_dir) / FLIGHT_CONFIG_NAME).is_file():
        path = Path(flight_dir) / FLIGHT_CONFIG_NAME
        layers.append((read_layer(path), str(path)))
    if overrides:
        layers.append((validate(overrides, "command-line options"), "option"))
    for layer, where in layers:
        for section, vals in layer.items():
            for key, value in vals.items():
                values[section][key] = value
                sources[(section, key)] = where
    return ProcessingConfig(values, sources)

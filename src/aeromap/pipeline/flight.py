"""A flight folder opened once: its rig, its metadata, its NED origin and its parsed tables.

Every stage and verb takes its inputs from a :class:`Flight`: ``flight.toml`` is read and
validated once, the IMU and GNSS tables are parsed once per object (and the lidar's time
reference and packet validity are reused from the ``tables`` product when current), and the
NED origin is fixed once for the flight's whole life:

1. ``origin_lat_deg`` / ``origin_lon_deg`` / ``origin_h_m`` in ``[flight]`` of flight.toml
   (simulated flights, or a surveyed base), else
2. the origin already recorded in ``products/manifest.json``, else
3. the first usable epoch of the GNSS source asked for, which is then recorded in the
   manifest, so a trajectory computed later from another GNSS source (or a cloud) shares it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aeromap.errors import ConfigError
from aeromap.pipeline.manifest import Manifest
from aeromap.pipeline.navdata import GnssTable, ImuTable, gnss_file, load_gnss, load_imu
from aeromap.rig import load_flight_toml

Origin = tuple[float, float, float]  # lat (rad), lon (rad), ellipsoidal h (m)


class Flight:
    """One flight folder (``flight.toml``, ``raw/``, ``products/``)."""

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise ConfigError(f"{self.path}: no such flight folder")
        self.toml_path = self.path / "flight.toml"
        if not self.toml_path.is_file():
            raise ConfigError(f"{self.path}: not a flight folder (no flight.toml)")
        self.rig, self.meta = load_flight_toml(self.toml_path)
        self.manifest = Manifest(self.products)
        self._imu: ImuTable | None = None
        self._gnss: dict[str, GnssTable] = {}

    @classmethod
    def open(cls, flight) -> "Flight":
        return flight if isinstance(flight, Flight) else cls(flight)

    @property
    def name(self) -> str:
        return self.path.resolve().name

    @property
    def products(self) -> Path:
        return self.path / "products"

    def raw(self, name: str) -> Path:
        return self.path / "raw" / name

    @property
    def simulated(self) -> bool:
        return (self.path / "truth/trajectory.parquet").is_file()

    def imu(self) -> ImuTable:
        if self._imu is None:
            self._imu = load_imu(self.path, self.rig)
        return self._imu

    def gnss_path(self, source: str = "auto") -> Path:
        """The raw file the GNSS ``source`` (auto | pos | novatel | nmea) reads."""
        return gnss_file(self.path, source)

    def gnss(self, source: str = "auto") -> GnssTable:
        if source not in self._gnss:
            self._gnss[source] = load_gnss(self.path, self.rig, source)
        return self._gnss[source]

    def origin(self, source: str = "auto") -> Origin:
        """The flight's NED origin (see the module docstring), fixed on first use."""
        m = self.meta
        if "origin_lat_deg" in m:
            return float(np.radians(m["origin_lat_deg"])), float(np.radians(m["origin_lon_deg"])), \
                float(m.get("origin_h_m", 0.0))
        recorded = self.manifest.read().get("origin")
        if recorded is not None:
            return tuple(recorded["lat_lon_rad_h_m"])
        g = self.gnss(source)
        usable = np.flatnonzero((g.quality > 0) & np.isfinite(g.llh).all(1))
        if not len(usable):
            raise ConfigError(f"{g.source}: no usable GNSS epoch to place the flight's origin")
        j = usable[0]
        origin = [float(v) for v in g.llh[j]]
        try:
            with self.manifest.updating() as data:
                data.setdefault("origin", {"lat_lon_rad_h_m": origin, "from": g.source,
                                           "epoch_t_gps": float(g.t[j])})
                origin = data["origin"]["lat_lon_rad_h_m"]
        except OSError:
            pass  # a read-only flight folder: the rule is deterministic for this source
        return tuple(origin)

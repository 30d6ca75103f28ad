"""Writing point clouds as LAS/LAZ: the output CRS (horizontal + vertical, WKT1 or WKT2 or
GeoTIFF keys), scales from the CRS's units, the header (producer, GUID, time encoding), the
point records (return numbers, scan angle, extra bytes) and the chunked, overlapped writer.

CRS records: LAS 1.4 R15 cites OGC WKT 1 (PDAL writes it), so WKT1 (``PROJCS``/``GEOGCS``
inside a ``COMPD_CS`` with the vertical CRS) is the default, WKT2 on request. Heights above
the ellipsoid are written as GDAL does in WKT1: a ``VERT_CS`` with ``VERT_DATUM["Ellipsoid",
2002]`` (PROJ reads it back as the 3-D CRS). LAS 1.2 (point format 3) stores the CRS as
GeoTIFF keys, which need EPSG codes (vertical: 5030, GeoTIFF's WGS84-ellipsoid code, or the
geoid's EPSG code). Local frames (sensor, NED) are written as an engineering CRS
(``LOCAL_CS``) that names the frame, so no reader places them on the Earth.

Scales follow the CRS's units: 1e-7° for geographic axes (≈ 1 cm), 1 mm (or the largest
power of ten below it, e.g. 0.001 ft) for linear axes; a CRS with other units is refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import laspy
import numba as nb
import numpy as np

from aeromap import SOFTWARE, geoid
from aeromap.cloud.georef import scan_angle_deg
from aeromap.errors import ConfigError
from aeromap.formats import las
from aeromap.pipeline.scratch import Scratch

WKT_VERSIONS = ("WKT1", "WKT2")
LAS_VERSIONS = tuple(las.POINT_FORMATS)
GEOGRAPHIC_SCALE_DEG = 1e-7
LINEAR_SCALE_M = 1e-3
EXTRA_DIMS = (las.ExtraDim("ring", np.uint8, "laser ring, 0 = lowest beam"),
              las.ExtraDim("laser_id", np.uint8, "laser id in firing order"))
_ELLIPSOID_WKT1 = ('VERT_CS["WGS 84 ellipsoidal height",VERT_DATUM["Ellipsoid",2002],'
                   'UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["Ellipsoidal height",UP]]')
SENSOR_AXES = (("x (azimuth 0)", "OTHER"), ("y (left)", "OTHER"), ("z (spin axis)", "UP"))
NED_AXES = (("North", "NORTH"), ("East", "EAST"), ("Down", "DOWN"))


@dataclass
class LasTarget:
    """What a cloud's x, y, z are and how the file says so."""

    crs: object | None  # pyproj CRS of (x, y, z) (3-D), None for a local frame
    wkt: str | None
    geokeys: dict | None
    scales: np.ndarray
    name: str
    vertical: str  # "ellipsoidal", the vertical CRS's name, or "local"
    las_version: str


def _check_versions(wkt: str, las_version: str) -> None:
    if wkt not in WKT_VERSIONS:
        raise ConfigError(f"--wkt {wkt!r}: one of {', '.join(WKT_VERSIONS)}")
    if las_version not in LAS_VERSIONS:
        raise ConfigError(f"--las-version {las_version!r}: one of {', '.join(LAS_VERSIONS)} "
                          "(1.2 = point format 3 for readers that stop at LAS 1.3)")


def local_target(name: str, axes=NED_AXES, *, wkt: str = "WKT1", las_version: str = "1.4") -> LasTarget:
    """A local (engineering) frame in metres: the sensor frame or NED at the flight origin."""
    from pyproj import CRS

    _check_versions(wkt, las_version)
    text = (f'LOCAL_CS["{name}",LOCAL_DATUM["{name}",0],UNIT["metre",1,AUTHORITY["EPSG","9001"]],'
            + ",".join(f'AXIS["{a}",{d}]' for a, d in axes) + "]")
    if wkt == "WKT2":
        text = CRS.from_wkt(text).to_wkt("WKT2_2019")
    return LasTarget(None, text if las_version == "1.4" else None, None, np.full(3, LINEAR_SCALE_M), name, "local",
                     las_version)


def crs_target(crs, *, vertical: str = geoid.ELLIPSOIDAL, wkt: str = "WKT1", las_version: str = "1.4") -> LasTarget:
    """A georeferenced target from a horizontal (or compound, or 3-D) pyproj CRS and ``vertical``
    (``ellipsoidal``, ``EGM2008``, ``EGM96`` or ``EPSG:XXXX`` of a vertical CRS)."""
    from pyproj.crs import CompoundCRS

    _check_versions(wkt, las_version)
    vertical = vertical or geoid.ELLIPSOIDAL
    vert = geoid.vertical_crs(vertical)
    if crs.is_compound:
        if vert is not None:
            raise ConfigError(f"--crs {crs.name!r} already has a vertical CRS; leave --vertical at ellipsoidal")
        horizontal, vert = crs.sub_crs_list
    elif crs.is_geocentric:
        if vert is not None:
            raise ConfigError(f"--crs {crs.name!r} is geocentric (ECEF): --vertical must be ellipsoidal")
        horizontal = crs
    elif len(crs.axis_info) == 3:
        horizontal = crs.to_2d()
    elif crs.is_projected or crs.is_geographic:
        horizontal = crs
    else:
        raise ConfigError(f"--crs {crs.name!r} is a {crs.type_name}; allowed: a projected or geographic CRS")
    if crs.is_geocentric:
        full, name, vname = crs, crs.name, geoid.ELLIPSOIDAL
        wkt1 = crs.to_wkt("WKT1_GDAL")
    elif vert is None:
        full, name, vname = horizontal.to_3d(), f"{horizontal.name} + ellipsoidal height", geoid.ELLIPSOIDAL
        wkt1 = f'COMPD_CS["{name}",{horizontal.to_wkt("WKT1_GDAL")},{_ELLIPSOID_WKT1}]'
    else:
        name, vname = f"{horizontal.name} + {vert.name}", vert.name
        full = CompoundCRS(name=name, components=[horizontal, vert])
        wkt1 = full.to_wkt("WKT1_GDAL")
    text = wkt1 if wkt == "WKT1" else full.to_wkt("WKT2_2019")
    scales = _scales(full, crs.name)
    geokeys = _geokeys(horizontal, vert, crs) if las_version == "1.2" else None
    return LasTarget(full, text if las_version == "1.4" else None, geokeys, scales, name, vname, las_version)


def _scales(crs, label: str) -> np.ndarray:
    """Per-axis scale: 1e-7° for angles, 1 mm or finer (a power of ten) for lengths."""
    out = []
    for axis in crs.axis_info:
        factor = axis.unit_conversion_factor
        if axis.unit_name in ("degree", "degree minute second", "grad", "arc-second", "radian") and factor:
            out.append(GEOGRAPHIC_SCALE_DEG * np.pi / 180.0 / factor)
        elif factor and axis.unit_name not in ("unknown", ""):
            out.append(10.0 ** np.floor(np.log10(LINEAR_SCALE_M / factor) + 1e-9))
        else:
            raise ConfigError(f"--crs {label!r}: axis {axis.name!r} has unit {axis.unit_name!r}; a LAS scale "
                              "needs metres, feet or degrees")
    return np.array(out[:3], np.float64)  # the horizontal axes share one unit (lat/lon order is moot)


def _geokeys(horizontal, vert, crs) -> dict:
    """GeoTIFF keys of a LAS 1.2 file (EPSG codes only)."""
    code = horizontal.to_epsg()
    if code is None:
        raise ConfigError(f"--las-version 1.2 stores the CRS as GeoTIFF keys, which need an EPSG code; "
                          f"{crs.name!r} has none (write LAS 1.4)")
    if horizontal.is_geocentric:
        return {las.GT_MODEL_TYPE: las.MODEL_GEOCENTRIC, las.GT_RASTER_TYPE: las.RASTER_PIXEL_IS_AREA,
                las.GEOGRAPHIC_TYPE: code}
    keys = {las.GT_MODEL_TYPE: las.MODEL_GEOGRAPHIC if horizontal.is_geographic else las.MODEL_PROJECTED,
            las.GT_RASTER_TYPE: las.RASTER_PIXEL_IS_AREA,
            las.GEOGRAPHIC_TYPE if horizontal.is_geographic else las.PROJECTED_CS_TYPE: code,
            las.VERTICAL_UNITS: las.UNIT_METRE}
    vcode = las.VERTCS_WGS84_ELLIPSOID if vert is None else vert.to_epsg()
    if vcode is None:
        raise ConfigError(f"--las-version 1.2: the vertical CRS {vert.name!r} has no EPSG code (write LAS 1.4)")
    keys[las.VERTICAL_CS_TYPE] = vcode
    return keys


@nb.njit(cache=True)
def bounds(pts):
    """(min, max) per column of an (n, 3) array in one pass."""
    lo = pts[0].copy()
    hi = pts[0].copy()
    for i in range(1, len(pts)):
        for c in range(3):
            v = pts[i, c]
            if v < lo[c]:
                lo[c] = v
            elif v > hi[c]:
                hi[c] = v
    return lo, hi


class CloudWriter:
    """LAS/LAZ written chunk by chunk (atomically, by the caller's temp path) in ``target``'s
    layout; records the bounds. The point records are built on the calling thread (one compiled
    pass, :func:`aeromap.formats.las.records`); their compression (LAZ: on every core) overlaps
    the computing of the next chunk on a second thread. ``time_standard``: gps_time holds
    adjusted standard GPS time (else GPS week time). ``system_identifier`` names the sensor
    system (32 characters). ``threads`` 1: everything on the calling thread, compressed on one
    core (batch workers: one core per flight)."""

    def __init__(self, tmp: Path, compress: bool, target: LasTarget, *, time_standard: bool = True,
                 system_identifier: str = "", extra_dims=EXTRA_DIMS, threads: int | None = None):
        from concurrent.futures import ThreadPoolExecutor

        self.tmp, self.compress, self.target, self.time_standard = tmp, compress, target, time_standard
        self.threads = threads
        self.system_identifier, self.extra_dims = system_identifier, extra_dims
        self.header = self._writer = None
        self._pool = ThreadPoolExecutor(max_workers=1) if threads != 1 else None
        self._pending = None
        self._scratch, self._chunks = Scratch(), 0  # two record buffers: one filled while the other is written
        self.points = 0
        self.lo, self.hi = np.full(3, np.inf), np.full(3, -np.inf)

    def write(self, xyz, **columns) -> None:
        if not len(xyz):
            return
        if self._writer is None:
            t = self.target
            step = t.scales * 1e6  # 1 km in metres, 0.1° in degrees
            offsets = np.round(np.floor(xyz[0] / step) * step, 9)
            self.header = las.make_header(offsets, t.scales, version=t.las_version, extra_dims=self.extra_dims,
                                          gps_time_standard=self.time_standard, wkt=t.wkt, geokeys=t.geokeys,
                                          system_identifier=self.system_identifier,
                                          generating_software=SOFTWARE, guid=content_guid(xyz, columns, t))
            backend = (laspy.LazBackend.Lazrs if self.threads == 1 else laspy.LazBackend.LazrsParallel) \
                if self.compress else None
            self._writer = RecordsWriter(open(self.tmp, "wb"), header=self.header, do_compress=self.compress,
                                         laz_backend=backend)
        buffer = self._scratch.empty(f"records{self._chunks % 2}", len(xyz), self.header.point_format.dtype())
        records = las.records(self.header, xyz[:, 0], xyz[:, 1], xyz[:, 2], **columns, out=buffer)
        self._chunks += 1
        if self._pool is None:
            self._writer.write_records(records)
        else:
            if self._pending is not None:
                self._pending.result()
            self._pending = self._pool.submit(self._writer.write_records, records)
        self.lo, self.hi = np.minimum(self.lo, records.xyz_min), np.maximum(self.hi, records.xyz_max)
        self.points += len(xyz)

    def close(self) -> None:
        try:
            if self._pending is not None:
                self._pending.result()
        finally:
            if self._pool is not None:
                self._pool.shutdown()
            if self._writer is not None:
                self._writer.close()


class RecordsWriter(laspy.LasWriter):
    """laspy's LAS/LAZ writer fed :class:`aeromap.formats.las.Records`: the header's statistics
    (bounds, GPS time span, points by return) are taken from the records' own pass rather than
    recomputed by laspy for every chunk; the file is the one laspy's ``write_points`` makes."""

    def write_records(self, records: las.Records) -> None:
        points = records.points
        if not len(points):
            return
        if self.done:
            raise laspy.LaspyException("Cannot write points anymore")
        if points.point_format != self.header.point_format:
            raise laspy.LaspyException("Incompatible point formats")
        h = self.header
        if np.any(points.scales != h.scales) or np.any(points.offsets != h.offsets):
            raise laspy.LaspyException("The records were built for other scales or offsets")
        if h.max_point_count() - h.point_count < len(points):
            raise laspy.LaspyException(f"{len(points)} more points would exceed the file's maximum "
                                       f"({h.max_point_count()})")
        # as laspy's LasHeader.grow
        h.x_max = max(h.x_max, (records.int_max[0] * h.x_scale) + h.x_offset)
        h.y_max = max(h.y_max, (records.int_max[1] * h.y_scale) + h.y_offset)
        h.z_max = max(h.z_max, (records.int_max[2] * h.z_scale) + h.z_offset)
        h.x_min = min(h.x_min, (records.int_min[0] * h.x_scale) + h.x_offset)
        h.y_min = min(h.y_min, (records.int_min[1] * h.y_scale) + h.y_offset)
        h.z_min = min(h.z_min, (records.int_min[2] * h.z_scale) + h.z_offset)
        if "gps_time" in points.array.dtype.names:
            h.max_gps_time = max(h.max_gps_time, records.gps_time_max)
            h.min_gps_time = min(h.min_gps_time, records.gps_time_min)
        by_return = h.number_of_points_by_return
        for number in np.flatnonzero(records.return_counts[1:]) + 1:
            if number > len(by_return):
                break
            by_return[number - 1] += records.return_counts[number]
        h.point_count += len(points)
        extra = h.vlrs.get("ExtraBytesVlr")
        if extra:
            extra[0].grow(points)
        self.point_writer.write_points(points)


def content_guid(xyz, columns: dict, target: LasTarget):
    """A file GUID from the first points and the target: the same inputs give the same file,
    different clouds (in practice) different GUIDs."""
    import hashlib
    import uuid

    digest = hashlib.sha256(np.ascontiguousarray(xyz[:4096], np.float64).tobytes())
    digest.update(np.ascontiguousarray(np.asarray(columns.get("gps_time", ()))[:4096], np.float64).tobytes())
    digest.update(f"{target.name}|{target.las_version}|{target.wkt}".encode())
    return uuid.UUID(bytes=digest.digest()[:16], version=5)


def return_columns(sel: dict, scan_angle_deg) -> dict:
    """LAS columns of decoded returns: intensity, the pulse's return number and count, the scan
    angle (deg, from the georeferencing), ring and laser id as extra bytes."""
    return {"intensity": sel["intensity"], "return_number": sel["return_number"],
            "number_of_returns": sel["number_of_returns"], "scan_angle_deg": scan_angle_deg,
            "extra": {"ring": sel["ring"], "laser_id": sel["laser_id"]}}


def sensor_frame_records(cols: dict, C_sensor_to_frame=None, offset=None, *, down=(0.0, 0.0, -1.0)):
    """(xyz, writer columns) of decoded, dated returns (``t_gps``) placed in a static frame:
    the sensor frame itself (default: z up, so nadir is -z) or, with ``C_sensor_to_frame`` and
    ``offset``, a local NED frame (``down`` = (0, 0, 1)). The scan angle's sign follows the
    sensor's right axis (-y)."""
    C = np.eye(3) if C_sensor_to_frame is None else np.asarray(C_sensor_to_frame, np.float64)
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], 1) @ C.T
    if offset is not None:
        xyz += np.asarray(offset, np.float64)
    scan = scan_angle_deg(cols["azimuth"], cols["elevation"], C, down, C @ np.array([0.0, -1.0, 0.0]))
    return xyz, {"gps_time": cols["t_gps"] - las.ADJUSTED_GPS_OFFSET, **return_columns(cols, scan)}

"""LAS point records through laspy: header and point construction (no file I/O, no CRS math).

Two layouts: LAS 1.4 point format 6 (the default: 64-bit GPS time, 4-bit return numbers,
scan angle in 0.006° units, the CRS as OGC WKT with the global-encoding WKT bit set, as the
spec requires for formats 6-10 even without a CRS) and LAS 1.2 point format 3 (for readers
that stop at 1.3, such as browser loaders: the CRS as GeoTIFF keys, scan angle as whole
degrees within ±90°). Header fields name the producer (system identifier, generating
software), carry a file GUID, and each extra-bytes field carries a description.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass

import laspy
import numpy as np

#: Adjusted standard GPS time = GPS seconds - 1e9 (LAS global encoding bit 0).
ADJUSTED_GPS_OFFSET = 1e9
POINT_FORMATS = {"1.4": 6, "1.2": 3}
SCAN_ANGLE_UNIT_DEG = 0.006  # formats 6-10

# GeoTIFF keys (GeoTIFF 1.0 spec 2.7 / 6.3) for LAS 1.2
GT_MODEL_TYPE, GT_RASTER_TYPE, GEOGRAPHIC_TYPE, PROJECTED_CS_TYPE, VERTICAL_CS_TYPE, VERTICAL_UNITS = (
    1024, 1025, 2048, 3072, 4096, 4099)
MODEL_PROJECTED, MODEL_GEOGRAPHIC, MODEL_GEOCENTRIC = 1, 2, 3
RASTER_PIXEL_IS_AREA = 1
VERTCS_WGS84_ELLIPSOID = 5030  # GeoTIFF 1.0's code for heights above the WGS84 ellipsoid
UNIT_METRE = 9001


@dataclass(frozen=True)
class ExtraDim:
    """One extra-bytes field: name, numpy type, description (at most 32 characters)."""

    name: str
    dtype: type
    description: str


def make_header(offsets, scales, *, version: str = "1.4", extra_dims=(), gps_time_standard: bool = True,
                wkt: str | None = None, geokeys: dict | None = None, system_identifier: str = "",
                generating_software: str = "", guid: uuid.UUID | None = None) -> laspy.LasHeader:
    """A LAS header for ``version`` 1.4 (point format 6, ``wkt`` as the CRS record) or 1.2
    (point format 3, ``geokeys`` {key id: value} as the GeoTIFF key directory).

    ``scales`` and ``offsets`` per axis (CRS units); ``gps_time_standard``: adjusted standard
    GPS time (global encoding bit 0 set) rather than GPS week time.
    """
    if version not in POINT_FORMATS:
        raise ValueError(f"LAS version must be one of {', '.join(POINT_FORMATS)}, got {version!r}")
    header = laspy.LasHeader(point_format=POINT_FORMATS[version], version=version)
    header.scales = np.asarray(scales, np.float64)
    header.offsets = np.asarray(offsets, np.float64)
    header.global_encoding.gps_time_type = (laspy.header.GpsTimeType.STANDARD if gps_time_standard
                                            else laspy.header.GpsTimeType.WEEK_TIME)
    header.system_identifier = system_identifier[:32]
    header.generating_software = generating_software[:32]
    header.uuid = guid or uuid.uuid4()
    for dim in extra_dims:
        header.add_extra_dim(laspy.ExtraBytesParams(name=dim.name, type=dim.dtype, description=dim.description[:32]))
    if version == "1.4":
        header.global_encoding.wkt = True
        if wkt:
            header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(wkt))
    elif geokeys:
        header.vlrs.append(_geokey_directory(geokeys))
    return header


def _geokey_directory(keys: dict):
    from laspy.vlrs.geotiff import GeoKeyDirectoryVlr, GeoKeyEntryStruct

    vlr = GeoKeyDirectoryVlr()
    entries = []
    for key_id, value in sorted(keys.items()):
        e = GeoKeyEntryStruct()
        e.id, e.tiff_tag_location, e.count, e.value_offset = key_id, 0, 1, int(value)
        entries.append(e)
    vlr.geo_keys_header.key_directory_version = 1
    vlr.geo_keys_header.key_revision = 1
    vlr.geo_keys_header.minor_revision = 0
    vlr.geo_keys_header.number_of_keys = len(entries)
    vlr.geo_keys = entries
    return vlr


def points(header: laspy.LasHeader, x, y, z, *, gps_time=None, intensity=None, return_number=None,
           number_of_returns=None, scan_angle_deg=None, point_source_id=None, extra: dict | None = None):
    """A laspy ScaleAwarePointRecord for the header from columns (CRS units, LAS units elsewhere);
    return numbers default to 1 of 1; the scan angle (deg) is clipped to the format's range."""
    n = len(x)
    rec = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    rec.x = np.asarray(x, np.float64)
    rec.y = np.asarray(y, np.float64)
    rec.z = np.asarray(z, np.float64)
    if gps_time is not None:
        rec.gps_time = gps_time
    if intensity is not None:
        rec.intensity = np.asarray(intensity, np.uint16)
    rec.return_number = 1 if return_number is None else return_number
    rec.number_of_returns = 1 if number_of_returns is None else number_of_returns
    if scan_angle_deg is not None:
        angle = np.asarray(scan_angle_deg, np.float64)
        if header.point_format.id >= 6:
            rec.scan_angle = np.clip(np.round(angle / SCAN_ANGLE_UNIT_DEG), -30000, 30000).astype(np.int16)
        else:
            rec.scan_angle_rank = np.clip(np.round(angle), -90, 90).astype(np.int8)
    if point_source_id is not None:
        rec.point_source_id = point_source_id
    for name, values in (extra or {}).items():
        rec[name] = values
    return rec

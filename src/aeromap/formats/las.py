"""LAS 1.4 point records through laspy: header and point construction (no file I/O)."""

from __future__ import annotations

import laspy
import numpy as np

#: Adjusted standard GPS time = GPS seconds - 1e9 (LAS global encoding bit 0).
ADJUSTED_GPS_OFFSET = 1e9


def make_header(offsets, *, scale: float = 0.001, point_format: int = 6, extra_dims=("ring", "laser_id"),
                gps_time_standard: bool = True, wkt: str | None = None) -> laspy.LasHeader:
    """A LAS 1.4 header with mm scale around ``offsets`` (m) and uint8 extra dimensions."""
    header = laspy.LasHeader(point_format=point_format, version="1.4")
    header.scales = np.array([scale] * 3)
    header.offsets = np.asarray(offsets, np.float64)
    header.global_encoding.gps_time_type = (laspy.header.GpsTimeType.STANDARD if gps_time_standard
                                            else laspy.header.GpsTimeType.WEEK_TIME)
    for name in extra_dims:
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=np.uint8))
    if wkt:
        from pyproj import CRS

        header.add_crs(CRS.from_wkt(wkt))
    return header


def points(header: laspy.LasHeader, x, y, z, *, gps_time=None, intensity=None, return_number=None,
           number_of_returns=None, scan_angle_deg=None, point_source_id=None, extra: dict | None = None):
    """A laspy ScaleAwarePointRecord for the header from columns (m, LAS units elsewhere)."""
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
        rec.scan_angle = np.clip(np.round(np.asarray(scan_angle_deg) / 0.006), -30000, 30000).astype(np.int16)
    if point_source_id is not None:
        rec.point_source_id = point_source_id
    for name, values in (extra or {}).items():
        rec[name] = values
    return rec

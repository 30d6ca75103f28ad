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
import numba as nb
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


@dataclass
class Records:
    """Point records and what a writer's header needs to know of them: the stored X/Y/Z integers'
    and the coordinates' (CRS units) min and max per axis, the GPS time span, and the count of
    each return number (index 0-15)."""

    points: laspy.ScaleAwarePointRecord
    int_min: np.ndarray
    int_max: np.ndarray
    xyz_min: np.ndarray
    xyz_max: np.ndarray
    gps_time_min: float
    gps_time_max: float
    return_counts: np.ndarray


def points(header: laspy.LasHeader, x, y, z, **columns) -> laspy.ScaleAwarePointRecord:
    """A laspy ScaleAwarePointRecord for the header from columns (see :func:`records`)."""
    return records(header, x, y, z, **columns).points


def records(header: laspy.LasHeader, x, y, z, *, gps_time=None, intensity=None, return_number=None,
            number_of_returns=None, scan_angle_deg=None, point_source_id=None, extra: dict | None = None,
            out: np.ndarray | None = None) -> Records:
    """Point records for the header from columns (CRS units, LAS units elsewhere); return numbers
    default to 1 of 1; the scan angle (deg) is clipped to the format's range.

    The records are filled in one compiled pass, as laspy sets them field by field: coordinates
    ``round((v - offset) / scale)`` (half to even), the scan angle rounded to its unit; the
    statistics of :class:`Records` come out of the same pass. Raises OverflowError when a value
    does not fit its field. ``out``: an array of the point format's dtype to fill (reused from
    chunk to chunk: the fields these columns do not set, such as classification, must hold zeros)."""
    fmt = header.point_format
    n = len(x)
    array = np.zeros(n, fmt.dtype()) if out is None else out
    rn_bits = fmt.dimension_by_name("return_number").num_bits
    extended = fmt.id >= 6
    angle_field = "scan_angle" if extended else "scan_angle_rank"

    def column(values, dtype):  # None: the default; a scalar: every point
        if values is None:
            return np.zeros(0, dtype)
        values = np.asarray(values)
        return np.broadcast_to(values, (n,)) if values.ndim == 0 else values

    scales, offsets = np.asarray(header.scales, np.float64), np.asarray(header.offsets, np.float64)
    blocks = (n + _BLOCK - 1) // _BLOCK
    ints, floats, counts = np.zeros((blocks, 6), np.int64), np.zeros((blocks, 8)), np.zeros((blocks, 16), np.int64)
    bad_coords, bad_counts = _fill_points(
        np.asarray(x), np.asarray(y), np.asarray(z), offsets, scales, array["X"], array["Y"], array["Z"],
        column(gps_time, np.float64), array["gps_time"], column(intensity, np.uint16), array["intensity"],
        column(return_number, np.uint8), column(number_of_returns, np.uint8), array["bit_fields"], rn_bits,
        column(scan_angle_deg, np.float64), array[angle_field], SCAN_ANGLE_UNIT_DEG if extended else 1.0,
        30000 if extended else 90, column(point_source_id, np.uint16), array["point_source_id"], ints, floats, counts)
    if bad_coords:
        raise OverflowError(f"{bad_coords} points do not fit the records after applying offset and scale")
    if bad_counts:
        raise OverflowError(f"{bad_counts} return numbers or counts exceed the {rn_bits}-bit field")
    for name, values in (extra or {}).items():
        array[name] = values
    rec = laspy.ScaleAwarePointRecord(array, fmt, scales, offsets)
    if n == 0:
        return Records(rec, np.zeros(3, np.int64), np.zeros(3, np.int64), np.full(3, np.inf), np.full(3, -np.inf),
                       np.inf, -np.inf, np.zeros(16, np.int64))
    return Records(rec, ints[:, 0:6:2].min(0), ints[:, 1:6:2].max(0), floats[:, 0:6:2].min(0),
                   floats[:, 1:6:2].max(0), float(floats[:, 6].min()), float(floats[:, 7].max()), counts.sum(0))


_BLOCK = 16384  # points per parallel work item of _fill_points


@nb.njit(cache=True, parallel=True)
def _fill_points(x, y, z, offsets, scales, X, Y, Z, gps_in, gps, inten_in, inten, rn, nr, bits, rn_bits,
                 angle_deg, angle, angle_unit, angle_limit, psid_in, psid, ints, floats, counts):
    """Point record fields from columns (an empty column: the field's default), and per block of
    points: ``ints`` (min, max of X, Y, Z), ``floats`` (min, max of x, y, z, GPS time), ``counts``
    (of each return number). Returns the numbers of points whose coordinates, and whose return
    number or count, do not fit."""
    bad_coords = 0
    bad_counts = 0
    mask = (1 << rn_bits) - 1
    n = len(x)
    for block in nb.prange(ints.shape[0]):
        start = block * _BLOCK
        big = np.iinfo(np.int64).max
        Xlo, Xhi, Ylo, Yhi, Zlo, Zhi = big, -big, big, -big, big, -big
        xlo, xhi, ylo, yhi, zlo, zhi, glo, ghi = np.inf, -np.inf, np.inf, -np.inf, np.inf, -np.inf, np.inf, -np.inf
        for i in range(start, min(n, start + _BLOCK)):
            xi, yi, zi = np.float64(x[i]), np.float64(y[i]), np.float64(z[i])
            qx = np.rint((xi - offsets[0]) / scales[0])
            qy = np.rint((yi - offsets[1]) / scales[1])
            qz = np.rint((zi - offsets[2]) / scales[2])
            if -2147483648.0 <= min(qx, qy, qz) and max(qx, qy, qz) <= 2147483647.0:
                Xi, Yi, Zi = np.int32(qx), np.int32(qy), np.int32(qz)
                X[i], Y[i], Z[i] = Xi, Yi, Zi
                Xlo, Xhi, Ylo, Yhi, Zlo, Zhi = min(Xlo, Xi), max(Xhi, Xi), min(Ylo, Yi), max(Yhi, Yi), \
                    min(Zlo, Zi), max(Zhi, Zi)
            else:
                bad_coords += 1
            xlo, xhi, ylo, yhi, zlo, zhi = min(xlo, xi), max(xhi, xi), min(ylo, yi), max(yhi, yi), min(zlo, zi), \
                max(zhi, zi)
            g = gps_in[i] if len(gps_in) else 0.0
            gps[i] = g
            glo, ghi = min(glo, g), max(ghi, g)
            inten[i] = inten_in[i] if len(inten_in) else 0
            r = rn[i] if len(rn) else 1
            c = nr[i] if len(nr) else 1
            if r > mask or c > mask:
                bad_counts += 1
            bits[i] = (r & mask) | ((c & mask) << rn_bits)
            counts[block, r & 15] += 1
            angle[i] = min(max(np.rint(angle_deg[i] / angle_unit), -angle_limit), angle_limit) if len(angle_deg) \
                else 0
            psid[i] = psid_in[i] if len(psid_in) else 0
        ints[block, 0], ints[block, 1], ints[block, 2], ints[block, 3], ints[block, 4], ints[block, 5] = \
            Xlo, Xhi, Ylo, Yhi, Zlo, Zhi
        floats[block, 0], floats[block, 1], floats[block, 2], floats[block, 3] = xlo, xhi, ylo, yhi
        floats[block, 4], floats[block, 5], floats[block, 6], floats[block, 7] = zlo, zhi, glo, ghi
    return bad_coords, bad_counts

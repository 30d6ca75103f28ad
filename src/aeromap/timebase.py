"""Time scales and their conversions: the one place aeromap handles time.

Internal scale: **GPS time**, float64 seconds since the GPS epoch
(1980-01-06 00:00:00 UTC), no leap seconds. Names: ``t_gps``.

Other scales met at the boundaries:

- ``unix`` / UTC: POSIX seconds since 1970-01-01 UTC (leap seconds not counted,
  as POSIX does). GPS - UTC = 19 s - TAI-UTC, from :data:`LEAP_SECONDS`.
- GPS week + time of week (TOW, s), as NovAtel, MIP and RTKLIB write them.
- Calendar strings ``yyyy/mm/dd hh:mm:ss.sss`` in GPST, UTC or JST (RTKLIB).
- Lidar: microseconds past the top of the UTC hour (``t_toh``), placed in an hour
  from a reference time (GPRMC date/time or host clock).
"""

from __future__ import annotations

import numba as nb
import numpy as np

GPS_EPOCH_UNIX = 315964800  # 1980-01-06T00:00:00Z as POSIX seconds
SECONDS_PER_WEEK = 604800
JST_MINUS_UTC_S = 9 * 3600

# (POSIX time from which the offset holds, GPS - UTC in seconds).
# Source: IERS Bulletin C. No leap second is scheduled up to LEAP_TABLE_CHECKED
# (Bulletin C 70, July 2025: none at the end of December 2025). Times after that
# date use the last offset: add a row here when IERS announces one.
LEAP_SECONDS: tuple[tuple[int, int], ...] = (
    (362793600, 1),    # 1981-07-01
    (394329600, 2),    # 1982-07-01
    (425865600, 3),    # 1983-07-01
    (489024000, 4),    # 1985-07-01
    (567993600, 5),    # 1988-01-01
    (631152000, 6),    # 1990-01-01
    (662688000, 7),    # 1991-01-01
    (709948800, 8),    # 1992-07-01
    (741484800, 9),    # 1993-07-01
    (773020800, 10),   # 1994-07-01
    (820454400, 11),   # 1996-01-01
    (867715200, 12),   # 1997-07-01
    (915148800, 13),   # 1999-01-01
    (1136073600, 14),  # 2006-01-01
    (1230768000, 15),  # 2009-01-01
    (1341100800, 16),  # 2012-07-01
    (1435708800, 17),  # 2015-07-01
    (1483228800, 18),  # 2017-01-01
)
LEAP_TABLE_CHECKED = "2026-06-28"

_LEAP_UNIX = np.array([row[0] for row in LEAP_SECONDS], dtype=np.float64)
_LEAP_OFFSET = np.array([0] + [row[1] for row in LEAP_SECONDS], dtype=np.float64)
# The same boundaries expressed in GPS time (the instant the new offset starts).
_LEAP_GPS = _LEAP_UNIX - GPS_EPOCH_UNIX + _LEAP_OFFSET[1:]


def leap_seconds_at_utc(unix):
    """GPS - UTC (s) in force at POSIX time(s) ``unix``."""
    return _LEAP_OFFSET[np.searchsorted(_LEAP_UNIX, np.asarray(unix, dtype=np.float64), side="right")]


def leap_seconds_at_gps(t_gps):
    """GPS - UTC (s) in force at GPS time(s) ``t_gps``."""
    return _LEAP_OFFSET[np.searchsorted(_LEAP_GPS, np.asarray(t_gps, dtype=np.float64), side="right")]


def utc_to_gps(unix):
    """POSIX UTC seconds -> GPS seconds."""
    unix = np.asarray(unix, dtype=np.float64)
    return unix - GPS_EPOCH_UNIX + leap_seconds_at_utc(unix)


def gps_to_utc(t_gps):
    """GPS seconds -> POSIX UTC seconds."""
    t_gps = np.asarray(t_gps, dtype=np.float64)
    return t_gps + GPS_EPOCH_UNIX - leap_seconds_at_gps(t_gps)


def week_tow_to_gps(week, tow):
    """GPS week number and time of week (s) -> GPS seconds."""
    return np.asarray(week, dtype=np.float64) * SECONDS_PER_WEEK + np.asarray(tow, dtype=np.float64)


def gps_to_week_tow(t_gps):
    """GPS seconds -> (week as int64, time of week in s)."""
    t_gps = np.asarray(t_gps, dtype=np.float64)
    week = np.floor(t_gps / SECONDS_PER_WEEK).astype(np.int64)
    return week, t_gps - week * SECONDS_PER_WEEK


def datetime64_to_unix(dt):
    """numpy datetime64 (any unit, read as a UTC-like civil time) -> float seconds since 1970."""
    ns = np.asarray(dt, dtype="datetime64[ns]").astype(np.int64)
    return ns // 1_000_000_000 + (ns % 1_000_000_000) * 1e-9


def unix_to_datetime64(unix):
    """Float seconds since 1970 -> datetime64[ns]."""
    return (np.round(np.asarray(unix, dtype=np.float64) * 1e9)).astype(np.int64).astype("datetime64[ns]")


def civil_to_gps(civil_seconds, scale: str):
    """Seconds since 1970 of a civil calendar reading in ``scale`` -> GPS seconds.

    ``scale`` is ``"GPST"`` (the calendar reading is GPS time), ``"UTC"`` or
    ``"JST"`` (UTC + 9 h), as in RTKLIB solution files.
    """
    civil_seconds = np.asarray(civil_seconds, dtype=np.float64)
    scale = scale.upper()
    if scale == "GPST":
        return civil_seconds - GPS_EPOCH_UNIX
    if scale == "UTC":
        return utc_to_gps(civil_seconds)
    if scale == "JST":
        return utc_to_gps(civil_seconds - JST_MINUS_UTC_S)
    raise ValueError(f"time scale must be GPST, UTC or JST, got {scale!r}")


def gps_to_civil(t_gps, scale: str):
    """GPS seconds -> seconds since 1970 of the calendar reading in ``scale`` (GPST, UTC, JST)."""
    t_gps = np.asarray(t_gps, dtype=np.float64)
    scale = scale.upper()
    if scale == "GPST":
        return t_gps + GPS_EPOCH_UNIX
    if scale == "UTC":
        return gps_to_utc(t_gps)
    if scale == "JST":
        return gps_to_utc(t_gps) + JST_MINUS_UTC_S
    raise ValueError(f"time scale must be GPST, UTC or JST, got {scale!r}")


def place_toh(t_toh, ref_unix):
    """Lidar time past the top of the UTC hour -> POSIX UTC seconds.

    ``t_toh`` (s past the hour, may slightly exceed 3600 near the wrap) is put
    in the hour of ``ref_unix`` (a UTC reference known to within 30 min, e.g.
    the GPRMC date/time or the host clock), then moved one hour back or forth
    when it lands more than half an hour from the reference.
    """
    t_toh = np.asarray(t_toh, dtype=np.float64)
    ref_unix = np.asarray(ref_unix, dtype=np.float64)
    unix = np.floor(ref_unix / 3600.0) * 3600.0 + t_toh
    unix = np.where(unix - ref_unix > 1800.0, unix - 3600.0, unix)
    return np.where(unix - ref_unix < -1800.0, unix + 3600.0, unix)


def toh_to_gps(t_toh, ref_unix):
    """Lidar time past the UTC hour -> GPS seconds, placed from the UTC reference ``ref_unix``."""
    return utc_to_gps(place_toh(t_toh, ref_unix))


def toh_to_gps_by_packet(t_toh, packet, ref_unix, out=None):
    """:func:`toh_to_gps` of returns whose reference is their packet's: ``t_toh[j]`` placed from
    ``ref_unix[packet[j]]`` (one reference per packet), the same float64 operations in one pass
    (into ``out`` if given)."""
    ref_unix = np.asarray(ref_unix, np.float64)
    out = np.empty(len(t_toh)) if out is None else out
    _toh_to_gps_by_packet(np.asarray(t_toh, np.float64), np.asarray(packet), ref_unix,
                          np.floor(ref_unix / 3600.0) * 3600.0, _LEAP_UNIX, _LEAP_OFFSET, out)
    return out


@nb.njit(cache=True, parallel=True)
def _toh_to_gps_by_packet(t_toh, packet, ref_unix, hour_unix, leap_unix, leap_offset, out):
    for j in nb.prange(len(t_toh)):
        ref = ref_unix[packet[j]]
        unix = hour_unix[packet[j]] + t_toh[j]  # place_toh
        if unix - ref > 1800.0:
            unix = unix - 3600.0
        if unix - ref < -1800.0:
            unix = unix + 3600.0
        # utc_to_gps; after the last leap second (the usual case) without a search
        k = len(leap_unix) if unix >= leap_unix[-1] else np.searchsorted(leap_unix, unix, side="right")
        out[j] = unix - GPS_EPOCH_UNIX + leap_offset[k]


def format_gps(t_gps: float) -> str:
    """ISO-8601 UTC text of a GPS time, for people."""
    if not np.isfinite(t_gps):
        return "-"
    return str(unix_to_datetime64(gps_to_utc(t_gps)).astype("datetime64[ms]")) + "Z"

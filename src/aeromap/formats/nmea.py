"""NMEA 0183 sentences: GGA and RMC from any talker, with checksums.

Written here rather than taken from pynmeagps: we need two sentence types,
a parser that never raises on a damaged line, vectorised output columns, and
one call per distinct Velodyne position-packet sentence; the whole module is
smaller than the glue around a general library would be. Other sentence types
are counted by type and skipped.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from aeromap.formats.skips import SkipCounts

GGA_QUALITY = {0: "invalid", 1: "gps", 2: "dgps", 3: "pps", 4: "rtk_fixed", 5: "rtk_float",
               6: "dead_reckoning", 7: "manual", 8: "simulation"}
_SENTENCE = re.compile(rb"\$([A-Z0-9]{2,10}),([^*$\r\n]*)\*([0-9A-Fa-f]{2})")


@dataclass(frozen=True)
class Sentence:
    """One checked GGA or RMC sentence.

    ``tod_s``: UTC time of day (s); ``unix``: full UTC POSIX time when the
    sentence carries a date (RMC), else None; ``valid``: RMC status A / GGA quality > 0;
    ``quality``: GGA fix quality (RMC: -1); heights in m (GGA only, NaN otherwise).
    """

    kind: str
    talker: str
    valid: bool
    tod_s: float
    unix: float | None
    lat_deg: float
    lon_deg: float
    quality: int = -1
    satellites: int = -1
    hdop: float = float("nan")
    alt_msl_m: float = float("nan")
    geoid_sep_m: float = float("nan")
    speed_mps: float = float("nan")
    course_deg: float = float("nan")
    mode: str = ""


def checksum(body: bytes) -> int:
    """XOR of the bytes between ``$`` and ``*``."""
    value = 0
    for byte in body:
        value ^= byte
    return value


def _checksum_ok(raw: bytes, m: re.Match) -> bool:
    return checksum(raw[m.start() + 1:m.start(3) - 1]) == int(m.group(3), 16)


def sentence_type(address: bytes) -> str:
    """``GPRMC`` -> ``RMC``; proprietary addresses (``P...``) -> ``proprietary``."""
    return "proprietary" if address.startswith(b"P") else address[2:].decode()


def _tod(text: str) -> float:
    if len(text) < 6:
        raise ValueError("time")
    hh, mm, ss = int(text[0:2]), int(text[2:4]), float(text[4:])
    if hh > 23 or mm > 59 or ss >= 61:
        raise ValueError("time range")
    return hh * 3600 + mm * 60 + ss


def _angle(text: str, hemi: str, deg_digits: int) -> float:
    if not text:
        return float("nan")
    value = int(text[:deg_digits]) + float(text[deg_digits:]) / 60.0
    if hemi in ("S", "W"):
        return -value
    if hemi not in ("N", "E"):
        raise ValueError("hemisphere")
    return value


def _float(text: str) -> float:
    return float(text) if text else float("nan")


def _date_unix(ddmmyy: str) -> float:
    day, month, yy = int(ddmmyy[0:2]), int(ddmmyy[2:4]), int(ddmmyy[4:6])
    year = 1900 + yy if yy >= 80 else 2000 + yy
    return float(np.datetime64(f"{year:04d}-{month:02d}-{day:02d}", "D").astype("datetime64[s]").astype(np.int64))


def parse_sentence(raw: bytes) -> Sentence | None:
    """A GGA/RMC sentence (bytes, with or without CR LF) -> :class:`Sentence`, or None.

    None means: not a sentence, a bad checksum, another type, or malformed fields.
    """
    m = _SENTENCE.search(raw)
    if m is None or not _checksum_ok(raw, m):
        return None
    address = m.group(1).decode()
    kind, talker = address[2:], address[:2]
    fields = m.group(2).decode("ascii", "replace").split(",")
    try:
        if kind == "RMC" and len(fields) >= 9:
            tod = _tod(fields[0]) if fields[0] else float("nan")
            unix = _date_unix(fields[8]) + tod if fields[8] and fields[0] else None
            knots = _float(fields[6])
            return Sentence("RMC", talker, fields[1] == "A", tod, unix,
                            _angle(fields[2], fields[3], 2), _angle(fields[4], fields[5], 3),
                            speed_mps=knots * 1852.0 / 3600.0, course_deg=_float(fields[7]),
                            mode=fields[11] if len(fields) > 11 else "")
        if kind == "GGA" and len(fields) >= 11:
            tod = _tod(fields[0]) if fields[0] else float("nan")
            quality = int(fields[5]) if fields[5] else 0
            return Sentence("GGA", talker, quality > 0, tod, None,
                            _angle(fields[1], fields[2], 2), _angle(fields[3], fields[4], 3),
                            quality=quality, satellites=int(fields[6]) if fields[6] else -1,
                            hdop=_float(fields[7]), alt_msl_m=_float(fields[8]),
                            geoid_sep_m=_float(fields[10]))
    except (ValueError, IndexError):
        return None
    return None


def format_rmc(unix: float, lat_deg: float, lon_deg: float, *, valid: bool = True, speed_mps: float = 0.0,
               course_deg: float = 0.0, talker: str = "GP", decimals: int = 0) -> bytes:
    """An RMC sentence with checksum and CR LF for a UTC POSIX time and position."""
    unix = round(float(unix), decimals)
    t = np.datetime64(int(np.floor(unix)), "s")
    day = str(t.astype("datetime64[D]"))
    hms = str(t)[11:19].replace(":", "")
    if decimals:
        hms += f"{unix - np.floor(unix):.{decimals}f}"[1:]
    date = day[8:10] + day[5:7] + day[2:4]
    lat_a, lon_a = abs(lat_deg), abs(lon_deg)
    lat = f"{int(lat_a):02d}{(lat_a - int(lat_a)) * 60:07.4f}"
    lon = f"{int(lon_a):03d}{(lon_a - int(lon_a)) * 60:07.4f}"
    body = (f"{talker}RMC,{hms},{'A' if valid else 'V'},{lat},{'N' if lat_deg >= 0 else 'S'},{lon},"
            f"{'E' if lon_deg >= 0 else 'W'},{speed_mps * 3600 / 1852:05.1f},{course_deg:05.1f},{date},,,"
            f"{'A' if valid else 'N'}")
    return f"${body}*{checksum(body.encode()):02X}\r\n".encode()


def format_gga(tod_s: float, lat_deg: float, lon_deg: float, *, quality: int = 1, satellites: int = 10,
               hdop: float = 1.0, alt_msl_m: float = 0.0, geoid_sep_m: float = 0.0, talker: str = "GP") -> bytes:
    """A GGA sentence with checksum and CR LF."""
    hh, rem = divmod(tod_s, 3600)
    mm, ss = divmod(rem, 60)
    lat_a, lon_a = abs(lat_deg), abs(lon_deg)
    body = (f"{talker}GGA,{int(hh):02d}{int(mm):02d}{ss:05.2f},{int(lat_a):02d}{(lat_a - int(lat_a)) * 60:09.6f},"
            f"{'N' if lat_deg >= 0 else 'S'},{int(lon_a):03d}{(lon_a - int(lon_a)) * 60:09.6f},"
            f"{'E' if lon_deg >= 0 else 'W'},{quality},{satellites:02d},{hdop:.1f},{alt_msl_m:.3f},M,"
            f"{geoid_sep_m:.3f},M,,")
    return f"${body}*{checksum(body.encode()):02X}\r\n".encode()


def parse_log(data: bytes) -> tuple[dict, dict, SkipCounts]:
    """An NMEA byte stream -> (gga columns, rmc columns, skips).

    RMC columns: ``t_gps`` (from its date and time), ``valid``, ``lat_deg``, ``lon_deg``,
    ``speed_mps``, ``course_deg``. GGA columns: ``t_utc_tod`` (s of the UTC day),
    ``t_gps`` (dated from the preceding RMC, or the first one; NaN without any), ``quality``,
    ``satellites``, ``hdop``, ``lat_deg``, ``lon_deg``, ``h`` (ellipsoidal = MSL + geoid separation).
    Lines starting with ``#`` (gpsd comments) are skipped silently; others are counted.
    """
    from aeromap.timebase import utc_to_gps

    skipped = SkipCounts()
    gga, rmc = [], []
    last_date_unix = None
    for line in data.splitlines():
        line = line.strip()
        if not line or line.startswith(b"#"):
            continue
        start = line.find(b"$")
        if start < 0:
            skipped.add("garbage")
            skipped.garbage_bytes += len(line)
            continue
        if start > 0:
            skipped.garbage_bytes += start
        sentence = parse_sentence(line[start:])
        if sentence is None:
            m = _SENTENCE.search(line)
            if m is None:
                skipped.add("malformed")
            elif not _checksum_ok(line, m):
                skipped.add("bad_checksum")
            elif sentence_type(m.group(1)) not in ("GGA", "RMC"):
                skipped.add(f"unsupported_{sentence_type(m.group(1))}")
            else:
                skipped.add("malformed")
            continue
        if sentence.kind == "RMC":
            rmc.append(sentence)
            if sentence.unix is not None:
                last_date_unix = sentence.unix - sentence.tod_s
        else:
            date = np.nan
            if last_date_unix is not None and np.isfinite(sentence.tod_s):
                date = last_date_unix
            gga.append((sentence, date))
    rmc_unix = np.array([s.unix if s.unix is not None else np.nan for s in rmc], np.float64)
    rmc_cols = {
        "t_gps": np.where(np.isfinite(rmc_unix), utc_to_gps(np.nan_to_num(rmc_unix)), np.nan),
        "valid": np.array([s.valid for s in rmc], bool),
        "lat_deg": np.array([s.lat_deg for s in rmc], np.float64),
        "lon_deg": np.array([s.lon_deg for s in rmc], np.float64),
        "speed_mps": np.array([s.speed_mps for s in rmc], np.float64),
        "course_deg": np.array([s.course_deg for s in rmc], np.float64),
    }
    tod = np.array([s.tod_s for s, _ in gga], np.float64)
    date = np.array([d for _, d in gga], np.float64)
    # GGAs before the first dated RMC take the date of the first one
    first_date = next((s.unix - s.tod_s for s in rmc if s.unix is not None), np.nan)
    date = np.where(np.isnan(date), first_date, date)
    unix = date + tod
    # a GGA just after midnight dated by an RMC from before it belongs to the next day
    prev = np.concatenate([[np.nan], unix[:-1]])
    unix = np.where(np.isfinite(unix) & (tod < 3600) & (unix < prev - 43200), unix + 86400, unix)
    gga_cols = {
        "t_utc_tod": tod,
        "t_gps": np.where(np.isfinite(unix), utc_to_gps(np.nan_to_num(unix)), np.nan),
        "quality": np.array([s.quality for s, _ in gga], np.int16),
        "satellites": np.array([s.satellites for s, _ in gga], np.int16),
        "hdop": np.array([s.hdop for s, _ in gga], np.float64),
        "lat_deg": np.array([s.lat_deg for s, _ in gga], np.float64),
        "lon_deg": np.array([s.lon_deg for s, _ in gga], np.float64),
        "h": np.array([s.alt_msl_m + s.geoid_sep_m for s, _ in gga], np.float64),
    }
    return gga_cols, rmc_cols, skipped

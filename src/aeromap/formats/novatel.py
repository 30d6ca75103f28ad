"""NovAtel OEM4/OEMV/OEM6/OEM7 logs: binary frames and ASCII logs.

Binary frame: 28-byte header from sync ``AA 44 12`` (header length in byte 3),
body, CRC-32 (reflected 0xEDB88320, init 0, no final xor) over header + body.
ASCII log: ``#NAMEA,header;body*crc8hex`` with the same CRC over the text
between ``#`` and ``*``.

:func:`parse` frames a mixed byte stream (resync after garbage, bad CRC,
truncation), keeps every frame in the ``frames`` table (nothing is lost: unknown
messages stay there as raw frames), and decodes BESTPOS, BESTXYZ, BESTVEL, TIME and
the SPAN INS logs INSPVAX, CORRIMUDATA and INSCOV from both encodings into column
tables. Heights: ``h`` is ellipsoidal (height above MSL + undulation), as aeromap uses
everywhere. SPAN values stay as NovAtel defines them (no frame conversion here):
INSPVAX attitude in degrees (roll about the vehicle's forward y axis, pitch about its
right x axis, azimuth clockwise from north; velocity north/east/up), CORRIMUDATA
increments per IMU sample in the vehicle frame (x right, y forward, z up; rad and
m/s, corrected for biases, gravity and Earth rate), INSCOV 3x3 covariances (row-major)
in the local level frame (x east, y north, z up): position m², attitude deg², velocity
(m/s)². CORRIMUDATA and INSCOV are dated by their own week/seconds fields.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from aeromap.errors import NovatelError
from aeromap.formats.binutil import as_u8, gather_rows, rows_as
from aeromap.formats.skips import SkipCounts
from aeromap.timebase import gps_to_week_tow, week_tow_to_gps

SYNC = b"\xaa\x44\x12"
HEADER_LEN = 28
ID_BESTPOS, ID_RANGE, ID_BESTVEL, ID_TIME, ID_RANGECMP, ID_BESTXYZ = 42, 43, 99, 101, 140, 241
ID_INSCOV, ID_CORRIMUDATA, ID_INSPVAX = 264, 812, 1465
MESSAGE_NAMES = {8: "IONUTC", 41: "RAWEPHEM", 42: "BESTPOS", 43: "RANGE", 48: "SATVIS", 83: "TRACKSTAT",
                 99: "BESTVEL", 101: "TIME", 140: "RANGECMP", 241: "BESTXYZ", 287: "RAWWAASFRAME",
                 723: "GLOEPHEMERIS", 812: "CORRIMUDATA", 1163: "PSRDOP2", 1465: "INSPVAX", 264: "INSCOV"}
MESSAGE_IDS = {v: k for k, v in MESSAGE_NAMES.items()}

SOLUTION_STATUS = {0: "SOL_COMPUTED", 1: "INSUFFICIENT_OBS", 2: "NO_CONVERGENCE", 3: "SINGULARITY",
                   4: "COV_TRACE", 5: "TEST_DIST", 6: "COLD_START", 7: "V_H_LIMIT", 8: "VARIANCE",
                   9: "RESIDUALS", 13: "INTEGRITY_WARNING", 18: "PENDING", 19: "INVALID_FIX",
                   20: "UNAUTHORIZED", 22: "INVALID_RATE"}
POSITION_TYPE = {0: "NONE", 1: "FIXEDPOS", 2: "FIXEDHEIGHT", 4: "FLOATCONV", 5: "WIDELANE", 6: "NARROWLANE",
                 8: "DOPPLER_VELOCITY", 16: "SINGLE", 17: "PSRDIFF", 18: "WAAS", 19: "PROPAGATED",
                 20: "OMNISTAR", 32: "L1_FLOAT", 33: "IONOFREE_FLOAT", 34: "NARROW_FLOAT", 48: "L1_INT",
                 49: "WIDE_INT", 50: "NARROW_INT", 51: "RTK_DIRECT_INS", 52: "INS_SBAS", 53: "INS_PSRSP",
                 54: "INS_PSRDIFF", 55: "INS_RTKFLOAT", 56: "INS_RTKFIXED", 57: "INS_OMNISTAR",
                 58: "INS_OMNISTAR_HP", 59: "INS_OMNISTAR_XP", 64: "OMNISTAR_HP", 65: "OMNISTAR_XP",
                 66: "CDGPS", 68: "PPP_CONVERGING", 69: "PPP", 70: "OPERATIONAL", 71: "WARNING",
                 72: "OUT_OF_BOUNDS", 73: "INS_PPP_CONVERGING", 74: "INS_PPP", 77: "PPP_BASIC_CONVERGING",
                 78: "PPP_BASIC", 79: "INS_PPP_BASIC_CONVERGING", 80: "INS_PPP_BASIC"}
TIME_STATUS = {20: "UNKNOWN", 60: "APPROXIMATE", 80: "COARSEADJUSTING", 100: "COARSE", 120: "COARSESTEERING",
               130: "FREEWHEELING", 140: "FINEADJUSTING", 160: "FINE", 170: "FINEBACKUPSTEERING",
               180: "FINESTEERING", 200: "SATTIME"}
DATUM = {61: "WGS84", 63: "USER"}
CLOCK_STATUS = {0: "VALID", 1: "CONVERGING", 2: "ITERATING", 3: "INVALID"}
UTC_STATUS = {0: "INVALID", 1: "VALID", 2: "WARNING"}
INS_STATUS = {0: "INS_INACTIVE", 1: "INS_ALIGNING", 2: "INS_HIGH_VARIANCE", 3: "INS_SOLUTION_GOOD",
              4: "INS_TEST_ALIGNING", 5: "INS_TEST_SOLUTION_GOOD", 6: "INS_SOLUTION_FREE",
              7: "INS_ALIGNMENT_COMPLETE", 8: "DETERMINING_ORIENTATION", 9: "WAITING_INITIALPOS",
              10: "WAITING_AZIMUTH", 11: "INITIALIZING_BIASES", 12: "MOTION_DETECT", 13: "TIMEOUT",
              14: "WAITING_ALIGNMENTORIENTATION"}
#: INS states whose solution is usable as a reference (good, or aligned and converging)
INS_USABLE = {3, 6, 7}

#: Quality classes for mapping (RTK fixed, float, DGNSS, single)
QUALITY_FIXED = {48, 49, 50, 56, 1}
QUALITY_FLOAT = {32, 33, 34, 55}
QUALITY_DGNSS = {17, 18, 52, 54}


def _inv(d):
    return {v: k for k, v in d.items()}


HEADER_DTYPE = np.dtype([("sync", "u1", (3,)), ("header_len", "u1"), ("msg_id", "<u2"), ("msg_type", "u1"),
                         ("port", "u1"), ("msg_len", "<u2"), ("sequence", "<u2"), ("idle", "u1"),
                         ("time_status", "u1"), ("week", "<u2"), ("ms", "<u4"), ("rx_status", "<u4"),
                         ("reserved", "<u2"), ("sw_version", "<u2")])

BODIES = {
    ID_BESTPOS: np.dtype([("sol_status", "<u4"), ("pos_type", "<u4"), ("lat_deg", "<f8"), ("lon_deg", "<f8"),
                          ("h_msl", "<f8"), ("undulation", "<f4"), ("datum", "<u4"), ("sd_lat", "<f4"),
                          ("sd_lon", "<f4"), ("sd_h", "<f4"), ("station", "S4"), ("diff_age", "<f4"),
                          ("sol_age", "<f4"), ("n_sv", "u1"), ("n_sol_sv", "u1"), ("n_sol_l1", "u1"),
                          ("n_sol_multi", "u1"), ("reserved", "u1"), ("ext_sol_status", "u1"),
                          ("gal_bds_mask", "u1"), ("gps_glo_mask", "u1")]),
    ID_BESTVEL: np.dtype([("sol_status", "<u4"), ("vel_type", "<u4"), ("latency", "<f4"), ("age", "<f4"),
                          ("hor_speed", "<f8"), ("track_deg", "<f8"), ("vert_speed", "<f8"), ("reserved", "<f4")]),
    ID_BESTXYZ: np.dtype([("sol_status", "<u4"), ("pos_type", "<u4"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                          ("sd_x", "<f4"), ("sd_y", "<f4"), ("sd_z", "<f4"), ("vel_status", "<u4"),
                          ("vel_type", "<u4"), ("vx", "<f8"), ("vy", "<f8"), ("vz", "<f8"), ("sd_vx", "<f4"),
                          ("sd_vy", "<f4"), ("sd_vz", "<f4"), ("station", "S4"), ("vel_latency", "<f4"),
                          ("diff_age", "<f4"), ("sol_age", "<f4"), ("n_sv", "u1"), ("n_sol_sv", "u1"),
                          ("n_sol_l1", "u1"), ("n_sol_multi", "u1"), ("reserved", "u1"),
                          ("ext_sol_status", "u1"), ("gal_bds_mask", "u1"), ("gps_glo_mask", "u1")]),
    ID_TIME: np.dtype([("clock_status", "<u4"), ("clock_offset", "<f8"), ("clock_offset_sd", "<f8"),
                       ("utc_offset", "<f8"), ("utc_year", "<u4"), ("utc_month", "u1"), ("utc_day", "u1"),
                       ("utc_hour", "u1"), ("utc_minute", "u1"), ("utc_ms", "<u4"), ("utc_status", "<u4")]),
    ID_INSPVAX: np.dtype([("ins_status", "<u4"), ("pos_type", "<u4"), ("lat_deg", "<f8"), ("lon_deg", "<f8"),
                          ("h_msl", "<f8"), ("undulation", "<f4"), ("north_vel", "<f8"), ("east_vel", "<f8"),
                          ("up_vel", "<f8"), ("roll_deg", "<f8"), ("pitch_deg", "<f8"), ("azimuth_deg", "<f8"),
                          ("sd_lat", "<f4"), ("sd_lon", "<f4"), ("sd_h", "<f4"), ("sd_north_vel", "<f4"),
                          ("sd_east_vel", "<f4"), ("sd_up_vel", "<f4"), ("sd_roll_deg", "<f4"),
                          ("sd_pitch_deg", "<f4"), ("sd_azimuth_deg", "<f4"), ("ext_sol_status", "<u4"),
                          ("time_since_update", "<u2")]),
    ID_CORRIMUDATA: np.dtype([("week", "<u4"), ("seconds", "<f8"), ("pitch_rate", "<f8"), ("roll_rate", "<f8"),
                              ("yaw_rate", "<f8"), ("lateral_acc", "<f8"), ("longitudinal_acc", "<f8"),
                              ("vertical_acc", "<f8")]),
    ID_INSCOV: np.dtype([("week", "<u4"), ("seconds", "<f8"), ("pos_cov", "<f8", (9,)), ("att_cov", "<f8", (9,)),
                         ("vel_cov", "<f8", (9,))]),
}
# which ASCII tokens are enums (name tables), hex, or quoted strings, per field
_ENUM_FIELDS = {"sol_status": SOLUTION_STATUS, "pos_type": POSITION_TYPE, "vel_type": POSITION_TYPE,
                "vel_status": SOLUTION_STATUS, "datum": DATUM, "clock_status": CLOCK_STATUS,
                "utc_status": UTC_STATUS, "ins_status": INS_STATUS}
_HEX_FIELDS = {"reserved", "ext_sol_status", "gal_bds_mask", "gps_glo_mask"}
_LOG_NAMES = {ID_BESTPOS: "bestpos", ID_BESTVEL: "bestvel", ID_BESTXYZ: "bestxyz", ID_TIME: "time",
              ID_INSPVAX: "inspvax", ID_CORRIMUDATA: "corrimudata", ID_INSCOV: "inscov"}
_BODY_TIMED = (ID_CORRIMUDATA, ID_INSCOV)  # dated by their own week/seconds fields


# ------------------------------------------------------------------ CRC and framing

@nb.njit(cache=True)
def _crc_table():
    t = np.empty(256, np.uint32)
    for i in range(256):
        c = np.uint32(i)
        for _ in range(8):
            c = (c >> np.uint32(1)) ^ np.uint32(0xEDB88320) if c & np.uint32(1) else c >> np.uint32(1)
        t[i] = c
    return t


_CRC = _crc_table()


@nb.njit(cache=True)
def _crc(b, start, stop, table):
    c = np.uint32(0)
    for i in range(start, stop):
        c = table[(c ^ np.uint32(b[i])) & np.uint32(0xFF)] ^ (c >> np.uint32(8))
    return c


def crc32(data) -> int:
    """NovAtel CRC-32 of ``data``."""
    b = as_u8(data)
    return int(_crc(b, 0, len(b), _CRC))


@nb.njit(cache=True)
def _hexval(ch):
    if 48 <= ch <= 57:
        return ch - 48
    if 65 <= ch <= 70:
        return ch - 55
    if 97 <= ch <= 102:
        return ch - 87
    return -1


_SK_GARBAGE, _SK_BADCRC, _SK_TRUNC, _SK_ASCII_BAD = 0, 1, 2, 3
_MAX_BODY = 16384


@nb.njit(cache=True)
def _frame(b, table, fill, o_start, o_len, o_kind, sk):
    n = len(b)
    i = 0
    k = 0
    garbage_from = -1
    while i < n:
        ch = b[i]
        if ch == 0xAA and i + 2 < n and b[i + 1] == 0x44 and b[i + 2] == 0x12:
            if i + 10 > n:
                sk[_SK_TRUNC] += 1
                break
            hl = np.int64(b[i + 3])
            ml = np.int64(b[i + 8]) | (np.int64(b[i + 9]) << 8)
            if hl >= 28 and ml <= _MAX_BODY:
                total = hl + ml + 4
                if i + total > n:
                    sk[_SK_TRUNC] += 1
                    if garbage_from < 0:
                        garbage_from = i
                    i += 1
                    continue
                c = _crc(b, i, i + hl + ml, table)
                got = (np.uint32(b[i + total - 4]) | (np.uint32(b[i + total - 3]) << np.uint32(8))
                       | (np.uint32(b[i + total - 2]) << np.uint32(16)) | (np.uint32(b[i + total - 1]) << np.uint32(24)))
                if c == got:
                    if garbage_from >= 0:
                        sk[_SK_GARBAGE] += i - garbage_from
                        garbage_from = -1
                    if fill:
                        o_start[k] = i
                        o_len[k] = total
                        o_kind[k] = 0
                    k += 1
                    i += total
                    continue
                sk[_SK_BADCRC] += 1
        elif ch == 35:  # '#'
            j = i + 1
            lim = min(n, i + 8192)
            while j < lim and b[j] != 42 and b[j] != 10 and b[j] != 35:  # '*', LF, '#'
                j += 1
            if j < lim and b[j] == 42:
                if j + 9 > n:
                    sk[_SK_TRUNC] += 1
                    if garbage_from < 0:
                        garbage_from = i
                    i += 1
                    continue
                want = np.int64(0)
                ok = True
                for q in range(8):
                    h = _hexval(b[j + 1 + q])
                    if h < 0:
                        ok = False
                        break
                    want = want * 16 + h
                if ok and np.int64(_crc(b, i + 1, j, table)) == want:
                    end = j + 9
                    while end < n and (b[end] == 13 or b[end] == 10):
                        end += 1
                    if garbage_from >= 0:
                        sk[_SK_GARBAGE] += i - garbage_from
                        garbage_from = -1
                    if fill:
                        o_start[k] = i
                        o_len[k] = end - i
                        o_kind[k] = 1
                    k += 1
                    i = end
                    continue
                sk[_SK_ASCII_BAD] += 1
        if garbage_from < 0:
            garbage_from = i
        i += 1
    if garbage_from >= 0:
        sk[_SK_GARBAGE] += n - garbage_from
    return k


@dataclass
class NovatelData:
    """Result of :func:`parse`.

    ``frames``: one row per good frame: ``offset``, ``length``, ``ascii`` (bool),
    ``msg_id``, ``t_gps`` (header time; NaN when the week is 0/unknown),
    ``time_status``. ``logs[name]`` for ``bestpos``, ``bestxyz``, ``bestvel``,
    ``time``, ``inspvax``, ``corrimudata``, ``inscov``: column tables with ``t_gps`` and
    the body fields (enums as numbers; INSCOV matrices as (n, 9) columns).
    """

    frames: dict
    logs: dict
    skipped: SkipCounts


def parse(data) -> NovatelData:
    """A NovAtel byte stream (binary and/or ASCII logs) -> :class:`NovatelData`."""
    b = as_u8(data)
    sk = np.zeros(4, np.int64)
    z = np.empty(0, np.int64)
    count = _frame(b, _CRC, False, z, z, z, sk.copy())
    start, length, kind = (np.empty(count, np.int64) for _ in range(3))
    _frame(b, _CRC, True, start, length, kind, sk)
    skipped = SkipCounts()
    skipped.garbage_bytes = int(sk[_SK_GARBAGE])
    skipped.add("bad_crc", int(sk[_SK_BADCRC]))
    skipped.add("truncated", int(sk[_SK_TRUNC]))
    skipped.add("bad_ascii_crc", int(sk[_SK_ASCII_BAD]))

    is_bin = kind == 0
    msg_id = np.full(count, -1, np.int64)
    week = np.zeros(count, np.int64)
    ms = np.zeros(count, np.int64)
    tstat = np.zeros(count, np.int64)
    body_off = np.zeros(count, np.int64)
    body_len = np.zeros(count, np.int64)
    if is_bin.any():
        hdr = rows_as(gather_rows(b, start[is_bin], HEADER_LEN), HEADER_DTYPE)
        msg_id[is_bin] = hdr["msg_id"]
        week[is_bin] = hdr["week"]
        ms[is_bin] = hdr["ms"]
        tstat[is_bin] = hdr["time_status"]
        body_off[is_bin] = start[is_bin] + hdr["header_len"]
        body_len[is_bin] = hdr["msg_len"]
    ascii_rows = {}
    for i in np.flatnonzero(~is_bin):
        text = b[start[i] + 1:start[i] + length[i]].tobytes().split(b"*", 1)[0].decode("ascii", "replace")
        head, _, body = text.partition(";")
        h = head.split(",")
        name = h[0][:-1] if h[0].endswith("A") else h[0]
        msg_id[i] = MESSAGE_IDS.get(name, -2)
        try:
            week[i] = int(h[5])
            ms[i] = round(float(h[6]) * 1000)
            tstat[i] = _inv(TIME_STATUS).get(h[4], 0)
        except (IndexError, ValueError):
            skipped.add("bad_ascii_header")
            continue
        if msg_id[i] in BODIES:
            ascii_rows[i] = body.split(",")
    t_gps = np.where(week > 0, week_tow_to_gps(week, ms / 1000.0), np.nan)
    frames = {"offset": start, "length": length, "ascii": ~is_bin, "msg_id": msg_id, "t_gps": t_gps,
              "time_status": tstat}
    logs = {}
    for mid, dtype in BODIES.items():
        sel_bin = np.flatnonzero(is_bin & (msg_id == mid) & (body_len >= dtype.itemsize))
        short = is_bin & (msg_id == mid) & (body_len < dtype.itemsize)
        skipped.add("short_body", int(short.sum()))
        rows = np.zeros(len(sel_bin) + sum(1 for i in ascii_rows if msg_id[i] == mid), dtype)
        order = list(sel_bin)
        if len(sel_bin):
            rows[:len(sel_bin)] = rows_as(gather_rows(b, body_off[sel_bin], dtype.itemsize), dtype)
        r = len(sel_bin)
        for i, tokens in ascii_rows.items():
            if msg_id[i] != mid:
                continue
            try:
                rows[r] = _ascii_record(tokens, dtype)
            except (ValueError, IndexError, KeyError):
                skipped.add("bad_ascii_body")
                rows = np.delete(rows, r)
                continue
            order.append(i)
            r += 1
        order = np.asarray(order, np.int64)
        sort = np.argsort(start[order], kind="stable") if len(order) else order
        rows, order = rows[sort], order[sort]
        cols = {"t_gps": t_gps[order], "frame": order}
        for name in dtype.names:
            if name == "reserved":
                continue
            cols[name] = rows[name].astype(np.float64) if rows[name].dtype.kind == "f" else rows[name]
        if mid in (ID_BESTPOS, ID_INSPVAX):
            cols["h"] = cols["h_msl"] + cols["undulation"]
        if mid in _BODY_TIMED:
            cols["t_gps"] = np.where(cols["week"] > 0, week_tow_to_gps(cols["week"], cols["seconds"]), np.nan)
        logs[_LOG_NAMES[mid]] = cols
    return NovatelData(frames, logs, skipped)


def _ascii_record(tokens: list, dtype: np.dtype):
    widths = [int(np.prod(dtype[name].shape)) for name in dtype.names]
    if len(tokens) < sum(widths):
        raise ValueError("too few fields")
    values = []
    at = 0
    for name, width in zip(dtype.names, widths):
        kind = dtype[name]
        if kind.shape:
            values.append(tuple(float(t) for t in tokens[at:at + width]))
            at += width
            continue
        tok = tokens[at].strip()
        at += 1
        if name in _ENUM_FIELDS:
            table = _inv(_ENUM_FIELDS[name])
            values.append(table[tok] if tok in table else int(tok))
        elif name in _HEX_FIELDS:
            values.append(int(tok, 16))
        elif kind.kind == "S":
            values.append(tok.strip('"').encode())
        elif kind.kind == "f":
            values.append(float(tok))
        else:
            values.append(int(tok))
    return tuple(values)


# ------------------------------------------------------------------ writing

def serialize_binary(msg_id: int, t_gps, bodies: np.ndarray, *, time_status: int = 180, port: int = 0x20,
                     sw_version: int = 15761) -> bytes:
    """Binary frames for equal-length ``bodies`` ((n, L) uint8 or structured), one per GPS time."""
    body = np.ascontiguousarray(bodies)
    n = len(body)
    body = body.view(np.uint8).reshape(n, -1)
    t = np.asarray(t_gps, np.float64).reshape(-1)
    week, tow = gps_to_week_tow(t)
    ms = np.round(tow * 1000).astype(np.int64)
    hdr = np.zeros(n, HEADER_DTYPE)
    hdr["sync"] = (0xAA, 0x44, 0x12)
    hdr["header_len"] = HEADER_LEN
    hdr["msg_id"] = msg_id
    hdr["port"] = port
    hdr["msg_len"] = body.shape[1]
    hdr["time_status"] = time_status
    hdr["week"] = week
    hdr["ms"] = ms
    hdr["sw_version"] = sw_version
    frames = np.empty((n, HEADER_LEN + body.shape[1] + 4), np.uint8)
    frames[:, :HEADER_LEN] = hdr.view(np.uint8).reshape(n, HEADER_LEN)
    frames[:, HEADER_LEN:-4] = body
    _fill_crc(frames, _CRC)
    return frames.tobytes()


@nb.njit(cache=True)
def _fill_crc(frames, table):
    w = frames.shape[1]
    for i in range(frames.shape[0]):
        row = frames[i]
        c = _crc(row, 0, w - 4, table)
        row[w - 4] = c & 0xFF
        row[w - 3] = (c >> 8) & 0xFF
        row[w - 2] = (c >> 16) & 0xFF
        row[w - 1] = (c >> 24) & 0xFF


def body_records(msg_id: int, columns: dict) -> np.ndarray:
    """Columns (as :func:`parse` returns them) -> structured body records for ``msg_id``."""
    dtype = BODIES[msg_id]
    n = len(next(iter(columns.values())))
    rec = np.zeros(n, dtype)
    for name in dtype.names:
        if name in columns:
            rec[name] = columns[name]
    if msg_id in (ID_BESTPOS, ID_INSPVAX) and "h" in columns and "h_msl" not in columns:
        rec["h_msl"] = np.asarray(columns["h"]) - rec["undulation"]
    if msg_id == ID_BESTPOS and "datum" not in columns:
        rec["datum"] = 61
    return rec


def serialize_ascii(msg_id: int, t_gps: float, record, *, port: str = "COM1", time_status: int = 180) -> bytes:
    """One ASCII log (``#NAMEA,...*crc``) for a structured body record."""
    dtype = BODIES[msg_id]
    week, tow = gps_to_week_tow(t_gps)
    week, tow = int(week), float(tow)
    head = f"{MESSAGE_NAMES[msg_id]}A,{port},0,0.0,{TIME_STATUS.get(time_status, 'UNKNOWN')},{week},{tow:.3f},02000000,0000,15761"
    tokens = []
    for name in dtype.names:
        v = record[name]
        if dtype[name].shape:
            tokens.extend(repr(float(x)) for x in np.ravel(v))
        elif name in _ENUM_FIELDS:
            tokens.append(_ENUM_FIELDS[name].get(int(v), str(int(v))))
        elif name in _HEX_FIELDS:
            tokens.append(f"{int(v):0{2 * dtype[name].itemsize}x}")
        elif dtype[name].kind == "S":
            tokens.append('"' + bytes(v).decode() + '"')
        elif dtype[name].kind == "f":
            tokens.append(repr(float(v)) if dtype[name].itemsize == 8 else repr(float(np.float32(v))))
        else:
            tokens.append(str(int(v)))
    text = head + ";" + ",".join(tokens)
    return f"#{text}*{crc32(text.encode()):08x}\r\n".encode()


def require_frames(data: NovatelData, path: str | None = None) -> NovatelData:
    """Raise :class:`NovatelError` when a stream holds no NovAtel frame at all."""
    if len(data.frames["offset"]) == 0:
        raise NovatelError("at least one OEM4-family frame (AA 44 12 or #...A)", path=path)
    return data

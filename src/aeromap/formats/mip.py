"""MicroStrain MIP binary protocol (3DM-GX4-45): framing, data sets, commands.

Packet: ``75 65 | descriptor set | payload length N | N bytes of fields | checksum a b``.
Field: ``length L (counts itself) | descriptor | L-2 bytes``. All values big-endian.
Checksum: Fletcher-16 variant mod 256 over sync through payload.

:func:`parse` frames a byte stream (resyncing past garbage and bad checksums),
walks the fields, and returns one table per data set (0x80 IMU, 0x81 GNSS,
0x82 estimation filter) plus command replies. :data:`FIELDS` is the one table
of field layouts; the parser and :func:`serialize_data` both use it.
Values leave the parser in SI units (m/s², rad/s, rad, m, Pa); magnetometer in gauss.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba as nb
import numpy as np

from aeromap.errors import MipError
from aeromap.frames import STANDARD_GRAVITY  # MicroStrain's g for accelerometer units
from aeromap.formats.binutil import as_u8, gather_rows, rows_as
from aeromap.formats.skips import SkipCounts
from aeromap.timebase import week_tow_to_gps

SYNC1, SYNC2 = 0x75, 0x65
SET_BASE, SET_3DM, SET_FILTER = 0x01, 0x0C, 0x0D
SET_IMU, SET_GNSS, SET_EF = 0x80, 0x81, 0x82
SET_NAMES = {SET_IMU: "imu", SET_GNSS: "gnss", SET_EF: "filter"}
ACK_FIELD = 0xF1
TICK_S = 16e-6  # internal timestamp tick (62 500 Hz)

# GPS timestamp flags (0x80/0x12)
GPS_TIME_PPS_VALID, GPS_TIME_REFRESH, GPS_TIME_INITIALIZED = 0x01, 0x02, 0x04
GPS_TIME_TOW_VALID, GPS_TIME_WEEK_VALID = 0x08, 0x10

NACK_NAMES = {0x00: "ACK_OK", 0x01: "UNKNOWN_COMMAND", 0x02: "INVALID_CHECKSUM",
              0x03: "INVALID_PARAMETER", 0x04: "COMMAND_FAILED", 0x05: "COMMAND_TIMEOUT",
              0x06: "UNKNOWN_DESCRIPTOR_SET"}
FILTER_STATES = {0: "startup", 1: "init", 2: "running_valid", 3: "running_error"}


@dataclass(frozen=True)
class FieldSpec:
    """One data field: its name and columns ``(name, wire type, count, scale)``.

    A column's value in SI = wire value × scale (scale 1 for integers).
    """

    name: str
    columns: tuple

    @property
    def dtype(self) -> np.dtype:
        return np.dtype([(c[0], c[1]) if c[2] == 1 else (c[0], c[1], (c[2],)) for c in self.columns])

    @property
    def size(self) -> int:
        return self.dtype.itemsize


def _v3(prefix, scale=1.0, valid=False):
    cols = ((f"{prefix}_x", ">f4", 1, scale), (f"{prefix}_y", ">f4", 1, scale), (f"{prefix}_z", ">f4", 1, scale))
    return cols + ((f"{prefix}_valid", ">u2", 1, 1),) if valid else cols


_GPS_TIME = (("gps_tow", ">f8", 1, 1.0), ("gps_week", ">u2", 1, 1), ("gps_flags", ">u2", 1, 1))
_EULER = (("roll", ">f4", 1, 1.0), ("pitch", ">f4", 1, 1.0), ("yaw", ">f4", 1, 1.0))

FIELDS: dict[tuple[int, int], FieldSpec] = {
    # IMU / sensor data set 0x80
    (0x80, 0x04): FieldSpec("scaled_accel", _v3("acc", STANDARD_GRAVITY)),
    (0x80, 0x05): FieldSpec("scaled_gyro", _v3("gyro")),
    (0x80, 0x06): FieldSpec("scaled_mag", _v3("mag")),
    (0x80, 0x07): FieldSpec("delta_theta", _v3("dtheta")),
    (0x80, 0x08): FieldSpec("delta_velocity", _v3("dvel", STANDARD_GRAVITY)),
    (0x80, 0x09): FieldSpec("orientation_matrix", (("m", ">f4", 9, 1.0),)),
    (0x80, 0x0A): FieldSpec("quaternion", (("q", ">f4", 4, 1.0),)),
    (0x80, 0x0C): FieldSpec("euler", _EULER),
    (0x80, 0x0E): FieldSpec("internal_timestamp", (("ticks", ">u4", 1, 1),)),
    (0x80, 0x12): FieldSpec("gps_timestamp", _GPS_TIME),
    (0x80, 0x17): FieldSpec("pressure", (("pressure", ">f4", 1, 100.0),)),
    # GNSS data set 0x81
    (0x81, 0x03): FieldSpec("llh", (("lat_deg", ">f8", 1, 1.0), ("lon_deg", ">f8", 1, 1.0),
                                    ("h", ">f8", 1, 1.0), ("h_msl", ">f8", 1, 1.0),
                                    ("h_acc", ">f4", 1, 1.0), ("v_acc", ">f4", 1, 1.0),
                                    ("llh_flags", ">u2", 1, 1))),
    (0x81, 0x05): FieldSpec("ned_velocity", (("vn", ">f4", 1, 1.0), ("ve", ">f4", 1, 1.0), ("vd", ">f4", 1, 1.0),
                                             ("speed", ">f4", 1, 1.0), ("ground_speed", ">f4", 1, 1.0),
                                             ("heading_deg", ">f4", 1, 1.0), ("speed_acc", ">f4", 1, 1.0),
                                             ("heading_acc_deg", ">f4", 1, 1.0), ("vel_flags", ">u2", 1, 1))),
    (0x81, 0x09): FieldSpec("gps_time", _GPS_TIME),
    (0x81, 0x0B): FieldSpec("fix_info", (("fix_type", "u1", 1, 1), ("num_sv", "u1", 1, 1),
                                         ("fix_flags", ">u2", 1, 1), ("fix_valid", ">u2", 1, 1))),
    # estimation filter data set 0x82
    (0x82, 0x01): FieldSpec("llh", (("lat_deg", ">f8", 1, 1.0), ("lon_deg", ">f8", 1, 1.0),
                                    ("h", ">f8", 1, 1.0), ("llh_valid", ">u2", 1, 1))),
    (0x82, 0x02): FieldSpec("ned_velocity", (("vn", ">f4", 1, 1.0), ("ve", ">f4", 1, 1.0),
                                             ("vd", ">f4", 1, 1.0), ("vel_valid", ">u2", 1, 1))),
    (0x82, 0x03): FieldSpec("quaternion", (("q", ">f4", 4, 1.0), ("q_valid", ">u2", 1, 1))),
    (0x82, 0x05): FieldSpec("euler", _EULER + (("euler_valid", ">u2", 1, 1),)),
    (0x82, 0x06): FieldSpec("gyro_bias", _v3("gyro_bias", valid=True)),
    (0x82, 0x07): FieldSpec("accel_bias", _v3("acc_bias", valid=True)),
    (0x82, 0x08): FieldSpec("pos_uncertainty", (("sd_n", ">f4", 1, 1.0), ("sd_e", ">f4", 1, 1.0),
                                                ("sd_d", ">f4", 1, 1.0), ("sd_pos_valid", ">u2", 1, 1))),
    (0x82, 0x09): FieldSpec("vel_uncertainty", (("sd_vn", ">f4", 1, 1.0), ("sd_ve", ">f4", 1, 1.0),
                                                ("sd_vd", ">f4", 1, 1.0), ("sd_vel_valid", ">u2", 1, 1))),
    (0x82, 0x0A): FieldSpec("euler_uncertainty", (("sd_roll", ">f4", 1, 1.0), ("sd_pitch", ">f4", 1, 1.0),
                                                  ("sd_yaw", ">f4", 1, 1.0), ("sd_euler_valid", ">u2", 1, 1))),
    (0x82, 0x0D): FieldSpec("linear_accel", _v3("lin_acc", valid=True)),
    (0x82, 0x0E): FieldSpec("compensated_rate", _v3("comp_gyro", valid=True)),
    (0x82, 0x10): FieldSpec("status", (("filter_state", ">u2", 1, 1), ("dynamics_mode", ">u2", 1, 1),
                                       ("status_flags", ">u2", 1, 1))),
    (0x82, 0x11): FieldSpec("gps_timestamp", _GPS_TIME),
}
# shared fields (newer firmware) appear in any data set
_SHARED = {
    0xD3: FieldSpec("shared_gps_time", _GPS_TIME),
    0xD5: FieldSpec("reference_time", (("ref_ns", ">u8", 1, 1),)),
    0xD6: FieldSpec("reference_time_delta", (("ref_delta_ns", ">u8", 1, 1),)),
}


def field_spec(desc_set: int, desc: int) -> FieldSpec | None:
    if desc >= 0xD0 and desc_set >= 0x80:
        return _SHARED.get(desc)
    return FIELDS.get((desc_set, desc))


def checksum(data) -> int:
    """MIP checksum of sync through payload -> 16-bit value (a << 8 | b)."""
    d = as_u8(data).astype(np.int64)
    a = np.cumsum(d)
    return int(((a[-1] & 0xFF) << 8) | (a.sum() & 0xFF)) if len(d) else 0


def _checksum_rows(rows: np.ndarray) -> np.ndarray:
    a = np.cumsum(rows.astype(np.int64), axis=1)
    return (((a[:, -1] & 0xFF) << 8) | (a.sum(axis=1) & 0xFF)).astype(np.uint16)


# ------------------------------------------------------------------ framing

_SK_GARBAGE, _SK_BADCK, _SK_TRUNC, _SK_MALFORMED = 0, 1, 2, 3


@nb.njit(cache=True)
def _frame(b, fill, o_start, o_set, o_len, sk):
    n = len(b)
    i = 0
    k = 0
    garbage_from = -1
    while i + 1 < n:
        if b[i] != SYNC1 or b[i + 1] != SYNC2:
            if garbage_from < 0:
                garbage_from = i
            i += 1
            continue
        if i + 4 > n:
            if garbage_from < 0:
                garbage_from = i
            break
        plen = np.int64(b[i + 3])
        total = plen + 6
        if i + total > n:  # a cut-off packet, or a damaged length: look further
            if garbage_from < 0:
                garbage_from = i
            i += 1
            continue
        ca = 0
        cb = 0
        for j in range(i, i + total - 2):
            ca = (ca + b[j]) & 0xFF
            cb = (cb + ca) & 0xFF
        if ca != b[i + total - 2] or cb != b[i + total - 1]:
            sk[_SK_BADCK] += 1
            if garbage_from < 0:
                garbage_from = i
            i += 1
            continue
        # fields must tile the payload exactly
        q = i + 4
        end = i + 4 + plen
        ok = True
        while q < end:
            fl = np.int64(b[q])
            if fl < 2 or q + fl > end:
                ok = False
                break
            q += fl
        if not ok:
            sk[_SK_MALFORMED] += 1
            if garbage_from < 0:
                garbage_from = i
            i += 1
            continue
        if garbage_from >= 0:
            sk[_SK_GARBAGE] += i - garbage_from
            garbage_from = -1
        if fill:
            o_start[k] = i
            o_set[k] = b[i + 2]
            o_len[k] = plen
        k += 1
        i += total
    if garbage_from < 0 and i < n:
        garbage_from = i
    if garbage_from >= 0:
        g = garbage_from
        if n - g >= 2 and b[g] == SYNC1 and b[g + 1] == SYNC2 and (n - g < 4 or g + np.int64(b[g + 3]) + 6 > n):
            sk[_SK_TRUNC] += 1
        sk[_SK_GARBAGE] += n - g
    return k


@nb.njit(cache=True)
def _walk_fields(b, starts, lens, fill, o_pkt, o_desc, o_off, o_len):
    k = 0
    for p in range(len(starts)):
        q = starts[p] + 4
        end = q + lens[p]
        while q < end:
            fl = np.int64(b[q])
            if fill:
                o_pkt[k] = p
                o_desc[k] = b[q + 1]
                o_off[k] = q + 2
                o_len[k] = fl - 2
            k += 1
            q += fl
    return k


@dataclass
class Reply:
    """An ACK/NACK reply: which command it answers, the code, and response fields."""

    desc_set: int
    command: int
    code: int
    fields: list = field(default_factory=list)  # (descriptor, bytes)

    @property
    def ok(self) -> bool:
        return self.code == 0

    @property
    def code_name(self) -> str:
        return NACK_NAMES.get(self.code, f"UNKNOWN_ERROR_0x{self.code:02X}")


@dataclass
class MipData:
    """Result of :func:`parse`.

    ``tables[name]`` for ``imu``, ``gnss``, ``filter`` (and ``set_0xNN`` for other
    data sets holding only shared fields): column dict, one row per packet of that
    set, NaN (floats) / 0 (integers) where a packet lacks a field, ``has_<field>``
    masks, and the time columns ``t_gps`` (from GPS time fields, NaN when its flags
    say invalid), ``t_ref`` (device reference time, s) or ``t_ticks`` (internal clock, s).
    ``packet_offset`` of every packet; ``replies`` in stream order; ``field_counts``
    per (set, descriptor).
    """

    tables: dict
    replies: list
    packet_offset: np.ndarray
    packet_set: np.ndarray
    field_counts: dict
    skipped: SkipCounts


def frame(data) -> tuple[np.ndarray, np.ndarray, np.ndarray, SkipCounts]:
    """Packet start offsets, descriptor sets and payload lengths of the valid packets."""
    b = as_u8(data)
    sk = np.zeros(4, np.int64)
    z = np.empty(0, np.int64)
    count = _frame(b, False, z, z, z, sk.copy())
    start = np.empty(count, np.int64)
    dset = np.empty(count, np.int64)
    plen = np.empty(count, np.int64)
    _frame(b, True, start, dset, plen, sk)
    skipped = SkipCounts()
    skipped.garbage_bytes = int(sk[_SK_GARBAGE])
    skipped.add("bad_checksum", int(sk[_SK_BADCK]))
    skipped.add("truncated", int(sk[_SK_TRUNC]))
    skipped.add("malformed", int(sk[_SK_MALFORMED]))
    return start, dset, plen, skipped


def parse(data) -> MipData:
    """A MIP byte stream -> :class:`MipData`. Never raises on damaged input."""
    b = as_u8(data)
    start, dset, plen, skipped = frame(b)
    z = np.empty(0, np.int64)
    nf = _walk_fields(b, start, plen, False, z, z, z, z)
    f_pkt, f_desc, f_off, f_len = (np.empty(nf, np.int64) for _ in range(4))
    _walk_fields(b, start, plen, True, f_pkt, f_desc, f_off, f_len)
    f_set = dset[f_pkt]
    replies = _replies(b, start, dset, f_pkt, f_desc, f_off, f_len)
    tables = {}
    field_counts = {}
    for s in np.unique(dset[dset >= 0x80]):
        s = int(s)
        pkt_idx = np.flatnonzero(dset == s)
        row_of = np.full(len(start), -1, np.int64)
        row_of[pkt_idx] = np.arange(len(pkt_idx))
        cols: dict = {}
        in_set = f_set == s
        for d in np.unique(f_desc[in_set]):
            d = int(d)
            sel = in_set & (f_desc == d)
            field_counts[(s, d)] = int(sel.sum())
            spec = field_spec(s, d)
            if spec is None:
                skipped.add("unknown_descriptor", int(sel.sum()))
                continue
            good = sel & (f_len == spec.size)
            if (sel & ~good).any():
                skipped.add("bad_field_length", int((sel & ~good).sum()))
            values = rows_as(gather_rows(b, f_off[good], spec.size), spec.dtype)
            rows = row_of[f_pkt[good]]
            _store(cols, spec, values, rows, len(pkt_idx))
        _add_time(cols, s)
        cols["packet_offset"] = start[pkt_idx]
        tables[SET_NAMES.get(s, f"set_0x{s:02X}")] = cols
    for s in np.unique(dset[dset < 0x80]):
        field_counts[(int(s), -1)] = int((dset == s).sum())
    return MipData(tables, replies, start, dset, field_counts, skipped)


def _store(cols: dict, spec: FieldSpec, values: np.ndarray, rows: np.ndarray, n: int) -> None:
    has = np.zeros(n, bool)
    has[rows] = True
    cols[f"has_{spec.name}"] = has
    for name, wire, count, scale in spec.columns:
        v = values[name]
        if wire.endswith(("f4", "f8")):
            out = np.full((n,) + v.shape[1:], np.nan, np.float64)
            out[rows] = v.astype(np.float64) * scale
        else:
            out = np.zeros((n,) + v.shape[1:], np.dtype(wire).newbyteorder("="))
            out[rows] = v
        if count == 1:
            cols[name] = out
        else:
            for j in range(count):
                cols[f"{name}{j + 1}" if name == "m" else f"{name}{j}"] = out[:, j]


# which bits of each set's GPS-time flags mean "time of week valid"
_GPS_TIME_VALID_BITS = {SET_IMU: GPS_TIME_TOW_VALID, SET_GNSS: 0x01, SET_EF: 0xFFFF}


def _add_time(cols: dict, desc_set: int) -> None:
    if "gps_tow" in cols:
        has = next(cols[k] for k in ("has_gps_timestamp", "has_gps_time", "has_shared_gps_time") if k in cols)
        usable = has & ((cols["gps_flags"] & _GPS_TIME_VALID_BITS.get(desc_set, 0xFFFF)) != 0)
        cols["t_gps"] = np.where(usable, week_tow_to_gps(cols["gps_week"], cols["gps_tow"]), np.nan)
    if "ref_ns" in cols:
        cols["t_ref"] = np.where(cols["has_reference_time"], cols["ref_ns"] * 1e-9, np.nan)
    if "ticks" in cols:
        cols["t_ticks"] = np.where(cols["has_internal_timestamp"], cols["ticks"] * TICK_S, np.nan)


def _replies(b, start, dset, f_pkt, f_desc, f_off, f_len) -> list:
    out = []
    cmd_pkts = np.flatnonzero(dset < 0x80)
    if len(cmd_pkts) == 0:
        return out
    for p in cmd_pkts:
        sel = np.flatnonzero(f_pkt == p)
        fields = [(int(f_desc[i]), b[f_off[i]:f_off[i] + f_len[i]].tobytes()) for i in sel]
        if not fields or fields[0][0] != ACK_FIELD or len(fields[0][1]) != 2:
            continue
        out.append(Reply(int(dset[p]), fields[0][1][0], fields[0][1][1], fields[1:]))
    return out


# ------------------------------------------------------------------ building

def build_packet(desc_set: int, fields: list[tuple[int, bytes]]) -> bytes:
    """A packet of ``fields`` (descriptor, data bytes) in ``desc_set`` with its checksum."""
    payload = b"".join(bytes([len(data) + 2, desc]) + data for desc, data in fields)
    if len(payload) > 255:
        raise MipError("a payload of at most 255 bytes", found=f"{len(payload)} bytes")
    body = bytes([SYNC1, SYNC2, desc_set, len(payload)]) + payload
    return body + checksum(body).to_bytes(2, "big")


def serialize_data(desc_set: int, descriptors: list[int], columns: dict) -> bytes:
    """Rows of ``columns`` (SI units, as :func:`parse` returns them) -> n packets.

    Every packet holds the fields ``descriptors`` of ``desc_set``, in that order.
    """
    specs = []
    for d in descriptors:
        spec = field_spec(desc_set, d)
        if spec is None:
            raise MipError(f"a known field of set 0x{desc_set:02X}", found=f"descriptor 0x{d:02X}")
        specs.append((d, spec))
    n = len(next(iter(columns.values())))
    layout = [("sync", "u1", (2,)), ("set", "u1"), ("len", "u1")]
    for i, (d, spec) in enumerate(specs):
        layout += [(f"fl{i}", "u1"), (f"fd{i}", "u1"), (f"f{i}", spec.dtype)]
    dt = np.dtype(layout + [("ck", ">u2")])
    if dt.itemsize - 6 > 255:
        raise MipError("a payload of at most 255 bytes", found=f"{dt.itemsize - 6} bytes")
    out = np.zeros(n, dt)
    out["sync"] = (SYNC1, SYNC2)
    out["set"] = desc_set
    out["len"] = dt.itemsize - 6
    for i, (d, spec) in enumerate(specs):
        out[f"fl{i}"] = spec.size + 2
        out[f"fd{i}"] = d
        for name, wire, count, scale in spec.columns:
            if count == 1:
                v = np.asarray(columns[name])
            else:
                keys = [f"{name}{j + 1}" if name == "m" else f"{name}{j}" for j in range(count)]
                v = np.stack([np.asarray(columns[k]) for k in keys], axis=-1)
            out[f"f{i}"][name] = v / scale if wire.endswith(("f4", "f8")) else v
    raw = out.view(np.uint8).reshape(n, dt.itemsize)
    ck = _checksum_rows(raw[:, :-2])
    raw[:, -2] = ck >> 8
    raw[:, -1] = ck & 0xFF
    return raw.tobytes()


def serialize_imu(accel, gyro, gps_week, gps_tow, gps_flags: int) -> bytes:
    """IMU data packets, one per row: scaled acceleration (m/s², sensor axes), scaled gyro (rad/s)
    and the GPS time stamp (week, time of week s, ``gps_flags``), the fields a recorder logs."""
    n = len(gps_tow)
    return serialize_data(SET_IMU, [0x04, 0x05, 0x12], {
        "acc_x": accel[:, 0], "acc_y": accel[:, 1], "acc_z": accel[:, 2],
        "gyro_x": gyro[:, 0], "gyro_y": gyro[:, 1], "gyro_z": gyro[:, 2],
        "gps_tow": gps_tow, "gps_week": gps_week, "gps_flags": np.full(n, gps_flags)})


# ------------------------------------------------------------------ commands

@dataclass(frozen=True)
class Command:
    """A command: its set, descriptor, argument bytes and a name for messages."""

    name: str
    desc_set: int
    desc: int
    args: bytes = b""
    response_desc: int | None = None

    def packet(self) -> bytes:
        return build_packet(self.desc_set, [(self.desc, self.args)])


FUNCTION_WRITE, FUNCTION_READ, FUNCTION_SAVE, FUNCTION_LOAD, FUNCTION_DEFAULT = 1, 2, 3, 4, 5
STREAM_IMU, STREAM_GNSS, STREAM_EF = 1, 2, 3
DYNAMICS_PORTABLE, DYNAMICS_AUTOMOTIVE, DYNAMICS_AIRBORNE = 1, 2, 3


def cmd_ping() -> Command:
    return Command("ping", SET_BASE, 0x01)


def cmd_set_idle() -> Command:
    return Command("set idle", SET_BASE, 0x02)


def cmd_device_info() -> Command:
    return Command("get device info", SET_BASE, 0x03, response_desc=0x81)


def cmd_resume() -> Command:
    return Command("resume", SET_BASE, 0x06)


def cmd_base_rate(stream: int) -> Command:
    desc, resp = {STREAM_IMU: (0x06, 0x83), STREAM_GNSS: (0x07, 0x84), STREAM_EF: (0x0B, 0x8A)}[stream]
    return Command(f"get {('imu', 'gnss', 'filter')[stream - 1]} base rate", SET_3DM, desc, response_desc=resp)


def cmd_message_format(stream: int, fields: list[tuple[int, int]], function: int = FUNCTION_WRITE) -> Command:
    """Message format for a stream: ``fields`` as (field descriptor, rate decimator)."""
    desc = {STREAM_IMU: 0x08, STREAM_GNSS: 0x09, STREAM_EF: 0x0A}[stream]
    args = bytes([function, len(fields)]) + b"".join(bytes([d]) + int(dec).to_bytes(2, "big") for d, dec in fields)
    return Command(f"set {('imu', 'gnss', 'filter')[stream - 1]} message format", SET_3DM, desc, args)


def cmd_enable_stream(stream: int, enable: bool = True) -> Command:
    return Command(f"{'enable' if enable else 'disable'} {('imu', 'gnss', 'filter')[stream - 1]} stream",
                   SET_3DM, 0x11, bytes([FUNCTION_WRITE, stream, int(enable)]))


def cmd_sensor_to_vehicle_euler(roll: float, pitch: float, yaw: float) -> Command:
    """Sensor-to-vehicle frame rotation (ZYX Euler, rad)."""
    return Command("set sensor-to-vehicle rotation", SET_FILTER, 0x11,
                   bytes([FUNCTION_WRITE]) + np.array([roll, pitch, yaw], ">f4").tobytes())


def cmd_dynamics_mode(mode: int = DYNAMICS_AIRBORNE) -> Command:
    return Command("set vehicle dynamics mode", SET_FILTER, 0x10, bytes([FUNCTION_WRITE, mode]))


def cmd_auto_init(enable: bool = True) -> Command:
    return Command("set filter auto-initialization", SET_FILTER, 0x19, bytes([FUNCTION_WRITE, int(enable)]))


def cmd_reset_filter() -> Command:
    return Command("reset filter", SET_FILTER, 0x01)


def ack_packet(desc_set: int, command: int, code: int = 0, extra: list[tuple[int, bytes]] | None = None) -> bytes:
    """The reply a device sends to a command (used by emulators and tests)."""
    return build_packet(desc_set, [(ACK_FIELD, bytes([command, code]))] + list(extra or []))


def parse_device_info(data: bytes) -> dict:
    """Device-info response field (0x81) -> firmware version and the five strings."""
    if len(data) != 82:
        raise MipError("an 82-byte device-info field", found=f"{len(data)} bytes")
    names = ("model_name", "model_number", "serial_number", "lot_number", "options")
    info = {"firmware_version": int.from_bytes(data[:2], "big")}
    for i, key in enumerate(names):
        info[key] = data[2 + 16 * i:18 + 16 * i].decode("ascii", "replace").strip()
    return info


def device_info_field(firmware: int, model_name: str, model_number: str, serial: str, lot: str = "",
                      options: str = "") -> bytes:
    return firmware.to_bytes(2, "big") + b"".join(
        s.encode()[:16].ljust(16) for s in (model_name, model_number, serial, lot, options))

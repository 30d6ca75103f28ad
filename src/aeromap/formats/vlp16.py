"""Velodyne VLP-16 (and table-compatible HDL-32E, VLP-16 Hi-Res) UDP packets.

Data packets (1206-byte payload, port 2368) decode into per-return arrays;
position packets (512-byte payload, port 8308) into time, PPS status and the
embedded NMEA sentence. Layout, timing and geometry follow
``docs/formats.md`` (our decisions; sources: the VLP-16 manual, velodyne_decoder, the ROS driver).

Sensor frame (as the ROS driver and velodyne_decoder): x towards azimuth 0,
y left, z up; ``x = R cos(w) cos(a)``, ``y = -R cos(w) sin(a)``,
``z = R sin(w) + vertical_offset``, a = azimuth (clockwise), w = elevation.
Return types: 1 strongest, 2 last, 3 both (dual mode, equal returns).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from aeromap.errors import Vlp16Error
from aeromap.formats import nmea
from aeromap.formats.binutil import as_u8, gather_rows
from aeromap.formats.skips import SkipCounts

DATA_PACKET_SIZE = 1206
POSITION_PACKET_SIZE = 512
DATA_PORT = 2368
POSITION_PORT = 8308
BLOCKS = 12
CHANNELS = 32
BLOCK_FLAG = 0xEEFF

MODE_STRONGEST, MODE_LAST, MODE_DUAL = 0x37, 0x38, 0x39
RETURN_STRONGEST, RETURN_LAST, RETURN_BOTH = 1, 2, 3
RETURN_MODE_NAMES = {MODE_STRONGEST: "strongest", MODE_LAST: "last", MODE_DUAL: "dual"}
PRODUCT_NAMES = {0x21: "HDL-32E (or early VLP-16 firmware)", 0x22: "VLP-16", 0x23: "VLP-32A/B",
                 0x24: "VLP-16 Hi-Res", 0x28: "VLP-32C", 0xA1: "VLS-128"}
PPS_NAMES = {0: "absent", 1: "synchronizing", 2: "locked", 3: "error"}
PPS_LOCKED = 2

# position packet offsets
POS_TOH = 198
POS_PPS = 202
POS_NMEA = 206
POS_NMEA_MAX = 128


@dataclass(frozen=True)
class LaserTable:
    """Geometry and firing timing of one sensor model, as data.

    ``firing_offset_us[laser]`` is the firing time within its sequence;
    a block holds ``32 // lasers`` sequences of ``sequence_us`` each.
    """

    name: str
    elevation_deg: tuple
    vertical_offset_m: tuple
    firing_offset_us: tuple
    sequence_us: float
    product_ids: tuple
    azimuth_offset_deg: tuple | None = None
    distance_resolution_m: float = 0.002

    @property
    def lasers(self) -> int:
        return len(self.elevation_deg)

    @property
    def sequences_per_block(self) -> int:
        return CHANNELS // self.lasers

    @property
    def block_us(self) -> float:
        return self.sequences_per_block * self.sequence_us

    @property
    def ring(self) -> np.ndarray:
        """Ring number of each laser: its rank by elevation (0 = lowest)."""
        return np.argsort(np.argsort(self.elevation_deg, kind="stable"), kind="stable").astype(np.uint8)

    def channel_offset_us(self) -> np.ndarray:
        """Firing time of each of the 32 channels from the block start (µs)."""
        c = np.arange(CHANNELS)
        return (c // self.lasers) * self.sequence_us + np.asarray(self.firing_offset_us)[c % self.lasers]

    def firing_table_us(self, dual: bool) -> np.ndarray:
        """(12, 32) firing times from the packet timestamp (µs) for a return mode."""
        k = np.arange(BLOCKS)
        block_start = (k // 2 if dual else k) * self.block_us
        return block_start[:, None] + self.channel_offset_us()[None, :]


_VLP16_ELEV = (-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15)
_HIRES_ELEV = (-10.0, 0.67, -8.67, 2.0, -7.33, 3.33, -6.0, 4.67, -4.67, 6.0, -3.33, 7.33, -2.0,
               8.67, -0.67, 10.0)
_HDL32_ELEV = (-30.67, -9.33, -29.33, -8.0, -28.0, -6.67, -26.67, -5.33, -25.33, -4.0, -24.0, -2.67,
               -22.67, -1.33, -21.33, 0.0, -20.0, 1.33, -18.67, 2.67, -17.33, 4.0, -16.0, 5.33,
               -14.67, 6.67, -13.33, 8.0, -12.0, 9.33, -10.67, 10.67)
# Vertical offset of each VLP-16 beam origin: focal distance 41.91 mm x tan(-elevation)
# (velodyne_decoder; matches the manual's table to 0.05 mm). Applied for the Hi-Res too,
# which shares the optical layout; the HDL-32E has none.
_FOCAL_M = 0.04191


def _voff(elev):
    return tuple(float(v) for v in _FOCAL_M * np.tan(-np.radians(elev)))


MODELS: dict[str, LaserTable] = {
    "VLP-16": LaserTable("VLP-16", _VLP16_ELEV, _voff(_VLP16_ELEV),
                         tuple(2.304 * i for i in range(16)), 55.296, (0x22, 0x21)),
    "VLP-16-HiRes": LaserTable("VLP-16-HiRes", _HIRES_ELEV, _voff(_HIRES_ELEV),
                               tuple(2.304 * i for i in range(16)), 55.296, (0x24,)),
    # HDL-32E fires laser pairs together every 1.152 µs; 40 slots make 46.08 µs.
    "HDL-32E": LaserTable("HDL-32E", _HDL32_ELEV, (0.0,) * 32,
                          tuple(1.152 * (i // 2) for i in range(32)), 46.08, (0x21,)),
}


ROTATION_HZ = (5.0, 20.0)  # the spin rates VLP-16 and HDL-32E can be set to


def model_for(product_id: int, packet_period_us: float | None = None,
              block_step_deg: float | None = None) -> LaserTable:
    """Choose the laser table from a product id; 0x21 is decided by the packet period.

    Early VLP-16 firmware writes 0x21 (the HDL-32E's id). A VLP-16 packet spans
    24 sequences of 55.296 µs (1327 µs), an HDL-32E packet 12 of 46.08 µs (553 µs).
    A single packet has no period: its azimuth step per block decides when only one model
    can make it at a spin rate of 5-20 Hz (VLP-16 0.20-0.80°, HDL-32E 0.08-0.33°).
    """
    if product_id == 0x21:
        if packet_period_us is not None:
            return MODELS["VLP-16"] if packet_period_us > 900 else MODELS["HDL-32E"]
        fits = [name for name in ("VLP-16", "HDL-32E") if block_step_deg is not None and
                _step_range(MODELS[name])[0] * 0.98 <= block_step_deg <= _step_range(MODELS[name])[1] * 1.02]
        if len(fits) == 1:
            return MODELS[fits[0]]
        raise Vlp16Error("several data packets, or --model, to tell a VLP-16 from an HDL-32E (both write product "
                         "id 0x21)", found=f"one packet with an azimuth step of {block_step_deg} deg per block")
    for table in (MODELS["VLP-16"], MODELS["VLP-16-HiRes"]):
        if product_id == table.product_ids[0]:
            return table
    raise Vlp16Error("a product id of a supported sensor (0x21, 0x22, 0x24)", found=f"0x{product_id:02X}")


def _step_range(table: LaserTable) -> tuple[float, float]:
    return tuple(360.0 * f * table.block_us * 1e-6 for f in ROTATION_HZ)


def block_step_deg(buf, offset: int) -> float | None:
    """Median azimuth step (deg) between the firing blocks of one data packet (dual mode:
    between block pairs); None when the blocks do not advance."""
    b = as_u8(buf)
    az = gather_rows(b, offset + 2 + 100 * np.arange(BLOCKS), 2).astype(np.int64)
    az = az[:, 0] | (az[:, 1] << 8)
    if b[offset + 1204] == MODE_DUAL:
        az = az[::2]
    step = np.diff(az) % 36000
    step = step[step > 0]
    return float(np.median(step)) / 100.0 if len(step) else None


# ------------------------------------------------------------------ decoding

@nb.njit(cache=True)
def _block_gaps(buf, o, dual, gaps):
    """Azimuth step (0.01 deg) over one block duration, per block."""
    step = 2 if dual else 1
    last_good = -1
    for k in range(BLOCKS):
        if k + step < BLOCKS:
            a0 = np.int64(buf[o + 100 * k + 2]) | (np.int64(buf[o + 100 * k + 3]) << 8)
            a1 = np.int64(buf[o + 100 * (k + step) + 2]) | (np.int64(buf[o + 100 * (k + step) + 3]) << 8)
            g = (a1 - a0) % 36000
            if g <= 1000:
                last_good = g
                gaps[k] = g
            else:
                gaps[k] = -1
        else:
            gaps[k] = -1
    # fill the missing (last block(s), glitches) with the nearest good gap
    for k in range(BLOCKS):
        if gaps[k] < 0:
            gaps[k] = last_good if last_good >= 0 else 0
    for k in range(BLOCKS - 1, -1, -1):
        if gaps[k] < 0:
            gaps[k] = 0


@nb.njit(cache=True)
def _packet_ok(buf, o):
    for k in range(BLOCKS):
        if buf[o + 100 * k] != 0xFF or buf[o + 100 * k + 1] != 0xEE:
            return 1
    m = buf[o + 1204]
    if m != 0x37 and m != 0x38 and m != 0x39:
        return 2
    return 0


@nb.njit(cache=True, inline="always")
def _dist(buf, at):
    return np.int64(buf[at]) | (np.int64(buf[at + 1]) << 8)


@nb.njit(cache=True, parallel=True)
def _count(buf, offsets, min_raw, max_raw, keep_zero, status, counts):
    for p in nb.prange(len(offsets)):
        o = offsets[p]
        status[p] = _packet_ok(buf, o)
        counts[p] = 0
        if status[p] != 0:
            continue
        dual = buf[o + 1204] == 0x39
        total = 0
        for k in range(BLOCKS):
            b = o + 100 * k + 4
            for c in range(CHANNELS):
                d = _dist(buf, b + 3 * c)
                if dual and (k % 2 == 1) and d == _dist(buf, b - 100 + 3 * c):
                    continue
                if d == 0:
                    if keep_zero:
                        total += 1
                elif d >= min_raw and d <= max_raw:
                    total += 1
        counts[p] = total


@nb.njit(cache=True, parallel=True)
def _decode(buf, offsets, status, starts, gaps_all, min_raw, max_raw, keep_zero, res, lasers, tab_single, tab_dual,
            block_us, el, cos_el, sin_el, voff, ring, az_off_rad,
            o_t, o_az, o_el, o_d, o_int, o_laser, o_ring, o_rt, o_x, o_y, o_z, o_pkt, o_rn, o_nr):
    cdeg = np.pi / 18000.0
    for p in nb.prange(len(offsets)):
        if status[p] != 0:
            continue
        gaps = gaps_all[p]
        n = starts[p]
        o = offsets[p]
        toh_s = (np.int64(buf[o + 1200]) | (np.int64(buf[o + 1201]) << 8) | (np.int64(buf[o + 1202]) << 16)
                 | (np.int64(buf[o + 1203]) << 24)) * 1e-6
        mode = buf[o + 1204]
        dual = mode == 0x39
        tab = tab_dual if dual else tab_single
        _block_gaps(buf, o, dual, gaps)
        single_rt = 1 if mode == 0x37 else 2
        for k in range(BLOCKS):
            b = o + 100 * k
            az0 = (np.int64(buf[b + 2]) | (np.int64(buf[b + 3]) << 8)) * cdeg
            ca0, sa0 = np.cos(az0), np.sin(az0)
            rate = gaps[k] * cdeg / block_us  # rad per µs
            base = tab[k, 0]  # channel 0 fires at the block start
            for c in range(CHANNELS):
                d = _dist(buf, b + 4 + 3 * c)
                rt = single_rt
                rn, nr = 1, 1  # return number and number of returns of this pulse
                if dual:
                    if k % 2 == 1:  # strongest (or second strongest): earlier than the last
                        partner = _dist(buf, b - 100 + 4 + 3 * c)
                        if d == partner:
                            continue
                        rt = 1
                        if partner != 0:
                            nr = 2
                    else:
                        partner = _dist(buf, b + 104 + 3 * c)
                        rt = 3 if partner == d else 2
                        if partner != d and partner != 0:
                            rn, nr = 2, 2
                if d == 0:
                    rn, nr = 0, 0
                if d == 0:
                    if not keep_zero:
                        continue
                elif d < min_raw or d > max_raw:
                    continue
                laser = c % lasers
                # azimuth = az0 + delta with |delta| < 0.02 rad: angle addition with a
                # 5th-order series for cos/sin(delta) (error < 1e-11)
                delta = rate * (tab[k, c] - base) + az_off_rad[laser]
                d2 = delta * delta
                cd = 1.0 - d2 * (0.5 - d2 / 24.0)
                sd = delta * (1.0 - d2 * (1.0 / 6.0 - d2 / 120.0))
                ca = ca0 * cd - sa0 * sd
                sa = sa0 * cd + ca0 * sd
                az = az0 + delta
                if az >= 2 * np.pi:
                    az -= 2 * np.pi
                elif az < 0:
                    az += 2 * np.pi
                r = d * res
                xy = r * cos_el[laser]
                o_t[n] = toh_s + tab[k, c] * 1e-6
                o_az[n] = az
                o_el[n] = el[laser]
                o_d[n] = r
                o_int[n] = buf[b + 6 + 3 * c]
                o_laser[n] = laser
                o_ring[n] = ring[laser]
                o_rt[n] = rt
                o_x[n] = xy * ca
                o_y[n] = -xy * sa
                o_z[n] = r * sin_el[laser] + voff[laser]
                o_pkt[n] = p
                o_rn[n] = rn
                o_nr[n] = nr
                n += 1


RETURN_DTYPES = {"t_toh": np.float64, "azimuth": np.float32, "elevation": np.float32, "distance": np.float32,
                 "intensity": np.uint8, "laser_id": np.uint8, "ring": np.uint8, "return_type": np.uint8,
                 "x": np.float32, "y": np.float32, "z": np.float32, "packet": np.int64,
                 "return_number": np.uint8, "number_of_returns": np.uint8}
RETURN_COLUMNS = tuple(RETURN_DTYPES)


def decode_data(buf, offsets, table: LaserTable, *, min_range: float = 0.0, max_range: float = 1e9,
                keep_zero: bool = False, alloc=None) -> tuple[dict, SkipCounts]:
    """Decode data packets found at ``offsets`` in ``buf`` into per-return columns.

    Columns: ``t_toh`` (float64 s past the UTC hour, the return's own firing time),
    ``azimuth``/``elevation`` (rad), ``distance`` (m), ``intensity`` (reflectivity byte),
    ``laser_id``, ``ring``, ``return_type``, ``x``/``y``/``z`` (m, sensor frame),
    ``packet`` (index into ``offsets``) and, per emitted pulse as LAS counts them,
    ``return_number`` / ``number_of_returns``: 1 of 1 in single-return modes and for a dual-mode
    pulse whose two echoes coincide (or whose other echo is empty), else the strongest (earlier)
    echo 1 of 2 and the last 2 of 2; 0 of 0 for kept zero-distance slots. Zero distances are dropped unless ``keep_zero``;
    other returns outside [min_range, max_range] m are dropped. ``alloc(name, n, dtype)``: where
    the columns go (default: new arrays).
    """
    b = as_u8(buf)
    offsets = np.asarray(offsets, np.int64)
    if len(offsets) and offsets.max() + DATA_PACKET_SIZE > len(b):
        raise Vlp16Error(f"{DATA_PACKET_SIZE}-byte data packets", found="a packet past the buffer end")
    res = table.distance_resolution_m
    min_raw = max(1, int(np.ceil(min_range / res - 1e-9)))
    max_raw = int(min(np.floor(max_range / res + 1e-9), 65535))
    status = np.empty(len(offsets), np.int8)
    counts = np.empty(len(offsets), np.int64)
    _count(b, offsets, min_raw, max_raw, keep_zero, status, counts)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    total = int(starts[-1])
    alloc = alloc or (lambda name, n, dtype: np.empty(n, dtype))
    cols = {k: alloc(k, total, dtype) for k, dtype in RETURN_DTYPES.items()}
    el = np.radians(np.asarray(table.elevation_deg, np.float64))
    az_off = np.radians(np.asarray(table.azimuth_offset_deg or (0.0,) * table.lasers, np.float64))
    _decode(b, offsets, status, starts, np.empty((len(offsets), BLOCKS), np.int64), min_raw, max_raw, keep_zero,
            res, table.lasers,
            table.firing_table_us(False), table.firing_table_us(True), table.block_us,
            el, np.cos(el), np.sin(el), np.asarray(table.vertical_offset_m, np.float64), table.ring, az_off,
            *(cols[k] for k in RETURN_COLUMNS))
    skipped = SkipCounts()
    skipped.add("bad_block_flag", int((status == 1).sum()))
    skipped.add("unknown_return_mode", int((status == 2).sum()))
    return cols, skipped


def packet_header(buf, offsets) -> dict:
    """Per data packet: ``toh_us`` (uint32), ``return_mode`` and ``product_id`` bytes."""
    b = as_u8(buf)
    tail = gather_rows(b, np.asarray(offsets, np.int64) + 1200, 6)
    return {"toh_us": np.ascontiguousarray(tail[:, :4]).view("<u4").reshape(-1),
            "return_mode": tail[:, 4].copy(), "product_id": tail[:, 5].copy()}


def decode_position(buf, offsets) -> tuple[dict, SkipCounts]:
    """Position packets -> columns.

    ``t_toh`` (s past the hour), ``pps`` (0 absent .. 3 error), ``nmea_ok``
    (a sentence with a good checksum), ``rmc_valid`` (GPRMC, checksum OK,
    status A), ``rmc_unix`` (UTC POSIX time the RMC states, NaN without one),
    ``lat_deg``/``lon_deg`` (NaN without a fix) and ``sentence`` (bytes, S128).
    Parsing is done once per distinct sentence: the lidar repeats each for a second.
    """
    b = as_u8(buf)
    offsets = np.asarray(offsets, np.int64)
    n = len(offsets)
    head = gather_rows(b, offsets + POS_TOH, 5)
    text = np.ascontiguousarray(gather_rows(b, offsets + POS_NMEA, POS_NMEA_MAX)).view(f"S{POS_NMEA_MAX}").reshape(-1)
    uniq, inverse = np.unique(text, return_inverse=True)
    parsed = [nmea.parse_sentence(s.split(b"\x00", 1)[0].strip()) for s in uniq]
    skipped = SkipCounts()
    ok = np.array([p is not None for p in parsed], bool)
    is_rmc = np.array([p is not None and p.kind == "RMC" for p in parsed], bool)
    valid = np.array([p is not None and p.kind == "RMC" and p.valid for p in parsed], bool)
    unix = np.array([p.unix if p is not None and p.unix is not None else np.nan for p in parsed], np.float64)
    lat = np.array([p.lat_deg if p is not None else np.nan for p in parsed], np.float64)
    lon = np.array([p.lon_deg if p is not None else np.nan for p in parsed], np.float64)
    empty = np.array([len(s.strip(b"\x00")) == 0 for s in uniq], bool)
    skipped.add("no_nmea", int(empty[inverse].sum()))
    skipped.add("bad_nmea", int((~ok & ~empty)[inverse].sum()))
    cols = {
        "t_toh": np.ascontiguousarray(head[:, :4]).view("<u4").reshape(-1) * 1e-6,
        "pps": head[:, 4].copy(),
        "nmea_ok": ok[inverse] if n else np.zeros(0, bool),
        "rmc": is_rmc[inverse] if n else np.zeros(0, bool),
        "rmc_valid": valid[inverse] if n else np.zeros(0, bool),
        "rmc_unix": unix[inverse] if n else np.zeros(0),
        "lat_deg": lat[inverse] if n else np.zeros(0),
        "lon_deg": lon[inverse] if n else np.zeros(0),
        "sentence": text,
    }
    return cols, skipped


# ------------------------------------------------------------------ encoding

def serialize_data(azimuth_cdeg, distance_raw, reflectivity, toh_us, *, return_mode: int = MODE_STRONGEST,
                   product_id: int = 0x22) -> np.ndarray:
    """Raw fields -> (n, 1206) uint8 data packets.

    ``azimuth_cdeg`` (n, 12) in 0.01 deg, ``distance_raw`` (n, 12, 32) in the
    distance unit (2 mm), ``reflectivity`` (n, 12, 32), ``toh_us`` (n,) µs past the hour.
    """
    az = np.asarray(azimuth_cdeg, np.uint16)
    n = az.shape[0]
    blocks = np.zeros((n, BLOCKS), dtype=[("flag", "<u2"), ("az", "<u2"),
                                          ("ret", [("d", "<u2"), ("r", "u1")], (CHANNELS,))])
    blocks["flag"] = BLOCK_FLAG
    blocks["az"] = az
    blocks["ret"]["d"] = np.asarray(distance_raw, np.uint16)
    blocks["ret"]["r"] = np.asarray(reflectivity, np.uint8)
    out = np.empty((n, DATA_PACKET_SIZE), np.uint8)
    out[:, :1200] = blocks.view(np.uint8).reshape(n, 1200)
    out[:, 1200:1204] = np.asarray(toh_us, "<u4").reshape(n, 1).view(np.uint8)
    out[:, 1204] = np.broadcast_to(np.asarray(return_mode, np.uint8), (n,))
    out[:, 1205] = product_id
    return out


def serialize_position(toh_us, pps, sentences) -> np.ndarray:
    """(n,) µs past the hour, PPS status bytes and NMEA sentences (bytes) -> (n, 512) uint8."""
    toh = np.asarray(toh_us, "<u4").reshape(-1)
    n = len(toh)
    out = np.zeros((n, POSITION_PACKET_SIZE), np.uint8)
    out[:, POS_TOH:POS_TOH + 4] = toh.reshape(n, 1).view(np.uint8)
    out[:, POS_PPS] = np.broadcast_to(np.asarray(pps, np.uint8), (n,))
    if isinstance(sentences, (bytes, str)):
        sentences = [sentences] * n
    sent = np.array([s.encode() if isinstance(s, str) else s for s in sentences], dtype=f"S{POS_NMEA_MAX}")
    if len(sent) != n:
        raise ValueError(f"{n} timestamps but {len(sent)} sentences")
    out[:, POS_NMEA:POS_NMEA + POS_NMEA_MAX] = sent.view(np.uint8).reshape(n, POS_NMEA_MAX)
    return out

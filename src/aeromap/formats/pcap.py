"""libpcap and pcapng captures: packets with capture timestamps and UDP/TCP payloads.

Reading: :func:`scan` walks a uint8 buffer (typically a memory-mapped file)
from a position for at most ``max_packets`` packets and returns
:class:`Packets` (struct-of-arrays: offsets into the buffer, never copies of
the payloads) and the position to resume from, so any capture streams in
bounded memory. Both byte orders, micro- and nanosecond classic pcap, and
pcapng (SHB/IDB/EPB/SPB/OPB with per-interface ``if_tsresol``/``if_tsoffset``)
are read. Damaged records are skipped with a resync scan and counted.

Link layers: Ethernet (with VLAN tags), BSD loopback, raw IP, Linux SLL/SLL2;
network: IPv4 (unfragmented) and IPv6; transport: UDP and TCP.

Writing: :func:`serialize_udp` builds a capture of UDP datagrams (Ethernet +
IPv4 + UDP) in either flavour.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba as nb
import numpy as np

from aeromap.errors import PcapError
from aeromap.formats.binutil import as_u8, u16be, u32, u32be
from aeromap.formats.skips import SkipCounts

MAGIC_US = 0xA1B2C3D4
MAGIC_NS = 0xA1B23C4D
PCAPNG_SHB = 0x0A0D0D0A
PCAPNG_BOM = 0x1A2B3C4D
MAX_RECORD = 262144

LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_IPV6 = 229
LINKTYPE_LINUX_SLL2 = 276
LINKTYPES_DECODED = (LINKTYPE_NULL, LINKTYPE_ETHERNET, LINKTYPE_RAW, LINKTYPE_LINUX_SLL, LINKTYPE_IPV4, LINKTYPE_IPV6,
                     LINKTYPE_LINUX_SLL2)  # the link layers whose IP/UDP/TCP payloads are located

PROTO_UDP = 17
PROTO_TCP = 6

# skip-counter slots used by the compiled walkers
_SK_GARBAGE, _SK_RESYNC, _SK_TRUNC, _SK_BLOCKS = 0, 1, 2, 3


@dataclass
class Packets:
    """Packets found in one scan, as arrays indexed by packet.

    ``ts_ns``: capture time, int64 ns since 1970 (host clock, UTC);
    ``offset``/``caplen``: where the captured frame lies in the buffer;
    ``payload_offset``/``payload_len``: the UDP/TCP payload (-1/0 when none);
    ``proto``: 17 UDP, 6 TCP, 0 other; ``src_port``/``dst_port`` (-1 when none).
    """

    ts_ns: np.ndarray
    offset: np.ndarray
    caplen: np.ndarray
    origlen: np.ndarray
    linktype: np.ndarray
    payload_offset: np.ndarray
    payload_len: np.ndarray
    proto: np.ndarray
    src_port: np.ndarray
    dst_port: np.ndarray
    skipped: SkipCounts = field(default_factory=SkipCounts)

    def __len__(self) -> int:
        return len(self.ts_ns)

    @property
    def t_host(self) -> np.ndarray:
        """Capture time as float64 POSIX seconds."""
        return self.ts_ns / 1e9

    def select(self, mask) -> "Packets":
        return Packets(*(getattr(self, n)[mask] for n in _ARRAYS), skipped=self.skipped)


_ARRAYS = ("ts_ns", "offset", "caplen", "origlen", "linktype", "payload_offset", "payload_len",
           "proto", "src_port", "dst_port")


@dataclass
class ScanState:
    """What a scan needs to resume: flavour, byte order and (pcapng) interfaces."""

    flavour: str  # "pcap" or "pcapng"
    big_endian: bool
    nanosecond: bool = False
    linktype: int = LINKTYPE_ETHERNET
    snaplen: int = MAX_RECORD
    # pcapng: per-interface link type, ticks per second and offset in seconds
    if_linktype: list = field(default_factory=list)
    if_tps: list = field(default_factory=list)
    if_offset_s: list = field(default_factory=list)


def open_capture(buf) -> tuple[ScanState, int]:
    """Read the file header; returns the scan state and the first packet position."""
    b = as_u8(buf)
    if len(b) < 4:
        raise PcapError("a pcap or pcapng header", found=f"{len(b)} bytes", offset=0)
    magic_le = int(b[:4].view("<u4")[0])
    if magic_le == PCAPNG_SHB:
        if len(b) < 12:
            raise PcapError("a pcapng section header block", found="end of data", offset=0)
        bom = int(b[8:12].view("<u4")[0])
        if bom not in (PCAPNG_BOM, 0x4D3C2B1A):
            raise PcapError("pcapng byte-order magic 1A2B3C4D", found=f"{bom:08X}", offset=8)
        return ScanState("pcapng", big_endian=bom != PCAPNG_BOM), 0
    for big in (False, True):
        magic = int(b[:4].view(">u4" if big else "<u4")[0])
        if magic in (MAGIC_US, MAGIC_NS):
            if len(b) < 24:
                raise PcapError("a 24-byte pcap global header", found=f"{len(b)} bytes", offset=0)
            head = b[:24].view(">u4" if big else "<u4")
            snaplen = int(head[4]) or MAX_RECORD
            linktype = int(head[5]) & 0x0FFFFFFF
            return ScanState("pcap", big_endian=big, nanosecond=magic == MAGIC_NS,
                             linktype=linktype, snaplen=min(max(snaplen, 1), MAX_RECORD)), 24
    raise PcapError("pcap magic A1B2C3D4/A1B23C4D or pcapng 0A0D0D0A",
                    found=b[:4].tobytes().hex(), offset=0)


@nb.njit(cache=True)
def _plausible_classic(b, i, big, snaplen, n):
    if i + 16 > n:
        return False
    incl = u32(b, i + 8, big)
    orig = u32(b, i + 12, big)
    frac = u32(b, i + 4, big)
    return incl > 0 and incl <= snaplen and incl <= orig and orig <= MAX_RECORD and frac < 1000000000


@nb.njit(cache=True)
def _walk_classic(b, pos, big, nanos, snaplen, max_packets, fill, o_off, o_ts, o_cap, o_orig, sk):
    """Walk classic records; after damage, resync on a plausible header.

    A resync candidate must have sane lengths and a timestamp within a day of the
    last good record (or, before any, be followed by another sane header).
    """
    n = len(b)
    k = 0
    last_sec = -1
    frac_limit = 1000000000 if nanos else 1000000
    while pos + 16 <= n and k < max_packets:
        incl = u32(b, pos + 8, big)
        orig = u32(b, pos + 12, big)
        frac = u32(b, pos + 4, big)
        sec = u32(b, pos, big)
        ok = incl <= snaplen and incl <= orig and orig <= MAX_RECORD and frac < frac_limit
        if ok and last_sec >= 0 and abs(sec - last_sec) > 86400:
            ok = False
        if ok and pos + 16 + incl > n:
            sk[_SK_TRUNC] += 1
            sk[_SK_GARBAGE] += n - pos
            return n, k
        if not ok:
            sk[_SK_RESYNC] += 1
            j = pos + 1
            while j + 16 <= n:
                if _plausible_classic(b, j, big, snaplen, n) and u32(b, j + 4, big) < frac_limit:
                    nj = j + 16 + u32(b, j + 8, big)
                    if last_sec >= 0:
                        if abs(u32(b, j, big) - last_sec) <= 86400 and nj <= n:
                            break
                    elif nj == n or (nj + 16 <= n and _plausible_classic(b, nj, big, snaplen, n)):
                        break
                j += 1
            if j + 16 > n:
                sk[_SK_GARBAGE] += n - pos
                return n, k
            sk[_SK_GARBAGE] += j - pos
            pos = j
            continue
        if fill:
            o_off[k] = pos + 16
            o_ts[k] = sec * 1000000000 + (frac if nanos else frac * 1000)
            o_cap[k] = incl
            o_orig[k] = orig
        last_sec = sec
        k += 1
        pos += 16 + incl
    if k < max_packets and pos < n:
        sk[_SK_TRUNC] += 1
        sk[_SK_GARBAGE] += n - pos
        pos = n
    return pos, k


@nb.njit(cache=True)
def _block_ok(b, i, big, n):
    if i + 12 > n:
        return False
    length = u32(b, i + 4, big)
    if length < 12 or length % 4 != 0 or i + length > n:
        return False
    return u32(b, i + length - 4, big) == length


@nb.njit(cache=True)
def _walk_ng(b, pos, big, max_blocks, fill, o_pos, o_type, sk):
    """Block walker: returns positions and types of the blocks (bodies parsed later)."""
    n = len(b)
    k = 0
    while pos + 12 <= n and k < max_blocks:
        if not _block_ok(b, pos, big, n):
            sk[_SK_RESYNC] += 1
            j = pos + 4
            while j + 12 <= n:
                t = u32(b, j, big)
                if (t == 6 or t == 1 or t == 3 or t == 5 or t == 0x0A0D0D0A) and _block_ok(b, j, big, n):
                    break
                j += 4
            if j + 12 > n:
                t = u32(b, pos, big)
                if t == 6 or t == 1 or t == 3 or t == 5:
                    sk[_SK_TRUNC] += 1
                sk[_SK_GARBAGE] += n - pos
                return n, k
            sk[_SK_GARBAGE] += j - pos
            pos = j
            continue
        btype = u32(b, pos, big)
        if fill:
            o_pos[k] = pos
            o_type[k] = btype
        k += 1
        pos += u32(b, pos + 4, big)
    if k < max_blocks and pos < n:
        sk[_SK_TRUNC] += 1
        sk[_SK_GARBAGE] += n - pos
        pos = n
    return pos, k


@nb.njit(cache=True)
def _locate_transport(b, off, cap, link, p_off, p_len, proto, sport, dport):
    for i in range(len(off)):
        p_off[i] = -1
        p_len[i] = 0
        proto[i] = 0
        sport[i] = -1
        dport[i] = -1
        o = off[i]
        end = o + cap[i]
        lt = link[i]
        ethertype = -1
        ip = o
        if lt == 1:
            if cap[i] < 14:
                continue
            ethertype = u16be(b, o + 12)
            ip = o + 14
            while (ethertype == 0x8100 or ethertype == 0x88A8) and ip + 4 <= end:
                ethertype = u16be(b, ip + 2)
                ip += 4
        elif lt == 0:
            if cap[i] < 4:
                continue
            fam = np.int64(b[o]) | (np.int64(b[o + 1]) << 8) | (np.int64(b[o + 2]) << 16) | (np.int64(b[o + 3]) << 24)
            if fam > 0xFFFF:
                fam = u32be(b, o)
            ethertype = 0x0800 if fam == 2 else (0x86DD if (fam == 24 or fam == 28 or fam == 30) else -1)
            ip = o + 4
        elif lt == 101 or lt == 228 or lt == 229:
            if cap[i] < 1:
                continue
            v = b[o] >> 4
            ethertype = 0x0800 if v == 4 else (0x86DD if v == 6 else -1)
        elif lt == 113:
            if cap[i] < 16:
                continue
            ethertype = u16be(b, o + 14)
            ip = o + 16
        elif lt == 276:
            if cap[i] < 20:
                continue
            ethertype = u16be(b, o)
            ip = o + 20
        else:
            continue
        if ethertype == 0x0800:
            if ip + 20 > end or (b[ip] >> 4) != 4:
                continue
            ihl = (b[ip] & 15) * 4
            frag = u16be(b, ip + 6)
            if ihl < 20 or (frag & 0x3FFF) != 0:
                continue
            l4 = ip + ihl
            pr = b[ip + 9]
            ip_end = min(end, ip + u16be(b, ip + 2))
        elif ethertype == 0x86DD:
            if ip + 40 > end:
                continue
            pr = b[ip + 6]
            l4 = ip + 40
            ip_end = min(end, l4 + u16be(b, ip + 4))
        else:
            continue
        if pr == 17:
            if l4 + 8 > ip_end:
                continue
            ulen = u16be(b, l4 + 4)
            p_off[i] = l4 + 8
            p_len[i] = max(0, min(ip_end, l4 + ulen) - (l4 + 8))
        elif pr == 6:
            if l4 + 20 > ip_end:
                continue
            doff = (b[l4 + 12] >> 4) * 4
            if doff < 20 or l4 + doff > ip_end:
                continue
            p_off[i] = l4 + doff
            p_len[i] = ip_end - (l4 + doff)
        else:
            continue
        proto[i] = pr
        sport[i] = u16be(b, l4)
        dport[i] = u16be(b, l4 + 2)


def _transport(b, off, cap, link, orig, ts, skipped) -> Packets:
    n = len(off)
    p_off = np.empty(n, np.int64)
    p_len = np.empty(n, np.int64)
    proto = np.empty(n, np.uint8)
    sport = np.empty(n, np.int32)
    dport = np.empty(n, np.int32)
    _locate_transport(b, off, cap, link, p_off, p_len, proto, sport, dport)
    return Packets(ts, off, cap, orig, link, p_off, p_len, proto, sport, dport, skipped)


def _skips_from(sk: np.ndarray) -> SkipCounts:
    s = SkipCounts()
    s.garbage_bytes = int(sk[_SK_GARBAGE])
    s.add("resync", int(sk[_SK_RESYNC]))
    s.add("truncated", int(sk[_SK_TRUNC]))
    return s


def scan(buf, state: ScanState, pos: int, max_packets: int = 1 << 62) -> tuple[Packets, int]:
    """Up to ``max_packets`` packets from ``pos``; returns them and the resume position.

    The resume position equals ``len(buf)`` at the end of the capture.
    """
    b = as_u8(buf)
    sk = np.zeros(4, np.int64)
    if state.flavour == "pcap":
        empty = np.empty(0, np.int64)
        _, count = _walk_classic(b, pos, state.big_endian, state.nanosecond, state.snaplen,
                                    max_packets, False, empty, empty, empty, empty, sk.copy())
        off = np.empty(count, np.int64)
        ts = np.empty(count, np.int64)
        cap = np.empty(count, np.int64)
        orig = np.empty(count, np.int64)
        end, _ = _walk_classic(b, pos, state.big_endian, state.nanosecond, state.snaplen,
                                  max_packets, True, off, ts, cap, orig, sk)
        link = np.full(count, state.linktype, np.int64)
        return _transport(b, off, cap, link, orig, ts, _skips_from(sk)), int(end)
    return _scan_ng(b, state, pos, max_packets, sk)


def _scan_ng(b, state: ScanState, pos: int, max_packets: int, sk) -> tuple[Packets, int]:
    big = state.big_endian
    empty = np.empty(0, np.int64)
    _, nblocks = _walk_ng(b, pos, big, max_packets, False, empty, empty, sk.copy())
    bpos = np.empty(nblocks, np.int64)
    btype = np.empty(nblocks, np.int64)
    end, _ = _walk_ng(b, pos, big, max_packets, True, bpos, btype, sk)
    ends = "<" if not big else ">"
    u4 = np.dtype(ends + "u4")
    skipped = _skips_from(sk)
    # interface and section blocks are rare: handle them in order in Python,
    # then gather every packet block's fields with numpy.
    control = np.flatnonzero((btype == 1) | (btype == PCAPNG_SHB))
    seg_starts = [0] + [int(c) + 1 for c in control]
    chunks = []
    for seg, start in enumerate(seg_starts):
        if seg > 0:
            c = int(control[seg - 1])
            p = int(bpos[c])
            if btype[c] == PCAPNG_SHB:
                bom = int(b[p + 8:p + 12].view("<u4")[0])
                if bom not in (PCAPNG_BOM, 0x4D3C2B1A):
                    skipped.add("bad_section_header")
                else:
                    state.big_endian = bom != PCAPNG_BOM
                    big = state.big_endian
                    ends = ">" if big else "<"
                    u4 = np.dtype(ends + "u4")
                state.if_linktype.clear()
                state.if_tps.clear()
                state.if_offset_s.clear()
            else:
                _read_idb(b, p, big, state)
        stop = int(control[seg]) if seg < len(control) else nblocks
        sel = np.arange(start, stop)
        sel = sel[(btype[sel] == 6) | (btype[sel] == 3) | (btype[sel] == 2)]
        if len(sel) == 0:
            continue
        chunks.append(_gather_ng_packets(b, bpos[sel], btype[sel], u4, state, skipped))
    if not chunks:
        z = np.empty(0, np.int64)
        return _transport(b, z, z, z, z, z, skipped), int(end)
    off, cap, orig, link, ts = (np.concatenate([c[i] for c in chunks]) for i in range(5))
    unknown = link < 0
    if unknown.any():
        skipped.add("unknown_interface", int(unknown.sum()))
        keep = ~unknown
        off, cap, orig, link, ts = off[keep], cap[keep], orig[keep], link[keep], ts[keep]
    return _transport(b, off, cap, link, orig, ts, skipped), int(end)


def _read_idb(b, p, big, state: ScanState) -> None:
    e = ">" if big else "<"
    length = int(b[p + 4:p + 8].view(e + "u4")[0])
    linktype = int(b[p + 8:p + 10].view(e + "u2")[0])
    tps, offset_s = 1_000_000, 0
    q = p + 16
    stop = p + length - 4
    while q + 4 <= stop:
        code = int(b[q:q + 2].view(e + "u2")[0])
        olen = int(b[q + 2:q + 4].view(e + "u2")[0])
        if code == 0:
            break
        val = b[q + 4:q + 4 + olen]
        if code == 9 and olen >= 1:
            r = int(val[0])
            tps = 2 ** (r & 0x7F) if r & 0x80 else 10 ** r
        elif code == 14 and olen >= 8:
            offset_s = int(val[:8].view(e + "i8")[0])
        q += 4 + ((olen + 3) & ~3)
    state.if_linktype.append(linktype)
    state.if_tps.append(tps)
    state.if_offset_s.append(offset_s)


def _gather_ng_packets(b, bpos, btype, u4, state: ScanState, skipped: SkipCounts):
    n_if = len(state.if_linktype)
    blen = _col(b, bpos + 4, u4)
    is_epb = btype != 3
    iface = np.where(is_epb, _col(b, bpos + 8, u4), 0)
    if (btype == 2).any():
        iface = np.where(btype == 2, _col(b, bpos + 8, np.dtype(u4.byteorder + "u2")), iface)
    hi = np.where(is_epb, _col(b, bpos + 12, u4), 0)
    lo = np.where(is_epb, _col(b, bpos + 16, u4), 0)
    cap = np.where(is_epb, _col(b, bpos + 20, u4), 0)
    orig = np.where(is_epb, _col(b, bpos + 24, u4), _col(b, bpos + 8, u4))
    data_off = np.where(is_epb, bpos + 28, bpos + 12)
    cap = np.where(is_epb, cap, np.minimum(orig, blen - 16))
    bad = (data_off + cap > bpos + blen - 4) | (iface >= max(n_if, 1)) | (n_if == 0)
    if bad.any():
        skipped.add("bad_packet_block", int(bad.sum()))
    keep = ~bad
    bpos, iface, hi, lo, cap, orig, data_off = (a[keep] for a in (bpos, iface, hi, lo, cap, orig, data_off))
    lt = np.array(state.if_linktype or [-1], np.int64)[iface]
    tps = np.array(state.if_tps or [1], np.int64)[iface]
    offs = np.array(state.if_offset_s or [0], np.int64)[iface]
    ticks = (hi.astype(np.int64) << 32) | lo.astype(np.int64)
    ts = (ticks // tps) * 1_000_000_000 + ((ticks % tps) * 1_000_000_000) // tps + offs * 1_000_000_000
    return data_off, cap.astype(np.int64), orig.astype(np.int64), lt, ts


def _col(b, at, dtype):
    dtype = np.dtype(dtype)
    rows = b[np.asarray(at, np.int64)[:, None] + np.arange(dtype.itemsize)[None, :]]
    return np.ascontiguousarray(rows).view(dtype).reshape(-1).astype(np.int64)


def read_all(buf) -> tuple[Packets, ScanState]:
    """Every packet of a capture held in memory (small captures, tests)."""
    state, pos = open_capture(buf)
    packets, _ = scan(buf, state, pos)
    return packets, state


def payloads(buf, packets: Packets) -> list[bytes]:
    """The payloads as bytes objects (convenience for tests and small captures)."""
    b = as_u8(buf)
    return [b[o:o + n].tobytes() for o, n in zip(packets.payload_offset, packets.payload_len)]


def flow_streams(buf, packets: Packets) -> list[tuple[tuple[int, int, int], bytes]]:
    """The payload bytes of each flow ((proto, src port, dst port)), in capture order within a
    flow, flows by first appearance: a serial-over-network stream (e.g. a receiver's TCP port)
    read back as the byte stream its device sent (retransmitted segments are not removed)."""
    b = as_u8(buf)
    has = packets.payload_len > 0
    keys = np.stack([packets.proto, packets.src_port, packets.dst_port], 1)[has]
    offsets, lengths = packets.payload_offset[has], packets.payload_len[has]
    if not len(keys):
        return []
    uniq, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    out = []
    for k in np.argsort(first):
        idx = np.flatnonzero(inverse.reshape(-1) == k)
        data = b"".join(b[o:o + n].tobytes() for o, n in zip(offsets[idx], lengths[idx]))
        out.append((tuple(int(v) for v in uniq[k]), data))
    return out


# ---------------------------------------------------------------- writing

@nb.njit(cache=True)
def _fill_udp(out, rec_off, big, nanos, ng, ts_ns, data, data_off, data_len,
              src_ip, dst_ip, sport, dport):
    for i in range(len(rec_off)):
        o = rec_off[i]
        n = data_len[i]
        frame = 42 + n
        if ng:
            blen = 28 + ((frame + 3) & ~3) + 4
            _put32(out, o, 6, big)
            _put32(out, o + 4, blen, big)
            _put32(out, o + 8, 0, big)
            t = ts_ns[i] // 1000 if not nanos else ts_ns[i]
            _put32(out, o + 12, (t >> 32) & 0xFFFFFFFF, big)
            _put32(out, o + 16, t & 0xFFFFFFFF, big)
            _put32(out, o + 20, frame, big)
            _put32(out, o + 24, frame, big)
            _put32(out, o + blen - 4, blen, big)
            f = o + 28
        else:
            sec = ts_ns[i] // 1000000000
            frac = ts_ns[i] % 1000000000
            if not nanos:
                frac //= 1000
            _put32(out, o, sec, big)
            _put32(out, o + 4, frac, big)
            _put32(out, o + 8, frame, big)
            _put32(out, o + 12, frame, big)
            f = o + 16
        # Ethernet: broadcast-ish fixed MACs, IPv4 ethertype
        for k in range(6):
            out[f + k] = 0xFF
            out[f + 6 + k] = 0x60 if k == 0 else (0x76 if k == 1 else 0x88 + k)
        out[f + 12] = 0x08
        out[f + 13] = 0x00
        ip = f + 14
        total = 28 + n
        out[ip] = 0x45
        out[ip + 1] = 0
        out[ip + 2] = (total >> 8) & 0xFF
        out[ip + 3] = total & 0xFF
        out[ip + 4] = (i >> 8) & 0xFF
        out[ip + 5] = i & 0xFF
        out[ip + 6] = 0x40  # don't fragment
        out[ip + 7] = 0
        out[ip + 8] = 64
        out[ip + 9] = 17
        out[ip + 10] = 0
        out[ip + 11] = 0
        for k in range(4):
            out[ip + 12 + k] = (src_ip[i] >> (24 - 8 * k)) & 0xFF
            out[ip + 16 + k] = (dst_ip[i] >> (24 - 8 * k)) & 0xFF
        s = 0
        for k in range(10):
            s += (np.int64(out[ip + 2 * k]) << 8) | np.int64(out[ip + 2 * k + 1])
        while s >> 16:
            s = (s & 0xFFFF) + (s >> 16)
        s = ~s & 0xFFFF
        out[ip + 10] = (s >> 8) & 0xFF
        out[ip + 11] = s & 0xFF
        u = ip + 20
        out[u] = (sport[i] >> 8) & 0xFF
        out[u + 1] = sport[i] & 0xFF
        out[u + 2] = (dport[i] >> 8) & 0xFF
        out[u + 3] = dport[i] & 0xFF
        ulen = 8 + n
        out[u + 4] = (ulen >> 8) & 0xFF
        out[u + 5] = ulen & 0xFF
        out[u + 6] = 0
        out[u + 7] = 0
        d = data_off[i]
        for k in range(n):
            out[u + 8 + k] = data[d + k]


@nb.njit(cache=True, inline="always")
def _put32(out, i, v, big):
    if big:
        out[i] = (v >> 24) & 0xFF
        out[i + 1] = (v >> 16) & 0xFF
        out[i + 2] = (v >> 8) & 0xFF
        out[i + 3] = v & 0xFF
    else:
        out[i] = v & 0xFF
        out[i + 1] = (v >> 8) & 0xFF
        out[i + 2] = (v >> 16) & 0xFF
        out[i + 3] = (v >> 24) & 0xFF


def ip_to_int(ip: str) -> int:
    parts = [int(p) for p in ip.split(".")]
    if len(parts) != 4 or any(not 0 <= p <= 255 for p in parts):
        raise ValueError(f"IPv4 address expected, got {ip!r}")
    return (parts[0] << 24) | (parts[1] << 16) | (parts[2] << 8) | parts[3]


def capture_header(flavour: str = "pcap", *, big_endian: bool = False, nanosecond: bool = False,
                   snaplen: int = 65535) -> bytes:
    """The file header (pcap global header, or pcapng SHB + one Ethernet IDB)."""
    e = ">" if big_endian else "<"
    if flavour == "pcap":
        magic = MAGIC_NS if nanosecond else MAGIC_US
        return np.array([magic], e + "u4").tobytes() + np.array([2, 4], e + "u2").tobytes() + \
            np.array([0, 0, snaplen, LINKTYPE_ETHERNET], e + "u4").tobytes()
    if flavour != "pcapng":
        raise ValueError(f"flavour must be 'pcap' or 'pcapng', got {flavour!r}")
    shb = np.array([PCAPNG_SHB, 28, PCAPNG_BOM], e + "u4").tobytes() + np.array([1, 0], e + "u2").tobytes() \
        + np.array([-1], e + "i8").tobytes() + np.array([28], e + "u4").tobytes()
    opts = b""
    if nanosecond:
        opts = np.array([9, 1], e + "u2").tobytes() + bytes([9, 0, 0, 0]) + np.array([0, 0], e + "u2").tobytes()
    idb_len = 20 + len(opts)
    idb = np.array([1, idb_len], e + "u4").tobytes() + np.array([LINKTYPE_ETHERNET, 0], e + "u2").tobytes() \
        + np.array([snaplen], e + "u4").tobytes() + opts + np.array([idb_len], e + "u4").tobytes()
    return shb + idb


def serialize_udp(ts_ns, payload_list, src_port, dst_port, *, src_ip: str = "192.168.1.201",
                  dst_ip: str = "255.255.255.255", flavour: str = "pcap", big_endian: bool = False,
                  nanosecond: bool = False, header: bool = True) -> bytes:
    """UDP datagrams -> capture bytes (Ethernet/IPv4/UDP), in the order given.

    ``payload_list``: a list of bytes, or a (n, L) uint8 array of equal-length payloads.
    ``src_port``/``dst_port``: scalars or arrays of n. ``header=False`` gives only the
    records, to append to a capture already started with :func:`capture_header`.
    """
    ts_ns = np.asarray(ts_ns, np.int64).reshape(-1)
    n = len(ts_ns)
    if isinstance(payload_list, np.ndarray) and payload_list.ndim == 2:
        if len(payload_list) != n:
            raise ValueError(f"{n} timestamps but {len(payload_list)} payloads")
        data = np.ascontiguousarray(payload_list, dtype=np.uint8).reshape(-1)
        data_len = np.full(n, payload_list.shape[1], np.int64)
    else:
        data_len = np.array([len(p) for p in payload_list], np.int64)
        data = np.frombuffer(b"".join(payload_list), np.uint8)
    if len(data_len) != n:
        raise ValueError(f"{n} timestamps but {len(data_len)} payloads")
    head = capture_header(flavour, big_endian=big_endian, nanosecond=nanosecond) if header else b""
    if n == 0:
        return head
    if (data_len > 65507).any():
        raise ValueError("a UDP payload over 65507 bytes cannot be captured")
    data_off = np.concatenate([[0], np.cumsum(data_len)[:-1]]).astype(np.int64)
    ng = flavour == "pcapng"
    rec_len = (28 + ((42 + data_len + 3) & ~3) + 4) if ng else (16 + 42 + data_len)
    rec_off = np.concatenate([[0], np.cumsum(rec_len)[:-1]]).astype(np.int64)
    out = np.zeros(int(rec_len.sum()), np.uint8)
    sport = np.broadcast_to(np.asarray(src_port, np.int64), (n,)).copy()
    dport = np.broadcast_to(np.asarray(dst_port, np.int64), (n,)).copy()
    sip = np.full(n, ip_to_int(src_ip), np.int64)
    dip = np.full(n, ip_to_int(dst_ip), np.int64)
    _fill_udp(out, rec_off, big_endian, nanosecond, ng, ts_ns, data, data_off, data_len, sip, dip, sport, dport)
    return head + out.tobytes()

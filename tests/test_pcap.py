import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aeromap.errors import PcapError
from aeromap.formats import pcap

from corrupt import truncated

VLP = "vlp16/veloview_vlp16_90deg_50frames.pcap"


def test_real_capture_counts(data_dir):
    buf = np.fromfile(data_dir / VLP, np.uint8)
    packets, state = pcap.read_all(buf)
    assert state.flavour == "pcap" and not state.big_endian and not state.nanosecond
    assert len(packets) == 2269 and packets.skipped.total == 0
    assert ((packets.dst_port == 2368) & (packets.payload_len == 1206)).sum() == 1902
    assert ((packets.dst_port == 8308) & (packets.payload_len == 512)).sum() == 367
    assert np.all(np.diff(packets.ts_ns) >= 0)


def _reference_walk(data: bytes) -> dict:
    """An independent reading of a classic little-endian pcap of Ethernet/IPv4/UDP frames, record by
    record with ``struct`` (no code shared with aeromap.formats.pcap)."""
    import struct

    magic, _, _, _, _, _, link = struct.unpack_from("<IHHiIII", data, 0)
    assert magic == 0xA1B2C3D4 and link == 1
    out = {"offset": [], "ts_ns": [], "caplen": [], "payload_offset": [], "payload_len": [], "dst_port": []}
    pos = 24
    while pos + 16 <= len(data):
        sec, usec, caplen, _ = struct.unpack_from("<IIII", data, pos)
        frame = pos + 16
        ihl = (data[frame + 14] & 15) * 4
        udp = frame + 14 + ihl
        out["offset"].append(frame)
        out["ts_ns"].append(sec * 1_000_000_000 + usec * 1000)
        out["caplen"].append(caplen)
        out["payload_offset"].append(udp + 8)
        out["payload_len"].append(struct.unpack_from(">H", data, udp + 4)[0] - 8)
        out["dst_port"].append(struct.unpack_from(">H", data, udp + 2)[0])
        pos = frame + caplen
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("chunk_packets", [1, 7, 300, 100_000])
def test_chunked_scan_reads_what_an_independent_reader_reads(data_dir, chunk_packets):
    data = (data_dir / VLP).read_bytes()
    ref = _reference_walk(data)
    buf = np.frombuffer(data, np.uint8)
    state, pos = pcap.open_capture(buf)
    parts = []
    while pos < len(buf):
        chunk, pos = pcap.scan(buf, state, pos, chunk_packets)
        parts.append(chunk)
    assert len(ref["offset"]) == 2269
    for key in ref:
        assert np.array_equal(np.concatenate([getattr(p, key) for p in parts]), ref[key]), key


def test_tcp_payloads_are_located(data_dir):
    buf = np.fromfile(data_dir / "novatel/novatel_gps_driver_bestpos-bestvel-psrdop2-sync.pcap", np.uint8)
    packets, _ = pcap.read_all(buf)
    assert len(packets) == 128 and (packets.proto == pcap.PROTO_TCP).any()


def test_not_a_capture_raises():
    with pytest.raises(PcapError, match="pcap magic"):
        pcap.open_capture(b"hello world, not a capture")


payload_lists = st.lists(st.binary(min_size=0, max_size=1500), min_size=1, max_size=30)


@settings(max_examples=60, deadline=None)
@given(payload_lists, st.sampled_from(["pcap", "pcapng"]), st.booleans(), st.booleans(),
       st.integers(0, 2**31), st.integers(1, 65535))
def test_udp_round_trip(payloads, flavour, big, nanos, t0, port):
    ts = t0 * 1_000_000_000 + np.arange(len(payloads)) * 1_234_567
    if not nanos:
        ts = ts // 1000 * 1000
    data = pcap.serialize_udp(ts, payloads, port, 2368, flavour=flavour, big_endian=big, nanosecond=nanos)
    packets, state = pcap.read_all(data)
    assert state.flavour == flavour
    assert pcap.payloads(data, packets) == payloads
    assert np.array_equal(packets.ts_ns, ts)
    assert (packets.src_port == port).all() and (packets.dst_port == 2368).all()
    assert packets.skipped.total == 0 and packets.skipped.garbage_bytes == 0


def _records(data: bytes, header_len: int, n: int, flavour: str) -> list[bytes]:
    packets, _ = pcap.read_all(data)
    starts = list(packets.offset - (28 if flavour == "pcapng" else 16)) + [len(data)]
    return [data[starts[i]:starts[i + 1]] for i in range(n)]


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["pcap", "pcapng"]))
def test_garbage_between_records_loses_nothing(seed, flavour):
    rng = np.random.default_rng(seed)
    payloads = [rng.integers(0, 256, int(rng.integers(20, 300)), dtype=np.uint8).tobytes() for _ in range(25)]
    ts = 1_600_000_000_000_000_000 + np.arange(25) * 1_000_000
    data = pcap.serialize_udp(ts, payloads, 2368, 2368, flavour=flavour)
    header = pcap.capture_header(flavour)
    records = _records(data, len(header), 25, flavour)
    parts = [header]
    for i, rec in enumerate(records):
        if i % 3 == 1:
            junk_len = int(rng.integers(1, 60)) * (4 if flavour == "pcapng" else 1)
            parts.append(rng.integers(0, 256, junk_len, dtype=np.uint8).tobytes())
        parts.append(rec)
    damaged = b"".join(parts)
    packets, _ = pcap.read_all(damaged)
    got = pcap.payloads(damaged, packets)
    assert all(p in got for p in payloads)
    assert packets.skipped.garbage_bytes > 0


@pytest.mark.parametrize("flavour", ["pcap", "pcapng"])
@pytest.mark.parametrize("cut", [1, 7, 30])
def test_truncated_tail(flavour, cut):
    payloads = [bytes([i]) * 100 for i in range(10)]
    data = pcap.serialize_udp(np.arange(10) * 1000, payloads, 1, 2, flavour=flavour)
    header = pcap.capture_header(flavour)
    stream, keep = truncated(_records(data, len(header), 10, flavour), cut)
    packets, _ = pcap.read_all(header + stream)
    assert pcap.payloads(header + stream, packets) == [payloads[i] for i in keep]
    assert packets.skipped.counts["truncated"] == 1


@pytest.mark.parametrize("flavour", ["pcap", "pcapng"])
def test_empty_capture_round_trips(flavour):
    data = pcap.serialize_udp([], np.zeros((0, 10), np.uint8), 1, 2, flavour=flavour)
    packets, _ = pcap.read_all(data)
    assert len(packets) == 0 and packets.skipped.total == 0
    assert pcap.serialize_udp([], [], 1, 2, header=False) == b""

"""Arbitrary bytes never crash a parser: they parse (what is damaged skipped and counted) or raise the
format's one error. And good records hidden in junk are all found again (the parser resyncs), so a
parser that skipped everything, or lost track after garbage, fails here too."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from aeromap.errors import FormatError, RtklibPosError
from aeromap.formats import mip, nmea, novatel, pcap, rtklib_pos, vlp16

junk = st.binary(min_size=0, max_size=4000)
pieces = st.lists(st.binary(min_size=0, max_size=300), min_size=1, max_size=12)


def _mip_packets(n):
    return [mip.build_packet(mip.SET_IMU, [(0x04, np.array([i, -i, 0.5], ">f4").tobytes())]) for i in range(n)]


def _novatel_frames(n):
    t = 1_400_000_000.0 + np.arange(n) * 0.05
    body = novatel.body_records(novatel.ID_BESTPOS, {"lat_deg": np.full(n, 50.1), "lon_deg": np.full(n, 14.4),
                                                     "h_msl": np.arange(n, dtype=np.float64)})
    data = novatel.serialize_binary(novatel.ID_BESTPOS, t, body)
    size = len(data) // n
    return [data[i * size:(i + 1) * size] for i in range(n)]


def _hidden(records, gaps) -> tuple[bytes, list[int]]:
    """The records with junk before each (``gaps`` cycled); returns (stream, offset of each record)."""
    out, offsets = bytearray(), []
    for i, rec in enumerate(records):
        out += gaps[i % len(gaps)]
        offsets.append(len(out))
        out += rec
    return bytes(out), offsets


@settings(max_examples=150, deadline=None)
@given(junk)
def test_mip_and_novatel_accept_anything(data):
    m = mip.parse(data)
    framed = int(sum(data[o + 3] + 6 for o in m.packet_offset))
    assert m.skipped.garbage_bytes + framed <= len(data)  # every byte is in a packet or counted, never both
    n = novatel.parse(data)
    assert n.skipped.garbage_bytes + int(np.sum(n.frames["length"])) <= len(data)


@settings(max_examples=100, deadline=None)
@given(pieces)
def test_mip_packets_in_junk_are_all_found(gaps):
    packets = _mip_packets(10)
    data, offsets = _hidden(packets, gaps)
    found = set(mip.parse(data).packet_offset.tolist())
    assert set(offsets) <= found  # junk may hold a packet by chance, never hide a real one
    acc = mip.parse(data).tables["imu"]["acc_x"]
    assert np.allclose(acc[-10:] / acc[-9], np.arange(10))  # the values too, not only the framing


@settings(max_examples=100, deadline=None)
@given(pieces)
def test_novatel_frames_in_junk_are_all_found(gaps):
    frames = _novatel_frames(8)
    data, offsets = _hidden(frames, gaps)
    parsed = novatel.parse(data)
    assert set(offsets) <= set(np.asarray(parsed.frames["offset"]).tolist())
    assert np.array_equal(np.sort(parsed.logs["bestpos"]["h_msl"])[-8:], np.arange(8.0))


@settings(max_examples=150, deadline=None)
@given(junk)
def test_nmea_accepts_anything(data):
    gga, rmc, skipped = nmea.parse_log(data)
    assert len(gga.get("t_utc_tod", [])) + len(rmc.get("t_gps", [])) <= data.count(b"$")


@settings(max_examples=100, deadline=None)
@given(st.lists(st.binary(max_size=80).filter(lambda b: b"$" not in b and b"\n" not in b and b"\r" not in b),
                min_size=1, max_size=10))
def test_nmea_sentences_between_junk_lines_are_all_found(junk_lines):
    sentences = [nmea.format_gga(36000.0 + i, 50.1, 14.4) for i in range(6)]
    lines = []
    for i, s in enumerate(sentences):
        lines += [junk_lines[i % len(junk_lines)], s.encode() if isinstance(s, str) else s]
    gga, _, _ = nmea.parse_log(b"\r\n".join(lines) + b"\r\n")
    assert np.allclose(gga["t_utc_tod"], 36000.0 + np.arange(6))


@settings(max_examples=100, deadline=None)
@given(st.one_of(junk, st.text(max_size=3000)))
def test_rtklib_raises_only_its_error(data):
    try:
        pos = rtklib_pos.parse(data)
    except RtklibPosError:
        return
    assert len(pos.columns["t_gps"]) > 0 and np.all(np.isfinite(pos.columns["t_gps"]))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.binary(max_size=60).filter(lambda b: len(("x" + b.decode("utf-8", "replace")).splitlines()) == 1),
                min_size=1, max_size=6))
def test_rtklib_solution_lines_among_junk_lines_are_all_read(junk_lines):
    n = 20
    text = rtklib_pos.serialize({"t_gps": 1_400_000_000.0 + np.arange(n), "lat_deg": np.full(n, 50.1),
                                 "lon_deg": np.full(n, 14.4), "h": np.arange(n, dtype=np.float64),
                                 "q": np.ones(n), "ns": np.full(n, 9)})
    text = text.encode() if isinstance(text, str) else text
    lines = text.splitlines()
    body = [ln for ln in lines if not ln.startswith(b"%")]
    mixed = [ln for ln in lines if ln.startswith(b"%")]
    for i, ln in enumerate(body):
        if i % 4 == 2:  # a damaged line now and then (never starting with %, which would be a header)
            mixed.append(b"x" + junk_lines[i % len(junk_lines)])
        mixed.append(ln)
    pos = rtklib_pos.parse(b"\n".join(mixed))
    assert np.allclose(pos.columns["h"], np.arange(n)) and pos.skipped.total == n // 4


@settings(max_examples=150, deadline=None)
@given(st.sampled_from([pcap.capture_header("pcap"), pcap.capture_header("pcapng"),
                        pcap.capture_header("pcap", big_endian=True, nanosecond=True)]), junk)
def test_pcap_scan_accepts_any_body(header, body):
    packets, _ = pcap.read_all(header + body)
    assert (packets.offset + packets.caplen <= len(header) + len(body)).all()
    ok = packets.payload_offset >= 0
    assert (packets.payload_offset[ok] + packets.payload_len[ok] <= len(header) + len(body)).all()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=1400), min_size=1, max_size=20), junk)
def test_pcap_packets_before_a_damaged_tail_are_all_read(payloads, tail):
    ts = 1_700_000_000_000_000_000 + np.arange(len(payloads)) * 1_000_000
    data = pcap.serialize_udp(ts, payloads, 2368, 2368)
    packets, _ = pcap.read_all(data + tail)
    assert pcap.payloads(data + tail, packets)[:len(payloads)] == payloads


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_vlp16_decoders_accept_any_packet_bytes(seed, plausible):
    rng = np.random.default_rng(seed)
    data = rng.integers(0, 256, 1206 * 3, dtype=np.uint8)
    if plausible:  # valid block flags and return mode, random everything else
        for p in range(3):
            data[p * 1206 + np.arange(12) * 100] = 0xFF
            data[p * 1206 + np.arange(12) * 100 + 1] = 0xEE
            data[p * 1206 + 1204] = rng.choice([0x37, 0x38, 0x39])
    position = rng.integers(0, 256, 1024, dtype=np.uint8).tobytes()
    cols, skipped = vlp16.decode_data(data, np.arange(3) * 1206, vlp16.MODELS["VLP-16"])
    assert len(cols["x"]) <= 3 * 384
    if plausible:  # 3 packets x 12 blocks x 32 slots, minus the zero distances and what was skipped
        assert np.all(np.isfinite(cols["x"])) and np.all(cols["distance"] > 0)
    pos, _ = vlp16.decode_position(position, [0, 512])
    assert len(pos["pps"]) == 2


def test_format_errors_name_the_file(tmp_path):
    """A parser of bytes cannot know the file; the error a command shows must (FormatError.with_path)."""
    from aeromap.errors import in_file

    try:
        with in_file(tmp_path / "x.pos"):
            rtklib_pos.parse(b"\x00garbage")
    except FormatError as e:
        assert str(tmp_path / "x.pos") in str(e) and "<buffer>" not in str(e)
    else:
        raise AssertionError("no error for garbage")

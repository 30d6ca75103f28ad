"""Arbitrary bytes never crash a parser: they either parse (with skips) or raise the format's error."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from aeromap.errors import FormatError
from aeromap.formats import mip, nmea, novatel, pcap, rtklib_pos, vlp16

junk = st.binary(min_size=0, max_size=4000)


@settings(max_examples=150, deadline=None)
@given(junk)
def test_mip_and_novatel_accept_anything(data):
    m = mip.parse(data)
    assert m.skipped.garbage_bytes <= len(data)
    n = novatel.parse(data)
    assert n.skipped.garbage_bytes <= len(data)


@settings(max_examples=150, deadline=None)
@given(junk)
def test_nmea_accepts_anything(data):
    nmea.parse_log(data)


@settings(max_examples=100, deadline=None)
@given(st.text(max_size=3000))
def test_rtklib_raises_only_its_error(text):
    try:
        rtklib_pos.parse(text)
    except FormatError:
        pass


@settings(max_examples=150, deadline=None)
@given(st.sampled_from([pcap.capture_header("pcap"), pcap.capture_header("pcapng"),
                        pcap.capture_header("pcap", big_endian=True, nanosecond=True)]), junk)
def test_pcap_scan_accepts_any_body(header, body):
    packets, _ = pcap.read_all(header + body)
    assert (packets.offset + packets.caplen <= len(header) + len(body)).all()
    ok = packets.payload_offset >= 0
    assert (packets.payload_offset[ok] + packets.payload_len[ok] <= len(header) + len(body)).all()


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
    pos, _ = vlp16.decode_position(position, [0, 512])
    assert len(pos["pps"]) == 2

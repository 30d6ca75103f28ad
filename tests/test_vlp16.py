import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aeromap.formats import nmea, pcap, vlp16

VLP = "vlp16/veloview_vlp16_90deg_50frames.pcap"


def _data_offsets(buf):
    packets, _ = pcap.read_all(buf)
    sel = (packets.dst_port == 2368) & (packets.payload_len == 1206)
    return packets.payload_offset[sel], packets


def test_matches_velodyne_decoder_reference(data_dir):
    buf = np.fromfile(data_dir / VLP, np.uint8)
    ref = np.load(data_dir / "vlp16/veloview_vlp16_90deg_50frames.vd310.npz")
    offsets, _ = _data_offsets(buf)
    hdr = vlp16.packet_header(buf, offsets)
    assert np.array_equal(hdr["toh_us"], ref["packet_toh_us"])
    table = vlp16.model_for(int(hdr["product_id"][0]), float(np.median(np.diff(hdr["toh_us"].astype(np.int64)))))
    assert table.name == "VLP-16"  # product id 0x21 decided by the packet period
    cols, skipped = vlp16.decode_data(buf, offsets, table, min_range=0.1, max_range=200.0)
    assert len(cols["x"]) == int(ref["total_points"]) == 700_400
    assert skipped.total == 0
    # every reference point has a return of the same ring within 1 µs
    ref_toh = np.mod(ref["ref_scan_stamp_device"] + ref["time_rel"].astype(np.float64), 3600.0)
    found = 0
    for ring in range(16):
        mine = np.flatnonzero(cols["ring"] == ring)
        theirs = np.flatnonzero(ref["ring"] == ring)
        j = np.clip(np.searchsorted(cols["t_toh"][mine], ref_toh[theirs]), 1, len(mine) - 1)
        near = np.where(np.abs(cols["t_toh"][mine][j - 1] - ref_toh[theirs]) < np.abs(cols["t_toh"][mine][j] - ref_toh[theirs]), j - 1, j)
        idx = mine[near]
        assert np.abs(cols["t_toh"][idx] - ref_toh[theirs]).max() < 1e-6
        for c in "xyz":  # azimuth interpolation rules differ slightly: ~1 mm is documented
            assert np.abs(cols[c][idx] - ref[c][theirs]).max() < 2e-3
        assert np.array_equal(cols["intensity"][idx], ref["intensity"][theirs].astype(np.uint8))
        found += len(theirs)
    assert found == 4000


def test_geometry_of_synthetic_returns():
    table = vlp16.MODELS["VLP-16"]
    az = np.tile((np.arange(12) * 40)[None], (1, 1))
    dist = np.full((1, 12, 32), 5000)  # 10 m
    pkt = vlp16.serialize_data(az, dist, np.full((1, 12, 32), 7), [1_000_000])
    cols, _ = vlp16.decode_data(pkt, [0], table)
    assert len(cols["x"]) == 384
    r_h = np.hypot(cols["x"], cols["y"])
    assert np.allclose(r_h, 10 * np.cos(cols["elevation"]), atol=1e-5)
    z_expected = 10 * np.sin(cols["elevation"]) + np.asarray(table.vertical_offset_m)[cols["laser_id"]]
    assert np.allclose(cols["z"], z_expected, atol=1e-5)
    # laser 0 of block 0 fires at the packet time; laser 15 of sequence 2 at 55.296 + 15 x 2.304 µs
    assert cols["t_toh"][0] == pytest.approx(1.0)
    assert cols["t_toh"][31] == pytest.approx(1.0 + (55.296 + 15 * 2.304) * 1e-6)
    assert cols["ring"][1] == 8 and cols["ring"][0] == 0
    # the second sequence's azimuth is half a block step on
    assert np.degrees(cols["azimuth"][16]) == pytest.approx(0.2, abs=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([vlp16.MODE_STRONGEST, vlp16.MODE_LAST, vlp16.MODE_DUAL]))
def test_round_trip_raw_fields(seed, mode):
    rng = np.random.default_rng(seed)
    n = 5
    start = rng.integers(0, 36000)
    step = 2 if mode == vlp16.MODE_DUAL else 1
    az = (start + (np.arange(n * 12).reshape(n, 12) // step) * 40) % 36000
    dist = rng.integers(0, 60000, (n, 12, 32))
    if mode == vlp16.MODE_DUAL:
        same = rng.random((n, 6, 32)) < 0.3
        dist[:, 1::2][same] = dist[:, 0::2][same]
    refl = rng.integers(0, 256, (n, 12, 32))
    toh = rng.integers(0, 3_599_000_000, n)
    pkts = vlp16.serialize_data(az, dist, refl, toh, return_mode=mode)
    cols, skipped = vlp16.decode_data(pkts.reshape(-1), np.arange(n) * 1206, vlp16.MODELS["VLP-16"], keep_zero=True)
    assert skipped.total == 0
    if mode == vlp16.MODE_DUAL:
        expected = dist.size - int((dist[:, 1::2] == dist[:, 0::2]).sum())
        assert len(cols["x"]) == expected
        assert set(np.unique(cols["return_type"])) <= {1, 2, 3}
    else:
        assert len(cols["x"]) == dist.size
        assert np.array_equal(np.round(cols["distance"] / 0.002).astype(int), dist.reshape(-1))
        assert np.array_equal(cols["intensity"], refl.reshape(-1).astype(np.uint8))
        assert (cols["return_type"] == (1 if mode == vlp16.MODE_STRONGEST else 2)).all()
    if mode != vlp16.MODE_DUAL:  # channel 0 of each block fires at the block azimuth
        block_first = np.degrees(cols["azimuth"].reshape(n, 12, 32)[:, :, 0].astype(np.float64)) * 100
        assert np.allclose(block_first, az, atol=1e-2)
    first_of_packet = np.flatnonzero(np.diff(np.concatenate([[-1], cols["packet"]])) != 0)
    assert np.allclose(cols["t_toh"][first_of_packet], toh * 1e-6)


def test_dual_pairs_share_time_and_azimuth():
    az = np.repeat(np.arange(6) * 40, 2)[None]
    dist = np.zeros((1, 12, 32), int)
    dist[0, 0::2] = 1000
    dist[0, 1::2] = 2000
    pkt = vlp16.serialize_data(az, dist, np.zeros((1, 12, 32)), [0], return_mode=vlp16.MODE_DUAL)
    cols, _ = vlp16.decode_data(pkt, [0], vlp16.MODELS["VLP-16"])
    last = cols["return_type"] == vlp16.RETURN_LAST
    strongest = cols["return_type"] == vlp16.RETURN_STRONGEST
    assert last.sum() == strongest.sum() == 192
    assert np.allclose(cols["t_toh"][last], cols["t_toh"][strongest])
    assert np.allclose(cols["azimuth"][last], cols["azimuth"][strongest])
    # 6 pairs x 2 sequences x 55.296 µs span the packet
    assert cols["t_toh"].max() == pytest.approx((11 * 55.296 + 15 * 2.304) * 1e-6)


def test_return_numbers_count_the_echoes_of_each_pulse():
    """Two echoes: strongest 1 of 2, last 2 of 2; coinciding echoes, or one empty: 1 of 1."""
    az = np.repeat(np.arange(6) * 40, 2)[None]
    dist = np.zeros((1, 12, 32), int)
    dist[0, 0::2] = 2000  # last
    dist[0, 1::2] = 1000  # strongest, nearer
    dist[0, 1, :8] = 2000  # channels 0-7 of pair 0: both echoes the same
    dist[0, 3, :8] = 0  # channels 0-7 of pair 1: no strongest echo
    pkt = vlp16.serialize_data(az, dist, np.zeros((1, 12, 32)), [0], return_mode=vlp16.MODE_DUAL)
    c, _ = vlp16.decode_data(pkt, [0], vlp16.MODELS["VLP-16"])
    rt, rn, nr = c["return_type"], c["return_number"], c["number_of_returns"]
    both = rt == vlp16.RETURN_BOTH
    assert both.sum() == 8 and (rn[both] == 1).all() and (nr[both] == 1).all()
    two = nr == 2
    assert two.sum() == 2 * (6 * 32 - 16)
    assert (rn[two & (rt == vlp16.RETURN_STRONGEST)] == 1).all() and (rn[two & (rt == vlp16.RETURN_LAST)] == 2).all()
    assert (c["distance"][two & (rn == 1)] == 2.0).all() and (c["distance"][two & (rn == 2)] == 4.0).all()
    lone = (nr == 1) & (rt == vlp16.RETURN_LAST)
    assert lone.sum() == 8 and set(c["laser_id"][lone]) == set(range(8)) and (rn[lone] == 1).all()
    single = vlp16.serialize_data(np.zeros((1, 12)), np.full((1, 12, 32), 500), np.zeros((1, 12, 32)), [0],
                                  return_mode=vlp16.MODE_LAST)
    c, _ = vlp16.decode_data(single, [0], vlp16.MODELS["VLP-16"])
    assert (c["return_number"] == 1).all() and (c["number_of_returns"] == 1).all()


def test_hdl32e_table_timing():
    table = vlp16.MODELS["HDL-32E"]
    offsets = table.firing_table_us(False)
    assert offsets[1, 0] == pytest.approx(46.08)
    assert offsets[0, 31] == pytest.approx(15 * 1.152)
    assert table.ring[0] == 0 and table.ring[31] == 31


def test_bad_packets_are_counted_not_fatal():
    good = vlp16.serialize_data(np.zeros((2, 12)), np.full((2, 12, 32), 500), np.zeros((2, 12, 32)), [0, 1327])
    bad = good.copy()
    bad[1, 100] = 0x00  # block flag of block 1 broken
    cols, skipped = vlp16.decode_data(bad.reshape(-1), [0, 1206], vlp16.MODELS["VLP-16"])
    assert len(cols["x"]) == 384 and skipped.counts["bad_block_flag"] == 1
    bad[0, 1204] = 0x11
    cols, skipped = vlp16.decode_data(bad.reshape(-1), [0, 1206], vlp16.MODELS["VLP-16"])
    assert len(cols["x"]) == 0 and skipped.counts["unknown_return_mode"] == 1


def test_position_packets_round_trip_and_validity():
    rmc = nmea.format_rmc(1_436_000_000.0, 37.13, -121.65)
    void = nmea.format_rmc(1_436_000_001.0, 37.13, -121.65, valid=False)
    broken = rmc[:20] + b"9" + rmc[21:]
    rows = vlp16.serialize_position([1, 2, 3, 4], [2, 2, 0, 2], [rmc, void, rmc, broken])
    cols, skipped = vlp16.decode_position(rows.reshape(-1), np.arange(4) * 512)
    assert np.allclose(cols["t_toh"], [1e-6, 2e-6, 3e-6, 4e-6])
    assert cols["pps"].tolist() == [2, 2, 0, 2]
    assert cols["rmc_valid"].tolist() == [True, False, True, False]
    assert cols["nmea_ok"].tolist() == [True, True, True, False]
    assert cols["rmc_unix"][0] == 1_436_000_000.0
    assert skipped.counts["bad_nmea"] == 1


def test_real_gprmc_in_hdl32e_position_packets(data_dir):
    buf = np.fromfile(data_dir / "vlp16/veloview_hdl32e_monterey_with_gprmc.pcap", np.uint8)
    packets, _ = pcap.read_all(buf)
    sel = packets.dst_port == 8308
    cols, _ = vlp16.decode_position(buf, packets.payload_offset[sel])
    assert cols["rmc_valid"].all() and (cols["pps"] == 0).all()
    assert str(np.datetime64(int(cols["rmc_unix"][0]), "s")).startswith("2012-12-11T22:06:32")


def test_model_selection():
    assert vlp16.model_for(0x22).name == "VLP-16"
    assert vlp16.model_for(0x24).name == "VLP-16-HiRes"
    assert vlp16.model_for(0x21, 1327.0).name == "VLP-16"
    assert vlp16.model_for(0x21, 553.0).name == "HDL-32E"
    with pytest.raises(Exception, match="product id"):
        vlp16.model_for(0x99)

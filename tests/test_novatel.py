import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aeromap.errors import NovatelError
from aeromap.formats import novatel as nv

from corrupt import truncated, with_flipped, with_garbage

SWRI = ('#BESTPOSA,COM1,0,78.5,FINESTEERING,1419,336208.000,02000040,6145,2724;SOL_COMPUTED,NARROW_INT,'
        '51.11635910984,-114.03833105168,1063.8416,-16.2712,WGS84,0.0135,0.0084,0.0172,"AAAA",1.000,0.000,'
        '8,8,8,8,0,01,0,03*072421c0\r\n')


def test_crc_known_answer():
    text = SWRI[1:SWRI.index("*")].encode()
    assert nv.crc32(text) == 0x072421C0


def test_ascii_bestpos():
    data = nv.parse(SWRI.encode())
    bp = data.logs["bestpos"]
    assert bp["pos_type"][0] == 50 and nv.POSITION_TYPE[50] == "NARROW_INT"
    assert bp["lat_deg"][0] == pytest.approx(51.11635910984)
    assert bp["h"][0] == pytest.approx(1063.8416 - 16.2712, abs=1e-4)
    assert bp["sd_lon"][0] == pytest.approx(0.0084, rel=1e-6)
    assert bp["t_gps"][0] == 1419 * 604800 + 336208.0


def test_real_oemv_log(data_dir):
    data = nv.parse((data_dir / "novatel/rtklib_oemv_200911218.gps").read_bytes())
    ids, counts = np.unique(data.frames["msg_id"], return_counts=True)
    assert dict(zip(ids.tolist(), counts.tolist())) == {41: 25, 42: 49, 48: 49, 83: 50, 140: 46, 287: 90, 723: 8}
    assert data.skipped.counts["truncated"] == 1  # the file is cut inside its last frame
    bp = data.logs["bestpos"]
    assert (bp["pos_type"] == 18).sum() == 46 and (bp["sol_status"] == 1).sum() == 3
    assert np.nanmedian(bp["lat_deg"][bp["pos_type"] == 18]) == pytest.approx(35.87, abs=0.01)
    dated = np.isfinite(bp["t_gps"])  # three early frames carry week 0 (time unknown)
    assert dated.sum() == 46 and (np.floor(bp["t_gps"][dated] / 604800) == 1562).all()


def test_real_frames_over_tcp(data_dir):
    data = nv.parse((data_dir / "novatel/novatel_gps_driver_bestpos-bestvel-psrdop2-sync.pcap").read_bytes())
    assert len(data.frames["offset"]) == 109
    assert len(data.logs["bestpos"]["t_gps"]) == 33 and len(data.logs["bestvel"]["t_gps"]) == 33
    assert (data.logs["bestpos"]["pos_type"] == 16).all()


def test_oem3_is_not_oem6(data_dir):
    data = nv.parse((data_dir / "novatel/rtklib_oem3_20090410.gps").read_bytes())
    with pytest.raises(NovatelError):
        nv.require_frames(data, "oem3.gps")


def _bestpos_columns(rng, n):
    return {"sol_status": np.zeros(n), "pos_type": rng.choice([16, 34, 50], n), "lat_deg": rng.uniform(-80, 80, n),
            "lon_deg": rng.uniform(-180, 180, n), "h_msl": rng.normal(300, 100, n),
            "undulation": rng.normal(40, 5, n).astype(np.float32), "sd_lat": rng.uniform(0.01, 3, n).astype(np.float32),
            "sd_lon": rng.uniform(0.01, 3, n).astype(np.float32), "sd_h": rng.uniform(0.01, 5, n).astype(np.float32),
            "n_sv": rng.integers(4, 30, n), "n_sol_sv": rng.integers(4, 30, n), "station": np.full(n, b"0")}


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 30))
def test_binary_round_trip(seed, n):
    rng = np.random.default_rng(seed)
    cols = _bestpos_columns(rng, n)
    t = 2300 * 604800 + np.round(rng.uniform(0, 604000), 3) + np.arange(n) * 0.05
    raw = nv.serialize_binary(nv.ID_BESTPOS, t, nv.body_records(nv.ID_BESTPOS, cols))
    bp = nv.parse(raw).logs["bestpos"]
    assert np.allclose(bp["t_gps"], t, atol=5e-4)
    for k in ("lat_deg", "lon_deg", "h_msl", "pos_type", "n_sv"):
        assert np.array_equal(bp[k], np.asarray(cols[k]).astype(bp[k].dtype))
    assert np.allclose(bp["sd_lat"], cols["sd_lat"])


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_ascii_round_trip(seed):
    rng = np.random.default_rng(seed)
    cols = _bestpos_columns(rng, 3)
    recs = nv.body_records(nv.ID_BESTPOS, cols)
    text = b"".join(nv.serialize_ascii(nv.ID_BESTPOS, 1e9 + i * 0.05, r) for i, r in enumerate(recs))
    bp = nv.parse(text).logs["bestpos"]
    assert np.array_equal(bp["lat_deg"], recs["lat_deg"]) and np.array_equal(bp["pos_type"], recs["pos_type"])
    assert np.array_equal(bp["sd_h"].astype(np.float32), recs["sd_h"])


def _frames(n=30):
    cols = _bestpos_columns(np.random.default_rng(3), n)
    raw = nv.serialize_binary(nv.ID_BESTPOS, 1e9 + np.arange(n) * 0.05, nv.body_records(nv.ID_BESTPOS, cols))
    size = len(raw) // n
    return [raw[i * size:(i + 1) * size] for i in range(n)]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_garbage_never_loses_a_frame(seed):
    stream, keep = with_garbage(_frames(), np.random.default_rng(seed), alphabet=b"\xaa\x44\x12#*$\r\n0")
    data = nv.parse(stream)
    assert len(data.logs["bestpos"]["t_gps"]) == len(keep) and data.skipped.garbage_bytes > 0


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_flipped_bits_lose_only_the_damaged_frame(seed):
    frames = _frames()
    stream, intact = with_flipped(frames, np.random.default_rng(seed))
    data = nv.parse(stream)
    got = {stream[o:o + n] for o, n in zip(data.frames["offset"], data.frames["length"])}
    assert all(frames[i] in got for i in intact)
    assert len(got) == len(intact)


def test_truncated_tail():
    frames = _frames(5)
    stream, keep = truncated(frames, 9)
    data = nv.parse(stream)
    assert len(data.frames["offset"]) == len(keep) and data.skipped.counts["truncated"] >= 1

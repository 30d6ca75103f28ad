import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aeromap.formats import nmea

from corrupt import with_flipped, with_garbage


def test_checksum_example():
    assert nmea.checksum(b"GPRMC,,V,,,,,,,,,,N") == 0x53
    assert nmea.parse_sentence(b"$GPRMC,,V,,,,,,,,,,N*53").valid is False
    assert nmea.parse_sentence(b"$GPRMC,,V,,,,,,,,,,N*54") is None


@pytest.mark.parametrize("name,gga,rmc,q", [("gpsd_haicom-305N.log", 73, 74, {0: 5, 1: 68}),
                                             ("gpsd_skytraq-dgps.log", 96, 96, {2: 96}),
                                             ("gpsd_ublox-zed-f9p-nmea.log", 29, 29, {1: 29})])
def test_real_logs(data_dir, name, gga, rmc, q):
    g, r, skipped = nmea.parse_log((data_dir / "nmea" / name).read_bytes())
    assert len(g["t_gps"]) == gga and len(r["t_gps"]) == rmc
    values, counts = np.unique(g["quality"], return_counts=True)
    assert dict(zip(values.tolist(), counts.tolist())) == q
    assert not any(k in skipped.counts for k in ("bad_checksum", "malformed"))


def test_skytraq_high_precision_and_heights(data_dir):
    g, _, _ = nmea.parse_log((data_dir / "nmea/gpsd_skytraq-dgps.log").read_bytes())
    # $GPGGA,213121.000,4404.1295864,N,12118.8685453,W,2,07,1.2,1102.537,M,-20.300,M,,0000*5F
    assert g["lat_deg"][0] == pytest.approx(44 + 4.1295864 / 60, abs=1e-10)
    assert g["lon_deg"][0] == pytest.approx(-(121 + 18.8685453 / 60), abs=1e-10)
    assert g["h"][0] == pytest.approx(1102.537 - 20.3)


@settings(max_examples=60, deadline=None)
@given(st.floats(1e9, 2e9), st.floats(-89.9, 89.9), st.floats(-179.9, 179.9), st.booleans())
def test_rmc_round_trip(unix, lat, lon, valid):
    s = nmea.parse_sentence(nmea.format_rmc(unix, lat, lon, valid=valid, decimals=2))
    assert s.valid == valid and s.unix == pytest.approx(unix, abs=0.006)
    assert s.lat_deg == pytest.approx(lat, abs=1e-6) and s.lon_deg == pytest.approx(lon, abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(st.floats(0, 86399), st.floats(-89.9, 89.9), st.floats(-179.9, 179.9), st.integers(0, 8))
def test_gga_round_trip(tod, lat, lon, quality):
    s = nmea.parse_sentence(nmea.format_gga(tod, lat, lon, quality=quality, alt_msl_m=123.4, geoid_sep_m=-20.0))
    assert s.quality == quality and s.tod_s == pytest.approx(tod, abs=0.006)
    assert s.lat_deg == pytest.approx(lat, abs=1e-8) and s.alt_msl_m == pytest.approx(123.4)


def _lines(n=30):
    return [nmea.format_rmc(1.6e9 + i, 50.0, 14.0) for i in range(n)]


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_garbage_and_flips(seed):
    rng = np.random.default_rng(seed)
    stream, keep = with_garbage(_lines(), rng, alphabet=b"$*,GPRMC\r\n")
    _, r, _ = nmea.parse_log(stream)
    assert set(np.round(r["t_gps"])) >= {round(float(nmea.parse_sentence(ln).unix)) + 18 - 315964800 for ln in _lines()[::4]}
    stream, intact = with_flipped(_lines(), rng)
    _, r, skipped = nmea.parse_log(stream)
    assert len(r["t_gps"]) >= len(intact)


def test_gga_dated_like_the_rmc_of_the_same_epoch(data_dir):
    g, r, _ = nmea.parse_log((data_dir / "nmea/gpsd_skytraq-dgps.log").read_bytes())
    assert np.isfinite(g["t_gps"]).all()  # the first GGA precedes the first RMC
    assert np.allclose(g["t_gps"], r["t_gps"])  # one GGA and one RMC per epoch in this log

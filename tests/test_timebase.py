import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from aeromap import timebase as tb


def unix(iso: str) -> float:
    return float(np.datetime64(iso, "ns").astype(np.int64)) / 1e9


def test_gps_epoch_is_zero():
    assert tb.utc_to_gps(unix("1980-01-06T00:00:00")) == 0.0


@pytest.mark.parametrize("iso,leap", [("1981-06-30T23:59:59", 0), ("1981-07-01T00:00:00", 1),
                                      ("2016-12-31T23:59:59", 17), ("2017-01-01T00:00:00", 18),
                                      ("2026-12-12T00:00:00", 18)])
def test_leap_seconds_known_dates(iso, leap):
    assert tb.leap_seconds_at_utc(unix(iso)) == leap


def test_week_tow_known_answer():
    # 2025-07-08 19:34:18.5 GPST is GPS week 2374, TOW 243258.5 s (Tuesday)
    t = tb.civil_to_gps(unix("2025-07-08T19:34:18.5"), "GPST")
    week, tow = tb.gps_to_week_tow(t)
    assert int(week) == 2374 and tow == pytest.approx(243258.5)
    assert tb.week_tow_to_gps(2374, 243258.5) == t


def test_rtklib_scales_agree():
    gpst = tb.civil_to_gps(unix("2025-07-08T19:34:18"), "GPST")
    utc = tb.civil_to_gps(unix("2025-07-08T19:34:00"), "UTC")
    jst = tb.civil_to_gps(unix("2025-07-09T04:34:00"), "JST")
    assert gpst == utc == jst
    with pytest.raises(ValueError):
        tb.civil_to_gps(0.0, "TAI")


@given(st.floats(min_value=3e8, max_value=2e9, allow_nan=False))
def test_utc_gps_round_trip(u):
    assert tb.gps_to_utc(tb.utc_to_gps(u)) == pytest.approx(u, abs=1e-6)


@given(st.floats(min_value=0, max_value=2e9, allow_nan=False))
def test_week_tow_round_trip(t):
    week, tow = tb.gps_to_week_tow(t)
    assert 0 <= tow < 604800
    assert tb.week_tow_to_gps(week, tow) == pytest.approx(t, abs=1e-6)


def test_toh_placement_at_the_hour_wrap():
    ref = unix("2025-07-08T19:00:00.2")  # RMC just after the hour
    hour = unix("2025-07-08T19:00:00")
    assert tb.place_toh(3599.9, ref) == pytest.approx(hour - 0.1)  # previous hour
    assert tb.place_toh(0.1, ref) == pytest.approx(hour + 0.1)
    # values slightly above 3600 s (seen around the wrap) stay continuous
    ref2 = unix("2025-07-08T19:59:59.9")
    assert tb.place_toh(3600.01, ref2) == pytest.approx(hour + 3600.01)
    assert tb.place_toh(3599.95, ref2) == pytest.approx(hour + 3599.95)


@given(st.floats(min_value=1e9, max_value=2e9), st.floats(min_value=-1700, max_value=1700))
def test_toh_placement_recovers_time_near_reference(true_unix, ref_offset):
    toh = true_unix % 3600.0
    placed = tb.place_toh(toh, true_unix + ref_offset)
    assert placed == pytest.approx(true_unix, abs=1e-5)


def test_toh_to_gps_adds_leap_seconds():
    t = unix("2025-07-08T19:34:00")
    assert tb.toh_to_gps(34 * 60.0, t) == pytest.approx(t - tb.GPS_EPOCH_UNIX + 18)


def test_returns_dated_by_their_packet_as_one_by_one():
    """The compiled per-packet dating gives toh_to_gps's float64 results exactly, across the
    hour wrap, at a leap second and for packets without a reference (NaN)."""
    rng = np.random.default_rng(3)
    refs = np.concatenate([unix("2025-07-08T19:59:59.9") + rng.uniform(-0.5, 0.5, 40),  # around the hour
                           unix("2017-01-01T00:00:00") + rng.uniform(-2.0, 2.0, 40),  # a leap second
                           unix("2026-03-01T12:00:00") + rng.uniform(0, 3600, 40), [np.nan]])
    packet = rng.integers(0, len(refs), 20_000)
    t_toh = np.mod(np.nan_to_num(refs[packet]) + rng.uniform(-0.01, 0.01, len(packet)), 3600.0)
    expected = tb.toh_to_gps(t_toh, refs[packet])
    got = tb.toh_to_gps_by_packet(t_toh, packet, refs)
    assert np.array_equal(got, expected, equal_nan=True) and np.isnan(got).any()
    out = np.empty(len(packet))
    assert tb.toh_to_gps_by_packet(t_toh, packet, refs, out=out) is out

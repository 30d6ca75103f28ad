import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aeromap.errors import RtklibPosError
from aeromap.formats import rtklib_pos as rp
from aeromap.timebase import civil_to_gps

D = "rtklib_pos/"


@pytest.mark.parametrize("name,epochs,fix,flt,switches,fmt,vel", [
    ("matrtklib_kinematic_rover_rtk.pos", 5395, 1799, 3596, 282, "week", False),
    ("rtklibpy_demo5_b34f_f.pos", 4521, 4449, 72, 9, "calendar", False),
    ("matrtklib_static_rover_rtk.pos", 301, 301, 0, 0, "calendar", True),
    ("matrtklib_kinematic_reference_1Hz.pos", 1231, 1231, 0, 0, "calendar", False),
])
def test_real_files(data_dir, name, epochs, fix, flt, switches, fmt, vel):
    pos = rp.parse((data_dir / D / name).read_bytes())
    c = pos.columns
    assert len(c["t_gps"]) == epochs and pos.skipped.total == 0
    assert (c["q"] == 1).sum() == fix and (c["q"] == 2).sum() == flt
    assert int((np.diff(c["q"]) != 0).sum()) == switches
    assert pos.time_format == fmt and ("vn" in c) == vel and pos.time_scale == "GPST"


def test_values_and_signed_offdiagonals(data_dir):
    c = rp.parse((data_dir / D / "matrtklib_kinematic_rover_rtk.pos").read_bytes()).columns
    # first line: 2270 194670.000 35.165360868 136.881409540 41.4082 1 16 0.0049 0.0046 0.0102 0.0028 0.0018 -0.0033
    assert c["t_gps"][0] == 2270 * 604800 + 194670.0
    assert c["lat_deg"][0] == 35.165360868 and c["h"][0] == 41.4082
    assert c["sdun"][0] == -0.0033 and c["cov_un"][0] == pytest.approx(-0.0033 ** 2)
    spp = rp.parse((data_dir / D / "matrtklib_kinematic_rover_1Hz_spp.pos").read_bytes()).columns
    assert (spp["q"] == 5).all() and spp["sdn"].min() > 0.5


def test_drive_solution_float_columns(data_dir):
    c = rp.parse((data_dir / "gnss_imu/drive_0708_gnss_1934_sf.pos").read_bytes()).columns
    assert len(c["t_gps"]) == 2197 and (c["q"] == 1).sum() == 2189 and (c["q"] == 2).sum() == 8
    assert c["t_gps"][0] == pytest.approx(civil_to_gps(np.datetime64("2025-07-08T19:34:18.499").astype("datetime64[ms]").astype(np.int64) / 1e3, "GPST"))
    assert c["vu"][0] == pytest.approx(0.009)


cols_strategy = st.integers(1, 40).flatmap(lambda n: st.tuples(st.just(n), st.integers(0, 2**32 - 1)))


@settings(max_examples=40, deadline=None)
@given(cols_strategy, st.sampled_from(["calendar", "week"]), st.sampled_from(["GPST", "UTC", "JST"]),
       st.sampled_from(["llh", "xyz", "enu"]), st.booleans(), st.sampled_from([" ", ",", ";", "|"]))
def test_round_trip(ns, time_format, scale, layout, velocity, separator):
    n, seed = ns
    rng = np.random.default_rng(seed)
    t = np.round(1.3e9 + np.cumsum(rng.uniform(0.05, 2, n)), 3)
    names = rp.LAYOUTS[layout]
    cols = {"t_gps": t}
    if layout == "llh":
        cols.update(lat_deg=np.round(rng.uniform(-89, 89, n), 9), lon_deg=np.round(rng.uniform(-179, 179, n), 9),
                    h=np.round(rng.normal(100, 50, n), 4))
    else:
        for k in names[:3]:
            cols[k] = np.round(rng.normal(0, 1e6, n), 4)
    cols["q"] = rng.integers(1, 7, n)
    cols["ns"] = rng.integers(4, 40, n)
    for k in names[5:11]:
        cols[k] = np.round(rng.uniform(-2, 2, n), 4)
    cols["age"], cols["ratio"] = np.round(rng.uniform(0, 9, n), 2), np.round(rng.uniform(0, 99, n), 1)
    if velocity:
        for k in rp.VELOCITY_ECEF if layout == "xyz" else rp.VELOCITY:
            cols[k] = np.round(rng.normal(0, 3, n), 5)
    text = rp.serialize(cols, layout=layout, time_format=time_format, time_scale=scale, velocity=velocity,
                        separator=separator)
    back = rp.parse(text)
    assert back.layout == layout and back.time_scale == scale and back.time_format == time_format
    assert back.separator == (None if separator == " " else separator)
    assert np.allclose(back.columns["t_gps"], t, atol=1e-6)
    for k, v in cols.items():
        if k != "t_gps":
            assert np.allclose(back.columns[k], v, atol=1e-9), k


def test_damaged_lines_are_skipped_not_fatal(data_dir):
    lines = (data_dir / D / "rtklibpy_demo5_b34f_f.pos").read_text().splitlines()
    body_start = next(i for i, ln in enumerate(lines) if not ln.startswith("%"))
    lines[body_start + 10] = lines[body_start + 10][:30]  # truncated line
    lines[body_start + 20] = lines[body_start + 20].replace("1578", "15x8", 1)  # bad number
    lines.insert(body_start + 30, "garbage !!")
    pos = rp.parse("\n".join(lines))
    assert len(pos.columns["t_gps"]) == 4521 - 2
    assert pos.skipped.counts["wrong_field_count"] == 2 and pos.skipped.counts["malformed"] == 1


def test_unusable_file_raises():
    with pytest.raises(RtklibPosError):
        rp.parse("% only a header\n")
    with pytest.raises(RtklibPosError):
        rp.parse("% x\nthis is not a solution\n")


def test_times_are_rounded_not_truncated():
    """The simulator's epochs every 50 ms come back exactly (float -> ms truncation wrote 90 of 601 early)."""
    t = 1.3e9 + np.arange(601) * 0.05
    zero = np.zeros(601)
    for fmt in ("calendar", "week"):
        text = rp.serialize({"t_gps": t, "lat_deg": zero, "lon_deg": zero, "h": zero, "q": zero + 1, "ns": zero + 9},
                            time_format=fmt)
        assert np.abs(rp.parse(text).columns["t_gps"] - t).max() < 1e-6, fmt

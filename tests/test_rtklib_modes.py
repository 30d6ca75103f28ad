"""Every output mode of RTKLIB's rnx2rtkp, parsed and converted to the same geodetic solution.

The files in tests/data/rtklib_pos/rnx2rtkp/ were written by Debian's rtklib 2.4.3 b34 from the
NovAtel OEMV sample (make.sh there); when rnx2rtkp is installed they are regenerated and compared.
"""

import shutil
import subprocess

import numpy as np
import pytest

from aeromap import frames, geoid
from aeromap.errors import ConfigError, GeoidError
from aeromap.formats import rtklib_pos as rp
from aeromap.pipeline.detect import detect
from aeromap.pipeline.inspect import inspect_file
from aeromap.pipeline.navdata import load_gnss, pos_table
from aeromap.pipeline.stats import gnss_stats
from aeromap.rig import Rig, dump_flight_toml

D = "rtklib_pos/rnx2rtkp"
BASE_LLH = (35.873033268, 138.389665388, 1004.9345)
BASE_ECEF = (-3869296.0, 3436570.0, 3717374.0)

# name: layout, time format, time scale, height, d m s, velocity, separator, ref pos kind
MODES = {
    "llh_tow": ("llh", "week", "GPST", "ellipsoidal", False, False, None, None),
    "llh_cal": ("llh", "calendar", "GPST", "ellipsoidal", False, False, None, None),
    "llh_utc": ("llh", "calendar", "UTC", "ellipsoidal", False, False, None, None),
    "llh_dec6": ("llh", "calendar", "GPST", "ellipsoidal", False, False, None, None),
    "llh_dms": ("llh", "week", "GPST", "ellipsoidal", True, False, None, None),
    "llh_dms_cal": ("llh", "calendar", "GPST", "ellipsoidal", True, False, None, None),
    "llh_dms_sep": ("llh", "week", "GPST", "ellipsoidal", True, False, ",", None),
    "llh_sep_tow": ("llh", "week", "GPST", "ellipsoidal", False, False, ",", None),
    "llh_sep_cal": ("llh", "calendar", "GPST", "ellipsoidal", False, False, ",", None),
    "xyz_tow": ("xyz", "week", "GPST", "ellipsoidal", False, False, None, None),
    "xyz_sep_cal": ("xyz", "calendar", "GPST", "ellipsoidal", False, False, ",", None),
    "llh_conf": ("llh", "week", "GPST", "ellipsoidal", False, False, None, None),
    "llh_geodetic": ("llh", "week", "GPST", "geodetic", False, False, None, None),
    "llh_geodetic_dms_sep": ("llh", "week", "GPST", "geodetic", True, False, ",", None),
    "llh_jst": ("llh", "calendar", "JST", "ellipsoidal", False, False, None, None),
    "llh_nohead": ("llh", "week", "GPST", "ellipsoidal", False, False, None, None),
    "llh_vel": ("llh", "week", "GPST", "ellipsoidal", False, True, None, None),
    "llh_dms_vel": ("llh", "week", "GPST", "ellipsoidal", True, True, None, None),
    "xyz_vel": ("xyz", "week", "GPST", "ellipsoidal", False, True, None, None),
    "kin_llh": ("llh", "week", "GPST", "ellipsoidal", False, False, None, "llh"),
    "kin_xyz": ("xyz", "week", "GPST", "ellipsoidal", False, False, None, "xyz"),
    "kin_enu": ("enu", "week", "GPST", "ellipsoidal", False, False, None, "llh"),
    "kin_enu_dms_sep": ("enu", "week", "GPST", "ellipsoidal", False, False, ",", "llh"),
    "kin_enu_avgbase": ("enu", "week", "GPST", "ellipsoidal", False, False, None, "llh"),
    "kin_llh_vel": ("llh", "week", "GPST", "ellipsoidal", False, True, None, "llh"),
    "kin_enu_vel": ("enu", "week", "GPST", "ellipsoidal", False, False, None, "llh"),
}
# each file against the run it must reproduce once converted (same processing options)
SAME_AS = {**{k: "llh_tow" for k in ("llh_cal", "llh_utc", "llh_dec6", "llh_dms", "llh_dms_cal", "llh_dms_sep",
                                     "llh_sep_tow", "llh_sep_cal", "xyz_tow", "xyz_sep_cal")},
           **{k: "llh_conf" for k in ("llh_geodetic", "llh_geodetic_dms_sep", "llh_jst", "llh_nohead", "llh_vel",
                                      "llh_dms_vel", "xyz_vel")},
           "kin_xyz": "kin_llh", "kin_enu": "kin_llh", "kin_enu_dms_sep": "kin_llh", "kin_enu_vel": "kin_llh_vel"}


def _path(data_dir, name):
    return data_dir / D / f"rnx2rtkp_{name}.pos"


def _grid_or_skip():
    try:
        geoid.undulation(0.6, 2.4, "EGM96")
    except GeoidError as e:
        pytest.skip(f"PROJ's EGM96 grid is not installed (Debian proj-data): {e}")


def test_the_committed_files_are_what_rnx2rtkp_writes(data_dir, tmp_path):
    if shutil.which("rnx2rtkp") is None or shutil.which("convbin") is None:
        pytest.skip("RTKLIB (Debian package rtklib) is not installed")
    subprocess.run(["sh", str(data_dir / D / "make.sh"), str(tmp_path)], check=True, timeout=60)
    made = sorted(p.name for p in tmp_path.iterdir())
    assert made == sorted(p.name for p in (data_dir / D).iterdir() if p.name != "make.sh")
    for name in made:
        assert (tmp_path / name).read_bytes() == (data_dir / D / name).read_bytes(), name


@pytest.mark.parametrize("name", sorted(MODES))
def test_every_mode_parses_and_is_recognized(data_dir, name):
    layout, fmt, scale, height, dms, vel, sep, ref = MODES[name]
    path = _path(data_dir, name)
    pos = rp.parse(path.read_bytes())
    assert (pos.layout, pos.time_format, pos.time_scale, pos.height, pos.dms, pos.velocity, pos.separator,
            pos.ref_pos_kind) == (layout, fmt, scale, height, dms, vel, sep, ref)
    assert len(pos.columns["t_gps"]) == 20 and pos.skipped.total == 0
    assert pos.columns["t_gps"][0] == 1562 * 604800 + 515220.0  # 2009/12/18 23:07:00 GPST in every time scale
    assert np.all(np.diff(pos.columns["t_gps"]) == 1.0)
    if ref == "xyz":
        assert pos.ref_pos == BASE_ECEF
    elif ref == "llh" and "avgbase" not in name:
        assert np.allclose(pos.ref_pos, BASE_LLH, atol=1e-7)  # d m s with 5 decimals of a second: 0.3 mm
    assert detect(path) == "rtklib_pos"
    summary = inspect_file(path)
    assert summary["format"] == "rtklib_pos" and summary["records"] == 20 and summary["height"] == height


@pytest.mark.parametrize("name", sorted(SAME_AS))
def test_every_mode_converts_to_the_same_solution(data_dir, name):
    """Positions agree to the files' rounding (0.1 mm, 1e-9 deg, 1e-5 arcsec); NED sd to 0.3 mm."""
    if MODES[name][3] == "geodetic":
        _grid_or_skip()
    a = pos_table(_path(data_dir, SAME_AS[name]), np.zeros(3))
    b = pos_table(_path(data_dir, name), np.zeros(3))
    assert np.array_equal(a.t, b.t) and np.array_equal(a.quality, b.quality)
    d = frames.geodetic_to_ned(*b.llh.T, *a.llh[0]) - frames.geodetic_to_ned(*a.llh.T, *a.llh[0])
    assert np.abs(d).max() < 4e-4, np.abs(d).max(0)
    assert np.abs(a.sd_ned - b.sd_ned).max() < 3e-4


def test_geodetic_heights_use_rtklibs_geoid(data_dir):
    """RTKLIB's internal geoid (EGM96 on a 1° grid, bilinear) restores the ellipsoidal heights to
    0.1 mm; PROJ's full 15' EGM96 would leave them 0.99 m off at this mountain site; no
    conversion, 41.76 m."""
    _grid_or_skip()
    ell = pos_table(_path(data_dir, "llh_conf"), np.zeros(3)).llh[:, 2]
    geod = rp.parse(_path(data_dir, "llh_geodetic").read_bytes()).columns
    assert np.abs(ell - geod["h"]).min() > 41.7
    assert np.abs(pos_table(_path(data_dir, "llh_geodetic"), np.zeros(3)).llh[:, 2] - ell).max() < 2e-4
    egm96 = pos_table(_path(data_dir, "llh_geodetic"), np.zeros(3), geoid_model="EGM96").llh[:, 2]
    assert 0.9 < np.abs(egm96 - ell).min() < 1.1
    kept = pos_table(_path(data_dir, "llh_geodetic"), np.zeros(3), geoid_model=None)
    assert kept.height == "geodetic" and np.array_equal(kept.llh[:, 2], geod["h"])


def test_missing_geoid_grid_is_a_clear_error(data_dir):
    try:
        geoid.undulation(0.6, 2.4, "EGM2008")
        pytest.skip("PROJ's EGM2008 grid is installed here")
    except GeoidError:
        pass
    with pytest.raises(GeoidError, match=r"gnss\.pos_geoid = 'EGM2008'.*us_nga_egm08_25\.tif"):
        pos_table(_path(data_dir, "llh_geodetic"), np.zeros(3), geoid_model="EGM2008")
    with pytest.raises(GeoidError, match="not a vertical CRS"):
        pos_table(_path(data_dir, "llh_geodetic"), np.zeros(3), geoid_model="EPSG:32633")


def test_enu_without_its_base_is_a_clear_error(data_dir, tmp_path):
    text = _path(data_dir, "kin_enu").read_text().splitlines()
    bad = tmp_path / "moving_base.pos"
    bad.write_text("\n".join(ln for ln in text if "ref pos" not in ln) + "\n")
    with pytest.raises(ConfigError, match="ref pos"):
        pos_table(bad, np.zeros(3))


def test_velocity_not_estimated_is_nan_not_zero(data_dir):
    single = pos_table(_path(data_dir, "llh_vel"), np.zeros(3))  # single mode writes 0 velocity, 0 sd
    assert np.isnan(single.vel_ned).all() and np.isnan(single.vel_sd_ned).all()
    kin = pos_table(_path(data_dir, "kin_llh_vel"), np.zeros(3))  # the filter's velocity, sd 10 m/s
    assert np.isfinite(kin.vel_ned).all() and np.allclose(kin.vel_sd_ned, 10.0)


def test_xyz_velocity_and_covariance_rotate_into_ned(tmp_path):
    """An ECEF velocity of 1 m/s north, and an ECEF covariance that is diag(1, 4, 9) cm² in NED."""
    lat, lon = np.radians(35.9), np.radians(138.4)
    C = frames.C_ecef_to_ned(lat, lon)
    ecef = frames.geodetic_to_ecef(lat, lon, 1000.0)
    v = C.T @ [1.0, 0.0, 0.0]
    cov = C.T @ np.diag([1e-4, 4e-4, 9e-4]) @ C
    sq = np.sign(cov) * np.sqrt(np.abs(cov))
    cols = {"t_gps": np.array([1e9]), "x": ecef[None, 0], "y": ecef[None, 1], "z": ecef[None, 2],
            "q": np.array([1]), "ns": np.array([9]), "sdx": sq[None, 0, 0], "sdy": sq[None, 1, 1],
            "sdz": sq[None, 2, 2], "sdxy": sq[None, 0, 1], "sdyz": sq[None, 1, 2], "sdzx": sq[None, 2, 0],
            "vx": v[None, 0], "vy": v[None, 1], "vz": v[None, 2], "sdvx": np.array([0.1]), "sdvy": np.array([0.1]),
            "sdvz": np.array([0.1])}
    path = tmp_path / "x.pos"
    path.write_bytes(rp.serialize(cols, layout="xyz", time_format="week", velocity=True))
    g = pos_table(path, np.zeros(3))
    assert np.allclose(g.llh[0], [lat, lon, 1000.0], atol=1e-9 * np.array([1, 1, 1e6]))
    assert np.allclose(g.sd_ned[0], [0.01, 0.02, 0.03], atol=2e-4)
    assert np.allclose(g.vel_ned[0], [1.0, 0.0, 0.0], atol=1e-4)


def test_headerless_lines_take_the_layout_from_field_count_and_values(data_dir):
    for name, layout in (("xyz_tow", "xyz"), ("llh_tow", "llh"), ("llh_dms_vel", "llh")):
        body = "\n".join(ln for ln in _path(data_dir, name).read_text().splitlines() if not ln.startswith("%"))
        pos = rp.parse(body)
        assert pos.layout == layout and pos.layout_from == "field count" and len(pos.columns["t_gps"]) == 20
        assert pos.dms == MODES[name][4] and pos.velocity == MODES[name][5]


def test_a_flight_with_an_xyz_or_enu_solution_loads_and_has_stats(data_dir, tmp_path):
    """trajectory (through load_gnss) and stats read every layout (they crashed on xyz and enu)."""
    ref = load_gnss_of(data_dir, tmp_path, "kin_llh")
    for name in ("kin_xyz", "kin_enu"):
        g = load_gnss_of(data_dir, tmp_path, name)
        assert np.abs(g.llh[:, 2] - ref.llh[:, 2]).max() < 2e-4
        entry, _, _ = gnss_stats(tmp_path / name / "raw/gnss.pos")
        assert entry["valid"] == 20 and entry["sd_horizontal_m"] is not None


def load_gnss_of(data_dir, tmp_path, name):
    flight = tmp_path / name
    (flight / "raw").mkdir(parents=True)
    shutil.copyfile(_path(data_dir, name), flight / "raw/gnss.pos")
    (flight / "flight.toml").write_text(dump_flight_toml(Rig(), {"name": name}))
    return load_gnss(flight, Rig(), "pos")

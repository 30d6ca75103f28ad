"""Importing public IMU/GNSS data, RTKLIB time tags, numeric CSV, noise identification."""

import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from aeromap.cli.main import app
from aeromap.formats import csv_numeric, mip, rtklib_tag
from aeromap.nav.noise import identify
from aeromap.rig import load_flight_toml
from aeromap.rigs import shipped

runner = CliRunner()


def test_real_time_tag(data_dir):
    tag = rtklib_tag.parse((data_dir / "gnss_imu/drive_0708_imu_1934.csv.tag").read_bytes())
    assert tag.header == "TIMETAG RTKLIB demo5" and len(tag.tick_ms) == 37632 and tag.trailing_bytes == 0
    assert tag.t_end_gps - tag.t_start_gps == pytest.approx(548.731)
    assert np.all(np.diff(tag.tick_ms) >= 0) and np.all(np.diff(tag.file_pos) >= 0)
    assert rtklib_tag.parse(rtklib_tag.serialize(tag)).t_start_gps == tag.t_start_gps
    with pytest.raises(rtklib_tag.TagError):
        rtklib_tag.parse(b"not a tag file at all, just some text here....")


@settings(max_examples=30, deadline=None)
@given(st.lists(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=4, max_size=4), min_size=1, max_size=40),
       st.integers(0, 5))
def test_numeric_csv_round_trip_with_bad_rows(rows, n_bad):
    text = "\n".join(",".join(repr(v) for v in r) for r in rows)
    bad = "\n".join(["1,2,3", "a,b,c,d", ""] * n_bad)
    values, skipped = csv_numeric.parse(text + "\n" + bad + "\n", columns=4)
    assert np.array_equal(values, np.asarray(rows))
    assert skipped.counts["wrong_field_count"] == n_bad and skipped.counts["not_a_number"] == n_bad


def test_import_the_real_drive(data_dir, tmp_path):
    d = data_dir / "gnss_imu"
    out = tmp_path / "drive"
    result = runner.invoke(app, ["import", "imu-csv", str(d / "drive_0708_imu_1934.csv"), "--tag",
                                 str(d / "drive_0708_imu_1934.csv.tag"), "--gnss", str(d / "drive_0708_gnss_1934_sf.pos"),
                                 "--rig", str(shipped("drive_0708")), "--out", str(out), "--time-offset", "-0.125"])
    assert result.exit_code == 0, result.output
    imu = mip.parse((out / "raw/imu.mip").read_bytes()).tables["imu"]
    assert len(imu["t_gps"]) == 54_858  # first and last partial rows dropped
    assert np.median(np.diff(imu["t_gps"])) == pytest.approx(0.01, rel=1e-3)
    acc = np.sqrt(imu["acc_x"] ** 2 + imu["acc_y"] ** 2 + imu["acc_z"] ** 2)
    assert np.median(acc) / 9.80665 == pytest.approx(1.018, abs=0.002)
    assert (out / "raw/gnss.pos").read_bytes() == (d / "drive_0708_gnss_1934_sf.pos").read_bytes()
    rig, meta = load_flight_toml(out / "flight.toml")
    assert rig.imu.rate_hz == 100 and meta["imported"] and len(meta["sources"]["imu_csv_sha256"]) == 64
    # with the shipped mounting, gravity at rest points down the body z axis
    R = rig.imu.mounting.C_sensor_to_body
    f_body = R @ np.array([imu["acc_x"][:500].mean(), imu["acc_y"][:500].mean(), imu["acc_z"][:500].mean()])
    assert f_body[2] < -9.7 and np.degrees(np.arctan2(-f_body[0], -f_body[2])) == pytest.approx(0.0, abs=0.5)
    # the IMU spans the GNSS solution (starts 3.2 s after it)
    assert meta["start_gps"] - 1436038458.499 == pytest.approx(3.23, abs=0.05)


def test_import_rejects_bad_options(data_dir, tmp_path):
    d = data_dir / "gnss_imu"
    result = runner.invoke(app, ["import", "imu-csv", str(d / "drive_0708_imu_1934.csv"), "--gnss",
                                 str(d / "drive_0708_gnss_1934_sf.pos"), "--rig", str(shipped("drive_0708")),
                                 "--out", str(tmp_path / "x"), "--columns", "ax,ay,az,gx,gy,gz"])
    assert result.exit_code == 2 and "missing t" in " ".join(result.output.split())


def test_identify_known_noise():
    rng = np.random.default_rng(0)
    x = rng.normal([1.0, 2.0], [0.1, 0.3], (20000, 2)) + np.outer(np.arange(20000), [1e-6, 0])
    est = identify(x)
    assert est["sd"] == pytest.approx([0.1, 0.3], rel=0.02)
    assert est["drift_per_sample"][0] == pytest.approx(1e-6, rel=0.1)
    assert abs(est["covariance"][0, 1]) < 0.002


def test_noise_identify_on_a_static_flight(tmp_path):
    flight = tmp_path / "static"
    assert runner.invoke(app, ["simulate", str(flight), "--mission", "static", "--duration", "60", "--no-lidar",
                               "--seed", "4"]).exit_code == 0
    out = tmp_path / "noise.toml"
    result = runner.invoke(app, ["noise", "identify", str(flight), "--out", str(out)])
    assert result.exit_code == 0, result.output
    doc = tomllib.loads(out.read_text())
    rig, _ = load_flight_toml(flight / "flight.toml")
    assert np.sqrt(doc["R"]["imu_gyro_variance"]) == pytest.approx([rig.imu.gyro_noise_sd] * 3, rel=0.05)
    assert np.sqrt(doc["R"]["imu_accel_variance"]) == pytest.approx([rig.imu.accel_noise_sd] * 3, rel=0.05)
    assert np.sqrt(doc["R"]["imu_euler_variance"]) == pytest.approx([rig.imu.euler_noise_sd] * 3, rel=0.05)
    assert np.sqrt(doc["R"]["gnss_position_ned_variance"]) == pytest.approx(rig.gnss.noise_sd_m, rel=0.12)
    assert len(doc["noise"]["imu_gyro"]["covariance"]) == 3

"""Trajectories without hand-tuning: what the filter finds from the data (heading, time offset,
noise, GNSS velocity lag), platform profiles, withheld epochs never read, health, the simulator's
new platforms. Simulated flights are short and seeded; timings are never asserted."""

import json
import os
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from aeromap import frames
from aeromap.cli.main import app
from aeromap.errors import ConfigError
from aeromap.nav import gnss_timing, health, ins
from aeromap.nav import noise as imu_noise
from aeromap.nav.config import build_config
from aeromap.nav.gating import ACCEPTED, OUTLIER
from aeromap.pipeline import trajectory
from aeromap.pipeline.flight import Flight
from aeromap.pipeline.spill import DiskNodeStore
from aeromap.pipeline.tables import read_table
from aeromap.rig import PlatformConfig, Rig
from aeromap.sim import flight as sim_flight
from aeromap.sim import missions, sensors

runner = CliRunner()


def _simulate(out, *args):
    r = runner.invoke(app, ["simulate", str(out), "--no-lidar", *args])
    assert r.exit_code == 0, r.output
    return out


# ----------------------------------------------------------------------------- configuration


def test_configuration_refuses_unknown_options_and_names_the_known_ones():
    with pytest.raises(ConfigError, match="'gyro_nosie'.*known:.*gyro_arw"):
        build_config(Rig(), gyro_nosie=1.0)
    with pytest.raises(ConfigError, match="--time-offset 'soon'"):
        build_config(Rig(), time_offset="soon")


@pytest.mark.parametrize("kind,nhc", [("ground_vehicle", True), ("multicopter", False), ("handheld", False),
                                      ("fixed_wing", False), (None, False)])
def test_platform_kind_sets_the_constraints_and_flags_override(kind, nhc):
    rig = replace(Rig(), platform=PlatformConfig(kind))
    cfg = build_config(rig)
    c = cfg.constraints()
    assert c["nhc"]["used"] is nhc and c["zupt"]["used"] and not c["course_is_heading"]["used"]
    assert cfg.platform == (kind or "multicopter") and cfg.platform_declared is (kind is not None)
    assert ("declares none" in c["zupt"]["why"]) is (kind is None)
    assert build_config(rig, nhc=not nhc).use_nhc is (not nhc)
    assert build_config(rig, zupt=False).use_zupt is False


def test_config_carries_the_lever_arms_and_gnss_floor_of_the_rig():
    cfg = build_config(Rig())
    assert np.allclose(cfg.lever_gnss_body, np.subtract(Rig().gnss.antenna.lever_arm_m, Rig().imu.mounting.lever_arm_m))
    assert np.allclose(cfg.gnss_floor_sd_m, Rig().gnss.noise_sd_m)


# ----------------------------------------------------------------------------- found from the data


def test_gnss_velocity_lag_found_from_the_gnss_alone():
    """Given RTK positions of a vehicle weaving at 0.2 Hz and velocities reported 0.1 s late (as from
    position differences), the lag is found to a few ms; with timely velocities none is applied."""
    rng = np.random.default_rng(0)
    t = np.arange(0, 300, 0.2)
    w = 2 * np.pi * 0.2

    def track(tt):
        return np.stack([10 * tt, 5 * np.sin(w * tt), 0 * tt], 1), np.stack([10 + 0 * tt, 5 * w * np.cos(w * tt),
                                                                             0 * tt], 1)

    pos, _ = track(t)
    llh = np.stack(frames.ned_to_geodetic(pos + rng.normal(0, 0.01, pos.shape), 0.87, 0.25, 300.0), 1)
    use = np.ones(len(t), bool)
    late = gnss_timing.velocity_lag(t, llh, track(t - 0.1)[1] + rng.normal(0, 0.02, pos.shape), use)
    timely = gnss_timing.velocity_lag(t, llh, track(t)[1] + rng.normal(0, 0.02, pos.shape), use)
    assert late["applied"] and abs(late["lag"] - 0.1) < 0.005
    assert not timely["applied"] and timely["lag"] == 0.0


def test_in_motion_noise_is_the_white_noise_not_the_motion():
    """A 2 Hz manoeuvre of 3 m/s² with white noise of 0.05 sampled at 250 Hz: the noise comes out
    (within 3 %); samples marked at rest are not used."""
    rng = np.random.default_rng(1)
    t = np.arange(0, 60, 1 / 250)
    x = np.stack([3 * np.sin(2 * np.pi * 2 * t), 0.5 * np.sin(2 * np.pi * 0.3 * t), np.zeros_like(t)], 1)
    x = x + rng.normal(0, 0.05, x.shape)
    moving = t > 10
    x[~moving] += rng.normal(0, 1.0, (int((~moving).sum()), 3))  # a shaking start that is not in motion
    assert np.allclose(imu_noise.in_motion(x, moving), 0.05, rtol=0.03)


def test_variance_matching_scale_is_the_median_nis_over_its_expectation():
    rng = np.random.default_rng(2)
    for true_scale in (0.25, 1.0, 4.0):
        scale, n = imu_noise.process_noise_scale(true_scale * rng.chisquare(3, 4000))
        assert n == 4000 and scale == pytest.approx(true_scale, rel=0.08)
    assert imu_noise.process_noise_scale([1.0, 2.0]) == (1.0, 2)  # too few gaps: nothing to match


def test_variance_matching_gaps_come_closer_on_a_short_flight():
    """A 4-minute flight gets enough gaps to match (a 30-s spacing left it 5 candidates and often
    none matched); a long one keeps its spacing; a gap never follows the last by less than its length."""
    def gaps(duration):
        t = np.arange(0.0, duration, 0.2)
        hide, after = imu_noise.gap_schedule(t, np.ones(len(t), bool), np.ones(len(t), bool), 60.0)
        starts = t[np.flatnonzero(hide[1:] & ~hide[:-1]) + 1]
        return starts, after

    short, after = gaps(226.0)
    assert len(after) >= 7 and np.all(np.diff(short) >= 2 * imu_noise.CV_GAP_S - 1e-9)
    long_, _ = gaps(600.0)
    assert np.allclose(np.diff(long_), imu_noise.CV_EVERY_S) and len(long_) == 18


def test_health_tells_a_diverged_pass_from_a_bad_gnss_minute():
    """A filter that follows the GNSS but meets a minute of jumps (rejections, then a reset after which
    it follows again) is ok; one whose every epoch is far off for a minute has diverged there."""
    rng = np.random.default_rng(3)
    t = np.arange(0, 300, 0.1)
    nis = rng.chisquare(3, len(t))
    flag = np.full(len(t), ACCEPTED)
    bad_minute = (t > 100) & (t < 160) & (rng.random(len(t)) < 0.3)
    flag[bad_minute], nis[bad_minute] = OUTLIER, 500.0
    ok = health.assess(t, flag, nis, nis, np.ones(len(t), bool), 17.73)
    assert ok["status"] == "ok" and ok["rejected_fraction"] > 0.05 and 2.5 < ok["pos_nis_mean"] < 3.5
    lost = (t > 200) & (t < 260)
    flag[lost], nis[lost] = OUTLIER, 1e4
    bad = health.assess(t, flag, nis, nis, np.ones(len(t), bool), 17.73)
    assert bad["status"] == "diverged" and bad["diverged_windows"] and bad["longest_rejection_run_s"] > 50


# ----------------------------------------------------------------------------- the simulator's platforms


@pytest.mark.parametrize("name", ["walk", "vehicle"])
def test_kinematic_platforms_hold_their_body_as_declared(name):
    m = missions.by_name(name)
    truth = sim_flight.fly(m, missions.natural_duration(m), dt=2e-3)
    b = sensors.body_truth(truth, np.arange(0, len(truth.t), 5))
    v_body = np.einsum("nji,nj->ni", b["C_body_to_ned"], b["vel_ned"])
    speed = np.linalg.norm(b["vel_ned"][:, :2], axis=1)
    moving = speed > 0.5
    course = np.arctan2(b["vel_ned"][:, 1], b["vel_ned"][:, 0])
    off = np.degrees(frames.wrap_angle(b["yaw"] - course))[moving]
    if name == "vehicle":
        assert np.abs(v_body[:, 1:]).max() < 1e-6  # no lateral, no vertical velocity: the NHC holds
        assert (v_body[:, 0] < -1.0).any() and (v_body[:, 0] > 5.0).any()  # it reverses, and drives
        assert np.isclose(np.abs(off), 180, atol=1).sum() > 100  # heading = course + 180 while reversing
    else:
        first_leg = (b["t"][moving] > 9.0) & (b["t"][moving] < 25.0)
        assert np.median(off[first_leg]) == pytest.approx(40, abs=3)  # held 40 deg off the walking direction
        assert np.median(off[b["t"][moving] > 60.0]) == pytest.approx(100, abs=3)  # turned 30 deg at each stop
        assert np.degrees(np.median(b["pitch"][moving])) == pytest.approx(-25, abs=2)
        assert speed.max() == pytest.approx(1.2, abs=0.1)
        still = speed < 1e-6
        assert still.sum() * 0.01 > 20  # stops (and the start) held still
    f_ned = np.einsum("nij,nj->ni", b["C_body_to_ned"], b["f_body"]) + [0, 0, 9.81]
    dv = np.gradient(b["vel_ned"], b["t"], axis=0)
    assert np.abs(f_ned - dv)[5:-5].max() < 0.05  # the specific force is the motion's


@pytest.fixture(scope="module")
def platforms(tmp_path_factory):
    root = tmp_path_factory.mktemp("platforms")
    return {name: _simulate(root / name, "--mission", name, "--duration", "45", "--seed", "7", "--no-imu-attitude")
            for name in ("crab", "walk", "vehicle")}


@pytest.mark.parametrize("name,kind", [("crab", "multicopter"), ("walk", "handheld"), ("vehicle", "ground_vehicle")])
def test_heading_found_from_the_data_on_every_platform(platforms, name, kind):
    """Given a platform that does not point where it moves (flown sideways, carried 40 deg off the
    path, driven backwards) and an IMU without an attitude output, with the defaults only: the
    heading at the start is found within 2 deg (and its sd says so), the forward filter's heading
    10 s after the motion starts is within 2 deg, and the smoothed trajectory is within 10 cm."""
    flight = platforms[name]
    product = trajectory.compute(flight)
    out = trajectory.write(product, flight / "products/t.parquet")
    m = product.meta
    truth = read_table(flight / "truth/trajectory.parquet")
    t0 = truth["t_gps"][np.searchsorted(truth["t_gps"], read_table(out)["t_gps"][0])]
    yaw0 = truth["yaw"][np.searchsorted(truth["t_gps"], t0)]
    h = m["heading_init"]
    err = np.degrees(frames.wrap_angle(np.radians(h["yaw_deg"]) - yaw0))
    assert m["platform"]["kind"] == kind and h["method"] == "align"
    assert abs(err) <= 2.0 and abs(err) <= 3 * h["sd_deg"] + 0.5
    assert m["constraints"]["nhc"]["used"] is (kind == "ground_vehicle")
    assert m["health"]["status"] == "ok" and abs(m["time_offset_s"]) < 3 * m["time_offset_sd_s"] + 0.005
    fwd = trajectory.compute(flight, smooth=False)
    cols = fwd.columns
    speed = np.hypot(truth["vn"], truth["ve"])
    t10 = truth["t_gps"][np.argmax(speed > 0.1)] + 10.0
    k, kt = np.searchsorted(cols["t_gps"], t10), np.searchsorted(truth["t_gps"], t10)
    assert abs(np.degrees(frames.wrap_angle(cols["yaw"][k] - truth["yaw"][kt]))) <= 2.0
    r = runner.invoke(app, ["evaluate", "trajectory", str(out), "--truth", str(flight / "truth/trajectory.parquet"),
                            "--json"])
    s = json.loads(r.output)
    assert s["pos_rmse_h_m"] <= 0.10 and s["yaw_rmse_deg"] <= 1.0


def test_simulated_gnss_latency_is_found_within_5_ms(tmp_path):
    """Given a survey whose GNSS is stamped 0.15 s late, the time offset found is 0.15 s within 5 ms,
    and on the IMU's time scale the trajectory meets the truth."""
    flight = _simulate(tmp_path / "late", "--duration", "90", "--seed", "4", "--gnss-latency", "0.15")
    product = trajectory.compute(flight, time_scale="imu")
    m = product.meta
    assert abs(m["time_offset_s"] - 0.15) <= 0.005 and m["time_offset_sd_s"] < 0.005
    out = trajectory.write(product, flight / "products/t.parquet")
    s = json.loads(runner.invoke(app, ["evaluate", "trajectory", str(out), "--truth",
                                       str(flight / "truth/trajectory.parquet"), "--json"]).output)
    assert s["pos_rmse_h_m"] < 0.08
    off = trajectory.compute(flight, time_scale="imu", time_offset="off")
    worse = trajectory.write(off, flight / "products/off.parquet")
    s_off = json.loads(runner.invoke(app, ["evaluate", "trajectory", str(worse), "--truth",
                                           str(flight / "truth/trajectory.parquet"), "--json"]).output)
    assert s_off["pos_rmse_h_m"] > 1.5 * s["pos_rmse_h_m"]


def test_a_noisy_gyro_does_not_bias_the_time_offset(tmp_path):
    """The IMU 20x noisier than its rig (the filter measures it): the time offset found is 0
    within 2 sd and the smoothed NEES is in its band. The lever-arm velocity's rate taken as the
    node interval's mean gave 11 ± 3 ms (3.8 sd) and NEES 5.5 (band 1.9-4.4) here: that mean
    lags, and its noise is in the attitude as well."""
    flight = _simulate(tmp_path / "shaky", "--duration", "120", "--seed", "1", "--imu-noise-factor", "20")
    product = trajectory.compute(flight, time_scale="imu")
    m = product.meta
    assert abs(m["time_offset_s"]) <= 2.0 * m["time_offset_sd_s"] and m["time_offset_sd_s"] < 0.005
    out = trajectory.write(product, flight / "products/t.parquet")
    s = json.loads(runner.invoke(app, ["evaluate", "trajectory", str(out), "--truth",
                                       str(flight / "truth/trajectory.parquet"), "--json"]).output)
    lo, hi = s["nees_band95"]
    assert lo <= s["nees_mean"] <= hi


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    return _simulate(tmp_path_factory.mktemp("auto") / "survey", "--duration", "60", "--seed", "11")


def test_withheld_epochs_never_influence_the_solution(survey):
    """Garbage in every withheld epoch's position, velocity and sd: the same trajectory to 1e-9 m."""
    f = Flight(survey)
    imu, gnss, origin = f.imu(), f.gnss(), f.origin()
    spec = trajectory.Outages.parse("15:20:8:5")
    withheld = trajectory.in_windows(gnss.t, spec.windows(gnss.t[0], gnss.t[-1]))
    assert withheld.sum() > 200
    rng = np.random.default_rng(5)
    garbage = replace(gnss, llh=np.where(withheld[:, None], rng.normal(0, 1, gnss.llh.shape), gnss.llh),
                      vel_ned=np.where(withheld[:, None], rng.normal(0, 50, gnss.vel_ned.shape), gnss.vel_ned),
                      sd_ned=np.where(withheld[:, None], rng.uniform(0, 1e-3, gnss.sd_ned.shape), gnss.sd_ned))
    a = trajectory.compute_from_tables(imu, gnss, f.rig, origin, outages=spec).columns
    b = trajectory.compute_from_tables(imu, garbage, f.rig, origin, outages=spec).columns
    for k in ("n", "e", "d"):
        assert np.abs(a[k] - b[k]).max() <= 1e-9
    assert np.array_equal(a["t_gps"], b["t_gps"]) and np.abs(a["yaw"] - b["yaw"]).max() <= 1e-12


def test_disk_node_store_gives_the_memory_result(survey):
    f = Flight(survey)
    args = (f.imu(), f.gnss(), f.rig, f.origin())
    a = trajectory.compute_from_tables(*args, store_factory=ins.NodeStore).columns
    b = trajectory.compute_from_tables(*args, store_factory=DiskNodeStore).columns
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_a_wrong_heading_is_caught_and_reinitialized(platforms):
    """Forced 170 deg off on a platform that moves: the monitor sees the GNSS contradict the INS,
    re-initializes from the data, and says so; the result is right."""
    flight = platforms["vehicle"]
    product = trajectory.compute(flight, heading="170")
    h = product.meta["health"]
    assert h["status"] == "ok" and h["reinitializations"] >= 1
    assert h["attempts"][0]["status"] == "diverged" and h["attempts"][0]["diverged_windows"]
    out = trajectory.write(product, flight / "products/w.parquet")
    s = json.loads(runner.invoke(app, ["evaluate", "trajectory", str(out), "--truth",
                                       str(flight / "truth/trajectory.parquet"), "--json"]).output)
    assert s["yaw_rmse_deg"] < 2.0


def test_datasheet_only_rig_still_gives_an_honest_trajectory(tmp_path):
    """The IMU 20x noisier than the rig file says (vibration), mounted upside down and turned: the
    filter measures the noise in motion, and its covariance matches its error (NEES in band)."""
    flight = _simulate(tmp_path / "shaky", "--duration", "60", "--seed", "8", "--imu-noise-factor", "20",
                       "--imu-mounting", "180,0,90")
    product = trajectory.compute(flight)
    used = product.meta["noise_used"]
    assert np.allclose(used["in_motion_gyro_sd"], 20 / 150, rtol=0.1)
    out = trajectory.write(product, flight / "products/t.parquet")
    s = json.loads(runner.invoke(app, ["evaluate", "trajectory", str(out), "--truth",
                                       str(flight / "truth/trajectory.parquet"), "--json"]).output)
    lo, hi = s["nees_band95"]
    assert lo <= s["nees_mean"] <= hi and s["pos_rmse_h_m"] < 0.15


# ----------------------------------------------------------------------------- too little data, output


@pytest.mark.parametrize("filter, epochs", [("ins", 2), ("kf12", 3), ("kf18", 3)])
def test_a_log_cut_after_a_second_is_refused_not_returned_as_a_trajectory(data_dir, tmp_path, filter, epochs):
    """The first 100 kB of a real copter log: 0.76 s, 17 IMU samples, 2 GNSS fixes in the INS's
    span (the linear filters take the fix they start from too: 3). Each filter ran and returned a
    trajectory (the INS's health said "ok": no window had the epochs to judge it); now one clear
    error naming the filter and what is missing, exit 2, no product."""
    log = tmp_path / "cut.bin"
    log.write_bytes((data_dir / "autopilot/uobflightlab_copter_20230706_101218.bin").read_bytes()[:100_000])
    r = runner.invoke(app, ["import", "dataflash", str(log), "--out", str(tmp_path / "f")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["trajectory", str(tmp_path / "f"), "--filter", filter])
    text = " ".join(r.output.split())
    assert r.exit_code == 2, r.output
    assert f"--filter {filter}: too little data" in text and f"{epochs} GNSS position epoch(s)" in text
    assert f"at least {health.MIN_EPOCHS}" in text
    assert not list((tmp_path / "f").glob("products/trajectory*"))


def test_centred_rate_is_the_filters_lever_rate_at_every_sample():
    """The output's lever-arm rate, vectorized, is the filter's (:func:`ins._lever_rate`, bias 0)
    at every sample, the log's ends included."""
    gyro = np.random.default_rng(3).normal(0, 0.1, (57, 3))
    var = np.empty(3)
    for count in (1, 4, 5, 20, 80):
        got = trajectory.centred_rate(gyro, np.arange(len(gyro)), count)
        want = np.array([ins._lever_rate(gyro, i, count, np.zeros(3), np.ones(3), 0.01, var)
                         for i in range(len(gyro))])
        assert np.allclose(got, want, rtol=0, atol=1e-15), count
    assert np.allclose(trajectory.centred_rate(gyro, np.arange(10, 20), 1), gyro[10:20], rtol=0, atol=1e-15)


def test_output_velocity_takes_the_lever_rate_centred_not_one_gyro_sample(tmp_path, monkeypatch):
    """The IMU 20x noisier than its rig: the body-origin velocity's error against the truth with
    one gyro sample per row (the old output) and with the filter's centred mean over a node
    interval. Measured (seed 8): 1.74 -> 1.19 cm/s north and east RMS, vertical 0.62 -> 0.60."""
    flight = _simulate(tmp_path / "shaky", "--duration", "60", "--seed", "8", "--imu-noise-factor", "20")
    product = trajectory.compute(flight)
    truth = read_table(flight / "truth/trajectory.parquet")

    def rms(cols):
        tr = trajectory.interpolate(truth, cols["t_gps"], ["vn", "ve", "vd"])
        return np.sqrt(np.mean(np.stack([cols[k] - tr[k] for k in ("vn", "ve", "vd")], 1) ** 2, 0))

    centred = rms(product.columns)
    centred_rate = trajectory.centred_rate
    monkeypatch.setattr(trajectory, "centred_rate", lambda gyro, idx, count: centred_rate(gyro, idx, 1))
    one_sample = rms(trajectory.TrajectoryProduct(chunks=product.chunks).columns)
    product.close()
    assert np.all(centred[:2] < 0.8 * one_sample[:2]) and np.all(centred[:2] < 0.014), (centred, one_sample)


def test_a_failed_trajectory_write_stages_each_file_once_and_leaves_nothing(tmp_path):
    """The table is written under one temporary name (``.t.partial-PID.parquet``, not staged a
    second time by the table writer), and a failure mid-table leaves no file."""
    seen = []

    def chunks():
        cols = {"t_gps": np.arange(3.0), "n": np.zeros(3)}
        yield cols
        seen.extend(sorted(p.name for p in tmp_path.iterdir()))
        raise RuntimeError("the disk filled")

    product = trajectory.TrajectoryProduct(chunks=chunks, epochs={"t_gps": np.zeros(2)},
                                           meta={"origin_lat_lon_rad_h_m": [0.0, 0.0, 0.0]})
    with pytest.raises(RuntimeError, match="disk filled"):
        trajectory.write(product, tmp_path / "t.parquet")
    assert seen == [f".t.partial-{os.getpid()}.parquet"]
    assert not list(tmp_path.iterdir())

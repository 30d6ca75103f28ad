"""Autopilot logs (PX4 ULog, ArduPilot DataFlash) into flight folders, checked on real logs."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from aeromap import frames, timebase
from aeromap.cli.main import app
from aeromap.errors import ConfigError
from aeromap.formats import mip, rtklib_pos
from aeromap.nav import align
from aeromap.pipeline import evaluate
from aeromap.pipeline.autopilot import events
from aeromap.pipeline.autopilot.dataflash import read_dataflash
from aeromap.pipeline.autopilot.flight import import_dataflash, import_ulog
from aeromap.pipeline.autopilot.log import GnssSeries, fit_boot_to_gps
from aeromap.pipeline.autopilot.ulog import read_ulog
from aeromap.pipeline.navdata import load_gnss, load_imu
from aeromap.pipeline.tables import read_table, write_table
from aeromap.rig import load_flight_toml

PX4 = "autopilot/pyulog_sample_log_small.ulg"
PX4_NO_GNSS = "autopilot/pyulog_sample_appended_multiple.ulg"
COPTER = "autopilot/dronekit_la_log171.bin"
PLANE = "autopilot/pymavlink_test.BIN"
runner = CliRunner()


@pytest.fixture(scope="module")
def copter_flight(tmp_path_factory):
    from pathlib import Path

    out = tmp_path_factory.mktemp("copter") / "flight"
    summary = import_dataflash(Path(__file__).parent / "data" / COPTER, out)
    return out, summary


def test_ulog_import_writes_every_sample_on_gps_time(data_dir, tmp_path):
    from pyulog import ULog

    summary = import_ulog(data_dir / PX4, tmp_path / "f")
    u = ULog(str(data_dir / PX4), ["sensor_combined", "vehicle_gps_position"])
    sc, gps = u.get_dataset("sensor_combined").data, u.get_dataset("vehicle_gps_position").data
    rig, meta = load_flight_toml(tmp_path / "f/flight.toml")
    imu = load_imu(tmp_path / "f", rig)
    # every logged sample, at the logged rate, values as float32 in body axes
    assert len(imu.t) == len(sc["timestamp"]) == summary["imu_rows"]
    assert np.allclose(imu.gyro_body[:, 0], sc["gyro_rad[0]"], atol=1e-6)
    assert 190 < summary["imu_rate_hz"] < 215
    # GNSS: each epoch on the receiver's own time, UTC + 18 leap seconds, with eph/epv as sds
    g = load_gnss(tmp_path / "f", rig)
    utc = gps["time_utc_usec"] * 1e-6
    assert np.allclose(g.t, utc - timebase.GPS_EPOCH_UNIX + 18.0, atol=1e-3)
    assert np.allclose(g.sd_ned[:, 0], gps["eph"], atol=1e-3) and np.allclose(g.sd_ned[:, 2], gps["epv"], atol=1e-3)
    assert np.allclose(np.degrees(g.llh[:, 0]), gps["lat"] * 1e-7, atol=1e-8)
    assert (g.quality == rtklib_pos.Q_SINGLE).all()
    # the IMU clock: a GNSS epoch received at boot time b was measured at b - EKF2_GPS_DELAY
    delay = meta["import"]["gnss_delay_s"]
    assert delay == pytest.approx(0.110) and meta["import"]["gnss_delay_from"] == "EKF2_GPS_DELAY"
    boot_imu = sc["timestamp"] * 1e-6
    boot_to_gps = np.interp(gps["timestamp"] * 1e-6 - delay, boot_imu, imu.t)
    assert np.median(np.abs(boot_to_gps - g.t)) < 0.01
    # the rig says where each value came from
    assert rig.platform.kind == "multicopter" and "MAV_TYPE=22" in meta["rig_from"]["platform.kind"]
    assert meta["rig_from"]["imu.lever_arm_m"] == "EKF2_IMU_POS_X/EKF2_IMU_POS_Y/EKF2_IMU_POS_Z"
    assert np.allclose(rig.imu.mounting.C_sensor_to_body, np.eye(3))
    assert imu.rpy is not None and np.isfinite(imu.rpy).all()
    assert meta["import"]["dropouts"]["count"] == 1


def test_ulog_instances_and_low_rate_imu(data_dir, tmp_path):
    log = read_ulog(data_dir / PX4, imu_instance=1)
    assert log.imu.source == "vehicle_imu[1]"  # 2 Hz delta angles beat 1 Hz raw samples
    summary = import_ulog(data_dir / PX4, tmp_path / "f", imu_instance=1)
    assert summary["imu_rate_hz"] < 5 and any("logged at" in w for w in summary["warnings"])
    with pytest.raises(ConfigError, match=r"--imu-instance 7.*vehicle_imu\[2\]"):
        read_ulog(data_dir / PX4, imu_instance=7)
    with pytest.raises(ConfigError, match="--gnss-instance 3"):
        read_ulog(data_dir / PX4, gnss_instance=3)


def test_ulog_without_gnss_time_fails_clearly(data_dir, tmp_path):
    with pytest.raises(ConfigError, match="no GNSS time in the log"):
        import_ulog(data_dir / PX4_NO_GNSS, tmp_path / "f")
    assert not (tmp_path / "f/flight.toml").exists()


def test_ulog_truncated_mid_message(data_dir, tmp_path):
    full = (data_dir / PX4).read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(full[: int(len(full) * 0.93) + 3])
    whole = read_ulog(data_dir / PX4)
    part = read_ulog(cut)
    assert 0 < len(part.imu.t_boot) <= len(whole.imu.t_boot)
    assert np.array_equal(part.imu.gyro, whole.imu.gyro[: len(part.imu.gyro)])


def test_ulog_cut_inside_its_definitions_is_said_damaged_and_json_stays_json(data_dir, tmp_path):
    """A ULog cut inside its format definitions (pyulog prints "File corruption detected" to stdout
    and reads no data): inspect --json still prints one JSON document that counts the damage, and
    the import names the file and the damage, not an --imu-instance the user never gave."""
    cut = tmp_path / "cut.ulg"
    cut.write_bytes((data_dir / PX4).read_bytes()[:10_000])
    r = runner.invoke(app, ["inspect", str(cut), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["errors"] >= 1 and s["skipped"] == {"file_corruption": 1}
    r = runner.invoke(app, ["import", "ulog", str(cut), "--out", str(tmp_path / "f")])
    line = " ".join(r.output.split())
    assert r.exit_code == 2 and line.startswith(f"error: {cut}: no IMU in the log") and "damaged" in line, r.output
    assert "--imu-instance" not in line and "File corruption" not in r.output
    assert not (tmp_path / "f/flight.toml").exists()


def test_inspect_describes_a_dataflash_log_whose_attitude_has_no_time_field(data_dir, monkeypatch):
    """Old firmware logged ATT without TimeUS/TimeMS: inspect still describes the log (its span from
    what carries a time) instead of stopping at the first message it cannot place."""
    from aeromap.pipeline.autopilot import dataflash
    from aeromap.pipeline.autopilot.inspect import inspect_dataflash

    columns = dataflash.Messages.columns

    def untimed_att(self, name):
        c = columns(self, name)
        return {k: v for k, v in c.items() if k not in ("TimeUS", "TimeMS")} if c and name == "ATT" else c

    whole = inspect_dataflash(data_dir / COPTER_43)
    monkeypatch.setattr(dataflash.Messages, "columns", untimed_att)
    s = inspect_dataflash(data_dir / COPTER_43)
    assert s["records"] == whole["records"] and s["gnss"] == whole["gnss"]
    assert whole["boot_start_s"] <= s["boot_start_s"] < s["boot_end_s"] <= whole["boot_end_s"]


def test_dataflash_copter_crash_trim_delay_and_accuracies(copter_flight, data_dir):
    out, summary = copter_flight
    rig, meta = load_flight_toml(out / "flight.toml")
    log = read_dataflash(data_dir / COPTER)
    # the mounting is the level trim: gravity at rest then agrees with the autopilot's roll
    t = log.imu.t_boot
    rest = align.detect_stationary(t, log.imu.gyro, log.imu.accel) & (t < 45)
    R = rig.imu.mounting.C_sensor_to_body
    att = (log.attitude.t_boot > t[rest][0]) & (log.attitude.t_boot < t[rest][-1])
    att_roll = np.degrees(log.attitude.rpy[att, 0].mean())
    mounted = np.degrees(align.level(R @ log.imu.accel[rest].mean(0))[0])
    raw = np.degrees(align.level(log.imu.accel[rest].mean(0))[0])
    assert abs(mounted - att_roll) < 0.5 < 1.0 < abs(raw - att_roll)
    assert "AHRS_TRIM_X" in meta["rig_from"]["imu.mounting"]
    assert meta["import"]["gnss_delay_from"] == "EKF_POS_DELAY" and summary["gnss_delay_s"] == 0.2
    assert rig.platform.kind == "multicopter" and "Copter" in meta["rig_from"]["platform.kind"]
    # the log ends tipped over: the flight stops before the crash
    assert summary["crash"] and summary["end_gps"] < summary["crash"][0]["t_gps"]
    imu = load_imu(out, rig)
    assert imu.t[-1] == pytest.approx(summary["end_gps"])
    assert summary["imu_rate_hz"] == pytest.approx(50, abs=0.5) and summary["warnings"]
    # in-flight vibration, far above what the IMU reads at rest
    rest_sd = np.linalg.norm(np.diff(log.imu.accel[rest], axis=0).std(0)) / np.sqrt(6)
    assert rig.imu.accel_noise_sd > 0.05
    assert rest_sd < rig.imu.accel_noise_sd * 3
    # UBX3 accuracies are the epochs' sds
    g = load_gnss(out, rig)
    # heights: the log's AMSL plus EGM96 (PROJ's grid, computed here on its own), i.e. ellipsoidal
    from pyproj import Transformer

    fixes = log.gnss.fix_type >= 3
    lat0, lon0, msl0 = log.gnss.lat_deg[fixes][0], log.gnss.lon_deg[fixes][0], log.gnss.h[fixes][0]
    _, _, h_ell = Transformer.from_crs("EPSG:4326+5773", "EPSG:4979", always_xy=True).transform(lon0, lat0, msl0)
    assert 15 < h_ell - msl0 < 25  # EGM96 undulation at Canberra, about 19-20 m
    assert g.llh[0, 2] == pytest.approx(h_ell, abs=0.01) and "EGM96" in meta["sources"]["gnss_height"]
    assert np.median(g.sd_ned[:, 0]) < 2.0 and "UBX3" in meta["sources"]["gnss_accuracy"]
    # the reference: the EKF's NED about an origin fitted to the GNSS, before the crash
    ref = read_table(out / "reference/autopilot.parquet")
    side = json.loads((out / "reference/autopilot.parquet.json").read_text())
    assert side["reference"] == "autopilot" and "fitted" in side["origin"] or "not in the log" in side["origin"]
    assert ref["t_gps"][-1] <= summary["end_gps"] + 0.2
    ok = np.isfinite(ref["lat"])
    ref_ned = frames.geodetic_to_ned(ref["lat"][ok], ref["lon"][ok], ref["h"][ok], *g.llh[0])
    gnss_ned = frames.geodetic_to_ned(g.llh[:, 0], g.llh[:, 1], g.llh[:, 2], *g.llh[0])
    at = np.stack([np.interp(g.t, ref["t_gps"][ok], ref_ned[:, k]) for k in range(3)], 1)
    assert np.median(np.hypot(*(at - gnss_ned)[:, :2].T)) < 1.0


def test_dataflash_instances(data_dir):
    assert read_dataflash(data_dir / COPTER, imu_instance=2).imu.source == "IMU3"
    with pytest.raises(ConfigError, match="IMU instance 3"):
        read_dataflash(data_dir / COPTER, imu_instance=3)


def test_dataflash_truncated_plane_with_origin(data_dir, tmp_path):
    log = read_dataflash(data_dir / PLANE)
    assert log.skipped.as_dict()["truncated_last_message_bytes"] == 24
    assert log.platform.value == "fixed_wing" and log.gnss_delay_s.source == "EK2_GPS_DELAY"
    assert "GPA" in log.gnss.accuracy_source
    summary = import_dataflash(data_dir / PLANE, tmp_path / "f")
    g = load_gnss(tmp_path / "f", load_flight_toml(tmp_path / "f/flight.toml")[0])
    assert np.allclose(g.sd_ned[:, 0], 1.61, atol=0.2) and summary["gnss_epochs"] == 5
    assert log.position.source.startswith("POS")


def test_dataflash_cut_before_the_first_fix_fails_clearly(data_dir, tmp_path):
    cut = tmp_path / "no_fix.bin"
    cut.write_bytes((data_dir / COPTER).read_bytes()[:400_001])
    log = read_dataflash(cut)
    assert log.gnss is not None and (log.gnss.fix_type < 3).all()
    with pytest.raises(ConfigError, match="none with a GPS time"):
        import_dataflash(cut, tmp_path / "f")


def test_clock_fit_recovers_offset_drift_and_delay():
    rng = np.random.default_rng(3)
    t_meas = np.arange(0, 600, 0.2) + 40.0  # boot time of each measurement
    t_gps = 1.3e9 + 7.25 + (t_meas - 40.0) * (1 + 40e-6)
    rx = t_meas + 0.11 + rng.exponential(0.004, len(t_meas))  # received after the delay, with jitter
    rx[::97] += 0.3  # late deliveries
    n = len(rx)
    g = GnssSeries(rx, t_gps, *(np.zeros(n),) * 3, np.zeros((n, 3)), *(np.ones(n),) * 3, np.full(n, 3),
                   np.full(n, 10), True, "test", "test")
    fit = fit_boot_to_gps(g, 0.11, "test")
    assert fit.drift * 1e6 == pytest.approx(40, abs=1.0)  # 1 ppm: 0.6 ms over the log
    assert np.abs(fit.to_gps(t_meas) - t_gps).max() < 0.012
    assert fit.rejected >= n // 97


def test_clock_fit_drift_sd_is_the_scatter_of_the_fitted_drift():
    """The drift's sd the fit reports is what its drift scatters by over repeated noisy logs; a
    log too short to fit a drift reports none (the drift is then not known)."""
    rng = np.random.default_rng(5)
    t_meas = np.arange(0, 100, 0.2) + 40.0
    drifts, sds = [], []
    for _ in range(200):
        rx = t_meas + 0.12 + rng.normal(0, 0.002, len(t_meas))
        n = len(rx)
        g = GnssSeries(rx, 1.3e9 + t_meas, *(np.zeros(n),) * 3, np.zeros((n, 3)), *(np.ones(n),) * 3,
                       np.full(n, 3), np.full(n, 10), True, "test", "test")
        fit = fit_boot_to_gps(g, 0.12, "test")
        drifts.append(fit.drift)
        sds.append(fit.drift_sd)
    assert np.std(drifts) == pytest.approx(np.median(sds), rel=0.15)
    # a straight line through 500 epochs spread evenly over 100 s with 2 ms of noise: sd · √(12/N) / span
    assert np.median(sds) == pytest.approx(0.002 * np.sqrt(12 / 500) / 100.0, rel=0.05)
    short = GnssSeries(rx[:20], 1.3e9 + t_meas[:20], *(np.zeros(20),) * 3, np.zeros((20, 3)), *(np.ones(20),) * 3,
                       np.full(20, 3), np.full(20, 10), True, "test", "test")
    assert fit_boot_to_gps(short, 0.12, "test").drift_sd is None


def test_unexplained_steps_find_resets_and_nothing_else():
    t_imu = np.arange(0, 20, 0.004)
    gyro = np.zeros((len(t_imu), 3))
    gyro[:, 2] = 0.3 * np.sin(t_imu)  # turning
    gyro[:, 0] = 0.2 * np.cos(2 * t_imu)
    t_att = np.arange(0, 20, 0.02)
    roll = 0.1 * np.sin(2 * t_att)
    yaw = 0.3 * (1 - np.cos(t_att))
    rpy = np.stack([roll, np.zeros_like(t_att), yaw], 1)
    assert events.steps(t_att, rpy, t_imu, gyro) == []
    jumped = rpy.copy()
    jumped[t_att >= 8.0, 2] += np.radians(12)
    jumped[t_att >= 15.0, 0] += np.radians(8)
    found = events.steps(t_att, jumped, t_imu, gyro)
    assert [round(s.t, 2) for s in found] == [8.0, 15.0]
    assert np.degrees(found[0].yaw) == pytest.approx(12, abs=0.5) and np.degrees(found[1].tilt) == pytest.approx(8, abs=0.5)


def test_evaluate_reference_says_it_is_no_truth_and_skips_yaw_before_the_reset(copter_flight, tmp_path):
    out, summary = copter_flight
    ref = read_table(out / "reference/autopilot.parquet")
    side = json.loads((out / "reference/autopilot.parquet.json").read_text())
    n = len(ref["t_gps"])
    traj = {**ref, **{k: np.ones(n) for k in ("sd_n", "sd_e", "sd_d", "sd_roll", "sd_pitch", "sd_yaw")},
            **{k: np.zeros(n) for k in ("cov_ne", "cov_nd", "cov_ed")}}
    ok = np.isfinite(ref["lat"])
    traj = {k: v[ok] for k, v in traj.items()}
    last = side["last_yaw_reset_gps"]
    traj["yaw"] = np.where(traj["t_gps"] > last, traj["yaw"], traj["yaw"] + 0.5)  # off only before the reset
    write_table(tmp_path / "t.parquet", traj)
    r = evaluate.evaluate(tmp_path / "t.parquet", reference=out / "reference/autopilot.parquet", flight=out)
    assert r["reference"] == "autopilot" and "no truth" in r["note"]
    assert r["yaw_compared_after_gps"] == last and r["yaw_rmse_deg"] < 1e-6
    assert r["pos_rmse_h_m"] < 1e-6 and r["roll_rmse_deg"] < 1e-6
    # the raw IMU attitude is the autopilot's own: no ratio of two near-zero figures
    assert "raw_imu_roll_rmse_deg" in r and "ratio_roll_rmse_deg" in r and r["ratio_roll_rmse_deg"] is None
    assert "autopilot's estimate" in r["raw_imu_note"]
    with pytest.raises(ConfigError, match="give one of --truth"):
        evaluate.evaluate(tmp_path / "t.parquet", flight=out)
    from aeromap.pipeline.trajectory import Outages

    with pytest.raises(ConfigError, match="--reference .*: not with --outages"):  # was dropped without a word
        evaluate.evaluate(tmp_path / "t.parquet", reference=out / "reference/autopilot.parquet", flight=out,
                          outages=Outages.parse("10:30:5"))


def test_copter_trajectory_height_stays_on_the_gnss_across_the_imu_logging_gap(copter_flight):
    """Given the ArduCopter 3.3 log, whose IMU logging stops for 2.02 s on the ground before the
    take-off (its first sample after the gap reads 4.9 m/s² off gravity), when ins + RTS runs with
    defaults, then the trajectory's height follows the GNSS's within its noise and no epoch after
    the gap is rejected. The INS used to integrate that gap with the noise of two sample intervals:
    it believed a 3.8 m drop, rejected 5 epochs, reset, and the smoother bent the 28 s before the
    gap 4.5 m up into the GNSS error state (height RMS against the GNSS 1.81 m, now 0.18 m)."""
    from aeromap.pipeline import trajectory

    out, _ = copter_flight
    rig, _ = load_flight_toml(out / "flight.toml")
    imu = load_imu(out, rig)
    assert np.diff(imu.t).max() > 2.0  # the gap this test is about
    product = trajectory.compute(out)
    est, origin = product.columns, product.meta["origin_lat_lon_rad_h_m"]
    g = load_gnss(out, rig)
    inside = (g.t >= est["t_gps"][0]) & (g.t <= est["t_gps"][-1])
    gnss_d = frames.geodetic_to_ned(g.llh[inside, 0], g.llh[inside, 1], g.llh[inside, 2], *origin)[:, 2]
    traj_d = np.interp(g.t[inside], est["t_gps"], est["d"])
    assert np.sqrt(np.mean((traj_d - gnss_d) ** 2)) < 0.5
    counts = product.meta["epoch_counts"]
    product.close()
    assert counts["outlier"] == counts["reset"] == 0


def test_dataflash_imu_and_gnss_gaps_are_reported(copter_flight, data_dir, tmp_path):
    """Given the ArduCopter 3.3 log, whose IMU logging stops for 2.02 s about a minute in, when it
    is imported and inspected, then flight.toml's dropouts (the ULog's schema: count, total_s,
    max_s, and max_at_s after the start) give that gap where the imported IMU has it, ``aeromap
    inspect`` finds it in the raw log, and the import's console says it (it used to say ``{}``)."""
    out, summary = copter_flight
    rig, meta = load_flight_toml(out / "flight.toml")
    gaps = meta["import"]["dropouts"]
    assert gaps == summary["dropouts"] and {"imu", "gnss"} <= set(gaps)
    imu = gaps["imu"]
    assert imu["count"] >= 1 and imu["max_s"] == pytest.approx(2.02, abs=0.01) and imu["total_s"] >= imu["max_s"]
    t = load_imu(out, rig).t
    k = int(np.argmax(np.diff(t)))
    assert t[k] - t[0] == pytest.approx(imu["max_at_s"], abs=1e-3) and 55 < imu["max_at_s"] < 65
    assert gaps["gnss"]["count"] >= 1  # the GNSS's messages stop with the logging
    result = runner.invoke(app, ["inspect", "--json", str(data_dir / COPTER)])
    raw = json.loads(result.stdout)["dropouts"]["imu"]
    assert raw["max_s"] == pytest.approx(2.02, abs=0.01) and abs(raw["max_at_s"] - imu["max_at_s"]) < 1.0
    result = runner.invoke(app, ["import", "dataflash", str(data_dir / COPTER), "--out", str(tmp_path / "f")])
    assert result.exit_code == 0, result.output
    assert "gaps in the data: IMU 2 (the longest 2.02 s" in " ".join(result.stdout.split())


def test_held_out_selection():
    q = np.array([1, 2, 5, 5, 4, 1, 0])
    inside = np.array([1, 1, 1, 1, 1, 0, 1], bool)
    sel, which = evaluate.held_out_selection(q, inside, "best")
    assert which == "fix" and sel.tolist() == [True, False, False, False, False, False, False]
    sel, which = evaluate.held_out_selection(q, inside & (q != 1), "best")
    assert which == "float" and sel.sum() == 1
    sel, which = evaluate.held_out_selection(q, inside, "any")
    assert which == "any" and sel.sum() == 5
    assert evaluate.held_out_selection(q, inside, "single")[0].sum() == 2
    with pytest.raises(ConfigError, match="--held-out"):
        evaluate.held_out_selection(q, inside, "rtk")


def test_cli_import_and_inspect(data_dir, tmp_path):
    result = runner.invoke(app, ["import", "dataflash", str(data_dir / PLANE), "--out", str(tmp_path / "f")])
    assert result.exit_code == 0, result.output
    assert "EK2_GPS_DELAY" in result.stdout and (tmp_path / "f/raw/imu.mip").exists()
    assert len(mip.parse((tmp_path / "f/raw/imu.mip").read_bytes()).tables["filter"]["roll"]) > 0
    result = runner.invoke(app, ["inspect", "--json", str(data_dir / PX4), str(data_dir / PLANE)])
    ulog, df = [json.loads(line) for line in result.stdout.splitlines()]
    assert ulog["format"] == "ulog" and ulog["topics"]["sensor_accel[2]"]["count"] == 6
    assert ulog["gnss"]["fix_types"] == {"3D": 32} and ulog["t_start_gps"] is not None
    assert df["format"] == "dataflash" and df["message_types"]["GPS"]["count"] == 5
    assert df["skipped"]["truncated_last_message_bytes"] == 24
    result = runner.invoke(app, ["import", "ulog", str(data_dir / PX4_NO_GNSS), "--out", str(tmp_path / "g")])
    assert result.exit_code == 2 and "no GNSS time in the log" in " ".join(result.output.split())
    assert not (tmp_path / "g").exists()


def test_import_refuses_a_folder_in_use_and_replaces_it_whole_with_force(data_dir, tmp_path):
    """An import over another flight must not leave that flight's files beside the new ones."""
    flight = tmp_path / "f"
    (flight / "raw").mkdir(parents=True)
    (flight / "raw/lidar.pcap").write_bytes(b"another flight")
    for kind, log in (("dataflash", PLANE), ("ulog", PX4)):
        result = runner.invoke(app, ["import", kind, str(data_dir / log), "--out", str(flight)])
        assert result.exit_code == 2 and "not empty" in result.output and "--force" in result.output
        assert (flight / "raw/lidar.pcap").exists() and not (flight / "flight.toml").exists()
    result = runner.invoke(app, ["import", "ulog", str(data_dir / PX4), "--out", str(flight), "--force"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (flight / "raw").iterdir()) == ["gnss.pos", "imu.mip"]
    assert load_flight_toml(flight / "flight.toml")[1]["name"] == "f"


def test_board_rotations_are_proper_and_named_as_their_axes_go():
    from aeromap.pipeline.autopilot.log import BOARD_ROTATIONS_DEG, board_rotation

    for code in BOARD_ROTATIONS_DEG:
        R = board_rotation(code, "SENS_BOARD_ROT")
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(board_rotation(8, "x") @ [0, 1, 1], [0, -1, -1])  # ROLL_180
    assert np.allclose(board_rotation(2, "x") @ [1, 0, 0], [0, 1, 0])  # YAW_90: sensor x points right
    with pytest.raises(ConfigError, match="AHRS_ORIENTATION = 77"):
        board_rotation(77, "AHRS_ORIENTATION")


PX4_V3 = "autopilot/px4ulogrs_esc_status_log.ulg"
PX4_V5 = "autopilot/robologs_test.ulg"
PLANE_42 = "autopilot/flightdata_center_0003.bin"


def _ekf_minus_gnss_h_rms(flight, g):
    """lag (s) -> horizontal RMS (m) of the flight's reference (the autopilot's EKF) at the GNSS
    times less ``lag`` against the GNSS epochs ``g``: its minimum is where the two clocks agree."""
    ref = read_table(flight / "reference/autopilot.parquet")
    ok = np.isfinite(ref["lat"])
    ref_ned = frames.geodetic_to_ned(ref["lat"][ok], ref["lon"][ok], ref["h"][ok], *g.llh[0])
    gnss_ned = frames.geodetic_to_ned(g.llh[:, 0], g.llh[:, 1], g.llh[:, 2], *g.llh[0])

    def h_rms(lag):
        at = np.stack([np.interp(g.t - lag, ref["t_gps"][ok], ref_ned[:, k]) for k in range(2)], 1)
        return float(np.sqrt(np.mean(np.sum((at - gnss_ned[:, :2]) ** 2, 1))))

    return h_rms


def test_ulog_real_flight_dgps_low_rate_imu_antenna_lever_and_clock(data_dir, tmp_path):
    """PX4 on a Pixhawk 2 (2019): sensor_combined logged at 10 Hz, DGPS fixes, EKF2_GPS_POS_Y."""
    from pyulog import ULog

    summary = import_ulog(data_dir / PX4_V3, tmp_path / "f")
    gps = ULog(str(data_dir / PX4_V3), ["vehicle_gps_position"]).get_dataset("vehicle_gps_position").data
    rig, meta = load_flight_toml(tmp_path / "f/flight.toml")
    g = load_gnss(tmp_path / "f", rig)
    # UTC of 2019 + 18 leap seconds; fix type 4 (SBAS/DGPS) kept as DGPS; ellipsoidal heights as logged
    assert np.allclose(g.t, gps["time_utc_usec"] * 1e-6 - timebase.GPS_EPOCH_UNIX + 18.0, atol=1e-3)
    assert len(g.t) == 179 and (g.quality == rtklib_pos.Q_DGPS).all()
    assert np.allclose(g.llh[:, 2], gps["alt_ellipsoid"] * 1e-3, atol=1e-3)
    assert np.allclose(g.sd_ned[:, 0], gps["eph"], atol=1e-3)
    # the IMU at its logged 10 Hz, said so; the antenna lever arm from EKF2_GPS_POS_*
    assert 9.0 < summary["imu_rate_hz"] < 10.5 and any("logged at 9.6 Hz" in w for w in summary["warnings"])
    assert rig.gnss.antenna.lever_arm_m == pytest.approx((0.0, 0.046, 0.0))
    assert meta["rig_from"]["gnss.antenna_lever_arm_m"] == "EKF2_GPS_POS_X/EKF2_GPS_POS_Y/EKF2_GPS_POS_Z"
    assert rig.platform.kind == "multicopter" and "MAV_TYPE=2" in meta["rig_from"]["platform.kind"]
    assert meta["import"]["clock_fit"]["drift_ppm"] == pytest.approx(-9.3, abs=1.0)
    assert meta["import"]["clock_fit"]["residual_rms_ms"] < 6
    # the boot clock is on GPS time: the autopilot's EKF (placed through the fit and EKF2_GPS_DELAY)
    # sits on the GNSS at zero lag, 0.2 m, and 0.8 m away a third of a second later
    h_rms = _ekf_minus_gnss_h_rms(tmp_path / "f", g)
    assert h_rms(0.0) < 0.25 < 0.6 < h_rms(0.3)
    with pytest.raises(ConfigError, match=r"--imu-instance 0: no such IMU in the log \(it has: sensor_combined\[0\]\)"):
        read_ulog(data_dir / PX4_V3, imu_instance=0)


def test_ulog_two_imus_two_receivers_on_the_ground(data_dir, tmp_path):
    """PX4 1.12 on a Pixhawk 4, 9 s on the ground: two IMUs, two GNSS topics, a late estimator."""
    assert read_ulog(data_dir / PX4_V5, imu_instance=1).imu.source == "vehicle_imu[1]"
    with pytest.raises(ConfigError, match=r"--imu-instance 2.*vehicle_imu\[1\]"):
        read_ulog(data_dir / PX4_V5, imu_instance=2)
    default, second = read_ulog(data_dir / PX4_V5), read_ulog(data_dir / PX4_V5, gnss_instance=0)
    assert (default.gnss.source, len(default.gnss.t_gps)) == ("vehicle_gps_position[0]", 19)
    assert (second.gnss.source, len(second.gnss.t_gps)) == ("sensor_gps[0]", 10)
    assert np.isin(second.gnss.t_gps, default.gnss.t_gps).all()  # the same receiver's epochs, fewer logged
    summary = import_ulog(data_dir / PX4_V5, tmp_path / "f")
    rig, meta = load_flight_toml(tmp_path / "f/flight.toml")
    # the estimator starts 3.4 s into the log: the flight is its span, every IMU row has an attitude
    imu = load_imu(tmp_path / "f", rig)
    outside = meta["import"]["imu_outside_estimate"]
    assert outside["before"] == 625 and outside["after"] > 0 and np.isfinite(imu.rpy).all()
    assert summary["imu_rows"] == 1737 - outside["before"] - outside["after"] and 195 < summary["imu_rate_hz"] < 205
    # 2023: UTC + 18 s; the vehicle never moved (a 9-m height wander inside its 4.9-m epv is no climb)
    u = default.gnss
    assert np.allclose(u.t_gps, _utc_s(data_dir / PX4_V5) - timebase.GPS_EPOCH_UNIX + 18.0, atol=1e-3)
    assert events.moving_since(u.t_boot, u.vel_ned, u.h, u.sd_v, u.sd_vel) is None
    assert events.moving_since(u.t_boot, u.vel_ned, u.h) is not None
    assert "never moved" in meta["rig_from"]["imu.accel_noise_sd"]
    # the EKF's two heading resets at start-up are the reference's; it has no global position yet
    side = json.loads((tmp_path / "f/reference/autopilot.parquet.json").read_text())
    assert [r["source"] for r in side["yaw_resets"]] == ["vehicle_local_position.heading_reset_counter"] * 2
    assert side["position"] is None and not np.isfinite(read_table(tmp_path / "f/reference/autopilot.parquet")["lat"]).any()


def _utc_s(path):
    from pyulog import ULog

    return ULog(str(path), ["vehicle_gps_position"]).get_dataset("vehicle_gps_position").data["time_utc_usec"] * 1e-6


def test_dataflash_modern_plane_gnss_clock_and_missing_imu(data_dir):
    """ArduPlane 4.2.3 on an Omnibus F4 Pro: GPS/GPA with instance fields, XKF1, POS, ORGN; no IMU logged."""
    import datetime

    from aeromap.pipeline.autopilot.dataflash import TYPES, Messages, gnss_delay, gnss_series, open_dataflash
    from aeromap.pipeline.autopilot.inspect import inspect_dataflash

    with pytest.raises(ConfigError, match=r"no IMU messages; LOG_BITMASK=1029 leaves IMU logging"):
        read_dataflash(data_dir / PLANE_42)
    reader = open_dataflash(data_dir / PLANE_42)
    msgs = Messages(reader, TYPES)
    g = gnss_series(msgs, 0)
    assert g.source == "GPS[I=0]" and g.accuracy_source == "GPA[I=0] HAcc/VAcc/SAcc"
    assert np.isnan(g.t_gps[0]) and np.isfinite(g.t_gps[1:]).all()  # the first epoch has no week yet
    # week 2347, 481578.0 s of week: 2025-01-03 13:46:00 UTC (18 leap seconds), worked out here by hand
    assert g.t_gps[1] == 2347 * 604800 + 481578.0
    utc = datetime.datetime(1980, 1, 6) + datetime.timedelta(weeks=2347, seconds=481578.0 - 18)
    assert utc == datetime.datetime(2025, 1, 3, 13, 46, 0)
    assert timebase.gps_to_utc(g.t_gps[1]) == pytest.approx(utc.replace(tzinfo=datetime.UTC).timestamp())
    # boot times are the driver's own fix times (GPA SMS), accuracies GPA's
    assert g.t_boot[1] == pytest.approx(10.174) and g.sd_h[1] == pytest.approx(2.05, abs=1e-6)
    # this board's clock runs 1850 ppm off GPS time: the fit takes it, 6 ms residual
    delay = gnss_delay(dict(reader.params), 0)
    assert delay.source.startswith("GPS_DELAY_MS=0")
    fit = fit_boot_to_gps(g, delay.value, PLANE_42)
    assert fit.drift * 1e6 == pytest.approx(1850, abs=10) and fit.residual_rms_s < 0.01 and fit.rejected == 0
    r = inspect_dataflash(data_dir / PLANE_42)
    assert r["duration_s"] == pytest.approx(48.86, abs=0.01) and r["firmware"][0] == "ArduPlane V4.2.3 (55685c43)"
    assert r["message_types"]["XKF1"]["count"] == 1034 and r["gnss"]["with_gps_time"] == 208


def test_evaluate_reference_keeps_raw_figures_on_the_reference_clock(data_dir, tmp_path):
    """A trajectory that found a time offset τ: the reference's attitude and velocity (the gyros' and
    accelerometers', logged on the IMU's clock) move onto its clock, and the raw IMU attitude with
    them; the reference's position stays as logged (the EKF fused each fix where the import placed
    it: the GNSS's time scale), and the raw GNSS figure does not depend on τ."""
    from aeromap.pipeline.trajectory import interpolate

    flight = tmp_path / "f"
    import_ulog(data_dir / PX4_V3, flight)
    ref = read_table(flight / "reference/autopilot.parquet")
    ref_meta = json.loads((flight / "reference/autopilot.parquet.json").read_text())
    assert ref_meta["clocks"] == {"position": "gnss", "velocity": "imu", "attitude": "imu"}
    ok = np.isfinite(ref["lat"])
    n = int(ok.sum())
    scores = {}
    for tau in (0.0, -0.3):
        logged = {k: np.asarray(v)[ok] for k, v in ref.items()}
        # the reference on a trajectory τ away: the IMU-clock parts at t + τ, the position as logged
        t = logged["t_gps"] + tau
        position = interpolate(logged, t, ["lat", "lon", "h", "n", "e", "d"])
        traj = {**logged, **position,
                **{k: np.ones(n) for k in ("sd_n", "sd_e", "sd_d", "sd_roll", "sd_pitch", "sd_yaw")},
                **{k: np.zeros(n) for k in ("cov_ne", "cov_nd", "cov_ed")}}
        path = tmp_path / f"t{tau}.parquet"
        write_table(path, traj)
        path.with_name(path.name + ".json").write_text(json.dumps(
            {"flight": str(flight), "time_scale": "gnss", "time_offset_s": tau, "time_offset_t_ref_imu": 0.0}))
        scores[tau] = evaluate.evaluate(path, reference=flight / "reference/autopilot.parquet")
    for r in scores.values():
        assert r["roll_rmse_deg"] < 1e-3 and r["pos_rmse_h_m"] < 1e-3 and r["vel_rmse_3d_mps"] < 1e-3
        assert r["raw_imu_roll_rmse_deg"] < 1e-3  # the same stream as the reference's attitude
        assert r["reference_clocks"]["position"] == "gnss"
    assert scores[-0.3]["raw_gnss_pos_rmse_h_m"] == pytest.approx(scores[0.0]["raw_gnss_pos_rmse_h_m"], abs=0.01)
    assert scores[0.0]["raw_gnss_pos_rmse_h_m"] < 0.25


COPTER_43 = "autopilot/uobflightlab_copter_20230706_101218.bin"


@pytest.fixture(scope="module")
def modern_copter(tmp_path_factory):
    from pathlib import Path

    out = tmp_path_factory.mktemp("copter43") / "flight"
    return out, import_dataflash(Path(__file__).parent / "data" / COPTER_43, out)


def test_dataflash_modern_copter_instances_lag_and_clock(modern_copter, data_dir):
    """ArduCopter 4.3.6 on a Cube Orange: three IMUs in one message with the instance field, a u-blox F9."""
    import datetime

    from aeromap.pipeline.autopilot.dataflash import TYPES, Messages, gnss_delay, open_dataflash

    reader = open_dataflash(data_dir / COPTER_43)
    msgs = Messages(reader, TYPES)
    imus = [msgs.instance("IMU", n, "IMU") for n in range(4)]
    assert [name for _, name in imus] == ["IMU[I=0]", "IMU[I=1]", "IMU[I=2]", "IMU[I=3]"] and imus[3][0] is None
    assert all(len(c["TimeUS"]) == 2450 for c, _ in imus[:3])
    assert not np.allclose(imus[0][0]["GyrX"], imus[1][0]["GyrX"])  # each instance its own sensor
    # GPS_DELAY_MS = 0: the u-blox driver's lag for the F9 the log names (120 ms), not a guess
    assert any(t.startswith("u-blox 1 HW: 00190000") for t in msgs.texts())
    assert gnss_delay(dict(reader.params), 0, msgs.texts()).value == pytest.approx(0.12)
    for texts, lag in ((["u-blox 1 HW:"], 0.22), (["u-blox 1 HW: 00040007 SW: 7.03 (45969)"], 0.22),
                       (["u-blox 2 HW: 00080000 SW: ROM CORE 3.01"], 0.2)):  # no version; u-blox 6; receiver 2's
        assert gnss_delay({"GPS_DELAY_MS": 0.0}, 0, texts).value == pytest.approx(lag), texts
    out, summary = modern_copter
    rig, meta = load_flight_toml(out / "flight.toml")
    assert summary["imu_source"] == "IMU[I=0]" and summary["imu_rate_hz"] == pytest.approx(25.0, abs=0.1)
    assert meta["import"]["gnss_delay_s"] == pytest.approx(0.12) and "00190000" in meta["import"]["gnss_delay_from"]
    assert meta["import"]["skipped"]["truncated_last_message_bytes"] == 35
    # the mounting is the board trim (AHRS_ORIENTATION 2 is applied by ArduPilot before logging)
    trim = frames.euler_to_dcm(-0.007720008958131075, 0.030868519097566605, 0.0)
    assert np.allclose(rig.imu.mounting.C_sensor_to_body, trim, atol=1e-6)
    assert "AHRS_ORIENTATION=2 already applied" in meta["rig_from"]["imu.mounting"]
    assert rig.platform.kind == "multicopter"
    # GPS week 2269 + 378756.4 s: 2023-07-06 09:12:18.4 UTC after 18 leap seconds, worked out by hand
    g = load_gnss(out, rig)
    gps = msgs.instance("GPS", 0, "GPS")[0]
    assert g.t[0] == pytest.approx(2269 * 604800 + 378756.4, abs=1e-6) and gps["GWk"][0] == 2269
    utc = datetime.datetime(1980, 1, 6) + datetime.timedelta(weeks=2269, seconds=378756.4 - 18)
    assert utc.strftime("%Y-%m-%d %H:%M:%S.%f")[:-5] == "2023-07-06 09:12:18.4"
    assert len(g.t) == 490 and np.median(g.sd_ned[:, 0]) == pytest.approx(0.27, abs=0.01)
    # the fix times (GPA SMS) against GPS time: a straight line to 0.3 ms, the Cube's clock -12 ppm
    fit = meta["import"]["clock_fit"]
    assert fit["residual_rms_ms"] < 1.0 and fit["drift_ppm"] == pytest.approx(-11.8, abs=1.0)
    # with that clock and lag the EKF's position (POS) sits on the GNSS at zero lag: 6 cm, 40 cm 0.2 s away
    h_rms = _ekf_minus_gnss_h_rms(out, g)
    assert h_rms(0.0) < 0.1 < 0.3 < min(h_rms(-0.2), h_rms(0.2))
    # the one yaw reset found (an attitude step the gyros did not measure) is EKF3's logged
    # "in-flight yaw alignment complete", 9.6 s into the log
    t_align = next(m["TimeUS"] for m in msgs.text["MSG"] if "IMU0 MAG0 in-flight yaw alignment" in m["Message"])
    gpa = msgs.instance("GPA", 0, "GPA")[0]
    boot_to_gps = g.t[0] - (gpa["SMS"][0] * 1e-3 - 0.12)
    (reset,) = meta["import"]["yaw_resets"]
    assert reset["t_gps"] == pytest.approx(t_align * 1e-6 + boot_to_gps, abs=0.5) and abs(reset["size_deg"]) > 2


def test_modern_copter_trajectory_clock_drift_and_reference_clocks(modern_copter, tmp_path):
    """The import maps the boot clock onto GPS time by a line fitted to 490 GNSS epochs, so the
    clock's drift is known to under a ppm: the trajectory's time offset carries that, not a drift of
    its own (estimated freely it "found" 1581 ± 407 ppm on this 98-s log, which moved the offset
    given at the first sample from -127 to -172 ms). Times are on the GNSS scale either way."""
    from aeromap.pipeline import trajectory

    out, _ = modern_copter
    _, meta = load_flight_toml(out / "flight.toml")
    fit = meta["import"]["clock_fit"]
    assert 0 < fit["drift_sd_ppm"] < 1.0
    product = trajectory.compute(out)
    m = product.meta
    assert abs(m["time_offset_drift_ppm"]) <= 3 * fit["drift_sd_ppm"]
    assert "clock fit" in m["time_offset_drift_prior"]
    assert m["options"]["time_drift_sd0"] == pytest.approx(fit["drift_sd_ppm"] * 1e-6)
    assert -0.2 < m["time_offset_s"] < -0.05 and m["time_offset_sd_s"] < 0.02
    # against the EKF: its position on the GNSS's time scale (as logged), its attitude on the IMU's
    # (moved by the offset found); with the whole reference moved by the offset h was 0.30 m
    r = evaluate.evaluate(trajectory.write(product, tmp_path / "ins.parquet"),
                          reference=out / "reference/autopilot.parquet")
    assert r["pos_rmse_h_m"] < 0.25 and r["roll_rmse_deg"] < 0.3 and r["pitch_rmse_deg"] < 0.3
    free = trajectory.compute(out, ins_options={"time_drift_sd0": 1e-3})  # the filter's own prior, as asked
    assert free.meta["time_offset_drift_prior"] == "given (time_drift_sd0)"
    free.close()

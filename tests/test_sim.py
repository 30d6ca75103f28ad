"""The virtual rig: raw files parse back to the simulated values; sensors have the configured noise."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from aeromap import frames, timebase
from aeromap.cli.main import app
from aeromap.cloud.georef import georeference
from aeromap.formats import mip, novatel, pcap, rtklib_pos
from aeromap.pipeline.lidar import LidarCapture, decode_capture
from aeromap.pipeline.tables import read_table
from aeromap.rig import GnssConfig, ImuConfig, Rig, load_flight_toml
from aeromap.sim import flight, missions, sensors
from aeromap.sim.environment import Environment
from aeromap.sim.scene import Scene, distance_to_scene

runner = CliRunner()
SEED = 5


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "flight"
    result = runner.invoke(app, ["simulate", str(out), "--duration", "12", "--seed", str(SEED), "--return-mode",
                                 "dual", "--pps-lost", "4:6", "--gnss-float-per-min", "6",
                                 "--gnss-outlier-rate", "0.02"])
    assert result.exit_code == 0, result.output
    return out


def test_folder_layout(sim):
    for rel in ("flight.toml", "raw/lidar.pcap", "raw/imu.mip", "raw/gnss.novatel", "raw/gnss.pos",
                "truth/trajectory.parquet", "truth/scene.json"):
        assert (sim / rel).is_file(), rel
    rig, meta = load_flight_toml(sim / "flight.toml")
    assert meta["simulated"] and meta["duration_s"] == 12.0 and rig.lidar.return_mode == "dual"
    truth = read_table(sim / "truth/trajectory.parquet")
    for k in ("t_gps", "lat", "lon", "h", "n", "e", "d", "vn", "ve", "vd", "roll", "pitch", "yaw"):
        assert k in truth
    assert np.median(np.diff(truth["t_gps"])) == pytest.approx(1 / 250, abs=1e-6)
    lat, lon, h = frames.ned_to_geodetic(np.stack([truth["n"], truth["e"], truth["d"]], 1),
                                         np.radians(meta["origin_lat_deg"]), np.radians(meta["origin_lon_deg"]),
                                         meta["origin_h_m"])
    assert np.allclose(lat, truth["lat"]) and np.allclose(h, truth["h"])


def _regenerated(meta, rig):
    m = missions.by_name(meta["mission"])
    truth = flight.fly(m, meta["duration_s"], env=Environment(), seed=meta["seed"])
    rng = np.random.default_rng(meta["seed"])
    imu = sensors.imu(truth, rig.imu, rng, lat_rad=np.radians(meta["origin_lat_deg"]))
    gnss = sensors.gnss(truth, rig.gnss, rng)
    return truth, imu, gnss


def test_imu_and_gnss_files_hold_the_simulated_values(sim):
    rig, meta = load_flight_toml(sim / "flight.toml")
    truth, imu, gnss = _regenerated(meta, rig)
    data = mip.parse((sim / "raw/imu.mip").read_bytes())
    assert data.skipped.total == 0
    t = data.tables["imu"]
    assert np.allclose(t["t_gps"], meta["start_gps"] + imu.t, atol=1e-9)
    assert np.allclose(t["acc_x"], imu.accel[:, 0], atol=1e-5) and np.allclose(t["gyro_z"], imu.gyro[:, 2], atol=1e-6)
    ef = data.tables["filter"]
    assert np.allclose(ef["yaw"], imu.euler[:, 2], atol=1e-6) and (ef["filter_state"] == 2).all()

    pos = rtklib_pos.parse((sim / "raw/gnss.pos").read_bytes()).columns
    lat, lon, h = frames.ned_to_geodetic(gnss.antenna_ned, np.radians(meta["origin_lat_deg"]),
                                         np.radians(meta["origin_lon_deg"]), meta["origin_h_m"])
    assert np.allclose(pos["lat_deg"], np.degrees(lat), atol=2e-9) and np.allclose(pos["h"], h, atol=1e-4)
    assert np.array_equal(pos["q"] == 2, ~gnss.fixed) and (~gnss.fixed).any()
    nov = novatel.parse((sim / "raw/gnss.novatel").read_bytes())
    bp = nov.logs["bestpos"]
    assert nov.skipped.total == 0 and len(nov.logs["bestvel"]["t_gps"]) == len(bp["t_gps"]) == len(gnss.t)
    assert np.allclose(bp["lat_deg"], np.degrees(lat), atol=1e-12) and np.allclose(bp["h"], h, atol=1e-4)
    assert np.array_equal(bp["pos_type"] == 34, ~gnss.fixed)
    assert np.allclose(bp["t_gps"], nov.logs["time"]["t_gps"])
    assert gnss.outlier.any()


def test_lidar_returns_lie_on_the_scene(sim):
    rig, meta = load_flight_toml(sim / "flight.toml")
    truth = read_table(sim / "truth/trajectory.parquet")
    cols = [c for c, _ in decode_capture(LidarCapture(sim / "raw/lidar.pcap"))]
    c = {k: np.concatenate([x[k] for x in cols]) for k in cols[0]}
    assert c["t_gps"].min() >= meta["start_gps"] - 1e-6 and c["t_gps"].max() <= meta["start_gps"] + 12.0
    p = georeference(c["t_gps"], np.stack([c["x"], c["y"], c["z"]], 1), truth["t_gps"],
                     np.stack([truth["n"], truth["e"], truth["d"]], 1),
                     np.stack([truth["roll"], truth["pitch"], truth["yaw"]], 1),
                     rig.lidar.mounting.C_sensor_to_body, rig.lidar.mounting.lever_arm_m)
    scene = Scene.from_json((sim / "truth/scene.json").read_text())
    dist, surface = distance_to_scene(scene, p)
    sd = rig.lidar.range_noise_sd_m
    assert np.sqrt(np.mean(dist**2)) < 1.2 * sd and np.percentile(dist, 99.9) < 5 * sd
    assert {1, 2, 3, 4} <= set(np.unique(surface))
    types, counts = np.unique(c["return_type"], return_counts=True)
    assert set(types) == {1, 2, 3}  # dual mode: trees split strongest and last


def test_lidar_time_sync_and_network_effects(sim):
    s = json.loads(runner.invoke(app, ["stats", str(sim), "--json"]).stdout)
    assert s["all_valid_fraction"] == pytest.approx(10 / 12, abs=0.02)  # PPS lost for 2 of 12 s
    buf = np.fromfile(sim / "raw/lidar.pcap", np.uint8)
    packets, _ = pcap.read_all(buf)
    assert np.all(np.diff(packets.ts_ns) >= 0)  # written in arrival order
    info = json.loads(runner.invoke(app, ["inspect", "--json", str(sim / "raw/lidar.pcap")]).stdout)
    assert info["lidar_clock_backwards"] > 0  # some packets overtaken on the way
    assert info["data_packet_rate_hz"] == pytest.approx(1508, rel=0.01)  # dual return


def test_imu_noise_statistics_match_the_configuration():
    truth = flight.fly(missions.hover(), 60.0, env=Environment(), seed=2)
    cfg = ImuConfig()
    imu = sensors.imu(truth, cfg, np.random.default_rng(0))
    b = sensors.body_truth(truth, sensors.sample_indices(truth, cfg.rate_hz))
    R = cfg.mounting.C_sensor_to_body
    gyro_err = imu.gyro - b["omega_body"] @ R - imu.gyro_bias
    assert np.std(gyro_err) == pytest.approx(cfg.gyro_noise_sd, rel=0.03)
    r = np.asarray(cfg.mounting.lever_arm_m)
    f = b["f_body"] + np.cross(b["alpha_body"], r) + np.cross(b["omega_body"], np.cross(b["omega_body"], r))
    assert np.std(imu.accel - f @ R - imu.accel_bias) == pytest.approx(cfg.accel_noise_sd, rel=0.03)
    euler_err = imu.euler - np.stack([b["roll"], b["pitch"], b["yaw"]], 1)
    assert np.std(euler_err) == pytest.approx(cfg.euler_noise_sd, rel=0.03)
    assert abs(np.mean(gyro_err)) < 4 * cfg.gyro_noise_sd / np.sqrt(gyro_err.size)


def test_gnss_noise_faults_and_static_mission():
    truth = flight.fly(missions.static(), 200.0, seed=1)
    cfg = GnssConfig(outlier_rate=0.01, outages=((50.0, 60.0),), latency_s=0.1)
    g = sensors.gnss(truth, cfg, np.random.default_rng(1))
    err = (g.antenna_ned - g.true_antenna_ned)[~g.outlier]
    assert np.std(err, axis=0) == pytest.approx(np.asarray(cfg.noise_sd_m), rel=0.08)
    big = np.linalg.norm((g.antenna_ned - g.true_antenna_ned) / g.sd_ned, axis=1)
    assert (big[g.outlier] > 7).all() and g.outlier.mean() == pytest.approx(0.01, abs=0.006)
    assert not ((g.t - 0.1 >= 50.0) & (g.t - 0.1 < 60.0)).any()
    assert np.allclose(truth.specific_force_body, truth.specific_force_body[0])  # at rest: gravity only
    assert np.linalg.norm(truth.specific_force_body[0]) == pytest.approx(9.81)


def test_waypoint_file_mission(tmp_path):
    wp = tmp_path / "square.csv"
    wp.write_text("# yaw_deg=90, speed=3\nn,e,d\n0,0,-20\n20,0,-20\n20,20,-20\n")
    m = missions.from_file(wp)
    assert m.speed == 3 and m.yaw == pytest.approx(np.pi / 2) and len(m.waypoints_ned) == 3
    truth = flight.fly(m, missions.natural_duration(m), seed=0)
    err = truth.state[:, 0:3] - truth.pos_ref_ned
    assert np.hypot(err[:, 0], err[:, 1]).max() < 2.0
    bad = tmp_path / "bad.csv"
    bad.write_text("1,2\n")
    with pytest.raises(Exception, match="n,e,d"):
        missions.from_file(bad)


def test_rig_file_round_trip(tmp_path):
    from aeromap.rig import dump_flight_toml

    path = tmp_path / "rig.toml"
    path.write_text(dump_flight_toml(Rig(), {"name": "x"}))
    rig, meta = load_flight_toml(path)
    assert rig == Rig() and meta == {"name": "x"}
    path.write_text("[rig.imu]\nrate_hz = 100.0\nbogus = 1\n")
    with pytest.raises(Exception, match="bogus"):
        load_flight_toml(path)


def test_utc_of_simulated_lidar_matches_gps(sim):
    rig, meta = load_flight_toml(sim / "flight.toml")
    assert meta["start_gps"] == pytest.approx(timebase.utc_to_gps(
        np.datetime64(meta["start_utc"].rstrip("Z"), "ms").astype(np.int64) / 1e3))


def test_capture_validity_drops_the_lost_pps_window(sim):
    from aeromap.pipeline.lidar import capture_validity

    result = capture_validity(LidarCapture(sim / "raw/lidar.pcap"), t_u=0.01)
    assert result.valid.mean() == pytest.approx(10 / 12, abs=0.01)
    assert result.dropped.get("late", 0) == 0 and result.dropped["lock_lost"] > 0
    assert len(result.intervals) == 2
    assert result.intervals[1, 0] - result.intervals[0, 1] == pytest.approx(2.0, abs=0.02)


def test_cloud_from_truth_and_raw_trajectories(sim, tmp_path):
    import laspy
    from pyproj import CRS, Transformer

    rig, meta = load_flight_toml(sim / "flight.toml")
    scene = Scene.from_json((sim / "truth/scene.json").read_text())
    origin = (np.radians(meta["origin_lat_deg"]), np.radians(meta["origin_lon_deg"]), meta["origin_h_m"])
    rms = {}
    for which in ("truth", "raw"):
        out = tmp_path / f"{which}.laz"
        result = runner.invoke(app, ["cloud", str(sim), "--trajectory", which, "--out", str(out)])
        assert result.exit_code == 0, result.output
        cloud = laspy.read(out)
        crs = cloud.header.parse_crs()
        assert crs is not None and crs.to_2d().to_epsg() == 32633  # UTM zone of Prague (+ ellipsoidal height)
        summary = json.loads((tmp_path / f"{which}.laz.json").read_text())
        assert summary["points_out"] == len(cloud.points) and summary["packets_dropped"]["lock_lost"] > 0
        back = Transformer.from_crs(CRS.from_epsg(32633).to_3d(), "EPSG:4979", always_xy=True)
        lon, lat, h = back.transform(np.asarray(cloud.x), np.asarray(cloud.y), np.asarray(cloud.z))
        ned = frames.geodetic_to_ned(np.radians(lat), np.radians(lon), h, *origin)
        dist, _ = distance_to_scene(scene, ned)
        rms[which] = float(np.sqrt(np.mean(dist**2)))
        t = np.asarray(cloud.gps_time) + 1e9
        assert t.min() >= meta["start_gps"] and t.max() <= meta["start_gps"] + 12
    assert rms["truth"] < 1.2 * rig.lidar.range_noise_sd_m
    assert rms["raw"] > 3 * rms["truth"]  # raw GNSS (33 cm noise) + raw attitude smear the cloud

"""Trajectory filters: error model, thesis models, gating, streaming = batch, accuracy against truth."""

import json

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.linalg import expm
from typer.testing import CliRunner

from aeromap import frames
from aeromap.cli.main import app
from aeromap.nav import gating, ins, linear_kf
from aeromap.nav.config import InsConfig, build_config
from aeromap.nav.states import N_ERR
from aeromap.nav.strapdown import apply_position_correction, mechanize, rodrigues
from aeromap.pipeline import evaluate, trajectory
from aeromap.pipeline.navdata import load_gnss, load_imu
from aeromap.pipeline.tables import read_table
from aeromap.rig import load_flight_toml

runner = CliRunner()


def _propagate(pos, vel, C, gyro, acc, bg, ba, dt):
    pos, vel, C = pos.copy(), vel.copy(), C.copy()
    for i in range(len(gyro) - 1):
        mechanize(pos, vel, C, gyro[i], gyro[i + 1], acc[i], acc[i + 1], bg, ba, dt)
    return pos, vel, C


def test_error_transition_matches_perturbed_mechanization():
    """Φ over 1 s predicts how a small error of every kind grows through the nonlinear mechanization."""
    rng = np.random.default_rng(0)
    dt, n = 0.004, 250
    gyro = rng.normal(0, 0.3, (n + 1, 3))
    acc = np.array([1.0, -0.5, -9.8]) + rng.normal(0, 1, (n + 1, 3))
    pos0, vel0, C0 = np.array([0.87, 0.25, 200.0]), np.array([5.0, 2.0, -0.5]), rodrigues(np.array([0.1, -0.05, 1.0]))
    dx = np.concatenate([[0.5, -0.3, 0.2], [0.05, 0.02, -0.03], [1e-3, -2e-3, 3e-3], [1e-4, -2e-4, 1e-4],
                         [0.01, -0.02, 0.01], [0.0, 0.0], [0.0, 0.0, 0.0]])
    assert len(dx) == N_ERR
    true_pos = pos0.copy()
    apply_position_correction(true_pos, dx[:3])
    pe, ve, Ce = _propagate(pos0, vel0, C0, gyro, acc, np.zeros(3), np.zeros(3), dt)
    pt, vt, Ct = _propagate(true_pos, vel0 + dx[3:6], rodrigues(-dx[6:9]) @ C0, gyro, acc, dx[9:12], dx[12:15], dt)
    M = Ct @ Ce.T
    actual = np.concatenate([ins.ned_offset(pt, pe), vt - ve,
                             -0.5 * np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])])
    pos, vel, C, x = pos0.copy(), vel0.copy(), C0.copy(), dx.copy()
    kcfg = InsConfig().kernel(0, 0.01)
    for block in range(10):
        f_sum = np.zeros(3)
        for i in range(block * 25, (block + 1) * 25):
            f_sum += mechanize(pos, vel, C, gyro[i], gyro[i + 1], acc[i], acc[i + 1], np.zeros(3), np.zeros(3), dt) * dt
        Phi, _ = ins.transition(C, f_sum / 0.1, pos, vel, 0.1, kcfg, np.zeros(3), np.ones(3), False)
        x = Phi @ x
    assert np.allclose(x[:9], actual, rtol=0.02, atol=2e-5)
    assert not np.allclose(dx[:9], actual, rtol=0.02, atol=2e-5)  # the errors did grow


def test_mechanization_at_rest_stays_put():
    """A stationary IMU sensing gravity and Earth rotation does not move (normal gravity, Earth rate)."""
    lat, h = np.radians(50.0), 200.0
    from aeromap.nav.strapdown import OMEGA_IE, gravity

    w_ie = OMEGA_IE * np.array([np.cos(lat), 0, -np.sin(lat)])
    n = 10000
    gyro = np.tile(w_ie, (n, 1))
    acc = np.tile([0.0, 0.0, -gravity(lat, h)], (n, 1))
    pos, vel, C = _propagate(np.array([lat, 0.3, h]), np.zeros(3), np.eye(3), gyro, acc, np.zeros(3), np.zeros(3), 0.01)
    assert np.abs(vel).max() < 1e-6 and abs(pos[2] - h) < 1e-5 and np.allclose(C, np.eye(3), atol=1e-9)


@pytest.mark.parametrize("which", ["kf12", "kf18"])
def test_thesis_process_noise_is_the_integral_of_eq_5_6(which):
    T = 0.004
    q = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    F, Q = linear_kf.model(which, T, q)
    n = len(F)
    A = np.isclose(F, T, rtol=0, atol=1e-15).astype(float)  # the continuous chain: one integration per level
    assert np.allclose(expm(A * T), F, rtol=0, atol=1e-15)  # eq. 5.5 is its exact discretization
    G = np.zeros((n, 6))
    for axis in range(6):
        G[(axis // 3) * 3 + axis % 3, axis] = 1.0  # noise drives the highest derivative of each chain
    Qc = np.diag(q)
    integral, _ = quad_vec(lambda s: expm(A * s) @ G @ Qc @ G.T @ expm(A * s).T, 0, T)
    assert np.allclose(Q, integral, rtol=1e-9, atol=1e-20)


def test_thesis_transition_structure():
    F, _ = linear_kf.model("kf18", 0.01, np.ones(6))
    L = linear_kf.KF18
    assert np.allclose(F[L["rate"], L["ang_acc"]], 0.01 * np.eye(3))
    assert np.allclose(F[L["pos"], L["lin_acc"]], 0.5e-4 * np.eye(3))
    assert np.allclose(F[L["pos"], L["vel"]], 0.01 * np.eye(3))
    assert np.allclose(F[L["euler"], L["vel"]], 0)


def test_gate_decisions():
    run = gating.new_run_state()
    assert gating.gate_decision(2.0, 0.0, 1.0, 10.0, 1.0, run) == gating.ACCEPTED
    assert gating.gate_decision(50.0, 0.1, 1.0, 10.0, 1.0, run) == gating.OUTLIER
    assert gating.gate_decision(3.0, 0.2, 1.0, 10.0, 1.0, run) == gating.ACCEPTED
    assert gating.gate_decision(50.0, 0.3, 2.0, 10.0, 1.0, run) == gating.JUMP  # at a fixed -> float switch
    assert gating.gate_decision(50.0, 0.9, 2.0, 10.0, 1.0, run) == gating.JUMP
    assert gating.gate_decision(50.0, 1.35, 2.0, 10.0, 1.0, run) == gating.RESET  # 1 s of rejections
    assert gating.gate_decision(50.0, 1.4, 2.0, 10.0, 1.0, run) == gating.OUTLIER


def test_outage_windows():
    w = trajectory.Outages.parse("40:45:15").windows(1000.0, 1548.0)
    assert len(w) == 11 and w[0].tolist() == [1040.0, 1055.0] and w[-1].tolist() == [1490.0, 1505.0]
    with pytest.raises(Exception):
        trajectory.Outages.parse("40:0:15")


# ----------------------------------------------------------------------------- simulated flights


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    out = tmp_path_factory.mktemp("nav") / "survey"
    r = runner.invoke(app, ["simulate", str(out), "--duration", "60", "--seed", "3", "--no-lidar"])
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    out = tmp_path_factory.mktemp("nav") / "faulty"
    r = runner.invoke(app, ["simulate", str(out), "--duration", "90", "--seed", "5", "--no-lidar",
                            "--gnss-outlier-rate", "0.02", "--gnss-float-per-min", "2"])
    assert r.exit_code == 0, r.output
    return out


def _score(flight, filter, *extra):
    out = flight / "products" / f"t_{filter}{'_'.join(extra)}.parquet"
    r = runner.invoke(app, ["trajectory", str(flight), "--filter", filter, "--out", str(out), *extra])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["evaluate", "trajectory", str(out), "--truth", str(flight / "truth/trajectory.parquet"),
                            "--json"])
    assert r.exit_code == 0, r.output
    return json.loads(r.output), out


def test_ins_smoother_meets_the_accuracy_goals(survey):
    s, out = _score(survey, "ins")
    for key in ("pos_rmse_3d_m", "pos_rmse_h_m", "pos_rmse_v_m", "roll_rmse_deg", "pitch_rmse_deg", "yaw_rmse_deg",
                "raw_gnss_pos_rmse_3d_m", "raw_imu_roll_rmse_deg", "nees_mean"):
        assert s[key] is not None, key
    assert s["pos_rmse_3d_m"] <= 0.25 * s["raw_gnss_pos_rmse_3d_m"]
    assert s["roll_rmse_deg"] <= 0.2 * s["raw_imu_roll_rmse_deg"]
    assert s["pitch_rmse_deg"] <= 0.2 * s["raw_imu_pitch_rmse_deg"]
    lo, hi = s["nees_band95"]
    assert lo <= s["nees_mean"] <= hi
    assert 0.5 * lo <= s["nees_att_mean"] <= 1.5 * hi
    cols = read_table(out)
    for k in ("t_gps", "lat", "lon", "h", "n", "e", "d", "vn", "ve", "vd", "roll", "pitch", "yaw", "sd_n", "sd_yaw"):
        assert k in cols
    epochs = read_table(out.with_name(out.stem + ".gnss.parquet"))
    assert {"innov_n", "nis", "flag", "accepted"} <= set(epochs)
    assert np.median(np.diff(cols["t_gps"])) == pytest.approx(1 / 250, abs=1e-6)


def test_outages_that_fit_nowhere_are_refused(survey):
    r = runner.invoke(app, ["trajectory", str(survey), "--outages", "50:10:5", "--out", str(survey / "o.parquet")])
    assert r.exit_code == 2 and "no window fits" in " ".join(r.output.split()), r.output
    assert not (survey / "o.parquet").exists()


def test_forward_filter_is_worse_than_the_smoother_but_beats_raw(survey):
    fwd, _ = _score(survey, "ins", "--no-smooth")
    smooth, _ = _score(survey, "ins")
    assert smooth["pos_rmse_3d_m"] < fwd["pos_rmse_3d_m"] < 0.5 * fwd["raw_gnss_pos_rmse_3d_m"]


@pytest.mark.parametrize("which", ["kf12", "kf18"])
def test_thesis_filters_improve_on_the_raw_data(survey, which):
    s, _ = _score(survey, which)
    assert s["pos_rmse_3d_m"] < s["raw_gnss_pos_rmse_3d_m"]
    assert s["roll_rmse_deg"] < s["raw_imu_roll_rmse_deg"]
    assert s["pitch_rmse_deg"] < s["raw_imu_pitch_rmse_deg"]


def test_kf18_beats_kf12(survey):
    s12, _ = _score(survey, "kf12")
    s18, _ = _score(survey, "kf18")
    assert s18["pos_rmse_3d_m"] < s12["pos_rmse_3d_m"]


def test_streaming_equals_batch(survey):
    rig, _ = load_flight_toml(survey / "flight.toml")
    imu, gnss = load_imu(survey, rig), load_gnss(survey, rig)
    cfg = build_config(rig, attitude="off", time_offset="off", zupt=False, gnss_velocity=False, node_interval_s=10.0)
    meas, flags, _ = trajectory.gnss_measurements(gnss, cfg, np.zeros(len(gnss.t), bool))
    rest = np.zeros(len(imu.t), bool)
    start = trajectory.with_heading(trajectory.level_start(imu, meas, rest, cfg, 250.0), 0.0, cfg.yaw_sd0,
                                    cfg.lever_gnss_body)
    kcfg = cfg.kernel(0, 0.01)
    arrays = ins.ImuArrays(imu.t, imu.gyro_body, imu.accel_body, rest, np.zeros((0, 3)))
    end = start.i0 + 2500
    batch = ins.ForwardPass(kcfg, arrays, meas, start, flags)
    batch.advance(end)
    stream = ins.StreamingIns(start, imu.gyro_body[start.i0], imu.accel_body[start.i0], kcfg, imu.t[start.i0])
    j = int(np.searchsorted(gnss.t, imu.t[start.i0]))
    for i in range(start.i0 + 1, end):
        stream.push_imu(imu.t[i], imu.gyro_body[i], imu.accel_body[i])
        while j < len(gnss.t) and gnss.t[j] <= imu.t[i]:
            stream.push_gnss(gnss.t[j], gnss.llh[j], meas.var[j], gnss.quality[j])
            j += 1
    est = stream.estimate()
    assert np.allclose(est["llh"][:2], batch.state.pos[:2], atol=1e-9) and abs(est["llh"][2] - batch.state.pos[2]) < 1e-3
    assert np.allclose(est["vel_ned"], batch.state.vel, atol=1e-3)


def test_outliers_rejected_and_no_jumps_at_fixed_float_switches(faulty):
    _, out = _score(faulty, "ins")
    rig, meta = load_flight_toml(faulty / "flight.toml")
    g = load_gnss(faulty, rig)
    truth = read_table(faulty / "truth/trajectory.parquet")
    epochs = read_table(out.with_name(out.stem + ".gnss.parquet"))
    origin = (np.radians(meta["origin_lat_deg"]), np.radians(meta["origin_lon_deg"]), meta["origin_h_m"])

    def at(t, k):
        return np.interp(t, truth["t_gps"], np.unwrap(truth[k]) if k in ("roll", "pitch", "yaw") else truth[k])

    C = frames.euler_to_dcm(at(g.t, "roll"), at(g.t, "pitch"), at(g.t, "yaw"))
    antenna = np.stack([at(g.t, k) for k in "ned"], 1) + C @ g.lever_body
    z = np.linalg.norm((frames.geodetic_to_ned(*g.llh.T, *origin) - antenna) / g.sd_ned, axis=1)
    outlier = z > 5
    assert outlier.sum() >= 20
    assert (~epochs["accepted"][outlier]).mean() >= 0.99
    assert (~epochs["accepted"][~outlier]).mean() <= 0.01
    cols = read_table(out)
    t = cols["t_gps"]
    err = np.stack([cols[k] - at(t, k) for k in "ned"], 1)
    sd = np.stack([cols[f"sd_{k}"] for k in "ned"], 1)
    switches = g.t[1:][np.diff(g.quality) != 0]
    assert len(switches) >= 2
    raw_steps, steps = [], []
    for ts in switches:
        a, b = np.searchsorted(t, ts - 0.5), np.searchsorted(t, ts + 0.5)
        if b < len(t):
            steps.append(np.abs(err[b] - err[a]) / sd[a])
            ja, jb = np.searchsorted(g.t, ts - 0.5), np.searchsorted(g.t, ts + 0.5)
            raw_steps.append(np.abs(frames.geodetic_to_ned(*g.llh[jb], *origin) - antenna[jb]
                                    - frames.geodetic_to_ned(*g.llh[ja], *origin) + antenna[ja]) / sd[a])
    assert np.max(steps) <= 3.0
    assert np.max(raw_steps) > 3.0  # the raw solution does jump


def test_evaluate_rejects_a_non_trajectory(tmp_path):
    bad = tmp_path / "x.parquet"
    from aeromap.pipeline.tables import write_table

    write_table(bad, {"t_gps": np.arange(3.0)})
    r = runner.invoke(app, ["evaluate", "trajectory", str(bad), "--truth", str(bad)])
    assert r.exit_code == 2 and "not a trajectory table" in r.output


def test_trajectory_needs_gnss(tmp_path, survey):
    import shutil

    f = tmp_path / "f"
    shutil.copytree(survey, f, ignore=shutil.ignore_patterns("gnss.*", "products"))
    r = runner.invoke(app, ["trajectory", str(f)])
    assert r.exit_code == 2 and "no GNSS" in r.output and "solution in raw" in r.output.replace("\n", " ")


# ----------------------------------------------------------------------------- the real drive


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """The real car drive imported without any time offset (the filter finds it)."""
    from aeromap.rigs import shipped

    src = __import__("pathlib").Path(__file__).parent / "data/gnss_imu"
    out = tmp_path_factory.mktemp("drive") / "drive"
    r = runner.invoke(app, ["import", "imu-csv", str(src / "drive_0708_imu_1934.csv"), "--tag",
                            str(src / "drive_0708_imu_1934.csv.tag"), "--gnss", str(src / "drive_0708_gnss_1934_sf.pos"),
                            "--rig", str(shipped("drive_0708")), "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


@pytest.mark.parametrize("smooth,limit_rms", [(False, 1.2), (True, 0.2)])
def test_real_drive_with_defaults_only(drive, smooth, limit_rms):
    """Given the drive (no time offset at import) and nothing but the shipped rig (a ground vehicle),
    when the trajectory runs with its defaults and GNSS withheld 15 s in every 45, then the held-out
    RTK fixes are met within 1.2 m RMS forward and 0.2 m smoothed, and the IMU-GNSS time offset
    found is the logging delay known for this data (-0.125 s) within 10 ms."""
    out = drive / "products" / f"outages_{smooth}.parquet"
    args = ["trajectory", str(drive), "--outages", "40:45:15", "--out", str(out)]
    r = runner.invoke(app, args + ([] if smooth else ["--no-smooth"]))
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["evaluate", "trajectory", str(out), "--truth", str(drive / "raw/gnss.pos"), "--outages",
                            "40:45:15", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    assert s["held_out_epochs"] == 652 and len(s["windows"]) == 11
    for key in ("outage_h_rmse_m", "outage_h_p95_m", "outage_h_max_m", "outage_v_rmse_m", "outage_nees_mean"):
        assert s[key] is not None and np.isfinite(s[key])
    assert s["outage_h_rmse_m"] <= limit_rms
    meta = json.loads(out.with_suffix(".parquet.json").read_text())
    assert meta["epoch_counts"]["withheld"] == 660
    assert meta["platform"]["kind"] == "ground_vehicle" and meta["constraints"]["nhc"]["used"]
    assert abs(meta["time_offset_s"] + 0.125) <= 0.010 and meta["time_offset_sd_s"] < 0.010
    assert meta["gnss_velocity_lag"]["applied"] and abs(meta["gnss_velocity_lag"]["lag"] - 0.125) < 0.01
    assert meta["heading_init"]["method"] == "align" and meta["health"]["status"] == "ok"


def test_evaluate_plots(survey, tmp_path):
    _, out = _score(survey, "ins")
    r = runner.invoke(app, ["evaluate", "trajectory", str(out), "--truth", str(survey / "truth/trajectory.parquet"),
                            "--plots", str(tmp_path / "plots"), "--json"])
    assert r.exit_code == 0, r.output
    plots = json.loads(r.output)["plots"]
    assert len(plots) == 3 and all(open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n" for p in plots)
    assert evaluate.nees_band(3, 100)[0] < 3 < evaluate.nees_band(3, 100)[1]


def test_chain_decomposition_equals_the_full_matrix_filter():
    """kf18 run as six 3-state chains gives the numbers of the 18-state matrix filter (eq. 5.3-5.4)."""
    rng = np.random.default_rng(1)
    opt = linear_kf.KfOptions(intensity=linear_kf.KF18_DEFAULT, gate_chi2=1e30)
    L = linear_kf.KF18
    x0 = rng.normal(0, 0.1, 18)
    P0 = rng.uniform(0.01, 1.0, 18)
    lever = np.array([0.1, -0.2, -0.3])
    kf = linear_kf.StreamingKf("kf18", x0, P0, opt, lever, g=9.81)
    F, Q = linear_kf.model("kf18", 1.0 / opt.predict_rate_hz, np.asarray(opt.intensity))
    x, P = x0.copy(), np.diag(P0)

    def update(x, P, z, H, R):
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        return x + K @ (z - H @ x), (np.eye(18) - K @ H) @ P

    for k in range(300):
        gyro, acc = rng.normal(0, 0.2, 3), np.array([0, 0, -9.81]) + rng.normal(0, 0.5, 3)
        rpy = rng.normal(0, 0.1, 3)
        gnss = (k * 0.002, rng.normal(0, 1, 3), np.full(3, 0.1), 1) if k % 25 == 0 else None
        kf.step(imu=(gyro, acc), gnss=gnss, rpy=rpy)
        x, P = F @ x, F @ P @ F.T + Q
        r, p = rpy[0], rpy[1]
        W = np.array([[1, np.sin(r) * np.tan(p), np.cos(r) * np.tan(p)], [0, np.cos(r), -np.sin(r)],
                      [0, np.sin(r) / np.cos(p), np.cos(r) / np.cos(p)]])
        a_ned = frames.euler_to_dcm(*rpy) @ acc + np.array([0, 0, 9.81])
        for sl, z, var in ((L["rate"], W @ gyro, opt.gyro_var * np.sum(W ** 2, 1)),
                           (L["lin_acc"], a_ned, np.full(3, opt.accel_var)),
                           (L["euler"], rpy, np.full(3, opt.euler_var))):
            H = np.eye(18)[sl]
            x, P = update(x, P, z, H, np.diag(var))
        if gnss is not None:
            z = gnss[1] - frames.euler_to_dcm(*rpy) @ lever
            x, P = update(x, P, z, np.eye(18)[L["pos"]], np.diag(gnss[2]))
    est = kf.estimate()
    for name, sl in L.items():
        assert np.allclose(est[name], x[sl], rtol=1e-8, atol=1e-10), name


def test_outage_nees_counts_the_held_out_fixes_own_noise():
    """Against single-point fixes of a metre, a trajectory good to 0.3 m is consistent when the
    fixes' variance is added; scored as if the fixes were exact it would look 10x overconfident."""
    rng = np.random.default_rng(11)
    n = 4000
    t = np.arange(n) * 0.2
    traj_sd, fix_sd = 0.3, 1.0
    err = rng.normal(0, np.hypot(traj_sd, fix_sd), (n, 2))
    est = {"sd_n": np.full(n, traj_sd), "sd_e": np.full(n, traj_sd), "cov_ne": np.zeros(n)}
    windows = np.stack([t[::100], t[::100] + 10.0], 1)
    with_fix = evaluate.outage_nees(err, est, t, windows, np.tile([fix_sd ** 2, 0.0, fix_sd ** 2], (n, 1)))
    assert with_fix["outage_nees_band95"][0] < with_fix["outage_nees_mean"] < with_fix["outage_nees_band95"][1]
    assert evaluate.outage_nees(err, est, t, windows)["outage_nees_mean"] > 10

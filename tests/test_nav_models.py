"""The INS's models, each against a case whose answer is known: pseudo-measurements where the data
say so, the GNSS error model (white + Gauss-Markov), noise found from the data per channel."""

import numpy as np
import pytest

from aeromap.nav import ins
from aeromap.nav.config import InsConfig
from aeromap.nav.states import GYRO_BIAS, VEL, initial_covariance
from aeromap.nav.strapdown import OMEGA_IE, gravity

LAT, LON, H = np.radians(47.0), np.radians(8.0), 400.0


def _static(seconds, imu_rate=100.0, gnss_rate=5.0, gnss_sd=2.0, seed=0):
    """An IMU at rest (level, facing north) and GNSS epochs of white noise about its position."""
    rng = np.random.default_rng(seed)
    n, m = int(seconds * imu_rate), int(seconds * gnss_rate)
    t = 1.3e9 + np.arange(n) / imu_rate
    w_ie = OMEGA_IE * np.array([np.cos(LAT), 0.0, -np.sin(LAT)])
    gyro = w_ie + rng.normal(0, 1e-3, (n, 3))
    accel = np.array([0.0, 0.0, -gravity(LAT, H)]) + rng.normal(0, 1e-2, (n, 3))
    tg = t[0] + (np.arange(m) + 0.5) / gnss_rate
    scale = np.array([1 / 6.37e6, 1 / (6.39e6 * np.cos(LAT)), 1.0])
    llh = np.array([LAT, LON, H]) + rng.normal(0, gnss_sd, (m, 3)) * scale
    var = np.full((m, 3), gnss_sd ** 2)
    gnss = ins.GnssArrays(tg, llh, var, var, np.zeros_like(var), np.ones_like(var), np.ones(m), np.ones(m, bool),
                          np.full((m, 3), np.nan),
                          np.full((m, 3), 1.0))
    return t, gyro, accel, gnss


def _start(P=None):
    P = initial_covariance(2.0, 0.3, np.radians(2), np.radians(5), 1e-3, 0.05, 0.0, 0.0) if P is None else P
    return ins.InsInit(0, np.array([LAT, LON, H]), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), 0.0, 0.0, P, {})


def test_rest_updates_happen_where_the_data_show_rest_and_nowhere_else():
    """Given 60 s of an IMU at rest and GNSS of 2 m noise, when the rest mask says so, then the
    zero-velocity update holds the velocity sd under 1 cm/s and the zero-rate update learns the gyro
    bias; when the mask says moving, the velocity is only as good as the GNSS makes it (an old bug
    applied the rest updates only at nodes where a reset happened)."""
    t, gyro, accel, gnss = _static(60.0)
    kcfg = InsConfig(gyro_arw=1e-4, accel_vrw=1e-3).kernel(0, 0.01)
    sd = {}
    for still in (True, False):
        imu = ins.ImuArrays(t, gyro, accel, np.full(len(t), still), np.zeros((0, 3)))
        fp = ins.ForwardPass(kcfg, imu, gnss, _start(), np.zeros(len(gnss.t), np.int64), keep_nodes=False)
        fp.advance()
        P = fp.state.P
        sd[still] = (np.sqrt(P[VEL, VEL]), np.sqrt(P[GYRO_BIAS + 2, GYRO_BIAS + 2]))
    assert sd[True][0] < 0.01 and sd[False][0] > 0.03
    assert sd[True][1] < 0.2 * sd[False][1]


def test_imu_gap_carries_the_noise_of_the_samples_it_lacks():
    """Given 20 s of an IMU at rest at 100 Hz, no GNSS, when 2 s of its samples are missing, then
    across the gap the vertical velocity's variance grows as the trapezoid of two samples says,
    psd·dt²/(2·sample interval) (one sample's noise held over dt), not psd·dt (the white-noise
    density's, which assumes a sample every interval): the ArduCopter 3.3 log's 2.02-s logging gap
    was taken as known to 0.2 m and its first sample, 4.9 m/s² off, as a 3.8 m drop."""
    t, gyro, accel, gnss = _static(20.0)
    gnss.use[:] = False
    kcfg = InsConfig(gyro_arw=1e-4, accel_vrw=1e-2).kernel(0, 0.01)
    var = {}
    for gap in (False, True):
        keep = ~((t - t[0] > 10.0) & (t - t[0] < 12.0)) if gap else np.ones(len(t), bool)
        imu = ins.ImuArrays(t[keep], gyro[keep], accel[keep], np.zeros(keep.sum(), bool), np.zeros((0, 3)))
        fp = ins.ForwardPass(kcfg, imu, gnss, _start(), np.zeros(len(gnss.t), np.int64), keep_nodes=False)
        fp.advance()
        var[gap] = fp.state.P[VEL + 2, VEL + 2]
    sample_dt = (t[-1] - t[0]) / (len(t) - 1 - 199)  # the mean interval the kernel sees, gap included
    dt = 2.0  # the step across the gap, from the sample at 10 s to the one at 12 s
    expected = kcfg.accel_psd[2] * dt * (dt / (2 * sample_dt) - 1.0)
    assert var[True] - var[False] == pytest.approx(expected, rel=0.05)


def test_streaming_carries_the_imu_gap_noise_as_the_batch_does():
    """Given 20 s of an IMU at rest with 2 s of its samples missing and no GNSS, when the same
    samples are pushed one by one into the streaming filter (told the batch's sample interval),
    then its covariance equals the batch's across the gap and after it; without the gap noise it
    would fall short of it by the trapezoid's psd·dt·(dt/(2·sample interval) − 1)."""
    t, gyro, accel, gnss = _static(20.0)
    gnss = ins.GnssArrays(*(x[:0] for x in gnss))  # no epochs: nodes every node_dt only, as the stream's
    kcfg = InsConfig(gyro_arw=1e-4, accel_vrw=1e-2).kernel(0, 0.01)
    keep = ~((t - t[0] > 10.0) & (t - t[0] < 12.0))
    t, gyro, accel = t[keep], gyro[keep], accel[keep]
    sample_dt = (t[-1] - t[0]) / (len(t) - 1)
    imu = ins.ImuArrays(t, gyro, accel, np.zeros(len(t), bool), np.zeros((0, 3)))
    end = len(t) - 50  # before the batch's closing node at the last sample
    batch = ins.ForwardPass(kcfg, imu, gnss, _start(), np.zeros(len(gnss.t), np.int64), keep_nodes=False)
    batch.advance(end)
    stream = ins.StreamingIns(_start(), gyro[0], accel[0], kcfg, t[0], sample_dt=sample_dt)
    for i in range(1, end):
        stream.push_imu(t[i], gyro[i], accel[i])
    n_ins = ins.N_INS
    assert np.allclose(stream.P[:n_ins, :n_ins], batch.state.P[:n_ins, :n_ins], rtol=1e-9, atol=1e-15)
    gap_var = kcfg.accel_psd[2] * ins.unsampled_time(2.0, sample_dt)
    assert stream.P[VEL + 2, VEL + 2] > gap_var > 0.0


def _gauss_markov(n, dt, sd, tau, rng):
    """A first-order Gauss-Markov sequence of stationary ``sd`` and correlation time ``tau`` (s)."""
    a = np.exp(-dt / tau)
    e = rng.normal(0, sd * np.sqrt(1 - a * a), n)
    x = np.empty(n)
    x[0] = rng.normal(0, sd)
    for k in range(1, n):
        x[k] = a * x[k - 1] + e[k]
    return x


def _moving_fixes(white_sd, corr_sd, tau, n=20000, rate=5.0, seed=3):
    """Antenna fixes of a vehicle circling at 10 m/s: truth + white noise + a Gauss-Markov error per axis."""
    from aeromap import frames

    rng = np.random.default_rng(seed)
    t = 1e9 + np.arange(n) / rate
    ang = 0.05 * (t - t[0])
    ned = np.stack([200 * np.sin(ang), 200 * (1 - np.cos(ang)), np.zeros(n)], 1)
    vel = np.stack([10 * np.cos(ang), 10 * np.sin(ang), np.zeros(n)], 1)
    err = rng.normal(0, white_sd, (n, 3))
    if corr_sd > 0:
        err += np.stack([_gauss_markov(n, 1 / rate, corr_sd, tau, rng) for _ in range(3)], 1)
    llh = np.stack(frames.ned_to_geodetic(ned + err, LAT, LON, H), 1)
    return t, llh, vel


def test_gnss_error_model_recovers_a_simulated_gauss_markov_error():
    """Given single-point fixes with 3 cm white noise and a 0.8 m Gauss-Markov error of 40 s, and a
    reported sd of their total, when the motion is taken out with the true velocity, then the white
    part comes out within 15 % (with the process's own steps, q/3 per epoch: second differences
    see them too), the rest as correlated, and the correlation time within 40 %."""
    from aeromap.nav import gnss_errors

    t, llh, vel = _moving_fixes(0.03, 0.8, 40.0)
    q = np.full(len(t), 5.0)
    total = np.full((len(t), 3), 0.03 ** 2 + 0.8 ** 2)
    white, corr, times, report = gnss_errors.model(t, llh, vel, np.ones(len(t), bool), q, total)
    steps = 0.8 ** 2 * (1 - np.exp(-2 * 0.2 / 40.0))
    assert np.allclose(white[0], 0.03 ** 2 + steps / 3, rtol=0.3)  # sd within 15 %
    assert np.allclose(corr[0], total[0] - white[0])
    assert 24.0 < times[0, 0] < 56.0 and 24.0 < times[0, 2] < 56.0, report["single"]["time_from"]


def test_white_gnss_gets_no_correlated_part_and_rtk_fixes_stay_white():
    """Given white fixes reported at their true sd, then no correlated part is found (the white
    estimate's sampling error is not taken for one); given RTK-fixed fixes with a wandering error,
    they stay white with their reported variance (the class that the INS cannot resolve)."""
    from aeromap.nav import gnss_errors

    t, llh, vel = _moving_fixes(0.5, 0.0, 1.0)
    q = np.full(len(t), 5.0)
    use = np.ones(len(t), bool)
    white, corr, _, report = gnss_errors.model(t, llh, vel, use, q, np.full((len(t), 3), 0.25))
    assert np.all(corr == 0.0) and np.all(white == 0.25) and "why_white" in report["single"]
    t, llh, vel = _moving_fixes(0.005, 0.02, 60.0)
    white, corr, _, _ = gnss_errors.model(t, llh, vel, use, np.ones(len(t)), np.full((len(t), 3), 0.02 ** 2))
    assert np.all(corr == 0.0) and np.allclose(white, 0.02 ** 2)


def test_correlation_time_is_not_taken_from_differences_the_model_does_not_describe():
    """Given GNSS-minus-INS differences that grow far beyond the reported error (an INS velocity
    error integrating), then no correlation time is fitted from them (the quality's prior stands)."""
    from aeromap.nav import gnss_errors

    lags = np.array(gnss_errors.LAGS_S)
    drift = 0.04 + (0.2 * lags) ** 2  # a 0.2 m/s velocity error: the differences grow with the lag
    tau, why = gnss_errors.correlation_time(lags, drift, 0.04, 0.7)
    assert tau is None and why
    good = 0.04 + 0.7 * (1 - np.exp(-lags / 30.0))
    tau, _ = gnss_errors.correlation_time(lags, good, 0.04, 0.7)
    assert abs(tau - 30.0) < 3.0


def test_filter_carries_a_gauss_markov_gnss_error_as_a_state():
    """Given an IMU at rest (rest updates on) and GNSS whose error is 3 cm white plus a 1 m
    Gauss-Markov error of 30 s, when the filter models that error, then its estimate b̂ follows
    the true error and the position stays within its covariance; taken as white (the reported
    total), the filter is far too sure of its position (the wander averages down as if it were noise)."""
    from aeromap import frames

    t, gyro, accel, gnss = _static(300.0, gnss_sd=0.0)
    rng = np.random.default_rng(5)
    m = len(gnss.t)
    b = np.stack([_gauss_markov(m, 0.2, 1.0, 30.0, rng) for _ in range(3)], 1)
    ned = b + rng.normal(0, 0.03, (m, 3))
    llh = np.stack(frames.ned_to_geodetic(ned, LAT, LON, H), 1)
    kcfg = InsConfig(gyro_arw=1e-4, accel_vrw=1e-3).kernel(0, 0.01)
    imu = ins.ImuArrays(t, gyro, accel, np.ones(len(t), bool), np.zeros((0, 3)))
    white = np.full((m, 3), 0.03 ** 2)
    runs = {}
    for name, (var, err_var) in {"gm": (white, np.ones((m, 3))), "white": (white + 1.0, np.zeros((m, 3)))}.items():
        g = gnss._replace(llh=llh, var=var, var_update=var, err_var=err_var, err_time=np.full((m, 3), 30.0))
        P = initial_covariance(1.0, 0.3, np.radians(2), np.radians(5), 1e-3, 0.05, 0.0, 0.0)
        if name == "gm":
            from aeromap.nav import gnss_errors
            from aeromap.nav.states import GNSS_ERR, POS

            P = gnss_errors.start_covariance(P, slice(POS, POS + 3), slice(GNSS_ERR, GNSS_ERR + 3), white[0],
                                             err_var[0])
        fp = ins.ForwardPass(kcfg, imu, g, _start(P), np.zeros(m, np.int64), keep_nodes=True, details=True)
        fp.advance()
        nodes = fp.nodes()
        pos_err = frames.geodetic_to_ned(nodes.nominal[:, 0], nodes.nominal[:, 1], nodes.nominal[:, 2], LAT, LON, H)
        runs[name] = (fp, nodes, pos_err)
    fp, nodes, pos_err = runs["gm"]
    late = nodes.t > t[0] + 60
    sd = np.sqrt(nodes.cov_post[late][:, [0, 3]])
    assert np.mean((pos_err[late, :2] / sd) ** 2) < 3.0  # consistent (1 expected, generous for 10 correlation times)
    est_b = fp.epochs.err[fp.epochs.node >= 0]
    true_b = b[fp.epochs.node >= 0]
    for a in range(2):  # b̂ follows b (what it misses is the position's own slow uncertainty, about 0.3 m)
        assert np.corrcoef(est_b[:, a], true_b[:, a])[0, 1] > 0.9
    _, white_nodes, white_err = runs["white"]
    white_sd = np.sqrt(white_nodes.cov_post[late][:, [0, 3]])
    assert np.mean((white_err[late, :2] / white_sd) ** 2) > 3.0  # white: far too sure of the mean


def test_real_single_point_log_outages_scored_with_the_gnss_error_model(tmp_path):
    """Given the ArduCopter log's single-point fixes (tests/data/autopilot, 5 Hz, receiver-smoothed),
    when 10-s outages are held out, then the model is found (a correlated part, white part under a
    decimetre), the held-out fixes are scored with its covariance and the forward outage NEES is
    inside its band; with the GNSS taken as white (the old down-weighting) the same outages are
    scored with the fixes' reported sd and the NEES falls below its band (measured 0.87)."""
    from pathlib import Path

    from aeromap.pipeline import evaluate, trajectory
    from aeromap.pipeline.autopilot.flight import import_dataflash

    flight = tmp_path / "copter"
    import_dataflash(Path(__file__).parent / "data/autopilot/dronekit_la_log171.bin", flight)
    spec = trajectory.Outages.parse("15:20:10:10")
    scores = {}
    for model in ("auto", "white"):
        product = trajectory.compute(flight, smooth=False, outages=spec, ins_options={"gnss_error_model": model})
        path = trajectory.write(product, tmp_path / f"fwd_{model}.parquet")
        scores[model] = (product.meta["gnss_errors"], evaluate.evaluate(path, outages=spec, flight=flight,
                                                                        held_out="any"))
    found, r = scores["auto"]
    single = found["qualities"]["single"]
    assert found["model"] == "gauss-markov" and max(single["white_sd_m"]) < 0.1
    assert min(single["correlated_sd_m"]) > 0.5
    assert r["outage_nees_fix_model"] == r["held_out_epochs"] > 100
    band = r["outage_nees_band95"]
    assert band[0] < r["outage_nees_mean"] < band[1] and r["outage_h_rmse_m"] < 3.0
    found, r = scores["white"]
    assert found["model"] == "white" and r["outage_nees_fix_model"] == 0
    assert r["outage_nees_mean"] < r["outage_nees_band95"][0]

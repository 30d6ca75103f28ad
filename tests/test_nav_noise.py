"""Variance matching over self-withheld GNSS gaps (:mod:`aeromap.nav.noise`): where the gaps go,
which epochs inside them are scored, and the fit of separate accelerometer and gyro factors to
the growth of the prediction errors. Synthetic, seeded, no filter runs."""

import numpy as np
import pytest

from aeromap.nav import noise as imu_noise

LEADS = np.asarray(imu_noise.GAP_LEADS_S)
GNSS_VAR = 0.02 ** 2  # m², per axis
ACCEL_Q = 4e-3  # (m/s²)²/Hz: velocity random walk the filter assumes
GYRO_Q = 3e-6  # (rad/s)²/Hz: angle random walk, through g·tilt into the acceleration
G = 9.81


def _drift(rng, n_gaps, accel_factor, gyro_factor, dt=0.02):
    """Per gap the horizontal position error of a free inertial solution at the lead times, from
    white accelerometer noise (ACCEL_Q·accel_factor) and white gyro noise (GYRO_Q·gyro_factor)
    integrated through the tilt, plus white GNSS noise; one continuous path per gap, so the
    errors at the leads of a gap are correlated as a filter's are."""
    steps = int(round(LEADS[-1] / dt))
    take = np.round(LEADS / dt).astype(int) - 1
    w_acc = rng.normal(0, np.sqrt(ACCEL_Q * accel_factor / dt), (n_gaps, steps, 2))
    w_gyr = rng.normal(0, np.sqrt(GYRO_Q * gyro_factor / dt), (n_gaps, steps, 2))
    tilt = np.cumsum(w_gyr, axis=1) * dt
    vel = np.cumsum(w_acc + G * tilt, axis=1) * dt
    pos = np.cumsum(vel, axis=1) * dt
    return pos[:, take] + rng.normal(0, np.sqrt(GNSS_VAR), (n_gaps, len(LEADS), 2))


def _shares(n_gaps, k=2):
    """The filter's predicted covariance at each probe, in its three parts (continuous-time
    variances of the two random walks at lead t: q t³/3 and g² q t⁵/20)."""
    eye = np.eye(k)
    t = np.tile(LEADS, n_gaps)
    rest = np.broadcast_to(GNSS_VAR * eye, (len(t), k, k)).copy()
    accel = (ACCEL_Q * t ** 3 / 3.0)[:, None, None] * eye
    gyro = (G ** 2 * GYRO_Q * t ** 5 / 20.0)[:, None, None] * eye
    gap = np.repeat(np.arange(n_gaps), len(LEADS))
    lead = np.tile(np.arange(len(LEADS)), n_gaps)
    return rest, accel, gyro, gap, lead


@pytest.mark.parametrize("seed", [5, 6])
def test_accel_and_gyro_factors_are_recovered_from_the_growth_of_the_drift(seed):
    """Given an accelerometer 4x quieter and a gyro 4x noisier (in variance) than the filter
    assumes, when 40 gaps' errors are scored at 2..10 s, then two factors fit significantly
    better than one and each comes back within 2x (about 1.5 of the fit's bootstrap sds)."""
    rng = np.random.default_rng(seed)
    innov = _drift(rng, 40, 0.25, 4.0).reshape(-1, 2)
    fit = imu_noise.fit_noise_scales(innov, *_shares(40))
    assert fit["usable"], fit["reason"]
    assert fit["misfit_common"] - fit["misfit_two"] > imu_noise.TWO_FACTOR_CHI2
    assert 0.25 / 2 < fit["accel"] < 0.25 * 2 and 4.0 / 2 < fit["gyro"] < 4.0 * 2


@pytest.mark.parametrize("seed", [5, 7])
def test_a_right_filter_keeps_one_factor(seed):
    """Given the noise the filter assumes, two factors fit no better than one (not used), and the
    one factor is 1 within 1.6x."""
    innov = _drift(np.random.default_rng(seed), 40, 1.0, 1.0).reshape(-1, 2)
    fit = imu_noise.fit_noise_scales(innov, *_shares(40))
    assert not fit["usable"] and "no better than one" in fit["reason"]
    assert 1 / 1.6 < fit["common"] < 1.6


def test_shares_of_the_same_shape_fall_back_to_one_factor_with_a_reason():
    """When the accelerometer's and the gyro's shares grow alike (a car held by its constraints),
    the gaps cannot tell them apart: the fit is not used, says so, and the common factor is right."""
    rng = np.random.default_rng(6)
    n = 40
    rest, accel, _, gap, lead = _shares(n)
    gyro = 2.0 * accel
    truth = rest + 0.3 * (accel + gyro)
    innov = np.einsum("pij,pj->pi", np.linalg.cholesky(truth), rng.normal(size=(len(truth), 2)))
    fit = imu_noise.fit_noise_scales(innov, rest, accel, gyro, gap, lead)
    assert not fit["usable"] and fit["reason"]
    assert fit["common"] == pytest.approx(0.3, rel=0.6)


def test_too_few_gaps_leave_the_fit_unused():
    rest, accel, gyro, gap, lead = _shares(4)
    fit = imu_noise.fit_noise_scales(np.zeros((len(gap), 2)), rest, accel, gyro, gap, lead)
    assert not fit["usable"] and fit["misfit_common"] is None and "too few" in fit["reason"]


def test_gaps_keep_clear_of_withheld_windows():
    """Given 15-s withheld windows every 45 s (the drive's bench), when the gaps are laid out,
    then none runs into a window or starts less than a gap's length after one (it would score a
    longer prediction than it assumes), and the gaps still come every 45 s or so."""
    t = np.arange(0.0, 900.0, 0.25)
    withheld = (t % 45.0) >= 30.0
    use = ~withheld
    hide, after = imu_noise.gap_schedule(t, use, np.ones(len(t), bool), 60.0)
    starts = t[np.flatnonzero(hide[1:] & ~hide[:-1]) + 1]
    assert len(starts) >= 15
    for a in starts:
        inside = (t >= a) & (t < a + imu_noise.CV_GAP_S)
        before = (t >= a - imu_noise.CV_GAP_S) & (t < a)
        assert use[inside].all() and use[before].mean() >= 2 * imu_noise.CV_COVERAGE - 1
        assert use[np.flatnonzero(inside)[0] - 1]  # the gap starts right after a usable epoch
    assert np.all(use[after])


def test_gap_probes_take_each_lead_and_skip_gaps_without_them():
    """The hidden epoch nearest each lead time after the last usable epoch; a gap cut short by an
    unusable stretch has no 10-s probe and is left out whole."""
    t = np.arange(0.0, 200.0, 0.2)
    use = np.ones(len(t), bool)
    hide = ((t >= 50.0) & (t < 60.0)) | ((t >= 100.0) & (t < 110.0))
    use[(t >= 106.0) & (t < 112.0)] = False  # the second gap loses its end
    hide &= use
    epochs, gap, lead = imu_noise.gap_probes(t, use, hide)
    assert np.all(gap == 0) and list(lead) == list(range(len(LEADS)))
    assert np.allclose(t[epochs] - 49.8, LEADS, atol=0.11)
    assert hide[epochs].all()


def test_gaps_adjoin_withheld_windows_only_when_no_room_is_left():
    """GNSS withheld 10 s out of every 20 (an outage test of a short autopilot log): no clean gap
    fits, so the gaps come at the fixed spacing, next to the windows, rather than not at all."""
    t = np.arange(0.0, 260.0, 0.2)
    use = (t % 20.0) < 10.0
    hide, after = imu_noise.gap_schedule(t, use, np.ones(len(t), bool), 60.0)
    assert len(after) >= imu_noise.CV_MIN_GAPS and use[hide].all()

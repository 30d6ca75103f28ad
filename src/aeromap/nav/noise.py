"""Measurement noise identification: from a static recording (thesis 5.3.2), and in motion.

With the sensor still, everything recorded is noise around a constant: per quantity the
mean, the variance per axis (unbiased) and the full covariance, for inspection. The
filters take the variances (diagonal R), as the thesis does: the axes are measured by
separate sensors, so their covariances are treated as zero.
"""

from __future__ import annotations

import numpy as np


def identify(samples: np.ndarray, detrend: bool = True) -> dict:
    """(n, k) samples of one quantity -> mean, variance, sd, covariance, drift per axis.

    ``detrend`` removes a linear trend first (slow bias drift is not measurement noise);
    ``drift_per_s`` reports it.
    """
    x = np.asarray(samples, np.float64)
    x = x[np.all(np.isfinite(x), axis=1)]
    n = len(x)
    if n < 3:
        raise ValueError(f"at least 3 samples are needed, got {n}")
    t = np.arange(n, dtype=np.float64)
    slope = np.zeros(x.shape[1])
    if detrend:
        tc = t - t.mean()
        slope = (tc @ (x - x.mean(0))) / (tc @ tc)
        x = x - np.outer(tc, slope)
    cov = np.cov(x, rowvar=False, ddof=1).reshape(x.shape[1], x.shape[1])
    return {"samples": n, "mean": x.mean(0), "variance": np.diag(cov).copy(), "sd": np.sqrt(np.diag(cov)),
            "covariance": cov, "drift_per_sample": slope}


def in_motion(x: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """Per-sample white-noise sd per axis of a signal (n, k) while the platform moves.

    The motion itself is slow next to the sample rate, noise and vibration are not: the
    second difference x[i+1] − 2x[i] + x[i−1] removes the motion (a 2 Hz manoeuvre sampled
    at 250 Hz keeps 0.25 % of its amplitude) and keeps white noise with variance 6σ², so
    σ² = var(second difference) / 6 over the samples where ``moving`` holds (the noise of a
    multicopter in flight is tens of times what the same IMU shows on the ground, motors off).
    Returns NaN per axis when fewer than 100 moving samples exist.
    """
    x = np.asarray(x, np.float64)
    d2 = x[2:] - 2.0 * x[1:-1] + x[:-2]
    sel = np.asarray(moving, bool)[1:-1] & np.all(np.isfinite(d2), axis=1)
    if sel.sum() < 100:
        return np.full(x.shape[1], np.nan)
    return np.sqrt(np.mean(d2[sel] ** 2, axis=0) / 6.0)


CV_GAP_S = 10.0  # self-withheld GNSS gaps of the variance-matching pass
CV_EVERY_S = 30.0  # gap spacing on flights long enough for CV_WANTED_GAPS at it
CV_WANTED_GAPS = 8  # a short flight's gaps come closer (down to one gap of GNSS between two) to get these
CV_MAX_GAPS = 40
CHI2_3_MEDIAN = 2.3660  # median of the chi-square distribution with 3 degrees of freedom


def gap_schedule(t_gnss, use, moving_at_gnss, start: float) -> tuple[np.ndarray, np.ndarray]:
    """GNSS gaps for variance matching: (epochs to hide, index of the first usable epoch after each
    gap). Gaps of :data:`CV_GAP_S` from ``start`` every :data:`CV_EVERY_S`, or closer on a flight
    too short for :data:`CV_WANTED_GAPS` at that spacing (never closer than one gap's length of
    GNSS between two gaps, for the filter to settle again), at most :data:`CV_MAX_GAPS`, kept only
    where the platform moved through most of the gap (at rest the prediction error says nothing
    about the IMU's noise)."""
    t_gnss = np.asarray(t_gnss, np.float64)
    use = np.asarray(use, bool)
    hide = np.zeros(len(t_gnss), bool)
    after = []
    span = max(0.0, t_gnss[-1] - start)
    every = float(np.clip(span / CV_WANTED_GAPS, 2.0 * CV_GAP_S, CV_EVERY_S))
    for a in start + every * np.arange(int(span / every) + 1):
        inside = use & (t_gnss >= a) & (t_gnss < a + CV_GAP_S)
        following = np.flatnonzero(use & (t_gnss >= a + CV_GAP_S))
        if inside.sum() < 2 or not len(following) or np.mean(moving_at_gnss[inside]) < 0.5:
            continue
        hide |= inside
        after.append(following[0])
        if len(after) == CV_MAX_GAPS:
            break
    return hide, np.asarray(after, np.int64)


def process_noise_scale(nis_after_gaps) -> tuple[float, int]:
    """(scale of the process noise's variance, gaps): the filter's prediction over a gap is right
    when the NIS of the first epoch after it follows chi-square(3); the median (robust to a GNSS
    jump after a gap) over its expected value is the factor by which the predicted variance is off
    (the variance grows with the process noise over a gap much longer than the GNSS interval)."""
    nis = np.asarray(nis_after_gaps, np.float64)
    nis = nis[np.isfinite(nis)]
    if len(nis) < 5:
        return 1.0, len(nis)
    return float(np.median(nis) / CHI2_3_MEDIAN), len(nis)

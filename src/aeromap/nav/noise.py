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
GAP_LEADS_S = (2.0, 4.0, 6.0, 8.0, 10.0)  # s after the last GNSS epoch where a gap's prediction error is scored
CV_EVERY_S = 30.0  # gap spacing on flights long enough for CV_WANTED_GAPS at it
CV_WANTED_GAPS = 8  # a short flight's gaps come closer (down to one gap of GNSS between two) to get these
CV_MAX_GAPS = 40
CV_MIN_GAPS = 5  # fewer gaps than this are not matched
CV_COVERAGE = 0.9  # fraction of a gap (and of the gap's length before it) the usable GNSS must cover
CHI2_3_MEDIAN = 2.3660  # median of the chi-square distribution with 3 degrees of freedom


def gap_schedule(t_gnss, use, moving_at_gnss, start: float) -> tuple[np.ndarray, np.ndarray]:
    """GNSS gaps for variance matching: (epochs to hide, index of the first usable epoch after each
    gap). Gaps of :data:`CV_GAP_S` from ``start`` every :data:`CV_EVERY_S`, or closer on a flight
    too short for :data:`CV_WANTED_GAPS` at that spacing (never closer than one gap's length of
    GNSS between two gaps, for the filter to settle again), at most :data:`CV_MAX_GAPS`, kept only
    where the platform moved through most of the gap (at rest the prediction error says nothing
    about the IMU's noise).

    Clean gaps first: the GNSS usable through the gap and the gap's length before it
    (:data:`CV_COVERAGE`), a gap that does not qualify sliding on by a tenth of its length. A gap
    that runs into an outage or a withheld window predicts over longer than it assumes (its NIS
    still tests the noise, at another time scale): such gaps are taken, at the fixed spacing, only
    when the data leave room for fewer than :data:`CV_MIN_GAPS` clean ones (GNSS withheld in short
    windows close together)."""
    hide, after = _gaps(t_gnss, use, moving_at_gnss, start, clean=True)
    if len(after) < CV_MIN_GAPS:
        hide, after = _gaps(t_gnss, use, moving_at_gnss, start, clean=False)
    return hide, after


def _gaps(t_gnss, use, moving_at_gnss, start: float, clean: bool) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gap_schedule`'s layout, clean (sliding) or at the fixed spacing."""
    t_gnss = np.asarray(t_gnss, np.float64)
    use = np.asarray(use, bool)
    moving_at_gnss = np.asarray(moving_at_gnss, bool)
    hide = np.zeros(len(t_gnss), bool)
    after: list = []
    span = max(0.0, t_gnss[-1] - start)
    every = float(np.clip(span / CV_WANTED_GAPS, 2.0 * CV_GAP_S, CV_EVERY_S))
    interval = float(np.median(np.diff(t_gnss))) if len(t_gnss) > 1 else 1.0
    usable_t = t_gnss[use]
    next_usable = np.minimum.accumulate(np.where(use, np.arange(len(t_gnss)), len(t_gnss))[::-1])[::-1]
    a = start
    while a + CV_GAP_S <= t_gnss[-1] and len(after) < CV_MAX_GAPS:
        i0, i1 = np.searchsorted(t_gnss, [a, a + CV_GAP_S])
        inside = i0 + np.flatnonzero(use[i0:i1])
        lo, hi = np.searchsorted(usable_t, [a - CV_GAP_S, a + CV_GAP_S])
        covered = not clean or (hi - lo) * interval >= CV_COVERAGE * 2.0 * CV_GAP_S
        following = next_usable[i1] if i1 < len(t_gnss) else len(t_gnss)
        if len(inside) < 2 or following == len(t_gnss) or not covered or np.mean(moving_at_gnss[inside]) < 0.5:
            a += 0.1 * CV_GAP_S if clean else every
            continue
        hide[inside] = True
        after.append(int(following))
        a += every
    return hide, np.asarray(after, np.int64)


def process_noise_scale(nis_after_gaps) -> tuple[float, int]:
    """(scale of the process noise's variance, gaps): the filter's prediction over a gap is right
    when the NIS of the first epoch after it follows chi-square(3); the median (robust to a GNSS
    jump after a gap) over its expected value is the factor by which the predicted variance is off
    (the variance grows with the process noise over a gap much longer than the GNSS interval)."""
    nis = np.asarray(nis_after_gaps, np.float64)
    nis = nis[np.isfinite(nis)]
    if len(nis) < CV_MIN_GAPS:
        return 1.0, len(nis)
    return float(np.median(nis) / CHI2_3_MEDIAN), len(nis)


def gap_probes(t_gnss, use, hide, leads=GAP_LEADS_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Epochs inside the self-withheld gaps at which to score the prediction: (epoch index, gap
    number, lead number), in epoch order. Per gap (a run of hidden epochs between usable ones),
    the hidden epoch nearest to each of ``leads`` (s since the last usable epoch before the gap),
    within half the leads' spacing; gaps that lack one of the leads are left out."""
    t_gnss = np.asarray(t_gnss, np.float64)
    use, hide = np.asarray(use, bool), np.asarray(hide, bool)
    leads = np.asarray(leads, np.float64)
    hidden = np.flatnonzero(hide)
    empty = np.zeros(0, np.int64)
    if not len(hidden):
        return empty, empty, empty
    seen = np.cumsum(use & ~hide)
    last_seen = np.maximum.accumulate(np.where(use & ~hide, np.arange(len(t_gnss)), -1))
    gap = np.concatenate([[0], np.cumsum(np.diff(seen[hidden]) > 0)])
    before = last_seen[hidden]
    lead = np.where(before >= 0, t_gnss[hidden] - t_gnss[np.maximum(before, 0)], np.nan)
    tolerance = 0.5 * (np.min(np.diff(leads)) if len(leads) > 1 else leads[0])
    epochs, gaps, lead_ids = [], [], []
    for g in range(int(gap[-1]) + 1):
        mine = np.flatnonzero(gap == g)
        if before[mine[0]] < 0:
            continue
        miss = np.abs(lead[mine][None, :] - leads[:, None])
        pick = np.argmin(miss, axis=1)
        if np.any(miss[np.arange(len(leads)), pick] > tolerance):
            continue
        epochs.append(hidden[mine[pick]])
        gaps.append(np.full(len(leads), g))
        lead_ids.append(np.arange(len(leads)))
    if not epochs:
        return empty, empty, empty
    return np.concatenate(epochs), np.concatenate(gaps), np.concatenate(lead_ids)


SCALE_GRID_LOG2 = np.arange(-6.0, 6.0001, 0.25)  # variance factors searched per matching pass: 1/64 .. 64
PRIOR_SD_LOG2 = 2.0  # each sensor's factor is within 4x (in variance, 1 sd) of the one for both, a priori
FIT_BOOTSTRAPS = 32
TWO_FACTOR_CHI2 = 5.99  # chi-square, 2 dof, p = 0.95: the two factors must fit the growth this much better


def _grid_nis(innov, S_rest, S_accel, S_gyro, factors, chunk: int = 256) -> np.ndarray:
    """NIS of each probe (p) for each pair of variance factors (q, 2): (q, p); inf where the
    predicted covariance is not positive definite (a leading minor ≤ 0)."""
    k = innov.shape[1]
    out = np.empty((len(factors), len(innov)))
    for c in range(0, len(factors), chunk):
        f = factors[c:c + chunk]
        S = S_rest[None] + f[:, 0, None, None, None] * S_accel[None] + f[:, 1, None, None, None] * S_gyro[None]
        ok = np.ones(S.shape[:2], bool)
        for m in range(1, k + 1):
            ok &= np.linalg.det(S[..., :m, :m]) > 0
        S[~ok] = np.eye(k)
        y = np.linalg.solve(S, np.broadcast_to(innov, S.shape[:-1])[..., None])[..., 0]
        out[c:c + chunk] = np.where(ok, np.einsum("qpi,pi->qp", y, innov), np.inf)
    return out


def fit_noise_scales(innov, S_rest, S_accel, S_gyro, gap, lead, *, seed: int = 0) -> dict:
    """Separate variance factors for the accelerometer's and the gyro's white noise, from the
    prediction errors at several lead times inside the GNSS gaps.

    Per probe (an epoch hidden in a gap): the innovation ``innov`` (p, k) and the parts of its
    predicted covariance (p, k, k): the accelerometer noise's share (``S_accel``: velocity random
    walk, position variance growing ~t³), the gyro's (``S_gyro``: angle random walk, through the
    tilt ~t⁵) and the rest (``S_rest``: the GNSS noise, the bias walks, ...). With factors (a, g)
    the predicted covariance is S_rest + a·S_accel + g·S_gyro. The misfit at a lead is the log of
    the median NIS over the gaps (robust to a GNSS jump) over the chi-square median, in units of
    its sampling sd; summed over the leads, it gives one factor ``common`` for both (a = g) and
    the pair, drawn towards ``common`` by a prior of :data:`PRIOR_SD_LOG2` (a sensor the gaps say
    little about keeps about the common factor), both found on a grid of :data:`SCALE_GRID_LOG2`.
    The pair is ``usable`` when it fits the growth better than ``common`` by more than
    :data:`TWO_FACTOR_CHI2` and lies inside the grid; else ``reason`` says why. The bootstrap sds
    (gaps resampled, log2) tell how well each factor is known."""
    innov = np.asarray(innov, np.float64)
    gap, lead = np.asarray(gap, np.int64), np.asarray(lead, np.int64)
    n_leads = int(lead.max()) + 1 if len(lead) else 0
    gaps = np.unique(gap)
    out = {"accel": 1.0, "gyro": 1.0, "common": 1.0, "accel_sd_log2": None, "gyro_sd_log2": None,
           "gaps": int(len(gaps)), "misfit_common": None, "misfit_two": None, "usable": False, "reason": ""}
    if len(gaps) < CV_MIN_GAPS or n_leads < 2:
        out["reason"] = f"{len(gaps)} complete gaps with {n_leads} lead times: too few to fit"
        return out
    from scipy.special import gammaincinv, gammaln

    half = innov.shape[1] / 2.0
    median = float(2.0 * gammaincinv(half, 0.5))  # of chi-square with k dof, and its density there:
    density = float(np.exp((half - 1.0) * np.log(median) - median / 2.0 - half * np.log(2.0) - gammaln(half)))
    log_sd = 1.0 / (2.0 * density * median * np.sqrt(len(gaps)))  # sampling sd of the log of a median
    order = np.lexsort((lead, gap))
    innov, S_rest, S_accel, S_gyro = innov[order], S_rest[order], S_accel[order], S_gyro[order]
    ga, gg = np.meshgrid(SCALE_GRID_LOG2, SCALE_GRID_LOG2, indexing="ij")
    grid = np.column_stack([ga.ravel(), gg.ravel()])
    nis = _grid_nis(innov, S_rest, S_accel, S_gyro, 2.0 ** grid).reshape(len(grid), len(gaps), n_leads)

    def fit(sample, grid):
        """(index of the common factor, of the pair, misfit per grid point) of probes' NIS on ``grid``."""
        with np.errstate(divide="ignore", invalid="ignore"):
            data = np.sum((np.log(np.median(sample, axis=1) / median) / log_sd) ** 2, axis=-1)
        data = np.where(np.isfinite(data), data, np.inf)
        on_diagonal = np.flatnonzero(grid[:, 0] == grid[:, 1])
        k_common = on_diagonal[int(np.argmin(data[on_diagonal]))]
        prior = np.sum((grid - grid[k_common]) ** 2, axis=1) / PRIOR_SD_LOG2 ** 2
        return k_common, int(np.argmin(data + prior)), data

    k_common, k_two, data = fit(nis, grid)
    coarse = np.flatnonzero(np.all(np.isin(grid, SCALE_GRID_LOG2[::2]), axis=1))  # for the bootstrap sds only
    picks = np.random.default_rng(seed).integers(0, len(gaps), (FIT_BOOTSTRAPS, len(gaps)))
    boot = np.array([grid[coarse][fit(nis[coarse][:, pick], grid[coarse])[1]] for pick in picks])
    sd = boot.std(axis=0)
    best = grid[k_two]
    gain = float(data[k_common] - data[k_two])
    out.update(accel=float(2.0 ** best[0]), gyro=float(2.0 ** best[1]), common=float(2.0 ** grid[k_common, 0]),
               accel_sd_log2=float(sd[0]), gyro_sd_log2=float(sd[1]), misfit_common=float(data[k_common]),
               misfit_two=float(data[k_two]))
    step = SCALE_GRID_LOG2[1] - SCALE_GRID_LOG2[0]
    if np.any(np.abs(best) >= SCALE_GRID_LOG2[-1] - step):
        out["reason"] = (f"the best factors (accel {2.0 ** best[0]:.3g}, gyro {2.0 ** best[1]:.3g}) are at the "
                         f"edge of the searched range")
    elif gain <= TWO_FACTOR_CHI2:
        out["reason"] = (f"two factors (accel {2.0 ** best[0]:.2f}, gyro {2.0 ** best[1]:.2f}) fit the growth over "
                         f"{n_leads} lead times no better than one (misfit {data[k_two]:.1f} against "
                         f"{data[k_common]:.1f}; {TWO_FACTOR_CHI2:g} needed)")
    else:
        out["usable"] = True
        out["reason"] = (f"fitted to the growth over {n_leads} lead times in {len(gaps)} gaps (misfit "
                         f"{data[k_two]:.1f} against {data[k_common]:.1f} with one factor; bootstrap sd "
                         f"x{2.0 ** sd[0]:.2f}, x{2.0 ** sd[1]:.2f})")
    return out

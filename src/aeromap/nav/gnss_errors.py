"""How the GNSS positions err: a white part and a time-correlated part, told apart by the data.

A GNSS position error has a part that changes from one epoch to the next (white: receiver
noise, what the receiver's own filter leaves) and a part that wanders slowly (atmosphere,
orbits, multipath, a float ambiguity, the receiver's smoothing): correlated over tens of
seconds to minutes. A receiver's reported sd describes the total. The INS
(:mod:`aeromap.nav.ins`) carries the slow part as a first-order Gauss-Markov state per NED
axis and weighs the white part as white; this module finds both parts per solution quality.

- White part (:func:`white_variance`): the second differences of consecutive positions, once
  the motion is taken out (p[k+1] − 2p[k] + p[k−1] minus the INS's antenna velocity over the
  two intervals, (v[k+1] − v[k−1])·Δt/2: the IMU is precise over a fraction of a second),
  leave w[k+1] − 2w[k] + w[k−1] of variance 6σ_w², the slow part's curvature being
  negligible over two intervals. Robust (1.4826 MAD).
- Correlated part (:func:`split`): what the reported variance has beyond the white part, where
  that exceeds :data:`SIGNIFICANCE` sds of the white estimate (the sampling error of a white
  GNSS's estimate is not a correlated error); its stationary variance per epoch follows the
  reported one.
- Correlation time (:func:`correlation_time`): the structure function of the same
  differences over longer lags L, ½E[(Δ_L p − ∫v)²] = σ_w² + σ_b²(1 − e^(−L/T)), fitted
  for T with σ_b² from the split; the GNSS velocity aids the INS's, so its integral follows
  the motion, not the GNSS position's wander. Where the data are too few the class's prior
  (:data:`PRIOR_TIME_S`) stands.

Which qualities get a correlated part (:data:`CORRELATED`): float, SBAS, DGNSS, single point
and PPP solutions, whose errors of decimetres to metres wander over minutes. RTK-fixed
epochs stay white with their reported variance: what wanders in them (multipath, millimetres
to a centimetre) is below what an INS resolves over its correlation time, and a filter that
weighed their measured white part (4-5 mm) alone rejected 3 % of a real drive's epochs and
was more pessimistic in its outages (measured, docs/trajectory.md).
"""

from __future__ import annotations

import numpy as np

from aeromap import frames
from aeromap.formats import rtklib_pos
from aeromap.robust import robust_sd

MIN_TRIPLETS = 30  # regular triplets of one quality needed to measure its white part
MIN_PAIRS = 30  # pairs per lag for the structure function
CORRELATED = (rtklib_pos.Q_FLOAT, rtklib_pos.Q_SBAS, rtklib_pos.Q_DGPS, rtklib_pos.Q_SINGLE, rtklib_pos.Q_PPP)
PRIOR_TIME_S = {rtklib_pos.Q_FLOAT: 60.0, rtklib_pos.Q_SBAS: 30.0, rtklib_pos.Q_DGPS: 30.0,
                rtklib_pos.Q_SINGLE: 30.0, rtklib_pos.Q_PPP: 300.0}  # s, where the data cannot tell
TIME_RANGE_S = (2.0, 1800.0)  # correlation times the fit may return
LAGS_S = (1.0, 2.0, 4.0, 8.0, 15.0, 30.0, 60.0, 120.0)
MAD_SD_VARIANCE = 1.36  # n·var(sd estimate)/sd² of the MAD estimator on normal data
SECOND_DIFF_SPREAD = 1.94  # 1 + 2 Σ ρ_j² of second differences of white noise (ρ = −2/3, 1/6)
SIGNIFICANCE = 3.0  # a correlated part smaller than this many sds of the white estimate is none
MAX_MISFIT = 0.3  # relative RMS misfit of the structure function's fit beyond which it is not this process
VARIANCE_AGREEMENT = 4.0  # the fitted level and the reported one's correlated part agree within this factor


def _regular_runs(t, ok, quality):
    """Epoch indices k (with k−1, k+1) whose three epochs are usable, of one quality, evenly spaced."""
    k = np.arange(1, len(t) - 1)
    h1, h2 = t[k] - t[k - 1], t[k + 1] - t[k]
    q = np.asarray(quality)
    regular = ok[k - 1] & ok[k] & ok[k + 1] & (np.abs(h1 - h2) <= 1e-3 * h2) & (q[k - 1] == q[k]) & (q[k + 1] == q[k])
    return k[regular], h2[regular]


def _positions(llh, ok):
    p = np.full((len(llh), 3), np.nan)
    idx = np.flatnonzero(ok)
    if len(idx):
        p[idx] = frames.geodetic_to_ned(llh[idx, 0], llh[idx, 1], llh[idx, 2], *llh[idx[0]])
    return p


def white_variance(t, llh, vel_ant, use, quality) -> dict:
    """White-noise variance per NED axis (m²) of GNSS antenna positions, per solution quality:
    ``{quality: {"var": (3,), "triplets": n, "rel_se": relative standard error of the variance}}``
    for the qualities with at least :data:`MIN_TRIPLETS` regular triplets of consecutive usable
    epochs (``vel_ant``: the INS's antenna velocity NED at each epoch, NaN where unknown)."""
    t = np.asarray(t, np.float64)
    ok = np.asarray(use, bool) & np.isfinite(llh).all(1) & np.isfinite(vel_ant).all(1)
    out: dict = {}
    if ok.sum() < MIN_TRIPLETS + 2:
        return out
    p = _positions(llh, ok)
    k, h = _regular_runs(t, ok, quality)
    r = p[k + 1] - 2.0 * p[k] + p[k - 1] - (vel_ant[k + 1] - vel_ant[k - 1]) * (0.5 * h)[:, None]
    q = np.asarray(quality)[k]
    for code in np.unique(q):
        sel = q == code
        n = int(sel.sum())
        if n >= MIN_TRIPLETS:
            out[int(code)] = {"var": robust_sd(r[sel], axis=0) ** 2 / 6.0, "triplets": n,
                              "rel_se": 2.0 * np.sqrt(MAD_SD_VARIANCE * SECOND_DIFF_SPREAD / n)}
    return out


def split(var_total, quality, white: dict) -> tuple[np.ndarray, np.ndarray]:
    """(white, correlated) variances per epoch (m, 3) from the total ``var_total``: for the
    :data:`CORRELATED` qualities with a measured white part, the white part (never more than
    the total) and the rest, where the rest is significant; every other epoch keeps its total
    as white."""
    var_total = np.asarray(var_total, np.float64)
    w = var_total.copy()
    q = np.asarray(quality)
    for code, found in white.items():
        if code not in CORRELATED:
            continue
        sel = q == code
        v = np.asarray(found["var"])[None, :]
        significant = var_total[sel] - v > SIGNIFICANCE * found["rel_se"] * v
        w[sel] = np.where(significant, v, var_total[sel])
    return w, np.where(np.isfinite(var_total), var_total - w, np.nan)


def structure_function(t, llh, vel_ant, use, quality, lags=LAGS_S) -> dict:
    """½ mean over pairs of (p[k+L] − p[k] − ∫v)² per NED axis (m²) at each lag L (s), per quality,
    over runs of consecutive usable epochs of one quality (∫v: trapezoid of the INS's antenna
    velocity at the epochs between): ``{quality: (lags (s), values (n_lags, 3), pairs)}``."""
    t = np.asarray(t, np.float64)
    q = np.asarray(quality)
    ok = np.asarray(use, bool) & np.isfinite(llh).all(1) & np.isfinite(vel_ant).all(1)
    out: dict = {}
    if ok.sum() < MIN_PAIRS + 2:
        return out
    p = _positions(llh, ok)
    step = np.diff(t)
    dt = float(np.median(step[ok[1:] & ok[:-1]])) if (ok[1:] & ok[:-1]).any() else 1.0
    linked = ok[1:] & ok[:-1] & (q[1:] == q[:-1]) & (step <= 1.5 * dt)
    run = np.concatenate([[0], np.cumsum(~linked)])  # one id per run of linked epochs
    moved = np.where(linked[:, None], 0.5 * (vel_ant[1:] + vel_ant[:-1]) * step[:, None], 0.0)  # within runs only
    motion = np.concatenate([np.zeros((1, 3)), np.cumsum(moved, 0)])
    for code in np.unique(q[ok]):
        rows, used_lags, pairs = [], [], []
        for lag in lags:
            n = int(round(lag / dt))
            if n < 1 or n >= len(t):
                continue
            a = np.arange(len(t) - n)
            b = a + n
            sel = ok[a] & ok[b] & (run[a] == run[b]) & (q[a] == code)
            if sel.sum() < MIN_PAIRS:
                continue
            d = (p[b[sel]] - p[a[sel]]) - (motion[b[sel]] - motion[a[sel]])
            rows.append(0.5 * np.mean(d ** 2, axis=0))
            used_lags.append(n * dt)
            pairs.append(int(sel.sum()))
        if rows:
            out[int(code)] = (np.array(used_lags), np.array(rows), pairs)
    return out


def fit_structure(lags, values, white_var: float, corr_var: float | None = None) -> tuple[float, float, float] | None:
    """(T s, σ_b² m², relative RMS misfit) of σ_w² + σ_b²(1 − e^(−L/T)) fitted to structure-function
    ``values`` at ``lags`` (s), σ_w² given: least squares in σ_b² (or σ_b² = ``corr_var`` given) for
    each T of a log grid in :data:`TIME_RANGE_S`, relative residuals (each lag counts alike); None
    with fewer than three lags."""
    lags, values = np.asarray(lags, np.float64), np.asarray(values, np.float64)
    if len(lags) < 3 or not np.all(values > 0):
        return None
    grid = np.geomspace(*TIME_RANGE_S, 400)
    g = (1.0 - np.exp(-lags[None, :] / grid[:, None])) / values[None, :]
    y = (values - white_var) / values
    c = (np.maximum(np.sum(g * y[None, :], 1) / np.sum(g * g, 1), 0.0) if corr_var is None else
         np.full(len(grid), float(corr_var)))
    misfit = np.sqrt(np.mean((c[:, None] * g - y[None, :]) ** 2, 1))
    best = int(np.argmin(misfit))
    return float(grid[best]), float(c[best]), float(misfit[best])


def correlation_time(lags, values, white_var: float, corr_var: float) -> tuple[float | None, str]:
    """T (s) from the structure function where it describes this GNSS error: the fit
    (:func:`fit_structure`) within :data:`MAX_MISFIT`, and its σ_b² within a factor
    :data:`VARIANCE_AGREEMENT` of ``corr_var`` (what the reported variance says beyond the
    white part). Otherwise the differences are the INS's own (its velocity errors integrate
    into metres over tens of seconds on a MEMS IMU in violent flight) or not of this form:
    (None, why)."""
    fit = fit_structure(lags, values, white_var)
    if fit is None or not corr_var > 0:
        return None, "too few lags"
    tau, c, misfit = fit
    if misfit > MAX_MISFIT:
        return None, f"the differences do not follow a first-order process (misfit {misfit:.2f})"
    if not corr_var / VARIANCE_AGREEMENT <= c <= corr_var * VARIANCE_AGREEMENT:
        return None, (f"their level ({np.sqrt(c):.3g} m) is not the reported one's correlated part "
                      f"({np.sqrt(corr_var):.3g} m): the INS's own errors, not the GNSS's")
    tau = fit_structure(lags, values, white_var, corr_var)[0]  # the level agrees: T for the reported one's
    return tau, f"fitted (misfit {misfit:.2f}, level {np.sqrt(c):.3g} m)"


def model(t, llh, vel_ant, use, quality, var_total) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The GNSS error model per epoch from one pass's antenna velocities: (white variance (m, 3),
    correlated stationary variance (m, 3), correlation time (m, 3) s, report). ``var_total``:
    the reported variance per epoch (m²). Horizontal axes share one correlation time."""
    q = np.asarray(quality)
    white = white_variance(t, llh, vel_ant, use, q)
    var_w, corr = split(var_total, q, white)
    times = np.ones_like(var_w)
    sf = structure_function(t, llh, vel_ant, use, q)
    report: dict = {}
    for code, found in white.items():
        name = rtklib_pos.Q_NAMES.get(code, str(code))
        sel = q == code
        entry = {"epochs": int(sel.sum()), "triplets": found["triplets"],
                 "white_sd_m": np.sqrt(found["var"]).tolist(),
                 "reported_sd_m": np.sqrt(np.nanmedian(var_total[sel & np.asarray(use, bool)], axis=0)).tolist()}
        c = corr[sel & np.asarray(use, bool)]
        if code in CORRELATED and len(c) and np.nanmax(c) > 0:
            entry["correlated_sd_m"] = np.sqrt(np.nanmedian(c, axis=0)).tolist()
            tau = np.full(3, PRIOR_TIME_S[code])
            how = [f"the quality's prior ({PRIOR_TIME_S[code]:g} s)"] * 2
            if code in sf:
                lags, values, pairs = sf[code]
                w, cv = np.asarray(found["var"]), np.nanmedian(c, axis=0)
                fits = [correlation_time(lags, values[:, :2].mean(1), w[:2].mean(), cv[:2].mean()),
                        correlation_time(lags, values[:, 2], w[2], cv[2])]
                for g, ((fit, why), axes) in enumerate(zip(fits, ((0, 1), (2,)))):
                    if fit is not None:
                        tau[list(axes)] = fit
                        how[g] = why
                    else:
                        how[g] += ": not from the data, " + why
                entry["structure_function"] = {"lags_s": lags.tolist(), "sd_m": np.sqrt(values).tolist(),
                                               "pairs": pairs}
            entry["time_s"] = {"horizontal": float(tau[0]), "vertical": float(tau[2])}
            entry["time_from"] = {"horizontal": how[0], "vertical": how[1]}
            times[sel] = tau
        else:
            entry["correlated_sd_m"] = [0.0, 0.0, 0.0]
            entry["why_white"] = ("RTK fixed: taken as white" if code not in CORRELATED else
                                  f"the reported variance is within {SIGNIFICANCE:g} sd of the measured white part")
        report[name] = entry
    return var_w, np.where(np.isfinite(corr), corr, 0.0), times, report


def start_covariance(P, pos_slice, err_slice, white_var, corr_var) -> np.ndarray:
    """P₀ with the GNSS error of the start: the start position is a fix, so its error is −b − w:
    P_bb = σ_b², P_pb = −σ_b², P_pp at least σ_b² + σ_w² (per NED axis, m²)."""
    P = np.array(P, np.float64)
    c = np.nan_to_num(np.asarray(corr_var, np.float64))
    P[err_slice, :] = 0.0
    P[:, err_slice] = 0.0
    P[err_slice, err_slice] = np.diag(c)
    P[pos_slice, err_slice] = P[err_slice, pos_slice] = -np.diag(c)
    need = c + np.nan_to_num(np.asarray(white_var, np.float64))
    P[pos_slice, pos_slice] += np.diag(np.maximum(need - np.diag(P[pos_slice, pos_slice]), 0.0))
    return P

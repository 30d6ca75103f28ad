"""Measurement noise identification from a static recording (thesis 5.3.2).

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

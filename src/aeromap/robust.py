"""Robust statistics shared by the filters, the clock fits and the adjustments."""

from __future__ import annotations

import numpy as np

MAD_TO_SD = 1.4826  # sd of a normal distribution per median absolute deviation


def robust_sd(x, axis=None):
    """Standard deviation estimated as 1.4826 x the median absolute deviation (outliers do not
    count): a float for ``axis`` None (0 for no values), else an array along ``axis``."""
    x = np.asarray(x, np.float64)
    if axis is None:
        if x.size == 0:
            return 0.0
        return float(MAD_TO_SD * np.median(np.abs(x - np.median(x))))
    return MAD_TO_SD * np.median(np.abs(x - np.median(x, axis=axis, keepdims=True)), axis=axis)

"""Chi-square gating of GNSS epochs with jump detection and reset (thesis 7.3), shared by all filters.

Flags of the per-epoch table: accepted, outlier (NIS above the gate), jump (rejected in a
run that began where the solution quality changed: a fixed/float switch), withheld (a
simulated outage), unusable (no solution), outside_imu (outside the IMU's span), reset
(accepted after ``reset_after`` s of consecutive rejections, with the position covariance
reset from the innovation so that a lasting offset is followed).
"""

from __future__ import annotations

import numpy as np
from numba import njit

ACCEPTED, OUTLIER, JUMP, WITHHELD, UNUSABLE, OUTSIDE, RESET = 0, 1, 2, 3, 4, 5, 6
FLAG_NAMES = {ACCEPTED: "accepted", OUTLIER: "outlier", JUMP: "jump", WITHHELD: "withheld",
              UNUSABLE: "unusable", OUTSIDE: "outside_imu", RESET: "reset"}


RUN_START, RUN_QUALITY, RUN_AT_SWITCH = 0, 1, 2  # the run state's layout


def new_run_state() -> np.ndarray:
    """[start of the current run of rejections (NaN: none), last accepted quality, run began at a switch]."""
    run = np.empty(3)
    run[RUN_START], run[RUN_QUALITY], run[RUN_AT_SWITCH] = np.nan, -1.0, 0.0
    return run


@njit(cache=True)
def gate_decision(nis, t, quality, gate, reset_after, run):
    """Flag of one epoch from its NIS; updates the run state in place."""
    if nis <= gate:
        run[RUN_START] = np.nan
        run[RUN_QUALITY] = quality
        return ACCEPTED
    if np.isnan(run[RUN_START]):
        run[RUN_START] = t
        run[RUN_AT_SWITCH] = 1.0 if (quality != run[RUN_QUALITY] and run[RUN_QUALITY] >= 0) else 0.0
    if t - run[RUN_START] >= reset_after:
        run[RUN_START] = np.nan
        run[RUN_QUALITY] = quality
        return RESET
    return JUMP if run[RUN_AT_SWITCH] > 0 else OUTLIER

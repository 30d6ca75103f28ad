"""Is the forward solution following the GNSS, or has it diverged? Findings from the epoch table.

A filter that agrees with its measurements has GNSS innovations whose NIS follows a
chi-square distribution with 3 degrees of freedom (median 2.37), whatever a few outliers
or solution jumps do: the median is robust to them, and after a jump the reset brings the
filter back, so the median of the next seconds is normal again. A filter that has lost
the trajectory (a heading 180° off, a wrong time offset of seconds) predicts positions
the GNSS contradicts epoch after epoch, resets after resets do not help, and the median
NIS stays far above the gate. The verdict per window of :data:`WINDOW_S` of GNSS time:
``diverged`` when the median NIS of the epochs processed in it exceeds the gate.
"""

from __future__ import annotations

import numpy as np

from aeromap.nav.gating import ACCEPTED, JUMP, OUTLIER, RESET

WINDOW_S = 20.0
MIN_EPOCHS = 10


def processed_mask(flag) -> np.ndarray:
    """The epochs a filter processed (accepted, rejected or reset), from their flags."""
    return np.isin(flag, (ACCEPTED, OUTLIER, JUMP, RESET))


def assess(t_gnss, flag, nis, vel_nis, vel_flag, gate: float) -> dict:
    """Findings over the processed epochs: counts, rejected fraction, longest run of rejections,
    resets (of positions and of velocities), NIS means, and the windows where the solution had
    diverged (``status``: ok | diverged)."""
    t_gnss = np.asarray(t_gnss, np.float64)
    processed = processed_mask(flag)
    rejected = np.isin(flag, (OUTLIER, JUMP))
    accepted = np.isin(flag, (ACCEPTED, RESET))
    n = int(processed.sum())
    longest = _longest_run(t_gnss, rejected, processed)
    vel_flag = np.asarray(vel_flag)
    vel_processed = vel_flag >= 0
    diverged = []
    if n:
        t0 = t_gnss[processed][0]
        k = np.floor((t_gnss - t0) / WINDOW_S).astype(np.int64)
        for w in np.unique(k[processed]):
            sel, vsel = processed & (k == w), vel_processed & (k == w)
            if (sel.sum() >= MIN_EPOCHS and np.median(nis[sel]) > gate) or \
                    (vsel.sum() >= MIN_EPOCHS and np.median(vel_nis[vsel]) > gate):
                diverged.append([float(t_gnss[sel | vsel][0]), float(t_gnss[sel | vsel][-1])])
    vel_used = np.isfinite(vel_nis) & np.isin(vel_flag, (ACCEPTED, RESET))
    return {"status": "diverged" if diverged else "ok", "epochs_processed": n,
            "rejected_fraction": float(rejected.sum() / n) if n else None,
            "resets": int((flag == RESET).sum()), "velocity_resets": int((vel_flag == RESET).sum()),
            "velocity_rejected_fraction": float(np.isin(vel_flag, (OUTLIER, JUMP)).sum() / max(int((vel_flag >= 0).sum()), 1)),
            "longest_rejection_run_s": longest,
            "pos_nis_mean": float(np.mean(nis[accepted])) if accepted.any() else None,
            "pos_nis_median": float(np.median(nis[processed])) if n else None,
            "vel_nis_mean": float(np.mean(vel_nis[vel_used])) if vel_used.any() else None,
            "diverged_windows": diverged}


def _longest_run(t, rejected, processed) -> float:
    """Longest time (s) between the first and last epoch of a run of consecutive rejections."""
    idx = np.flatnonzero(processed)
    edges = np.diff(np.concatenate([[0], rejected[idx].astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return float(np.max(t[idx[ends]] - t[idx[starts]])) if len(starts) else 0.0

"""Time intervals as (n, 2) float arrays of [start, end) in GPS seconds, sorted and disjoint."""

from __future__ import annotations

import numpy as np


def from_samples(t, max_gap: float) -> np.ndarray:
    """Intervals covered by sample times ``t`` (sorted), split where a step exceeds ``max_gap`` s."""
    t = np.asarray(t, np.float64)
    t = t[np.isfinite(t)]
    if len(t) < 2:
        return np.empty((0, 2))
    t = np.sort(t)
    breaks = np.flatnonzero(np.diff(t) > max_gap)
    starts = np.concatenate([[t[0]], t[breaks + 1]])
    ends = np.concatenate([t[breaks], [t[-1]]])
    keep = ends > starts
    return np.stack([starts[keep], ends[keep]], axis=1)


def gap_steps(t) -> tuple[np.ndarray, np.ndarray, float]:
    """Steps of sample times ``t`` (s), which of them are gaps (longer than twice the median
    step), and that median step (0 with fewer than two samples: no gaps)."""
    dt = np.diff(np.asarray(t, np.float64))
    step = float(np.median(dt)) if len(dt) else 0.0
    return dt, (dt > 2.0 * step) if step > 0 else np.zeros(len(dt), bool), step


def merge(iv) -> np.ndarray:
    """Sorted, disjoint union of possibly overlapping or touching intervals."""
    iv = np.asarray(iv, np.float64).reshape(-1, 2)
    if len(iv) == 0:
        return iv
    iv = iv[np.argsort(iv[:, 0], kind="stable")]
    run_end = np.maximum.accumulate(iv[:, 1])
    new = np.concatenate([[True], iv[1:, 0] > run_end[:-1]])
    group = np.cumsum(new) - 1
    starts = iv[new, 0]
    ends = np.zeros(len(starts))
    np.maximum.at(ends, group, iv[:, 1])
    return np.stack([starts, ends], axis=1)


def intersect(a, b) -> np.ndarray:
    """Intersection of two sorted disjoint interval lists."""
    a = np.asarray(a, np.float64).reshape(-1, 2)
    b = np.asarray(b, np.float64).reshape(-1, 2)
    if len(a) == 0 or len(b) == 0:
        return np.empty((0, 2))
    # every pair that can overlap: b intervals between the ones starting before a's end
    lo = np.searchsorted(b[:, 1], a[:, 0], side="right")
    hi = np.searchsorted(b[:, 0], a[:, 1], side="left")
    counts = np.maximum(hi - lo, 0)
    ai = np.repeat(np.arange(len(a)), counts)
    bi = np.concatenate([np.arange(l, h) for l, h in zip(lo, hi) if h > l]) if counts.sum() else np.zeros(0, int)
    starts = np.maximum(a[ai, 0], b[bi, 0])
    ends = np.minimum(a[ai, 1], b[bi, 1])
    keep = ends > starts
    return np.stack([starts[keep], ends[keep]], axis=1)


def total(iv) -> float:
    iv = np.asarray(iv, np.float64).reshape(-1, 2)
    return float((iv[:, 1] - iv[:, 0]).sum())

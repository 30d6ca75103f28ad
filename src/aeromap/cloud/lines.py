"""Flight lines of a trajectory: straight runs at a steady course (the point source ids of a cloud)."""

from __future__ import annotations

import numpy as np


def flight_lines(t, pos_ned, *, min_speed: float = 1.0, max_turn_rate: float = np.radians(5.0),
                 min_duration: float = 3.0, smooth_s: float = 2.0) -> np.ndarray:
    """Per trajectory sample: the flight line it belongs to (1, 2, ...), 0 in turns and hover.

    A line is a run of at least ``min_duration`` s with horizontal speed above ``min_speed``
    (m/s) and course changing slower than ``max_turn_rate`` (rad/s). Positions are averaged
    over ``smooth_s`` and differenced over a second first, so that a noisy trajectory (the raw
    GNSS one) gives the same lines as a filtered one.
    """
    t = np.asarray(t, np.float64)
    n = len(t)
    if n < 3:
        return np.zeros(n, np.uint16)
    rate = (n - 1) / max(t[-1] - t[0], 1e-9)
    w = max(1, int(round(smooth_s * rate)))
    kernel = np.ones(w) / w
    smooth = np.stack([np.convolve(pos_ned[:, k], kernel, mode="same") for k in range(2)], 1)
    half = max(1, int(round(0.5 * rate)))
    vel = np.zeros((n, 2))
    if n > 2 * half:
        vel[half:-half] = (smooth[2 * half:] - smooth[:-2 * half]) / (t[2 * half:] - t[:-2 * half])[:, None]
    vel[:half], vel[n - half:] = vel[half], vel[n - half - 1]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    course = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    turn = np.abs(np.convolve(np.gradient(course, t), kernel, mode="same"))
    steady = (speed > min_speed) & (turn < max_turn_rate)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], steady.astype(np.int8), [0]])))
    ids = np.zeros(n, np.uint16)
    line = 0
    for a, b in zip(edges[::2], edges[1::2]):
        if t[b - 1] - t[a] >= min_duration:
            line += 1
            ids[a:b] = line
    return ids

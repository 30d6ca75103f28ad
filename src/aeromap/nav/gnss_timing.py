"""When is a GNSS velocity valid? Its lag behind its own position's time tag, from the GNSS alone.

Receivers that derive velocity from position differences (or average Doppler over the
epoch) report, with the position of epoch k, the velocity of the half interval before it:
a lag of half the epoch interval (NovAtel's BESTVEL states it as its "latency"; RTKLIB
solution files carry it silently). The positions themselves say when their velocity is:
the central difference (p[k+1] − p[k−1]) / (t[k+1] − t[k−1]) is the velocity at t[k] to
second order, and a velocity ``lag`` s old differs from it by −a·lag, with a the
acceleration from the second difference over ±half a second (a wider stencil keeps the
position noise out of the regressor, whose noise would bias the lag towards zero). Least
squares over all usable runs of consecutive epochs gives the lag and its sd (residual
scatter, neighbouring central differences share epochs: counted as half as many). The lag is applied only when the data
determine it (more than 3 sd from zero); else the velocity is taken at its time tag.
"""

from __future__ import annotations

import numpy as np

from aeromap import frames

MIN_EPOCHS = 20


def velocity_lag(t, llh, vel_ned, use) -> dict:
    """Lag (s) of the GNSS velocities behind their epochs' time tags: ``lag`` (applied value),
    ``estimate``, ``sd``, ``epochs`` used, ``applied`` (bool)."""
    t = np.asarray(t, np.float64)
    ok = np.asarray(use, bool) & np.isfinite(llh).all(1) & np.isfinite(vel_ned).all(1)
    idx = np.flatnonzero(ok)
    none = {"lag": 0.0, "estimate": None, "sd": None, "epochs": 0, "applied": False}
    if len(idx) < MIN_EPOCHS + 2:
        return none
    ref = llh[idx[0]]
    p = np.full((len(t), 3), np.nan)
    p[idx] = frames.geodetic_to_ned(llh[idx, 0], llh[idx, 1], llh[idx, 2], *ref)
    dt = float(np.median(np.diff(t[idx])))
    m = max(1, int(round(0.5 / dt)))
    k = np.arange(m, len(t) - m)
    regular = np.ones(len(k), bool)
    for j in range(-m, m + 1):
        regular &= ok[k + j] & (np.abs(t[k + j] - t[k] - j * dt) < 0.25 * dt)
    k = k[regular]
    v_central = (p[k + 1] - p[k - 1]) / (t[k + 1] - t[k - 1])[:, None]
    accel = (p[k + m] - 2.0 * p[k] + p[k - m]) / ((m * dt) ** 2)
    diff = (vel_ned[k] - v_central)[:, :2]
    acc = accel[:, :2]
    n = len(diff)
    if n < MIN_EPOCHS or not (acc ** 2).sum() > 0:
        return {**none, "epochs": n}
    lag = -float((acc * diff).sum() / (acc ** 2).sum())
    resid = diff + acc * lag
    sd = float(np.sqrt((resid ** 2).sum() / max(2 * n - 1, 1) / (acc ** 2).sum() * 2.0))
    applied = abs(lag) > 3.0 * sd
    return {"lag": lag if applied else 0.0, "estimate": lag, "sd": sd, "epochs": n, "applied": bool(applied)}

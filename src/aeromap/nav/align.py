"""Initial alignment and motion detection for the INS: pure functions on arrays.

Roll and pitch come from the mean specific force at the start (gravity at rest), the
gyro bias from the mean rate when the start is stationary. The heading:

- :func:`align_heading` (the default): a bank of INS filters, one per heading hypothesis
  (12, 30° apart), each the full error-state filter of :mod:`aeromap.nav.ins` started with
  a yaw uncertainty of half the spacing. Each matches the IMU's specific force, rotated and
  integrated, to the GNSS velocity and position changes (velocity matching: any horizontal
  acceleration makes the heading observable, whatever the speed and whichever way the
  platform points relative to its motion); the hypotheses are weighed by the likelihood of
  their GNSS innovations (a Gaussian-sum filter, as PX4's EKF-GSF yaw estimator). When one
  holds ≥ 99 % of the weight and its yaw sd is under 1° (or the alignment span ends), its
  filter is run over the span again and smoothed back to the start: the heading there and
  its sd.
  Only epochs the filter may use enter (withheld ones never).
- :func:`heading_from_course`: the GNSS course once moving (``--heading gnss``), for
  platforms that point where they go; the most common offset between course and
  gyro-integrated turn is taken, so epochs driven in reverse do not count.
- the IMU's own filter, or a given value.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from aeromap import frames
from aeromap.nav import ins
from aeromap.nav.states import ATT, COV_ATT, TIME_OFF
from aeromap.nav.strapdown import OMEGA_IE, rodrigues


def moving_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Centered moving mean over ``window`` samples, per column (edges use the nearest full window)."""
    x = np.asarray(x, np.float64)
    n = len(x)
    window = max(1, min(window, n))
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, 0)])
    lo = np.clip(np.arange(n) - window // 2, 0, n - window)
    return (c[lo + window] - c[lo]) / window


def rolling_std(x: np.ndarray, window: int) -> np.ndarray:
    """Centered moving standard deviation over ``window`` samples, per column."""
    x = np.asarray(x, np.float64)
    window = max(2, min(window, len(x)))
    mean = moving_mean(x, window)
    return np.sqrt(np.maximum(moving_mean(x * x, window) - mean ** 2, 0.0))


def detect_stationary(t, gyro, accel, *, window_s: float = 1.0, lowpass_s: float = 0.5,
                      gyro_sd_max: float = np.radians(0.15), accel_sd_max: float = 0.02,
                      gnss_t=None, gnss_speed=None, speed_max: float = 0.1) -> np.ndarray:
    """Per IMU sample: at rest.

    The gyro and accelerometer are first averaged over ``lowpass_s`` (an idling engine
    shakes a parked car by degrees per second at tens of Hz); at rest the averaged signals
    vary by less than the thresholds over ``window_s``. Where a GNSS speed is known within
    half a second it must also be below ``speed_max``.
    """
    rate = 1.0 / np.median(np.diff(t[: min(len(t), 2000)]))
    lp, w = max(1, int(round(lowpass_s * rate))), max(2, int(round(window_s * rate)))
    still = (rolling_std(moving_mean(gyro, lp), w).max(1) < gyro_sd_max) & \
            (rolling_std(moving_mean(accel, lp), w).max(1) < accel_sd_max)
    if gnss_t is not None and gnss_speed is not None and len(gnss_t):
        k = np.clip(np.searchsorted(gnss_t, t), 1, len(gnss_t) - 1)
        k = np.where(np.abs(gnss_t[k - 1] - t) < np.abs(gnss_t[k] - t), k - 1, k)
        near = np.abs(gnss_t[k] - t) < 0.5
        still &= ~near | (gnss_speed[k] < speed_max)
    return still


def level(accel_mean) -> tuple[float, float]:
    """(roll, pitch) rad from a mean specific force (body FRD) at rest: f = Cᵀ (0, 0, −g)."""
    fx, fy, fz = accel_mean
    return float(np.arctan2(-fy, -fz)), float(np.arctan2(fx, np.hypot(fy, fz)))


def earth_rate_body(lat: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    C = frames.euler_to_dcm(roll, pitch, yaw)
    return C.T @ np.array([OMEGA_IE * np.cos(lat), 0.0, -OMEGA_IE * np.sin(lat)])


def heading_from_course(t_imu, gyro, roll: float, pitch: float, gyro_bias, t_gnss, vel_ned, use, *,
                        min_speed: float = 3.0, span_s: float = 120.0) -> tuple[float, int]:
    """Heading (rad) at ``t_imu[0]`` from the GNSS course over the first ``span_s`` of motion,
    from the epochs ``use`` allows only.

    Returns (yaw, epochs used); raises ValueError when the vehicle never moves fast enough.
    """
    speed = np.where(use, np.hypot(vel_ned[:, 0], vel_ned[:, 1]), np.nan)
    moving = np.flatnonzero((speed > min_speed) & (t_gnss >= t_imu[0]) & (t_gnss <= t_imu[-1]))
    if len(moving) == 0:
        raise ValueError(f"the GNSS speed never exceeds {min_speed} m/s: no heading from the course")
    moving = moving[t_gnss[moving] <= t_gnss[moving[0]] + span_s]
    C_level = frames.euler_to_dcm(roll, pitch, 0.0)
    yaw_rate = (np.asarray(gyro) - gyro_bias) @ C_level.T[:, 2]
    dyaw = np.concatenate([[0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) * np.diff(t_imu))])
    turned = np.interp(t_gnss[moving], t_imu, dyaw)
    course = np.arctan2(vel_ned[moving, 1], vel_ned[moving, 0])
    offsets = frames.wrap_angle(course - turned)
    bins = np.linspace(-np.pi, np.pi, 181)
    hist, _ = np.histogram(offsets, bins)
    hist = hist + np.roll(hist, 1) + np.roll(hist, -1)
    centre = 0.5 * (bins[np.argmax(hist)] + bins[np.argmax(hist) + 1])
    near = np.abs(frames.wrap_angle(offsets - centre)) < np.radians(10)
    yaw = centre + np.arctan2(np.mean(np.sin(offsets[near] - centre)), np.mean(np.cos(offsets[near] - centre)))
    return float(frames.wrap_angle(yaw)), int(near.sum())


def circular_mean(a) -> float:
    a = np.asarray(a, np.float64)
    return float(np.arctan2(np.mean(np.sin(a)), np.mean(np.cos(a))))


# --------------------------------------------------------------------------- the bank of heading hypotheses

BANK_SIZE = 12
BANK_WEIGHT = 0.99  # the winner's share of the weight
BANK_YAW_SD = np.radians(1.0)  # and its yaw sd, to stop early
BANK_STEP_S = 1.0  # the bank is advanced and weighed this often
BANK_MOTION_S = 120.0  # longest alignment span: this much time not at rest


def align_heading(kcfg, imu: ins.ImuArrays, gnss: ins.GnssArrays, preset_flags, base: ins.InsInit, rest, *,
                  exclude=(), size: int = BANK_SIZE) -> dict:
    """Heading at ``base.i0`` from a bank of ``size`` filters (see the module docstring).

    ``base`` gives everything but the yaw (its time offset is held fixed in the bank: a free
    one would soak up the along-track errors of wrong headings); ``rest`` (per IMU sample)
    bounds the span to :data:`BANK_MOTION_S` of motion; ``exclude`` lists headings (rad) near
    which no hypothesis starts (a re-initialization after a divergence). Hypotheses whose
    estimates have met are merged (the likelier one stays). Returns ``yaw`` and ``sd`` (rad)
    at the start, ``weight``, ``observable`` (False: nothing in the span
    decided between the hypotheses), ``t_end`` (IMU clock), ``hypotheses`` (start yaw, weight);
    the yaw and its sd are the winner's, smoothed back over the span to the start.
    """
    spacing = 2 * np.pi / size
    starts = frames.wrap_angle(np.arange(size) * spacing)
    starts = np.array([y for y in starts if all(abs(frames.wrap_angle(y - e)) > spacing / 2 for e in exclude)])
    roll, pitch, _ = frames.dcm_to_euler(base.C_body_to_ned)
    P = base.P.copy()
    P[ATT + 2, ATT + 2] = (spacing / 2) ** 2
    P[TIME_OFF:, :] = 0.0
    P[:, TIME_OFF:] = 0.0
    bank = [ins.ForwardPass(kcfg, imu, gnss, replace(base, C_body_to_ned=frames.euler_to_dcm(roll, pitch, y), P=P),
                            preset_flags, keep_nodes=False, capacity=256) for y in starts]
    alive = np.ones(len(bank), bool)
    rate = 1.0 / np.median(np.diff(imu.t[base.i0:base.i0 + 1000]))
    step = max(1, int(round(BANK_STEP_S * rate)))
    moving = np.cumsum(~np.asarray(rest, bool)[base.i0:]) / rate
    i_limit = base.i0 + int(np.searchsorted(moving, BANK_MOTION_S)) + 1
    i = base.i0
    weights = np.full(len(bank), 1.0 / len(bank))
    while i < min(i_limit, len(imu.t) - 1):
        i = min(i + step, len(imu.t))
        for b, fp in enumerate(bank):
            if alive[b]:
                fp.advance(i)
        weights = _weights(bank, alive)
        best = int(np.argmax(weights))
        now = np.array([_yaw(fp.state.C) for fp in bank])
        sd_best = np.sqrt(bank[best].state.P[ATT + 2, ATT + 2])
        same = alive & (np.abs(frames.wrap_angle(now - now[best])) <= max(3.0 * sd_best, np.radians(2.0)))
        alive &= ~same | (np.arange(len(bank)) == best)  # met the winner: merged into it
        alive &= weights > 1e-6
        weights = _weights(bank, alive)
        if weights[best] >= BANK_WEIGHT and sd_best <= BANK_YAW_SD:
            break
    best = int(np.argmax(weights))
    order = np.argsort(-weights)
    yaw, sd = _smoothed_start_yaw(kcfg, imu, gnss, preset_flags, replace(
        base, C_body_to_ned=frames.euler_to_dcm(roll, pitch, starts[best]), P=P), i)
    return {"yaw": yaw, "sd": sd, "weight": float(weights[best]),
            "observable": bool(weights[best] >= 0.5 and alive.sum() < len(bank)),
            "t_end": float(imu.t[min(i, len(imu.t) - 1)]),
            "hypotheses": [(float(starts[k]), float(weights[k])) for k in order]}


def _smoothed_start_yaw(kcfg, imu, gnss, preset_flags, start: ins.InsInit, i_end: int) -> tuple[float, float]:
    """(yaw, sd) at the start: the winner's filter over the span again, smoothed back to its first node."""
    fp = ins.ForwardPass(kcfg, imu, gnss, start, preset_flags, keep_nodes=True, capacity=1024)
    fp.advance(i_end)
    sm = ins.smooth(fp.nodes(), fp.store)
    C0 = rodrigues(-sm.ds[0, ATT:ATT + 3]) @ start.C_body_to_ned
    return float(np.arctan2(C0[1, 0], C0[0, 0])), float(np.sqrt(max(sm.cov[0, COV_ATT + 5], 0.0)))


def _weights(bank, alive) -> np.ndarray:
    loglik = np.array([fp.loglik if a else -np.inf for fp, a in zip(bank, alive)])
    w = np.exp(loglik - loglik.max())
    return w / w.sum()


def _yaw(C) -> float:
    return float(np.arctan2(C[1, 0], C[0, 0]))

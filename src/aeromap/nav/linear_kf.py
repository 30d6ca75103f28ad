"""The thesis's linear Kalman filters (chapter 5): 12 states and 18 states.

Layouts (each declared once, :data:`KF12` / :data:`KF18`): thesis order
[α, a, ω, v, φ, p] for 18 states, [ω, v, φ, p] for 12. Transition eq. 5.5 (a constant-
acceleration chain per axis with step T_s); process noise eq. 5.6-5.7 in closed form for a
chain driven by white noise on its highest derivative: white jerk for kf18 (six
intensities, angular and linear), white acceleration for kf12. Prediction runs on a fixed
grid at ``predict_rate_hz`` (higher than the sensors', 5.1.4); at each step every sensor with
a new sample updates the state (5.1.5), with the thesis's rule "update once the step time
has reached the measurement time".

Departures from the text, for correct physics (``../shared/docs/seed-notes.md``):
- The thesis puts body-frame rates ω and velocities v into one chain with the NED position
  and Euler angles, valid only hovering at zero yaw. Here each chain is kinematically
  exact: "rate" is the Euler-angle rate (dφ/dt), "velocity" and "acceleration" are in NED.
- Measurements are mapped onto those states correctly: the gyro's body rate becomes
  Euler rates through W(φ, θ) (eq. 4.8 with its typo fixed); the accelerometer's specific
  force becomes NED acceleration a = C_bn f + (0, 0, g) (rotate, then add gravity back);
  the GNSS antenna position is moved to the body origin with the lever arm. The rotations
  use the IMU filter's attitude when present, else the state's.
- R for GNSS comes from each epoch's reported sd inflated by quality, with the same chi-
  square gate and flags as the INS (:mod:`aeromap.nav.gating`); the thesis used constant R.
- R is diagonal, as the thesis chose (5.3.2); the gyro's noise mapped through W keeps its
  diagonal, σ²·Σ_j W_ij². With block-diagonal F and Q this makes the filter six independent
  chains, which is how it runs (same numbers as the full-matrix filter, a fraction of the cost).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from aeromap import frames
from aeromap.nav.gating import ACCEPTED, OUTSIDE, RESET, gate_decision, new_run_state
from aeromap.nav.strapdown import euler_dcm, gravity

KF12 = {"rate": slice(0, 3), "vel": slice(3, 6), "euler": slice(6, 9), "pos": slice(9, 12)}
KF18 = {"ang_acc": slice(0, 3), "lin_acc": slice(3, 6), "rate": slice(6, 9), "vel": slice(9, 12),
        "euler": slice(12, 15), "pos": slice(15, 18)}
LAYOUTS = {"kf12": KF12, "kf18": KF18}


@dataclass
class KfOptions:
    """Intensities of the white noise driving each chain, per axis: angular then linear.

    kf18: jerk (rad²/s⁵, m²/s⁵); kf12: acceleration (rad²/s³, m²/s³)."""

    intensity: tuple = (1.0, 1.0, 0.3, 20.0, 20.0, 5.0)
    predict_rate_hz: float = 500.0
    gyro_var: float = 1.0 / 22500  # (rad/s)²
    accel_var: float = 1.0 / 22500  # (m/s²)²
    euler_var: float = 1.0 / 14400  # rad²
    gate_chi2: float = 17.73
    reset_after_s: float = 1.0


KF12_DEFAULT = (0.5, 0.5, 0.1, 4.0, 4.0, 1.0)
KF18_DEFAULT = (20.0, 20.0, 5.0, 200.0, 200.0, 50.0)


def options_from_rig(rig, which: str, **overrides) -> KfOptions:
    base = KfOptions(intensity=KF12_DEFAULT if which == "kf12" else KF18_DEFAULT,
                     gyro_var=rig.imu.gyro_noise_sd ** 2, accel_var=rig.imu.accel_noise_sd ** 2,
                     euler_var=max(rig.imu.euler_noise_sd, 1e-4) ** 2)
    for k, v in overrides.items():
        if v is not None:
            setattr(base, k, tuple(v) if k == "intensity" else v)
    return base


def chain_noise(order: int, T: float) -> np.ndarray:
    """Q of an integrator chain (highest derivative first) driven by unit white noise (eq. 5.7)."""
    from math import factorial

    Q = np.empty((order, order))
    for i in range(order):
        for j in range(order):
            Q[i, j] = T ** (i + j + 1) / (factorial(i) * factorial(j) * (i + j + 1))
    return Q


def model(which: str, T: float, intensity) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of kf12 / kf18 for step T in the layout's order (eq. 5.5-5.7): the six chains of
    :func:`chain_model` placed in the full matrices (the form the thesis writes; tests and the
    filterpy comparison use it, the filter itself runs per chain)."""
    Fc, Qc = chain_model(which, T)
    order = len(Fc)
    F, Q = np.eye(6 * order), np.zeros((6 * order, 6 * order))
    for axis in range(6):  # 0-2 angular, 3-5 linear; chain indices highest derivative first
        group, a = divmod(axis, 3)
        idx = [(level * 2 + group) * 3 + a for level in range(order)]
        F[np.ix_(idx, idx)] = Fc
        Q[np.ix_(idx, idx)] = Qc * intensity[axis]
    return F, Q


@njit(cache=True)
def _predict(x, P, Fc, Qc, intensity):
    """x = F x, P = F P Fᵀ + q Q per chain, written out for the 2- and 3-level chains (F is
    lower-triangular Toeplitz: 1, T, T²/2); generic loops and BLAS calls cost several times more."""
    m = Fc.shape[0]
    T = Fc[1, 0]
    for c in range(6):
        q = intensity[c]
        if m == 2:
            x[c, 1] += T * x[c, 0]
            p00, p01, p11 = P[c, 0, 0], P[c, 0, 1], P[c, 1, 1]
            n01 = T * p00 + p01
            n11 = T * (T * p00 + p01) + T * p01 + p11
            P[c, 0, 0] = p00 + q * Qc[0, 0]
            P[c, 0, 1] = P[c, 1, 0] = n01 + q * Qc[0, 1]
            P[c, 1, 1] = n11 + q * Qc[1, 1]
        else:
            h = Fc[2, 0]
            x[c, 2] += T * x[c, 1] + h * x[c, 0]
            x[c, 1] += T * x[c, 0]
            p00, p01, p02 = P[c, 0, 0], P[c, 0, 1], P[c, 0, 2]
            p11, p12, p22 = P[c, 1, 1], P[c, 1, 2], P[c, 2, 2]
            a10, a11, a12 = T * p00 + p01, T * p01 + p11, T * p02 + p12
            a20, a21, a22 = h * p00 + T * p01 + p02, h * p01 + T * p11 + p12, h * p02 + T * p12 + p22
            n = (p00, T * p00 + p01, h * p00 + T * p01 + p02, T * a10 + a11, h * a10 + T * a11 + a12,
                 h * a20 + T * a21 + a22)
            P[c, 0, 0] = n[0] + q * Qc[0, 0]
            P[c, 0, 1] = P[c, 1, 0] = n[1] + q * Qc[0, 1]
            P[c, 0, 2] = P[c, 2, 0] = n[2] + q * Qc[0, 2]
            P[c, 1, 1] = n[3] + q * Qc[1, 1]
            P[c, 1, 2] = P[c, 2, 1] = n[4] + q * Qc[1, 2]
            P[c, 2, 2] = n[5] + q * Qc[2, 2]


@njit(cache=True)
def _scalar_update(x, P, c, level, z, var, wrap):
    """One measured state of chain ``c``: y = z − x[level], K = P[:, level] / S, P −= K P[level, :].
    Written out for 3- and 2-level chains (P symmetric: the column is the row)."""
    y = z - x[c, level]
    if wrap:
        y = _wrap(y)
    inv = 1.0 / (P[c, level, level] + var)
    if x.shape[1] == 3:
        r0, r1, r2 = P[c, level, 0], P[c, level, 1], P[c, level, 2]
        k0, k1, k2 = r0 * inv, r1 * inv, r2 * inv
        x[c, 0] += k0 * y
        x[c, 1] += k1 * y
        x[c, 2] += k2 * y
        P[c, 0, 0] -= k0 * r0
        P[c, 1, 1] -= k1 * r1
        P[c, 2, 2] -= k2 * r2
        v01, v02, v12 = P[c, 0, 1] - k0 * r1, P[c, 0, 2] - k0 * r2, P[c, 1, 2] - k1 * r2
        P[c, 0, 1] = v01
        P[c, 1, 0] = v01
        P[c, 0, 2] = v02
        P[c, 2, 0] = v02
        P[c, 1, 2] = v12
        P[c, 2, 1] = v12
    else:
        r0, r1 = P[c, level, 0], P[c, level, 1]
        k0, k1 = r0 * inv, r1 * inv
        x[c, 0] += k0 * y
        x[c, 1] += k1 * y
        P[c, 0, 0] -= k0 * r0
        P[c, 1, 1] -= k1 * r1
        v01 = P[c, 0, 1] - k0 * r1
        P[c, 0, 1] = v01
        P[c, 1, 0] = v01


@njit(cache=True)
def _wrap(a):
    if -np.pi <= a < np.pi:
        return a
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@njit(cache=True)
def imu_update(x, P, gyro, accel, rpy_meas, order, gyro_var, accel_var, euler_var, g):
    """Gyro (-> Euler rates), accelerometer (-> NED acceleration, kf18) and Euler angles."""
    have_att = np.isfinite(rpy_meas[0])
    top = order - 1  # the Euler-angle / position level
    if have_att:
        r, p, yw = rpy_meas[0], rpy_meas[1], rpy_meas[2]
    else:
        r, p, yw = x[0, top], x[1, top], x[2, top]
    sr, cr, sp, cp = np.sin(r), np.cos(r), np.sin(p), np.cos(p)
    tp = sp / cp
    wx, wy, wz = gyro[0], gyro[1], gyro[2]
    rate_level = order - 2
    _scalar_update(x, P, 0, rate_level, wx + sr * tp * wy + cr * tp * wz, gyro_var * (1.0 + tp * tp), False)
    _scalar_update(x, P, 1, rate_level, cr * wy - sr * wz, gyro_var, False)
    _scalar_update(x, P, 2, rate_level, (sr * wy + cr * wz) / cp, gyro_var / (cp * cp), False)
    if order == 3:
        sy, cy = np.sin(yw), np.cos(yw)
        fx, fy, fz = accel[0], accel[1], accel[2]
        an = cp * cy * fx + (sr * sp * cy - cr * sy) * fy + (cr * sp * cy + sr * sy) * fz
        ae = cp * sy * fx + (sr * sp * sy + cr * cy) * fy + (cr * sp * sy - sr * cy) * fz
        ad = -sp * fx + sr * cp * fy + cr * cp * fz + g
        _scalar_update(x, P, 3, 0, an, accel_var, False)
        _scalar_update(x, P, 4, 0, ae, accel_var, False)
        _scalar_update(x, P, 5, 0, ad, accel_var, False)
    if have_att:
        for a in range(3):
            _scalar_update(x, P, a, top, rpy_meas[a], euler_var, a == 2)
    x[2, top] = _wrap(x[2, top])


@njit(cache=True)
def gnss_update(x, P, ant_ned, var, lever, order, rpy_meas, t, quality, gate, reset_after, run):
    """Antenna position -> body origin (measured attitude, else the state's); gated on the 3-dof NIS."""
    top = order - 1
    att = rpy_meas if np.isfinite(rpy_meas[0]) else np.array([x[0, top], x[1, top], x[2, top]])
    z = ant_ned - euler_dcm(att[0], att[1], att[2]) @ lever
    nu = np.empty(3)
    nis = 0.0
    for a in range(3):
        nu[a] = z[a] - x[3 + a, top]
        nis += nu[a] ** 2 / (P[3 + a, top, top] + var[a])
    flag = gate_decision(nis, t, quality, gate, reset_after, run)
    if flag == RESET:
        for a in range(3):
            P[3 + a, top, :] = 0.0
            P[3 + a, :, top] = 0.0
            P[3 + a, top, top] = nu[a] ** 2 + var[a]
    if flag == ACCEPTED or flag == RESET:
        for a in range(3):
            _scalar_update(x, P, 3 + a, top, z[a], var[a], False)
    return nu, nis, flag


@njit(cache=True)
def _run(t_grid, x, P, Fc, Qc, intensity, t_imu, gyro, accel, rpy, t_g, ant_g, var_g, qual_g, use_g, lever,
         gyro_var, accel_var, euler_var, g, gate, reset_after, run, out_x, out_var, ep_innov, ep_nis, ep_flag):
    order = Fc.shape[0]
    n_imu = len(t_imu)
    m = len(t_g)
    i = 0
    while i < n_imu and t_imu[i] < t_grid[0]:
        i += 1
    j = 0
    while j < m and t_g[j] < t_grid[0]:
        if use_g[j]:
            ep_flag[j] = OUTSIDE
        j += 1
    for k in range(len(t_grid)):
        if k > 0:
            _predict(x, P, Fc, Qc, intensity)
        tk = t_grid[k]
        last = -1
        while i < n_imu and t_imu[i] <= tk:
            last = i
            i += 1
        if last >= 0:
            imu_update(x, P, gyro[last], accel[last], rpy[last], order, gyro_var, accel_var, euler_var, g)
        while j < m and t_g[j] <= tk:
            if use_g[j]:
                nu, nis, flag = gnss_update(x, P, ant_g[j], var_g[j], lever, order, rpy[max(i - 1, 0)], t_g[j],
                                            qual_g[j], gate, reset_after, run)
                ep_innov[j] = nu
                ep_nis[j] = nis
                ep_flag[j] = flag
            j += 1
        top = order - 1
        for a in range(3):  # the outputs: position, velocity, Euler angles and their variances
            out_x[k, a] = x[3 + a, top]
            out_x[k, 3 + a] = x[3 + a, top - 1]
            out_x[k, 6 + a] = x[a, top]
            out_var[k, a] = P[3 + a, top, top]
            out_var[k, 3 + a] = P[a, top, top]
    while j < m:
        if use_g[j]:
            ep_flag[j] = OUTSIDE
        j += 1


def chain_model(which: str, T: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q per unit intensity) of one chain, highest derivative first."""
    from math import factorial

    order = 3 if which == "kf18" else 2
    F = np.eye(order)
    for r in range(order):
        for c in range(r):
            F[r, c] = T ** (r - c) / factorial(r - c)
    return F, chain_noise(order, T)


def to_layout(which: str, chains: np.ndarray) -> np.ndarray:
    """(n, 6, order) chain values -> (n, 18|12) in the layout's order."""
    order = chains.shape[-1]
    index = np.empty(6 * order, np.int64)  # layout position -> flat (chain, level)
    for c in range(6):
        group, a = divmod(c, 3)
        for level in range(order):
            index[(level * 2 + group) * 3 + a] = c * order + level
    return chains.reshape(len(chains), -1)[:, index]


def run_batch(which: str, t_imu, gyro_body, accel_body, rpy, gnss, flags, lever_body, origin, opt: KfOptions,
              init_rpy=None) -> dict:
    """kf12 / kf18 over a flight's arrays: states on the prediction grid, epoch flags.

    ``gnss``: :class:`aeromap.nav.ins.GnssArrays`, ``flags`` the epochs' preset flags; ``rpy``
    the IMU filter's attitude at ``t_imu`` (or None); ``init_rpy`` the initial attitude when the
    IMU has none.
    """
    use = np.flatnonzero(gnss.use & (gnss.t >= t_imu[0]))
    if len(use) < 2:
        from aeromap.errors import ConfigError

        raise ConfigError("fewer than two usable GNSS epochs inside the IMU's time span")
    T = 1.0 / opt.predict_rate_hz
    t0 = gnss.t[use[0]]
    t_grid = t0 + T * np.arange(int((t_imu[-1] - t0) / T) + 1)
    ant_ned = frames.geodetic_to_ned(gnss.llh[:, 0], gnss.llh[:, 1], gnss.llh[:, 2], *origin)
    rpy = np.full((len(t_imu), 3), np.nan) if rpy is None else np.asarray(rpy, np.float64)
    i0 = min(int(np.searchsorted(t_imu, t0)), len(t_imu) - 1)
    att0 = rpy[i0] if np.isfinite(rpy[i0]).all() else np.asarray(init_rpy if init_rpy is not None else (0, 0, 0),
                                                                 np.float64)
    Fc, Qc = chain_model(which, T)
    order = len(Fc)
    lever = np.asarray(lever_body, np.float64)
    x = np.zeros((6, order))
    P = np.tile(np.eye(order), (6, 1, 1))
    x[0:3, -1] = att0
    x[3:6, -1] = ant_ned[use[0]] - frames.euler_to_dcm(*att0) @ lever
    P[0:3, -1, -1] = max(opt.euler_var, np.radians(2) ** 2)
    P[3:6, -1, -1] = gnss.var[use[0]]
    m = len(gnss.t)
    x_first = to_layout(which, x[None])[0]
    out_x = np.zeros((len(t_grid), 9))  # pos NED, vel NED, roll pitch yaw
    out_var = np.zeros((len(t_grid), 6))  # pos NED, roll pitch yaw
    ep_innov = np.full((m, 3), np.nan)
    ep_nis = np.full(m, np.nan)
    ep_flag = np.asarray(flags, np.int64).copy()
    g = float(gravity(origin[0], origin[2]))
    _run(t_grid, x, P, Fc, Qc, np.asarray(opt.intensity, np.float64), np.asarray(t_imu, np.float64),
         np.ascontiguousarray(gyro_body, np.float64), np.ascontiguousarray(accel_body, np.float64),
         np.ascontiguousarray(rpy), np.asarray(gnss.t, np.float64), np.ascontiguousarray(ant_ned),
         np.ascontiguousarray(gnss.var, np.float64), np.asarray(gnss.quality, np.float64),
         np.asarray(gnss.use, np.bool_), lever, opt.gyro_var, opt.accel_var, opt.euler_var, g, opt.gate_chi2,
         opt.reset_after_s, new_run_state(), out_x, out_var, ep_innov, ep_nis, ep_flag)
    pos_cov6 = np.zeros((len(t_grid), 6))
    pos_cov6[:, [0, 3, 5]] = out_var[:, :3]
    rpy_out = out_x[:, 6:9].copy()
    rpy_out[:, 2] = frames.wrap_angle(rpy_out[:, 2])
    return {"t": t_grid, "pos_ned": out_x[:, 0:3], "vel_ned": out_x[:, 3:6], "rpy": rpy_out,
            "pos_cov6": pos_cov6, "rpy_sd": np.sqrt(out_var[:, 3:6]), "state_first": x_first,
            "state_last": to_layout(which, x[None])[0],
            "epoch_innov": ep_innov, "epoch_nis": ep_nis, "epoch_flag": ep_flag}


class StreamingKf:
    """kf12 / kf18 step by step (on-board use): :meth:`step` predicts one grid step and
    applies the samples passed to it; :meth:`estimate` reads the state in the layout."""

    def __init__(self, which: str, x0, P0_diag, opt: KfOptions, lever_body, g: float = 9.81):
        self.which, self.L, self.opt = which, LAYOUTS[which], opt
        self.Fc, self.Qc = chain_model(which, 1.0 / opt.predict_rate_hz)
        order = len(self.Fc)
        self.x = np.zeros((6, order))
        self.P = np.zeros((6, order, order))
        for c in range(6):
            group, a = divmod(c, 3)
            for level in range(order):
                idx = (level * 2 + group) * 3 + a
                self.x[c, level] = x0[idx]
                self.P[c, level, level] = P0_diag[idx]
        self.intensity = np.asarray(opt.intensity, np.float64)
        self.lever = np.asarray(lever_body, np.float64)
        self.g = g
        self._run = new_run_state()

    def step(self, imu=None, gnss=None, rpy=None):
        """imu = (gyro, accel) body; gnss = (t, antenna NED, var NED, quality); rpy = IMU attitude."""
        _predict(self.x, self.P, self.Fc, self.Qc, self.intensity)
        att = np.full(3, np.nan) if rpy is None else np.asarray(rpy, np.float64)
        order = len(self.Fc)
        if imu is not None:
            imu_update(self.x, self.P, np.asarray(imu[0], np.float64), np.asarray(imu[1], np.float64), att, order,
                       self.opt.gyro_var, self.opt.accel_var, self.opt.euler_var, self.g)
        if gnss is not None:
            t, ant, var, q = gnss
            return gnss_update(self.x, self.P, np.asarray(ant, np.float64), np.asarray(var, np.float64), self.lever,
                               order, att, float(t), float(q), self.opt.gate_chi2, self.opt.reset_after_s, self._run)
        return None

    def estimate(self) -> dict:
        state = to_layout(self.which, self.x[None])[0]
        return {name: state[s].copy() for name, s in self.L.items()}

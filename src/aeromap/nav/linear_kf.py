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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from aeromap import frames
from aeromap.nav.gating import ACCEPTED, OUTSIDE, RESET, gate_decision, new_run_state
from aeromap.nav.strapdown import gravity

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
    """(F, Q) of kf12 / kf18 for step T (eq. 5.5-5.7)."""
    order = 3 if which == "kf18" else 2
    n = 6 * order
    F = np.eye(n)
    Q = np.zeros((n, n))
    base = chain_noise(order, T)
    from math import factorial

    for axis in range(6):  # 0-2 angular, 3-5 linear
        group, a = divmod(axis, 3)
        # chain indices, highest derivative first: blocks are [deriv-group][angular|linear]
        idx = [(level * 2 + group) * 3 + a for level in range(order)]
        for r in range(order):
            for c in range(r):
                F[idx[r], idx[c]] = T ** (r - c) / factorial(r - c)
        Q[np.ix_(idx, idx)] = base * intensity[axis]
    return F, Q


@njit(cache=True)
def predict(x, P, F, Q):
    x[:] = F @ x
    P[:, :] = F @ P @ F.T + Q


@njit(cache=True)
def update(x, P, nu, H, R):
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    x += K @ nu
    IKH = np.eye(len(x)) - K @ H
    P[:, :] = IKH @ P @ IKH.T + K @ R @ K.T


@njit(cache=True)
def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@njit(cache=True)
def _euler_dcm(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                     [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                     [-sp, sr * cp, cr * cp]])


@njit(cache=True)
def imu_update(x, P, gyro, accel, rpy_meas, i_rate, i_vel, i_euler, i_lacc, gyro_var, accel_var, euler_var, g):
    """Gyro (-> Euler rates), accelerometer (-> NED acceleration, kf18) and Euler angles."""
    have_att = np.isfinite(rpy_meas[0])
    att = rpy_meas if have_att else x[i_euler:i_euler + 3]
    r, p = att[0], att[1]
    W = np.array([[1.0, np.sin(r) * np.tan(p), np.cos(r) * np.tan(p)],
                  [0.0, np.cos(r), -np.sin(r)],
                  [0.0, np.sin(r) / np.cos(p), np.cos(r) / np.cos(p)]])
    rows = 3 + (3 if i_lacc >= 0 else 0) + (3 if have_att else 0)
    n = len(x)
    H = np.zeros((rows, n))
    z = np.zeros(rows)
    R = np.zeros((rows, rows))
    z[:3] = W @ gyro
    wscale = W @ W.T
    for a in range(3):
        H[a, i_rate + a] = 1.0
    R[:3, :3] = wscale * gyro_var
    row = 3
    if i_lacc >= 0:
        a_ned = _euler_dcm(att[0], att[1], att[2]) @ accel
        a_ned[2] += g
        for a in range(3):
            z[row + a] = a_ned[a]
            H[row + a, i_lacc + a] = 1.0
            R[row + a, row + a] = accel_var
        row += 3
    if have_att:
        for a in range(3):
            z[row + a] = rpy_meas[a]
            H[row + a, i_euler + a] = 1.0
            R[row + a, row + a] = euler_var
    nu = z - H @ x
    if have_att:
        nu[row + 2] = _wrap(nu[row + 2])
    update(x, P, nu, H, R)
    x[i_euler + 2] = _wrap(x[i_euler + 2])


@njit(cache=True)
def gnss_update(x, P, ant_ned, var, lever, i_euler, i_pos, rpy_meas, t, quality, gate, reset_after, run):
    """Antenna position -> body origin (measured attitude, else the state's); gated."""
    att = rpy_meas if np.isfinite(rpy_meas[0]) else x[i_euler:i_euler + 3]
    z = ant_ned - _euler_dcm(att[0], att[1], att[2]) @ lever
    n = len(x)
    H = np.zeros((3, n))
    for a in range(3):
        H[a, i_pos + a] = 1.0
    R = np.diag(var)
    nu = z - H @ x
    S = H @ P @ H.T + R
    nis = nu @ np.linalg.solve(S, nu)
    flag = gate_decision(nis, t, quality, gate, reset_after, run)
    if flag == RESET:
        for a in range(3):
            for b in range(n):
                P[i_pos + a, b] = 0.0
                P[b, i_pos + a] = 0.0
            P[i_pos + a, i_pos + a] = nu[a] ** 2 + var[a]
    if flag == ACCEPTED or flag == RESET:
        update(x, P, nu, H, R)
    return nu, nis, flag


@njit(cache=True)
def _run(t_grid, x, P, F, Q, t_imu, gyro, accel, rpy, t_g, ant_g, var_g, qual_g, use_g, lever, idx, gyro_var,
         accel_var, euler_var, g, gate, reset_after, out_x, out_P, ep_innov, ep_nis, ep_flag):
    i_rate, i_vel, i_euler, i_pos, i_lacc = idx[0], idx[1], idx[2], idx[3], idx[4]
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
    run = np.array([np.nan, -1.0, 0.0])
    for k in range(len(t_grid)):
        if k > 0:
            predict(x, P, F, Q)
        tk = t_grid[k]
        last = -1
        while i < n_imu and t_imu[i] <= tk:
            last = i
            i += 1
        if last >= 0:
            imu_update(x, P, gyro[last], accel[last], rpy[last], i_rate, i_vel, i_euler, i_lacc, gyro_var, accel_var,
                       euler_var, g)
        while j < m and t_g[j] <= tk:
            if use_g[j]:
                nu, nis, flag = gnss_update(x, P, ant_g[j], var_g[j], lever, i_euler, i_pos, rpy[max(i - 1, 0)],
                                            t_g[j], qual_g[j], gate, reset_after, run)
                ep_innov[j] = nu
                ep_nis[j] = nis
                ep_flag[j] = flag
            j += 1
        out_x[k] = x
        for a in range(3):
            for b in range(3):
                out_P[k, a, b] = P[i_pos + a, i_pos + b]
                out_P[k, 3 + a, 3 + b] = P[i_euler + a, i_euler + b]
    while j < m:
        if use_g[j]:
            ep_flag[j] = OUTSIDE
        j += 1


def state_index(which: str) -> np.ndarray:
    L = LAYOUTS[which]
    return np.array([L["rate"].start, L["vel"].start, L["euler"].start, L["pos"].start,
                     L["lin_acc"].start if "lin_acc" in L else -1], np.int64)


def run_batch(which: str, t_imu, gyro_body, accel_body, rpy, gnss: dict, lever_body, origin, opt: KfOptions,
              init_rpy=None) -> dict:
    """kf12 / kf18 over a flight's arrays: states on the prediction grid, epoch flags.

    ``gnss`` as for :func:`aeromap.nav.ins.run_batch`; ``rpy`` the IMU filter's attitude at
    ``t_imu`` (or None); ``init_rpy`` the initial attitude when the IMU has none.
    """
    L = LAYOUTS[which]
    n = 18 if which == "kf18" else 12
    use = np.flatnonzero(gnss["use"] & (gnss["t"] >= t_imu[0]))
    if len(use) < 2:
        from aeromap.errors import ConfigError

        raise ConfigError("fewer than two usable GNSS epochs inside the IMU's time span")
    T = 1.0 / opt.predict_rate_hz
    t0 = gnss["t"][use[0]]
    t_grid = t0 + T * np.arange(int((t_imu[-1] - t0) / T) + 1)
    ant_ned = frames.geodetic_to_ned(gnss["llh"][:, 0], gnss["llh"][:, 1], gnss["llh"][:, 2], *origin)
    rpy = np.full((len(t_imu), 3), np.nan) if rpy is None else np.asarray(rpy, np.float64)
    i0 = min(int(np.searchsorted(t_imu, t0)), len(t_imu) - 1)
    att0 = rpy[i0] if np.isfinite(rpy[i0]).all() else np.asarray(init_rpy if init_rpy is not None else (0, 0, 0),
                                                                 np.float64)
    x = np.zeros(n)
    lever = np.asarray(lever_body, np.float64)
    x[L["pos"]] = ant_ned[use[0]] - frames.euler_to_dcm(*att0) @ lever
    x[L["euler"]] = att0
    P = np.eye(n)
    P[L["pos"], L["pos"]] = np.diag(gnss["var_ned"][use[0]])
    P[L["euler"], L["euler"]] = np.eye(3) * max(opt.euler_var, np.radians(2) ** 2)
    F, Q = model(which, T, np.asarray(opt.intensity, np.float64))
    m = len(gnss["t"])
    out_x = np.zeros((len(t_grid), n))
    out_P = np.zeros((len(t_grid), 6, 6))
    ep_innov = np.full((m, 3), np.nan)
    ep_nis = np.full(m, np.nan)
    ep_flag = np.asarray(gnss["flag"], np.int64).copy()
    g = float(gravity(origin[0], origin[2]))
    _run(t_grid, x, P, F, Q, np.asarray(t_imu, np.float64), np.ascontiguousarray(gyro_body, np.float64),
         np.ascontiguousarray(accel_body, np.float64), np.ascontiguousarray(rpy), np.asarray(gnss["t"], np.float64),
         np.ascontiguousarray(ant_ned), np.ascontiguousarray(gnss["var_ned"], np.float64),
         np.asarray(gnss["quality"], np.float64), np.asarray(gnss["use"], np.bool_), lever, state_index(which),
         opt.gyro_var, opt.accel_var, opt.euler_var, g, opt.gate_chi2, opt.reset_after_s, out_x, out_P,
         ep_innov, ep_nis, ep_flag)
    up = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    pos_cov6 = np.stack([out_P[:, a, b] for a, b in up], 1)
    rpy_sd = np.sqrt(np.stack([out_P[:, 3 + a, 3 + a] for a in range(3)], 1))
    return {"t": t_grid, "pos_ned": out_x[:, L["pos"]], "vel_ned": out_x[:, L["vel"]],
            "rpy": np.column_stack([out_x[:, L["euler"]][:, :2], frames.wrap_angle(out_x[:, L["euler"].stop - 1])]),
            "pos_cov6": pos_cov6, "rpy_sd": rpy_sd, "state": out_x,
            "epoch_innov": ep_innov, "epoch_nis": ep_nis, "epoch_flag": ep_flag}


class StreamingKf:
    """kf12 / kf18 step by step (on-board use): :meth:`step` predicts one grid step and
    applies the samples passed to it; :meth:`estimate` reads the state."""

    def __init__(self, which: str, x0, P0, opt: KfOptions, lever_body, g: float = 9.81):
        self.which, self.L, self.opt = which, LAYOUTS[which], opt
        self.x, self.P = np.asarray(x0, np.float64).copy(), np.asarray(P0, np.float64).copy()
        self.F, self.Q = model(which, 1.0 / opt.predict_rate_hz, np.asarray(opt.intensity, np.float64))
        self.idx = state_index(which)
        self.lever = np.asarray(lever_body, np.float64)
        self.g = g
        self._run = new_run_state()

    def step(self, imu=None, gnss=None, rpy=None):
        """imu = (gyro, accel) body; gnss = (t, antenna NED, var NED, quality); rpy = IMU attitude."""
        predict(self.x, self.P, self.F, self.Q)
        att = np.full(3, np.nan) if rpy is None else np.asarray(rpy, np.float64)
        if imu is not None:
            imu_update(self.x, self.P, np.asarray(imu[0], np.float64), np.asarray(imu[1], np.float64), att,
                       self.idx[0], self.idx[1], self.idx[2], self.idx[4], self.opt.gyro_var, self.opt.accel_var,
                       self.opt.euler_var, self.g)
        if gnss is not None:
            t, ant, var, q = gnss
            return gnss_update(self.x, self.P, np.asarray(ant, np.float64), np.asarray(var, np.float64), self.lever,
                               self.idx[2], self.idx[3], att, float(t), float(q), self.opt.gate_chi2,
                               self.opt.reset_after_s, self._run)
        return None

    def estimate(self) -> dict:
        return {name: self.x[s].copy() for name, s in self.L.items()}

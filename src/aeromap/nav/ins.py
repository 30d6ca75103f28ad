"""Error-state GNSS/INS extended Kalman filter with a Rauch-Tung-Striebel smoother.

Nominal state (strapdown, :mod:`aeromap.nav.strapdown`): position of the IMU (lat, lon, h),
velocity NED, attitude C_body_to_ned, gyro and accelerometer biases. Error state, 15
elements, laid out once in :data:`LAYOUT`: position error NED (m), velocity error NED
(m/s), attitude error φ (rad, navigation frame: C_true = (I − [φ×]) C_est), gyro bias
error (rad/s), accelerometer bias error (m/s²). Every error is true minus estimate.

The mechanization runs at the IMU rate. The covariance is propagated at *nodes*: every
GNSS epoch, and at least every ``node_interval_s`` (with the transition Φ = I + FΔ + (FΔ)²/2
built from the mean specific force over the interval), which keeps the cost per IMU
sample to the mechanization alone. Measurement updates happen at nodes: GNSS antenna
position (lever arm and the time between the epoch and the IMU sample accounted for),
GNSS velocity (when the solution has it, after an accepted position), zero-velocity and
zero-angular-rate updates while stationary (option), the non-holonomic
constraint of a wheeled vehicle (option), attitude (roll/pitch, or all three angles) from
the IMU's own filter when it has one (decimated to ``attitude_rate_hz``).

Robustness (thesis 7.3): each GNSS epoch is tested with the chi-square gate on its
normalized innovation squared (NIS); a rejected epoch is flagged ``outlier``, or ``jump``
when its run of rejections began where the solution quality changed (the fixed/float
switches of 7.3); after ``reset_after_s`` of consecutive rejections the position
covariance is reset from the innovation and the epoch accepted (flag ``reset``), so a
persistent jump is followed instead of being rejected forever.

The smoother: the forward pass stores per node the prior and posterior covariances and
the smoother gain C_k = P⁺_k Φᵀ (P⁻_{k+1})⁻¹ (float32), plus the correction it applied;
the backward pass gives the smoothed error at each node relative to the forward nominal,
which is interpolated linearly between nodes onto every IMU sample (nodes are at most
``node_interval_s`` apart, so this interpolation is exact to second order).

The same compiled step functions serve the batch API (:func:`run_batch`, arrays in,
arrays out) and the streaming API (:class:`StreamingIns`: push samples, ask for the
estimate now; forward only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from aeromap.nav.gating import (ACCEPTED, FLAG_NAMES, JUMP, OUTLIER, OUTSIDE, RESET, UNUSABLE,  # noqa: F401
                                WITHHELD, gate_decision, new_run_state)
from aeromap.nav.strapdown import (apply_position_correction, euler_dcm, gravity, mechanize, orthonormalize, radii,
                                   rates, rodrigues, skew)

POS, VEL, ATT, BG, BA = 0, 3, 6, 9, 12
N_ERR = 15
LAYOUT = {"pos_ned": slice(POS, POS + 3), "vel_ned": slice(VEL, VEL + 3), "att_ned": slice(ATT, ATT + 3),
          "gyro_bias": slice(BG, BG + 3), "accel_bias": slice(BA, BA + 3)}



@dataclass
class InsOptions:
    """Noise (densities), initial uncertainty, robustness and aiding switches. SI units."""

    gyro_arw: float = 4.2e-4  # rad/s/√Hz (angle random walk)
    accel_vrw: float = 4.2e-4  # m/s²/√Hz (velocity random walk)
    gyro_bias_walk: float = 1e-5  # rad/s/√s
    accel_bias_walk: float = 1e-4  # m/s²/√s
    gyro_bias_sd0: float = 1e-3  # rad/s
    accel_bias_sd0: float = 0.05  # m/s²
    pos_sd0: float = 0.5  # m
    vel_sd0: float = 0.3  # m/s
    tilt_sd0: float = np.radians(2.0)
    yaw_sd0: float = np.radians(5.0)
    node_interval_s: float = 0.05
    gate_chi2: float = 17.73  # chi-square, 3 dof, p = 0.9995
    reset_after_s: float = 1.0
    quality_sd_factor: dict = field(default_factory=lambda: {1: 1.0, 2: 1.5, 3: 2.0, 4: 2.0, 5: 3.0, 6: 1.0})
    min_gnss_sd_m: float = 0.005
    not_fixed_correlation_s: float = 5.0  # float/DGNSS/single errors: correlation time for the update weight
    zupt: bool = False
    zupt_vel_sd: float = 0.02  # m/s
    zaru_rate_sd: float = 2e-4  # rad/s of the interval's mean rate
    nhc: bool = False  # wheeled vehicle: no lateral or vertical body velocity
    nhc_vel_sd: float = 0.1  # m/s
    nhc_lever_sd_m: float = 2.0  # how far the wheels' reference point may be from the IMU
    nhc_rate_hz: float = 10.0  # the constraint's errors (slip, lever arm) are correlated: apply it sparingly
    gnss_velocity: bool = True  # use the solution's velocities (with their sd) when it has them
    attitude: str = "full"  # updates from the IMU's own filter: off | tilt (roll, pitch) | full
    attitude_rate_hz: float = 50.0
    attitude_sd_factor: float = 1.0  # inflation of the IMU filter's reported sd


# --------------------------------------------------------------------------- compiled steps


@njit(cache=True)
def transition(C, f_ned, pos, vel, dt, qc):
    """(Φ, Q_d) of the error state over dt; qc = (ARW², VRW², gyro walk², accel walk²)."""
    F = np.zeros((N_ERR, N_ERR))
    w_ie, w_en = rates(pos[0], pos[2], vel)
    for a in range(3):
        F[POS + a, VEL + a] = 1.0
    F[VEL:VEL + 3, VEL:VEL + 3] = -skew(2.0 * w_ie + w_en)
    F[VEL:VEL + 3, ATT:ATT + 3] = skew(f_ned)
    F[VEL:VEL + 3, BA:BA + 3] = -C
    rn, re = radii(pos[0])
    F[VEL + 2, POS + 2] = 2.0 * gravity(pos[0], pos[2]) / np.sqrt(rn * re)
    F[ATT:ATT + 3, ATT:ATT + 3] = -skew(w_ie + w_en)
    F[ATT:ATT + 3, BG:BG + 3] = C
    Fd = F * dt
    Phi = np.eye(N_ERR) + Fd + 0.5 * Fd @ Fd
    Qc = np.zeros((N_ERR, N_ERR))
    for a in range(3):
        Qc[VEL + a, VEL + a] = qc[1]
        Qc[ATT + a, ATT + a] = qc[0]
        Qc[BG + a, BG + a] = qc[2]
        Qc[BA + a, BA + a] = qc[3]
    Qd = 0.5 * (Phi @ Qc @ Phi.T + Qc) * dt
    return Phi, Qd


@njit(cache=True)
def kf_update(P, dx, nu, H, R):
    """Sequential-safe update in place (Joseph form); nu is the innovation net of dx."""
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    dx += K @ nu
    IKH = np.eye(N_ERR) - K @ H
    P[:, :] = IKH @ P @ IKH.T + K @ R @ K.T


@njit(cache=True)
def ned_offset(pos_to, pos_from):
    """NED vector (m) from geodetic ``pos_from`` to ``pos_to`` (small separations)."""
    rn, re = radii(pos_from[0])
    return np.array([(pos_to[0] - pos_from[0]) * (rn + pos_from[2]),
                     (pos_to[1] - pos_from[1]) * (re + pos_from[2]) * np.cos(pos_from[0]),
                     -(pos_to[2] - pos_from[2])])


@njit(cache=True)
def gnss_epoch(P, dx, pos, vel, C, z_llh, var, var_update, dtau, lever, quality, t, gate, reset_after, run):
    """Gate and apply one GNSS antenna position; returns (innovation NED, NIS, flag).

    The gate uses the epoch's own variance ``var``; the update weighs it with ``var_update``
    (larger for float/DGNSS/single epochs, whose errors are correlated over seconds: a
    time-correlated error does not average out over many epochs).

    ``dtau`` = t_imu − t_epoch (s); ``run`` holds the rejection state between epochs:
    [run start time or NaN, last accepted quality, run began at a quality switch].
    """
    lever_ned = C @ lever
    predicted = lever_ned - vel * dtau
    H = np.zeros((3, N_ERR))
    for a in range(3):
        H[a, POS + a] = 1.0
        H[a, VEL + a] = -dtau
    H[:, ATT:ATT + 3] = skew(lever_ned)
    innov = ned_offset(z_llh, pos) - predicted
    nu = innov - H @ dx
    R = np.diag(var)
    S = H @ P @ H.T + R
    nis = nu @ np.linalg.solve(S, nu)
    flag = gate_decision(nis, t, quality, gate, reset_after, run)
    if flag == RESET:
        for a in range(3):
            for b in range(N_ERR):
                P[POS + a, b] = 0.0
                P[b, POS + a] = 0.0
            P[POS + a, POS + a] = nu[a] ** 2 + var[a]
    if flag == ACCEPTED or flag == RESET:
        kf_update(P, dx, nu, H, np.diag(var_update))
    return innov, nis, flag


@njit(cache=True)
def gnss_velocity(P, dx, vel, C, omega_body, z_vel, var, lever, gate):
    """GNSS velocity of the antenna (NED, m/s), gated; returns (NIS, accepted)."""
    lever_vel = C @ np.cross(omega_body, lever)
    H = np.zeros((3, N_ERR))
    for a in range(3):
        H[a, VEL + a] = 1.0
    H[:, ATT:ATT + 3] = skew(lever_vel)
    nu = z_vel - (vel + lever_vel) - H @ dx
    R = np.diag(var)
    S = H @ P @ H.T + R
    nis = nu @ np.linalg.solve(S, nu)
    if nis <= gate:
        kf_update(P, dx, nu, H, R)
        return nis, True
    return nis, False


@njit(cache=True)
def stationary_update(P, dx, pos, vel, C, bg, gyro_mean, vel_var, rate_var):
    """Zero velocity (NED) and zero angular rate (gyro bias observed) updates."""
    H = np.zeros((6, N_ERR))
    for a in range(3):
        H[a, VEL + a] = 1.0
        H[3 + a, BG + a] = 1.0
    w_ie, _ = rates(pos[0], pos[2], vel)
    z = np.empty(6)
    z[:3] = -vel
    z[3:] = gyro_mean - bg - C.T @ w_ie
    R = np.zeros((6, 6))
    for a in range(3):
        R[a, a] = vel_var
        R[3 + a, 3 + a] = rate_var
    kf_update(P, dx, z - H @ dx, H, R)


@njit(cache=True)
def nhc_update(P, dx, vel, C, var, omega_body, lever_sd):
    """Non-holonomic constraint: body-frame lateral and vertical velocity are zero.

    The constraint holds at the wheels, not at the IMU: turning at rate ω adds ω × (unknown
    offset) to the IMU's lateral and vertical velocity, so the variance grows by (ω·lever_sd)².
    """
    Ct = C.T
    v_body = Ct @ vel
    Hv = Ct
    Ha = -Ct @ skew(vel)
    H = np.zeros((2, N_ERR))
    for r in range(2):
        H[r, VEL:VEL + 3] = Hv[r + 1]
        H[r, ATT:ATT + 3] = Ha[r + 1]
    z = -v_body[1:3]
    R = np.zeros((2, 2))
    R[0, 0] = var + (omega_body[2] * lever_sd) ** 2
    R[1, 1] = var + (omega_body[1] * lever_sd) ** 2
    kf_update(P, dx, z - H @ dx, H, R)


@njit(cache=True)
def attitude_update(P, dx, C, rpy, var, rows):
    """Attitude measured by the IMU's own filter: roll and pitch (rows = 2: the horizontal
    part of φ, measured yaw ignored) or all three angles (rows = 3)."""
    yaw = rpy[2] if rows == 3 else np.arctan2(C[1, 0], C[0, 0])
    M = euler_dcm(rpy[0], rpy[1], yaw) @ C.T
    phi = -0.5 * np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    H = np.zeros((rows, N_ERR))
    for r in range(rows):
        H[r, ATT + r] = 1.0
    kf_update(P, dx, phi[:rows] - H @ dx, H, np.eye(rows) * var)


@njit(cache=True)
def apply_correction(pos, vel, C, bg, ba, dx):
    apply_position_correction(pos, dx[POS:POS + 3])
    vel += dx[VEL:VEL + 3]
    C[:, :] = rodrigues(-dx[ATT:ATT + 3]) @ C
    bg += dx[BG:BG + 3]
    ba += dx[BA:BA + 3]


# --------------------------------------------------------------------------- batch forward pass


@njit(cache=True)
def _forward(t, gyro, acc, i0, pos, vel, C, bg, ba, P, qc, node_dt,
             t_g, llh_g, var_g, varu_g, qual_g, use_g, vel_g, vvar_g, lever, gate, reset_after,
             stationary, zupt_var, zaru_var, nhc_on, nhc_var, att_rpy, att_var, att_every, att_rows,
             out_llh, out_vel, out_C, out_node,
             node_t, node_i, node_dx, node_Pm, node_Pp, node_gain, node_bias,
             ep_innov, ep_nis, ep_flag, ep_imu, ep_vnis, ep_vok, nhc_every, nhc_lever_sd):
    n = len(t)
    m = len(t_g)
    run = np.array([np.nan, -1.0, 0.0])
    j = 0
    while j < m and t_g[j] < t[i0]:
        ep_flag[j] = OUTSIDE if use_g[j] else ep_flag[j]
        j += 1
    k = 0
    node_t[0] = t[i0]
    node_i[0] = i0
    node_Pm[0] = P
    node_Pp[0] = P
    node_bias[0, :3] = bg
    node_bias[0, 3:] = ba
    prev_Pp = P.copy()
    out_llh[i0] = pos
    out_vel[i0] = vel
    out_C[i0] = C
    out_node[i0] = 0
    fn_sum = np.zeros(3)
    w_sum = np.zeros(3)
    dt_sum = 0.0
    n_sum = 0
    next_nhc = t[i0]
    for i in range(i0 + 1, n):
        dt = t[i] - t[i - 1]
        f_ned = mechanize(pos, vel, C, gyro[i - 1], gyro[i], acc[i - 1], acc[i], bg, ba, dt)
        if i % 256 == 0:
            orthonormalize(C)
        for a in range(3):
            fn_sum[a] += f_ned[a] * dt
            w_sum[a] += gyro[i, a]
            out_llh[i, a] = pos[a]
            out_vel[i, a] = vel[a]
            for b in range(3):
                out_C[i, a, b] = C[a, b]
        n_sum += 1
        dt_sum += dt
        gnss_due = j < m and t_g[j] <= t[i]
        att_due = att_every > 0 and i % att_every == 0 and np.isfinite(att_rpy[i, 0])
        if not (gnss_due or att_due or dt_sum >= node_dt or i == n - 1):
            out_node[i] = k
            continue
        Phi, Qd = transition(C, fn_sum / dt_sum, pos, vel, dt_sum, qc)
        P[:, :] = Phi @ P @ Phi.T + Qd
        k += 1
        node_t[k] = t[i]
        node_i[k] = i
        node_Pm[k] = P
        node_gain[k - 1] = np.linalg.solve(P, Phi @ prev_Pp).T
        dx = np.zeros(N_ERR)
        while j < m and t_g[j] <= t[i]:
            if use_g[j]:
                innov, nis, flag = gnss_epoch(P, dx, pos, vel, C, llh_g[j], var_g[j], varu_g[j], t[i] - t_g[j], lever,
                                              qual_g[j], t_g[j], gate, reset_after, run)
                ep_innov[j] = innov
                ep_nis[j] = nis
                ep_flag[j] = flag
                ep_imu[j] = i
                if flag == ACCEPTED and np.isfinite(vel_g[j, 0]):
                    vnis, vok = gnss_velocity(P, dx, vel, C, gyro[i] - bg, vel_g[j], vvar_g[j], lever, gate)
                    ep_vnis[j] = vnis
                    ep_vok[j] = vok
            j += 1
        if stationary[i]:
            stationary_update(P, dx, pos, vel, C, bg, w_sum / n_sum, zupt_var, zaru_var)
        elif nhc_on and t[i] >= next_nhc:
            nhc_update(P, dx, vel, C, nhc_var, w_sum / n_sum - bg, nhc_lever_sd)
            next_nhc = t[i] + nhc_every
        if att_due:
            attitude_update(P, dx, C, att_rpy[i], att_var, att_rows)
        P[:, :] = 0.5 * (P + P.T)
        node_Pp[k] = P
        node_dx[k] = dx
        prev_Pp[:, :] = P
        apply_correction(pos, vel, C, bg, ba, dx)
        node_bias[k, :3] = bg
        node_bias[k, 3:] = ba
        out_node[i] = k
        fn_sum[:] = 0.0
        w_sum[:] = 0.0
        dt_sum = 0.0
        n_sum = 0
    while j < m:
        if use_g[j]:
            ep_flag[j] = OUTSIDE
        j += 1
    return k + 1


@njit(cache=True)
def _backward(node_dx, node_Pm, node_Pp, node_gain, n_nodes, ds):
    """RTS over nodes: ds[k] = smoothed error relative to the prior nominal at node k;
    node_Pp is overwritten with the smoothed covariance."""
    ds[n_nodes - 1] = node_dx[n_nodes - 1]
    for k in range(n_nodes - 2, -1, -1):
        G = node_gain[k].astype(np.float64)
        ds[k] = node_dx[k] + G @ ds[k + 1]
        Ps_next = node_Pp[k + 1].astype(np.float64)
        Pm_next = node_Pm[k + 1].astype(np.float64)
        node_Pp[k] = node_Pp[k].astype(np.float64) + G @ (Ps_next - Pm_next) @ G.T


@njit(cache=True)
def _outputs(t, i0, out_llh, out_vel, out_C, out_node, node_t, node_i, node_dx, node_Pm, node_Pp, ds,
             n_nodes, smoothed, cov_out):
    """Apply the smoothed (or forward) corrections per sample; covariance columns per sample:
    pos 3x3 upper (nn, ne, nd, ee, ed, dd) and attitude φ 3x3 upper, interpolated between nodes."""
    n = len(t)
    iu = np.array([0, 0, 0, 1, 1, 2])
    ju = np.array([0, 1, 2, 1, 2, 2])
    for i in range(i0, n):
        k = out_node[i]
        at_node = node_i[k] == i
        if smoothed:
            if at_node:
                corr = ds[k].copy()
                w = 0.0
            elif k + 1 < n_nodes:
                w = (t[i] - node_t[k]) / (node_t[k + 1] - node_t[k])
                corr = (1.0 - w) * (ds[k] - node_dx[k]) + w * ds[k + 1]
            else:
                w = 0.0
                corr = ds[k] - node_dx[k]
        else:
            corr = node_dx[k].copy() if at_node else np.zeros(N_ERR)
            w = 0.0 if (at_node or k + 1 >= n_nodes) else (t[i] - node_t[k]) / (node_t[k + 1] - node_t[k])
        pos = out_llh[i].copy()
        apply_position_correction(pos, corr[POS:POS + 3])
        out_llh[i] = pos
        out_vel[i] += corr[VEL:VEL + 3]
        out_C[i] = rodrigues(-corr[ATT:ATT + 3]) @ out_C[i]
        for c in range(6):
            a, b = iu[c], ju[c]
            lo = node_Pp[k, POS + a, POS + b]
            lo_att = node_Pp[k, ATT + a, ATT + b]
            if k + 1 < n_nodes and not at_node:
                hi = node_Pp[k + 1, POS + a, POS + b] if smoothed else node_Pm[k + 1, POS + a, POS + b]
                hi_att = node_Pp[k + 1, ATT + a, ATT + b] if smoothed else node_Pm[k + 1, ATT + a, ATT + b]
            else:
                hi, hi_att = lo, lo_att
            cov_out[i, c] = (1.0 - w) * lo + w * hi
            cov_out[i, 6 + c] = (1.0 - w) * lo_att + w * hi_att


# --------------------------------------------------------------------------- batch API


@dataclass
class InsInit:
    """Initial nominal state at IMU sample ``i0`` and its covariance."""

    i0: int
    llh: np.ndarray
    vel_ned: np.ndarray
    C_body_to_ned: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    P: np.ndarray
    how: dict


@dataclass
class InsResult:
    """Per IMU sample from ``i0``: position of the IMU (lat, lon rad, h m), velocity NED,
    C_body_to_ned, covariance columns (see :func:`_outputs`); per GNSS epoch: innovation,
    NIS, flag, IMU index; per node: time, biases."""

    t: np.ndarray
    llh: np.ndarray
    vel_ned: np.ndarray
    C_body_to_ned: np.ndarray
    cov: np.ndarray
    epoch_innov: np.ndarray
    epoch_nis: np.ndarray
    epoch_flag: np.ndarray
    epoch_vel_nis: np.ndarray
    epoch_vel_accepted: np.ndarray
    node_t: np.ndarray
    node_bias: np.ndarray
    smoothed: bool


def initial_covariance(opt: InsOptions) -> np.ndarray:
    sd = np.concatenate([np.full(3, opt.pos_sd0), np.full(3, opt.vel_sd0),
                         [opt.tilt_sd0, opt.tilt_sd0, opt.yaw_sd0],
                         np.full(3, opt.gyro_bias_sd0), np.full(3, opt.accel_bias_sd0)])
    return np.diag(sd ** 2)


def run_batch(t, gyro_body, accel_body, gnss: dict, init: InsInit, opt: InsOptions, *, lever_gnss_body,
              stationary=None, attitude_rpy=None, attitude_sd=None, smooth: bool = True) -> InsResult:
    """Forward filter (and RTS smoother) over arrays.

    ``gnss``: ``t``, ``llh`` (n, 3: lat, lon rad, h m of the antenna), ``var_ned`` (n, 3 m²,
    already inflated), ``quality`` (n,), ``use`` (bool n: False = withheld/unusable, with
    ``flag`` pre-set). ``lever_gnss_body``: antenna minus IMU position, body frame (m).
    """
    t = np.ascontiguousarray(t, np.float64)
    n = len(t)
    m = len(gnss["t"])
    i0 = init.i0
    span = t[-1] - t[i0]
    max_nodes = int(span / opt.node_interval_s) + m + 2 + (int(span * opt.attitude_rate_hz) + 1)
    pos, vel, C = init.llh.astype(np.float64).copy(), init.vel_ned.astype(np.float64).copy(), init.C_body_to_ned.copy()
    bg, ba, P = init.gyro_bias.astype(np.float64).copy(), init.accel_bias.astype(np.float64).copy(), init.P.copy()
    rate = 1.0 / np.median(np.diff(t[i0:i0 + 1000]))
    qc = np.array([opt.gyro_arw ** 2, opt.accel_vrw ** 2, opt.gyro_bias_walk ** 2, opt.accel_bias_walk ** 2])
    if stationary is None or not opt.zupt:
        stationary = np.zeros(n, bool)
    if opt.attitude not in ("off", "tilt", "full"):
        raise ValueError(f"attitude updates {opt.attitude!r}: off, tilt or full")
    use_att = opt.attitude != "off" and opt.attitude_rate_hz > 0 and attitude_rpy is not None
    att_every = max(1, int(round(rate / opt.attitude_rate_hz))) if use_att else 0
    if attitude_rpy is None:
        attitude_rpy = np.full((1, 3), np.nan)
    att_var = float((attitude_sd if attitude_sd is not None else np.radians(0.5)) * opt.attitude_sd_factor) ** 2
    out_llh = np.zeros((n, 3))
    out_vel = np.zeros((n, 3))
    out_C = np.zeros((n, 3, 3))
    out_node = np.zeros(n, np.int64)
    node_t = np.zeros(max_nodes)
    node_i = np.zeros(max_nodes, np.int64)
    node_dx = np.zeros((max_nodes, N_ERR))
    node_Pm = np.zeros((max_nodes, N_ERR, N_ERR), np.float32)
    node_Pp = np.zeros((max_nodes, N_ERR, N_ERR), np.float32)
    node_gain = np.zeros((max_nodes, N_ERR, N_ERR), np.float32)
    node_bias = np.zeros((max_nodes, 6))
    ep_innov = np.full((m, 3), np.nan)
    ep_nis = np.full(m, np.nan)
    ep_flag = np.asarray(gnss.get("flag", np.zeros(m)), np.int64).copy()
    ep_imu = np.full(m, -1, np.int64)
    ep_vnis = np.full(m, np.nan)
    ep_vok = np.zeros(m, np.bool_)
    vel_g = np.asarray(gnss.get("vel_ned", np.full((m, 3), np.nan)), np.float64)
    if not opt.gnss_velocity:
        vel_g = np.full((m, 3), np.nan)
    vvar_g = np.asarray(gnss.get("vel_var_ned", np.full((m, 3), 0.01)), np.float64)
    n_nodes = _forward(t, np.ascontiguousarray(gyro_body, np.float64), np.ascontiguousarray(accel_body, np.float64),
                       i0, pos, vel, C, bg, ba, P, qc, opt.node_interval_s,
                       np.ascontiguousarray(gnss["t"], np.float64), np.ascontiguousarray(gnss["llh"], np.float64),
                       np.ascontiguousarray(gnss["var_ned"], np.float64),
                       np.ascontiguousarray(gnss.get("var_update_ned", gnss["var_ned"]), np.float64),
                       np.asarray(gnss["quality"], np.float64),
                       np.asarray(gnss["use"], np.bool_), np.ascontiguousarray(vel_g), np.ascontiguousarray(vvar_g),
                       np.asarray(lever_gnss_body, np.float64), opt.gate_chi2,
                       opt.reset_after_s, np.asarray(stationary, np.bool_), opt.zupt_vel_sd ** 2, opt.zaru_rate_sd ** 2,
                       opt.nhc, opt.nhc_vel_sd ** 2, np.ascontiguousarray(attitude_rpy, np.float64), att_var, att_every,
                       3 if opt.attitude == "full" else 2,
                       out_llh, out_vel, out_C, out_node, node_t, node_i, node_dx, node_Pm, node_Pp, node_gain,
                       node_bias, ep_innov, ep_nis, ep_flag, ep_imu, ep_vnis, ep_vok, 1.0 / opt.nhc_rate_hz,
                       opt.nhc_lever_sd_m)
    ds = np.zeros((n_nodes, N_ERR))
    if smooth:
        _backward(node_dx, node_Pm, node_Pp, node_gain, n_nodes, ds)
    cov = np.zeros((n, 12))
    _outputs(t, i0, out_llh, out_vel, out_C, out_node, node_t, node_i, node_dx, node_Pm, node_Pp, ds, n_nodes,
             smooth, cov)
    sl = slice(i0, n)
    return InsResult(t[sl], out_llh[sl], out_vel[sl], out_C[sl], cov[sl], ep_innov, ep_nis, ep_flag,
                     ep_vnis, ep_vok, node_t[:n_nodes], node_bias[:n_nodes], smooth)


# --------------------------------------------------------------------------- streaming API


class StreamingIns:
    """The forward filter sample by sample (on-board, real-time use): push IMU samples and
    GNSS epochs in time order, read :meth:`estimate` whenever needed."""

    def __init__(self, init: InsInit, t0: float, gyro0, accel0, opt: InsOptions, lever_gnss_body):
        self.opt = opt
        self.pos, self.vel = init.llh.astype(np.float64).copy(), init.vel_ned.astype(np.float64).copy()
        self.C = init.C_body_to_ned.astype(np.float64).copy()
        self.bg, self.ba = init.gyro_bias.astype(np.float64).copy(), init.accel_bias.astype(np.float64).copy()
        self.P = init.P.copy()
        self.t, self.gyro, self.accel = t0, np.asarray(gyro0, np.float64), np.asarray(accel0, np.float64)
        self.lever = np.asarray(lever_gnss_body, np.float64)
        self.qc = np.array([opt.gyro_arw ** 2, opt.accel_vrw ** 2, opt.gyro_bias_walk ** 2, opt.accel_bias_walk ** 2])
        self._fn = np.zeros(3)
        self._dt = 0.0
        self._run = new_run_state()
        self.samples = 0
        self.float_factor = 1.0

    def push_imu(self, t: float, gyro, accel) -> None:
        gyro, accel = np.asarray(gyro, np.float64), np.asarray(accel, np.float64)
        dt = t - self.t
        f_ned = mechanize(self.pos, self.vel, self.C, self.gyro, gyro, self.accel, accel, self.bg, self.ba, dt)
        self._fn += f_ned * dt
        self._dt += dt
        self.t, self.gyro, self.accel = t, gyro, accel
        self.samples += 1
        if self.samples % 256 == 0:
            orthonormalize(self.C)
        if self._dt >= self.opt.node_interval_s:
            self._propagate()

    def _propagate(self) -> None:
        if self._dt > 0:
            Phi, Qd = transition(self.C, self._fn / self._dt, self.pos, self.vel, self._dt, self.qc)
            self.P[:, :] = Phi @ self.P @ Phi.T + Qd
        self._fn[:] = 0.0
        self._dt = 0.0

    def push_gnss(self, t: float, llh, var_ned, quality: int = 1) -> tuple[np.ndarray, float, int]:
        """One antenna position (lat, lon rad, h m) with its variances (m²); returns (innovation, NIS, flag)."""
        self._propagate()
        dx = np.zeros(N_ERR)
        var = np.asarray(var_ned, np.float64)
        innov, nis, flag = gnss_epoch(self.P, dx, self.pos, self.vel, self.C, np.asarray(llh, np.float64),
                                      var, var * (1.0 if quality == 1 else self.float_factor), self.t - t, self.lever, float(quality), t,
                                      self.opt.gate_chi2, self.opt.reset_after_s, self._run)
        apply_correction(self.pos, self.vel, self.C, self.bg, self.ba, dx)
        return innov, float(nis), int(flag)

    def estimate(self) -> dict:
        return {"t_gps": self.t, "llh": self.pos.copy(), "vel_ned": self.vel.copy(), "C_body_to_ned": self.C.copy(),
                "gyro_bias": self.bg.copy(), "accel_bias": self.ba.copy(),
                "pos_sd_ned": np.sqrt(np.diag(self.P)[POS:POS + 3])}

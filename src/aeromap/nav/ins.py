"""Error-state GNSS/INS extended Kalman filter with a Rauch-Tung-Striebel smoother.

Nominal state (strapdown, :mod:`aeromap.nav.strapdown`): position of the IMU (lat, lon, h),
velocity NED, attitude C_body_to_ned, gyro and accelerometer biases, and the time offset
τ between the IMU's clock and the GNSS solution's (GNSS time of an IMU sample = t_imu + τ)
with its drift ρ = dτ/dt (a clock mapped onto GPS time at a slightly wrong rate), and the
GNSS position's time-correlated error b. Error state: :mod:`aeromap.nav.states` (20
elements, declared once there).

GNSS error model (:mod:`aeromap.nav.gnss_errors` finds it from the data): a GNSS position
is the antenna's plus b plus white noise of variance ``GnssArrays.var``. b is a first-order
Gauss-Markov process per NED axis with the epoch's stationary variance ``err_var`` and
correlation time ``err_time``: from one node to the next it decays by a = e^(−Δt/T) and
gains the variance err_var·(1 − a²). Where the solution's quality changes (a float solution
fixes, a receiver loses its corrections) the new solution's error is independent of the
old: a = 0, b restarts from its stationary variance. Between epochs, and across withheld
ones, the last regime goes on. An epoch with ``err_var`` 0 has no correlated part (b is held
at zero); such epochs may carry a larger ``var_update`` than ``var`` (the older stand-in for
correlated errors: down-weighting, used where no model was found).

The mechanization runs at the IMU rate. The covariance is propagated at *nodes*: every
GNSS epoch, and at least every ``node_dt`` (with the transition Φ = I + FΔ + (FΔ)²/2 built
from the mean specific force over the interval), which keeps the cost per IMU sample to
the mechanization alone. A step across a gap in the IMU's samples adds the noise of the
samples it lacks (:func:`add_unsampled_noise`): the white-noise densities assume a sample
every interval, so a 2-s logging gap would otherwise be integrated as if known to decimetres. Measurement updates happen at nodes: GNSS antenna position and
velocity, both at the epoch's instant on the IMU clock (t_epoch − τ; the lever arm, the
time between that instant and the node, and τ's own error are modelled: ∂/∂τ of a
position is −v, of a velocity −a), zero-velocity and zero-angular-rate updates while
stationary, the non-holonomic constraint of a wheeled vehicle, and attitude (roll/pitch,
or all three angles) from the IMU's own filter.

Robustness (thesis 7.3): each GNSS epoch is tested with the chi-square gate on its
normalized innovation squared (NIS); a rejected epoch is flagged ``outlier``, or ``jump``
when its run of rejections began where the solution quality changed; after
``reset_after`` s of consecutive rejections the epoch is accepted with the jump seen added to
the position's variance (flag ``reset``), so a persistent jump is followed; GNSS velocities
have the same gate and reset. A reset is a modelled jump: the variance added is part of the
prior the smoother sees, which therefore does not drag the trajectory before it along. The
forward pass also sums a robust
log-likelihood of the GNSS innovations (each NIS capped at the gate), which the
alignment's bank of heading hypotheses compares. Zero-velocity/zero-rate and non-holonomic
pseudo-measurements are gated too (at the GNSS gate's probability).

Memory: the forward pass runs in calls of bounded size (:class:`ForwardPass`); each
node's three matrices (prior and posterior covariance, the smoother's gain into the node,
computed in float64; stored float32)
go to a :class:`NodeStore` (in memory here, on disk from the pipeline), and only the
node's nominal state, correction and covariance blocks stay in RAM. The backward pass
(:func:`smooth`) reads the stores from the end, giving the smoothed error at each node
relative to the forward nominal; :func:`sample_chunks` re-runs the (deterministic)
mechanization from each node's stored posterior and applies the smoothed corrections,
interpolated linearly between nodes (at most ``node_dt`` apart), to every IMU sample, a
chunk at a time: nothing per sample is ever held for the whole flight.

The same compiled steps serve the batch API and the streaming API (:class:`StreamingIns`:
push samples, ask for the estimate now; forward only).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from aeromap.nav.gating import (ACCEPTED, FLAG_NAMES, JUMP, OUTLIER, OUTSIDE, RESET, UNUSABLE,  # noqa: F401
                                WITHHELD, gate_decision, new_run_state)
from aeromap.nav.states import (ACC_BIAS, ATT, CARRY_DT, CARRY_ERR_QUALITY, CARRY_ERR_TIME, CARRY_ERR_VAR,
                                CARRY_F_SUM, CARRY_LOGLIK, CARRY_N, CARRY_NEXT_ATT, CARRY_NEXT_NHC, CARRY_UNSAMPLED,
                                CARRY_RESET_AT_NODE, CARRY_W_SUM, COUNT_EPOCH, COUNT_NODE, COUNT_VEL_EPOCH, COV_ATT,
                                COV_POS, GNSS_ERR, GYRO_BIAS, N_CARRY, N_COUNT, N_COV, N_ERR, N_NOM, NOM_BA, NOM_BG,
                                NOM_C, NOM_GNSS_ERR, NOM_POS, NOM_TOFF, NOM_TRATE, NOM_VEL, POS, TIME_OFF, TIME_RATE,
                                UPPER_COLS, UPPER_ROWS, VEL, nominal_row)
from aeromap.nav.strapdown import (apply_position_correction, euler_dcm, gravity, mechanize, orthonormalize, radii,
                                   rates, rodrigues, rotation_terms, skew)

BG, BA, GE = GYRO_BIAS, ACC_BIAS, GNSS_ERR
N_INS = GNSS_ERR  # the INS's own error states come first, the GNSS error after them
ACCEL_WINDOW_S = 0.2  # the acceleration in a velocity's time-offset Jacobian: mean specific force over this, centred


# --------------------------------------------------------------------------- the bundles the kernels take


class ImuArrays(NamedTuple):
    """IMU samples on the IMU's clock: body FRD axes, biases not removed."""

    t: np.ndarray  # (n,) s
    gyro: np.ndarray  # (n, 3) rad/s
    accel: np.ndarray  # (n, 3) m/s², specific force
    stationary: np.ndarray  # (n,) bool: zero-velocity/zero-rate updates at the nodes here
    att_rpy: np.ndarray  # (n, 3) the IMU filter's roll, pitch, yaw (rad, NaN where absent), or (0, 3)


class GnssArrays(NamedTuple):
    """GNSS epochs on the GNSS clock: the white part of the error, and the time-correlated part's model."""

    t: np.ndarray  # (m,) s
    llh: np.ndarray  # (m, 3) antenna lat, lon (rad), h (m)
    var: np.ndarray  # (m, 3) NED m²: the white part of the error (the gate's)
    var_update: np.ndarray  # (m, 3) NED m², for the update: var, or larger where a correlated error is not modelled
    err_var: np.ndarray  # (m, 3) NED m²: stationary variance of the correlated part b (0: none)
    err_time: np.ndarray  # (m, 3) s: its correlation time
    quality: np.ndarray  # (m,) float: RTKLIB Q codes
    use: np.ndarray  # (m,) bool: False = withheld or unusable (never read)
    vel: np.ndarray  # (m, 3) antenna velocity NED m/s, NaN when none
    vel_var: np.ndarray  # (m, 3) (m/s)²


class EpochResults(NamedTuple):
    """Per GNSS epoch: what the forward pass did with it."""

    innov: np.ndarray  # (m, 3) NED m
    nis: np.ndarray  # (m,)
    flag: np.ndarray  # (m,) int64, :data:`aeromap.nav.gating.FLAG_NAMES`
    imu_index: np.ndarray  # (m,) int64: the node's IMU sample, -1 if not processed
    vel_nis: np.ndarray  # (m,)
    vel_flag: np.ndarray  # (m,) int64: the velocity's flag (accepted, outlier, reset; -1 not used)
    # the details (length 0 unless asked for: a bank of passes would hold them all)
    vel_ant: np.ndarray  # (m, 3) the INS's antenna velocity NED (m/s) at the epoch's node, before its updates
    node: np.ndarray  # (m,) int64: the node the epoch was due at (withheld epochs too), -1 none
    err: np.ndarray  # (m, 3) the GNSS error estimate b̂ (NED m) after that node's updates
    err_cov: np.ndarray  # (m, 6) upper triangle of P_bb + P_pb + P_bp there (the fix's error relative to the position's)


class FilterState(NamedTuple):
    """The forward pass between calls: nominal, covariance, gate run state, accumulators."""

    pos: np.ndarray  # (3,) lat, lon rad, h m of the IMU
    vel: np.ndarray  # (3,) NED m/s
    C: np.ndarray  # (3, 3) body -> NED
    bg: np.ndarray  # (3,) rad/s
    ba: np.ndarray  # (3,) m/s²
    toff: np.ndarray  # (2,) τ (s) and its drift ρ (s/s)
    gb: np.ndarray  # (3,) the GNSS error estimate b̂, NED m
    P: np.ndarray  # (N_ERR, N_ERR)
    P_prev: np.ndarray  # (N_ERR, N_ERR) posterior covariance at the last node (for the smoother's gain)
    run: np.ndarray  # gating run state of the positions (:func:`aeromap.nav.gating.new_run_state`)
    vel_run: np.ndarray  # and of the velocities
    carry: np.ndarray  # (N_CARRY,) :data:`aeromap.nav.states.CARRY_*`
    counts: np.ndarray  # (N_COUNT,) int64 :data:`aeromap.nav.states.COUNT_*`
    sample: np.ndarray  # (1,) int64: the last IMU sample mechanized

    def copy(self) -> "FilterState":
        return FilterState(*(a.copy() for a in self))


class NodeBuffer(NamedTuple):
    """One call's nodes: the light part (kept) and the three matrices (stored)."""

    t: np.ndarray  # (cap,) s, IMU clock
    i: np.ndarray  # (cap,) int64 IMU sample
    dx: np.ndarray  # (cap, N_ERR) correction applied at the node
    nominal: np.ndarray  # (cap, N_NOM) posterior nominal
    cov_prior: np.ndarray  # (cap, N_COV) position/attitude blocks of P⁻
    cov_post: np.ndarray  # (cap, N_COV) of P⁺
    Pm: np.ndarray  # (cap, N_ERR, N_ERR) float32 prior covariance
    Pp: np.ndarray  # (cap, N_ERR, N_ERR) float32 posterior covariance
    gain: np.ndarray  # (cap, N_ERR, N_ERR) float32 smoother gain of the previous node, G = P⁺ Φᵀ (P⁻)⁻¹ (float64 math)


def new_node_buffer(capacity: int) -> NodeBuffer:
    return NodeBuffer(np.zeros(capacity), np.zeros(capacity, np.int64), np.zeros((capacity, N_ERR)),
                      np.zeros((capacity, N_NOM)), np.zeros((capacity, N_COV)), np.zeros((capacity, N_COV)),
                      np.zeros((capacity, N_ERR, N_ERR), np.float32), np.zeros((capacity, N_ERR, N_ERR), np.float32),
                      np.zeros((capacity, N_ERR, N_ERR), np.float32))  # Pm, Pp, gain


# --------------------------------------------------------------------------- compiled steps


@njit(cache=True)
def ned_psd(C, psd_body, a, b):
    """Element (a, b) of C·diag(psd_body)·Cᵀ: a noise density per body axis in NED."""
    q = 0.0
    for c in range(3):
        q += C[a, c] * psd_body[c] * C[b, c]
    return q


@njit(cache=True)
def transition(C, f_ned, pos, vel, dt, cfg, err_var, err_time, restart):
    """(Φ, Q_d) of the error state over dt. The white noise of the gyro and accelerometer is
    per body axis (``cfg.gyro_psd``, ``cfg.accel_psd``: (rad/s)²/Hz, (m/s²)²/Hz), rotated into
    NED; the biases walk (``cfg.gyro_walk_psd``, ``cfg.accel_walk_psd``); τ drifts at the constant ρ;
    the GNSS error decays by a = e^(−dt/T) (``err_time``, s) and gains ``err_var``·(1 − a²), or
    starts afresh (a = 0: ``restart``, or no correlated part). The INS's own states (the first
    :data:`N_INS`) are built alone: the GNSS error's transition is diagonal and uncoupled."""
    F = np.zeros((N_INS, N_INS))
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
    F[TIME_OFF, TIME_RATE] = 1.0
    Fd = F * dt
    A = np.eye(N_INS) + Fd + 0.5 * Fd @ Fd
    Qc = np.zeros((N_INS, N_INS))
    for a in range(3):
        for b in range(3):
            Qc[VEL + a, VEL + b] = ned_psd(C, cfg.accel_psd, a, b)
            Qc[ATT + a, ATT + b] = ned_psd(C, cfg.gyro_psd, a, b)
        Qc[BG + a, BG + a] = cfg.gyro_walk_psd
        Qc[BA + a, BA + a] = cfg.accel_walk_psd
    Phi = np.zeros((N_ERR, N_ERR))
    Qd = np.zeros((N_ERR, N_ERR))
    Phi[:N_INS, :N_INS] = A
    Qd[:N_INS, :N_INS] = 0.5 * (A @ Qc @ A.T + Qc) * dt
    for a in range(3):
        decay = 0.0 if restart or err_var[a] <= 0.0 else np.exp(-dt / err_time[a])
        Phi[GE + a, GE + a] = decay
        Qd[GE + a, GE + a] = err_var[a] * (1.0 - decay * decay)
    return Phi, Qd


@njit(cache=True)
def unsampled_time(dt, sample_dt):
    """What a step of dt s adds to the ``unsampled`` sum of :func:`add_unsampled_noise`:
    dt·max(0, dt/(2·sample interval) − 1), zero unless the step spans a gap."""
    return dt * max(0.0, dt / (2.0 * sample_dt) - 1.0)


@njit(cache=True)
def add_unsampled_noise(Qd, C, cfg, unsampled, dt):
    """Add to Q_d (over a node interval of dt s) the noise of the IMU's gaps. The white-noise
    densities assume a sample every interval: over a step of dt_k the trapezoid's mean specific
    force and rate carry the noise of two samples, variance psd/(2·sample interval), not psd/dt_k,
    so the velocity and attitude gain psd·dt_k·(dt_k/(2·sample interval) − 1) more when a step
    spans a gap (``unsampled`` is that sum over the interval's steps, s). The velocity's part is
    one wrong specific force held over the interval: it brings position variance ·dt²/4 and the
    covariance ·dt/2."""
    for a in range(3):
        for b in range(3):
            qa = ned_psd(C, cfg.accel_psd, a, b) * unsampled
            Qd[VEL + a, VEL + b] += qa
            Qd[POS + a, POS + b] += qa * 0.25 * dt * dt
            Qd[POS + a, VEL + b] += qa * 0.5 * dt
            Qd[VEL + a, POS + b] += qa * 0.5 * dt
            Qd[ATT + a, ATT + b] += ned_psd(C, cfg.gyro_psd, a, b) * unsampled


@njit(cache=True)
def propagate(P, Phi, Qd):
    """P ← Φ P Φᵀ + Q_d in place, in blocks: Φ is the INS's block and the GNSS error's diagonal."""
    A = np.ascontiguousarray(Phi[:N_INS, :N_INS])
    P11 = np.ascontiguousarray(P[:N_INS, :N_INS])
    P12 = np.ascontiguousarray(P[:N_INS, N_INS:])
    P22 = P[N_INS:, N_INS:].copy()
    P[:N_INS, :N_INS] = A @ P11 @ A.T + Qd[:N_INS, :N_INS]
    AP12 = A @ P12
    for b in range(N_ERR - N_INS):
        d_b = Phi[N_INS + b, N_INS + b]
        for i in range(N_INS):
            P[i, N_INS + b] = AP12[i, b] * d_b
            P[N_INS + b, i] = AP12[i, b] * d_b
        for a in range(N_ERR - N_INS):
            P[N_INS + a, N_INS + b] = Phi[N_INS + a, N_INS + a] * P22[a, b] * d_b + Qd[N_INS + a, N_INS + b]


@njit(cache=True)
def gated_update(P, dx, nu, H, R, gate):
    """:func:`kf_update` when the innovation's NIS is within ``gate`` (pseudo-measurements that do
    not hold, a rest that is a slow turn, a skid, are tested like any measurement); returns whether."""
    PHt = P @ H.T
    S = H @ PHt + R
    nis, _ = _nis_logdet(S, nu)
    if nis > gate:
        return False
    _apply_gain(P, dx, nu, PHt, S)
    return True


@njit(cache=True)
def kf_update(P, dx, nu, H, R):
    """Update in place: K = P Hᵀ S⁻¹, dx += K ν, P −= K S Kᵀ (written as K (P Hᵀ)ᵀ, symmetric
    by construction; the node symmetrizes P again); ν is the innovation net of dx, so updates
    can follow each other at one node."""
    PHt = P @ H.T
    _apply_gain(P, dx, nu, PHt, H @ PHt + R)


@njit(cache=True)
def _apply_gain(P, dx, nu, PHt, S):
    """The update of :func:`kf_update` from P Hᵀ and S = H P Hᵀ + R (computed once by a gated update)."""
    K = PHt @ _inverse_spd(S)
    n, r = K.shape
    for a in range(n):
        acc = 0.0
        for c in range(r):
            acc += K[a, c] * nu[c]
        dx[a] += acc
        for b in range(n):
            acc = 0.0
            for c in range(r):
                acc += K[a, c] * PHt[b, c]
            P[a, b] -= acc


@njit(cache=True)
def _cholesky(A):
    """Lower-triangular L with L Lᵀ = A (symmetric positive definite, small), written out."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        d = np.sqrt(max(d, 1e-300))
        L[j, j] = d
        for i in range(j + 1, n):
            v = A[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / d
    return L


@njit(cache=True)
def _cholesky_solve(L, B):
    """X with (L Lᵀ) X = B, in place of a copy of B (columns solved by substitution)."""
    n, m = B.shape
    X = B.copy()
    for c in range(m):
        for i in range(n):
            v = X[i, c]
            for k in range(i):
                v -= L[i, k] * X[k, c]
            X[i, c] = v / L[i, i]
        for i in range(n - 1, -1, -1):
            v = X[i, c]
            for k in range(i + 1, n):
                v -= L[k, i] * X[k, c]
            X[i, c] = v / L[i, i]
    return X


@njit(cache=True)
def _inverse_spd(S):
    """S⁻¹ of a small symmetric positive definite matrix (innovation covariances)."""
    return _cholesky_solve(_cholesky(S), np.eye(S.shape[0]))


@njit(cache=True)
def ned_offset(pos_to, pos_from):
    """NED vector (m) from geodetic ``pos_from`` to ``pos_to`` (small separations)."""
    rn, re = radii(pos_from[0])
    return np.array([(pos_to[0] - pos_from[0]) * (rn + pos_from[2]),
                     (pos_to[1] - pos_from[1]) * (re + pos_from[2]) * np.cos(pos_from[0]),
                     -(pos_to[2] - pos_from[2])])


@njit(cache=True)
def _nis_logdet(S, nu):
    """νᵀ S⁻¹ ν and log det S (through S's Cholesky factor)."""
    L = _cholesky(S)
    y = _cholesky_solve(L, nu.reshape(-1, 1))
    nis, logdet = 0.0, 0.0
    for a in range(len(nu)):
        nis += nu[a] * y[a, 0]
        logdet += 2.0 * np.log(L[a, a])
    return nis, logdet


@njit(cache=True)
def gnss_epoch(P, dx, pos, vel, C, gb, omega_body, z_llh, var, var_update, dtau, lever, quality, t, gate,
               reset_after, run, jump):
    """Gate and apply one GNSS antenna position z = antenna + b + white noise (``gb``: b̂); returns
    (innovation NED, NIS, log det S, flag, the antenna velocity NED). A reset adds the jump's
    variance (ν² + var per axis) to the position's, and to ``jump``.

    ``dtau`` (s) = node time − the epoch's instant on the IMU clock (t_epoch − τ). The gate
    uses the epoch's own variance ``var``; the update weighs it with ``var_update`` (larger
    where a correlated error is stood in for by down-weighting). ``run`` is the gate's run
    state between epochs.
    """
    lever_ned = C @ lever
    vel_ant = vel + C @ np.cross(omega_body, lever)
    predicted = lever_ned - vel_ant * dtau + gb
    H = np.zeros((3, N_ERR))
    for a in range(3):
        H[a, POS + a] = 1.0
        H[a, VEL + a] = -dtau
        H[a, TIME_OFF] = -vel_ant[a]
        H[a, GE + a] = 1.0
    H[:, ATT:ATT + 3] = skew(lever_ned)
    innov = ned_offset(z_llh, pos) - predicted
    nu = innov - H @ dx
    PHt = P @ H.T
    S = H @ PHt
    for a in range(3):
        S[a, a] += var[a]
    nis, logdet = _nis_logdet(S, nu)
    flag = gate_decision(nis, t, quality, gate, reset_after, run)
    if flag == RESET:  # a position jump of the size seen: process noise, which the smoother sees too
        for a in range(3):
            jump[a] += nu[a] ** 2 + var[a]
            P[POS + a, POS + a] += nu[a] ** 2 + var[a]
        PHt = P @ H.T
        S = H @ PHt
        for a in range(3):
            S[a, a] += var[a]
    if flag == ACCEPTED or flag == RESET:
        for a in range(3):
            S[a, a] += var_update[a] - var[a]
        _apply_gain(P, dx, nu, PHt, S)
    return innov, nis, logdet, flag, vel_ant


@njit(cache=True)
def gnss_velocity(P, dx, vel, C, omega_body, omega_var, accel_ned, z_vel, var, dtau, lever, t, gate, reset_after,
                  run, jump):
    """GNSS velocity of the antenna (NED, m/s) ``dtau`` s before the node, gated as the positions
    are (``run``: its own run state): after ``reset_after`` s of rejections the velocity's variance
    grows by the jump seen (ν² + var per axis, added to ``jump``: a shock the IMU recorded wrongly
    is followed, not locked out). Returns (NIS, log det S, flag).

    ``omega_body`` (rad/s): the rate for the lever-arm velocity C (ω × l), a gyro mean centred on
    the node (:func:`_lever_rate`); the variance of its noise ``omega_var`` (per body axis) is
    measurement noise and enters R through C [l]×."""
    lever_vel = C @ np.cross(omega_body, lever)
    H = np.zeros((3, N_ERR))
    for a in range(3):
        H[a, VEL + a] = 1.0
        H[a, TIME_OFF] = -accel_ned[a]
    H[:, ATT:ATT + 3] = skew(lever_vel)
    nu = z_vel - (vel + lever_vel - accel_ned * dtau) - H @ dx
    L = C @ skew(lever)  # C (ω × l) = −C [l]× ω: the noise of ω maps through C [l]×
    R = np.diag(var) + L @ np.diag(omega_var) @ L.T
    PHt = P @ H.T
    S = H @ PHt + R
    nis, logdet = _nis_logdet(S, nu)
    flag = gate_decision(nis, t, 1.0, gate, reset_after, run)
    if flag == RESET:
        for a in range(3):
            jump[a] += nu[a] ** 2 + var[a]
            P[VEL + a, VEL + a] += nu[a] ** 2 + var[a]
        PHt = P @ H.T
        S = H @ PHt + R
    if flag == ACCEPTED or flag == RESET:
        _apply_gain(P, dx, nu, PHt, S)
    return nis, logdet, flag


@njit(cache=True)
def stationary_update(P, dx, pos, vel, C, bg, gyro_mean, vel_var, rate_var, gyro_psd, dt, gate):
    """Zero velocity (NED) and zero angular rate (gyro bias observed) updates, gated together
    (6 dof): a platform the IMU finds still but that creeps or turns slowly is not at rest. The
    rate's variance adds the gyro noise averaged over the interval (``gyro_psd`` / dt per axis)."""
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
        R[3 + a, 3 + a] = rate_var + gyro_psd[a] / dt
    return gated_update(P, dx, z - H @ dx, H, R, gate)


@njit(cache=True)
def nhc_update(P, dx, vel, C, var, omega_body, lever_sd, gate):
    """Non-holonomic constraint: body-frame lateral and vertical velocity are zero.

    The constraint holds at the wheels, not at the IMU: turning at rate ω adds ω × (unknown
    offset) to the IMU's lateral and vertical velocity, so the variance grows by (ω·lever_sd)².
    """
    Ct = C.T
    v_body = Ct @ vel
    Ha = -Ct @ skew(vel)
    H = np.zeros((2, N_ERR))
    for r in range(2):
        H[r, VEL:VEL + 3] = Ct[r + 1]
        H[r, ATT:ATT + 3] = Ha[r + 1]
    z = -v_body[1:3]
    R = np.zeros((2, 2))
    R[0, 0] = var + (omega_body[2] * lever_sd) ** 2
    R[1, 1] = var + (omega_body[1] * lever_sd) ** 2
    return gated_update(P, dx, z - H @ dx, H, R, gate)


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
def apply_correction(pos, vel, C, bg, ba, toff, gb, dx):
    apply_position_correction(pos, dx[POS:POS + 3])
    vel += dx[VEL:VEL + 3]
    C[:, :] = rodrigues(-dx[ATT:ATT + 3]) @ C
    bg += dx[BG:BG + 3]
    ba += dx[BA:BA + 3]
    toff[0] += dx[TIME_OFF]
    toff[1] += dx[TIME_RATE]
    gb += dx[GE:GE + 3]


@njit(cache=True)
def _centred_accel(acc, i, half, C, ba, g):
    """NED acceleration at sample i: the specific force averaged over samples i ± half (the IMU is
    known ahead: no lag, and the noise averaged down), rotated, gravity added (Coriolis neglected)."""
    lo, hi = max(0, i - half), min(len(acc), i + half + 1)
    f = np.zeros(3)
    for k in range(lo, hi):
        for a in range(3):
            f[a] += acc[k, a]
    out = np.empty(3)
    for a in range(3):
        out[a] = 0.0
        for b in range(3):
            out[a] += C[a, b] * (f[b] / (hi - lo) - ba[b])
    out[2] += g
    return out


@njit(cache=True)
def _lever_rate(gyro, i, count, bg, gyro_psd, dt, omega_var):
    """Body rate (rad/s) for the lever-arm velocity at sample i: the gyro averaged over ``count``
    samples centred on i, less the bias; the variance of its noise (gyro_psd / span, per axis)
    into ``omega_var``. Not the node interval's mean rate: that lags by half the interval, and
    its noise is all in the attitude too (in C), so it would correlate the velocity innovation
    with its time-offset column (the acceleration, rotated by that C): with a noisy gyro a
    biased time offset and an overconfident velocity update. Centred: no lag, and only the
    earlier half of its noise is in C."""
    lo = max(0, i + 1 - (count + 1) // 2)
    hi = min(lo + count, len(gyro))
    out = np.zeros(3)
    for k in range(lo, hi):
        for a in range(3):
            out[a] += gyro[k, a]
    for a in range(3):
        out[a] = out[a] / (hi - lo) - bg[a]
        omega_var[a] = gyro_psd[a] / ((hi - lo) * dt)
    return out


@njit(cache=True)
def _blocks(P, out):
    """Position and attitude upper triangles of P into ``out`` (N_COV)."""
    for c in range(6):
        out[COV_POS + c] = P[POS + UPPER_ROWS[c], POS + UPPER_COLS[c]]
        out[COV_ATT + c] = P[ATT + UPPER_ROWS[c], ATT + UPPER_COLS[c]]


@njit(cache=True)
def _fix_error_block(P, out):
    """Upper triangle (6) of P_bb + P_pb + P_bp: the covariance a GNSS fix's correlated error adds
    to the position's error when the two are compared (b the GNSS error, p the position)."""
    for c in range(6):
        r, k = UPPER_ROWS[c], UPPER_COLS[c]
        out[c] = P[GE + r, GE + k] + P[POS + r, GE + k] + P[GE + r, POS + k]


@njit(cache=True)
def _store_nominal(st, row):
    for a in range(3):
        row[NOM_POS + a] = st.pos[a]
        row[NOM_VEL + a] = st.vel[a]
        row[NOM_BG + a] = st.bg[a]
        row[NOM_BA + a] = st.ba[a]
        row[NOM_GNSS_ERR + a] = st.gb[a]
        for b in range(3):
            row[NOM_C + 3 * a + b] = st.C[a, b]
    row[NOM_TOFF] = st.toff[0]
    row[NOM_TRATE] = st.toff[1]


@njit(cache=True)
def _start_node(imu, st, nodes):
    """Node 0 at the initial sample: prior = posterior = P₀, no transition."""
    i0 = st.sample[0]
    nodes.t[0] = imu.t[i0]
    nodes.i[0] = i0
    nodes.dx[0] = 0.0
    _store_nominal(st, nodes.nominal[0])
    _blocks(st.P, nodes.cov_prior[0])
    _blocks(st.P, nodes.cov_post[0])
    nodes.Pm[0] = st.P
    nodes.Pp[0] = st.P
    nodes.gain[0] = 0.0
    st.P_prev[:, :] = st.P
    st.carry[CARRY_NEXT_NHC] = imu.t[i0]
    st.carry[CARRY_NEXT_ATT] = imu.t[i0]
    for a in range(3):  # the first GNSS error regime: the one the initial covariance describes
        st.carry[CARRY_ERR_VAR + a] = st.P[GE + a, GE + a]
        st.carry[CARRY_ERR_TIME + a] = 1.0  # until the first epoch's is known (forward)
    st.carry[CARRY_ERR_QUALITY] = -1.0
    st.counts[COUNT_NODE] = 1


# --------------------------------------------------------------------------- the forward pass


@njit(cache=True)
def forward(cfg, imu, gnss, st, ep, nodes, i_end, gains):
    """Mechanize IMU samples after ``st.sample`` up to ``i_end`` (exclusive) and process the
    nodes on the way; returns the number of nodes written to ``nodes`` (it stops early when
    the buffer is full: ``st.sample`` says where). ``cfg``: :class:`aeromap.nav.config.KernelConfig`;
    ``gains``: compute the smoother's gains (a pass whose nodes are kept)."""
    t, gyro, acc = imu.t, imu.gyro, imu.accel
    n = len(t)
    m = len(gnss.t)
    cap = len(nodes.t)
    pos, vel, C, bg, ba, toff, gb, P, carry = st.pos, st.vel, st.C, st.bg, st.ba, st.toff, st.gb, st.P, st.carry
    written = 0
    if st.counts[COUNT_NODE] == 0:
        j = st.counts[COUNT_EPOCH]
        while j < m and gnss.t[j] - toff[0] < t[st.sample[0]]:
            if gnss.use[j]:
                ep.flag[j] = OUTSIDE
            j += 1
        st.counts[COUNT_EPOCH] = j
        st.counts[COUNT_VEL_EPOCH] = j
        _start_node(imu, st, nodes)
        written = 1
        if j < m and gnss.use[j]:  # the first regime's correlation time: the first epoch's
            for a in range(3):
                carry[CARRY_ERR_TIME + a] = gnss.err_time[j, a]
    has_att = cfg.att_rows > 0 and len(imu.att_rpy) == n
    details = len(ep.node) == m
    half = max(1, int(0.5 * ACCEL_WINDOW_S * (n - 1) / max(t[n - 1] - t[0], 1e-9)))
    sample_dt = max(t[n - 1] - t[0], 1e-9) / max(n - 1, 1)
    lever_count = max(1, int(round(cfg.node_dt / sample_dt)))
    f_mean = np.empty(3)
    w_mean = np.empty(3)
    w_lever_var = np.empty(3)
    prior = np.empty((N_ERR, N_ERR))
    for i in range(st.sample[0] + 1, min(i_end, n)):
        if written == cap:
            return written
        dt = t[i] - t[i - 1]
        f_ned = mechanize(pos, vel, C, gyro[i - 1], gyro[i], acc[i - 1], acc[i], bg, ba, dt)
        if i % 256 == 0:
            orthonormalize(C)
        for a in range(3):
            carry[CARRY_F_SUM + a] += f_ned[a] * dt
            carry[CARRY_W_SUM + a] += gyro[i, a]
        carry[CARRY_DT] += dt
        carry[CARRY_N] += 1.0
        carry[CARRY_UNSAMPLED] += unsampled_time(dt, sample_dt)
        st.sample[0] = i
        j = st.counts[COUNT_EPOCH]
        jv = st.counts[COUNT_VEL_EPOCH]
        gnss_due = (j < m and gnss.t[j] - toff[0] <= t[i]) or (jv < m and gnss.t[jv] - toff[0] - cfg.vel_lag <= t[i])
        if not (gnss_due or carry[CARRY_DT] >= cfg.node_dt or i == n - 1):
            continue
        dt_sum = carry[CARRY_DT]
        for a in range(3):
            f_mean[a] = carry[CARRY_F_SUM + a] / dt_sum
            w_mean[a] = carry[CARRY_W_SUM + a] / carry[CARRY_N] - bg[a]
        restart = False
        if j < m and gnss.use[j] and gnss.t[j] - toff[0] <= t[i]:  # the GNSS error regime of the epoch due here
            restart = carry[CARRY_ERR_QUALITY] >= 0.0 and gnss.quality[j] != carry[CARRY_ERR_QUALITY]
            carry[CARRY_ERR_QUALITY] = gnss.quality[j]
            for a in range(3):
                carry[CARRY_ERR_VAR + a] = gnss.err_var[j, a]
                carry[CARRY_ERR_TIME + a] = gnss.err_time[j, a]
        Phi, Qd = transition(C, f_mean, pos, vel, dt_sum, cfg, carry[CARRY_ERR_VAR:CARRY_ERR_VAR + 3],
                             carry[CARRY_ERR_TIME:CARRY_ERR_TIME + 3], restart)
        if carry[CARRY_UNSAMPLED] > 0.0:
            add_unsampled_noise(Qd, C, cfg, carry[CARRY_UNSAMPLED], dt_sum)
        propagate(P, Phi, Qd)
        toff[0] += toff[1] * dt_sum
        for a in range(3):
            gb[a] *= Phi[GE + a, GE + a]
        nodes.t[written] = t[i]
        nodes.i[written] = i
        nodes.Pm[written] = P
        prior[:, :] = P  # float64: a reset's gain below starts from it, not from the float32 store
        if gains:  # G_{k-1} = P⁺_{k-1} Φᵀ (P⁻_k)⁻¹, computed here in float64 (the stores hold float32)
            nodes.gain[written] = smoother_gain(P, Phi, st.P_prev)
        _blocks(P, nodes.cov_prior[written])
        dx = np.zeros(N_ERR)
        jump = np.zeros(6)  # position, velocity variances added by resets at this node
        accel_ned = _centred_accel(acc, i, half, C, ba, gravity(pos[0], pos[2]))
        while jv < m and gnss.t[jv] - toff[0] - cfg.vel_lag <= t[i]:
            if gnss.use[jv] and np.isfinite(gnss.vel[jv, 0]):
                w_lever = _lever_rate(gyro, i, lever_count, bg, cfg.gyro_psd, sample_dt, w_lever_var)
                vnis, vlogdet, vflag = gnss_velocity(P, dx, vel, C, w_lever, w_lever_var, accel_ned, gnss.vel[jv],
                                                     gnss.vel_var[jv], t[i] - (gnss.t[jv] - toff[0] - cfg.vel_lag),
                                                     cfg.lever, gnss.t[jv], cfg.gate, cfg.reset_after, st.vel_run,
                                                     jump[3:])
                ep.vel_nis[jv] = vnis
                ep.vel_flag[jv] = vflag
                carry[CARRY_LOGLIK] -= 0.5 * (min(vnis, cfg.gate) + vlogdet)
            jv += 1
        st.counts[COUNT_VEL_EPOCH] = jv
        j_first = j
        while j < m and gnss.t[j] - toff[0] <= t[i]:
            if details:
                ep.node[j] = st.counts[COUNT_NODE]
            if gnss.use[j]:
                dtau = t[i] - (gnss.t[j] - toff[0])
                innov, nis, logdet, flag, vel_ant = gnss_epoch(
                    P, dx, pos, vel, C, gb, w_mean, gnss.llh[j], gnss.var[j], gnss.var_update[j], dtau, cfg.lever,
                    gnss.quality[j], gnss.t[j], cfg.gate, cfg.reset_after, st.run, jump[:3])
                if details:
                    ep.vel_ant[j] = vel_ant
                ep.innov[j] = innov
                ep.nis[j] = nis
                ep.flag[j] = flag
                ep.imu_index[j] = i
                carry[CARRY_LOGLIK] -= 0.5 * (min(nis, cfg.gate) + logdet)
            j += 1
        st.counts[COUNT_EPOCH] = j
        if jump.sum() > 0.0:  # the prior the smoother sees includes the jumps, and so does its gain
            for a in range(3):
                prior[POS + a, POS + a] += jump[a]
                prior[VEL + a, VEL + a] += jump[3 + a]
            nodes.Pm[written] = prior
            _blocks(prior, nodes.cov_prior[written])
            if gains:
                nodes.gain[written] = smoother_gain(prior, Phi, st.P_prev)
        if imu.stationary[i]:
            stationary_update(P, dx, pos, vel, C, bg, w_mean + bg, cfg.zupt_var, cfg.zaru_var, cfg.gyro_psd, dt_sum,
                              cfg.gate_rest)
        elif cfg.nhc and t[i] >= carry[CARRY_NEXT_NHC]:
            nhc_update(P, dx, vel, C, cfg.nhc_var, w_mean, cfg.nhc_lever_sd, cfg.gate_nhc)
            carry[CARRY_NEXT_NHC] = t[i] + cfg.nhc_every
        if has_att and t[i] >= carry[CARRY_NEXT_ATT] and np.isfinite(imu.att_rpy[i, 0]):
            attitude_update(P, dx, C, imu.att_rpy[i], cfg.att_var, cfg.att_rows)
            carry[CARRY_NEXT_ATT] = t[i] + cfg.att_every
        P[:, :] = 0.5 * (P + P.T)
        nodes.Pp[written] = P
        st.P_prev[:, :] = P
        nodes.dx[written] = dx
        _blocks(P, nodes.cov_post[written])
        apply_correction(pos, vel, C, bg, ba, toff, gb, dx)
        _store_nominal(st, nodes.nominal[written])
        for k in range(j_first, j if details else j_first):
            for a in range(3):
                ep.err[k, a] = gb[a]
            _fix_error_block(P, ep.err_cov[k])
        for a in CARRY_RESET_AT_NODE:
            carry[a] = 0.0
        st.counts[COUNT_NODE] += 1
        written += 1
    return written


class NodeStore:
    """Where the forward pass leaves each node's matrices (Pm, Pp, gain) for the backward pass:
    in memory. The pipeline passes a store on disk with the same three methods."""

    def __init__(self):
        self._chunks: list = []

    def append(self, Pm: np.ndarray, Pp: np.ndarray, gain: np.ndarray) -> None:
        self._chunks.append((Pm.copy(), Pp.copy(), gain.copy()))

    def reversed_chunks(self):
        """(first node index, Pm, Pp, gain) of each appended chunk, the last first."""
        starts = np.concatenate([[0], np.cumsum([len(c[0]) for c in self._chunks])])
        for k in range(len(self._chunks) - 1, -1, -1):
            yield int(starts[k]), *self._chunks[k]

    def close(self) -> None:
        self._chunks = []


@dataclass
class InsInit:
    """Initial nominal state at IMU sample ``i0`` and its covariance; ``how`` says where it came from."""

    i0: int
    llh: np.ndarray
    vel_ned: np.ndarray
    C_body_to_ned: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    time_offset: float
    time_drift: float
    P: np.ndarray
    how: dict

    def state(self) -> FilterState:
        return FilterState(np.asarray(self.llh, np.float64).copy(), np.asarray(self.vel_ned, np.float64).copy(),
                           np.ascontiguousarray(self.C_body_to_ned, np.float64).copy(),
                           np.asarray(self.gyro_bias, np.float64).copy(), np.asarray(self.accel_bias, np.float64).copy(),
                           np.array([self.time_offset, self.time_drift], np.float64), np.zeros(3),
                           np.ascontiguousarray(self.P, np.float64).copy(),
                           np.ascontiguousarray(self.P, np.float64).copy(), new_run_state(), new_run_state(), np.zeros(N_CARRY), np.zeros(N_COUNT, np.int64),
                           np.array([self.i0], np.int64))


def new_epoch_results(gnss: GnssArrays, preset_flags, details: bool = False) -> EpochResults:
    m = len(gnss.t)
    d = m if details else 0
    return EpochResults(np.full((m, 3), np.nan), np.full(m, np.nan), np.asarray(preset_flags, np.int64).copy(),
                        np.full(m, -1, np.int64), np.full(m, np.nan), np.full(m, -1, np.int64),
                        np.full((d, 3), np.nan), np.full(d, -1, np.int64), np.full((d, 3), np.nan),
                        np.full((d, 6), np.nan))


class ForwardPass:
    """The forward filter over a flight's arrays, advanced in calls of bounded memory.

    ``keep_nodes``: keep each node's light part (for outputs and the smoother) and send its
    matrices to ``store``; else nodes are dropped (alignment hypotheses, health checks).
    ``details``: record the epochs' antenna velocity, node and GNSS error estimate."""

    def __init__(self, cfg, imu: ImuArrays, gnss: GnssArrays, init: InsInit, preset_flags, *, keep_nodes: bool = True,
                 store: NodeStore | None = None, capacity: int = 4096, details: bool = False):
        self.cfg, self.imu, self.gnss, self.init = cfg, imu, gnss, init
        self.state = init.state()
        self.epochs = new_epoch_results(gnss, preset_flags, details)
        self.keep_nodes = keep_nodes
        self.store = (store if store is not None else NodeStore()) if keep_nodes else None
        self._buf = new_node_buffer(capacity)
        self._light: list = []
        self.n_nodes = 0

    @property
    def done(self) -> bool:
        return int(self.state.sample[0]) >= len(self.imu.t) - 1

    @property
    def t_now(self) -> float:
        return float(self.imu.t[self.state.sample[0]])

    @property
    def loglik(self) -> float:
        return float(self.state.carry[CARRY_LOGLIK])

    def advance(self, i_end: int | None = None) -> None:
        """Process samples up to ``i_end`` (exclusive; default: the end)."""
        i_end = len(self.imu.t) if i_end is None else min(int(i_end), len(self.imu.t))
        while int(self.state.sample[0]) < i_end - 1:
            written = forward(self.cfg, self.imu, self.gnss, self.state, self.epochs, self._buf, i_end,
                              self.keep_nodes)
            self.n_nodes += written
            if self.keep_nodes and written:
                b = self._buf
                self._light.append((b.t[:written].copy(), b.i[:written].copy(), b.dx[:written].copy(),
                                    b.nominal[:written].copy(), b.cov_prior[:written].astype(np.float32),
                                    b.cov_post[:written].astype(np.float32)))
                self.store.append(b.Pm[:written], b.Pp[:written], b.gain[:written])
            if written == 0:
                break
        if self.done:
            never = self.gnss.use & (self.epochs.imu_index < 0) & (self.epochs.flag != OUTSIDE)
            self.epochs.flag[never] = OUTSIDE

    def nodes(self) -> "Nodes":
        """The kept nodes' light arrays (after :meth:`advance` to the end)."""
        parts = list(zip(*self._light))
        self._light = [tuple(np.concatenate(p) for p in parts)] if parts else []
        t, i, dx, nominal, cov_prior, cov_post = self._light[0]
        return Nodes(t, i, dx, nominal, cov_prior, cov_post)


class Nodes(NamedTuple):
    """The forward pass's nodes, light part: times, IMU samples, corrections, posterior nominal,
    position/attitude covariance blocks of the prior and posterior."""

    t: np.ndarray
    i: np.ndarray
    dx: np.ndarray
    nominal: np.ndarray
    cov_prior: np.ndarray
    cov_post: np.ndarray


# --------------------------------------------------------------------------- the backward pass


@njit(cache=True)
def _fixed_states_to_one(P):
    """P with 1 on the diagonal of states held fixed (zero variance: a time offset given by the
    caller): invertible, and the smoother's gain is unchanged (their rows and columns of P⁺Φᵀ are 0)."""
    Q = P.copy()
    for e in range(Q.shape[0]):
        if Q[e, e] <= 0.0:
            Q[e, e] = 1.0
    return Q


@njit(cache=True)
def smoother_gain(P_prior, Phi, P_post_prev):
    """G_{k-1} = P⁺_{k-1} Φᵀ (P⁻_k)⁻¹ (float64). Without a GNSS error process (its variances 0:
    RTK-only data) the INS's block alone, which is the same gain."""
    white = True
    for a in range(N_ERR - N_INS):
        if P_prior[N_INS + a, N_INS + a] > 0.0 or P_post_prev[N_INS + a, N_INS + a] > 0.0:
            white = False
    if not white:
        return _cholesky_solve(_cholesky(_fixed_states_to_one(P_prior)), Phi @ P_post_prev).T
    G = np.zeros((N_ERR, N_ERR))
    A = np.ascontiguousarray(Phi[:N_INS, :N_INS])
    B = A @ np.ascontiguousarray(P_post_prev[:N_INS, :N_INS])
    G[:N_INS, :N_INS] = _cholesky_solve(_cholesky(_fixed_states_to_one(np.ascontiguousarray(P_prior[:N_INS, :N_INS]))),
                                        B).T
    return G


@njit(cache=True)
def _backward_chunk(k_lo, Pm, Pp, gain, dx, ds_out, cov_out, err_cov_out, nxt_ds, nxt_Ps, nxt_Pm, nxt_gain,
                    has_next):
    """RTS over one chunk of nodes, from its last to its first. ``nxt_*`` carry the node after the
    chunk (its smoothed error and covariance, prior covariance, the gain into it); updated in place.

    ds_k = dx_k + G_k ds_{k+1} (errors relative to the prior nominal), G_k = P⁺_k Φᵀ (P⁻_{k+1})⁻¹
    (computed by the forward pass in float64), P^s_k = P⁺_k + G_k (P^s_{k+1} − P⁻_{k+1}) G_kᵀ.
    """
    for r in range(len(Pm) - 1, -1, -1):
        k = k_lo + r
        Pp_k = Pp[r].astype(np.float64)
        if has_next[0]:
            ds = dx[k] + nxt_gain @ nxt_ds
            Ps = _smoothed_covariance(Pp_k, nxt_gain, nxt_Ps, nxt_Pm)
        else:
            ds = dx[k].copy()
            Ps = Pp_k
        ds_out[k] = ds
        _blocks(Ps, cov_out[k])
        _fix_error_block(Ps, err_cov_out[k])
        nxt_ds[:] = ds
        nxt_Ps[:, :] = Ps
        nxt_Pm[:, :] = Pm[r].astype(np.float64)
        nxt_gain[:, :] = gain[r].astype(np.float64)
        has_next[0] = True


@njit(cache=True)
def _smoothed_covariance(Pp, G, Ps_next, Pm_next):
    """P^s_k = P⁺_k + G_k (P^s_{k+1} − P⁻_{k+1}) G_kᵀ; on the INS's block alone where the gain has no
    GNSS error part (RTK-only data: the same result)."""
    white = True
    for a in range(N_INS, N_ERR):
        for b in range(N_ERR):
            if G[a, b] != 0.0 or G[b, a] != 0.0:
                white = False
    if not white:
        return Pp + G @ (Ps_next - Pm_next) @ G.T
    G11 = np.ascontiguousarray(G[:N_INS, :N_INS])
    D = np.ascontiguousarray(Ps_next[:N_INS, :N_INS] - Pm_next[:N_INS, :N_INS])
    Ps = Pp.copy()
    Ps[:N_INS, :N_INS] += G11 @ D @ G11.T
    return Ps


class Smoothed(NamedTuple):
    """Per node: the smoothed error relative to the prior nominal, its covariance blocks, and the
    covariance a GNSS fix's correlated error adds to the position's (:func:`_fix_error_block`)."""

    ds: np.ndarray
    cov: np.ndarray
    err_cov: np.ndarray


def smooth(nodes: Nodes, store: NodeStore) -> Smoothed:
    """The RTS backward pass over the stored nodes."""
    n = len(nodes.t)
    ds = np.zeros((n, N_ERR))
    cov = np.zeros((n, N_COV))
    err_cov = np.zeros((n, 6))
    nxt = (np.zeros(N_ERR), np.zeros((N_ERR, N_ERR)), np.zeros((N_ERR, N_ERR)), np.zeros((N_ERR, N_ERR)),
           np.zeros(1, np.bool_))
    for k_lo, Pm, Pp, gain in store.reversed_chunks():
        _backward_chunk(k_lo, Pm, Pp, gain, nodes.dx, ds, cov, err_cov, *nxt)
    return Smoothed(ds, cov, err_cov)


# --------------------------------------------------------------------------- per-sample outputs


@njit(cache=True)
def _samples(imu, node_t, node_i, nominal, dx, ds, cov_a, cov_b, smoothed, k0, k1, i_base,
             out_llh, out_vel, out_C, out_cov):
    """Samples of nodes [k0, k1): the mechanization re-run from each node's posterior (the same
    arithmetic as the forward pass), the correction interpolated between the node (smoothed:
    ds_k − dx_k relative to its posterior) and the next (ds_{k+1} relative to its prior);
    covariance blocks between ``cov_a[k]`` and ``cov_b[k]`` (the next node's)."""
    t, gyro, acc = imu.t, imu.gyro, imu.accel
    n_nodes = len(node_t)
    pos, vel, C = np.empty(3), np.empty(3), np.empty((3, 3))
    bg, ba = np.empty(3), np.empty(3)
    corr = np.zeros(N_ERR)
    for k in range(k0, k1):
        row = nominal[k]
        for a in range(3):
            pos[a] = row[NOM_POS + a]
            vel[a] = row[NOM_VEL + a]
            bg[a] = row[NOM_BG + a]
            ba[a] = row[NOM_BA + a]
            for b in range(3):
                C[a, b] = row[NOM_C + 3 * a + b]
        last = k + 1 >= n_nodes
        i_stop = node_i[k] + 1 if last else node_i[k + 1]
        for i in range(node_i[k], i_stop):
            if i > node_i[k]:
                mechanize(pos, vel, C, gyro[i - 1], gyro[i], acc[i - 1], acc[i], bg, ba, t[i] - t[i - 1])
                if i % 256 == 0:
                    orthonormalize(C)
            w = 0.0 if last else (t[i] - node_t[k]) / (node_t[k + 1] - node_t[k])
            if smoothed:
                for e in range(N_ERR):
                    corr[e] = (1.0 - w) * (ds[k, e] - dx[k, e]) + (w * ds[k + 1, e] if not last else 0.0)
            o = i - i_base
            for a in range(3):
                out_llh[o, a] = pos[a]
                out_vel[o, a] = vel[a] + corr[VEL + a]
            apply_position_correction(out_llh[o], corr[POS:POS + 3])
            _rotate_into(out_C[o], corr[ATT], corr[ATT + 1], corr[ATT + 2], C)
            for c in range(N_COV):
                hi = cov_a[k, c] if last else cov_b[k + 1, c]
                out_cov[o, c] = (1.0 - w) * cov_a[k, c] + w * hi


@njit(cache=True)
def _rotate_into(out, x, y, z, C):
    """out = exp(−[(x, y, z)×]) C (the attitude correction of φ), written with scalars."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rotation_terms(-x, -y, -z)
    for j in range(3):
        c0, c1, c2 = C[0, j], C[1, j], C[2, j]
        out[0, j] = r00 * c0 + r01 * c1 + r02 * c2
        out[1, j] = r10 * c0 + r11 * c1 + r12 * c2
        out[2, j] = r20 * c0 + r21 * c1 + r22 * c2


class SampleChunk(NamedTuple):
    """Per IMU sample of one chunk: IMU-clock time, IMU position (lat, lon, h), velocity NED,
    C_body_to_ned, covariance blocks (:data:`aeromap.nav.states.N_COV`)."""

    i: np.ndarray
    t: np.ndarray
    llh: np.ndarray
    vel_ned: np.ndarray
    C_body_to_ned: np.ndarray
    cov: np.ndarray


def sample_chunks(imu: ImuArrays, nodes: Nodes, smoothed: Smoothed | None, nodes_per_chunk: int = 4096):
    """Yield :class:`SampleChunk` from the first node's sample to the last, forward or smoothed."""
    n_nodes = len(nodes.t)
    if smoothed is None:
        ds, cov_a, cov_b = nodes.dx, nodes.cov_post, nodes.cov_prior
    else:
        ds, cov_a, cov_b = smoothed.ds, smoothed.cov, smoothed.cov
    for k0 in range(0, n_nodes, nodes_per_chunk):
        k1 = min(n_nodes, k0 + nodes_per_chunk)
        i_lo = int(nodes.i[k0])
        i_hi = int(nodes.i[k1]) if k1 < n_nodes else int(nodes.i[-1]) + 1
        size = i_hi - i_lo
        out = (np.empty((size, 3)), np.empty((size, 3)), np.empty((size, 3, 3)), np.empty((size, N_COV)))
        _samples(imu, nodes.t, nodes.i, nodes.nominal, nodes.dx, ds, cov_a, cov_b, smoothed is not None, k0, k1, i_lo,
                 *out)
        idx = np.arange(i_lo, i_hi)
        yield SampleChunk(idx, imu.t[idx], *out)


# --------------------------------------------------------------------------- streaming API


class StreamingIns:
    """The forward filter sample by sample (on-board, real-time use): push IMU samples and
    GNSS epochs in time order, read :meth:`estimate` whenever needed. The same compiled steps
    as the batch; ``cfg``: :class:`aeromap.nav.config.KernelConfig`. ``sample_dt``: the IMU's
    sample interval (s), against which a step across a gap adds the noise of the samples it lacks
    (:func:`add_unsampled_noise`); by default the mean step of the samples pushed so far (the
    batch takes the mean step of the whole log: pass that to reproduce it exactly)."""

    def __init__(self, init: InsInit, gyro0, accel0, cfg, t0: float, sample_dt: float | None = None):
        st = init.state()
        self.cfg = cfg
        self.pos, self.vel, self.C, self.bg, self.ba, self.toff, self.gb, self.P = st.pos, st.vel, st.C, st.bg, \
            st.ba, st.toff, st.gb, st.P
        self.t, self.gyro, self.accel = t0, np.asarray(gyro0, np.float64), np.asarray(accel0, np.float64)
        self._fn = np.zeros(3)
        self._w = np.zeros(3)
        self._n = 0
        self._dt = 0.0
        self._run = new_run_state()
        self._t_last = t0
        self._t0 = t0
        self._unsampled = 0.0
        self.sample_dt = sample_dt
        self.samples = 0

    def push_imu(self, t: float, gyro, accel) -> None:
        gyro, accel = np.asarray(gyro, np.float64), np.asarray(accel, np.float64)
        dt = t - self.t
        f_ned = mechanize(self.pos, self.vel, self.C, self.gyro, gyro, self.accel, accel, self.bg, self.ba, dt)
        self._fn += f_ned * dt
        self._w += gyro
        self._n += 1
        self._dt += dt
        self.t, self.gyro, self.accel = t, gyro, accel
        self.samples += 1
        sample_dt = self.sample_dt if self.sample_dt is not None else (t - self._t0) / self.samples
        self._unsampled += unsampled_time(dt, max(sample_dt, 1e-9))
        if self.samples % 256 == 0:
            orthonormalize(self.C)
        if self._dt >= self.cfg.node_dt:
            self._propagate()

    def _propagate(self) -> None:
        if self._dt > 0:
            Phi, Qd = transition(self.C, self._fn / self._dt, self.pos, self.vel, self._dt, self.cfg, np.zeros(3),
                                 np.ones(3), False)
            if self._unsampled > 0.0:
                add_unsampled_noise(Qd, self.C, self.cfg, self._unsampled, self._dt)
            propagate(self.P, Phi, Qd)
        self._fn[:] = 0.0
        self._dt = 0.0
        self._unsampled = 0.0

    def push_gnss(self, t: float, llh, var_ned, quality: int = 1) -> tuple[np.ndarray, float, int]:
        """One antenna position (lat, lon rad, h m) with its variances (m², white: the streaming filter
        has no time-correlated GNSS error); returns (innovation, NIS, flag)."""
        self._propagate()
        omega = self._w / max(self._n, 1) - self.bg
        self._w[:] = 0.0
        self._n = 0
        dx = np.zeros(N_ERR)
        var = np.asarray(var_ned, np.float64)
        self.toff[0] += self.toff[1] * (self.t - self._t_last)
        self._t_last = self.t
        innov, nis, _, flag, _ = gnss_epoch(self.P, dx, self.pos, self.vel, self.C, self.gb, omega,
                                            np.asarray(llh, np.float64), var, var, self.t - (t - self.toff[0]),
                                            self.cfg.lever, float(quality), t, self.cfg.gate, self.cfg.reset_after,
                                            self._run, np.zeros(3))
        apply_correction(self.pos, self.vel, self.C, self.bg, self.ba, self.toff, self.gb, dx)
        return innov, float(nis), int(flag)

    def estimate(self) -> dict:
        return {"t_gps": self.t + self.toff[0], "llh": self.pos.copy(), "vel_ned": self.vel.copy(),
                "C_body_to_ned": self.C.copy(), "gyro_bias": self.bg.copy(), "accel_bias": self.ba.copy(),
                "time_offset_s": float(self.toff[0]), "time_drift": float(self.toff[1]), "pos_sd_ned": np.sqrt(np.diag(self.P)[POS:POS + 3])}


__all__ = ["ImuArrays", "GnssArrays", "EpochResults", "FilterState", "InsInit", "ForwardPass", "NodeStore", "Nodes",
           "Smoothed", "SampleChunk", "smooth", "sample_chunks", "StreamingIns", "nominal_row", "FLAG_NAMES"]

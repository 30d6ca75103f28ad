"""The INS state layouts, declared once: every kernel, builder, output and log uses these names.

Error state (20, every error true minus estimate, PX4 EKF2's named indices are the model):

========  ======  ======================================================================
offset    size    meaning
========  ======  ======================================================================
POS       3       position error NED (m)
VEL       3       velocity error NED (m/s)
ATT       3       attitude error φ, navigation frame (rad): C_true = (I − [φ×]) C_est
GYRO_BIAS 3       gyro bias error (rad/s, body)
ACC_BIAS  3       accelerometer bias error (m/s², body)
TIME_OFF  1       IMU-to-GNSS time offset error (s): GNSS time of an IMU sample = t_imu + τ
TIME_RATE 1       its drift error (s/s): τ̇ = ρ (an IMU clock mapped onto GPS time at the wrong rate)
GNSS_ERR  3       the GNSS position's time-correlated error b (m, NED): first-order Gauss-Markov per
                  axis, restarted where the solution's quality changes (:mod:`aeromap.nav.gnss_errors`)
========  ======  ======================================================================

Nominal state (26, one row per node of the forward pass): geodetic position of the IMU
(lat, lon rad, h m), velocity NED, C_body_to_ned (row-major 9), gyro and accelerometer
biases, time offset τ and its drift ρ, the GNSS error estimate b̂ (NED m).

Per-sample covariance output (12): the upper triangles (nn, ne, nd, ee, ed, dd) of the
position block and of the attitude-error block.

Scalars the forward pass carries between calls (the accumulators of the interval since
the last node, the schedule of the sparse updates, the log-likelihood, the GNSS error
process's regime: its stationary variance and quality): :data:`CARRY_*`; its integer counters (next position epoch, nodes so far,
next velocity epoch): :data:`COUNT_*`.
"""

from __future__ import annotations

import numpy as np

POS, VEL, ATT, GYRO_BIAS, ACC_BIAS, TIME_OFF, TIME_RATE, GNSS_ERR = 0, 3, 6, 9, 12, 15, 16, 17
N_ERR = 20
ERROR_LAYOUT = {"pos_ned": slice(POS, POS + 3), "vel_ned": slice(VEL, VEL + 3), "att_ned": slice(ATT, ATT + 3),
                "gyro_bias": slice(GYRO_BIAS, GYRO_BIAS + 3), "accel_bias": slice(ACC_BIAS, ACC_BIAS + 3),
                "time_offset": slice(TIME_OFF, TIME_OFF + 1), "time_drift": slice(TIME_RATE, TIME_RATE + 1),
                "gnss_error": slice(GNSS_ERR, GNSS_ERR + 3)}

NOM_POS, NOM_VEL, NOM_C, NOM_BG, NOM_BA, NOM_TOFF, NOM_TRATE, NOM_GNSS_ERR = 0, 3, 6, 15, 18, 21, 22, 23
N_NOM = 26

UPPER_ROWS = np.array([0, 0, 0, 1, 1, 2])
UPPER_COLS = np.array([0, 1, 2, 1, 2, 2])
COV_POS, COV_ATT = 0, 6
N_COV = 12

CARRY_F_SUM, CARRY_W_SUM, CARRY_DT, CARRY_N, CARRY_NEXT_NHC, CARRY_NEXT_ATT, CARRY_LOGLIK = 0, 3, 6, 7, 8, 9, 10
CARRY_ERR_VAR, CARRY_ERR_TIME, CARRY_ERR_QUALITY = 11, 14, 17  # the GNSS error process now: variance, T (NED), quality
CARRY_UNSAMPLED = 18  # Σ dt·max(0, dt/(2·sample interval) − 1) over the interval's steps: the IMU's gaps
N_CARRY = 19
CARRY_RESET_AT_NODE = (CARRY_F_SUM, CARRY_F_SUM + 1, CARRY_F_SUM + 2, CARRY_W_SUM, CARRY_W_SUM + 1, CARRY_W_SUM + 2,
                       CARRY_DT, CARRY_N, CARRY_UNSAMPLED)  # the interval's sums, restarted at every node
COUNT_EPOCH, COUNT_NODE, COUNT_VEL_EPOCH = 0, 1, 2
N_COUNT = 3


def initial_covariance(pos_sd, vel_sd, tilt_sd, yaw_sd, gyro_bias_sd, accel_bias_sd, time_offset_sd,
                       time_drift_sd) -> np.ndarray:
    """Diagonal P₀ in the error layout; position/velocity sds may be per axis (NED). The GNSS
    error starts at zero variance: :func:`aeromap.nav.gnss_errors.start_covariance` sets it."""
    sd = np.zeros(N_ERR)
    sd[POS:POS + 3] = pos_sd
    sd[VEL:VEL + 3] = vel_sd
    sd[ATT:ATT + 3] = (tilt_sd, tilt_sd, yaw_sd)
    sd[GYRO_BIAS:GYRO_BIAS + 3] = gyro_bias_sd
    sd[ACC_BIAS:ACC_BIAS + 3] = accel_bias_sd
    sd[TIME_OFF] = time_offset_sd
    sd[TIME_RATE] = time_drift_sd
    return np.diag(sd ** 2)


def nominal_row(llh, vel_ned, C_body_to_ned, gyro_bias, accel_bias, time_offset, time_drift) -> np.ndarray:
    """One nominal state in the :data:`N_NOM` layout."""
    row = np.empty(N_NOM)
    row[NOM_POS:NOM_POS + 3] = llh
    row[NOM_VEL:NOM_VEL + 3] = vel_ned
    row[NOM_C:NOM_C + 9] = np.asarray(C_body_to_ned, np.float64).reshape(9)
    row[NOM_BG:NOM_BG + 3] = gyro_bias
    row[NOM_BA:NOM_BA + 3] = accel_bias
    row[NOM_TOFF] = time_offset
    row[NOM_TRATE] = time_drift
    row[NOM_GNSS_ERR:NOM_GNSS_ERR + 3] = 0.0
    return row


def upper_to_matrix(cov6: np.ndarray) -> np.ndarray:
    """(n, 6) upper triangles (nn, ne, nd, ee, ed, dd) -> (n, 3, 3) symmetric matrices."""
    P = np.empty((len(cov6), 3, 3))
    for c, (a, b) in enumerate(zip(UPPER_ROWS, UPPER_COLS)):
        P[:, a, b] = P[:, b, a] = cov6[:, c]
    return P

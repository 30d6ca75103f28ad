"""Linear hover model (thesis 4.4.1, corrected) and its checks.

State order as the thesis: x = [omega (3), v_body (3), roll pitch yaw (3), n e d (3)];
inputs u = [delta total thrust (N), roll, pitch, yaw torque (N m)] about hover
(rotor thrusts follow through the mixer). Departures from the text:

- eq. 4.27: the gravity block A1 couples v_body to *attitude* (v_x' = -g θ, v_y' = g φ),
  not to position;
- eq. 4.8, 4.9: Euler kinematics and the NED velocity use the correct rows
  (-s(φ) in the pitch-rate row; +v_y s(φ)c(θ) in d');
- hover inputs: equal thrusts m g / n (the thesis's u_e does not balance pitch).
"""

from __future__ import annotations

import numpy as np

from aeromap.frames import euler_to_dcm, euler_to_quat
from aeromap.model import dynamics
from aeromap.model.params import MulticopterParams

N_STATES, N_INPUTS = 12, 4
OMEGA, VEL, EULER, POS = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


def euler_rates(roll, pitch, omega) -> np.ndarray:
    """ZYX Euler angle rates from body rates (eq. 4.8 with its typo fixed)."""
    sr, cr = np.sin(roll), np.cos(roll)
    tp, cp = np.tan(pitch), np.cos(pitch)
    T = np.array([[1, sr * tp, cr * tp], [0, cr, -sr], [0, sr / cp, cr / cp]])
    return T @ omega


def f12(x: np.ndarray, u: np.ndarray, params: MulticopterParams, site_height: float = 150.0) -> np.ndarray:
    """The nonlinear model in the thesis's 12-state form (no wind), for linearization."""
    s = np.zeros(dynamics.STATE_SIZE)
    s[dynamics.POS] = x[POS]
    s[dynamics.VEL] = x[VEL]
    s[dynamics.QUAT] = euler_to_quat(*x[EULER])
    s[dynamics.OMEGA] = x[OMEGA]
    thrusts = np.linalg.pinv(params.mixer()) @ (u + np.array([params.mass * params.g, 0, 0, 0]))
    d = np.empty(dynamics.STATE_SIZE)
    dynamics.derivative(s, thrusts, np.zeros(3), np.zeros(3), dynamics.pack(params, site_height), d)
    out = np.empty(N_STATES)
    out[OMEGA] = d[dynamics.OMEGA]
    out[VEL] = d[dynamics.VEL]
    out[EULER] = euler_rates(x[6], x[7], x[OMEGA])
    out[POS] = euler_to_dcm(*x[EULER]) @ x[VEL]
    return out


def hover_model(params: MulticopterParams) -> tuple[np.ndarray, np.ndarray]:
    """Analytic (A, B) of the hover linearization."""
    A = np.zeros((N_STATES, N_STATES))
    A[3, 7] = -params.g  # v_x' = -g θ
    A[4, 6] = params.g   # v_y' = +g φ
    A[EULER, OMEGA] = np.eye(3)
    A[POS, VEL] = np.eye(3)
    B = np.zeros((N_STATES, N_INPUTS))
    B[5, 0] = -1.0 / params.mass
    B[0, 1], B[1, 2], B[2, 3] = 1.0 / np.asarray(params.inertia)
    return A, B


def numeric_jacobians(params: MulticopterParams, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) by central differences of :func:`f12` at hover."""
    x0, u0 = np.zeros(N_STATES), np.zeros(N_INPUTS)
    A = np.column_stack([(f12(x0 + eps * e, u0, params) - f12(x0 - eps * e, u0, params)) / (2 * eps)
                         for e in np.eye(N_STATES)])
    B = np.column_stack([(f12(x0, u0 + eps * e, params) - f12(x0, u0 - eps * e, params)) / (2 * eps)
                         for e in np.eye(N_INPUTS)])
    return A, B


def controllability_rank(A: np.ndarray, B: np.ndarray) -> int:
    n = A.shape[0]
    blocks = [B]
    for _ in range(n - 1):
        blocks.append(A @ blocks[-1])
    return int(np.linalg.matrix_rank(np.hstack(blocks)))

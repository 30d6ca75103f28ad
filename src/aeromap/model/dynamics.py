"""Nonlinear rigid-body dynamics of a multicopter (Newton-Euler, thesis 4.3, corrected).

State (13): ``pos_ned`` (3, m), ``vel_body`` (3, m/s, FRD), ``quat`` (4, body->NED,
scalar first), ``omega_body`` (3, rad/s). Inputs: rotor thrusts (N), wind velocity
(NED, m/s), disturbance torque (body, N m).

    pos' = C v_b
    v_b' = (F_thrust + F_drag) / m + C^T g_ned - omega x v_b
    q'   = 1/2 q ⊗ (0, omega)
    omega' = I^-1 (tau - omega x I omega)

with F_drag = -1/2 rho C_D S ⊙ v_a |v_a|, v_a = v_b - C^T v_wind (eq. 4.16-4.17) and
rho = rho0 exp(-decay (h0 - d)) (eq. 4.18). The Coriolis terms and the ω̇_z bracket follow
eq. 4.13 (the typos of 4.12/4.23 fixed); attitude is integrated as a quaternion.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from aeromap.model.params import MulticopterParams

POS, VEL, QUAT, OMEGA = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13)
STATE_SIZE = 13


def pack(params: MulticopterParams, site_height: float) -> np.ndarray:
    """Parameters as a flat float array for the compiled kernels."""
    mix = params.mixer()
    return np.concatenate([[params.mass, params.g, params.rho0, params.density_decay, site_height,
                            params.drag_coefficient], params.inertia, params.drag_area, mix.ravel()])


@nb.njit(cache=True, inline="always")
def quat_dcm(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    C = np.empty((3, 3))
    C[0, 0] = 1 - 2 * (y * y + z * z)
    C[0, 1] = 2 * (x * y - w * z)
    C[0, 2] = 2 * (x * z + w * y)
    C[1, 0] = 2 * (x * y + w * z)
    C[1, 1] = 1 - 2 * (x * x + z * z)
    C[1, 2] = 2 * (y * z - w * x)
    C[2, 0] = 2 * (x * z - w * y)
    C[2, 1] = 2 * (y * z + w * x)
    C[2, 2] = 1 - 2 * (x * x + y * y)
    return C


@nb.njit(cache=True)
def derivative(s, thrusts, wind_ned, torque_dist, p, out):
    """State derivative into ``out``; returns body specific force (3,) and angular acceleration (3,)."""
    m, g, rho0, decay, h0, cd = p[0], p[1], p[2], p[3], p[4], p[5]
    inertia = p[6:9]
    area = p[9:12]
    n_rot = (len(p) - 12) // 4
    mix = p[12:].reshape(4, n_rot)
    q = s[6:10]
    v = s[3:6]
    w = s[10:13]
    C = quat_dcm(q)
    wind_b = C.T @ wind_ned
    rho = rho0 * np.exp(-decay * (h0 - s[2]))
    force = np.zeros(3)
    for i in range(3):
        va = v[i] - wind_b[i]
        force[i] = -0.5 * rho * cd * area[i] * va * abs(va)
    u = mix @ thrusts
    force[2] -= u[0]
    specific = force / m
    g_b = C.T @ np.array([0.0, 0.0, g])
    # pos' = C v
    vn = C @ v
    out[0], out[1], out[2] = vn[0], vn[1], vn[2]
    out[3] = specific[0] + g_b[0] - (w[1] * v[2] - w[2] * v[1])
    out[4] = specific[1] + g_b[1] - (w[2] * v[0] - w[0] * v[2])
    out[5] = specific[2] + g_b[2] - (w[0] * v[1] - w[1] * v[0])
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    out[6] = 0.5 * (-qx * w[0] - qy * w[1] - qz * w[2])
    out[7] = 0.5 * (qw * w[0] + qy * w[2] - qz * w[1])
    out[8] = 0.5 * (qw * w[1] - qx * w[2] + qz * w[0])
    out[9] = 0.5 * (qw * w[2] + qx * w[1] - qy * w[0])
    tau0 = u[1] + torque_dist[0]
    tau1 = u[2] + torque_dist[1]
    tau2 = u[3] + torque_dist[2]
    out[10] = (tau0 - (inertia[2] - inertia[1]) * w[1] * w[2]) / inertia[0]
    out[11] = (tau1 - (inertia[0] - inertia[2]) * w[2] * w[0]) / inertia[1]
    out[12] = (tau2 - (inertia[1] - inertia[0]) * w[0] * w[1]) / inertia[2]
    return specific, out[10:13].copy()


@nb.njit(cache=True)
def rk4_step(s, dt, thrusts, wind_ned, torque_dist, p):
    """One classical Runge-Kutta step with inputs held; the quaternion is renormalized."""
    k1 = np.empty(STATE_SIZE)
    k2 = np.empty(STATE_SIZE)
    k3 = np.empty(STATE_SIZE)
    k4 = np.empty(STATE_SIZE)
    derivative(s, thrusts, wind_ned, torque_dist, p, k1)
    derivative(s + 0.5 * dt * k1, thrusts, wind_ned, torque_dist, p, k2)
    derivative(s + 0.5 * dt * k2, thrusts, wind_ned, torque_dist, p, k3)
    derivative(s + dt * k3, thrusts, wind_ned, torque_dist, p, k4)
    out = s + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    out[6:10] /= np.sqrt(np.sum(out[6:10] ** 2))
    return out


def hover_state(pos_ned=(0.0, 0.0, -50.0), yaw: float = 0.0) -> np.ndarray:
    s = np.zeros(STATE_SIZE)
    s[POS] = pos_ned
    s[QUAT] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    return s

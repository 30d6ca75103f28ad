"""Strapdown inertial mechanization on the WGS84 ellipsoid (compiled kernels).

Nominal state: geodetic position (lat, lon rad; h m, ellipsoidal), velocity in the local
NED frame (m/s), attitude as the DCM C_body_to_ned. One step integrates two IMU samples
(gyro rate rad/s and specific force m/s², body FRD axes, biases removed by the caller's
estimates) over dt with Earth rotation, transport rate, Coriolis and normal gravity
(Somigliana with the free-air height term). Attitude is updated with exact Rodrigues
rotations for the body increment and the navigation-frame rotation; velocity uses the
specific force rotated to the middle of the step, where both the body (first-order
sculling term) and the NED frame have turned by half their step.
"""

from __future__ import annotations

import numpy as np
from numba import njit

WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3
OMEGA_IE = 7.292115e-5  # rad/s
GM = 3.986004418e14


@njit(cache=True)
def radii(lat):
    """(R_N meridian, R_E prime vertical) radii of curvature (m)."""
    s2 = np.sin(lat) ** 2
    d = 1.0 - WGS84_E2 * s2
    return WGS84_A * (1.0 - WGS84_E2) / d ** 1.5, WGS84_A / np.sqrt(d)


@njit(cache=True)
def gravity(lat, h):
    """Normal gravity magnitude (m/s², positive down) at geodetic latitude and height."""
    s2 = np.sin(lat) ** 2
    g0 = 9.7803253359 * (1.0 + 0.00193185265241 * s2) / np.sqrt(1.0 - WGS84_E2 * s2)
    return g0 * (1.0 - 2.0 * h / WGS84_A * (1.0 + 1.0 / 298.257223563 + 0.00344978600308
                                             - 2.0 * 1.0 / 298.257223563 * s2) + 3.0 * h * h / WGS84_A ** 2)


@njit(cache=True)
def skew(v):
    m = np.zeros((3, 3))
    m[0, 1] = -v[2]
    m[0, 2] = v[1]
    m[1, 0] = v[2]
    m[1, 2] = -v[0]
    m[2, 0] = -v[1]
    m[2, 1] = v[0]
    return m


@njit(cache=True)
def rodrigues(rv):
    """Rotation matrix exp([rv×]) of a rotation vector (rad)."""
    angle = np.sqrt(rv[0] ** 2 + rv[1] ** 2 + rv[2] ** 2)
    K = skew(rv)
    if angle < 1e-9:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(angle) / angle * K + (1.0 - np.cos(angle)) / angle ** 2 * K @ K


@njit(cache=True)
def rates(lat, h, vel):
    """(ω_ie^n, ω_en^n) Earth and transport rates in NED (rad/s)."""
    rn, re = radii(lat)
    w_ie = np.array([OMEGA_IE * np.cos(lat), 0.0, -OMEGA_IE * np.sin(lat)])
    w_en = np.array([vel[1] / (re + h), -vel[0] / (rn + h), -vel[1] * np.tan(lat) / (re + h)])
    return w_ie, w_en


@njit(cache=True)
def mechanize(pos, vel, C, gyro0, gyro1, acc0, acc1, dt):
    """One strapdown step in place; returns the specific force in NED (m/s²) of the step.

    ``pos`` = (lat, lon, h), ``vel`` NED, ``C`` body->NED; gyro/acc are the two bias-corrected
    samples bounding the step (trapezoidal increments).
    """
    dtheta = 0.5 * (gyro0 + gyro1) * dt
    dv_body = 0.5 * (acc0 + acc1) * dt
    dv_body = dv_body + 0.5 * np.cross(dtheta, dv_body)  # rotation of the velocity increment
    w_ie, w_en = rates(pos[0], pos[2], vel)
    dv_ned = C @ dv_body
    f_ned = (dv_ned - 0.5 * np.cross((w_ie + w_en) * dt, dv_ned)) / dt  # C at mid-step: the NED frame turns too
    g = gravity(pos[0], pos[2])
    cor = np.cross(2.0 * w_ie + w_en, vel)
    v_old = vel.copy()
    vel[0] += (f_ned[0] - cor[0]) * dt
    vel[1] += (f_ned[1] - cor[1]) * dt
    vel[2] += (f_ned[2] - cor[2] + g) * dt
    rn, re = radii(pos[0])
    vm = 0.5 * (v_old + vel)
    h_mid = pos[2] - 0.5 * vm[2] * dt
    lat_mid = pos[0] + 0.5 * vm[0] / (rn + h_mid) * dt
    pos[0] += vm[0] / (rn + h_mid) * dt
    pos[1] += vm[1] / ((re + h_mid) * np.cos(lat_mid)) * dt
    pos[2] -= vm[2] * dt
    C[:, :] = rodrigues(-(w_ie + w_en) * dt) @ C @ rodrigues(dtheta)
    return f_ned


@njit(cache=True)
def orthonormalize(C):
    """Nearest rotation (one symmetric correction step), in place."""
    E = C @ C.T - np.eye(3)
    C[:, :] = C - 0.5 * E @ C


@njit(cache=True)
def apply_position_correction(pos, dp_ned):
    rn, re = radii(pos[0])
    pos[0] += dp_ned[0] / (rn + pos[2])
    pos[1] += dp_ned[1] / ((re + pos[2]) * np.cos(pos[0]))
    pos[2] -= dp_ned[2]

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

from aeromap.frames import NORMAL_GRAVITY_EQUATOR, NORMAL_GRAVITY_K, OMEGA_EARTH, WGS84_A, WGS84_E2, WGS84_F, WGS84_M

OMEGA_IE = OMEGA_EARTH  # rad/s (the strapdown literature's name)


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
    g0 = NORMAL_GRAVITY_EQUATOR * (1.0 + NORMAL_GRAVITY_K * s2) / np.sqrt(1.0 - WGS84_E2 * s2)
    return g0 * (1.0 - 2.0 * h / WGS84_A * (1.0 + WGS84_F + WGS84_M - 2.0 * WGS84_F * s2) + 3.0 * h * h / WGS84_A ** 2)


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
def rotation_terms(x, y, z):
    """The nine entries (row-major) of exp([(x, y, z)×]), a rotation vector in rad, as scalars."""
    angle2 = x * x + y * y + z * z
    if angle2 < 1e-18:
        a, b = 1.0, 0.5
    else:
        angle = np.sqrt(angle2)
        a, b = np.sin(angle) / angle, (1.0 - np.cos(angle)) / angle2
    return (1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z,
            a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z,
            -a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y))


@njit(cache=True)
def rodrigues(rv):
    """Rotation matrix exp([rv×]) of a rotation vector (rad)."""
    r = rotation_terms(rv[0], rv[1], rv[2])
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = r[0], r[1], r[2]
    R[1, 0], R[1, 1], R[1, 2] = r[3], r[4], r[5]
    R[2, 0], R[2, 1], R[2, 2] = r[6], r[7], r[8]
    return R


@njit(cache=True)
def euler_dcm(roll, pitch, yaw):
    """ZYX Euler angles (rad) -> C_body_to_ned (the compiled twin of :func:`aeromap.frames.euler_to_dcm`)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                     [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                     [-sp, sr * cp, cr * cp]])


@njit(cache=True)
def mul33(A, B):
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@njit(cache=True)
def mul3(A, v):
    return np.array([A[0, 0] * v[0] + A[0, 1] * v[1] + A[0, 2] * v[2],
                     A[1, 0] * v[0] + A[1, 1] * v[1] + A[1, 2] * v[2],
                     A[2, 0] * v[0] + A[2, 1] * v[1] + A[2, 2] * v[2]])


@njit(cache=True)
def cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def rates(lat, h, vel):
    """(ω_ie^n, ω_en^n) Earth and transport rates in NED (rad/s)."""
    rn, re = radii(lat)
    w_ie = np.array([OMEGA_IE * np.cos(lat), 0.0, -OMEGA_IE * np.sin(lat)])
    w_en = np.array([vel[1] / (re + h), -vel[0] / (rn + h), -vel[1] * np.tan(lat) / (re + h)])
    return w_ie, w_en


@njit(cache=True)
def mechanize(pos, vel, C, gyro0, gyro1, acc0, acc1, bg, ba, dt):
    """One strapdown step in place; returns the specific force in NED (m/s²) of the step.

    ``pos`` = (lat, lon, h), ``vel`` NED, ``C`` body->NED; gyro/acc are the two samples bounding
    the step (trapezoidal increments), ``bg``/``ba`` the bias estimates removed from them. Written with scalars: this runs once
    per IMU sample and temporaries would cost more than the arithmetic.
    """
    tx = (0.5 * (gyro0[0] + gyro1[0]) - bg[0]) * dt
    ty = (0.5 * (gyro0[1] + gyro1[1]) - bg[1]) * dt
    tz = (0.5 * (gyro0[2] + gyro1[2]) - bg[2]) * dt
    ux = (0.5 * (acc0[0] + acc1[0]) - ba[0]) * dt
    uy = (0.5 * (acc0[1] + acc1[1]) - ba[1]) * dt
    uz = (0.5 * (acc0[2] + acc1[2]) - ba[2]) * dt
    # rotation of the velocity increment during the step (first-order sculling)
    ux, uy, uz = ux + 0.5 * (ty * uz - tz * uy), uy + 0.5 * (tz * ux - tx * uz), uz + 0.5 * (tx * uy - ty * ux)
    lat, h = pos[0], pos[2]
    vn, ve, vd = vel[0], vel[1], vel[2]
    sl, cl = np.sin(lat), np.cos(lat)
    d = 1.0 - WGS84_E2 * sl * sl
    rn, re = WGS84_A * (1.0 - WGS84_E2) / d ** 1.5, WGS84_A / np.sqrt(d)
    ie_n, ie_d = OMEGA_IE * cl, -OMEGA_IE * sl
    en_n, en_e, en_d = ve / (re + h), -vn / (rn + h), -ve * sl / cl / (re + h)
    in_n, in_e, in_d = ie_n + en_n, en_e, ie_d + en_d
    an = C[0, 0] * ux + C[0, 1] * uy + C[0, 2] * uz
    ae = C[1, 0] * ux + C[1, 1] * uy + C[1, 2] * uz
    ad = C[2, 0] * ux + C[2, 1] * uy + C[2, 2] * uz
    # C at mid-step: the NED frame turns by half its step too
    hx, hy, hz = 0.5 * in_n * dt, 0.5 * in_e * dt, 0.5 * in_d * dt
    fn = (an - (hy * ad - hz * ae)) / dt
    fe = (ae - (hz * an - hx * ad)) / dt
    fd = (ad - (hx * ae - hy * an)) / dt
    g = gravity(lat, h)
    cx, cy, cz = 2.0 * ie_n + en_n, en_e, 2.0 * ie_d + en_d
    vel[0] = vn + (fn - (cy * vd - cz * ve)) * dt
    vel[1] = ve + (fe - (cz * vn - cx * vd)) * dt
    vel[2] = vd + (fd - (cx * ve - cy * vn) + g) * dt
    mn, me, md = 0.5 * (vn + vel[0]), 0.5 * (ve + vel[1]), 0.5 * (vd + vel[2])
    h_mid = h - 0.5 * md * dt
    lat_mid = lat + 0.5 * mn / (rn + h_mid) * dt
    pos[0] = lat + mn / (rn + h_mid) * dt
    pos[1] += me / ((re + h_mid) * np.cos(lat_mid)) * dt
    pos[2] = h - md * dt
    theta = np.empty(3)
    theta[0], theta[1], theta[2] = tx, ty, tz
    nav = np.empty(3)
    nav[0], nav[1], nav[2] = -in_n * dt, -in_e * dt, -in_d * dt
    C[:, :] = mul33(rodrigues(nav), mul33(C, rodrigues(theta)))
    f = np.empty(3)
    f[0], f[1], f[2] = fn, fe, fd
    return f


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

"""Coordinate frames and rotations: the one place aeromap converts them.

Conventions:

- Geodetic: WGS84 latitude/longitude in **radians**, ellipsoidal height in m
  (``lat``, ``lon``, ``h``); ``*_deg`` names say degrees.
- ECEF: WGS84 Earth-centred Earth-fixed, m (``pos_ecef``).
- Local tangent plane: North-East-Down at a reference point (``pos_ned``).
- Body: Forward-Right-Down (FRD).
- Attitude: ZYX Euler angles (yaw ψ about z, then pitch θ about y, then roll φ
  about x) in radians; ``C_body_to_ned`` maps body vectors into NED:
  ``v_ned = C_body_to_ned @ v_body``; quaternions are scalar first
  ``(w, x, y, z)``, Hamilton convention, and represent the same rotation.

All functions are vectorized over a leading axis; shapes ``(..., 3)`` and
``(..., 3, 3)``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
OMEGA_EARTH = 7.292115e-5  # rad/s, WGS84 rotation rate of the Earth
NORMAL_GRAVITY_EQUATOR = 9.7803253359  # m/s², WGS84 normal gravity at the equator (Somigliana)
NORMAL_GRAVITY_K = 0.00193185265241  # Somigliana's constant k = b·γ_p / (a·γ_e) − 1
WGS84_M = 0.00344978600308  # ω² a² b / GM, for the free-air height term of normal gravity
STANDARD_GRAVITY = 9.80665  # m/s², the unit "g" of accelerometer data sheets and logs


@lru_cache(maxsize=4)
def _transformer(src: str, dst: str):
    from pyproj import Transformer

    return Transformer.from_crs(src, dst, always_xy=True)


def geodetic_to_ecef(lat, lon, h):
    """WGS84 geodetic (rad, rad, m) -> ECEF (m), shape (..., 3). Closed form."""
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    h = np.asarray(h, dtype=np.float64)
    sin_lat = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * sin_lat
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(pos_ecef):
    """ECEF (m), shape (..., 3) -> WGS84 (lat rad, lon rad, h m), via pyproj (exact to < 1 mm)."""
    pos_ecef = np.asarray(pos_ecef, dtype=np.float64)
    lon_deg, lat_deg, h = _transformer("EPSG:4978", "EPSG:4979").transform(
        pos_ecef[..., 0], pos_ecef[..., 1], pos_ecef[..., 2])
    return np.radians(lat_deg), np.radians(lon_deg), np.asarray(h, dtype=np.float64)


def C_ecef_to_ned(lat0, lon0):
    """Rotation matrix taking ECEF vectors into NED at (lat0, lon0) (rad); (..., 3, 3) for arrays."""
    sl, cl = np.sin(lat0), np.cos(lat0)
    so, co = np.sin(lon0), np.cos(lon0)
    return np.stack([np.stack([-sl * co, -sl * so, cl], -1),
                     np.stack([-so, co, np.zeros_like(sl)], -1),
                     np.stack([-cl * co, -cl * so, -sl], -1)], -2)


def ecef_to_ned(pos_ecef, lat0, lon0, h0):
    """ECEF points (m) -> NED (m) relative to the reference (lat0, lon0 rad, h0 m)."""
    origin = geodetic_to_ecef(lat0, lon0, h0)
    return (np.asarray(pos_ecef, dtype=np.float64) - origin) @ C_ecef_to_ned(lat0, lon0).T


def ned_to_ecef(pos_ned, lat0, lon0, h0):
    """NED (m) relative to (lat0, lon0 rad, h0 m) -> ECEF points (m)."""
    origin = geodetic_to_ecef(lat0, lon0, h0)
    return np.asarray(pos_ned, dtype=np.float64) @ C_ecef_to_ned(lat0, lon0) + origin


def geodetic_to_ned(lat, lon, h, lat0, lon0, h0):
    """Geodetic (rad, rad, m) -> NED (m) at the reference (lat0, lon0, h0)."""
    return ecef_to_ned(geodetic_to_ecef(lat, lon, h), lat0, lon0, h0)


def ned_to_geodetic(pos_ned, lat0, lon0, h0):
    """NED (m) at the reference (lat0, lon0, h0) -> geodetic (lat rad, lon rad, h m)."""
    return ecef_to_geodetic(ned_to_ecef(pos_ned, lat0, lon0, h0))


def euler_to_dcm(roll, pitch, yaw):
    """ZYX Euler angles (rad) -> C_body_to_ned, shape (..., 3, 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.stack([
        np.stack([cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy], axis=-1),
        np.stack([cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy], axis=-1),
        np.stack([-sp, sr * cp, cr * cp], axis=-1),
    ], axis=-2)


def dcm_to_euler(C_body_to_ned):
    """C_body_to_ned (..., 3, 3) -> (roll, pitch, yaw) in rad; yaw in (-π, π]."""
    C = np.asarray(C_body_to_ned, dtype=np.float64)
    roll = np.arctan2(C[..., 2, 1], C[..., 2, 2])
    pitch = -np.arcsin(np.clip(C[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(C[..., 1, 0], C[..., 0, 0])
    return roll, pitch, yaw


def euler_to_quat(roll, pitch, yaw):
    """ZYX Euler angles (rad) -> unit quaternion (w, x, y, z), shape (..., 4)."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    return np.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], axis=-1)


def quat_to_dcm(q):
    """Quaternion (w, x, y, z) (..., 4), normalized here -> rotation matrix (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def quat_to_euler(q):
    """Quaternion (w, x, y, z) -> ZYX Euler angles (roll, pitch, yaw) in rad."""
    return dcm_to_euler(quat_to_dcm(q))


def dcm_to_quat(C):
    """Rotation matrix (..., 3, 3) -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    C = np.asarray(C, dtype=np.float64)
    tr = np.trace(C, axis1=-2, axis2=-1)
    diag = np.stack([tr, C[..., 0, 0], C[..., 1, 1], C[..., 2, 2]], axis=-1)
    pick = np.argmax(diag, axis=-1)
    q = np.empty(C.shape[:-2] + (4,))
    s = np.sqrt(np.maximum(1.0 + 2.0 * np.take_along_axis(diag, pick[..., None], -1)[..., 0] - tr, 1e-300))
    c = [C[..., 2, 1] - C[..., 1, 2], C[..., 0, 2] - C[..., 2, 0], C[..., 1, 0] - C[..., 0, 1],
         C[..., 0, 1] + C[..., 1, 0], C[..., 0, 2] + C[..., 2, 0], C[..., 1, 2] + C[..., 2, 1]]
    cases = [
        np.stack([s / 2, c[0] / (2 * s), c[1] / (2 * s), c[2] / (2 * s)], axis=-1),
        np.stack([c[0] / (2 * s), s / 2, c[3] / (2 * s), c[4] / (2 * s)], axis=-1),
        np.stack([c[1] / (2 * s), c[3] / (2 * s), s / 2, c[5] / (2 * s)], axis=-1),
        np.stack([c[2] / (2 * s), c[4] / (2 * s), c[5] / (2 * s), s / 2], axis=-1),
    ]
    for k in range(4):
        mask = pick == k
        q[mask] = cases[k][mask]
    return np.where(q[..., :1] < 0, -q, q)


def quat_multiply(p, q):
    """Hamilton product p ⊗ q of quaternions (w, x, y, z)."""
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], axis=-1)


def quat_conjugate(q):
    """Inverse of a unit quaternion (w, x, y, z)."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def rotvec_to_quat(rotvec):
    """Rotation vector (axis × angle, rad) (..., 3) -> unit quaternion (w, x, y, z)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = angle / 2
    # sin(half)/angle with its series near zero
    k = np.where(angle > 1e-8, np.sin(half) / np.where(angle > 1e-8, angle, 1.0), 0.5 - angle**2 / 48)
    return np.concatenate([np.cos(half), rotvec * k], axis=-1)


def wrap_angle(angle):
    """Angles (rad) wrapped to (-π, π]."""
    return -((-np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi)

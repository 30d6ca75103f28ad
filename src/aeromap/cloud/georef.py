"""Georeferencing: each return at its own firing time.

    p_ned = pos_ned(t) + C_body_to_ned(t) · (C_lidar_to_body · p_lidar + lever_arm_lidar)

with the trajectory interpolated at every point time: position linearly, attitude by
quaternion slerp.

Scan angle as LAS defines it: the angle of the emitted pulse from the vertical of the data's
frame (0 = nadir, down), with the aircraft's attitude, negative to the left of the direction
of flight. The pulse direction is the beam's: its elevation, and the point's azimuth (a spinning
lidar's beam offsets are vertical, so the point's own direction would be off by the offset
over the range near the sensor); its magnitude is the full angle
from nadir (0..180°), its sign that of the pulse's component along the body's right axis
projected on the horizontal.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from aeromap import frames


@nb.njit(cache=True, parallel=True)
def _georef(t, xyz, t_traj, pos, quat, R, lever, out, el, scan_deg):
    n_traj = len(t_traj)
    for j in nb.prange(len(t)):
        i = np.searchsorted(t_traj, t[j]) - 1
        i = min(max(i, 0), n_traj - 2)
        f = (t[j] - t_traj[i]) / (t_traj[i + 1] - t_traj[i])
        f = min(max(f, 0.0), 1.0)
        q0, q1 = quat[i], quat[i + 1]
        dot = q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3]
        sgn = 1.0
        if dot < 0:
            dot, sgn = -dot, -1.0
        if dot > 0.9995:
            a, b = 1.0 - f, f * sgn
        else:
            th = np.arccos(min(dot, 1.0))
            a = np.sin((1 - f) * th) / np.sin(th)
            b = sgn * np.sin(f * th) / np.sin(th)
        w = a * q0[0] + b * q1[0]
        x = a * q0[1] + b * q1[1]
        y = a * q0[2] + b * q1[2]
        z = a * q0[3] + b * q1[3]
        nq = 1.0 / np.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w * nq, x * nq, y * nq, z * nq
        px, py, pz = xyz[j, 0], xyz[j, 1], xyz[j, 2]
        b0 = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + lever[0]
        b1 = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + lever[1]
        b2 = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + lever[2]
        out[j, 0] = pos[i, 0] * (1 - f) + pos[i + 1, 0] * f + (1 - 2 * (y * y + z * z)) * b0 \
            + 2 * (x * y - w * z) * b1 + 2 * (x * z + w * y) * b2
        out[j, 1] = pos[i, 1] * (1 - f) + pos[i + 1, 1] * f + 2 * (x * y + w * z) * b0 \
            + (1 - 2 * (x * x + z * z)) * b1 + 2 * (y * z - w * x) * b2
        out[j, 2] = pos[i, 2] * (1 - f) + pos[i + 1, 2] * f + 2 * (x * z - w * y) * b0 \
            + 2 * (y * z + w * x) * b1 + (1 - 2 * (x * x + y * y)) * b2
        if len(scan_deg):
            rho = np.sqrt(px * px + py * py)  # the beam's azimuth is the point's: its offset shifts z only
            ce, se = np.cos(el[j]), np.sin(el[j])
            ux, uy, uz = (ce * px / rho, ce * py / rho, se) if rho > 0 else (0.0, 0.0, se)  # beam, lidar frame
            v0 = R[0, 0] * ux + R[0, 1] * uy + R[0, 2] * uz
            v1 = R[1, 0] * ux + R[1, 1] * uy + R[1, 2] * uz
            v2 = R[2, 0] * ux + R[2, 1] * uy + R[2, 2] * uz
            dn = (1 - 2 * (y * y + z * z)) * v0 + 2 * (x * y - w * z) * v1 + 2 * (x * z + w * y) * v2
            de = 2 * (x * y + w * z) * v0 + (1 - 2 * (x * x + z * z)) * v1 + 2 * (y * z - w * x) * v2
            dd = 2 * (x * z - w * y) * v0 + 2 * (y * z + w * x) * v1 + (1 - 2 * (x * x + y * y)) * v2
            right_n, right_e = 2 * (x * y - w * z), 1 - 2 * (x * x + z * z)  # body y axis in NED
            angle = np.arccos(min(max(dd, -1.0), 1.0)) * (180.0 / np.pi)
            scan_deg[j] = -angle if dn * right_n + de * right_e < 0 else angle


def georeference(t, xyz_lidar, t_traj, pos_ned, rpy, C_lidar_to_body, lever_arm_body, *, elevation=None):
    """Points (n, 3) in the lidar frame at times ``t`` -> NED (m), along a trajectory.

    ``t_traj`` (sorted), ``pos_ned`` (m, n_traj x 3) and ``rpy`` (rad, n_traj x 3) of the body origin.
    With the beams' ``elevation`` (rad, above the lidar's x-y plane; the beam's azimuth is the
    point's, as for a spinning lidar whose beam offsets are vertical) returns
    ``(points, scan_angle_deg)`` (LAS scan angle, see the module).
    """
    quat = frames.euler_to_quat(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    out = np.empty((len(t), 3))
    with_scan = elevation is not None
    scan = np.empty(len(t) if with_scan else 0)
    el = np.ascontiguousarray(elevation) if with_scan else np.empty(0, np.float32)
    _georef(np.asarray(t, np.float64), np.ascontiguousarray(xyz_lidar, np.float64),
            np.asarray(t_traj, np.float64), np.ascontiguousarray(pos_ned, np.float64), np.ascontiguousarray(quat),
            np.ascontiguousarray(C_lidar_to_body, np.float64), np.asarray(lever_arm_body, np.float64), out,
            el, scan)
    return (out, scan) if with_scan else out


def scan_angle_deg(azimuth, elevation, C_lidar_to_frame, down, right) -> np.ndarray:
    """LAS scan angle (deg) of beams (rad, lidar frame) for a static pose: the angle of each
    pulse from ``down`` (unit vector of the data frame), signed by its component along the
    horizontal part of ``right`` (the platform's right axis in the data frame)."""
    ce = np.cos(elevation)
    u = np.stack([ce * np.cos(azimuth), -ce * np.sin(azimuth), np.sin(elevation)], 1) @ np.asarray(C_lidar_to_frame).T
    down = np.asarray(down, np.float64)
    right = np.asarray(right, np.float64)
    right = right - down * (right @ down)
    angle = np.degrees(np.arccos(np.clip(u @ down, -1.0, 1.0)))
    return np.where(u @ right < 0, -angle, angle)

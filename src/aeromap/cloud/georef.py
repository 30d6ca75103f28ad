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

from dataclasses import dataclass

import numba as nb
import numpy as np

from aeromap import frames


BLOCK = 4096  # points per parallel work item: the trajectory interval is searched once per block


@nb.njit(cache=True, inline="always")
def searchsorted_near(a, v, k):
    """``np.searchsorted(a, v)`` (left) for sorted ``a``, checking first the previous answer ``k``
    and the next one (successive values close together: no search most of the time)."""
    n = len(a)
    if 0 <= k <= n and (k == 0 or a[k - 1] < v) and (k == n or v <= a[k]):
        return k
    if 0 <= k < n and a[k] < v and (k + 1 == n or v <= a[k + 1]):
        return k + 1
    return np.searchsorted(a, v)


@nb.njit(cache=True, parallel=True)
def _georef(t, x, y, z, t_traj, pos, quat, R, lever, out, el, scan_deg, cos_el, sin_el, left):
    n_traj = len(t_traj)
    with_scan = len(scan_deg) > 0
    for block in nb.prange((len(t) + BLOCK - 1) // BLOCK):
        start, end = block * BLOCK, min(len(t), (block + 1) * BLOCK)
        # the library calls (cos, sin, arccos) in loops of their own: inside the main loop every
        # call would spill its many live registers
        if with_scan:
            for j in range(start, end):
                cos_el[j], sin_el[j] = np.cos(el[j]), np.sin(el[j])
        k = -1
        for j in range(start, end):
            k = searchsorted_near(t_traj, t[j], k)
            i = min(max(k - 1, 0), n_traj - 2)
            f = (t[j] - t_traj[i]) / (t_traj[i + 1] - t_traj[i])
            f = min(max(f, 0.0), 1.0)
            dot = quat[i, 0] * quat[i + 1, 0] + quat[i, 1] * quat[i + 1, 1] + quat[i, 2] * quat[i + 1, 2] \
                + quat[i, 3] * quat[i + 1, 3]
            sgn = 1.0
            if dot < 0:
                dot, sgn = -dot, -1.0
            if dot > 0.9995:
                a, b = 1.0 - f, f * sgn
            else:
                th = np.arccos(min(dot, 1.0))
                a = np.sin((1 - f) * th) / np.sin(th)
                b = sgn * np.sin(f * th) / np.sin(th)
            w = a * quat[i, 0] + b * quat[i + 1, 0]
            qx = a * quat[i, 1] + b * quat[i + 1, 1]
            qy = a * quat[i, 2] + b * quat[i + 1, 2]
            qz = a * quat[i, 3] + b * quat[i + 1, 3]
            nq = 1.0 / np.sqrt(w * w + qx * qx + qy * qy + qz * qz)
            w, qx, qy, qz = w * nq, qx * nq, qy * nq, qz * nq
            px, py, pz = np.float64(x[j]), np.float64(y[j]), np.float64(z[j])
            b0 = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + lever[0]
            b1 = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + lever[1]
            b2 = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + lever[2]
            out[j, 0] = pos[i, 0] * (1 - f) + pos[i + 1, 0] * f + (1 - 2 * (qy * qy + qz * qz)) * b0 \
                + 2 * (qx * qy - w * qz) * b1 + 2 * (qx * qz + w * qy) * b2
            out[j, 1] = pos[i, 1] * (1 - f) + pos[i + 1, 1] * f + 2 * (qx * qy + w * qz) * b0 \
                + (1 - 2 * (qx * qx + qz * qz)) * b1 + 2 * (qy * qz - w * qx) * b2
            out[j, 2] = pos[i, 2] * (1 - f) + pos[i + 1, 2] * f + 2 * (qx * qz - w * qy) * b0 \
                + 2 * (qy * qz + w * qx) * b1 + (1 - 2 * (qx * qx + qy * qy)) * b2
            if with_scan:
                rho = np.sqrt(px * px + py * py)  # the beam's azimuth is the point's: its offset shifts z only
                ce, se = cos_el[j], sin_el[j]
                ux, uy, uz = (ce * px / rho, ce * py / rho, se) if rho > 0 else (0.0, 0.0, se)  # beam, lidar frame
                v0 = R[0, 0] * ux + R[0, 1] * uy + R[0, 2] * uz
                v1 = R[1, 0] * ux + R[1, 1] * uy + R[1, 2] * uz
                v2 = R[2, 0] * ux + R[2, 1] * uy + R[2, 2] * uz
                dn = (1 - 2 * (qy * qy + qz * qz)) * v0 + 2 * (qx * qy - w * qz) * v1 + 2 * (qx * qz + w * qy) * v2
                de = 2 * (qx * qy + w * qz) * v0 + (1 - 2 * (qx * qx + qz * qz)) * v1 + 2 * (qy * qz - w * qx) * v2
                dd = 2 * (qx * qz - w * qy) * v0 + 2 * (qy * qz + w * qx) * v1 + (1 - 2 * (qx * qx + qy * qy)) * v2
                right_n, right_e = 2 * (qx * qy - w * qz), 1 - 2 * (qx * qx + qz * qz)  # body y axis in NED
                scan_deg[j] = min(max(dd, -1.0), 1.0)  # cosine from nadir, the angle below
                left[j] = dn * right_n + de * right_e < 0
        if with_scan:
            for j in range(start, end):
                angle = np.arccos(scan_deg[j]) * (180.0 / np.pi)
                scan_deg[j] = -angle if left[j] else angle


@dataclass(frozen=True)
class PoseTrack:
    """A trajectory prepared for :func:`georeference_along`: sorted times ``t`` (GPS s), body-origin
    positions ``pos_ned`` (m, n x 3) and attitudes as quaternions ``quat`` (body -> NED, n x 4)."""

    t: np.ndarray
    pos_ned: np.ndarray
    quat: np.ndarray

    @classmethod
    def from_euler(cls, t, pos_ned, rpy) -> "PoseTrack":
        """From ZYX Euler angles ``rpy`` (rad, n x 3)."""
        rpy = np.asarray(rpy, np.float64)
        quat = frames.euler_to_quat(rpy[:, 0], rpy[:, 1], rpy[:, 2])
        return cls(np.ascontiguousarray(t, np.float64), np.ascontiguousarray(pos_ned, np.float64),
                   np.ascontiguousarray(quat, np.float64))


def georeference(t, xyz_lidar, t_traj, pos_ned, rpy, C_lidar_to_body, lever_arm_body, *, elevation=None):
    """Points (n, 3) in the lidar frame at times ``t`` -> NED (m), along a trajectory.

    ``t_traj`` (sorted), ``pos_ned`` (m, n_traj x 3) and ``rpy`` (rad, n_traj x 3) of the body origin.
    With the beams' ``elevation`` (rad, above the lidar's x-y plane; the beam's azimuth is the
    point's, as for a spinning lidar whose beam offsets are vertical) returns
    ``(points, scan_angle_deg)`` (LAS scan angle, see the module).
    """
    xyz = np.asarray(xyz_lidar)
    return georeference_along(PoseTrack.from_euler(t_traj, pos_ned, rpy), t, (xyz[:, 0], xyz[:, 1], xyz[:, 2]),
                              C_lidar_to_body, lever_arm_body, elevation=elevation)


def georeference_along(track: PoseTrack, t, xyz_lidar: tuple, C_lidar_to_body, lever_arm_body, *,
                       elevation=None, alloc=None):
    """:func:`georeference` along a prepared ``track``, the lidar points given as columns
    ``(x, y, z)`` (m, any float type: read in place, no copies); the points come back as an
    (n, 3) array in column-major order. ``alloc(name, shape, dtype)``: where the results go
    (default: new arrays)."""
    alloc = alloc or (lambda name, shape, dtype: np.empty(shape, dtype))
    x, y, z = xyz_lidar
    out = alloc("points_ned", (3, len(t)), np.float64).T  # columns contiguous: read as vectors downstream
    with_scan = elevation is not None
    n_scan = len(t) if with_scan else 0
    scan = alloc("scan_angle_deg", n_scan, np.float64)
    el = np.asarray(elevation) if with_scan else np.empty(0, np.float32)
    beam = alloc("beam_cos_el", n_scan, np.float64), alloc("beam_sin_el", n_scan, np.float64), \
        alloc("beam_left", n_scan, np.bool_)
    _georef(np.asarray(t, np.float64), np.asarray(x), np.asarray(y), np.asarray(z), track.t, track.pos_ned,
            track.quat, np.ascontiguousarray(C_lidar_to_body, np.float64), np.asarray(lever_arm_body, np.float64),
            out, el, scan, *beam)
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

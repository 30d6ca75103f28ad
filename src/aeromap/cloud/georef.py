"""Georeferencing: each return at its own firing time.

    p_ned = pos_ned(t) + C_body_to_ned(t) · (C_lidar_to_body · p_lidar + lever_arm_lidar)

with the trajectory interpolated at every point time: position linearly, attitude by
quaternion slerp.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from aeromap import frames


@nb.njit(cache=True, parallel=True)
def _georef(t, xyz, t_traj, pos, quat, R, lever, out):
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


def georeference(t, xyz_lidar, t_traj, pos_ned, rpy, C_lidar_to_body, lever_arm_body) -> np.ndarray:
    """Points (n, 3) in the lidar frame at times ``t`` -> NED (m), along a trajectory.

    ``t_traj`` (sorted), ``pos_ned`` (m, n_traj x 3) and ``rpy`` (rad, n_traj x 3) of the body origin.
    """
    quat = frames.euler_to_quat(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    out = np.empty((len(t), 3))
    _georef(np.asarray(t, np.float64), np.ascontiguousarray(xyz_lidar, np.float64),
            np.asarray(t_traj, np.float64), np.ascontiguousarray(pos_ned, np.float64), np.ascontiguousarray(quat),
            np.ascontiguousarray(C_lidar_to_body, np.float64), np.asarray(lever_arm_body, np.float64), out)
    return out

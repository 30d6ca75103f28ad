"""The thesis's old trajectory: GNSS positions interpolated linearly, the IMU's own attitude.

No filtering: antenna positions (NED) are interpolated at the attitude samples' times and
moved to the body origin with the lever arm rotated by the measured attitude. It is the
baseline every filter must beat, and what clouds were built from before the filters.
"""

from __future__ import annotations

import numpy as np

from aeromap import frames


def raw_trajectory(t_att, rpy, t_gnss, antenna_ned, antenna_lever_body) -> dict:
    """Columns ``t_gps``, ``n``, ``e``, ``d``, ``roll``, ``pitch``, ``yaw`` at the attitude times inside the GNSS span."""
    t_att = np.asarray(t_att, np.float64)
    inside = (t_att >= t_gnss[0]) & (t_att <= t_gnss[-1])
    t = t_att[inside]
    rpy = np.asarray(rpy, np.float64)[inside]
    ant = np.stack([np.interp(t, t_gnss, antenna_ned[:, k]) for k in range(3)], 1)
    C = frames.euler_to_dcm(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    body = ant - C @ np.asarray(antenna_lever_body, np.float64)
    return {"t_gps": t, "n": body[:, 0], "e": body[:, 1], "d": body[:, 2],
            "roll": rpy[:, 0], "pitch": rpy[:, 1], "yaw": rpy[:, 2]}

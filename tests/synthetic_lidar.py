"""Test fixture: side-scanning lidar points on known planes, from straight flight lines, with a known
mounting error: the calibration math's known answers without the simulator's cost.

Each point is drawn on a rectangle of the scene, given the time a line's scan fan (±15° about
the across-track plane) sees it, and turned into the lidar vector that the TRUE mounting would
measure (the inverse of the georeferencing); noise along the ray. The trajectory is exact
(straight lines at constant speed, a small attitude wobble) unless noise is asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aeromap import frames
from aeromap.cloud.boresight import Trajectory
from aeromap.rig import SIDE_SCAN, Mounting

RATE = 50.0  # trajectory samples per second


@dataclass(frozen=True)
class Line:
    start_ne: tuple  # m
    heading_deg: float  # body x heading
    course_deg: float  # direction of motion (heading + 180 flies backwards)
    length: float = 60.0
    altitude: float = 30.0
    speed: float = 5.0


def rectangles():
    """(corner, edge u, edge v) in NED: ground, walls facing four ways, roofs tilted four ways."""
    out = [((-50.0, -50.0, 0.0), (100.0, 0.0, 0.0), (0.0, 100.0, 0.0))]
    for cn, ce, h in ((-20.0, -15.0, 8.0), (15.0, 20.0, 6.0), (20.0, -25.0, 10.0), (-25.0, 25.0, 7.0)):
        a, b = 6.0, 5.0
        c = np.array([[cn - a, ce - b], [cn + a, ce - b], [cn + a, ce + b], [cn - a, ce + b]])
        for k in range(4):
            p0, p1 = c[k], c[(k + 1) % 4]
            out.append(((p0[0], p0[1], 0.0), (p1[0] - p0[0], p1[1] - p0[1], 0.0), (0.0, 0.0, -h)))
        rise = 3.0
        if (cn + ce) > 0:  # ridge along north: faces tilted east and west
            out.append(((cn - a, ce - b, -h), (2 * a, 0.0, 0.0), (0.0, b, -rise)))
            out.append(((cn - a, ce + b, -h), (2 * a, 0.0, 0.0), (0.0, -b, -rise)))
        else:  # ridge along east: faces tilted north and south
            out.append(((cn - a, ce - b, -h), (0.0, 2 * b, 0.0), (a, 0.0, -rise)))
            out.append(((cn + a, ce - b, -h), (0.0, 2 * b, 0.0), (-a, 0.0, -rise)))
    return [tuple(np.asarray(v, np.float64) for v in r) for r in out]


def trajectory(lines, t0: float = 1000.0, gap_s: float = 4.0, wobble_deg: float = 1.5, seed: int = 0,
               pos_sd: float = 0.015, att_sd_deg: float = 0.02):
    """Body-origin trajectory flying ``lines`` one after the other (``gap_s`` hover between them,
    line 0), with the standard deviations an INS would state (the values themselves are exact);
    returns (Trajectory, per-sample line ids, line spans)."""
    rng = np.random.default_rng(seed)
    ts, pos, rpy, ids, spans = [], [], [], [], {}
    t = t0
    for k, ln in enumerate(lines, 1):
        dur = ln.length / ln.speed
        tt = t + np.arange(0.0, dur, 1.0 / RATE)
        c = np.radians(ln.course_deg)
        s = (tt - t) * ln.speed
        p = np.stack([ln.start_ne[0] + s * np.cos(c), ln.start_ne[1] + s * np.sin(c), np.full(len(tt), -ln.altitude)], 1)
        phase = rng.uniform(0, 2 * np.pi, 3)
        wob = np.radians(wobble_deg) * np.sin(2 * np.pi * 0.3 * (tt - t)[:, None] + phase)
        r = np.stack([wob[:, 0], wob[:, 1] - 0.05, np.radians(ln.heading_deg) + 0.3 * wob[:, 2]], 1)
        ts.append(tt), pos.append(p), rpy.append(r), ids.append(np.full(len(tt), k))
        spans[k] = (float(tt[0]), float(tt[-1]))
        t = tt[-1] + gap_s
    n = sum(len(v) for v in ts)
    return Trajectory(np.concatenate(ts), np.concatenate(pos), np.unwrap(np.concatenate(rpy), axis=0),
                      np.full((n, 3), pos_sd), np.full((n, 3), np.radians(att_sd_deg))), np.concatenate(ids), spans


def points(lines, mount_error=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), time_offset: float = 0.0, per_m2: float = 8.0,
           noise: float = 0.02, max_range: float = 80.0, seed: int = 1, traj_seed: int = 0, wobble_deg: float = 1.5):
    """(t lidar time, xyz_sensor, line per point, trajectory, spans, rig mounting) for a flight of
    ``lines`` over :func:`rectangles` whose true lidar mounting is the rig's (SIDE_SCAN, lever
    (0.15, 0, 0.1)) turned by ``mount_error`` (deg, m) and whose lidar clock is ``time_offset`` s
    behind (true time = lidar time + time_offset)."""
    rng = np.random.default_rng(seed)
    rig = Mounting(SIDE_SCAN, (0.15, 0.0, 0.10))
    err = np.asarray(mount_error, np.float64)
    true = rig.turned(np.radians(err[:3]), err[3:6])
    traj, ids, spans = trajectory(lines, seed=traj_seed, wobble_deg=wobble_deg)
    out_t, out_s, out_l = [], [], []
    for (corner, u, v) in rectangles():
        area = np.linalg.norm(np.cross(u, v))
        n = int(area * per_m2)
        ab = rng.random((n, 2))
        p = corner + ab[:, :1] * u + ab[:, 1:] * v
        for k, ln in enumerate(lines, 1):
            c = np.radians(ln.course_deg)
            along = np.array([np.cos(c), np.sin(c)])
            t_pass = spans[k][0] + ((p[:, :2] - np.asarray(ln.start_ne)) @ along) / ln.speed
            rel = p - np.stack([np.interp(t_pass, traj.t_gps, traj.pos_ned[:, j]) for j in range(3)], 1)
            rng_m = np.linalg.norm(rel, axis=1)
            el = rng.uniform(-np.radians(15), np.radians(15), n)
            h = np.radians(ln.heading_deg)
            sign = np.sign(np.cos(c - h))  # flying backwards: the fan's front is behind the motion
            t_seen = t_pass - sign * rng_m * np.sin(el) / ln.speed
            ok = (rng_m < max_range) & (t_seen > spans[k][0]) & (t_seen < spans[k][1]) & (rng_m > 5)
            keep = np.flatnonzero(ok & (rng.random(n) < 0.5))
            tt = t_seen[keep]
            pos = np.stack([np.interp(tt, traj.t_gps, traj.pos_ned[:, j]) for j in range(3)], 1)
            rpy = np.stack([np.interp(tt, traj.t_gps, traj.rpy[:, j]) for j in range(3)], 1)
            C = frames.euler_to_dcm(rpy[:, 0], rpy[:, 1], rpy[:, 2])
            body = np.einsum("nji,nj->ni", C, p[keep] - pos) - np.asarray(true.lever_arm_m)
            s = body @ true.C_sensor_to_body  # sensor frame: R^T b
            s += s / np.linalg.norm(s, axis=1, keepdims=True) * rng.normal(0, noise, (len(s), 1))
            out_t.append(tt - time_offset), out_s.append(s), out_l.append(np.full(len(tt), k))
    order = np.argsort(np.concatenate(out_t))
    return (np.concatenate(out_t)[order], np.concatenate(out_s)[order], np.concatenate(out_l)[order], traj, spans, rig)


CROSS = (Line((-30.0, -20.0), 0, 0), Line((30.0, 0.0), 0, 180), Line((-30.0, 20.0), 0, 0),
         Line((-20.0, -30.0), 90, 90, altitude=45.0), Line((0.0, 30.0), 90, 270, altitude=45.0),
         Line((20.0, -30.0), 90, 90, altitude=45.0))
PARALLEL = (Line((-30.0, -20.0), 0, 0), Line((-30.0, 0.0), 0, 0), Line((-30.0, 20.0), 0, 0))

"""Virtual VLP-16: real firing timing, ray casting against a :class:`Scene`, raw packets.

Each firing is cast from the sensor pose at its own instant (truth interpolated: position
linearly, attitude by normalized quaternion interpolation). A ray may pass through a tree
(translucent cylinder): the canopy intercepts a random fraction of the beam, and the ray
returns two echoes, the canopy and what lies behind, with the energy split between them,
so strongest and last returns differ. Range noise is Gaussian; returns beyond the range
limits are empty (distance 0). The packets' block azimuth is the rotor angle at the
block's first firing, in 0.01 degree, as the sensor reports it.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from aeromap.formats import vlp16
from aeromap.rig import LidarConfig
from aeromap.sim.scene import REFLECTIVITY, Scene

MODES = {"strongest": vlp16.MODE_STRONGEST, "last": vlp16.MODE_LAST, "dual": vlp16.MODE_DUAL}
_REFL_C = np.array([0, REFLECTIVITY[1], REFLECTIVITY[2], REFLECTIVITY[3], REFLECTIVITY[4], REFLECTIVITY[5]], np.float64)


def packet_period_us(table: vlp16.LaserTable, mode: str) -> float:
    """Time one data packet spans: 12 blocks (single) or 6 block pairs (dual) of firings."""
    blocks = 6 if mode == "dual" else 12
    return blocks * table.block_us


@nb.njit(cache=True, inline="always")
def _cast(o0, o1, o2, u0, u1, u2, ground, boxes, trees, plates, hulls, max_t):
    """Nearest opaque hit (t, surface) and nearest translucent hit before it (t, opacity)."""
    best_t = max_t
    best_s = 0
    den = u2 + ground[1] * u0 + ground[2] * u1
    if den != 0.0:
        t = (ground[0] - (o2 + ground[1] * o0 + ground[2] * o1)) / den
        if 0.0 < t < best_t:
            best_t, best_s = t, 1
    for i in range(boxes.shape[0]):
        t0, t1 = 0.0, best_t
        face = -1
        ok = True
        for ax in range(3):
            lo, hi = boxes[i, 2 * ax], boxes[i, 2 * ax + 1]
            oa = o0 if ax == 0 else (o1 if ax == 1 else o2)
            ua = u0 if ax == 0 else (u1 if ax == 1 else u2)
            if abs(ua) < 1e-12:
                if oa < lo or oa > hi:
                    ok = False
                    break
                continue
            a = (lo - oa) / ua
            b = (hi - oa) / ua
            if a > b:
                a, b = b, a
            if a > t0:
                t0 = a
                face = ax
            if b < t1:
                t1 = b
            if t0 > t1:
                ok = False
                break
        if ok and face >= 0 and t0 < best_t:
            best_t = t0
            best_s = 3 if face == 2 else 2
    for i in range(hulls.shape[0]):  # convex polyhedra (Cyrus-Beck): enter through the last entering face
        t0, t1 = 0.0, best_t
        face_d = 0.0
        ok = True
        for j in range(hulls.shape[1]):
            a0, a1, a2, c = hulls[i, j, 0], hulls[i, j, 1], hulls[i, j, 2], hulls[i, j, 3]
            den = a0 * u0 + a1 * u1 + a2 * u2
            num = c - (a0 * o0 + a1 * o1 + a2 * o2)
            if abs(den) < 1e-12:
                if num < 0.0:
                    ok = False
                    break
                continue
            tj = num / den
            if den < 0.0:
                if tj > t0:
                    t0 = tj
                    face_d = a2
            elif tj < t1:
                t1 = tj
            if t0 > t1:
                ok = False
                break
        if ok and t0 > 0.0 and t0 < best_t:
            best_t = t0
            best_s = 3 if abs(face_d) > 0.5 else 2
    if abs(u2) > 1e-12:
        for i in range(plates.shape[0]):
            t = (plates[i, 4] - o2) / u2
            if 0.0 < t < best_t:
                pn, pe = o0 + t * u0, o1 + t * u1
                if plates[i, 0] <= pn <= plates[i, 1] and plates[i, 2] <= pe <= plates[i, 3]:
                    best_t, best_s = t, 5
    tree_t = max_t
    tree_op = 0.0
    a = u0 * u0 + u1 * u1
    if a > 1e-12:
        for i in range(trees.shape[0]):
            dn, de = o0 - trees[i, 0], o1 - trees[i, 1]
            bq = dn * u0 + de * u1
            c = dn * dn + de * de - trees[i, 2] * trees[i, 2]
            disc = bq * bq - a * c
            if disc < 0:
                continue
            t = (-bq - np.sqrt(disc)) / a
            if t <= 0.0 or t >= tree_t or t >= best_t:
                continue
            d = o2 + t * u2
            if trees[i, 3] <= d <= trees[i, 4]:
                tree_t, tree_op = t, trees[i, 5]
    return best_t, best_s, tree_t, tree_op


@nb.njit(cache=True, parallel=True)
def _simulate_packets(t_packet, fire_us, az0_rad, rate_rad_us, t_truth0, dt_truth, pos, quat, R, lever,
                      cos_el, sin_el, voff, lasers, ground, boxes, trees, plates, hulls, noise, uni, noise_sd, min_r,
                      max_r, res, dual, want_last, o_dist, o_refl, o_az):
    n_pkt = len(t_packet)
    n_truth = pos.shape[0]
    for p in nb.prange(n_pkt):
        for k in range(12):
            az_block = az0_rad + rate_rad_us * (t_packet[p] * 1e6 + fire_us[k, 0])
            o_az[p, k] = np.int64(np.round(np.degrees(az_block) * 100.0)) % 36000
            if dual and k % 2 == 1:
                continue
            for c in range(32):
                t = t_packet[p] + fire_us[k, c] * 1e-6
                x = (t - t_truth0) / dt_truth
                i = min(max(int(x), 0), n_truth - 2)
                f = min(max(x - i, 0.0), 1.0)
                sgn = 1.0 if (quat[i, 0] * quat[i + 1, 0] + quat[i, 1] * quat[i + 1, 1] + quat[i, 2] * quat[i + 1, 2]
                              + quat[i, 3] * quat[i + 1, 3]) >= 0 else -1.0
                w = quat[i, 0] * (1 - f) + sgn * quat[i + 1, 0] * f
                qx = quat[i, 1] * (1 - f) + sgn * quat[i + 1, 1] * f
                qy = quat[i, 2] * (1 - f) + sgn * quat[i + 1, 2] * f
                qz = quat[i, 3] * (1 - f) + sgn * quat[i + 1, 3] * f
                nq = 1.0 / np.sqrt(w * w + qx * qx + qy * qy + qz * qz)
                w, qx, qy, qz = w * nq, qx * nq, qy * nq, qz * nq
                c00 = 1 - 2 * (qy * qy + qz * qz)
                c01 = 2 * (qx * qy - w * qz)
                c02 = 2 * (qx * qz + w * qy)
                c10 = 2 * (qx * qy + w * qz)
                c11 = 1 - 2 * (qx * qx + qz * qz)
                c12 = 2 * (qy * qz - w * qx)
                c20 = 2 * (qx * qz - w * qy)
                c21 = 2 * (qy * qz + w * qx)
                c22 = 1 - 2 * (qx * qx + qy * qy)
                laser = c % lasers
                az = az0_rad + rate_rad_us * (t_packet[p] * 1e6 + fire_us[k, c])
                # ray in the sensor frame, then the body frame (R: sensor -> body)
                s0, s1, s2 = cos_el[laser] * np.cos(az), -cos_el[laser] * np.sin(az), sin_el[laser]
                b0 = R[0, 0] * s0 + R[0, 1] * s1 + R[0, 2] * s2
                b1 = R[1, 0] * s0 + R[1, 1] * s1 + R[1, 2] * s2
                b2 = R[2, 0] * s0 + R[2, 1] * s1 + R[2, 2] * s2
                l0 = lever[0] + R[0, 2] * voff[laser]
                l1 = lever[1] + R[1, 2] * voff[laser]
                l2 = lever[2] + R[2, 2] * voff[laser]
                o0 = pos[i, 0] * (1 - f) + pos[i + 1, 0] * f + c00 * l0 + c01 * l1 + c02 * l2
                o1 = pos[i, 1] * (1 - f) + pos[i + 1, 1] * f + c10 * l0 + c11 * l1 + c12 * l2
                o2 = pos[i, 2] * (1 - f) + pos[i + 1, 2] * f + c20 * l0 + c21 * l1 + c22 * l2
                u0 = c00 * b0 + c01 * b1 + c02 * b2
                u1 = c10 * b0 + c11 * b1 + c12 * b2
                u2 = c20 * b0 + c21 * b1 + c22 * b2
                t_hit, surf, t_tree, op = _cast(o0, o1, o2, u0, u1, u2, ground, boxes, trees, plates, hulls,
                                                  max_r * 1.5)
                near_t, near_s, far_t, far_s = t_hit, surf, t_hit, surf
                e_near, e_far = 1.0, 1.0
                if t_tree < t_hit:
                    # the canopy intercepts a random fraction of the beam footprint
                    cover = min(1.0, uni[p, k, c] * 2.0 * op)
                    if cover > 0.9:
                        near_t, near_s, far_t, far_s = t_tree, 4, t_tree, 4
                    elif cover > 0.1:
                        near_t, near_s = t_tree, 4
                        e_near, e_far = cover, 1.0 - cover
                s_near = _REFL_C[near_s] * e_near
                s_far = _REFL_C[far_s] * e_far
                if s_near >= s_far:
                    strong_t, strong_s, strong_e = near_t, near_s, e_near
                else:
                    strong_t, strong_s, strong_e = far_t, far_s, e_far
                last_t, last_s, last_e = far_t, far_s, e_far
                if dual:
                    _put(o_dist, o_refl, p, k, c, last_t, last_s, last_e, noise[p, k, c], noise_sd, min_r, max_r, res)
                    _put(o_dist, o_refl, p, k + 1, c, strong_t, strong_s, strong_e, noise[p, k, c] if strong_t == last_t
                         else noise[p, k + 1, c], noise_sd, min_r, max_r, res)
                elif want_last:
                    _put(o_dist, o_refl, p, k, c, last_t, last_s, last_e, noise[p, k, c], noise_sd, min_r, max_r, res)
                else:
                    _put(o_dist, o_refl, p, k, c, strong_t, strong_s, strong_e, noise[p, k, c], noise_sd, min_r,
                         max_r, res)



@nb.njit(cache=True, inline="always")
def _put(o_dist, o_refl, p, k, c, t, surf, energy, z, sd, min_r, max_r, res):
    r = t + z * sd
    if surf == 0 or r < min_r or r > max_r:
        o_dist[p, k, c] = 0
        o_refl[p, k, c] = 0
    else:
        o_dist[p, k, c] = min(65535, int(np.round(r / res)))
        o_refl[p, k, c] = int(_REFL_C[surf] * energy)


def simulate_packets(t_packet: np.ndarray, cfg: LidarConfig, scene: Scene, truth_t: np.ndarray,
                     truth_pos: np.ndarray, truth_quat: np.ndarray, rng: np.random.Generator, az0_deg: float = 0.0):
    """Raw fields of the data packets starting at ``t_packet`` (s from the flight start).

    Returns (azimuth_cdeg (n, 12), distance_raw (n, 12, 32), reflectivity (n, 12, 32)).
    """
    table = vlp16.MODELS[cfg.model]
    dual = cfg.return_mode == "dual"
    fire = table.firing_table_us(dual)
    n = len(t_packet)
    el = np.radians(np.asarray(table.elevation_deg))
    noise = rng.normal(size=(n, 12, 32))
    uni = rng.random((n, 12, 32))
    dist = np.zeros((n, 12, 32), np.uint16)
    refl = np.zeros((n, 12, 32), np.uint8)
    az = np.zeros((n, 12), np.int64)
    ground, boxes, trees, plates, hulls = scene.packed()
    _simulate_packets(np.asarray(t_packet, np.float64), fire, np.radians(az0_deg), np.radians(cfg.rpm * 6.0) * 1e-6,
                      float(truth_t[0]), float(truth_t[1] - truth_t[0]), np.ascontiguousarray(truth_pos),
                      np.ascontiguousarray(truth_quat), cfg.mounting.C_sensor_to_body,
                      np.asarray(cfg.mounting.lever_arm_m, np.float64), np.cos(el), np.sin(el),
                      np.asarray(table.vertical_offset_m), table.lasers, ground, boxes, trees, plates, hulls, noise, uni,
                      cfg.range_noise_sd_m, cfg.min_range_m, cfg.max_range_m, table.distance_resolution_m, dual,
                      cfg.return_mode == "last", dist, refl, az)
    return az, dist, refl

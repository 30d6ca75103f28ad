"""Truth-free accuracy of a point cloud: thickness of planar patches and offsets between flight lines.

Points are binned into square horizontal cells; a cell is a planar patch when its best-fit
plane is near horizontal (normal within ``max_tilt_deg`` of vertical) and its smallest
covariance eigenvalue is below ``max_flatness`` times the middle one: ground, roofs and
plates qualify, cells across a roof edge or in a tree do not (their spread is vertical).
The loose flatness bound keeps a smeared cloud's ground in the statistic instead of
discarding exactly the cells that show the smearing. The patch thickness is the RMS distance of its
points to their best-fit plane; the strip offset is the distance along the patch normal
between the mean points of the two flight lines with most points in the patch.
"""

from __future__ import annotations

import numpy as np


def group_moments(keys: np.ndarray, xyz: np.ndarray):
    """Per distinct key (sorted): (key, count, mean (k, 3), covariance (k, 3, 3)) of the points."""
    if not len(keys):
        return keys, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    p = xyz[order]
    starts = np.flatnonzero(np.concatenate([[True], k[1:] != k[:-1]]))
    count = np.diff(np.append(starts, len(k)))
    ref = p[starts]  # subtract a point of each group: sums stay well conditioned in UTM coordinates
    rel = p - np.repeat(ref, count, axis=0)
    s1 = np.add.reduceat(rel, starts, axis=0)
    s2 = np.add.reduceat(rel[:, :, None] * rel[:, None, :], starts, axis=0)
    mean = s1 / count[:, None]
    cov = s2 / count[:, None, None] - mean[:, :, None] * mean[:, None, :]
    return k[starts], count, ref + mean, cov


def planar_patches(xyz, *, cell: float = 2.0, min_points: int = 30, max_flatness: float = 0.5,
                   max_tilt_deg: float = 20.0):
    """(cell keys, counts, centroids, unit normals, thickness RMS) of the planar cells."""
    xyz = np.asarray(xyz, np.float64)
    ij = np.floor(xyz[:, :2] / cell).astype(np.int64)
    keys = (ij[:, 0] << 32) ^ (ij[:, 1] & 0xFFFFFFFF)
    k, count, centroid, cov = group_moments(keys, xyz)
    big = count >= min_points
    k, count, centroid, cov = k[big], count[big], centroid[big], cov[big]
    w, v = np.linalg.eigh(cov)
    planar = (w[:, 0] <= max_flatness * np.maximum(w[:, 1], 1e-12)) & \
        (np.abs(v[:, 2, 0]) >= np.cos(np.radians(max_tilt_deg)))
    return k[planar], count[planar], centroid[planar], v[planar, :, 0], np.sqrt(np.maximum(w[planar, 0], 0.0)), keys


def plane_thickness(xyz, **kw) -> dict:
    """RMS point-to-plane distance over all planar patches (weighted by points)."""
    k, count, _, _, thick, _ = planar_patches(xyz, **kw)
    if not len(k):
        return {"plane_thickness_rmse_m": None, "planar_cells": 0, "planar_points": 0}
    return {"plane_thickness_rmse_m": float(np.sqrt(np.sum(count * thick ** 2) / np.sum(count))),
            "planar_cells": int(len(k)), "planar_points": int(count.sum())}


def strip_offsets(xyz, line_id, *, min_line_points: int = 15, **kw) -> dict:
    """Offsets between overlapping flight lines on planar patches (line 0 = turns: ignored)."""
    xyz = np.asarray(xyz, np.float64)
    line_id = np.asarray(line_id, np.int64)
    k, _, centroid, normal, _, keys = planar_patches(xyz, **kw)
    if not len(k):
        return {"strip_offset_rmse_m": None, "strip_pairs": 0}
    on_patch = np.isin(keys, k) & (line_id > 0)
    pk, pl, pxyz = keys[on_patch], line_id[on_patch], xyz[on_patch]
    combo = np.searchsorted(k, pk) * 65536 + pl  # (patch index, line)
    ck, ccount, cmean, _ = group_moments(combo, pxyz)
    cell = ck // 65536
    offset = np.einsum("ij,ij->i", cmean - centroid[cell], normal[cell])
    keep = ccount >= min_line_points
    cell, ccount, offset = cell[keep], ccount[keep], offset[keep]
    diffs = []
    starts = np.flatnonzero(np.concatenate([[True], cell[1:] != cell[:-1]])) if len(cell) else np.zeros(0, int)
    ends = np.append(starts[1:], len(cell))
    for a, b in zip(starts, ends):
        if b - a >= 2:
            top = a + np.argsort(-ccount[a:b])[:2]
            diffs.append(offset[top[0]] - offset[top[1]])
    if not diffs:
        return {"strip_offset_rmse_m": None, "strip_pairs": 0}
    diffs = np.asarray(diffs)
    return {"strip_offset_rmse_m": float(np.sqrt(np.mean(diffs ** 2))),
            "strip_offset_p95_m": float(np.percentile(np.abs(diffs), 95)), "strip_pairs": int(len(diffs))}

"""Planar patches seen by two or more flight lines: the surfaces that a boresight calibration and a
strip adjustment make coincide.

Points are binned into cubic cells. In each cell each flight line's points are tested on their
own: planar when thin (RMS distance to their best-fit plane at most ``max_thickness``) and spread
over the cell in two directions (second-largest spread at least ``min_spread`` of the cell, so a
single scan line does not count). Lines are tested separately because before a calibration they
disagree: a wall seen from two lines may be two walls a few decimetres apart, each thin. A cell
becomes a plane when at least two lines' patches agree with the one with most points in
orientation (normals within ``max_angle_deg``) and position (along its normal within
``max_offset``). Each line keeps its points within 3 thicknesses of its own patch plane (edges,
leaves and stray echoes drop out), at most ``max_points_per_line`` of them (seeded random choice:
beyond a hundred points a patch's offset is known better than the trajectory that placed it).

The result is grouped by plane, then by line (and optionally by a finer label, such as the second
of the line): the groups are what the adjustments treat as sharing one trajectory error
(:mod:`aeromap.cloud.plane_adjustment`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aeromap.cloud.accuracy import group_moments

KINDS = ("horizontal", "vertical", "sloped")
_TILT_DEG = 15.0  # a horizontal plane's normal is within this of the vertical; a vertical one within this of level


@dataclass
class Planes:
    """Planes and the points on them (``point`` indexes the input points; grouped by plane, then line)."""

    point: np.ndarray  # (m,) int64
    group_start: np.ndarray  # (G + 1,) int64: group g is point[group_start[g]:group_start[g + 1]]
    group_plane: np.ndarray  # (G,) int64
    group_line: np.ndarray  # (G,) int64
    normal: np.ndarray  # (K, 3) unit normals
    centroid: np.ndarray  # (K, 3) m
    kind: np.ndarray  # (K,) int8 index into KINDS

    @property
    def count(self) -> int:
        return len(self.normal)

    @property
    def plane_of_point(self) -> np.ndarray:
        return np.repeat(self.group_plane, np.diff(self.group_start))

    @property
    def group_of_point(self) -> np.ndarray:
        return np.repeat(np.arange(len(self.group_plane)), np.diff(self.group_start))


def plane_kind(normal: np.ndarray) -> np.ndarray:
    """0 horizontal, 1 vertical, 2 sloped (see :data:`KINDS`), from unit normals (..., 3) in NED."""
    up = np.abs(normal[..., 2])
    return np.where(up >= np.cos(np.radians(_TILT_DEG)), 0,
                    np.where(up <= np.sin(np.radians(_TILT_DEG)), 1, 2)).astype(np.int8)


def cell_keys(xyz: np.ndarray, cell: float) -> np.ndarray:
    """One int64 key per cubic cell of side ``cell`` (m) holding each point (±1000 km around the origin)."""
    ijk = np.floor(xyz / cell).astype(np.int64) + (1 << 20)
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def find_planes(xyz, line, *, cell: float = 3.0, max_thickness: float = 0.1, min_spread: float = 0.15,
                max_angle_deg: float = 3.0, max_offset: float = 0.2, min_points: int = 20,
                max_points_per_line: int = 100, max_planes: dict | None = None, split_by=None,
                seed: int = 0) -> Planes:
    """Planes seen by at least two flight lines (``line`` > 0; 0 = turns, ignored) in points ``xyz`` (m).

    ``split_by`` (per point, e.g. the second of the line it was measured in) splits each (plane,
    line) group of the result further: the groups are then (plane, line, split).
    ``max_planes``: at most this many planes of a kind (``{"horizontal": 2000}``), chosen at random
    (seeded), so that the countless ground cells do not drown the walls and roofs in computing time.
    """
    xyz = np.asarray(xyz, np.float64)
    line = np.asarray(line, np.int64)
    rng = np.random.default_rng(seed)
    used = np.flatnonzero(line > 0)
    n_lines = int(line.max()) + 1 if len(line) else 1
    _, cell_of = np.unique(cell_keys(xyz[used], cell), return_inverse=True)
    gkey_pt = cell_of.astype(np.int64) * n_lines + line[used]
    gkey, count, mean, cov = group_moments(gkey_pt, xyz[used])
    w, v = np.linalg.eigh(cov)
    thick = np.sqrt(np.maximum(w[:, 0], 0.0))
    normal = v[:, :, 0]
    planar = (count >= min_points) & (thick <= max_thickness) & (np.sqrt(np.maximum(w[:, 1], 0.0)) >= min_spread * cell)
    g = np.flatnonzero(planar)
    g_cell = gkey[g] // n_lines
    order = np.lexsort((-count[g], g_cell))  # by cell, the patch with most points first
    g, g_cell = g[order], g_cell[order]
    first = np.concatenate([[True], g_cell[1:] != g_cell[:-1]]) if len(g) else np.zeros(0, bool)
    ref = g[np.maximum.accumulate(np.where(first, np.arange(len(g)), 0))]
    cosang = np.einsum("ij,ij->i", normal[g], normal[ref])
    along = np.abs(np.einsum("ij,ij->i", mean[g] - mean[ref], normal[ref]))
    agree = (np.abs(cosang) >= np.cos(np.radians(max_angle_deg))) & (along <= max_offset)
    g, g_cell, cosang = g[agree], g_cell[agree], cosang[agree]
    flip = np.where(cosang < 0, -1.0, 1.0)
    # cells where at least two lines agree become planes
    starts = np.flatnonzero(np.concatenate([[True], g_cell[1:] != g_cell[:-1]])) if len(g) else np.zeros(0, np.int64)
    lines_in_cell = np.diff(np.append(starts, len(g)))
    plane_cells = np.repeat(lines_in_cell >= 2, lines_in_cell)
    g, g_cell, flip = g[plane_cells], g_cell[plane_cells], flip[plane_cells]
    cells, plane_of_group = np.unique(g_cell, return_inverse=True)
    k = len(cells)
    n_sum = np.zeros((k, 3))
    np.add.at(n_sum, plane_of_group, normal[g] * flip[:, None])
    c_sum = np.zeros((k, 3))
    np.add.at(c_sum, plane_of_group, mean[g])
    per_plane = np.bincount(plane_of_group, minlength=k)
    p_normal = n_sum / np.linalg.norm(n_sum, axis=1, keepdims=True)
    p_centroid = c_sum / per_plane[:, None]
    kind = plane_kind(p_normal)
    keep = np.ones(k, bool)
    for name, limit in (max_planes or {}).items():
        of_kind = np.flatnonzero(kind == KINDS.index(name))
        if len(of_kind) > limit:
            keep[rng.choice(of_kind, len(of_kind) - limit, replace=False)] = False
    renumber = np.cumsum(keep) - 1
    group_ok = keep[plane_of_group]
    g, plane_of_group = g[group_ok], renumber[plane_of_group[group_ok]]
    # each accepted group keeps its points near its own plane, at most max_points_per_line
    slot = np.full(len(gkey), -1, np.int64)
    slot[g] = np.arange(len(g))
    pt_group = slot[np.searchsorted(gkey, gkey_pt)]
    cand = np.flatnonzero(pt_group >= 0)
    cg = pt_group[cand]
    dist = np.abs(np.einsum("ij,ij->i", xyz[used[cand]] - mean[g[cg]], normal[g[cg]]))
    near = dist <= 3.0 * np.maximum(thick[g[cg]], 1e-3)
    cand, cg = cand[near], cg[near]
    order = np.lexsort((rng.random(len(cand)), gkey[g[cg]] % n_lines, plane_of_group[cg]))
    cand, cg = cand[order], cg[order]
    new_group = np.concatenate([[True], cg[1:] != cg[:-1]]) if len(cg) else np.zeros(0, bool)
    gstart = np.flatnonzero(new_group)
    rank = np.arange(len(cg)) - np.repeat(gstart, np.diff(np.append(gstart, len(cg))))
    take = rank < max_points_per_line
    cand, cg = cand[take], cg[take]
    # groups left with too few points after the gate go, then planes left with fewer than two lines
    size = np.bincount(cg, minlength=len(g))
    full = size >= max(3, min_points // 2)
    lines_left = np.bincount(plane_of_group[full], minlength=int(keep.sum()))
    survive = full & (lines_left[plane_of_group] >= 2)
    sel = survive[cg]
    cand, cg = cand[sel], cg[sel]
    alive = np.unique(plane_of_group[survive])
    renumber = np.full(int(keep.sum()), -1, np.int64)
    renumber[alive] = np.arange(len(alive))
    point = used[cand]
    split = np.zeros(len(cand), np.int64) if split_by is None else np.asarray(split_by, np.int64)[point]
    order = np.lexsort((split, cg))  # cg already runs by plane, then line
    point, cg, split = point[order], cg[order], split[order]
    new = np.concatenate([[True], (cg[1:] != cg[:-1]) | (split[1:] != split[:-1])]) if len(cg) else np.zeros(0, bool)
    gstart = np.flatnonzero(new)
    groups = cg[gstart]
    return Planes(point=point, group_start=np.append(gstart, len(cg)).astype(np.int64),
                  group_plane=renumber[plane_of_group[groups]], group_line=gkey[g[groups]] % n_lines,
                  normal=p_normal[keep][alive], centroid=p_centroid[keep][alive], kind=kind[keep][alive])

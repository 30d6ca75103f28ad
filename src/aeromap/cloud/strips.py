"""Strip adjustment: what is left of the trajectory's error, per flight line, as an offset (and
optionally a drift) in NED, estimated from the planes the lines share; and the strip offsets
that measure how well overlapping lines agree.

Model: a point of line L at time t moves by o_L + d_L (t - t_L), t_L the line's middle time.
Each line's offset has a Gaussian prior of zero mean and the trajectory's own position standard
deviation along the line (its drift: that sd over half the line's duration), so lines that
share few planes stay where the trajectory put them and the cloud as a whole keeps its datum
(a common shift of every line moves no point relative to another and is fixed by the priors).
Between lines (turns, hovering) the correction ramps linearly from one line's end value to the
next line's start value, so the corrected trajectory stays continuous.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aeromap.cloud.planes import KINDS, Planes


class TrajectoryCorrections:
    """Wraps a model of points (``base(x, jacobian)`` with ``n_base`` parameters, or fixed points
    ``base`` (m, 3) with none) with corrections of the trajectory that placed them:

    - per *offset unit* (a flight line) a translation o (m, NED) and optionally a drift d (m/s):
      dp = o + d tau, ``tau`` (m,) s from the unit's middle time;
    - per *rotation unit* (a few seconds of a line) a small rotation phi (rad) about the sensor:
      dp = (F phi) x arm, ``arm`` (m, 3) the point minus the sensor origin, ``frame`` F (m, 3, 3) the
      frame phi is expressed in (C_body_to_ned: an attitude error of the body; None: NED).

    Parameters ``x = [base..., o/d of unit 0, 1, ..., phi of rotation unit 0, 1, ...]``.
    ``offset_unit`` / ``rotation_unit`` (m,) index the units of each point.
    """

    def __init__(self, base, n_base: int, offset_unit, n_offset_units: int, *, tau=None,
                 rotation_unit=None, n_rotation_units: int = 0, arm=None, frame=None):
        self.base, self.n_base = base, n_base
        self.offset_unit = np.asarray(offset_unit, np.int64)
        self.drift = tau is not None
        self.tau = np.asarray(tau, np.float64) if self.drift else None
        self.per_unit = 6 if self.drift else 3
        self.n_offset_units = n_offset_units
        self.rotation_unit = None if rotation_unit is None else np.asarray(rotation_unit, np.int64)
        self.n_rotation_units = n_rotation_units if rotation_unit is not None else 0
        self.arm = None if arm is None else np.asarray(arm, np.float64)
        self.frame = None if frame is None else np.asarray(frame, np.float64)
        self.first_rotation = n_base + self.per_unit * n_offset_units
        self.n_global = self.first_rotation + 3 * self.n_rotation_units
        self.n_local = n_base + self.per_unit + (3 if self.n_rotation_units else 0)

    def columns(self, group_offset_unit, group_rotation_unit=None) -> np.ndarray:
        """(G, n_local) global columns of each (plane, unit) group's derivatives."""
        g = len(group_offset_unit)
        parts = [np.tile(np.arange(self.n_base), (g, 1)),
                 self.n_base + self.per_unit * np.asarray(group_offset_unit)[:, None] + np.arange(self.per_unit)]
        if self.n_rotation_units:
            parts.append(self.first_rotation + 3 * np.asarray(group_rotation_unit)[:, None] + np.arange(3))
        return np.hstack(parts).astype(np.int64)

    def offsets(self, x) -> np.ndarray:
        """(units, 3 or 6) translations (and drifts) in ``x``."""
        return np.asarray(x[self.n_base:self.first_rotation]).reshape(self.n_offset_units, self.per_unit)

    def rotations(self, x) -> np.ndarray:
        return np.asarray(x[self.first_rotation:]).reshape(self.n_rotation_units, 3)

    def __call__(self, x, normal=None):
        """Corrected points (m, 3); given the points' plane normals also J (m, n_local) = normal . dp/dx."""
        if self.n_base:
            out = self.base(x[:self.n_base], normal)
            p, J_base = out if normal is not None else (out, None)
        else:
            p, J_base = self.base, np.zeros((len(self.base), 0))
        o = self.offsets(x)[self.offset_unit]
        p = p + o[:, :3]
        if self.drift:
            p = p + o[:, 3:] * self.tau[:, None]
        if self.n_rotation_units:
            phi = self.rotations(x)[self.rotation_unit]
            if self.frame is not None:
                phi = np.einsum("nij,nj->ni", self.frame, phi)
            p = p + np.cross(phi, self.arm)
        if normal is None:
            return p
        parts = [J_base, normal] + ([normal * self.tau[:, None]] if self.drift else [])
        if self.n_rotation_units:
            lever = np.cross(self.arm, normal)  # n . ((F e_j) x arm) = e_j . F^T (arm x n)
            parts.append(lever if self.frame is None else np.einsum("nji,nj->ni", self.frame, lever))
        return p, np.hstack(parts)

    def prior_information(self, offset_sd, drift_sd=None, rotation_sd=None) -> np.ndarray:
        """Diagonal prior information (n_global,) of the corrections (zero for the base parameters):
        sd per unit (units, 3) for offsets, drifts and rotations."""
        def info(sd):
            return 1.0 / np.maximum(np.asarray(sd, np.float64), 1e-9).reshape(-1) ** 2

        per_unit = np.hstack([offset_sd, drift_sd]) if self.drift else np.asarray(offset_sd)
        parts = [np.zeros(self.n_base), info(per_unit)]
        if self.n_rotation_units:
            parts.append(info(rotation_sd))
        return np.concatenate(parts)


@dataclass
class StripCorrections:
    """Per flight line: id, time span (GPS s), middle time, offset (m, NED) and drift (m/s, NED),
    each with its standard deviation."""

    line: np.ndarray
    t_start: np.ndarray
    t_end: np.ndarray
    offset_ned: np.ndarray
    drift_ned: np.ndarray
    offset_sd: np.ndarray
    drift_sd: np.ndarray

    @property
    def t_mid(self) -> np.ndarray:
        return 0.5 * (self.t_start + self.t_end)

    def at(self, t) -> np.ndarray:
        """Correction (n, 3) m NED to add to points at times ``t``: per line its offset and drift,
        ramped linearly across the gaps between lines, held before the first and after the last."""
        t = np.asarray(t, np.float64)
        if not len(self.line):
            return np.zeros((len(t), 3))
        order = np.argsort(self.t_start)
        ts, te, mid = self.t_start[order], self.t_end[order], self.t_mid[order]
        o, d = self.offset_ned[order], self.drift_ned[order]
        knots_t = np.stack([ts, te], 1).reshape(-1)
        knots_v = np.stack([o + d * (ts - mid)[:, None], o + d * (te - mid)[:, None]], 1).reshape(-1, 3)
        return np.stack([np.interp(t, knots_t, knots_v[:, k]) for k in range(3)], 1)

    def to_dict(self) -> dict:
        return {"line": self.line.tolist(), "t_start_gps": self.t_start.tolist(), "t_end_gps": self.t_end.tolist(),
                "offset_ned_m": self.offset_ned.tolist(), "drift_ned_m_per_s": self.drift_ned.tolist(),
                "offset_sd_m": self.offset_sd.tolist(), "drift_sd_m_per_s": self.drift_sd.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "StripCorrections":
        def arr(key, shape):
            return np.asarray(d[key], np.float64).reshape(shape)

        n = len(d["line"])
        return cls(np.asarray(d["line"], np.int64), arr("t_start_gps", n), arr("t_end_gps", n),
                   arr("offset_ned_m", (n, 3)), arr("drift_ned_m_per_s", (n, 3)), arr("offset_sd_m", (n, 3)),
                   arr("drift_sd_m_per_s", (n, 3)))


def line_spans(t, lines) -> dict:
    """{line id: (t_start, t_end)} of the flight lines (> 0) of a trajectory."""
    t, lines = np.asarray(t), np.asarray(lines)
    out = {}
    for lid in np.unique(lines[lines > 0]):
        sel = np.flatnonzero(lines == lid)
        out[int(lid)] = (float(t[sel[0]]), float(t[sel[-1]]))
    return out


def strip_offsets(p: np.ndarray, planes: Planes) -> dict:
    """Offsets between lines on shared planes: for every plane and pair of its lines, the distance
    along the plane's normal between their mean points (m). ``p`` (m, 3) are the plane points in
    ``planes.point`` order. Returns arrays ``plane``, ``kind``, ``line_a``, ``line_b``, ``offset``."""
    normal = planes.normal[planes.plane_of_point]
    along = np.einsum("ij,ij->i", p, normal)
    mean = np.add.reduceat(along, planes.group_start[:-1]) / np.diff(planes.group_start) if len(along) else np.zeros(0)
    rows = {"plane": [], "line_a": [], "line_b": [], "offset": []}
    starts = np.flatnonzero(np.concatenate([[True], np.diff(planes.group_plane) != 0])) if len(mean) else []
    ends = np.append(starts[1:], len(mean)) if len(mean) else []
    for a, b in zip(starts, ends):
        i, j = np.triu_indices(b - a, 1)
        rows["plane"].append(np.full(len(i), planes.group_plane[a]))
        rows["line_a"].append(planes.group_line[a + i])
        rows["line_b"].append(planes.group_line[a + j])
        rows["offset"].append(mean[a + i] - mean[a + j])
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in rows.items()}
    out["kind"] = planes.kind[out["plane"].astype(np.int64)] if len(out["plane"]) else np.zeros(0, np.int8)
    return out


def _rms(v) -> float | None:
    return float(np.sqrt(np.mean(np.square(v)))) if len(v) else None


def offset_summary(offsets: dict) -> dict:
    """RMS strip offset overall, per plane kind and per line pair (m)."""
    off = offsets["offset"]
    low = np.minimum(offsets["line_a"], offsets["line_b"])  # a pair is one whichever line came first
    high = np.maximum(offsets["line_a"], offsets["line_b"])
    pairs = {}
    for a, b in sorted(set(zip(low.tolist(), high.tolist()))):
        sel = (low == a) & (high == b)
        pairs[f"{a}-{b}"] = {"planes": int(sel.sum()), "rms_m": _rms(off[sel])}
    return {"rmse_m": _rms(off), "pairs": int(len(off)),
            "per_kind": {k: {"pairs": int((offsets["kind"] == i).sum()), "rmse_m": _rms(off[offsets["kind"] == i])}
                         for i, k in enumerate(KINDS)},
            "per_line_pair": pairs}


def adjust_strips(p, t, line, spans: dict, planes: Planes, *, line_sd: dict, drift: bool = False,
                  default_sd: float = 0.05):
    """Per-line trajectory corrections from the planes the lines share: offsets (and drifts) with the
    priors of the module docstring. ``p`` (n, 3) georeferenced points (the final mounting), ``t``
    their times, ``line`` their flight lines, ``spans`` {line: (t_start, t_end)} of every line,
    ``line_sd`` {line: (3,) m} the trajectory's position sd per line. Returns (StripCorrections
    for every line of ``spans``, the adjustment)."""
    from aeromap.cloud.plane_adjustment import adjust

    ids = np.array(sorted(spans), np.int64)
    t0 = np.array([spans[i][0] for i in ids])
    t1 = np.array([spans[i][1] for i in ids])
    mid = 0.5 * (t0 + t1)
    sub = planes.point
    unit = np.searchsorted(ids, line[sub])
    model = TrajectoryCorrections(np.asarray(p, np.float64)[sub], 0, unit, len(ids),
                                  tau=(t[sub] - mid[unit]) if drift else None)
    sd = np.array([np.broadcast_to(line_sd.get(int(i), default_sd), 3) for i in ids], np.float64)
    half = np.maximum(0.5 * (t1 - t0), 1.0)[:, None]
    prior = model.prior_information(sd, sd / half if drift else None)
    group_unit = np.searchsorted(ids, planes.group_line)
    adj = adjust(planes, model, model.columns(group_unit), np.zeros(model.n_global), np.ones(model.n_global, bool),
                 prior_information=prior)
    values = model.offsets(adj.x)
    sds = np.sqrt(np.maximum(np.diag(adj.cov), 0.0)).reshape(len(ids), model.per_unit)
    zero = np.zeros((len(ids), 3))
    return StripCorrections(ids, t0, t1, values[:, :3], values[:, 3:] if drift else zero, sds[:, :3],
                            sds[:, 3:] if drift else zero), adj


def plane_thickness(p: np.ndarray, planes: Planes) -> float | None:
    """RMS distance of the plane points (all lines together) to each plane's best fit (m)."""
    from aeromap.cloud.accuracy import group_moments

    if not len(p):
        return None
    _, count, _, cov = group_moments(planes.plane_of_point, np.asarray(p, np.float64))
    smallest = np.linalg.eigvalsh(cov)[:, 0]
    return float(np.sqrt(np.sum(count * np.maximum(smallest, 0.0)) / np.sum(count)))

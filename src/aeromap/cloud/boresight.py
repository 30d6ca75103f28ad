"""Boresight self-calibration: the lidar's mounting found from the planes that overlapping flight
lines saw.

A return measured at lidar time t as the vector s (sensor frame) lies at

    p = pos(t + dt) + C_body_to_ned(t + dt) . (R(roll, pitch, yaw) . C_rig . s + lever_rig + dl)

where C_rig and lever_rig are the rig file's mounting, R = euler_to_dcm (ZYX) the boresight
error turned in the body frame (:meth:`aeromap.rig.Mounting.turned`), dl the lever-arm error
(body frame, m) and dt the lidar-to-trajectory time offset (s). The seven parameters x = (roll,
pitch, yaw, dx, dy, dz, dt) are estimated together with the planes by
:func:`aeromap.cloud.plane_adjustment.adjust`; dp/dx is analytic for the angles (dR/droll =
Rz Ry Rx [e_x]x, dR/dpitch = Rz Ry [e_y]x Rx, dR/dyaw = [e_z]x Rz Ry Rx) and the lever arm (C),
and a central difference along the trajectory for dt.

Coarse to fine: the first round finds planes with loose tolerances (before calibration the lines
disagree by decimetres) and adjusts the angles only; each later round georeferences again with
the current estimate, finds the planes with tolerances from the lidar's noise and adjusts every
parameter asked for, until the estimate moves by less than a tenth of its standard deviation.

Separability. From the reduced normal matrix (planes eliminated) each parameter's standard
deviation is turned into the displacement it causes: sd_j times the RMS over the plane points of
|dp/dx_j|. A parameter whose 1-sigma uncertainty moves the points by more than the lidar's own
point noise, and whose estimate is within :data:`SIGNIFICANT` sds of the rig file's value, is *not
determined* by this flight's geometry (a vertical lever-arm error shifts every line alike; lever
arm and angles trade off on parallel lines at one height): it is reported as such, held at the
rig file's value and the rest adjusted again without it. One the data place many sds away from
the rig's value is kept with its (large) sd: holding it at a value the data reject would push
its error into every other parameter. Pairs of parameters
correlated beyond 0.9 are reported as trading off.

The trajectory's attitude error. An attitude error the trajectory keeps while several lines are
flown turns their points exactly as a boresight error does: no adjustment along that trajectory
can tell the two apart, so the angles' standard deviations carry it on top of what the
adjustment sees (:func:`shared_attitude_variance`): the variance of the lines' mean attitude
error, weighted as the adjustment weights the lines, from the trajectory's own attitude sd, the
error kept within each line and correlated between lines by the correlation time the
trajectory's sd series shows (:func:`attitude_correlation_time`; a few seconds for an INS, so
lines flown a quarter of a minute apart are nearly independent). The fully shared bound (one
error for the whole flight) is the trajectory's sd itself; the caller reports it beside. An angle whose estimate lies within
:data:`SIGNIFICANT` of these standard deviations of the rig file's value is held at the rig
file's value (reported as not significant, with its estimate): the flight does not show a
mounting error there that the trajectory's own attitude error could not make, and writing it
into the rig would carry this flight's trajectory error into every later one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba as nb
import numpy as np

from aeromap import frames
from aeromap.cloud.georef import PoseTrack, georeference_along
from aeromap.cloud.plane_adjustment import Adjustment, adjust
from aeromap.cloud.planes import KINDS, Planes, find_planes
from aeromap.nav.strapdown import skew

PARAMETERS = ("roll", "pitch", "yaw", "lever_x", "lever_y", "lever_z", "time_offset")
UNITS = ("rad", "rad", "rad", "m", "m", "m", "s")
GROUPS = {"boresight": (0, 1, 2), "lever": (3, 4, 5), "time": (6,)}
MAX_CORRELATION = 0.9  # reported as trading off
TIED = 0.5  # dropped with an undetermined parameter it correlates with, when it is the less wanted one
SIGNIFICANT = 3.0  # an estimate this many sds from the rig's value is kept, however loosely determined


def euler_derivatives(rpy) -> np.ndarray:
    """d euler_to_dcm / d(roll, pitch, yaw) at ``rpy`` (rad): (3, 3, 3), first index the angle."""
    r, p, y = rpy
    Rx = frames.euler_to_dcm(r, 0.0, 0.0)
    Ry = frames.euler_to_dcm(0.0, p, 0.0)
    Rz = frames.euler_to_dcm(0.0, 0.0, y)

    ex, ey, ez = (skew(e) for e in np.eye(3))
    return np.stack([Rz @ Ry @ Rx @ ex, Rz @ Ry @ ey @ Rx, ez @ Rz @ Ry @ Rx])


@nb.njit(cache=True, parallel=True)
def _mounted_points(origin, C, b_nominal, R_err, lever, D, normal, jacobian, p, J):
    """p = origin + C (R_err b_nominal + lever); with ``jacobian`` J[:, k] = n . C D_k b_nominal (angles)
    and J[:, 3 + k] = n . C e_k (lever arm), n the point's plane normal."""
    for i in nb.prange(len(p)):
        b0, b1, b2 = b_nominal[i, 0], b_nominal[i, 1], b_nominal[i, 2]
        v0 = R_err[0, 0] * b0 + R_err[0, 1] * b1 + R_err[0, 2] * b2 + lever[0]
        v1 = R_err[1, 0] * b0 + R_err[1, 1] * b1 + R_err[1, 2] * b2 + lever[1]
        v2 = R_err[2, 0] * b0 + R_err[2, 1] * b1 + R_err[2, 2] * b2 + lever[2]
        for r in range(3):
            p[i, r] = origin[i, r] + C[i, r, 0] * v0 + C[i, r, 1] * v1 + C[i, r, 2] * v2
        if jacobian:
            # n^T C: the normal in the body frame
            m0 = normal[i, 0] * C[i, 0, 0] + normal[i, 1] * C[i, 1, 0] + normal[i, 2] * C[i, 2, 0]
            m1 = normal[i, 0] * C[i, 0, 1] + normal[i, 1] * C[i, 1, 1] + normal[i, 2] * C[i, 2, 1]
            m2 = normal[i, 0] * C[i, 0, 2] + normal[i, 1] * C[i, 1, 2] + normal[i, 2] * C[i, 2, 2]
            for k in range(3):
                w0 = D[k, 0, 0] * b0 + D[k, 0, 1] * b1 + D[k, 0, 2] * b2
                w1 = D[k, 1, 0] * b0 + D[k, 1, 1] * b1 + D[k, 1, 2] * b2
                w2 = D[k, 2, 0] * b0 + D[k, 2, 1] * b1 + D[k, 2, 2] * b2
                J[i, k] = m0 * w0 + m1 * w1 + m2 * w2
            J[i, 3], J[i, 4], J[i, 5] = m0, m1, m2


@dataclass
class Trajectory:
    """Body-origin trajectory: ``t_gps`` (s, sorted), ``pos_ned`` (m), ``rpy`` (rad) and, when the
    filter gave them, their standard deviations ``pos_sd`` (m) and ``rpy_sd`` (rad), (n, 3) each."""

    t_gps: np.ndarray
    pos_ned: np.ndarray
    rpy: np.ndarray
    pos_sd: np.ndarray | None = None
    rpy_sd: np.ndarray | None = None

    def sd_at(self, t, default_pos_m: float, default_att_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(position sd (n, 3) m NED, attitude sd (n, 3) rad: roll, pitch, yaw, i.e. about the body
        axes) at times ``t``; the defaults where the trajectory has none."""
        t = np.asarray(t, np.float64)

        def at(sd, default):
            if sd is None:
                return np.full((len(t), 3), default)
            return np.stack([np.interp(t, self.t_gps, sd[:, k]) for k in range(3)], 1)

        return at(self.pos_sd, default_pos_m), at(self.rpy_sd, default_att_rad)


class MountingModel:
    """Points ``xyz_sensor`` measured at lidar times ``t`` (the rig's time offset applied) as a function
    of x (:data:`PARAMETERS`), and their derivatives: the model :func:`adjust` calls."""

    def __init__(self, t, xyz_sensor, traj: Trajectory, C_rig, lever_rig, dt_step: float = 0.02):
        self.t = np.asarray(t, np.float64)
        self.s = np.ascontiguousarray(xyz_sensor, np.float64)
        self.traj = traj
        self.track = PoseTrack.from_euler(traj.t_gps, traj.pos_ned, traj.rpy)  # quaternions once
        self._sensor_columns = (self.s[:, 0], self.s[:, 1], self.s[:, 2])
        self.C_rig = np.asarray(C_rig, np.float64)
        self.lever_rig = np.asarray(lever_rig, np.float64)
        self.b_nominal = self.s @ self.C_rig.T  # body-frame vector from the lidar, nominal mounting
        self.dt_step = dt_step
        self.time_derivative = True
        self._pose_key = None

    def mounting(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(C_sensor_to_body, lever arm) for parameters x."""
        return frames.euler_to_dcm(*x[:3]) @ self.C_rig, self.lever_rig + x[3:6]

    def points(self, x, t_shift: float = 0.0) -> np.ndarray:
        R, lever = self.mounting(x)
        return np.ascontiguousarray(georeference_along(self.track, self.t + x[6] + t_shift, self._sensor_columns,
                                                       R, lever))

    def __call__(self, x, normal=None):
        """Points (m, 3) for parameters x; given the points' plane normals (m, 3) also J (m, 7) =
        normal . dp/dx (the time-offset column only when ``self.time_derivative``)."""
        origin, C = self._pose_at(x[6])
        p = np.empty_like(origin)
        jacobian = normal is not None
        J = np.zeros((len(p) if jacobian else 0, len(PARAMETERS)))
        _mounted_points(origin, C, self.b_nominal, frames.euler_to_dcm(*x[:3]), self.lever_rig + x[3:6],
                        euler_derivatives(x[:3]), np.ascontiguousarray(normal) if jacobian else np.zeros((0, 3)),
                        jacobian, p, J)
        if not jacobian:
            return p
        if self.time_derivative:
            dp_dt = (self.points(x, self.dt_step) - self.points(x, -self.dt_step)) / (2 * self.dt_step)
            J[:, 6] = np.einsum("ij,ij->i", normal, dp_dt)
        return p, J

    def _pose_at(self, dt):
        """Body origin (n, 3) and C_body_to_ned (n, 3, 3) at every point time (cached per dt)."""
        if self._pose_key != dt:
            t = self.t + dt
            zero = np.zeros(len(t))
            origin = np.ascontiguousarray(georeference_along(self.track, t, (zero, zero, zero), np.zeros((3, 3)),
                                                             np.zeros(3)))
            cols = [georeference_along(self.track, t, (zero, zero, zero), np.zeros((3, 3)), e) - origin
                    for e in np.eye(3)]
            self._pose_cache = (origin, np.stack(cols, 2))
            self._pose_key = dt
        return self._pose_cache


DROP_ORDER = ("lever_z", "lever_y", "lever_x", "time_offset", "yaw", "pitch", "roll")  # least wanted first


@dataclass
class MountingCalibration:
    """What a calibration found: ``x`` (:data:`PARAMETERS`, relative to the rig file: what the
    calibrated rig changes), its covariance ``cov`` (the adjustment's, ``cov_adjustment``, plus the
    trajectory's attitude error shared by the lines, ``attitude_variance`` (3,) rad^2 on the
    angles), ``estimate`` (x before the angles that are not significant were held at the rig
    file's value, see ``not_significant``), which parameters were asked for, estimated, or found
    not determined (and why), the trade-offs, each parameter's 1-sigma displacement of the points
    (m), the last adjustment and its planes, and one summary per round."""

    x: np.ndarray
    cov: np.ndarray
    requested: np.ndarray
    estimated: np.ndarray
    not_determined: dict
    tradeoffs: list
    displacement_sd_m: np.ndarray
    adjustment: Adjustment
    planes: Planes
    cov_adjustment: np.ndarray
    attitude_variance: np.ndarray
    attitude_correlation_s: np.ndarray
    estimate: np.ndarray
    not_significant: dict = field(default_factory=dict)
    rounds: list = field(default_factory=list)

    @property
    def sd(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))

    @property
    def sd_adjustment(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov_adjustment), 0.0))


def requested_mask(estimate) -> np.ndarray:
    mask = np.zeros(len(PARAMETERS), bool)
    for name in estimate:
        mask[list(GROUPS[name])] = True
    return mask


def separability(adj: Adjustment, n_report: int):
    """Per global parameter: its 1-sigma displacement of the points (m): the honest standard
    deviation (:func:`honest_covariance`) times how far the parameter moves the points along their
    plane normals per unit; inf when the information leaves a direction free that involves it; NaN
    when not estimated. Also the pairs among the first ``n_report`` parameters correlated beyond
    :data:`MAX_CORRELATION`.

    Free directions are found on the information (reduced normal matrix plus priors) scaled to
    displacement units and decomposed: an exactly free direction gets infinite variance instead of
    the arbitrary finite number a numerical inverse would give."""
    est = np.flatnonzero(adj.estimated)
    S = 1.0 / np.maximum(adj.jacobian_scale[est], 1e-30)
    Ny = (adj.normal_matrix + np.diag(adj.prior_information)) * np.outer(S, S)
    lam, V = np.linalg.eigh(0.5 * (Ny + Ny.T))
    free = lam <= max(lam.max(), 1e-300) * 1e-12
    touches_free = (np.abs(V[:, free]) > 1e-6).any(axis=1)
    sd = np.sqrt(np.diag(honest_covariance(adj, len(adj.x))))
    disp_sd = np.full(len(adj.x), np.nan)
    disp_sd[est] = np.where(touches_free, np.inf, sd[est] * adj.jacobian_scale[est])
    ridge = np.linalg.inv(Ny + np.eye(len(est)) * max(lam.max(), 1e-300) * 1e-9)
    d = np.sqrt(np.diag(ridge))
    corr = ridge / np.outer(d, d)
    mine = np.flatnonzero(est < n_report)
    pairs = [(PARAMETERS[est[i]], PARAMETERS[est[j]], float(corr[i, j]))
             for i in mine for j in mine if j > i and abs(corr[i, j]) > MAX_CORRELATION]
    full = np.zeros((n_report, n_report))
    full[np.ix_(est[mine], est[mine])] = corr[np.ix_(mine, mine)]
    return disp_sd, pairs, full


def segments(t, line, seconds: float) -> np.ndarray:
    """Per point: its segment (1, 2, ...; 0 for line 0), consecutive ``seconds`` of its flight line."""
    t, line = np.asarray(t, np.float64), np.asarray(line, np.int64)
    seg = np.zeros(len(t), np.int64)
    on = line > 0
    start = np.full(int(line.max()) + 1 if len(line) else 1, np.inf)
    np.minimum.at(start, line[on], t[on])
    key = line[on] * 1_000_000_000 + np.floor((t[on] - start[line[on]]) / seconds).astype(np.int64)
    _, inv = np.unique(key, return_inverse=True)
    seg[on] = inv + 1
    return seg


def calibrate_mounting(t, xyz_sensor, line, traj: Trajectory, C_rig, lever_rig, *, estimate=("boresight",),
                       point_noise_m: float = 0.03, default_pos_sd: float = 0.05,
                       default_att_sd: float = np.radians(0.02), cell: float = 3.0, glimpse_s: float = 1.0,
                       max_points_per_line: int = 30, max_horizontal_planes: int = 1000, max_rounds: int = 5,
                       attitude_correlation_s=None, seed: int = 0) -> MountingCalibration:
    """Boresight (and on request lever arm and time offset) of a lidar from its points (sensor frame,
    lidar times with the rig's time offset applied, flight line per point) along ``traj``.

    The trajectory's position error along each line is estimated alongside as an offset and a drift
    (nuisance parameters; prior: the trajectory's own position sd, ``default_pos_sd`` m where it
    has none): otherwise centimetres of error between lines pass for a boresight angle on walls
    tens of metres away. Its attitude error is what limits the result; it is not estimated (a
    per-line rotation is exactly a boresight, told apart only by a prior) but propagated: the
    points are grouped by plane, line and *glimpse* (``glimpse_s`` seconds: the attitude error is
    shared within about a second and changes after), each group sharing an offset whose variance is
    the trajectory's attitude sd times the lever of its points. Without that, a line's view of a
    wall from the front and from the back of the scan fan, seconds apart, would tell the attitude
    noise between the two instants as a boresight. The standard deviations are the larger of the
    model's and the flight-line cluster-robust ones (:func:`aeromap.cloud.plane_adjustment.adjust`),
    which see what the model still misses. ``point_noise_m``: the lidar's range noise (rig),
    which sets the plane tolerances after the first round. ``x`` is relative to ``C_rig``/``lever_rig``.
    ``attitude_correlation_s`` (3,) s: the trajectory's attitude error correlation time for
    :func:`shared_attitude_variance` (default: :func:`attitude_correlation_time` of its sd series;
    inf: one error for the whole flight); a trajectory that states no attitude sd is taken as exact
    there (``default_att_sd`` only weights the glimpses).
    """
    from aeromap.cloud.strips import TrajectoryCorrections

    t = np.asarray(t, np.float64)
    xyz_sensor = np.asarray(xyz_sensor, np.float64)
    line = np.asarray(line, np.int64)
    glimpse = segments(t, line, glimpse_s)
    pos_sd, att_sd = traj.sd_at(t, default_pos_sd, default_att_sd)
    att_sd_stated = att_sd if traj.rpy_sd is not None else np.zeros_like(att_sd)  # none stated: an exact attitude
    tau_att = attitude_correlation_time(traj.t_gps, traj.rpy_sd) if attitude_correlation_s is None else \
        np.broadcast_to(np.asarray(attitude_correlation_s, np.float64), (3,))
    requested = requested_mask(estimate)
    everything = MountingModel(t, xyz_sensor, traj, C_rig, lever_rig)
    n_mount = len(PARAMETERS)
    x = np.zeros(n_mount)
    active = requested.copy()
    not_determined, rounds = {}, []
    limits = {"horizontal": max_horizontal_planes}
    adj = planes = disp_sd = None
    tradeoffs = []
    settled = False
    for rnd in range(1, max_rounds + 1):
        first = rnd == 1
        tol = dict(max_thickness=max(0.25, 5 * point_noise_m), max_angle_deg=5.0, max_offset=1.5) if first else \
            dict(max_thickness=max(0.05, 3 * point_noise_m), max_angle_deg=3.0, max_offset=max(0.15, 5 * point_noise_m))
        planes = find_planes(everything.points(x), line, cell=cell, max_points_per_line=max_points_per_line,
                             max_planes=limits, split_by=glimpse, seed=seed, **tol)
        if planes.count < 3:
            raise ValueError(f"only {planes.count} planes seen by two or more flight lines: nothing to calibrate on")
        sub = planes.point
        line_ids = np.unique(planes.group_line)
        mount = MountingModel(t[sub], xyz_sensor[sub], traj, C_rig, lever_rig)
        mount.time_derivative = bool(active[6])
        line_of = np.searchsorted(line_ids, line[sub])
        mid = _unit_mean(t[sub], line_of, len(line_ids))
        tau = t[sub] - mid[line_of]
        model = TrajectoryCorrections(mount, n_mount, line_of, len(line_ids), tau=tau)
        group_line = np.searchsorted(line_ids, planes.group_line)
        columns = model.columns(group_line)
        line_pos_sd = _unit_mean(pos_sd[sub], line_of, len(line_ids))
        half = np.maximum(_unit_mean(np.abs(tau), line_of, len(line_ids)), 1.0)[:, None]
        prior = model.prior_information(line_pos_sd, line_pos_sd / half)
        wanted = np.concatenate([active & (requested_mask(("boresight",)) if first and active[:3].any() else True),
                                 np.ones(model.n_global - n_mount, bool)])
        x_full = np.concatenate([x, np.zeros(model.n_global - n_mount)])
        shared = attitude_variance(mount, x, planes, att_sd[sub])
        while True:
            adj = adjust(planes, model, columns, x_full, wanted, prior_information=prior, clusters=group_line,
                         group_variance=shared, max_iterations=10 if first else 30)
            disp_sd, tradeoffs, corr = separability(adj, n_mount)
            att_var = shared_attitude_variance(mount, adj, planes, att_sd_stated[sub], shared, group_line,
                                               len(line_ids), tau_att)
            sd_all = np.sqrt(np.maximum(np.diag(with_attitude(honest_covariance(adj, n_mount), att_var,
                                                              adj.estimated)), 0.0))
            significant = np.abs(adj.x[:n_mount]) > SIGNIFICANT * sd_all  # the data say: not the rig's value
            bad = [j for j in range(n_mount) if wanted[j] and not disp_sd[j] <= adj.sigma_point
                   and not significant[j]]
            if not bad or first or settled:  # the first round only aligns coarsely: too early to judge
                break
            # the lever arm and time offset go first: those undetermined and those trading off with an
            # undetermined angle; angles still undetermined then go together, once (held at the rig's
            # value, each would otherwise spoil the fit the others are judged on)
            extras = [k for k in range(3, n_mount) if wanted[k] and
                      (k in bad or any(abs(corr[b, k]) > TIED for b in bad if b < 3))]
            drop = extras or [b for b in bad if b < 3]
            for j in drop:
                name = PARAMETERS[j]
                partners = [f"{a if b == name else b} (correlation {c:+.2f})" for a, b, c in tradeoffs if name in (a, b)]
                if j in bad:
                    not_determined[name] = (
                        f"not determined by this flight's geometry: its 1-sigma uncertainty moves the points by "
                        f"{_metres(disp_sd[j])}, more than their noise ({100 * adj.sigma_point:.1f} cm)"
                        + (f"; trades off with {', '.join(partners)}" if partners else "")
                        + "; held at the rig file's value")
                else:
                    others = ", ".join(f"{PARAMETERS[b]} (correlation {corr[b, j]:+.2f})" for b in bad
                                       if abs(corr[b, j]) > TIED)
                    not_determined[name] = (f"not determined together with {others}, which this flight's geometry "
                                            f"pins down only without it; held at the rig file's value")
                wanted[j] = active[j] = False
                x_full[j] = x[j] = 0.0
            if not extras:
                settled = True
                adj = adjust(planes, model, columns, x_full, wanted, prior_information=prior, clusters=group_line,
                             group_variance=shared)
                disp_sd, tradeoffs, corr = separability(adj, n_mount)
                att_var = shared_attitude_variance(mount, adj, planes, att_sd_stated[sub], shared, group_line,
                                               len(line_ids), tau_att)
                break
        est = adj.estimated[:n_mount]
        cov = honest_covariance(adj, n_mount)
        sd_now = np.sqrt(np.diag(cov))[est]
        moved = np.abs(adj.x[:n_mount] - x)[est]
        x = adj.x[:n_mount].copy()
        rounds.append({"round": rnd, "planes": int(planes.count), "points": int(len(sub)), "lines": int(len(line_ids)),
                       "planes_by_kind": {k: int((planes.kind == i).sum()) for i, k in enumerate(KINDS)},
                       "estimated": [PARAMETERS[j] for j in np.flatnonzero(est)],
                       "x": x.tolist(), "sd": np.sqrt(np.diag(cov)).tolist(),
                       "sd_model": adj.sd[:n_mount].tolist(), "sd_trajectory_attitude": np.sqrt(att_var).tolist(),
                       "sd_robust": np.sqrt(np.diag(adj.cov_robust))[:n_mount].tolist(),
                       "sigma_point_m": adj.sigma_point, "sigma_group_m": adj.sigma_group, "sigma0": adj.sigma0,
                       "iterations": adj.iterations, "converged": adj.converged})
        if not first and (not wanted[:n_mount].any() or np.all(moved <= 0.2 * np.maximum(sd_now, 1e-15))):
            break
    estimate = x.copy()
    cov_total = with_attitude(cov, att_var, adj.estimated)
    sd_total = np.sqrt(np.diag(cov_total))
    hold = [j for j in range(3) if adj.estimated[j] and abs(x[j]) <= SIGNIFICANT * sd_total[j]]
    not_significant = {PARAMETERS[j]: (f"not significant: {np.degrees(x[j]):+.4f} deg, within {SIGNIFICANT:g} sd "
                                       f"({np.degrees(sd_total[j]):.4f} deg, the trajectory's own attitude error "
                                       f"included) of the rig file's value; held at the rig file's value")
                       for j in hold}
    disp_sd = disp_sd[:n_mount].copy()
    if hold:  # the others adjusted again with these at the rig's value
        start = adj.x.copy()
        start[hold] = 0.0
        wanted[hold] = False
        adj = adjust(planes, model, columns, start, wanted, prior_information=prior, clusters=group_line,
                     group_variance=shared)
        kept = adj.estimated[:n_mount]
        disp_sd[kept] = separability(adj, n_mount)[0][:n_mount][kept]
        cov = honest_covariance(adj, n_mount)
        att_kept = shared_attitude_variance(mount, adj, planes, att_sd_stated[sub], shared, group_line, len(line_ids),
                                            tau_att)
        cov_total = with_attitude(cov, att_kept, adj.estimated)
        for target in (cov, cov_total):  # a held angle keeps the sd its estimate had, uncorrelated
            target[hold, :] = target[:, hold] = 0.0
        cov[hold, hold] = sd_total[hold] ** 2 - att_var[hold]
        cov_total[hold, hold] = sd_total[hold] ** 2
        att_var = np.where(np.isin(np.arange(3), hold), att_var, att_kept)
        x = adj.x[:n_mount].copy()
    return MountingCalibration(x=x, cov=cov_total, requested=requested,
                               estimated=adj.estimated[:n_mount] | np.isin(np.arange(n_mount), hold),
                               not_determined=not_determined, tradeoffs=tradeoffs, displacement_sd_m=disp_sd,
                               adjustment=adj, planes=planes, cov_adjustment=cov, attitude_variance=att_var,
                               attitude_correlation_s=np.asarray(tau_att, np.float64).copy(),
                               estimate=estimate, not_significant=not_significant, rounds=rounds)


def shared_attitude_variance(mount: MountingModel, adj: Adjustment, planes: Planes, att_sd: np.ndarray,
                             group_variance: np.ndarray, group_line: np.ndarray, n_lines: int,
                             correlation_s) -> np.ndarray:
    """Variance (3,) rad^2 that the trajectory's attitude error shared by the flight lines gives the
    roll, pitch and yaw found: sum_l sum_m w_l w_m sd_l sd_m rho_lm per angle, sd_l the trajectory's
    attitude sd at line l's plane points (``att_sd`` (m, 3) rad, about the body axes), w_l line l's
    share of the information on that angle (its groups' n . dp/dangle, weighted as the adjustment
    weighted them, each group's shared offset taken out: sum a J^2 - c (sum a J)^2,
    Sherman-Morrison), rho_lm = exp(-|t_l - t_m| / tau) between the lines' mean times with the
    error's correlation time tau (``correlation_s`` (3,) s; inf: one error for the whole flight).

    An attitude error kept over a line turns its points as a boresight would: the angles found are
    the lines' information-weighted mean of (boresight + that line's attitude error), and this is
    that mean's variance. Within a line the error is taken as kept (the conservative side: the
    trajectory's error keeps a slowly varying part beyond its correlation time); lines further
    apart than tau are nearly independent (sum_l w_l^2 sd_l^2); an infinite tau gives the
    trajectory's sd itself, the upper bound."""
    x = adj.x[:len(PARAMETERS)]
    _, J = mount(x, adj.plane_normal[planes.plane_of_point])
    a = adj.weight / adj.sigma_point ** 2
    starts = planes.group_start[:-1]
    sum_a = np.add.reduceat(a, starts)
    sum_aj = np.add.reduceat(a[:, None] * J[:, :3], starts)
    sum_aj2 = np.add.reduceat(a[:, None] * J[:, :3] ** 2, starts)
    s2 = adj.sigma_group ** 2 + group_variance
    info = adj.group_weight[:, None] * (sum_aj2 - (s2 / (1.0 + s2 * sum_a))[:, None] * sum_aj ** 2)
    per_line = np.stack([np.bincount(group_line, weights=info[:, k], minlength=n_lines) for k in range(3)], 1)
    line_of_point = group_line[planes.group_of_point]
    line_var = _unit_mean(att_sd ** 2, line_of_point, n_lines)
    share = per_line / np.maximum(per_line.sum(0), 1e-300)
    line_t = _unit_mean(mount.t, line_of_point, n_lines)
    gap = np.abs(line_t[:, None] - line_t[None, :])
    out = np.empty(3)
    for k in range(3):
        rho = np.ones_like(gap) if np.isinf(correlation_s[k]) else np.exp(-gap / max(correlation_s[k], 1e-9))
        ws = share[:, k] * np.sqrt(line_var[:, k])
        out[k] = ws @ rho @ ws
    return out


def attitude_correlation_time(t_gps: np.ndarray, rpy_sd: np.ndarray | None, step_s: float = 0.1) -> np.ndarray:
    """Correlation time (3,) s of the trajectory's roll, pitch and yaw errors, from its own attitude sd
    series (``rpy_sd`` (n, 3) rad at ``t_gps``): the lag at which the autocorrelation of the sd's
    fluctuation falls below 1/e. A filter's error evolves with the same closed-loop dynamics,
    (I - K H) Phi, that let its covariance relax after the information changes (a turn, an
    acceleration, an outage), so the sd's memory is the error's. Zero where the sd does not vary
    (nothing to tell: the lines are then taken as independent); the series' span where it never
    falls (as good as one error for the whole flight)."""
    if rpy_sd is None or len(t_gps) < 3:
        return np.zeros(3)
    grid = np.arange(t_gps[0], t_gps[-1], step_s)
    out = np.zeros(3)
    for k in range(3):
        v = np.interp(grid, t_gps, rpy_sd[:, k])
        if len(v) < 3 or np.ptp(v) <= 1e-9 * max(float(np.abs(v).max()), 1e-300):
            continue
        v = v - v.mean()
        power = float(v @ v)
        n = 1 << int(np.ceil(np.log2(2 * len(v))))
        f = np.fft.rfft(v, n)
        acf = np.fft.irfft(f * np.conj(f), n)[:len(v)] / power
        below = np.flatnonzero(acf < np.exp(-1.0))
        if not len(below):
            out[k] = grid[-1] - grid[0]
            continue
        i = int(below[0])  # between lags i - 1 and i: linear interpolation
        out[k] = step_s * (i - 1 + (acf[i - 1] - np.exp(-1.0)) / max(acf[i - 1] - acf[i], 1e-12))
    return out


def with_attitude(cov: np.ndarray, attitude_variance: np.ndarray, estimated: np.ndarray) -> np.ndarray:
    """``cov`` of the mounting parameters with the trajectory's shared attitude variance (3,) added
    to the estimated angles."""
    out = cov.copy()
    angles = np.flatnonzero(np.asarray(estimated[:3], bool))
    out[angles, angles] += attitude_variance[angles]
    return out


def attitude_variance(mount: MountingModel, x, planes: Planes, att_sd: np.ndarray) -> np.ndarray:
    """Per (plane, line) group: the variance (m^2) of the offset along the plane normal that the
    trajectory's attitude uncertainty (``att_sd`` (m, 3) rad about the body axes, at the plane
    points) gives its points: sum_j sd_j^2 ((b x C^T n)_j)^2, b the body-frame vector from the lidar,
    averaged over the group (the error is shared by a patch seen within a second or two)."""
    origin, C = mount._pose_at(x[6])
    b = np.einsum("nji,nj->ni", C, mount(x) - origin)  # body frame
    n_body = np.einsum("nji,nj->ni", C, planes.normal[planes.plane_of_point])
    var = np.sum((att_sd * np.cross(b, n_body)) ** 2, axis=1)
    return np.add.reduceat(var, planes.group_start[:-1]) / np.diff(planes.group_start)


def honest_covariance(adj: Adjustment, n: int) -> np.ndarray:
    """Covariance of the first ``n`` parameters: standard deviations the larger of the model's and the
    cluster-robust ones, correlations the robust ones (the model's without clusters). The robust one
    sees the errors the model treats as independent but a flight line shares (its attitude error);
    the model's stays the floor where few lines make the robust one itself uncertain."""
    model = adj.cov[:n, :n]
    robust = model if adj.cov_robust is None else adj.cov_robust[:n, :n]
    sd = np.sqrt(np.maximum(np.diag(model), np.diag(robust)))
    d = np.sqrt(np.diag(robust))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.where(np.outer(d, d) > 0, robust / np.outer(d, d), 0.0)
    np.fill_diagonal(corr, 1.0)
    return corr * np.outer(sd, sd)


def _unit_mean(values: np.ndarray, unit: np.ndarray, n: int) -> np.ndarray:
    """Mean per unit of (m,) or (m, k) values: (n,) or (n, k)."""
    count = np.maximum(np.bincount(unit, minlength=n), 1)
    if values.ndim == 1:
        return np.bincount(unit, weights=values, minlength=n) / count
    return np.stack([np.bincount(unit, weights=values[:, k], minlength=n) for k in range(values.shape[1])],
                    1) / count[:, None]


def _metres(v: float) -> str:
    if not np.isfinite(v):
        return "an unbounded distance (the geometry leaves it free)"
    return f"{100 * v:.1f} cm" if v < 1.0 else f"{v:.1f} m"

"""``aeromap trajectory``: a flight's IMU and GNSS tables -> the filtered trajectory of the body origin.

Filters: ``ins`` (error-state GNSS/INS with RTS smoother, :mod:`aeromap.nav.ins`), ``kf12``
and ``kf18`` (the thesis's linear filters, :mod:`aeromap.nav.linear_kf`). Output: a table
(Parquet or CSV) with ``t_gps``, ``lat``, ``lon`` (rad), ``h``, ``n``, ``e``, ``d`` (NED at
the flight origin), ``vn``, ``ve``, ``vd``, ``roll``, ``pitch``, ``yaw`` (rad), their standard
deviations (``sd_n`` .. ``sd_yaw``) and position covariances (``cov_ne``, ``cov_nd``,
``cov_ed``); beside it ``<name>.gnss.<ext>`` with one row per GNSS epoch (innovation,
NIS, flag) and ``<name>.json`` naming the flight, filter, options and what the filter found.

The ``ins`` run, with nothing but the rig and the data (:func:`solve_ins`):

1. The configuration from the rig and the caller's overrides (:func:`aeromap.nav.config.build_config`):
   the platform kind sets the constraints.
2. GNSS variances from the reported sds (floored by the rig's), inflated by quality; the
   withheld epochs (``--outages``) are marked and never read again, by anything.
3. Rest from the IMU (and the usable GNSS speeds); the GNSS velocity's lag behind its position
   (:func:`aeromap.nav.gnss_timing.velocity_lag`); the IMU noise of the flight in motion
   (:func:`aeromap.nav.noise.in_motion`, at least the rig's).
4. Level and gyro bias at the start; the heading from a bank of filters over heading
   hypotheses (:func:`aeromap.nav.align.align_heading`), or the IMU's own attitude when it has
   one that agrees with that, or as asked; then the noise scaled by variance matching over
   GNSS gaps of the filter's own (:func:`match_noise`).
5. The forward pass with the IMU-GNSS time offset (and its drift, kept when significant) as
   states (``--time-offset auto``), watched by :mod:`aeromap.nav.health`: a diverged pass is
   re-initialized (the next heading hypothesis, wider initial uncertainty) and, if that fails
   too, the run stops with an error.
6. The RTS smoother; the table is produced a chunk at a time while it is written.

The trajectory is given on the GNSS time scale (``t_gps`` = IMU time + the time offset);
``time_scale="imu"`` keeps the IMU's clock.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from aeromap import frames
from aeromap.errors import AeromapError, ConfigError
from aeromap.formats import rtklib_pos
from aeromap.nav import align, gnss_errors, gnss_timing, health, ins, linear_kf
from aeromap.nav import noise as imu_noise
from aeromap.nav.config import InsConfig, build_config
from aeromap.nav.states import (ATT, COV_ATT, COV_POS, GNSS_ERR, NOM_GNSS_ERR, POS, TIME_OFF, TIME_RATE, VEL,
                                initial_covariance)
from aeromap.nav.strapdown import apply_position_correction, radii, skew
from aeromap.pipeline.files import temp_path as staged_path
from aeromap.pipeline.navdata import GnssTable, ImuTable
from aeromap.pipeline.spill import DiskNodeStore
from aeromap.pipeline.tables import TableWriter, json_default, origin_metadata, table_kind, write_table
from aeromap.rig import Rig

FILTERS = ("kf12", "kf18", "ins")
TIME_SCALES = ("gnss", "imu")
REINIT_ATTEMPTS = 2
SHARE_STEP = 0.5  # the side passes' noise factor: a share is the secant of the predicted covariance over [0.5, 1]
MATCH_ITERATIONS = 2  # passes of variance matching (the predicted variance is not quite proportional)
GNSS_MODEL_SPAN_S = 900.0  # the GNSS error model is found over this much of the flight
DRIFT_SIGNIFICANCE = 3.0  # a time-offset drift smaller than this many of its sds is dropped (the simpler model)


@dataclass(frozen=True)
class Outages:
    """GNSS withheld in [first + k·every, first + k·every + length) s after the first epoch,
    no window starting within ``margin`` s of the last epoch."""

    first: float
    every: float
    length: float
    margin: float = 30.0

    @classmethod
    def parse(cls, text: str) -> "Outages":
        try:
            parts = [float(v) for v in text.split(":")]
        except ValueError:
            parts = []
        if len(parts) not in (3, 4) or not np.isfinite(parts).all() or parts[1] <= 0 or parts[2] <= 0:
            raise ConfigError(f"--outages {text!r}: expected FIRST:EVERY:LENGTH[:MARGIN] seconds, EVERY and LENGTH > 0")
        return cls(*parts)

    def windows(self, t_first: float, t_last: float) -> np.ndarray:
        starts = t_first + self.first + self.every * np.arange(int(max(0.0, t_last - t_first) / self.every) + 2)
        starts = starts[starts < t_last - self.margin]
        return np.stack([starts, starts + self.length], 1) if len(starts) else np.zeros((0, 2))

    def text(self) -> str:
        return f"{self.first:g}:{self.every:g}:{self.length:g}:{self.margin:g}"


def in_windows(t: np.ndarray, windows: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(t), bool)
    for a, b in windows:
        inside |= (t >= a) & (t < b)
    return inside


# --------------------------------------------------------------------------- measurements and start


def gnss_measurements(gnss: GnssTable, cfg: InsConfig, withheld: np.ndarray) -> tuple[ins.GnssArrays, np.ndarray,
                                                                                       np.ndarray]:
    """(epochs for the filter, preset flags, sd used per epoch): reported sd, at least the rig's
    GNSS noise, inflated by quality, and the update of float/DGNSS/single epochs weighted down
    for their correlated errors (``not_fixed_correlation_s``): the stand-in that
    :func:`with_gnss_error_model` replaces by a correlated error state where it finds one.
    Withheld and unusable epochs get ``use`` False and their flag, and nothing of theirs is
    read (their values are replaced by NaN here)."""
    withheld = np.asarray(withheld, bool)
    usable = (gnss.quality > 0) & np.isfinite(gnss.llh).all(1) & ~withheld
    factor = np.array([cfg.quality_sd_factor.get(int(q), 10.0) for q in gnss.quality])
    sd = reported_sd(gnss, cfg) * factor[:, None]
    flag = np.where(withheld, ins.WITHHELD, np.where(usable, ins.ACCEPTED, ins.UNUSABLE))
    rate = 1.0 / np.median(np.diff(gnss.t)) if len(gnss.t) > 1 else 1.0
    correlated = np.where(gnss.quality == 1, 1.0, max(1.0, cfg.not_fixed_correlation_s * rate))
    vel = gnss.vel_ned if cfg.gnss_velocity else np.full_like(gnss.llh, np.nan)
    vel_sd = np.maximum(np.where(np.isfinite(gnss.vel_sd_ned), gnss.vel_sd_ned, 1.0), 0.01) * factor[:, None]
    hide = ~usable[:, None]
    sd = np.where(hide, np.nan, sd)
    arrays = ins.GnssArrays(np.ascontiguousarray(gnss.t, np.float64), np.where(hide, np.nan, gnss.llh),
                            sd ** 2, sd ** 2 * correlated[:, None], np.zeros_like(sd), np.ones_like(sd),
                            gnss.quality.astype(np.float64), usable, np.where(hide, np.nan, vel),
                            np.where(hide, np.nan, vel_sd ** 2))
    return arrays, flag, sd


def reported_sd(gnss: GnssTable, cfg: InsConfig) -> np.ndarray:
    """(m, 3) NED m: the solution's own sd, at least the rig's GNSS noise (10 m where none is reported)."""
    floor = np.maximum(np.asarray(cfg.gnss_floor_sd_m, np.float64), cfg.min_gnss_sd_m)
    return np.maximum(np.where(np.isfinite(gnss.sd_ned), gnss.sd_ned, 10.0), floor)


def with_gnss_error_model(cfg: InsConfig, gnss: GnssTable, arrays: ins.ImuArrays, meas: ins.GnssArrays, flags0,
                          base: ins.InsInit, heading: dict, att_sd: float, vel_lag: float
                          ) -> tuple[ins.GnssArrays, ins.InsInit, np.ndarray | None, dict]:
    """The GNSS error model from the data (:mod:`aeromap.nav.gnss_errors`): a forward pass with
    the stand-in weights over up to :data:`GNSS_MODEL_SPAN_S` s gives the INS's antenna velocity
    at each epoch; from it the white part of each quality's error, its correlated part and
    correlation time. Epochs given a correlated part are weighed by their white part (their
    quality factor and down-weighting dropped: the state replaces them); the others keep
    :func:`gnss_measurements`'s treatment. Returns (epochs, start with the GNSS error's
    covariance, sd per epoch for the epochs table or None if unchanged, report)."""
    use = meas.use
    present = set(np.unique(meas.quality[use]).astype(int).tolist())
    if cfg.gnss_error_model == "white" or not present & set(gnss_errors.CORRELATED):
        why = ("asked for (gnss_error_model white)" if cfg.gnss_error_model == "white" else
               "no epoch of a quality with correlated errors (RTK fixed: white)")
        return meas, base, None, {"model": "white", "why": why}
    start = with_heading(base, heading["yaw"], max(heading["sd"] or 0.0, cfg.yaw_sd0), cfg.lever_gnss_body)
    kcfg = cfg.kernel(_attitude_rows(cfg, len(arrays.att_rpy) > 0, heading), att_sd, vel_lag)
    fp = ins.ForwardPass(kcfg, arrays, meas, start, flags0, keep_nodes=False, details=True)
    fp.advance(int(np.searchsorted(arrays.t, arrays.t[base.i0] + GNSS_MODEL_SPAN_S)))
    total = np.where(use[:, None], reported_sd(gnss, cfg) ** 2, np.nan)
    white, corr, times, report = gnss_errors.model(meas.t, meas.llh, fp.epochs.vel_ant, use, meas.quality, total)
    modelled = use & (corr > 0).any(1)
    if not modelled.any():
        return meas, base, None, {"model": "white", "why": "no significant correlated part found", "qualities": report}
    keep = ~modelled[:, None]
    var = np.where(keep, meas.var, white)
    meas = meas._replace(var=var, var_update=np.where(keep, meas.var_update, white),
                         err_var=np.where(keep, 0.0, corr), err_time=np.where(keep, 1.0, times))
    j0 = int(base.how["epoch"])
    base = replace(base, P=gnss_errors.start_covariance(base.P, slice(ins.POS, ins.POS + 3),
                                                        slice(GNSS_ERR, GNSS_ERR + 3), var[j0], meas.err_var[j0]))
    sd = np.sqrt(np.where(use[:, None], var + meas.err_var, np.nan))
    return meas, base, sd, {"model": "gauss-markov", "epochs_modelled": int(modelled.sum()),
                            "span_s": min(GNSS_MODEL_SPAN_S, float(arrays.t[-1] - arrays.t[base.i0])),
                            "qualities": report,
                            "how": "white part from the second differences of the positions less the INS's motion, "
                                   "per quality; the rest of the reported variance time-correlated (Gauss-Markov "
                                   "per NED axis, restarted where the quality changes), its correlation time "
                                   "fitted to the structure function of the positions less the INS's motion"}


def rest_mask(imu: ImuTable, meas: ins.GnssArrays) -> np.ndarray:
    """Per IMU sample: at rest (the IMU still, and a usable GNSS speed nearby under 0.1 m/s)."""
    speed = np.hypot(meas.vel[:, 0], meas.vel[:, 1])
    known = meas.use & np.isfinite(speed)
    return align.detect_stationary(imu.t, imu.gyro_body, imu.accel_body, gnss_t=meas.t[known],
                                   gnss_speed=speed[known])


def noise_from_data(cfg: InsConfig, imu: ImuTable, rest: np.ndarray, rate: float) -> tuple[InsConfig, dict]:
    """The IMU noise densities for the filter: the flight's own in motion where larger than the rig's."""
    rig_g = np.broadcast_to(np.asarray(cfg.gyro_arw, np.float64), 3) * np.sqrt(rate)
    rig_a = np.broadcast_to(np.asarray(cfg.accel_vrw, np.float64), 3) * np.sqrt(rate)
    used = {"source": "rig", "rig_gyro_sd": rig_g.tolist(), "rig_accel_sd": rig_a.tolist()}
    if cfg.noise == "auto":
        moving = ~rest
        g = imu_noise.in_motion(imu.gyro_body, moving)
        a = imu_noise.in_motion(imu.accel_body, moving)
        used.update(in_motion_gyro_sd=g.tolist(), in_motion_accel_sd=a.tolist(),
                    moving_samples=int(moving.sum()))
        if np.isfinite(g).all() and np.isfinite(a).all():
            g, a = np.maximum(g, rig_g), np.maximum(a, rig_a)
            used["source"] = "in motion (second differences), at least the rig's"
            cfg = replace(cfg, gyro_arw=tuple(g / np.sqrt(rate)), accel_vrw=tuple(a / np.sqrt(rate)))
        else:
            used["source"] = "rig (too few samples in motion to measure)"
    g = np.broadcast_to(np.asarray(cfg.gyro_arw, np.float64), 3)
    a = np.broadcast_to(np.asarray(cfg.accel_vrw, np.float64), 3)
    used.update(gyro_sd=(g * np.sqrt(rate)).tolist(), accel_sd=(a * np.sqrt(rate)).tolist(),
                gyro_arw=g.tolist(), accel_vrw=a.tolist(), gyro_bias_walk=cfg.gyro_bias_walk,
                accel_bias_walk=cfg.accel_bias_walk, imu_rate_hz=rate,
                units="sd per sample at the IMU rate (rad/s, m/s²); densities per √Hz")
    return cfg, used


def match_noise(cfg: InsConfig, used: dict, arrays: ins.ImuArrays, meas: ins.GnssArrays, flags0, base: ins.InsInit,
                heading: dict, rest, rate: float, att_sd: float, vel_lag: float) -> tuple[InsConfig, dict]:
    """Variance matching: a forward pass with GNSS gaps of its own (:func:`aeromap.nav.noise.gap_schedule`)
    measures how far the prediction over a gap is from what the filter expects, and scales the IMU
    noise by that, between the rig's values (a sensor is no better than its data sheet) and the
    in-motion estimate scaled as measured. The accelerometer's and the gyro's noise get factors of
    their own, fitted to the prediction errors at several lead times inside the gaps
    (:func:`aeromap.nav.noise.fit_noise_scales`, with the shares of the predicted covariance from
    :func:`_probe_gaps`); where that fit cannot tell the two apart, one factor for both from the
    first epoch after each gap (:func:`aeromap.nav.noise.process_noise_scale`)."""
    k = np.clip(np.searchsorted(arrays.t, meas.t - base.time_offset), 0, len(arrays.t) - 1)
    hide, after = imu_noise.gap_schedule(meas.t, meas.use, ~np.asarray(rest, bool)[k],
                                         float(arrays.t[base.i0]) + base.time_offset + 60.0)
    meas_gaps = meas._replace(use=meas.use & ~hide)
    probes = imu_noise.gap_probes(meas.t, meas.use, hide)
    root = np.sqrt(rate)
    rig_g, rig_a = np.asarray(used["rig_gyro_sd"]) / root, np.asarray(used["rig_accel_sd"]) / root
    g0 = np.broadcast_to(np.asarray(cfg.gyro_arw, np.float64), 3)
    a0 = np.broadcast_to(np.asarray(cfg.accel_vrw, np.float64), 3)
    scale_g = scale_a = 1.0
    gaps, g, a = len(after), g0, a0
    drift_significant, fit = None, None
    i_end = int(np.searchsorted(arrays.t, meas.t[after[-1]] - base.time_offset)) + 1 if len(after) else 0
    iterations = MATCH_ITERATIONS if gaps >= imu_noise.CV_MIN_GAPS else 0
    for iteration in range(iterations):
        trial = replace(cfg, gyro_arw=tuple(g), accel_vrw=tuple(a))
        start = with_heading(base, heading["yaw"], max(heading["sd"] or 0.0, cfg.yaw_sd0), cfg.lever_gnss_body)
        kcfg = trial.kernel(_attitude_rows(cfg, len(arrays.att_rpy) > 0, heading), att_sd, vel_lag)
        flags = np.where(hide, ins.WITHHELD, flags0)
        if iteration == iterations - 1:  # the last pass, near the common level: is a split better?
            fp, shares = _probe_gaps(kcfg, arrays, meas_gaps, start, flags, probes[0])
        else:
            fp, shares = ins.ForwardPass(kcfg, arrays, meas_gaps, start, flags, keep_nodes=False), None
        fp.advance(i_end)  # the span of the gaps only
        step, gaps = imu_noise.process_noise_scale(fp.epochs.nis[after])
        drift_significant = _drift_significant(fp)
        fit = imu_noise.fit_noise_scales(*shares, probes[1], probes[2]) if shares else None
        step_a, step_g = (fit["accel"], fit["gyro"]) if fit and fit["usable"] else (step, step)
        scale_a, scale_g = scale_a * step_a, scale_g * step_g
        g, a = np.maximum(g0 * np.sqrt(scale_g), rig_g), np.maximum(a0 * np.sqrt(scale_a), rig_a)
    cfg = replace(cfg, gyro_arw=tuple(g), accel_vrw=tuple(a))
    two = fit is not None and fit["usable"]
    used = {**used, "variance_matching": {"gaps": gaps, "gap_s": imu_noise.CV_GAP_S,
                                          "scale": None if two else scale_a, "accel_scale": scale_a,
                                          "gyro_scale": scale_g, "method": "accel and gyro" if two else "one factor",
                                          "lead_times_s": list(imu_noise.GAP_LEADS_S), "fit": fit,
                                          "drift_significant": drift_significant},
            "gyro_sd": (g * root).tolist(), "accel_sd": (a * root).tolist(), "gyro_arw": g.tolist(),
            "accel_vrw": a.tolist()}
    if gaps >= imu_noise.CV_MIN_GAPS and not two:
        used["source"] += (f"; scaled by {np.sqrt(scale_a):.2f} (sd) to match the prediction errors over {gaps} "
                           f"GNSS gaps of {imu_noise.CV_GAP_S:g} s ({fit['reason']})")
    elif gaps >= imu_noise.CV_MIN_GAPS:
        used["source"] += (f"; accelerometers scaled by {np.sqrt(scale_a):.2f}, gyros by {np.sqrt(scale_g):.2f} (sd) "
                           f"to match the growth of the prediction errors at {len(imu_noise.GAP_LEADS_S)} lead times "
                           f"in {gaps} GNSS gaps of {imu_noise.CV_GAP_S:g} s ({fit['reason']})")
    return cfg, used


def _probe_gaps(kcfg, arrays: ins.ImuArrays, meas: ins.GnssArrays, start: ins.InsInit, flags,
                probe_epochs) -> tuple[ins.ForwardPass, tuple]:
    """A forward pass stopped at each probe epoch (hidden in a gap): the innovation it would see
    and the parts of its predicted covariance (NED, (p, 3) and three (p, 3, 3)): the rest, the
    accelerometer noise's share and the gyro noise's, each share being the secant of the pass's
    predicted covariance over that noise's factor in [:data:`SHARE_STEP`, 1] (two side passes with
    that noise scaled by SHARE_STEP, forked from the pass a gap's length (CV_GAP_S) before the gap's
    first hidden epoch, so the covariance the gap starts from feels it too, and run to its last
    probe). Returns the pass
    (advanced to the last probe) and (innovation, rest, accel share, gyro share)."""
    fp = ins.ForwardPass(kcfg, arrays, meas, start, flags, keep_nodes=False)
    quiet = [ins.ForwardPass(kcfg._replace(accel_psd=SHARE_STEP * kcfg.accel_psd), arrays, meas, start, flags,
                             keep_nodes=False),
             ins.ForwardPass(kcfg._replace(gyro_psd=SHARE_STEP * kcfg.gyro_psd), arrays, meas, start, flags,
                             keep_nodes=False)]
    p = len(probe_epochs)
    innov, S = np.zeros((p, 3)), np.zeros((3, p, 3, 3))
    previous = -1
    for n, j in enumerate(probe_epochs):
        seen = np.flatnonzero(meas.use[previous + 1:j])
        if n == 0 or len(seen):  # a new gap: the side passes start from the pass a gap's length before it
            first = previous + 1 + (int(seen[-1]) + 1 if len(seen) else 0)
            fp.advance(int(np.searchsorted(arrays.t, meas.t[first] - imu_noise.CV_GAP_S - fp.state.toff[0])))
            for side in quiet:
                side.state = fp.state.copy()
        i = int(np.searchsorted(arrays.t, meas.t[j] - fp.state.toff[0]))
        for pas in (fp, *quiet):
            pas.advance(i + 1)
        innov[n], H = _position_model(fp.state, arrays, meas, j, kcfg.lever)
        for k, pas in enumerate((fp, *quiet)):
            S[k, n] = H @ pas.state.P @ H.T + np.diag(meas.var[j])
        previous = j
    accel, gyro = (S[0] - S[1]) / (1.0 - SHARE_STEP), (S[0] - S[2]) / (1.0 - SHARE_STEP)
    return fp, (innov, S[0] - accel - gyro, accel, gyro)


def _position_model(st: ins.FilterState, arrays: ins.ImuArrays, meas: ins.GnssArrays, j: int,
                    lever_body) -> tuple[np.ndarray, np.ndarray]:
    """(innovation NED m, H (3, N_ERR)) of GNSS epoch ``j``'s antenna position against the pass's
    state now, as :func:`aeromap.nav.ins.gnss_epoch` forms them."""
    i = int(st.sample[0])
    omega = arrays.gyro[i] - st.bg
    lever_ned = st.C @ lever_body
    vel_ant = st.vel + st.C @ np.cross(omega, lever_body)
    dtau = arrays.t[i] - (meas.t[j] - st.toff[0])
    H = np.zeros((3, len(st.P)))
    H[:, POS:POS + 3] = np.eye(3)
    H[:, VEL:VEL + 3] = -dtau * np.eye(3)
    H[:, ATT:ATT + 3] = skew(lever_ned)
    H[:, TIME_OFF] = -vel_ant
    H[:, GNSS_ERR:GNSS_ERR + 3] = np.eye(3)
    return ins.ned_offset(meas.llh[j], st.pos) - (lever_ned - vel_ant * dtau + st.gb), H


def _drift_significant(fp: ins.ForwardPass) -> bool | None:
    """Is the time-offset drift estimated by a pass more than :data:`DRIFT_SIGNIFICANCE` sds from 0?
    None when the pass held it fixed."""
    var = fp.state.P[TIME_RATE, TIME_RATE]
    return bool(abs(fp.state.toff[1]) > DRIFT_SIGNIFICANCE * np.sqrt(var)) if var > 0 else None


def level_start(imu: ImuTable, meas: ins.GnssArrays, rest: np.ndarray, cfg: InsConfig, rate: float) -> ins.InsInit:
    """The start (yaw 0): the first usable GNSS epoch, level from gravity, gyro bias at rest, τ as configured."""
    estimate_toff, toff0 = cfg.time_offset_mode()
    t_epoch_imu = meas.t - toff0
    use = np.flatnonzero(meas.use & (t_epoch_imu >= imu.t[0]) & (t_epoch_imu <= imu.t[-1]))
    if len(use) < 2:
        raise ConfigError("fewer than two usable GNSS epochs inside the IMU's time span")
    j0 = use[0]
    i0 = min(int(np.searchsorted(imu.t, t_epoch_imu[j0])), len(imu.t) - 2)
    win = slice(i0, min(len(imu.t), i0 + int(rate)))
    at_rest = bool(rest[i0])
    if at_rest:
        end = i0 + int(np.argmin(rest[i0:])) if not rest[i0:].all() else len(imu.t)
        win = slice(i0, max(end, i0 + 2))
    roll, pitch = align.level(imu.accel_body[win].mean(0))
    how = {"level": "gravity at rest" if at_rest else "mean specific force over 1 s (not at rest)",
           "at_rest": at_rest, "epoch": int(j0)}
    bg = np.zeros(3)
    if at_rest:
        bg = imu.gyro_body[win].mean(0) - align.earth_rate_body(meas.llh[j0, 0], roll, pitch, 0.0)
        how["gyro_bias"] = "mean rate at rest"
    v0 = np.zeros(3) if at_rest or not np.isfinite(meas.vel[j0]).all() else meas.vel[j0].copy()
    tilt_sd = cfg.tilt_sd0 if at_rest else max(cfg.tilt_sd0, np.radians(5.0))
    P = initial_covariance(np.sqrt(np.maximum(meas.var[j0], cfg.pos_sd0 ** 2)), cfg.vel_sd0, tilt_sd, cfg.yaw_sd0,
                           cfg.gyro_bias_sd0, cfg.accel_bias_sd0, cfg.time_offset_sd0_s if estimate_toff else 0.0,
                           cfg.time_drift_sd0 if estimate_toff else 0.0)
    return ins.InsInit(i0, meas.llh[j0].copy(), v0, frames.euler_to_dcm(roll, pitch, 0.0), bg, np.zeros(3), toff0,
                       0.0, P, how)


def with_heading(base: ins.InsInit, yaw: float, yaw_sd: float, lever_gnss_body) -> ins.InsInit:
    """The start with a heading: attitude, antenna -> IMU position, a gyro bias from rest without
    the Earth rate at that heading."""
    roll, pitch, _ = frames.dcm_to_euler(base.C_body_to_ned)
    C = frames.euler_to_dcm(roll, pitch, yaw)
    P = base.P.copy()
    P[ins.ATT + 2, ins.ATT + 2] = yaw_sd ** 2
    llh = base.llh.copy()
    apply_position_correction(llh, -(C @ np.asarray(lever_gnss_body, np.float64)))
    bg = base.gyro_bias
    if base.how.get("at_rest"):
        bg = bg + align.earth_rate_body(base.llh[0], roll, pitch, 0.0) - align.earth_rate_body(base.llh[0], roll,
                                                                                              pitch, yaw)
    how = {**base.how, "roll_deg": float(np.degrees(roll)), "pitch_deg": float(np.degrees(pitch)),
           "yaw_deg": float(np.degrees(yaw))}
    return replace(base, C_body_to_ned=C, P=P, llh=llh, gyro_bias=bg, how=how)


# --------------------------------------------------------------------------- the INS run


@dataclass
class InsSolution:
    """What :func:`solve_ins` found: nodes (and smoothed nodes), per-epoch results, and the findings."""

    imu: ins.ImuArrays
    nodes: ins.Nodes
    smoothed: ins.Smoothed | None
    epochs: ins.EpochResults
    meas: ins.GnssArrays
    sd_used: np.ndarray
    cfg: InsConfig
    init: ins.InsInit
    time_offset: "TimeOffset"
    findings: dict = field(default_factory=dict)
    store: object = None


def _heading(cfg: InsConfig, kcfg, imu: ImuTable, arrays: ins.ImuArrays, meas, flags0, base: ins.InsInit,
             rest: np.ndarray, rate: float, exclude=()) -> dict:
    """The initial heading: yaw (rad), sd (rad), method, why; ``attitude_yaw_ok`` tells whether the
    IMU's own yaw agrees with the data."""
    mode = str(cfg.heading)
    has_imu_yaw = imu.rpy is not None and np.isfinite(imu.rpy[base.i0:base.i0 + int(rate), 2]).any()

    def imu_yaw():
        w = imu.rpy[base.i0:base.i0 + int(rate), 2]
        return align.circular_mean(w[np.isfinite(w)])

    imu_sd = float(np.nanmedian(imu.rpy_sd[:, 2])) if imu.rpy_sd is not None else np.radians(2.0)
    if mode not in ("auto", "imu", "align", "gnss"):
        return {"method": "given", "yaw": np.radians(float(mode)), "sd": None, "why": f"--heading {mode}"}
    if mode == "imu":
        if not has_imu_yaw:
            raise ConfigError("--heading imu: this flight's IMU has no attitude output")
        return {"method": "imu", "yaw": imu_yaw(), "sd": imu_sd, "why": "--heading imu: the IMU filter's yaw",
                "attitude_yaw_ok": True}
    if mode == "gnss":
        if not np.isfinite(meas.vel[meas.use]).all():
            raise ConfigError("--heading gnss needs GNSS velocities")
        roll, pitch, _ = frames.dcm_to_euler(base.C_body_to_ned)
        try:
            yaw, used = align.heading_from_course(imu.t[base.i0:], imu.gyro_body[base.i0:], roll, pitch,
                                                  base.gyro_bias, meas.t - base.time_offset, meas.vel, meas.use)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        return {"method": "course", "yaw": yaw, "sd": None,
                "why": f"--heading gnss: GNSS course = heading assumed ({used} moving epochs)"}
    found = align.align_heading(kcfg, arrays, meas, flags0, base, rest, exclude=exclude)
    out = {"method": "align", "yaw": found["yaw"], "sd": found["sd"], "weight": found["weight"],
           "span_end_s": found["t_end"] - float(imu.t[base.i0]),
           "hypotheses_deg": [[round(float(np.degrees(y)), 1), round(w, 4)] for y, w in found["hypotheses"][:3]]}
    if not found["observable"]:
        if has_imu_yaw:
            return {**out, "method": "imu", "yaw": imu_yaw(), "sd": imu_sd, "attitude_yaw_ok": True,
                    "why": "the IMU filter's yaw, not checked: the first minutes hold no horizontal motion that "
                           "would make the heading observable"}
        raise AeromapError("the heading cannot be found: the first minutes of the flight hold no horizontal "
                           "acceleration (the heading is unobservable) and the IMU has no attitude output; "
                           "give it with --heading DEG")
    out["why"] = (f"bank of {align.BANK_SIZE} filters over heading hypotheses, velocity matching over "
                  f"{out['span_end_s']:.0f} s (winner's weight {found['weight']:.3f})")
    if mode == "auto" and has_imu_yaw:
        diff = float(frames.wrap_angle(imu_yaw() - found["yaw"]))
        limit = 3.0 * np.hypot(found["sd"], max(imu_sd, np.radians(0.5)))
        out["imu_yaw_minus_aligned_deg"] = float(np.degrees(diff))
        if abs(diff) <= limit:
            return {**out, "method": "imu", "yaw": imu_yaw(), "sd": imu_sd, "attitude_yaw_ok": True,
                    "why": f"the IMU filter's yaw, {np.degrees(diff):.2f} deg from the data's "
                           f"(within 3 sd: {np.degrees(limit):.2f} deg)"}
        out["attitude_yaw_ok"] = False
        out["why"] += (f"; the IMU filter's yaw is {np.degrees(diff):.1f} deg off (more than 3 sd, "
                       f"{np.degrees(limit):.1f} deg): its yaw is not used")
    return out


def enough_data(filter: str, flags, span_s: float) -> None:
    """Refuse a solution the GNSS could not check (every filter): fewer position epochs processed
    (``flags``: the epochs' flags) than :data:`aeromap.nav.health.MIN_EPOCHS`, the fewest on which
    the health check judges a window, so its "ok" would say nothing (a log cut after a second:
    2 fixes, the time offset still at its prior sd). ``span_s``: the IMU data the filter ran over."""
    n = int(health.processed_mask(flags).sum())
    if n >= health.MIN_EPOCHS:
        return
    raise AeromapError(f"--filter {filter}: too little data for a trajectory: {n} GNSS position epoch(s) processed "
                       f"over {span_s:.2f} s of IMU data; at least {health.MIN_EPOCHS} are needed to check the "
                       f"solution against the GNSS (its health): give a longer log")


def _enough_data(verdict: dict, arrays: ins.ImuArrays, start: ins.InsInit, fp: ins.ForwardPass, store) -> None:
    """:func:`enough_data` for the INS (its node store closed before refusing)."""
    if verdict["epochs_processed"] >= health.MIN_EPOCHS:
        return
    store.close()
    enough_data("ins", fp.epochs.flag, float(fp.t_now - arrays.t[start.i0]))


def _attitude_rows(cfg: InsConfig, has_attitude: bool, heading: dict) -> int:
    """Rows of the IMU-attitude update: 0 none, 2 roll and pitch, 3 with the yaw."""
    if not has_attitude or cfg.attitude == "off":
        return 0
    if cfg.attitude == "tilt":
        return 2
    if cfg.attitude == "full":
        return 3
    return 3 if heading.get("attitude_yaw_ok") else 2


def solve_ins(imu: ImuTable, gnss: GnssTable, cfg: InsConfig, *, withheld=None, smooth: bool = True,
              store_factory: Callable = ins.NodeStore) -> InsSolution:
    """The INS over a flight's tables (see the module docstring for the steps)."""
    withheld = np.zeros(len(gnss.t), bool) if withheld is None else np.asarray(withheld, bool)
    meas, flags0, sd_used = gnss_measurements(gnss, cfg, withheld)
    rate = 1.0 / np.median(np.diff(imu.t[: min(len(imu.t), 2000)]))
    rest = rest_mask(imu, meas)
    cfg, noise_used = noise_from_data(cfg, imu, rest, rate)
    att = np.ascontiguousarray(imu.rpy, np.float64) if imu.rpy is not None else np.zeros((0, 3))
    arrays = ins.ImuArrays(np.ascontiguousarray(imu.t, np.float64), np.ascontiguousarray(imu.gyro_body, np.float64),
                           np.ascontiguousarray(imu.accel_body, np.float64),
                           rest if cfg.use_zupt else np.zeros(len(imu.t), bool), att)
    base = level_start(imu, meas, rest, cfg, rate)
    att_sd = float(np.nanmedian(imu.rpy_sd)) if imu.rpy_sd is not None else np.radians(0.5)
    if cfg.gnss_velocity_lag == "auto":
        vel_lag = gnss_timing.velocity_lag(meas.t, meas.llh, meas.vel, meas.use)
    else:
        vel_lag = {"lag": float(cfg.gnss_velocity_lag), "applied": True, "source": "given"}
    bank_cfg = cfg.kernel(2 if (imu.rpy is not None and cfg.attitude != "off") else 0, att_sd, vel_lag["lag"])
    heading = _heading(cfg, bank_cfg, imu, arrays, meas, flags0, base, rest, rate)
    meas, base, sd_model, gnss_model = with_gnss_error_model(cfg, gnss, arrays, meas, flags0, base, heading, att_sd,
                                                             vel_lag["lag"])
    sd_used = sd_used if sd_model is None else sd_model
    if cfg.noise == "auto":
        cfg, noise_used = match_noise(cfg, noise_used, arrays, meas, flags0, base, heading, rest, rate, att_sd,
                                      vel_lag["lag"])
    drift_checked = noise_used.get("variance_matching", {}).get("drift_significant")
    if drift_checked is False:  # the matching passes found no drift: the simpler model from the start
        base = replace(base, P=_fix_state(base.P, TIME_RATE))
    attempts = []
    exclude: list = []
    for attempt in range(REINIT_ATTEMPTS + 1):
        if attempt == 0:
            yaw_sd = max(heading["sd"] or 0.0, cfg.yaw_sd0)
            scale = 1.0
        else:
            exclude.append(heading["yaw"])
            heading = _heading(replace(cfg, heading="align"), bank_cfg, imu, arrays, meas, flags0, base, rest, rate,
                               exclude=exclude)
            scale = 3.0 ** attempt
            yaw_sd = max(heading["sd"] or 0.0, cfg.yaw_sd0) * scale
        start = with_heading(base, heading["yaw"], yaw_sd, cfg.lever_gnss_body)
        if scale > 1.0:
            start = replace(start, P=_inflate(start.P, scale))
        kcfg = cfg.kernel(_attitude_rows(cfg, imu.rpy is not None, heading), att_sd, vel_lag["lag"])
        store = store_factory()
        fp = ins.ForwardPass(kcfg, arrays, meas, start, flags0, keep_nodes=True, store=store, details=True)
        fp.advance()
        verdict = health.assess(meas.t, fp.epochs.flag, fp.epochs.nis, fp.epochs.vel_nis, fp.epochs.vel_flag,
                                cfg.gate_chi2)
        attempts.append({"heading_method": heading["method"], "yaw_deg": float(np.degrees(heading["yaw"])),
                         "covariance_scale": scale, "status": verdict["status"],
                         "diverged_windows": verdict["diverged_windows"]})
        if verdict["status"] == "ok":
            break
        store.close()
    else:
        raise AeromapError(f"the trajectory diverged in every attempt ({len(attempts)}: the first heading, then "
                           f"re-initializations with other heading hypotheses and wider initial uncertainty); "
                           f"the GNSS contradicts the INS for minutes: {json.dumps(attempts)}")
    _enough_data(verdict, arrays, start, fp, store)
    drift = (float(fp.state.toff[1]), float(np.sqrt(max(fp.state.P[TIME_RATE, TIME_RATE], 0.0))))
    drift_model = "offset and drift" if start.P[TIME_RATE, TIME_RATE] > 0 else "offset"
    if drift_checked is False:
        drift_model = "offset (no significant drift in the variance-matching passes)"
    elif drift_model == "offset and drift" and _drift_significant(fp) is False:
        store.close()  # the data do not show a drift: the simpler model, run again without it
        start = replace(start, P=_fix_state(start.P, TIME_RATE))
        store = store_factory()
        fp = ins.ForwardPass(kcfg, arrays, meas, start, flags0, keep_nodes=True, store=store, details=True)
        fp.advance()
        verdict = health.assess(meas.t, fp.epochs.flag, fp.epochs.nis, fp.epochs.vel_nis, fp.epochs.vel_flag,
                                cfg.gate_chi2)
        drift_model = (f"offset (the drift, {drift[0] * 1e6:.0f} ± {drift[1] * 1e6:.0f} ppm when estimated, is "
                       f"not significant at {DRIFT_SIGNIFICANCE:g} sd)")
    nodes = fp.nodes()
    smoothed = ins.smooth(nodes, store) if smooth else None
    toff = replace(time_offset_found(fp, nodes), model=drift_model)
    verdict["reinitializations"] = len(attempts) - 1
    verdict["attempts"] = attempts
    heading_init = {k: v for k, v in heading.items() if k not in ("yaw", "sd", "attitude_yaw_ok")}
    heading_init.update(yaw_deg=float(np.degrees(heading["yaw"])),
                        sd_deg=None if heading["sd"] is None else float(np.degrees(heading["sd"])))
    findings = {"noise_used": noise_used, "gnss_errors": gnss_model, "heading_init": heading_init, "health": verdict,
                "gnss_velocity_lag": vel_lag,
                "attitude_updates": {0: "off", 2: "tilt", 3: "full"}[kcfg.att_rows],
                "init": {**start.how, "stationary_fraction": float(rest.mean())}}
    return InsSolution(arrays, nodes, smoothed, fp.epochs, meas, sd_used, cfg, start, toff, findings, store)


@dataclass(frozen=True)
class TimeOffset:
    """τ(t) = offset + drift·(t − t_ref) (GNSS time of an IMU sample = t_imu + τ): the final
    estimate of the forward pass, whose τ and ρ are constants (so it is also the smoothed one)."""

    offset: float  # s at t_ref
    offset_sd: float
    drift: float  # s/s
    drift_sd: float
    t_ref: float  # IMU clock: the trajectory's first sample
    estimated: bool
    model: str = "offset"

    def at(self, t_imu) -> np.ndarray:
        return self.offset + self.drift * (np.asarray(t_imu, np.float64) - self.t_ref)


def time_offset_found(fp: ins.ForwardPass, nodes: ins.Nodes) -> TimeOffset:
    t_end, t_ref = fp.t_now, float(nodes.t[0])
    P = fp.state.P
    T = t_ref - t_end
    var = P[TIME_OFF, TIME_OFF] + 2 * T * P[TIME_OFF, TIME_RATE] + T * T * P[TIME_RATE, TIME_RATE]
    tau, rho = float(fp.state.toff[0]), float(fp.state.toff[1])
    return TimeOffset(tau + rho * T, float(np.sqrt(max(var, 0.0))), rho,
                      float(np.sqrt(max(P[TIME_RATE, TIME_RATE], 0.0))), t_ref, bool(P[TIME_OFF, TIME_OFF] > 0))


def _fix_state(P: np.ndarray, index: int) -> np.ndarray:
    """P with one state held fixed (zero row and column)."""
    P = P.copy()
    P[index, :] = 0.0
    P[:, index] = 0.0
    return P


def _inflate(P: np.ndarray, scale: float) -> np.ndarray:
    """Initial covariance widened by ``scale`` in sd for position, velocity and attitude."""
    P = P.copy()
    k = slice(ins.POS, ins.ATT + 3)
    P[k, k] *= scale ** 2
    return P


# --------------------------------------------------------------------------- output columns


def fix_error_columns(sol: InsSolution) -> dict:
    """Per GNSS epoch (withheld ones too), for scoring fixes against the trajectory: the GNSS error
    model's estimate b̂ of the fix's correlated error (``fix_err_*``, NED m) and the covariance of
    fix minus trajectory position beyond the trajectory's own (``fix_cov_*``: P_bb + P_pb + P_bp +
    the quality's white variance, m²), forward or smoothed as the trajectory is; NaN for epochs of a
    quality without a correlated part (their reported variance is the fix's)."""
    ep, meas = sol.epochs, sol.meas
    m = len(meas.t)
    err, cov = np.full((m, 3), np.nan), np.full((m, 6), np.nan)
    modelled = meas.use & (meas.err_var > 0).any(1)
    white = {q: np.median(meas.var[modelled & (meas.quality == q)], axis=0) for q in np.unique(meas.quality[modelled])}
    at = ep.node >= 0
    if sol.smoothed is None:
        err[at], cov[at] = ep.err[at], ep.err_cov[at]
    else:
        k = ep.node[at]
        ge = slice(GNSS_ERR, GNSS_ERR + 3)
        err[at] = sol.nodes.nominal[k, NOM_GNSS_ERR:NOM_GNSS_ERR + 3] - sol.nodes.dx[k, ge] + sol.smoothed.ds[k, ge]
        cov[at] = sol.smoothed.err_cov[k]
    var_w = np.full((m, 3), np.nan)
    for q, v in white.items():
        var_w[meas.quality == q] = v
    known = np.isfinite(var_w).all(1)
    err[~known], cov[~known] = np.nan, np.nan
    return {"fix_err_n": err[:, 0], "fix_err_e": err[:, 1], "fix_err_d": err[:, 2],
            "fix_cov_nn": cov[:, 0] + var_w[:, 0], "fix_cov_ne": cov[:, 1], "fix_cov_ee": cov[:, 3] + var_w[:, 1],
            "fix_cov_dd": cov[:, 5] + var_w[:, 2]}


def euler_sd_from_phi(roll, pitch, yaw, cov6) -> np.ndarray:
    """Euler-angle sds (n, 3) from the covariance of the navigation-frame attitude error φ
    (upper triangle nn, ne, nd, ee, ed, dd): δeuler = E⁻¹ φ, with E mapping Euler rates to
    ω_ned and, in closed form, E⁻¹ = [[cψ/cθ, sψ/cθ, 0], [−sψ, cψ, 0], [sθ cψ/cθ, sθ sψ/cθ, 1]]."""
    cp, sp, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    zero, one = np.zeros_like(cp), np.ones_like(cp)
    rows = ((cy / cp, sy / cp, zero), (-sy, cy, zero), (sp * cy / cp, sp * sy / cp, one))
    pnn, pne, pnd, pee, ped, pdd = (cov6[:, c] for c in range(6))
    out = np.empty((len(cp), 3))
    for r, (a, b, c) in enumerate(rows):
        out[:, r] = a * a * pnn + b * b * pee + c * c * pdd + 2 * (a * b * pne + a * c * pnd + b * c * ped)
    return np.sqrt(np.maximum(out, 0.0))


def trajectory_columns(t, pos_ned, vel_ned, rpy, pos_cov6, rpy_sd, origin, llh=None) -> dict:
    """The trajectory table's columns (``llh``: the positions' geodetic coordinates when known)."""
    lat, lon, h = frames.ned_to_geodetic(pos_ned, *origin) if llh is None else (llh[:, 0], llh[:, 1], llh[:, 2])
    return {"t_gps": t, "lat": lat, "lon": lon, "h": h, "n": pos_ned[:, 0], "e": pos_ned[:, 1], "d": pos_ned[:, 2],
            "vn": vel_ned[:, 0], "ve": vel_ned[:, 1], "vd": vel_ned[:, 2],
            "roll": rpy[:, 0], "pitch": rpy[:, 1], "yaw": rpy[:, 2],
            "sd_n": np.sqrt(np.maximum(pos_cov6[:, 0], 0)), "sd_e": np.sqrt(np.maximum(pos_cov6[:, 3], 0)),
            "sd_d": np.sqrt(np.maximum(pos_cov6[:, 5], 0)), "sd_roll": rpy_sd[:, 0], "sd_pitch": rpy_sd[:, 1],
            "sd_yaw": rpy_sd[:, 2], "cov_ne": pos_cov6[:, 1], "cov_nd": pos_cov6[:, 2], "cov_ed": pos_cov6[:, 4]}


def ins_column_chunks(sol: InsSolution, origin, gnss_time: bool) -> Iterable[dict]:
    """The body-origin trajectory table of an INS solution, a chunk at a time; on the GNSS time
    scale (``gnss_time``: t_imu + τ(t)) or the IMU's."""
    lever = np.asarray(sol.cfg.lever_imu_body, np.float64)
    ti = sol.imu.t  # the filter's sample interval and window (ins.forward)
    count = max(1, int(round(sol.cfg.node_interval_s / (max(ti[-1] - ti[0], 1e-9) / max(len(ti) - 1, 1)))))
    for ch in ins.sample_chunks(sol.imu, sol.nodes, sol.smoothed):
        C = ch.C_body_to_ned
        llh = _shifted(ch.llh, -(C @ lever))
        pos_body = frames.geodetic_to_ned(llh[:, 0], llh[:, 1], llh[:, 2], *origin)
        vel_body = ch.vel_ned - np.einsum("nij,nj->ni", C, np.cross(centred_rate(sol.imu.gyro, ch.i, count), lever))
        roll, pitch, yaw = frames.dcm_to_euler(C)
        t = ch.t + sol.time_offset.at(ch.t) if gnss_time else ch.t
        yield trajectory_columns(t, pos_body, vel_body, np.stack([roll, pitch, yaw], 1),
                                 ch.cov[:, COV_POS:COV_POS + 6],
                                 euler_sd_from_phi(roll, pitch, yaw, ch.cov[:, COV_ATT:COV_ATT + 6]), origin, llh)


def centred_rate(gyro: np.ndarray, idx: np.ndarray, count: int) -> np.ndarray:
    """Body rate (rad/s) at samples ``idx`` for the lever-arm velocity: the gyro averaged over
    ``count`` samples centred on each, the window of :func:`aeromap.nav.ins._lever_rate` (the
    filter's, one node interval; shortened at the log's end), vectorized. One sample's rate
    put all its noise into the velocity (a simulated 20x gyro: 1.74 cm/s north RMS error,
    centred 1.19). Not less the gyro bias: bias × lever is µm/s."""
    idx = np.asarray(idx, np.int64)
    if not len(idx):
        return np.zeros((0, 3))
    n = len(gyro)
    lo = np.maximum(0, idx + 1 - (count + 1) // 2)
    hi = np.minimum(lo + count, n)
    a, b = int(lo.min()), int(hi.max())
    csum = np.zeros((b - a + 1, 3))
    np.cumsum(np.asarray(gyro[a:b], np.float64), axis=0, out=csum[1:])
    return (csum[hi - a] - csum[lo - a]) / (hi - lo)[:, None]


def _shifted(llh: np.ndarray, offset_ned: np.ndarray) -> np.ndarray:
    """Geodetic positions moved by small NED offsets (m; the lever arm: curvature error ~ offset²/R)."""
    lat, h = llh[:, 0], llh[:, 2]
    rn, re = radii(np.ascontiguousarray(lat))
    return np.stack([lat + offset_ned[:, 0] / (rn + h), llh[:, 1] + offset_ned[:, 1] / ((re + h) * np.cos(lat)),
                     h - offset_ned[:, 2]], 1)


ANGLES = ("roll", "pitch", "yaw")


def interpolate(cols: dict, t: np.ndarray, keys=None, *, wrap: bool = True) -> dict:
    """Columns of a table with ``t_gps`` at times ``t`` (linear; Euler angles unwrapped first)."""
    keys = [k for k in cols if k != "t_gps"] if keys is None else keys
    out = {"t_gps": t}
    for k in keys:
        if k in ANGLES:
            v = np.interp(t, cols["t_gps"], np.unwrap(cols[k]))
            out[k] = frames.wrap_angle(v) if wrap else v
        else:
            out[k] = np.interp(t, cols["t_gps"], cols[k])
    return out


def resample(cols: dict, rate_hz: float) -> dict:
    t = cols["t_gps"]
    return interpolate(cols, np.arange(np.ceil(t[0] * rate_hz), np.floor(t[-1] * rate_hz) + 1) / rate_hz)


def resample_chunks(chunks: Iterable[dict], rate_hz: float) -> Iterable[dict]:
    """:func:`resample` over a stream of chunks (each one's first grid time after the previous chunk's end)."""
    last = None
    for cols in chunks:
        if last is not None:
            cols = {k: np.concatenate([last[k], v]) for k, v in cols.items()}
        t = cols["t_gps"]
        lo = np.ceil(t[0] * rate_hz) if last is None else np.floor(t[0] * rate_hz) + 1
        grid = np.arange(lo, np.floor(t[-1] * rate_hz) + 1) / rate_hz
        last = {k: v[-1:] for k, v in cols.items()}
        if len(grid):
            yield interpolate(cols, grid)


# --------------------------------------------------------------------------- the product


class TrajectoryProduct:
    """A computed trajectory: ``chunks()`` yields the table a chunk at a time (fresh each call),
    ``columns`` the whole table in memory, ``epochs`` the per-epoch table, ``meta`` the JSON.
    Made from the columns themselves, or from a function giving the chunks (``chunks``) and the
    ``resources`` (node stores) that function reads, released by :meth:`close`."""

    def __init__(self, columns: dict | None = None, epochs: dict | None = None, meta: dict | None = None, *,
                 chunks: Callable[[], Iterable[dict]] | None = None, resources=()):
        self._columns = columns
        self._chunks = chunks
        self.epochs = epochs if epochs is not None else {}
        self.meta = meta if meta is not None else {}
        self.resources = list(resources)

    def chunks(self) -> Iterable[dict]:
        return self._chunks() if self._chunks is not None else iter([self._columns])

    @property
    def columns(self) -> dict:
        if self._columns is None:
            parts = list(self.chunks())
            self._columns = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
        return self._columns

    def close(self) -> None:
        for r in self.resources:
            r.close()
        self.resources = []


def compute(flight, *, filter: str = "ins", smooth: bool = True, outages: Outages | None = None,
            heading: str = "auto", rate_hz: float | None = None, gnss_source: str = "auto",
            time_offset="auto", zupt: bool | None = None, nhc: bool | None = None, attitude: str | None = None,
            noise: str | None = None, time_scale: str = "gnss", predict_rate_hz: float | None = None,
            ins_options: dict | None = None) -> TrajectoryProduct:
    """Run one filter over a flight (a folder or an open :class:`~aeromap.pipeline.flight.Flight`):
    its tables and origin, then :func:`compute_from_tables`."""
    from aeromap.pipeline.flight import Flight

    flight = Flight.open(flight)
    ins_options, drift_prior = clock_drift_prior(flight.meta, ins_options)
    gnss = flight.gnss(gnss_source)  # first: its parse is the larger transient, better with no IMU table yet
    product = compute_from_tables(flight.imu(), gnss, flight.rig, flight.origin(gnss_source),
                                  flight=flight.path, filter=filter, smooth=smooth, outages=outages, heading=heading,
                                  rate_hz=rate_hz, time_offset=time_offset, zupt=zupt, nhc=nhc, attitude=attitude,
                                  noise=noise, time_scale=time_scale, predict_rate_hz=predict_rate_hz,
                                  ins_options=ins_options)
    if filter == "ins":
        product.meta["time_offset_drift_prior"] = drift_prior
    return product


def clock_drift_prior(meta: dict, ins_options: dict | None) -> tuple[dict | None, str]:
    """(INS options, why): the prior sd of the time offset's drift. An imported log's clock was
    mapped onto GPS time by a line fitted to its GNSS epochs (``[flight.import.clock_fit]``): the
    drift is known to the fit's sd (about 1 ppm), far below what the INS can resolve, so that sd is
    the prior and the drift state cannot take up the INS's own errors (on real autopilot logs it
    otherwise "found" 500-5000 ppm). Elsewhere, and when the caller sets ``time_drift_sd0``,
    unchanged."""
    options = dict(ins_options or {})
    if "time_drift_sd0" in options:
        return options, "given (time_drift_sd0)"
    fit = meta.get("import", {}).get("clock_fit", {})
    sd_ppm = fit.get("drift_sd_ppm")
    if sd_ppm is None:
        return ins_options, f"the filter's default ({InsConfig.time_drift_sd0 * 1e6:.0f} ppm sd)"
    options["time_drift_sd0"] = float(sd_ppm) * 1e-6
    return options, (f"the import's clock fit: the boot clock's drift against GPS time is known to "
                     f"{float(sd_ppm):.2g} ppm (sd) from {fit.get('epochs')} GNSS epochs")


def compute_from_tables(imu: ImuTable, gnss: GnssTable, rig: Rig, origin, *, flight=None, filter: str = "ins",
                        smooth: bool = True, outages: Outages | None = None, heading: str = "auto",
                        rate_hz: float | None = None, time_offset="auto", zupt: bool | None = None,
                        nhc: bool | None = None, attitude: str | None = None, noise: str | None = None,
                        time_scale: str = "gnss", predict_rate_hz: float | None = None,
                        ins_options: dict | None = None, store_factory: Callable = DiskNodeStore) -> TrajectoryProduct:
    """Run one filter over a flight's tables (``origin``: lat, lon rad, h m of the NED frame of
    the n, e, d columns). Every option is explicit; ``ins_options`` sets any other
    :class:`aeromap.nav.config.InsConfig` field by name (unknown names are refused)."""
    if filter not in FILTERS:
        raise ConfigError(f"--filter {filter!r}: one of {', '.join(FILTERS)}")
    if time_scale not in TIME_SCALES:
        raise ConfigError(f"time scale {time_scale!r}: one of {', '.join(TIME_SCALES)}")
    started = time.perf_counter()
    imu_rate = 1.0 / np.median(np.diff(imu.t[:2000])) if len(imu.t) > 1 else 0.0
    if rate_hz is not None and not 0 < rate_hz <= 1.01 * imu_rate:
        raise ConfigError(f"--rate {rate_hz:g}: allowed: up to the IMU rate ({imu_rate:.4g} Hz)")
    windows = outages.windows(gnss.t[0], gnss.t[-1]) if outages else np.zeros((0, 2))
    if outages and not len(windows):
        raise ConfigError(f"--outages {outages.text()}: no window fits the {gnss.t[-1] - gnss.t[0]:.0f} s of GNSS "
                          f"(windows start FIRST s after its first epoch and none within MARGIN s of its last, "
                          f"{outages.margin:g} s here): give a smaller FIRST or MARGIN")
    withheld = in_windows(gnss.t, windows)
    cfg = build_config(rig, heading=heading, time_offset=time_offset, zupt=zupt, nhc=nhc, attitude=attitude,
                       noise=noise, **(ins_options or {}))
    meta_out = {"flight": str(Path(flight).resolve()) if flight is not None else None, "filter": filter,
                "imu": imu.source, "gnss": gnss.source, "origin_lat_lon_rad_h_m": list(map(float, origin)),
                "outages": outages.text() if outages else None, "outage_windows": windows.tolist(),
                "flags": {str(k): v for k, v in ins.FLAG_NAMES.items()}}
    if filter == "ins":
        sol = solve_ins(imu, gnss, cfg, withheld=withheld, smooth=smooth, store_factory=store_factory)
        toff = sol.time_offset
        gnss_time = time_scale == "gnss"
        flags, innov, nis = sol.epochs.flag, sol.epochs.innov, sol.epochs.nis
        vel_cols = {"vel_nis": sol.epochs.vel_nis, "vel_flag": sol.epochs.vel_flag,
                    "vel_accepted": np.isin(sol.epochs.vel_flag, (ins.ACCEPTED, ins.RESET)), **fix_error_columns(sol)}
        sd_used = sol.sd_used
        n_samples = int(sol.nodes.i[-1] - sol.nodes.i[0] + 1)
        t_span = tuple(float(t + (toff.at(t) if gnss_time else 0.0)) for t in sol.imu.t[sol.nodes.i[[0, -1]]])

        def chunks():
            source = ins_column_chunks(sol, origin, gnss_time)
            return resample_chunks(source, rate_hz) if rate_hz else source

        resources, cols = [sol.store], None
        f = sol.findings
        meta_out.update({
            "smoothed": bool(smooth), "time_scale": time_scale, "time_offset_s": toff.offset,
            "time_offset_sd_s": toff.offset_sd, "time_offset_drift_ppm": toff.drift * 1e6,
            "time_offset_drift_sd_ppm": toff.drift_sd * 1e6, "time_offset_t_ref_imu": toff.t_ref,
            "time_offset": (f"estimated: {toff.model} as filter states; the offset at the first sample"
                            if toff.estimated else f"fixed ({cfg.time_offset})"),
            "gnss_velocity_lag": f["gnss_velocity_lag"],
            "platform": {"kind": cfg.platform, "declared": cfg.platform_declared,
                         **({} if cfg.platform_declared else
                            {"notice": f"the rig declares no [rig.platform] kind: treated as a {cfg.platform}"})},
            "constraints": cfg.constraints(), "heading_init": f["heading_init"], "noise_used": f["noise_used"],
            "gnss_errors": f["gnss_errors"], "health": f["health"], "vel_nis_mean": f["health"]["vel_nis_mean"],
            "attitude_updates": f["attitude_updates"], "init": f["init"],
            "options": _jsonable({k: getattr(sol.cfg, k) for k in sol.cfg.__dataclass_fields__})})
    else:
        kf_opt = linear_kf.options_from_rig(rig, filter, **({"predict_rate_hz": predict_rate_hz}
                                                             if predict_rate_hz else {}))
        meas, flags0, sd_used = gnss_measurements(gnss, cfg, withheld)
        init_rpy = None
        if imu.rpy is None:
            rate = 1.0 / np.median(np.diff(imu.t[: min(len(imu.t), 2000)]))
            rest = rest_mask(imu, meas)
            base = level_start(imu, meas, rest, cfg, rate)
            kcfg = cfg.kernel(0, np.radians(0.5))
            arrays = ins.ImuArrays(imu.t, imu.gyro_body, imu.accel_body, rest, np.zeros((0, 3)))
            roll, pitch, _ = frames.dcm_to_euler(base.C_body_to_ned)
            init_rpy = np.array([roll, pitch, _heading(cfg, kcfg, imu, arrays, meas, flags0, base, rest, rate)["yaw"]])
        res = linear_kf.run_batch(filter, imu.t, imu.gyro_body, imu.accel_body, imu.rpy, meas, flags0,
                                  gnss.lever_body, origin, kf_opt, init_rpy=init_rpy)
        enough_data(filter, res["epoch_flag"], float(res["t"][-1] - res["t"][0]))
        cols = trajectory_columns(res["t"], res["pos_ned"], res["vel_ned"], res["rpy"], res["pos_cov6"],
                                  res["rpy_sd"], origin)
        if rate_hz:
            cols = resample(cols, rate_hz)
        else:  # back onto the IMU's sample times
            inside = (imu.t >= res["t"][0]) & (imu.t <= res["t"][-1])
            cols = interpolate(cols, imu.t[inside])
        flags, innov, nis = res["epoch_flag"], res["epoch_innov"], res["epoch_nis"]
        vel_cols = {}
        n_samples = len(cols["t_gps"])
        t_span = (float(cols["t_gps"][0]), float(cols["t_gps"][-1]))
        resources, chunks = [], None
        meta_out.update({"smoothed": False, "init": {"state": "first measurement (thesis 6.1)"},
                         "options": _jsonable(kf_opt.__dict__)})
    if rate_hz and filter == "ins":
        n_samples = int(np.floor(t_span[1] * rate_hz) - np.ceil(t_span[0] * rate_hz) + 1)
    epochs = {"t_gps": gnss.t, "quality": gnss.quality.astype(np.int64), "sd_n": sd_used[:, 0],
              "sd_e": sd_used[:, 1], "sd_d": sd_used[:, 2], "innov_n": innov[:, 0], "innov_e": innov[:, 1],
              "innov_d": innov[:, 2], "nis": nis, "flag": flags.astype(np.int64),
              "accepted": np.isin(flags, (ins.ACCEPTED, ins.RESET)), **vel_cols}
    meta_out["epoch_counts"] = {name: int((flags == code).sum()) for code, name in ins.FLAG_NAMES.items()}
    meta_out["samples"] = n_samples
    meta_out["wall_time_s"] = round(time.perf_counter() - started, 3)
    return TrajectoryProduct(cols, epochs, meta_out, chunks=chunks, resources=resources)


def _jsonable(d):
    return json.loads(json.dumps(d, default=json_default))


def sidecars(out: Path) -> tuple[Path, Path]:
    """(epochs table, JSON) beside a trajectory file."""
    return out.with_name(out.stem + ".gnss" + out.suffix), out.with_suffix(out.suffix + ".json")


def default_path(flight, filter: str) -> Path:
    return Path(flight) / "products" / f"trajectory_{filter}.parquet"


EPOCH_FIELDS = {
    "quality": {"values": {str(k): v for k, v in {0: "none", **rtklib_pos.Q_NAMES}.items()},
                "description": "solution quality (RTKLIB Q)"},
    **{f"innov_{k}": {"unit": "m", "frame": "NED", "description": "innovation, measured - predicted"} for k in "ned"},
    "nis": {"unit": "1", "description": "normalized innovation squared"},
    "flag": {"values": {str(k): v for k, v in ins.FLAG_NAMES.items()}, "description": "what the filter did"},
    "accepted": {"description": "used by the filter"},
    "vel_nis": {"unit": "1", "description": "normalized innovation squared of the GNSS velocity (ins)"},
    "vel_flag": {"values": {"-1": "not used", **{str(k): v for k, v in ins.FLAG_NAMES.items()}},
                 "description": "what the filter did with the GNSS velocity (ins)"},
    "vel_accepted": {"description": "the GNSS velocity used by the filter (ins)"},
    **{f"fix_err_{k}": {"unit": "m", "frame": "NED",
                        "description": "the GNSS error model's estimate of the fix's time-correlated error (ins; "
                                       "NaN: none modelled for its quality)"} for k in "ned"},
    **{f"fix_cov_{k}": {"unit": "m²", "frame": "NED",
                        "description": "covariance of fix minus trajectory beyond the trajectory's own: the fix's "
                                       "correlated error (with its cross-covariance with the position) and white "
                                       "part (ins; NaN: the reported sd is the fix's)"} for k in ("nn", "ne", "ee", "dd")},
}


def write(product: TrajectoryProduct, out) -> Path:
    """Write the table (streamed from the product's chunks), its epochs table and its JSON beside it.
    The JSON goes last and the old one first, so a set without its JSON is visibly incomplete
    (products go through the manifest)."""
    out = Path(out)
    kind = table_kind(out)
    if kind not in ("parquet", "csv"):
        raise ConfigError(f"{out}: a trajectory is written as .parquet or .csv")
    epochs_path, json_path = sidecars(out)
    json_path.unlink(missing_ok=True)
    order = (out, epochs_path, json_path)
    staged = {p: staged_path(p) for p in order}
    try:
        write_files(product, out, staged)
        for p in order:
            os.replace(staged[p], p)
    finally:
        for tmp in staged.values():
            tmp.unlink(missing_ok=True)
    return out


def _in_flight(path: str | None, flight: str | None) -> str | None:
    """``path`` relative to the flight folder when inside it (raw/imu.mip), else as given."""
    if path is None or flight is None:
        return path
    try:
        return str(Path(path).resolve().relative_to(Path(flight).resolve()))
    except ValueError:
        return path


def write_files(product: TrajectoryProduct, out: Path, paths: dict) -> None:
    """Write the three files of a trajectory whose table is ``out`` into ``paths`` (final name ->
    the name to write now, e.g. a temporary one, written as given: not staged again); the table
    a chunk at a time."""
    out = Path(out)
    kind = table_kind(out)
    epochs_path, json_path = sidecars(out)
    m = product.meta
    about = {"filter": m.get("filter"), "smoothed": m.get("smoothed"),  # no paths: a copied flight makes the same bytes
             "origin": origin_metadata(m["origin_lat_lon_rad_h_m"]),
             "source": {k: _in_flight(m.get(k), m.get("flight")) for k in ("imu", "gnss")},
             "configuration": m.get("options")}
    started = time.perf_counter()
    with TableWriter(paths[out], kind, metadata={"product": "trajectory of the body origin", **about},
                     staged=paths[out] != out) as w:
        for cols in product.chunks():
            w.write(cols)
    write_table(paths[epochs_path], product.epochs, kind, metadata={"product": "trajectory GNSS epochs", **about},
                fields=EPOCH_FIELDS, staged=paths[epochs_path] != epochs_path)
    product.meta["write_time_s"] = round(time.perf_counter() - started, 3)
    paths[json_path].write_text(json.dumps({**product.meta, "trajectory": str(out), "epochs": str(epochs_path)},
                                           indent=1))

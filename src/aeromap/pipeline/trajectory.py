"""``aeromap trajectory``: a flight folder -> the filtered trajectory table of the body origin.

Filters: ``ins`` (error-state GNSS/INS with RTS smoother, :mod:`aeromap.nav.ins`), ``kf12``
and ``kf18`` (the thesis's linear filters, :mod:`aeromap.nav.linear_kf`). Output: a table
(Parquet or CSV) with ``t_gps``, ``lat``, ``lon`` (rad), ``h``, ``n``, ``e``, ``d`` (NED at
the flight origin), ``vn``, ``ve``, ``vd``, ``roll``, ``pitch``, ``yaw`` (rad), their standard
deviations (``sd_n`` .. ``sd_yaw``) and position covariances (``cov_ne``, ``cov_nd``,
``cov_ed``); beside it ``<name>.gnss.<ext>`` with one row per GNSS epoch (innovation,
NIS, flag) and ``<name>.json`` naming the flight, filter, options and counts.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from aeromap import frames
from aeromap.errors import ConfigError
from aeromap.formats import rtklib_pos
from aeromap.nav import align, ins, linear_kf
from aeromap.pipeline.files import temp_path as staged_path
from aeromap.pipeline.navdata import GnssTable, ImuTable
from aeromap.pipeline.tables import origin_metadata, table_kind, write_table
from aeromap.rig import Rig

FILTERS = ("kf12", "kf18", "ins")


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


def ins_options(rig: Rig, **overrides) -> ins.InsOptions:
    """INS noise from the rig (per-sample sd at the IMU rate -> densities), then overrides."""
    root = np.sqrt(rig.imu.rate_hz)
    opt = ins.InsOptions(gyro_arw=rig.imu.gyro_noise_sd / root, accel_vrw=rig.imu.accel_noise_sd / root,
                         gyro_bias_walk=max(rig.imu.gyro_bias_walk, 1e-7),
                         accel_bias_walk=max(rig.imu.accel_bias_walk, 1e-6),
                         gyro_bias_sd0=max(rig.imu.gyro_bias_sd, 1e-4), accel_bias_sd0=max(rig.imu.accel_bias_sd, 1e-3))
    return replace(opt, **{k: v for k, v in overrides.items() if v is not None})


def gnss_measurements(gnss: GnssTable, opt: ins.InsOptions, withheld: np.ndarray, floor_sd_ned=0.0) -> dict:
    """Per-epoch variances (reported sd, at least the rig's ``noise_sd_m``, inflated by quality)
    and which epochs the filter may use."""
    floor = np.maximum(np.asarray(floor_sd_ned, np.float64), opt.min_gnss_sd_m)
    factor = np.array([opt.quality_sd_factor.get(int(q), 10.0) for q in gnss.quality])
    sd = np.maximum(np.where(np.isfinite(gnss.sd_ned), gnss.sd_ned, 10.0), floor) * factor[:, None]
    usable = (gnss.quality > 0) & np.isfinite(gnss.llh).all(1)
    flag = np.where(withheld, ins.WITHHELD, np.where(usable, ins.ACCEPTED, ins.UNUSABLE))
    rate = 1.0 / np.median(np.diff(gnss.t)) if len(gnss.t) > 1 else 1.0
    correlated = np.where(gnss.quality == 1, 1.0, max(1.0, opt.not_fixed_correlation_s * rate))
    vel_sd = np.maximum(np.where(np.isfinite(gnss.vel_sd_ned), gnss.vel_sd_ned, 1.0), 0.01) * factor[:, None]
    return {"t": gnss.t, "llh": gnss.llh, "var_ned": sd ** 2, "var_update_ned": sd ** 2 * correlated[:, None],
            "quality": gnss.quality,
            "use": usable & ~withheld, "flag": flag, "sd_used": sd, "vel_ned": gnss.vel_ned,
            "vel_var_ned": vel_sd ** 2}


def initialize(imu: ImuTable, gnss: dict, gnss_vel: np.ndarray, opt: ins.InsOptions, heading: str,
               stationary: np.ndarray) -> ins.InsInit:
    """Initial state at the first usable GNSS epoch: level from gravity, heading as asked."""
    use = np.flatnonzero(gnss["use"] & (gnss["t"] >= imu.t[0]) & (gnss["t"] <= imu.t[-1]))
    if len(use) < 2:
        raise ConfigError("fewer than two usable GNSS epochs inside the IMU's time span")
    j0 = use[0]
    i0 = int(np.searchsorted(imu.t, gnss["t"][j0]))
    rate = 1.0 / np.median(np.diff(imu.t[: min(len(imu.t), 2000)]))
    win = slice(i0, min(len(imu.t), i0 + int(rate)))
    at_rest = bool(stationary[i0])
    if at_rest:
        end = i0 + int(np.argmin(stationary[i0:])) if not stationary[i0:].all() else len(imu.t)
        win = slice(i0, max(end, i0 + 2))
    roll, pitch = align.level(imu.accel_body[win].mean(0))
    how = {"level": "gravity at rest" if at_rest else "mean specific force over 1 s (not at rest)"}
    lat0 = gnss["llh"][j0, 0]
    if heading == "auto":
        heading = "imu" if imu.rpy is not None and np.isfinite(imu.rpy[win, 2]).any() else "gnss"
    bg = np.zeros(3)
    if at_rest:
        bg = imu.gyro_body[win].mean(0) - align.earth_rate_body(lat0, roll, pitch, 0.0)
        how["gyro_bias"] = "mean rate at rest"
    if heading == "imu":
        if imu.rpy is None:
            raise ConfigError("--heading imu: this flight's IMU has no attitude output")
        yaw = align.circular_mean(imu.rpy[win, 2][np.isfinite(imu.rpy[win, 2])])
        how["heading"] = "IMU filter yaw"
    elif heading == "gnss":
        vel = gnss_vel
        if not np.isfinite(vel).all():
            raise ConfigError("--heading gnss needs GNSS velocities")
        try:
            yaw, used = align.heading_from_course(imu.t[i0:], imu.gyro_body[i0:], roll, pitch, bg, gnss["t"], vel)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        how["heading"] = f"GNSS course ({used} moving epochs)"
    else:
        try:
            yaw = np.radians(float(heading))
        except ValueError:
            raise ConfigError(f"--heading {heading!r}: auto, imu, gnss or degrees") from None
        how["heading"] = f"given {heading} deg"
    if at_rest:
        bg = imu.gyro_body[win].mean(0) - align.earth_rate_body(lat0, roll, pitch, yaw)
    C0 = frames.euler_to_dcm(roll, pitch, yaw)
    v0 = gnss_vel[j0] if np.isfinite(gnss_vel[j0]).all() else np.zeros(3)
    if at_rest:
        v0 = np.zeros(3)
    P = ins.initial_covariance(opt)
    P[ins.POS:ins.POS + 3, ins.POS:ins.POS + 3] = np.diag(np.maximum(gnss["var_ned"][j0], opt.pos_sd0 ** 2))
    how.update(roll_deg=float(np.degrees(roll)), pitch_deg=float(np.degrees(pitch)), yaw_deg=float(np.degrees(yaw)))
    return ins.InsInit(i0, gnss["llh"][j0].copy(), v0, C0, bg, np.zeros(3), P, how)


def _antenna_to_imu(llh, C, lever_ned_body):
    """Geodetic position shifted by −C·lever (the antenna -> IMU step at the first epoch)."""
    from aeromap.nav.strapdown import apply_position_correction

    pos = np.asarray(llh, np.float64).copy()
    apply_position_correction(pos, -(C @ lever_ned_body))
    return pos


def run_ins(imu: ImuTable, gnss: GnssTable, opt: ins.InsOptions, *, heading: str = "auto", smooth: bool = True,
            withheld=None, gnss_floor=0.0):
    """The INS over a flight's tables; returns (InsResult, measurements dict, init)."""
    withheld = np.zeros(len(gnss.t), bool) if withheld is None else withheld
    meas = gnss_measurements(gnss, opt, withheld, gnss_floor)
    speed = np.hypot(gnss.vel_ned[:, 0], gnss.vel_ned[:, 1])
    known = meas["use"] & np.isfinite(speed)
    stationary = align.detect_stationary(imu.t, imu.gyro_body, imu.accel_body, gnss_t=gnss.t[known],
                                         gnss_speed=speed[known])
    init = initialize(imu, meas, gnss.vel_ned, opt, heading, stationary)
    lever = gnss.lever_body - imu.lever_body
    init.llh = _antenna_to_imu(init.llh, init.C_body_to_ned, lever)
    sd = None
    if imu.rpy_sd is not None:
        sd = float(np.nanmedian(imu.rpy_sd))
    result = ins.run_batch(imu.t, imu.gyro_body, imu.accel_body, meas, init, opt, lever_gnss_body=lever,
                           stationary=stationary, attitude_rpy=imu.rpy, attitude_sd=sd, smooth=smooth)
    init.how["stationary_fraction"] = float(stationary.mean())
    return result, meas, init


def euler_sd_from_phi(roll, pitch, yaw, cov6) -> np.ndarray:
    """Euler-angle sds (n, 3) from the covariance of the navigation-frame attitude error φ
    (upper triangle nn, ne, nd, ee, ed, dd): δeuler = E⁻¹ φ, E mapping Euler rates to ω_ned."""
    cp, sp, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    n = len(roll)
    E = np.zeros((n, 3, 3))
    E[:, :, 0] = np.stack([cy * cp, sy * cp, -sp], 1)
    E[:, :, 1] = np.stack([-sy, cy, np.zeros(n)], 1)
    E[:, 2, 2] = 1.0
    P = _sym(cov6)
    Einv = np.linalg.inv(E)
    Pe = Einv @ P @ np.swapaxes(Einv, 1, 2)
    return np.sqrt(np.maximum(np.diagonal(Pe, axis1=1, axis2=2), 0.0))


def _sym(c6):
    P = np.empty((len(c6), 3, 3))
    for c, (a, b) in enumerate([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]):
        P[:, a, b] = P[:, b, a] = c6[:, c]
    return P


def trajectory_columns(t, pos_ned, vel_ned, rpy, pos_cov6, rpy_sd, origin) -> dict:
    lat, lon, h = frames.ned_to_geodetic(pos_ned, *origin)
    return {"t_gps": t, "lat": lat, "lon": lon, "h": h, "n": pos_ned[:, 0], "e": pos_ned[:, 1], "d": pos_ned[:, 2],
            "vn": vel_ned[:, 0], "ve": vel_ned[:, 1], "vd": vel_ned[:, 2],
            "roll": rpy[:, 0], "pitch": rpy[:, 1], "yaw": rpy[:, 2],
            "sd_n": np.sqrt(np.maximum(pos_cov6[:, 0], 0)), "sd_e": np.sqrt(np.maximum(pos_cov6[:, 3], 0)),
            "sd_d": np.sqrt(np.maximum(pos_cov6[:, 5], 0)), "sd_roll": rpy_sd[:, 0], "sd_pitch": rpy_sd[:, 1],
            "sd_yaw": rpy_sd[:, 2], "cov_ne": pos_cov6[:, 1], "cov_nd": pos_cov6[:, 2], "cov_ed": pos_cov6[:, 4]}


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


@dataclass
class TrajectoryProduct:
    columns: dict
    epochs: dict
    meta: dict


def compute(flight, *, filter: str = "ins", smooth: bool = True, outages: Outages | None = None,
            heading: str = "auto", rate_hz: float | None = None, gnss_source: str = "auto", **options) -> TrajectoryProduct:
    """Run one filter over a flight (a folder or an open :class:`~aeromap.pipeline.flight.Flight`)."""
    from aeromap.pipeline.flight import Flight

    if filter not in FILTERS:
        raise ConfigError(f"--filter {filter!r}: one of {', '.join(FILTERS)}")
    flight = Flight.open(flight)
    started = time.perf_counter()
    rig = flight.rig
    imu = flight.imu()
    imu_rate = 1.0 / np.median(np.diff(imu.t[:2000])) if len(imu.t) > 1 else 0.0
    if rate_hz is not None and not 0 < rate_hz <= 1.01 * imu_rate:
        raise ConfigError(f"--rate {rate_hz:g}: allowed: up to the IMU rate ({imu_rate:.4g} Hz)")
    gnss = flight.gnss(gnss_source)
    windows = outages.windows(gnss.t[0], gnss.t[-1]) if outages else np.zeros((0, 2))
    withheld = in_windows(gnss.t, windows)
    origin = flight.origin(gnss_source)
    opt = ins_options(rig, **{k: v for k, v in options.items() if k in ins.InsOptions.__dataclass_fields__})
    if filter == "ins":
        res, meas, init = run_ins(imu, gnss, opt, heading=heading, smooth=smooth, withheld=withheld,
                                  gnss_floor=rig.gnss.noise_sd_m)
        C = res.C_body_to_ned
        p_imu = frames.geodetic_to_ned(res.llh[:, 0], res.llh[:, 1], res.llh[:, 2], *origin)
        i0 = init.i0
        gyro = imu.gyro_body[i0:]
        pos_body = p_imu - C @ imu.lever_body
        vel_body = res.vel_ned - np.einsum("nij,nj->ni", C, np.cross(gyro, imu.lever_body))
        roll, pitch, yaw = frames.dcm_to_euler(C)
        rpy = np.stack([roll, pitch, yaw], 1)
        cols = trajectory_columns(res.t, pos_body, vel_body, rpy, res.cov[:, :6],
                                  euler_sd_from_phi(roll, pitch, yaw, res.cov[:, 6:]), origin)
        flags, innov, nis = res.epoch_flag, res.epoch_innov, res.epoch_nis
        vel_cols = {"vel_nis": res.epoch_vel_nis, "vel_accepted": res.epoch_vel_accepted}
        init_how = init.how
        sd_used = meas["sd_used"]
    else:
        kf_opt = linear_kf.options_from_rig(rig, filter, **{k: v for k, v in options.items()
                                                            if k in linear_kf.KfOptions.__dataclass_fields__})
        meas = gnss_measurements(gnss, opt, withheld, rig.gnss.noise_sd_m)
        init_rpy = None
        if imu.rpy is None:
            stationary = align.detect_stationary(imu.t, imu.gyro_body, imu.accel_body)
            init = initialize(imu, meas, gnss.vel_ned, opt, heading, stationary)
            init_rpy = np.array(frames.dcm_to_euler(init.C_body_to_ned))
        res = linear_kf.run_batch(filter, imu.t, imu.gyro_body, imu.accel_body, imu.rpy, meas,
                                  gnss.lever_body, origin, kf_opt, init_rpy=init_rpy)
        cols = trajectory_columns(res["t"], res["pos_ned"], res["vel_ned"], res["rpy"], res["pos_cov6"],
                                  res["rpy_sd"], origin)
        if rate_hz is None:  # back onto the IMU's sample times
            inside = (imu.t >= res["t"][0]) & (imu.t <= res["t"][-1])
            cols = interpolate(cols, imu.t[inside])
        flags, innov, nis = res["epoch_flag"], res["epoch_innov"], res["epoch_nis"]
        init_how = {"state": "first measurement (thesis 6.1)"}
        vel_cols = {}
        sd_used = meas["sd_used"]
        smooth = False
    if rate_hz:
        cols = resample(cols, rate_hz)
    epochs = {"t_gps": gnss.t, "quality": gnss.quality.astype(np.int64), "sd_n": sd_used[:, 0],
              "sd_e": sd_used[:, 1], "sd_d": sd_used[:, 2], "innov_n": innov[:, 0], "innov_e": innov[:, 1],
              "innov_d": innov[:, 2], "nis": nis, "flag": flags.astype(np.int64),
              "accepted": np.isin(flags, (ins.ACCEPTED, ins.RESET)), **vel_cols}
    counts = {name: int((flags == code).sum()) for code, name in ins.FLAG_NAMES.items()}
    meta_out = {"flight": str(flight.path.resolve()), "filter": filter, "smoothed": bool(smooth),
                "imu": imu.source, "gnss": gnss.source, "origin_lat_lon_rad_h_m": list(map(float, origin)),
                "outages": outages.text() if outages else None, "outage_windows": windows.tolist(),
                "flags": {str(k): v for k, v in ins.FLAG_NAMES.items()}, "epoch_counts": counts,
                "init": init_how, "options": _jsonable(asdict(opt) if filter == "ins" else asdict(kf_opt)),
                "samples": int(len(cols["t_gps"])), "wall_time_s": round(time.perf_counter() - started, 3)}
    return TrajectoryProduct(cols, epochs, meta_out)


def _jsonable(d):
    if isinstance(d, dict):
        return {str(k): _jsonable(v) for k, v in d.items()}
    if isinstance(d, (np.floating, np.integer)):
        return d.item()
    return d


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
}


def write(product: TrajectoryProduct, out) -> Path:
    """Write the table, its epochs table and its JSON beside it. The JSON goes last and the old one
    first, so a set without its JSON is visibly incomplete (products go through the manifest)."""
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
    the name to write now, e.g. a temporary one)."""
    out = Path(out)
    kind = table_kind(out)
    epochs_path, json_path = sidecars(out)
    m = product.meta
    about = {"filter": m.get("filter"), "smoothed": m.get("smoothed"),  # no paths: a copied flight makes the same bytes
             "origin": origin_metadata(m["origin_lat_lon_rad_h_m"]),
             "source": {k: _in_flight(m.get(k), m.get("flight")) for k in ("imu", "gnss")},
             "configuration": m.get("options")}
    write_table(paths[out], product.columns, kind, metadata={"product": "trajectory of the body origin", **about})
    write_table(paths[epochs_path], product.epochs, kind, metadata={"product": "trajectory GNSS epochs", **about},
                fields=EPOCH_FIELDS)
    paths[json_path].write_text(json.dumps({**product.meta, "trajectory": str(out), "epochs": str(epochs_path)},
                                           indent=1))

"""``aeromap evaluate trajectory``: score a trajectory against a truth, or against held-out RTK fixes.

Against a truth trajectory (simulated flights): the truth is interpolated at the
trajectory's times; position errors in the flight's NED frame (horizontal = |(dN, dE)|),
velocity and Euler-angle errors; NEES of position (3 dof, full covariance) and of
attitude (3 dof, Euler sds), sampled once per second so that the samples are nearly
independent, with the chi-square 95 % band of their mean. The raw data of the same
flight is scored the same way: GNSS antenna positions moved to the body origin with the
true attitude, and the IMU filter's attitude.

Against a reference that is not a truth (``--reference``, e.g. an autopilot's own estimate
written by ``aeromap import ulog|dataflash``): the same scores and keys, plus
``reference: "autopilot"``; yaw is compared only after the reference's last yaw reset
(read from the reference's JSON sidecar), as the autopilot re-aligns its heading in flight.

Against held-out fixes (real data, ``--outages``): the epochs of a solution file inside the
outage windows, of the best quality held out (RTK fixed when there are any, else float,
PPP, DGNSS, SBAS, single) or of any quality; the estimate is interpolated to each fix
time and moved to the antenna with the lever arm and its own attitude; errors resolved
in the local NED frame of each fix. Beside it the baseline of the same windows: the
GNSS epochs left in, interpolated linearly across each gap.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import stats as sps

from aeromap import frames
from aeromap.errors import ConfigError
from aeromap.formats import rtklib_pos
from aeromap.pipeline.navdata import load_gnss, load_imu, pos_table
from aeromap.pipeline.tables import read_table
from aeromap.pipeline.trajectory import Outages, in_windows, interpolate, sidecars
from aeromap.rig import load_flight_toml


def summary(err) -> dict:
    a = np.abs(np.asarray(err, np.float64))
    a = a[np.isfinite(a)]
    if not len(a):
        return {"rmse": None, "p95": None, "max": None}
    return {"rmse": float(np.sqrt(np.mean(a ** 2))), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def load_trajectory_file(path) -> tuple[dict, dict]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such trajectory file")
    cols = read_table(path)
    missing = {"t_gps", "lat", "lon", "h", "roll", "pitch", "yaw"} - set(cols)
    if missing:
        raise ConfigError(f"{path}: not a trajectory table (missing {', '.join(sorted(missing))})")
    meta_path = sidecars(path)[1]
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    return cols, meta


def _ned(cols, origin):
    return frames.geodetic_to_ned(cols["lat"], cols["lon"], cols["h"], *origin)


def nees_band(dof: int, samples: float) -> list:
    """95 % band of the mean of ``samples`` independent chi-square(dof) values."""
    return [float(sps.chi2.ppf(0.025, dof * samples) / samples), float(sps.chi2.ppf(0.975, dof * samples) / samples)]


def effective_samples(x) -> float:
    """Independent samples in a correlated series: N / (1 + 2 Σ ρ_k), summed to the first ρ_k ≤ 0."""
    x = np.asarray(x, np.float64) - np.mean(x)
    n = len(x)
    var = np.dot(x, x)
    if n < 4 or var == 0:
        return float(n)
    total = 0.0
    for k in range(1, n // 2):
        rho = np.dot(x[:-k], x[k:]) / var
        if rho <= 0:
            break
        total += rho
    return float(n / (1.0 + 2.0 * total))


def against_truth(traj: dict, meta: dict, truth: dict, flight: Path | None, yaw_from_gps: float | None = None,
                  imu_clock_meta: dict | None = None, position_on_gnss: bool = False) -> dict:
    """Scores against a truth table; ``yaw_from_gps`` limits the yaw scores to later times;
    ``imu_clock_meta`` (the trajectory's JSON, for a reference logged on the IMU's clock and moved
    onto the trajectory's) moves the flight's raw IMU attitude by the same time offset, and the raw
    GNSS too unless the reference's position is on the GNSS's time scale (``position_on_gnss``)."""
    k0 = int(np.argmax(np.isfinite(truth["lat"])))  # a reference may start without a position
    origin = tuple(meta.get("origin_lat_lon_rad_h_m") or (truth["lat"][k0], truth["lon"][k0], truth["h"][k0]))
    t = traj["t_gps"]
    inside = (t >= truth["t_gps"][0]) & (t <= truth["t_gps"][-1])
    if inside.sum() < 2:
        raise ConfigError("the trajectory and the truth do not overlap in time")
    t = t[inside]
    tr = {k: np.asarray(v)[inside] for k, v in traj.items()}
    tru = interpolate(truth, t, ["lat", "lon", "h", "vn", "ve", "vd", "roll", "pitch", "yaw"], wrap=False)
    d = _ned(tr, origin) - _ned(tru, origin)
    out = {"samples": int(len(t)), "duration_s": float(t[-1] - t[0])}
    parts = {"n": d[:, 0], "e": d[:, 1], "d": d[:, 2], "h": np.hypot(d[:, 0], d[:, 1]), "3d": np.linalg.norm(d, axis=1)}
    for name, e in parts.items():
        for stat, v in summary(e).items():
            out[f"pos_{stat}_{name}_m"] = v
    out["pos_rmse_v_m"] = out["pos_rmse_d_m"]
    dv = np.stack([tr["vn"] - tru["vn"], tr["ve"] - tru["ve"], tr["vd"] - tru["vd"]], 1)
    for stat, v in summary(np.linalg.norm(dv, axis=1)).items():
        out[f"vel_{stat}_3d_mps"] = v
    datt = {}
    for k in ("roll", "pitch", "yaw"):
        datt[k] = frames.wrap_angle(tr[k] - tru[k])
        if k == "yaw" and yaw_from_gps is not None:
            datt[k] = np.where(t > yaw_from_gps, datt[k], np.nan)
        for stat, v in summary(np.degrees(datt[k])).items():
            out[f"{k}_{stat}_deg"] = v
    # NEES once per second
    rate = (len(t) - 1) / max(t[-1] - t[0], 1e-9)
    pick = np.arange(0, len(t), max(1, int(round(rate))))
    pick = pick[np.isfinite(d[pick]).all(1) & np.isfinite([datt[k][pick] for k in datt]).all(0)]
    if {"sd_n", "cov_ne"} <= set(tr) and len(pick):
        P = np.zeros((len(pick), 3, 3))
        for a, b, key in [(0, 0, "sd_n"), (1, 1, "sd_e"), (2, 2, "sd_d")]:
            P[:, a, b] = tr[key][pick] ** 2
        for a, b, key in [(0, 1, "cov_ne"), (0, 2, "cov_nd"), (1, 2, "cov_ed")]:
            P[:, a, b] = P[:, b, a] = tr[key][pick]
        e = d[pick]
        nees = np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])
        ea = np.stack([datt[k][pick] / tr[f"sd_{k}"][pick] for k in ("roll", "pitch", "yaw")], 1)
        n_eff = effective_samples(nees)
        out.update(nees_mean=float(np.mean(nees)), nees_dof=3, nees_samples=int(len(pick)),
                   nees_effective_samples=n_eff, nees_band95=nees_band(3, n_eff), nees_att_mean=float(np.mean(np.sum(ea ** 2, 1))),
                   nees_att_dof=3)
    if flight is not None:
        out.update(raw_scores(flight, truth, origin, t[0], t[-1], imu_clock_meta, position_on_gnss))
        for key, raw in [("pos_rmse_3d_m", "raw_gnss_pos_rmse_3d_m"), ("pos_rmse_h_m", "raw_gnss_pos_rmse_h_m"),
                         ("roll_rmse_deg", "raw_imu_roll_rmse_deg"), ("pitch_rmse_deg", "raw_imu_pitch_rmse_deg"),
                         ("yaw_rmse_deg", "raw_imu_yaw_rmse_deg")]:
            if out.get(raw):
                out[f"ratio_{key}"] = out[key] / out[raw]
    return out


def raw_scores(flight: Path, truth: dict, origin, t0: float, t1: float, imu_clock_meta: dict | None = None,
               position_on_gnss: bool = False) -> dict:
    """The raw GNSS (moved to the body origin with the true attitude) and raw IMU attitude. With
    ``imu_clock_meta`` (a reference logged on the IMU's clock, moved onto the trajectory's by its time
    offset) both are compared with the reference as logged: the raw IMU attitude is on that clock,
    and the raw GNSS is read against it at the times the reference gave (or at its own times when
    the reference's position is on the GNSS's time scale, ``position_on_gnss``), so neither figure
    depends on the trajectory's estimate of the offset."""
    rig, _ = load_flight_toml(Path(flight) / "flight.toml")
    out = {}
    series = {}
    g = load_gnss(flight, rig)
    t_g = g.t if imu_clock_meta is None or position_on_gnss else imu_to_trajectory_clock(g.t, imu_clock_meta)
    sel = (t_g >= max(t0, truth["t_gps"][0])) & (t_g <= min(t1, truth["t_gps"][-1])) & (g.quality > 0)
    if sel.any():
        tru = interpolate(truth, t_g[sel], ["lat", "lon", "h", "roll", "pitch", "yaw"], wrap=False)
        ant = frames.geodetic_to_ned(g.llh[sel, 0], g.llh[sel, 1], g.llh[sel, 2], *origin)
        C = frames.euler_to_dcm(tru["roll"], tru["pitch"], tru["yaw"])
        body = ant - C @ g.lever_body
        d = body - _ned(tru, origin)
        for name, e in {"n": d[:, 0], "e": d[:, 1], "d": d[:, 2], "h": np.hypot(d[:, 0], d[:, 1]),
                        "3d": np.linalg.norm(d, axis=1)}.items():
            for stat, v in summary(e).items():
                out[f"raw_gnss_pos_{stat}_{name}_m"] = v
        out["raw_gnss_pos_rmse_v_m"] = out["raw_gnss_pos_rmse_d_m"]
        out["raw_gnss_epochs"] = int(sel.sum())
        series.update(gnss_t=t_g[sel], gnss_n=d[:, 0], gnss_e=d[:, 1], gnss_d=d[:, 2], gnss_d_value=body[:, 2])
    imu = load_imu(flight, rig)
    if imu.rpy is not None:
        t_imu = imu.t if imu_clock_meta is None else imu_to_trajectory_clock(imu.t, imu_clock_meta)
        ok = np.isfinite(imu.rpy[:, 0]) & (t_imu >= max(t0, truth["t_gps"][0])) & (t_imu <= min(t1, truth["t_gps"][-1]))
        tru = interpolate(truth, t_imu[ok], ["roll", "pitch", "yaw"], wrap=False)
        series.update(imu_t=t_imu[ok], imu_roll_value=imu.rpy[ok, 0])
        for k, col in zip(("roll", "pitch", "yaw"), range(3)):
            e = np.degrees(frames.wrap_angle(imu.rpy[ok, col] - tru[k]))
            series[f"imu_{k}"] = e
            for stat, v in summary(e).items():
                out[f"raw_imu_{k}_{stat}_deg"] = v
    out["_raw_series"] = series
    return out


# Solution qualities from the most to the least accurate (RTKLIB Q codes).
QUALITY_RANK = (rtklib_pos.Q_FIX, rtklib_pos.Q_FLOAT, rtklib_pos.Q_PPP, rtklib_pos.Q_DGPS, rtklib_pos.Q_SBAS,
                rtklib_pos.Q_SINGLE)
HELD_OUT_CHOICES = ("best", "any") + tuple(rtklib_pos.Q_NAMES[q] for q in QUALITY_RANK)


def held_out_selection(q: np.ndarray, candidates: np.ndarray, choice: str) -> tuple[np.ndarray, str]:
    """Which held-out epochs to score: ``best`` (the most accurate quality among them), ``any``
    (every epoch with a solution) or one quality by name; returns (mask, the quality scored)."""
    if choice not in HELD_OUT_CHOICES:
        raise ConfigError(f"--held-out {choice!r}: one of {', '.join(HELD_OUT_CHOICES)}")
    usable = candidates & np.isin(q, QUALITY_RANK)
    if choice == "any":
        return usable, "any"
    if choice == "best":
        present = [code for code in QUALITY_RANK if (usable & (q == code)).any()]
        code = present[0] if present else rtklib_pos.Q_FIX
    else:
        code = next(c for c, name in rtklib_pos.Q_NAMES.items() if name == choice)
    return usable & (q == code), rtklib_pos.Q_NAMES[code]


def _antenna_errors(est: dict, lever: np.ndarray, lat: np.ndarray, lon: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Estimate (body origin moved to the antenna) minus fix, NED at the fix (n, 3)."""
    C = frames.euler_to_dcm(est["roll"], est["pitch"], est["yaw"])
    fix_ecef = frames.geodetic_to_ecef(lat, lon, h)
    body_ecef = frames.geodetic_to_ecef(est["lat"], est["lon"], est["h"])
    body_ned = np.einsum("nij,nj->ni", frames.C_ecef_to_ned(lat, lon), body_ecef - fix_ecef)
    return body_ned + C @ lever


def _interpolation_baseline(sol: dict, t_fix: np.ndarray, windows: np.ndarray, scored: np.ndarray) -> np.ndarray:
    """The GNSS left in (all epochs with a solution, outside the windows) interpolated linearly
    across the gaps to the scored epochs; minus the fix, NED at the fix (n, 3)."""
    left = ~in_windows(t_fix, windows) & np.isin(sol["q"], QUALITY_RANK)
    lat, lon = np.radians(sol["lat_deg"]), np.radians(sol["lon_deg"])
    if left.sum() < 2:
        return np.full((int(scored.sum()), 3), np.nan)
    o = (lat[left][0], lon[left][0], sol["h"][left][0])
    ned = frames.geodetic_to_ned(lat[left], lon[left], sol["h"][left], *o)
    t = t_fix[scored]
    interp = np.stack([np.interp(t, t_fix[left], ned[:, k]) for k in range(3)], 1)
    fix = frames.geodetic_to_ned(lat[scored], lon[scored], sol["h"][scored], *o)
    return interp - fix


def _solution_columns(pos_path: Path, rig) -> dict:
    """The solution file in any RTKLIB layout as geodetic columns (ellipsoidal heights, the rig's geoid)."""
    g = pos_table(pos_path, np.zeros(3), geoid_model=rig.gnss.pos_geoid if rig is not None else "rtklib")
    sd = np.where(np.isfinite(g.sd_ned), g.sd_ned, 0.0)
    return {"t_gps": g.t, "q": g.quality, "lat_deg": np.degrees(g.llh[:, 0]), "lon_deg": np.degrees(g.llh[:, 1]),
            "h": g.llh[:, 2], "sd_n": sd[:, 0], "sd_e": sd[:, 1]}


def against_fixes(traj: dict, meta: dict, pos_path: Path, outages: Outages, flight: Path | None,
                  held_out: str = "best") -> dict:
    """Score on the held-out epochs inside the outage windows (see :func:`held_out_selection`)."""
    rig = load_flight_toml(Path(flight) / "flight.toml")[0] if flight is not None else None
    sol = _solution_columns(Path(pos_path), rig)
    t_fix = sol["t_gps"]
    windows = outages.windows(t_fix[0], t_fix[-1])
    candidates = in_windows(t_fix, windows) & (t_fix >= traj["t_gps"][0]) & (t_fix <= traj["t_gps"][-1])
    held, quality = held_out_selection(sol["q"], candidates, held_out)
    if not held.any():
        hint = "" if held_out == "any" else " (--held-out any scores epochs of every quality)"
        raise ConfigError(f"{pos_path}: no held-out epoch of quality {quality!r} inside the outage windows and the "
                          f"trajectory's span{hint}")
    counts = {rtklib_pos.Q_NAMES.get(int(k), str(k)): int(n)
              for k, n in zip(*np.unique(sol["q"][candidates], return_counts=True))}
    lever = np.asarray(rig.gnss.antenna.lever_arm_m, np.float64) if rig is not None else np.zeros(3)
    t = t_fix[held]
    est = interpolate(traj, t, ["lat", "lon", "h", "roll", "pitch", "yaw"] +
                      [k for k in ("sd_n", "sd_e", "cov_ne") if k in traj], wrap=False)
    err = _antenna_errors(est, lever, np.radians(sol["lat_deg"][held]), np.radians(sol["lon_deg"][held]),
                          sol["h"][held])
    base = _interpolation_baseline(sol, t_fix, windows, held)
    h = np.hypot(err[:, 0], err[:, 1])
    bh = np.hypot(base[:, 0], base[:, 1])
    out = {"outages": outages.text(), "held_out_epochs": int(held.sum()), "held_out_quality": quality,
           "held_out_by_quality": counts,
           "outage_h_rmse_m": summary(h)["rmse"], "outage_h_p95_m": summary(h)["p95"],
           "outage_h_max_m": summary(h)["max"], "outage_v_rmse_m": summary(err[:, 2])["rmse"],
           "outage_v_max_m": summary(err[:, 2])["max"],
           "baseline": "GNSS left in, interpolated linearly across each gap",
           "baseline_h_rmse_m": summary(bh)["rmse"], "baseline_h_max_m": summary(bh)["max"],
           "baseline_v_rmse_m": summary(base[:, 2])["rmse"], "windows": []}
    for a, b in windows:
        w = (t >= a) & (t < b)
        if w.any():
            out["windows"].append({"start_s": float(a - t_fix[0]), "end_s": float(b - t_fix[0]), "epochs": int(w.sum()),
                                   "h_rmse_m": summary(h[w])["rmse"], "h_max_m": summary(h[w])["max"],
                                   "v_rmse_m": summary(err[w, 2])["rmse"], "baseline_h_rmse_m": summary(bh[w])["rmse"]})
    if {"sd_n", "sd_e", "cov_ne"} <= set(est):
        fix_cov = np.stack([sol["sd_n"][held] ** 2, np.zeros(len(t)), sol["sd_e"][held] ** 2], 1)
        err_ne, modelled = _fix_error_model(meta, t, err[:, :2], fix_cov)
        out.update(outage_nees(err_ne, est, t, windows, fix_cov), outage_nees_fix_model=modelled)
    out["_series"] = {"t": t, "h": h, "v": err[:, 2]}
    return out


def _fix_error_model(meta: dict, t, err_ne, fix_cov):
    """Where the trajectory's epochs table carries a GNSS error model for a held-out fix
    (``fix_err_*``, ``fix_cov_*``, written by the ins filter for qualities with a time-correlated
    error): the fix's error is its estimate plus what the model's covariance allows, not its
    reported sd. Updates ``fix_cov`` (n, 3: nn, ne, ee) in place; returns (errors less the
    estimate (n, 2), the number of fixes so scored)."""
    path = Path(meta.get("epochs") or "")
    if not meta.get("epochs") or not path.is_file():
        return err_ne, 0
    ep = read_table(path)
    if "fix_cov_nn" not in ep:
        return err_ne, 0
    k = np.clip(np.searchsorted(ep["t_gps"], t), 0, len(ep["t_gps"]) - 1)
    known = (np.abs(ep["t_gps"][k] - t) < 1e-3) & np.isfinite(ep["fix_cov_nn"][k])
    fix_cov[known] = np.stack([ep["fix_cov_nn"], ep["fix_cov_ne"], ep["fix_cov_ee"]], 1)[k[known]]
    err_ne = err_ne.copy()
    err_ne[known] += np.stack([ep["fix_err_n"], ep["fix_err_e"]], 1)[k[known]]  # estimate − fix = −b̂ − δ
    return err_ne, int(known.sum())


def outage_nees(err_ne, est: dict, t, windows, fix_cov=None) -> dict:
    """Horizontal position NEES (2 dof) of the held-out fixes: their difference from the
    trajectory against the trajectory's covariance (body origin) plus the fix's own ``fix_cov``
    (n, 3: nn, ne, ee) m² (its reported variance: centimetres for RTK fixes; for single-point
    fixes of a metre it is most of the difference; or the GNSS error model's, see
    :func:`_fix_error_model`), with the 95 % band of its mean: the errors within one window are
    correlated, so the band uses the effective number of independent values (one per window at
    least)."""
    fix = np.zeros((len(t), 3)) if fix_cov is None else np.asarray(fix_cov, np.float64)
    P = np.zeros((len(t), 2, 2))
    P[:, 0, 0], P[:, 1, 1] = est["sd_n"] ** 2 + fix[:, 0], est["sd_e"] ** 2 + fix[:, 2]
    P[:, 0, 1] = P[:, 1, 0] = est["cov_ne"] + fix[:, 1]
    nees = np.einsum("ni,ni->n", err_ne, np.linalg.solve(P, err_ne[..., None])[..., 0])
    per_window = [float(np.mean(nees[(t >= a) & (t < b)])) for a, b in windows if ((t >= a) & (t < b)).any()]
    n_eff = max(float(len(per_window)), min(effective_samples(nees), float(len(nees))))
    return {"outage_nees_mean": float(np.mean(nees)), "outage_nees_dof": 2,
            "outage_nees_effective_samples": n_eff, "outage_nees_band95": nees_band(2, n_eff),
            "outage_nees_per_window": per_window}


def imu_to_trajectory_clock(t, meta: dict) -> np.ndarray:
    """Times on the IMU's clock (s) moved onto the time scale of a trajectory given on the GNSS's
    (``time_scale`` gnss): t + τ(t), with the time offset the trajectory found (its JSON: offset at
    ``time_offset_t_ref_imu`` and drift); unchanged for any other trajectory."""
    t = np.asarray(t, np.float64)
    if meta.get("time_scale") != "gnss" or meta.get("time_offset_s") is None:
        return t
    tau = meta["time_offset_s"] + meta.get("time_offset_drift_ppm", 0.0) * 1e-6 * (
        t - meta.get("time_offset_t_ref_imu", t[0]))
    return t + tau


def on_trajectory_clock(ref: dict, meta: dict, clocks: dict | None = None) -> dict:
    """A reference logged on the IMU's clock (an autopilot's estimate) moved onto the trajectory's.
    ``clocks`` (the reference's JSON: position, velocity, attitude -> "imu" or "gnss") names the
    parts already on the GNSS's time scale (an autopilot's EKF places each GNSS fix where the import
    does: its position): those are read as logged, resampled at the moved times."""
    moved = {**ref, "t_gps": imu_to_trajectory_clock(ref["t_gps"], meta)}
    parts = {"position": ("lat", "lon", "h", "n", "e", "d"), "velocity": ("vn", "ve", "vd"),
             "attitude": ("roll", "pitch", "yaw")}
    keys = [k for part, names in parts.items() if (clocks or {}).get(part) == "gnss" for k in names if k in ref]
    if not keys:
        return moved
    return {**moved, **{k: v for k, v in interpolate(ref, moved["t_gps"], keys).items() if k != "t_gps"}}


def load_reference(path) -> tuple[dict, dict]:
    """A reference trajectory table and its JSON sidecar (``{}`` when there is none)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--reference {path}: no such file")
    cols = read_table(path)
    missing = {"t_gps", "lat", "lon", "h", "vn", "ve", "vd", "roll", "pitch", "yaw"} - set(cols)
    if missing:
        raise ConfigError(f"--reference {path}: not a trajectory table (missing {', '.join(sorted(missing))})")
    side = sidecars(path)[1]
    return cols, (json.loads(side.read_text()) if side.exists() else {})


def evaluate(traj_path, truth_path=None, *, reference=None, flight=None, outages: Outages | None = None,
             held_out: str = "best") -> dict:
    """Score a trajectory: against a truth table, a reference estimate (``reference``), or with
    ``outages`` against the held-out epochs of a solution file (default: the flight's raw/gnss.pos)."""
    traj, meta = load_trajectory_file(traj_path)
    flight = Path(flight) if flight else (Path(meta["flight"]) if meta.get("flight") else None)
    if flight is not None and not (flight / "flight.toml").exists():
        flight = None
    truth_table = truth_path is not None and Path(truth_path).suffix.lower() in (".parquet", ".csv")
    if reference is not None and (outages is not None or truth_path is not None):
        raise ConfigError(f"--reference {reference}: not with {'--outages' if outages is not None else '--truth'} "
                          f"(--outages scores the held-out GNSS fixes, --truth a truth trajectory; --reference "
                          f"compares with an estimate on its own)")
    if outages is not None and not truth_table:  # held-out epochs of a solution (a truth table: its outage windows)
        if truth_path is None:
            if flight is None or not (flight / "raw/gnss.pos").exists():
                raise ConfigError("--outages needs --truth SOLUTION.pos (the trajectory's flight has no raw/gnss.pos)")
            truth_path = flight / "raw/gnss.pos"
    elif outages is None and (truth_path is None) == (reference is None):
        raise ConfigError("give one of --truth TRUTH (a truth trajectory) and --reference REFERENCE "
                          "(an estimate to compare with, e.g. FLIGHT/reference/autopilot.parquet)")
    base = {"trajectory": str(traj_path), "truth": str(truth_path) if truth_path else None,
            "flight": str(flight) if flight else None, "filter": meta.get("filter"), "smoothed": meta.get("smoothed")}
    if outages is not None and not truth_table:
        return {**base, **against_fixes(traj, meta, Path(truth_path), outages, flight, held_out)}
    if reference is not None:
        ref, ref_meta = load_reference(reference)
        clocks = ref_meta.get("clocks")
        ref = on_trajectory_clock(ref, meta, clocks)
        yaw_from = ref_meta.get("last_yaw_reset_gps")
        result = {**base, "reference": ref_meta.get("reference", "reference"), "reference_file": str(reference),
                  "note": "no truth: agreement with the reference's own estimate, not accuracy",
                  "yaw_compared_after_gps": yaw_from,
                  "yaw_resets": len(ref_meta.get("yaw_resets", [])),
                  "reference_clocks": clocks or {"position": "imu", "velocity": "imu", "attitude": "imu"},
                  **against_truth(traj, meta, ref, flight, yaw_from, imu_clock_meta=meta,
                                  position_on_gnss=(clocks or {}).get("position") == "gnss")}
        if result["reference"] == "autopilot":  # the flight's IMU attitude is the autopilot's own estimate
            for axis in ("roll", "pitch", "yaw"):
                if f"ratio_{axis}_rmse_deg" in result:
                    result[f"ratio_{axis}_rmse_deg"] = None
            result["raw_imu_note"] = ("the flight's raw IMU attitude is the autopilot's estimate, the reference "
                                      "itself: its figures are ~0 and the attitude ratios are not given")
        result["_traj"], result["_truth"] = traj, ref
        return result
    truth_path = Path(truth_path)
    if not truth_path.is_file():
        raise ConfigError(f"{truth_path}: no such truth file")
    truth = read_table(truth_path)
    if not {"t_gps", "lat", "lon", "h", "roll", "pitch", "yaw"} <= set(truth):
        raise ConfigError(f"{truth_path}: not a trajectory table; to score against a GNSS solution give --outages")
    result = {**base, **against_truth(traj, meta, truth, flight)}
    if outages is not None:
        result.update(outages_against_truth(traj, meta, truth, outages))
    result["_traj"], result["_truth"] = traj, truth
    return result


def outages_against_truth(traj: dict, meta: dict, truth: dict, outages: Outages) -> dict:
    """Within the outage windows (the trajectory's own, from its JSON): horizontal error against the
    truth and its NEES, one sample per second (a simulated flight's version of the held-out fixes)."""
    windows = np.asarray(meta.get("outage_windows") or [], np.float64).reshape(-1, 2)
    if not len(windows):
        raise ConfigError("--outages against a truth: the trajectory was not computed with --outages "
                          "(its JSON names no outage windows)")
    t = traj["t_gps"]
    pick = np.flatnonzero(in_windows(t, windows) & (t >= truth["t_gps"][0]) & (t <= truth["t_gps"][-1]))
    pick = pick[np.concatenate([[True], np.diff(np.floor(t[pick])) > 0])] if len(pick) else pick
    if not len(pick):
        raise ConfigError("no trajectory sample inside the outage windows and the truth's span")
    tt = t[pick]
    origin = tuple(meta.get("origin_lat_lon_rad_h_m") or (truth["lat"][0], truth["lon"][0], truth["h"][0]))
    tru = interpolate(truth, tt, ["lat", "lon", "h"], wrap=False)
    est = {k: np.asarray(traj[k])[pick] for k in ("lat", "lon", "h", "sd_n", "sd_e", "cov_ne") if k in traj}
    err = _ned(est, origin) - _ned(tru, origin)
    h = np.hypot(err[:, 0], err[:, 1])
    out = {"outages": outages.text(), "outage_samples": int(len(tt)), "outage_h_rmse_m": summary(h)["rmse"],
           "outage_h_p95_m": summary(h)["p95"], "outage_h_max_m": summary(h)["max"],
           "outage_v_rmse_m": summary(err[:, 2])["rmse"]}
    if {"sd_n", "sd_e", "cov_ne"} <= set(est):
        out.update(outage_nees(err[:, :2], est, tt, windows))
    return out

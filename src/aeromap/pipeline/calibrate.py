"""``aeromap calibrate``: the lidar's mounting (boresight, on request lever arm and time offset) and
per-line strip corrections from a flight's own overlapping lines.

Reads a random subset of the capture's data packets (valid lidar time only, inside the
trajectory), their returns in the sensor frame, the flight's trajectory (computed or reused as
``aeromap cloud`` does) and flight lines, then runs :func:`aeromap.cloud.boresight.calibrate_mounting`
and :func:`aeromap.cloud.strips.adjust_strips`. Writes the calibrated rig (a copy of the flight's
rig with the new mounting, the date and the flight), ``products/strip_adjustment.json`` (read by
``aeromap cloud --strip-adjust``) and a report folder (JSON, Markdown, figures): both in the
flight's products for its own calibrated rig, beside the rig file for one written elsewhere.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from aeromap.cloud.boresight import GROUPS, PARAMETERS, MountingModel, Trajectory, calibrate_mounting
from aeromap.cloud.lines import flight_lines
from aeromap.cloud.planes import KINDS, find_planes
from aeromap.cloud.strips import (StripCorrections, adjust_strips, line_spans, offset_summary, plane_thickness,
                                  strip_offsets)
from aeromap.errors import ConfigError
from aeromap.formats.skips import SkipCounts
from aeromap.pipeline import products
from aeromap.pipeline import trajectory as trajectories
from aeromap.pipeline.calibration_report import REPORT_DIR, write_report
from aeromap.pipeline.config import load_config
from aeromap.pipeline.files import atomic_paths
from aeromap.pipeline.flight import Flight
from aeromap.pipeline.lidar import LidarCapture, data_packet_times, decode_capture
from aeromap.rig import Rig

DEFAULT_PACKETS = 20_000  # data packets decoded (~3 M returns): planes enough, a few seconds
MAX_PACKETS = 100_000  # ~5x the default's memory; more adds little: the planes are subsampled
AHRS_ATTITUDE_SD_DEG = 0.25  # attitude sd taken for a trajectory whose attitude is the IMU filter's (MEMS AHRS class)
ESTIMATES = tuple(GROUPS)
STRIP_FILE = "strip_adjustment.json"


def parse_estimate(text: str | None) -> tuple[str, ...]:
    """``boresight,lever,time`` -> the parameter groups (boresight always included)."""
    names = [w.strip() for w in (text or "boresight").split(",") if w.strip()]
    bad = [w for w in names if w not in ESTIMATES]
    if bad:
        raise ConfigError(f"--estimate {text!r}: {', '.join(bad)} unknown; choose from {', '.join(ESTIMATES)}")
    return tuple(dict.fromkeys(["boresight", *names]))


def lidar_points(flight: Flight, capture: LidarCapture, rig: Rig, traj, *, packets: int = DEFAULT_PACKETS,
                 seed: int = 0, t_u: float = 0.05):
    """Returns of a random subset of about ``packets`` valid data packets of the flight's
    ``capture`` inside the trajectory: (t: lidar time + the rig's time offset (GPS s), xyz_sensor
    (n, 3), data packets in the capture, packets decoded, packets valid, what the capture's readers
    skipped (:class:`SkipCounts`)).

    Each valid packet is drawn with probability packets / valid. A small request can draw none
    with a return inside the trajectory (none at all, only packets outside the trajectory's span,
    or only packets that saw nothing in range): then exactly min(packets, available) are drawn
    among the valid packets inside the span (their headers' times), and a draw that still gives
    no return says how many packets it took."""
    lidar_time = products.lidar_time(flight, t_u)
    valid = lidar_time.validity.valid
    span = (traj.t_gps[0] + 0.5, traj.t_gps[-1] - 0.5)
    rng = np.random.default_rng(seed)
    chosen = valid & (rng.random(len(valid)) < packets / max(int(valid.sum()), 1))
    t, xyz, skipped = _returns_inside(capture, rig, chosen, lidar_time.ref, span)
    if not len(t):
        t_packet = data_packet_times(capture, lidar_time.ref) + rig.lidar.time_offset_s
        inside = np.flatnonzero(valid & (t_packet >= span[0]) & (t_packet <= span[1]))
        if not len(inside):
            raise ConfigError(f"{flight.path}: none of the {int(valid.sum())} data packets with valid lidar time lies "
                              f"inside the trajectory's time span ({span[0]:.1f} to {span[1]:.1f} s GPS)")
        chosen = np.zeros(len(valid), bool)
        chosen[rng.choice(inside, min(packets, len(inside)), replace=False)] = True
        t, xyz, skipped = _returns_inside(capture, rig, chosen, lidar_time.ref, span)
        if not len(t):
            raise ConfigError(f"{flight.path}: no lidar return in range ({rig.lidar.min_range_m:g} to "
                              f"{rig.lidar.max_range_m:g} m) in the {int(chosen.sum())} data packets drawn inside "
                              f"the trajectory's time span (--packets {packets}; {len(inside)} valid there): "
                              f"give --packets larger")
    return t, xyz, int(len(valid)), int(chosen.sum()), int(valid.sum()), skipped


def _returns_inside(capture: LidarCapture, rig: Rig, chosen: np.ndarray, ref, span: tuple) -> tuple:
    """(t GPS s, xyz_sensor (n, 3), skipped) of the returns of the ``chosen`` data packets in the
    rig's range, at times (lidar time + the rig's time offset) inside ``span``."""
    t, xyz = [np.zeros(0)], [np.zeros((0, 3))]
    skipped = SkipCounts()
    for cols, summary in decode_capture(capture, time_ref="nmea", min_range=rig.lidar.min_range_m,
                                        max_range=rig.lidar.max_range_m, select_packets=chosen, ref=ref):
        tt = cols["t_gps"] + rig.lidar.time_offset_s
        inside = (tt >= span[0]) & (tt <= span[1])
        t.append(tt[inside])
        xyz.append(np.stack([cols["x"], cols["y"], cols["z"]], 1)[inside].astype(np.float64))
        skipped = summary.skipped  # the decoders' and, once the capture is read through, its reader's
    return np.concatenate(t), np.concatenate(xyz), skipped


def capture_warning(capture: LidarCapture, n_data: int, n_valid: int, skipped: SkipCounts) -> str | None:
    """A warning when the capture's readers skipped records (a truncated or damaged capture): how
    many data packets were usable and what was skipped; None when nothing was (other traffic on
    the network is no damage)."""
    damage = {k: v for k, v in skipped.as_dict().items() if k != "other_packet"}
    if not damage:
        return None
    what = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in damage.items())
    return (f"{capture.path}: damaged or truncated capture: {n_data} data packets read ({n_valid} with valid "
            f"lidar time, sampled from), skipped: {what}")


def attitude_sd_of(which: str, tr) -> tuple[np.ndarray | None, float | None, str, str | None]:
    """The attitude sd (n, 3) rad to calibrate along trajectory ``tr`` (``--trajectory which``), its
    error's correlation time (None: from the sd series), where they come from, and a warning when
    they are a stated default. Only an INS filter's own attitude sd (the ins product, or a
    trajectory file with sd columns that no linear KF wrote) says how well the attitude is known.
    Raw and kf12/kf18 attitude is the IMU filter's: its error is unmeasured and slowly varying
    and goes into the boresight found; it is taken as :data:`AHRS_ATTITUDE_SD_DEG`, one error for
    the whole flight."""
    if which == "truth":
        return tr.rpy_sd, None, "truth (exact: no attitude error; the adjustment's default sd weights glimpses)", None
    made_by = which if which in products.TRAJECTORIES else _filter_of_file(Path(which))
    if tr.rpy_sd is not None and made_by not in ("raw", "kf12", "kf18"):
        return tr.rpy_sd, None, "the trajectory's own", None
    why = (f"its attitude is the IMU filter's ({made_by})" if made_by in ("raw", "kf12", "kf18")
           else "it has no attitude sd columns (sd_roll, sd_pitch, sd_yaw)")
    return (np.full((len(tr.t_gps), 3), np.radians(AHRS_ATTITUDE_SD_DEG)), np.inf,
            f"default {AHRS_ATTITUDE_SD_DEG} deg, shared by the flight",
            f"--trajectory {which}: {why} and states no honest attitude sd; taken as {AHRS_ATTITUDE_SD_DEG} deg "
            f"(a MEMS AHRS's class) for the whole flight, which the angles' sd include; calibrate along ins (the "
            f"default) for angles the trajectory's attitude does not limit")


def _filter_of_file(path: Path) -> str | None:
    """The filter that wrote a trajectory file, from its JSON sidecar (None when unknown)."""
    sidecar = trajectories.sidecars(path)[1]
    try:
        return json.loads(sidecar.read_text()).get("filter") if sidecar.is_file() else None
    except (ValueError, AttributeError, OSError):
        return None


def _line_sd(traj: Trajectory, spans: dict, default: float) -> dict:
    """{line: mean position sd (3,) m of the trajectory over the line}."""
    out = {}
    for lid, (a, b) in spans.items():
        if traj.pos_sd is None:
            out[lid] = np.full(3, default)
        else:
            sel = (traj.t_gps >= a) & (traj.t_gps <= b)
            out[lid] = traj.pos_sd[sel].mean(0) if sel.any() else np.full(3, default)
    return out


def calibrated_rig(rig: Rig, x: np.ndarray, flight: Path) -> Rig:
    """The rig with the lidar mounting turned and moved by ``x`` (boresight rad, lever m) and its
    time offset advanced by x[6] s, stamped with the date and flight."""
    lid = rig.lidar
    lid = replace(lid, mounting=lid.mounting.turned(x[:3], x[3:6]), time_offset_s=lid.time_offset_s + float(x[6]),
                  calibrated_utc=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  calibrated_from=str(flight.resolve()))
    return replace(rig, lidar=lid)


def calibrate(flight, *, estimate=("boresight",), out=None, trajectory: str = "ins", drift: bool = False,
              packets: int = DEFAULT_PACKETS, seed: int = 0, report_dir=None, figures: bool = True) -> dict:
    """Calibrate the flight's lidar mounting and strips; write the calibrated rig (``out``, default
    ``FLIGHT/products/rig_calibrated.toml``), ``products/strip_adjustment.json`` and the report
    (``report_dir``, default :func:`report_dir_for`: ``FLIGHT/products/calibration/`` for the
    flight's own calibrated rig, else ``RIG.calibration/`` beside ``out``). Returns the summary."""
    started = time.perf_counter()
    if not 0 < packets <= MAX_PACKETS:
        raise ConfigError(f"--packets {packets}: allowed 1 to {MAX_PACKETS} (each data packet holds up to 384 returns; "
                          f"the working memory grows with them, and more packets add little: the planes are "
                          f"subsampled)")
    if not (Path(flight) / "flight.toml").exists():
        raise ConfigError(f"{flight}: not a flight folder (no flight.toml)")
    estimate = parse_estimate(estimate if isinstance(estimate, str) else ",".join(estimate))
    fl = Flight.open(flight)
    flight, rig = fl.path, fl.rig
    out = Path(out) if out else default_rig_path(flight)
    report_dir = Path(report_dir) if report_dir else report_dir_for(flight, out)
    _check_outputs(flight, out, report_dir)  # before any work: a wrong path is said at once
    capture = LidarCapture(fl.raw("lidar.pcap"), data_port=rig.lidar.data_port,  # a bad capture: said first
                           position_port=rig.lidar.position_port)
    tr = products.resolve_trajectory(fl, trajectory, load_config(flight))
    rpy_sd, attitude_tau, attitude_source, attitude_warning = attitude_sd_of(trajectory, tr)
    warnings = [attitude_warning] if attitude_warning else []
    traj = Trajectory(tr.t_gps, tr.pos_ned, tr.rpy, tr.pos_sd, rpy_sd)
    lines_traj = flight_lines(tr.t_gps, tr.pos_ned)
    spans = line_spans(tr.t_gps, lines_traj)
    if len(spans) < 2:
        raise ConfigError(f"{flight}: {len(spans)} flight line(s): a calibration needs overlapping lines")
    clock = {"trajectory": time.perf_counter() - started}
    t, xyz, n_data, n_packets, n_valid, skipped = lidar_points(fl, capture, rig, traj, packets=packets, seed=seed)
    damaged = capture_warning(capture, n_data, n_valid, skipped)
    warnings += [damaged] if damaged else []
    line = lines_traj[np.clip(np.searchsorted(tr.t_gps, t), 0, len(lines_traj) - 1)]
    clock["points"] = time.perf_counter() - started - clock["trajectory"]
    mounting = rig.lidar.mounting
    C_rig, lever_rig = mounting.C_sensor_to_body, np.asarray(mounting.lever_arm_m, np.float64)
    noise = rig.lidar.range_noise_sd_m
    try:
        cal = calibrate_mounting(t, xyz, line, traj, C_rig, lever_rig, estimate=estimate, point_noise_m=noise,
                                 attitude_correlation_s=attitude_tau, seed=seed)
    except ValueError as e:
        raise ConfigError(f"{flight}: {e} (from {len(t)} returns of {n_packets} data packets, --packets "
                          f"{packets})") from None
    clock["mounting"] = time.perf_counter() - started - sum(clock.values())
    model = MountingModel(t, xyz, traj, C_rig, lever_rig)
    p_before, p_after = model.points(np.zeros(len(PARAMETERS))), model.points(cal.x)
    planes = find_planes(p_after, line, max_thickness=max(0.05, 3 * noise), max_angle_deg=3.0,
                         max_offset=max(0.15, 5 * noise), max_points_per_line=30, max_planes={"horizontal": 1000},
                         seed=seed)
    strips, strip_adj = adjust_strips(p_after, t, line, spans, planes, line_sd=_line_sd(traj, spans, 0.05), drift=drift)
    p_strip = p_after + strips.at(t)
    clock["strips"] = time.perf_counter() - started - sum(clock.values())
    sub = planes.point
    offsets = {name: strip_offsets(p[sub], planes) for name, p in
               (("before", p_before), ("after", p_after), ("after_strip_adjust", p_strip))}
    summaries = {k: offset_summary(v) for k, v in offsets.items()}
    thickness = {k: plane_thickness(p[sub], planes) for k, p in
                 (("before", p_before), ("after", p_after), ("after_strip_adjust", p_strip))}
    if not cal.estimated[:3].any():
        raise ConfigError(f"{flight}: no boresight angle is determined by this flight "
                          f"({'; '.join(f'{k}: {v}' for k, v in cal.not_determined.items())}); nothing written")
    new_rig = calibrated_rig(rig, cal.x, flight)
    summary = _summary(flight, tr.label, trajectory, estimate, cal, strips, summaries, thickness, planes,
                       n_packets, n_valid, len(t), out, report_dir)
    summary["trajectory_attitude_sd_deg"] = _attitude_sd_deg(traj, t[cal.planes.point])
    summary["trajectory_attitude_sd_source"] = attitude_source
    summary["trajectory_attitude_correlation_s"] = [None if np.isinf(v) else float(v)
                                                    for v in cal.attitude_correlation_s]
    summary["lidar_capture"] = {"data_packets": n_data, "packets_valid": n_valid, "packets_decoded": n_packets,
                                "skipped": skipped.as_dict()}
    summary["warnings"] = warnings
    strip_file = strip_file_for(flight, out)
    summary["strip_adjustment"] = str(strip_file)
    summary["stage_seconds"] = {k: round(v, 3) for k, v in clock.items()}
    summary["wall_time_s"] = round(time.perf_counter() - started, 3)
    # The report first: one that cannot be written leaves the rig and its strip adjustment as they
    # were; those two then replace theirs together.
    write_report(report_dir, summary, offsets, figures=figures)
    with atomic_paths(strip_file, out) as (strips_tmp, rig_tmp):
        _write_strips(strips_tmp, flight, tr, new_rig, strips, drift, out)
        _write_rig(rig_tmp, new_rig, summary)
    return summary


def default_rig_path(flight: Path) -> Path:
    return Path(flight) / "products" / "rig_calibrated.toml"


def is_flights_rig(flight: Path, rig_path) -> bool:
    """Whether ``rig_path`` is the flight's own calibrated rig (None: no rig file given, the flight's)."""
    return rig_path is None or Path(rig_path).resolve() == default_rig_path(flight).resolve()


def strip_file_for(flight: Path, rig_path) -> Path:
    """Where the strip adjustment computed with the calibrated rig ``rig_path`` lives: the flight's
    ``products/strip_adjustment.json`` for the flight's own calibrated rig (or no rig file given),
    else beside that rig file (``RIG.strip_adjustment.json``). A calibration that writes its rig
    elsewhere leaves the flight's strip adjustment as it was: that one belongs to the flight's rig."""
    if is_flights_rig(flight, rig_path):
        return Path(flight) / "products" / STRIP_FILE
    rig_path = Path(rig_path)
    return rig_path.with_name(rig_path.stem + "." + STRIP_FILE)


def report_dir_for(flight: Path, rig_path) -> Path:
    """The default report folder of a calibration that writes the rig ``rig_path``: the flight's
    ``products/calibration/`` for its own calibrated rig (the flight's HTML report shows it), else
    beside that rig file (``RIG.calibration/``), as its strip adjustment (:func:`strip_file_for`)."""
    if is_flights_rig(flight, rig_path):
        return Path(flight) / REPORT_DIR
    rig_path = Path(rig_path)
    return rig_path.with_name(rig_path.stem + ".calibration")


def _check_outputs(flight: Path, out: Path, report_dir: Path) -> None:
    """``--out`` a .toml file that is none of the flight's inputs, ``--report`` a folder outside them."""
    inputs = [(flight / "flight.toml").resolve(), (flight / "raw").resolve(), (flight / "truth").resolve()]

    def is_input(path: Path) -> bool:
        p = path.resolve()
        return p == inputs[0] or any(p == d or d in p.parents for d in inputs[1:])

    if out.suffix.lower() != ".toml" or out.is_dir():
        raise ConfigError(f"--out {out}: allowed: the path of a rig file (.toml)")
    if is_input(out):
        raise ConfigError(f"--out {out}: is one of the flight's inputs (flight.toml, raw/, truth/); write the "
                          "calibrated rig elsewhere (default: FLIGHT/products/rig_calibrated.toml)")
    if report_dir.exists() and not report_dir.is_dir():
        raise ConfigError(f"--report {report_dir}: is a file; allowed: a folder")
    if is_input(report_dir):
        raise ConfigError(f"--report {report_dir}: is inside the flight's inputs (raw/, truth/)")


def _attitude_sd_deg(traj: Trajectory, t) -> list | None:
    """The trajectory's attitude sd (roll, pitch, yaw; deg) averaged over times ``t``, or None. An
    attitude error the trajectory keeps over many lines turns every point as a boresight error
    does; the angles' sd carry it as the flight's lines share it (boresight_sd_trajectory_deg);
    one error for the whole flight would be this much (the upper bound)."""
    if traj.rpy_sd is None:
        return None
    return np.degrees(traj.sd_at(t, 0.0, 0.0)[1].mean(0)).tolist()


def _value(cal, j, scale=1.0):
    return float(cal.x[j] * scale) if cal.estimated[j] else None


def _summary(flight, source, which, estimate, cal, strips: StripCorrections, summaries, thickness, planes, n_packets,
             n_valid, n_points, out, report_dir) -> dict:
    deg = float(np.degrees(1.0))
    sd, sd_adj = cal.sd, cal.sd_adjustment
    table = []
    for j, name in enumerate(PARAMETERS):
        if not cal.requested[j]:
            continue
        unit_scale, unit = (deg, "deg") if j < 3 else (1.0, "m" if j < 6 else "s")
        table.append({"parameter": name, "unit": unit, "estimated": bool(cal.estimated[j]),
                      "value": _value(cal, j, unit_scale), "sd": float(sd[j] * unit_scale) if cal.estimated[j] else None,
                      "sd_adjustment": float(sd_adj[j] * unit_scale) if cal.estimated[j] else None,
                      "estimate": float(cal.estimate[j] * unit_scale) if cal.estimated[j] else None,
                      "displacement_sd_m": float(cal.displacement_sd_m[j]) if cal.estimated[j] else None,
                      "note": cal.not_determined.get(name, cal.not_significant.get(name, ""))})
    est = np.flatnonzero(cal.estimated)
    d = np.sqrt(np.diag(cal.cov)[est])
    corr = cal.cov[np.ix_(est, est)] / np.outer(d, d) if len(est) else np.zeros((0, 0))
    s = {"flight": str(flight.resolve()), "trajectory": source, "trajectory_kind": which, "estimate": list(estimate),
         "boresight_deg": [_value(cal, j, deg) for j in range(3)],
         "boresight_sd_deg": [float(sd[j] * deg) if cal.estimated[j] else None for j in range(3)],
         "boresight_estimate_deg": [float(cal.estimate[j] * deg) if cal.estimated[j] else None for j in range(3)],
         "boresight_sd_adjustment_deg": [float(sd_adj[j] * deg) if cal.estimated[j] else None for j in range(3)],
         "boresight_sd_trajectory_deg": [float(np.sqrt(cal.attitude_variance[j]) * deg) if cal.estimated[j] else None
                                         for j in range(3)],
         "not_significant": dict(cal.not_significant)}
    if "lever" in estimate:
        s["lever_arm_error_m"] = [_value(cal, j) for j in range(3, 6)]
        s["lever_arm_sd_m"] = [float(sd[j]) if cal.estimated[j] else None for j in range(3, 6)]
    if "time" in estimate:
        s["time_offset_s"] = _value(cal, 6)
        s["time_offset_sd_s"] = float(sd[6]) if cal.estimated[6] else None
    s.update({
        "strip_offset_rmse_before_m": summaries["before"]["rmse_m"],
        "strip_offset_rmse_after_m": summaries["after"]["rmse_m"],
        "strip_offset_rmse_after_strip_adjust_m": summaries["after_strip_adjust"]["rmse_m"],
        "plane_thickness_rmse_before_m": thickness["before"], "plane_thickness_rmse_after_m": thickness["after"],
        "plane_thickness_rmse_after_strip_adjust_m": thickness["after_strip_adjust"],
        "not_determined": dict(cal.not_determined),
        "tradeoffs": [{"a": a, "b": b, "correlation": c} for a, b, c in cal.tradeoffs],
        "parameters": table,
        "correlation": {"parameters": [PARAMETERS[j] for j in est], "matrix": corr.round(4).tolist()},
        "strip_offsets": summaries,
        "planes": {"count": int(planes.count), **{k: int((planes.kind == i).sum()) for i, k in enumerate(KINDS)}},
        "points": {"packets_decoded": n_packets, "packets_valid": n_valid, "returns": int(n_points),
                   "on_planes": int(len(cal.planes.point))},
        "noise": {"point_sd_m": cal.adjustment.sigma_point, "patch_offset_sd_m": cal.adjustment.sigma_group,
                  "sigma0": cal.adjustment.sigma0},
        "rounds": cal.rounds,
        "strip_lines": _strip_table(strips, summaries),
        "rig": str(out), "rig_of_flight": is_flights_rig(flight, out), "report": str(report_dir)})
    return s


def _strip_table(strips: StripCorrections, summaries) -> list:
    rows = []
    for k, lid in enumerate(strips.line):
        def rms_with(which):
            pairs = summaries[which]["per_line_pair"]
            v = [p["rms_m"] ** 2 * p["planes"] for key, p in pairs.items() if str(lid) in key.split("-")]
            n = [p["planes"] for key, p in pairs.items() if str(lid) in key.split("-")]
            return float(np.sqrt(sum(v) / sum(n))) if n and sum(n) else None

        rows.append({"line": int(lid), "t_start_gps": float(strips.t_start[k]), "t_end_gps": float(strips.t_end[k]),
                     "offset_ned_m": strips.offset_ned[k].tolist(), "offset_sd_m": strips.offset_sd[k].tolist(),
                     "drift_ned_m_per_s": strips.drift_ned[k].tolist(),
                     "strip_offset_rms_after_m": rms_with("after"),
                     "strip_offset_rms_after_strip_adjust_m": rms_with("after_strip_adjust")})
    return rows


def _write_rig(path: Path, rig: Rig, summary: dict) -> None:
    import tomli_w

    calibration = {"flight": summary["flight"], "date_utc": rig.lidar.calibrated_utc, "trajectory": summary["trajectory"],
                   "estimate": summary["estimate"],
                   "parameters": [{k: v for k, v in row.items() if v is not None} for row in summary["parameters"]]}
    path.write_text("# The flight's rig with the lidar mounting found by aeromap calibrate ([calibration]: how).\n"
                    + tomli_w.dumps({"rig": rig.to_dict(), "calibration": calibration}))


def _write_strips(path: Path, flight: Path, traj, rig: Rig, strips: StripCorrections, drift: bool,
                  rig_path: Path) -> None:
    m = rig.lidar.mounting
    doc = {"flight": str(flight.resolve()), "trajectory": traj.label, "trajectory_key": traj.key, "drift": drift,
           "rig": str(rig_path),
           "mounting": {"rotation": [list(r) for r in m.rotation], "lever_arm_m": list(m.lever_arm_m),
                        "time_offset_s": rig.lidar.time_offset_s},
           "about": "per flight line: NED correction added to the cloud's points (aeromap cloud --strip-adjust)",
           **strips.to_dict()}
    path.write_text(json.dumps(doc, indent=1))


def load_strip_adjustment(flight: Path, rig: Rig, traj, rig_path=None) -> StripCorrections:
    """The strip corrections computed with the calibrated rig file ``rig_path`` (:func:`strip_file_for`;
    the flight's own when None), checked against the trajectory (its content key) and the lidar
    mounting the cloud is built with: a strip adjustment is only valid for those it was computed with."""
    path = strip_file_for(flight, rig_path)
    if not path.is_file():
        raise ConfigError(f"--strip-adjust: {path} does not exist; run aeromap calibrate {flight} first (a calibration "
                          f"that wrote its rig elsewhere, --out RIG, wrote RIG.strip_adjustment.json beside it: give "
                          f"that rig with --rig)")
    damaged = ConfigError(f"--strip-adjust: {path} is not the strip adjustment aeromap calibrate writes (damaged?); "
                          f"run aeromap calibrate {flight} again")
    try:
        doc = json.loads(path.read_text())
        strips = StripCorrections.from_dict(doc)
        recorded = doc["mounting"]
        rotation, lever, offset = (np.asarray(recorded[k], np.float64) for k in ("rotation", "lever_arm_m",
                                                                                  "time_offset_s"))
    except (ValueError, KeyError, TypeError, AttributeError):
        raise damaged from None
    finite = [np.isfinite(a).all() for a in (strips.offset_ned, strips.drift_ned, rotation, lever, offset)]
    if not all(finite):
        raise damaged
    if doc.get("trajectory_key") != traj.key:
        raise ConfigError(f"--strip-adjust: {path} was computed along {doc.get('trajectory')}, not along this "
                          f"cloud's trajectory {traj.label}; run aeromap calibrate again")
    m = rig.lidar.mounting
    same = rotation.shape == (3, 3) and lever.shape == (3,) and np.allclose(rotation, m.rotation, atol=1e-9) and \
        np.allclose(lever, m.lever_arm_m, atol=1e-9) and abs(float(offset) - rig.lidar.time_offset_s) < 1e-9
    if not same:
        raise ConfigError(f"--strip-adjust: {path} was computed with another lidar mounting than the one this cloud "
                          f"uses (the rig of its last aeromap calibrate: {doc.get('rig', 'recorded in the file')}); "
                          f"build the cloud with that rig (--rig), or run aeromap calibrate again")
    return strips

"""``aeromap inspect`` of autopilot logs: topics or message types with counts and rates,
the time span (boot clock, and GPS time when the GNSS gives it), GNSS fix statistics."""

from __future__ import annotations

import numpy as np

from aeromap.errors import AeromapError
from aeromap.pipeline.autopilot.log import GnssSeries, fit_boot_to_gps, series_gaps, series_rate

FIX_NAMES = {0: "no GPS", 1: "no fix", 2: "2D", 3: "3D", 4: "DGPS/SBAS", 5: "RTK float", 6: "RTK fixed"}


def _gnss_stats(g: GnssSeries | None, delay_s: float, path) -> dict:
    if g is None:
        return {"gnss": None, "t_start_gps": None, "t_end_gps": None}
    types, counts = np.unique(g.fix_type, return_counts=True)
    fix = g.fix_type >= 3
    out = {"gnss": {"source": g.source, "epochs": int(len(g.t_boot)), "rate_hz": series_rate(g.t_boot),
                    "fix_types": {FIX_NAMES.get(int(t), str(int(t))): int(c) for t, c in zip(types, counts)},
                    "with_gps_time": int(np.isfinite(g.t_gps).sum()),
                    "median_satellites": float(np.median(g.satellites[fix])) if fix.any() else None,
                    "median_sd_h_m": float(np.nanmedian(g.sd_h[fix])) if fix.any() else None,
                    "median_sd_v_m": float(np.nanmedian(g.sd_v[fix])) if fix.any() else None,
                    "accuracy_from": g.accuracy_source}}
    try:
        fit = fit_boot_to_gps(g, delay_s, path)
        out["time_source"] = "GNSS"
        out["clock_fit"] = fit.to_dict()
        out["_fit"] = fit
    except AeromapError as e:
        out["time_source"] = f"boot clock only ({e})"
    return out


def _span(t_boot: np.ndarray, stats: dict) -> dict:
    t0, t1 = float(np.min(t_boot)), float(np.max(t_boot))
    fit = stats.pop("_fit", None)
    return {"boot_start_s": t0, "boot_end_s": t1, "duration_s": t1 - t0,
            "t_start_gps": float(fit.to_gps(t0)) if fit else None, "t_end_gps": float(fit.to_gps(t1)) if fit else None}


def inspect_ulog(path) -> dict:
    from aeromap.pipeline.autopilot.ulog import PX4_DEFAULT_GPS_DELAY_MS, _imu, gnss_series, open_ulog, topic_data

    ulog = open_ulog(path)
    topics = topic_data(ulog)
    rows, all_t = {}, []
    for d in ulog.data_list:
        t = np.asarray(d.data["timestamp"], np.float64) * 1e-6
        all_t.append(t[[0, -1]] if len(t) else t)
        rows[f"{d.name}[{d.multi_id}]"] = {"count": int(len(t)), "rate_hz": series_rate(t)}
    try:
        gnss = gnss_series(topics, None)
    except AeromapError:
        gnss = None
    delay = float(ulog.initial_parameters.get("EKF2_GPS_DELAY", PX4_DEFAULT_GPS_DELAY_MS)) / 1e3
    stats = _gnss_stats(gnss, delay, path)
    t_boot = np.concatenate(all_t) if all_t else np.zeros(1)
    drops = [float(x.duration) * 1e-3 for x in ulog.dropouts]
    damaged = bool(ulog.file_corruption)
    try:
        imu = _imu(topics, dict(ulog.initial_parameters), None, path, damaged)[0]
    except AeromapError:
        imu = None
    t0 = float(np.min(t_boot))
    gaps = {**({"imu": series_gaps(imu.t_boot, t0)} if imu is not None else {}),
            **({"gnss": series_gaps(gnss.t_boot, t0)} if gnss is not None else {})}
    return {"records": int(sum(r["count"] for r in rows.values())), "errors": len(drops) + int(damaged),
            **_span(t_boot, stats), **stats, "topics": rows,
            "dropouts": {"count": len(drops), "total_s": float(sum(drops)), **gaps},
            "parameters": len(ulog.initial_parameters),
            "system": {k: ulog.msg_info_dict[k] for k in ("sys_name", "ver_hw", "ver_sw_release") if k in ulog.msg_info_dict},
            "skipped": {"file_corruption": 1} if damaged else {}}


def inspect_dataflash(path) -> dict:
    from aeromap.pipeline.autopilot.dataflash import (TYPES, Messages, boot_s, gnss_delay, gnss_series,
                                                      open_dataflash, truncated_tail)

    reader = open_dataflash(path)
    msgs = Messages(reader, TYPES)
    counts = {}
    if hasattr(reader, "counts") and hasattr(reader, "id_to_name"):
        counts = {reader.id_to_name[i]: int(c) for i, c in enumerate(reader.counts) if c and i in reader.id_to_name}
    try:
        gnss = gnss_series(msgs, 0)
    except AeromapError:
        gnss = None
    times = [boot_s(c) for name in ("IMU", "ATT")  # a message too old to carry its time: not in the span
             if (c := msgs.columns(name)) is not None and ({"TimeUS", "TimeMS"} & set(c))]
    times += [gnss.t_boot] if gnss is not None else []
    t_boot = np.concatenate(times) if times else np.zeros(1)
    stats = _gnss_stats(gnss, gnss_delay(dict(reader.params), 0, msgs.texts()).value, path)
    span = _span(t_boot, stats)
    imu, _ = msgs.instance("IMU", 0, "IMU")
    gaps = {**({"imu": series_gaps(boot_s(imu), span["boot_start_s"])}
               if imu is not None and {"TimeUS", "TimeMS"} & set(imu) else {}),
            **({"gnss": series_gaps(gnss.t_boot, span["boot_start_s"])} if gnss is not None else {})}
    duration = max(span["duration_s"], 1e-9)
    types = {name: {"count": c, "rate_hz": c / duration if c > 1 else None} for name, c in sorted(counts.items())}
    tail = truncated_tail(reader)
    return {"records": int(sum(counts.values())), "errors": int(tail > 0) + int(msgs.read_error is not None),
            **span, **stats, "message_types": types, "parameters": len(reader.params),
            "firmware": msgs.texts()[:3], "dropouts": gaps,
            "skipped": {**({"truncated_last_message_bytes": tail} if tail else {}),
                        **({"read_error": msgs.read_error} if msgs.read_error else {})}}

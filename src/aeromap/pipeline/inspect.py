"""``aeromap inspect``: what a raw file holds, per format, as one JSON-ready dict."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aeromap import timebase
from aeromap.errors import in_file
from aeromap.formats import mip, nmea, novatel, rtklib_pos, vlp16
from aeromap.pipeline.detect import detect
from aeromap.pipeline.files import map_file
from aeromap.pipeline.lidar import LidarCapture


def time_stats(t) -> dict:
    """Span, median rate and gaps (intervals over 2x the median step) of a time column (s)."""
    t = np.asarray(t, np.float64)
    t = t[np.isfinite(t)]
    if len(t) == 0:
        return {"t_start_gps": None, "t_end_gps": None, "duration_s": 0.0, "rate_hz": None, "gaps": 0,
                "max_gap_s": None}
    dt = np.diff(t)
    step = float(np.median(dt)) if len(dt) else 0.0
    gaps = dt > 2 * step if step > 0 else np.zeros(len(dt), bool)
    return {"t_start_gps": float(t.min()), "t_end_gps": float(t.max()), "duration_s": float(t.max() - t.min()),
            "rate_hz": (1.0 / step) if step > 0 else None, "gaps": int(gaps.sum()),
            "max_gap_s": float(dt.max()) if len(dt) else None,
            "backwards_steps": int((dt < 0).sum())}


def inspect_file(path) -> dict:
    """Summary of one raw file: ``format``, ``records``, ``errors``, ``t_start_gps``, ``t_end_gps`` + details."""
    path = Path(path)
    fmt = detect(path)
    summary = {"file": str(path), "bytes": path.stat().st_size, "format": fmt}
    summary.update(_INSPECTORS[fmt](path))
    return summary


def _pcap(path) -> dict:
    cap = LidarCapture(path)
    n_data = n_pos = n_other = 0
    modes, products = np.zeros(256, np.int64), np.zeros(256, np.int64)
    toh_first = toh_last = None
    host_first = host_last = None
    toh_steps = []
    backwards = 0
    nov_payload = []
    for chunk in cap.chunks():
        n_data += len(chunk.data)
        n_pos += len(chunk.position)
        if len(chunk.data):
            hdr = vlp16.packet_header(cap.buf, chunk.data.payload_offset)
            modes += np.bincount(hdr["return_mode"], minlength=256)
            products += np.bincount(hdr["product_id"], minlength=256)
            toh = hdr["toh_us"].astype(np.int64)
            if toh_last is not None:
                toh = np.concatenate([[toh_last], toh])
            d = np.diff(toh)
            d = np.where(d < -1_800_000_000, d + 3_600_000_000, d)  # hour wrap
            toh_steps.append(d)
            backwards += int((d < 0).sum())
            toh_first = toh_first if toh_first is not None else int(hdr["toh_us"][0])
            toh_last = int(hdr["toh_us"][-1])
            host_first = host_first if host_first is not None else int(chunk.data.ts_ns[0])
            host_last = int(chunk.data.ts_ns[-1])
    n_other = int(cap.skipped.counts.get("other_packet", 0))
    result: dict = {"data_packets": n_data, "position_packets": n_pos, "other_packets": n_other}
    ref = cap.time_reference()
    pos = ref.position
    if n_data:
        steps = np.concatenate(toh_steps) if toh_steps else np.zeros(0)
        period = float(np.median(steps)) if len(steps) else None
        pid = int(products.argmax())
        table = vlp16.model_for(pid, period) if pid in (0x21, 0x22, 0x24) else None
        result.update({
            "return_mode": {vlp16.RETURN_MODE_NAMES.get(m, f"0x{m:02X}"): int(c) for m, c in enumerate(modes) if c},
            "product_id": {f"0x{p:02X}": int(c) for p, c in enumerate(products) if c},
            "model": table.name if table else "unknown",
            "packet_period_us": period,
            "packet_gaps": int((steps > 1.5 * period).sum()) if period else 0,
            "max_packet_gap_s": float(steps.max() * 1e-6) if len(steps) else None,
            "lidar_clock_backwards": backwards,
        })
    n_pos_all = len(pos["pps"])
    locked = pos["pps"] == vlp16.PPS_LOCKED
    rmc_valid = pos["rmc_valid"].astype(bool)
    result.update({
        "pps_locked_fraction": float(locked.mean()) if n_pos_all else 0.0,
        "gprmc_valid_fraction": float(rmc_valid.mean()) if n_pos_all else 0.0,
        "valid_position_fraction": float((locked & rmc_valid).mean()) if n_pos_all else 0.0,
        "pps_status": {vlp16.PPS_NAMES.get(int(p), str(p)): int(c) for p, c in
                       zip(*np.unique(pos["pps"], return_counts=True))} if n_pos_all else {},
    })
    if n_data and ref.dated:
        ref_first = ref.ref_unix_for(np.array([host_first]))
        ref_last = ref.ref_unix_for(np.array([host_last]))
        t0 = float(timebase.toh_to_gps(toh_first * 1e-6, ref_first)[0])
        t1 = float(timebase.toh_to_gps(toh_last * 1e-6, ref_last)[0])
        result.update({"time_source": "gprmc", "t_start_gps": t0, "t_end_gps": t1})
    elif host_first is not None:
        result.update({"time_source": "host_clock",
                       "t_start_gps": float(timebase.utc_to_gps(host_first / 1e9)),
                       "t_end_gps": float(timebase.utc_to_gps(host_last / 1e9))})
    else:
        result.update({"time_source": None, "t_start_gps": None, "t_end_gps": None})
    if result.get("t_start_gps") is not None:
        result["duration_s"] = result["t_end_gps"] - result["t_start_gps"]
        if n_data > 1 and result["duration_s"] > 0:
            result["data_packet_rate_hz"] = (n_data - 1) / result["duration_s"]
    if n_data == 0:
        # not a lidar capture: look for NovAtel frames carried in the payloads
        nov_payload = _payload_stream(cap)
        nov = novatel.parse(nov_payload)
        if len(nov.frames["offset"]):
            result["carried"] = {"format": "novatel", **_novatel_summary(nov)}
    skipped = cap.skipped.merge(ref.skipped)
    result["skipped"] = skipped.as_dict()
    result["records"] = n_data + n_pos + n_other
    result["errors"] = int(sum(v for k, v in cap.skipped.counts.items() if k != "other_packet"))
    return result


def _payload_stream(cap: LidarCapture) -> bytes:
    from aeromap.formats import pcap

    parts = []
    state, pos = pcap.open_capture(cap.buf)
    packets, _ = pcap.scan(cap.buf, state, pos)
    for o, n in zip(packets.payload_offset, packets.payload_len):
        if o >= 0 and n > 0:
            parts.append(cap.buf[o:o + n].tobytes())
    return b"".join(parts)


def _mip(path) -> dict:
    data = mip.parse(map_file(path))
    sets = {}
    t_all = []
    for name, cols in data.tables.items():
        t = next((cols[k] for k in ("t_gps", "t_ref", "t_ticks") if k in cols), None)
        entry = {"packets": len(cols["packet_offset"])}
        fields = [k[4:] for k in cols if k.startswith("has_")]
        entry["fields"] = {f: int(cols[f"has_{f}"].sum()) for f in fields}
        if t is not None:
            key = next(k for k in ("t_gps", "t_ref", "t_ticks") if k in cols)
            entry["time_base"] = key
            entry.update({k: v for k, v in time_stats(t).items() if k not in ("t_start_gps", "t_end_gps")})
            if key == "t_gps":
                t_all.append(t)
        if name == "filter" and "filter_state" in cols:
            states, counts = np.unique(cols["filter_state"][cols["has_status"]], return_counts=True)
            entry["filter_state"] = {mip.FILTER_STATES.get(int(s), str(s)): int(c) for s, c in zip(states, counts)}
        sets[name] = entry
    replies = {}
    for r in data.replies:
        key = f"0x{r.desc_set:02X}/0x{r.command:02X} {r.code_name}"
        replies[key] = replies.get(key, 0) + 1
    unknown = {f"0x{s:02X}/0x{d:02X}": c for (s, d), c in data.field_counts.items()
               if d >= 0 and mip.field_spec(s, d) is None}
    stats = time_stats(np.concatenate(t_all)) if t_all else time_stats([])
    return {"records": int(len(data.packet_offset)), "errors": data.skipped.total,
            "t_start_gps": stats["t_start_gps"], "t_end_gps": stats["t_end_gps"],
            "data_sets": sets, "replies": replies, "unknown_fields": unknown, "skipped": data.skipped.as_dict()}


def _novatel_summary(data: novatel.NovatelData) -> dict:
    ids, counts = np.unique(data.frames["msg_id"], return_counts=True)
    messages = {novatel.MESSAGE_NAMES.get(int(i), f"id_{int(i)}"): int(c) for i, c in zip(ids, counts)}
    stats = time_stats(data.frames["t_gps"])
    out = {"records": int(len(data.frames["offset"])), "errors": data.skipped.total,
           "t_start_gps": stats["t_start_gps"], "t_end_gps": stats["t_end_gps"], "messages": messages,
           "ascii_frames": int(data.frames["ascii"].sum()), "skipped": data.skipped.as_dict()}
    bp = data.logs.get("bestpos")
    if bp is not None and len(bp["t_gps"]):
        types, c = np.unique(bp["pos_type"], return_counts=True)
        out["bestpos"] = {"epochs": int(len(bp["t_gps"])), **{k: v for k, v in time_stats(bp["t_gps"]).items()
                                                               if k in ("rate_hz", "gaps", "max_gap_s")},
                          "position_types": {novatel.POSITION_TYPE.get(int(t), str(t)): int(n) for t, n in zip(types, c)},
                          "median_sd_h_m": float(np.median(np.hypot(bp["sd_lat"], bp["sd_lon"])))}
    return out


def _novatel(path) -> dict:
    return _novatel_summary(novatel.parse(map_file(path)))


def _rtklib(path) -> dict:
    with in_file(path):
        pos = rtklib_pos.parse(Path(path).read_bytes())
    c = pos.columns
    stats = time_stats(c["t_gps"])
    q, counts = np.unique(c["q"], return_counts=True)
    return {"records": int(len(c["t_gps"])), "errors": pos.skipped.total,
            "t_start_gps": stats["t_start_gps"], "t_end_gps": stats["t_end_gps"],
            "layout": pos.layout, "time_scale": pos.time_scale, "time_format": pos.time_format,
            "velocity": "vn" in c, "rate_hz": stats["rate_hz"], "gaps": stats["gaps"], "max_gap_s": stats["max_gap_s"],
            "quality": {rtklib_pos.Q_NAMES.get(int(k), str(k)): int(n) for k, n in zip(q, counts)},
            "quality_switches": int((np.diff(c["q"]) != 0).sum()), "skipped": pos.skipped.as_dict()}


def _nmea(path) -> dict:
    gga, rmc, skipped = nmea.parse_log(Path(path).read_bytes())
    t = np.concatenate([gga["t_gps"], rmc["t_gps"]])
    stats = time_stats(t)
    q, counts = np.unique(gga["quality"], return_counts=True)
    return {"records": int(len(gga["t_gps"]) + len(rmc["t_gps"])),
            "errors": int(sum(v for k, v in skipped.counts.items() if not k.startswith("unsupported"))),
            "t_start_gps": stats["t_start_gps"], "t_end_gps": stats["t_end_gps"],
            "gga": int(len(gga["t_gps"])), "rmc": int(len(rmc["t_gps"])), "rmc_valid": int(rmc["valid"].sum()),
            "gga_quality": {nmea.GGA_QUALITY.get(int(k), str(k)): int(n) for k, n in zip(q, counts)},
            "skipped": skipped.as_dict()}


_INSPECTORS = {"pcap": _pcap, "mip": _mip, "novatel": _novatel, "rtklib_pos": _rtklib, "nmea": _nmea}

"""``aeromap inspect``: what a raw file holds, per format, as one JSON-ready dict."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aeromap import intervals, timebase
from aeromap.errors import Vlp16Error, in_file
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
    dt, gaps, step = intervals.gap_steps(t)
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
        try:
            table = cap.detect_model()
        except Vlp16Error as e:
            table, result["model_note"] = None, e.expected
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
    if n_data == 0 and n_pos == 0:
        carried = _carried_novatel(cap)
        if carried is not None:  # a receiver's port captured: report the NovAtel stream first
            return carried
    if n_data == 0 and ref.dated:  # position packets only: their GPRMC dates them
        dated = np.isfinite(pos["rmc_unix"]) & pos["rmc"].astype(bool)
        t = timebase.toh_to_gps(pos["t_toh"][dated], pos["rmc_unix"][dated])
        result.update({"time_source": "gprmc", "t_start_gps": float(t.min()), "t_end_gps": float(t.max()),
                       "duration_s": float(t.max() - t.min())})
    skipped = cap.skipped.merge(ref.skipped)
    result["skipped"] = skipped.as_dict()
    result["records"] = n_data + n_pos + n_other
    result["errors"] = int(sum(v for k, v in cap.skipped.counts.items() if k != "other_packet"))
    return result


def _carried_novatel(cap: LidarCapture) -> dict | None:
    """A capture of a NovAtel receiver's TCP/UDP port: the NovAtel summary of its busiest flow,
    then the container (capture flavour, packets, flows). None when no flow carries NovAtel."""
    from aeromap.formats import pcap

    packets, state = pcap.read_all(cap.buf)
    flows = pcap.flow_streams(cap.buf, packets)
    parsed = [(key, novatel.parse(stream)) for key, stream in flows]
    parsed = [(key, data) for key, data in parsed if len(data.frames["offset"])]
    if not parsed:
        return None
    key, data = max(parsed, key=lambda kv: len(kv[1].frames["offset"]))
    proto = {pcap.PROTO_TCP: "tcp", pcap.PROTO_UDP: "udp"}
    out = {"format": "novatel", **_novatel_summary(data)}
    out["container"] = {"format": state.flavour, "packets": int(len(packets)),
                        "novatel_flow": {"transport": proto.get(key[0], str(key[0])), "src_port": key[1],
                                         "dst_port": key[2]},
                        "flows": [{"transport": proto.get(k[0], str(k[0])), "src_port": k[1], "dst_port": k[2],
                                   "novatel_frames": int(len(d.frames["offset"]))} for k, d in parsed]}
    return out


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
    iv = data.logs.get("inspvax")
    if iv is not None and len(iv["t_gps"]):
        states, c = np.unique(iv["ins_status"], return_counts=True)
        types, k = np.unique(iv["pos_type"], return_counts=True)
        out["inspvax"] = {"epochs": int(len(iv["t_gps"])),
                          **{key: v for key, v in time_stats(iv["t_gps"]).items() if key in ("rate_hz", "gaps")},
                          "ins_status": {novatel.INS_STATUS.get(int(t), str(t)): int(n) for t, n in zip(states, c)},
                          "position_types": {novatel.POSITION_TYPE.get(int(t), str(t)): int(n) for t, n in zip(types, k)},
                          "median_sd_azimuth_deg": float(np.median(iv["sd_azimuth_deg"]))}
    for name in ("corrimudata", "inscov"):
        log = data.logs.get(name)
        if log is not None and len(log["t_gps"]):
            out[name] = {"records": int(len(log["t_gps"])), "rate_hz": time_stats(log["t_gps"])["rate_hz"]}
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
            "layout": pos.layout, "layout_from": pos.layout_from, "time_scale": pos.time_scale,
            "time_format": pos.time_format, "angles": ("d m s" if pos.dms else "degrees") if pos.layout == "llh" else None, "separator": pos.separator,
            "height": pos.height, "datum": pos.datum, "ref_pos": list(pos.ref_pos) if pos.ref_pos else None,
            "ref_pos_kind": pos.ref_pos_kind, "velocity": pos.velocity, "rate_hz": stats["rate_hz"], "gaps": stats["gaps"], "max_gap_s": stats["max_gap_s"],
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


def _parquet(path) -> dict:
    """A table product: its rows, file metadata and each column's type, unit and frame."""
    import pyarrow.parquet as pq

    from aeromap.pipeline.tables import read_table_metadata

    m = read_table_metadata(path)
    stats = time_stats(pq.read_table(path, columns=["t_gps"]).column(0).to_numpy()) if "t_gps" in m["types"] \
        else time_stats([])
    return {"records": m["rows"], "errors": 0, "t_start_gps": stats["t_start_gps"], "t_end_gps": stats["t_end_gps"],
            "product": m["file"].get("product"), "metadata": m["file"],
            "columns": {name: {"type": kind, **m["fields"].get(name, {})} for name, kind in m["types"].items()}}


def _las(path) -> dict:
    """A LAS/LAZ cloud: header, CRS (horizontal and vertical), time encoding and span, returns."""
    import laspy

    from aeromap.errors import LasError

    try:
        with laspy.open(path) as f:
            h = f.header
            lo, hi = np.inf, -np.inf
            for chunk in f.chunk_iterator(2_000_000):
                t = np.asarray(chunk.gps_time)
                if len(t):
                    lo, hi = min(lo, float(t.min())), max(hi, float(t.max()))
    except (laspy.errors.LaspyException, OSError, ValueError) as e:
        raise LasError("a LAS/LAZ point cloud", found=str(e), path=str(path)) from None
    crs = h.parse_crs()
    standard = h.global_encoding.gps_time_type == laspy.header.GpsTimeType.STANDARD
    subs = crs.sub_crs_list if crs is not None and crs.is_compound else []
    vertical = subs[1].name if subs else ("ellipsoidal height" if crs is not None and len(crs.axis_info) == 3
                                          and crs.axis_info[2].name == "Ellipsoidal height" else None)
    return {"records": int(h.point_count), "errors": 0,
            "t_start_gps": lo + 1e9 if standard and np.isfinite(lo) else None,
            "t_end_gps": hi + 1e9 if standard and np.isfinite(hi) else None,
            "las_version": str(h.version), "point_format": h.point_format.id, "compressed": h.are_points_compressed,
            "crs": crs.name if crs is not None else None, "crs_type": crs.type_name if crs is not None else None,
            "vertical": vertical, "wkt_flag": bool(h.global_encoding.wkt),
            "gps_time": "adjusted standard GPS time" if standard else "GPS week time",
            "generating_software": h.generating_software, "system_identifier": h.system_identifier,
            "guid": str(h.uuid), "scales": h.scales.tolist(), "offsets": h.offsets.tolist(),
            "bounds_min": h.mins.tolist(), "bounds_max": h.maxs.tolist(),
            "points_by_return": [int(n) for n in h.number_of_points_by_return if n],
            "extra_bytes": {d.name: d.description for d in h.point_format.extra_dimensions}}


def _autopilot(kind: str):
    def run(path) -> dict:
        from aeromap.pipeline.autopilot import inspect as autopilot

        return autopilot.inspect_ulog(path) if kind == "ulog" else autopilot.inspect_dataflash(path)
    return run


_INSPECTORS = {"pcap": _pcap, "mip": _mip, "novatel": _novatel, "rtklib_pos": _rtklib, "nmea": _nmea,
               "ulog": _autopilot("ulog"), "dataflash": _autopilot("dataflash"), "parquet": _parquet, "las": _las}

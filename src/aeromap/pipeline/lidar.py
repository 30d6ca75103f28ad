"""Velodyne captures: stream a pcap in chunks, decode returns, date them, write tables."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from aeromap import timebase
from aeromap.errors import ConfigError, PcapError, Vlp16Error
from aeromap.formats import pcap, vlp16
from aeromap.formats.skips import SkipCounts
from aeromap.pipeline.files import MappedFile
from aeromap.pipeline.scratch import Scratch

DEFAULT_CHUNK_PACKETS = 5000  # ~6 MB of capture, ~1.9 M returns (~90 MB of columns) at most


@dataclass
class LidarChunk:
    """One chunk of a capture: its data and position packets (offsets into ``buf``)."""

    data: pcap.Packets
    position: pcap.Packets
    end: int  # capture byte position after the chunk


@dataclass
class TimeReference:
    """UTC dating of the lidar clock from the position packets' RMC sentences.

    ``ts_ns`` (capture time) and ``rmc_unix`` of every position packet whose
    RMC carries a date and time, plus PPS/validity columns for every position packet.
    """

    ts_ns: np.ndarray
    rmc_unix: np.ndarray
    position: dict
    position_ts_ns: np.ndarray
    skipped: SkipCounts = field(default_factory=SkipCounts)

    @property
    def dated(self) -> bool:
        return len(self.ts_ns) > 0

    def ref_unix_for(self, ts_ns: np.ndarray) -> np.ndarray:
        """The RMC UTC time nearest in capture time to each of ``ts_ns``."""
        i = np.searchsorted(self.ts_ns, ts_ns)
        lo = np.clip(i - 1, 0, len(self.ts_ns) - 1)
        hi = np.clip(i, 0, len(self.ts_ns) - 1)
        pick = np.where(np.abs(self.ts_ns[hi] - ts_ns) < np.abs(self.ts_ns[lo] - ts_ns), hi, lo)
        return self.rmc_unix[pick]


class LidarCapture:
    """A Velodyne pcap opened for streaming (memory-mapped; nothing loaded whole)."""

    def __init__(self, path, *, data_port: int = vlp16.DATA_PORT, position_port: int = vlp16.POSITION_PORT):
        self.path = Path(path)
        self._file = MappedFile(self.path)
        self.buf = self._file.buf
        try:
            self.state, self.first = pcap.open_capture(self.buf)
        except PcapError as e:
            raise e.with_path(str(self.path)) from None
        self.data_port = data_port
        self.position_port = position_port
        self.skipped = SkipCounts()

    @property
    def size(self) -> int:
        return len(self.buf)

    def chunks(self, max_packets: int = DEFAULT_CHUNK_PACKETS) -> Iterator[LidarChunk]:
        """Successive chunks of at most ``max_packets`` captured packets."""
        state, pos = pcap.open_capture(self.buf)
        self.skipped = SkipCounts()
        while pos < len(self.buf):
            packets, pos = pcap.scan(self.buf, state, pos, max_packets)
            self.skipped.merge(packets.skipped)
            udp = packets.proto == pcap.PROTO_UDP
            is_data = udp & (packets.dst_port == self.data_port) & (packets.payload_len == vlp16.DATA_PACKET_SIZE)
            is_pos = udp & (packets.dst_port == self.position_port) & (packets.payload_len == vlp16.POSITION_PACKET_SIZE)
            unreadable = ~np.isin(packets.linktype, pcap.LINKTYPES_DECODED)  # counted as errors, not as other traffic
            self.skipped.add("unsupported_link_type", int(unreadable.sum()))
            self.skipped.add("other_packet", int((~is_data & ~is_pos & ~unreadable).sum()))
            yield LidarChunk(packets.select(is_data), packets.select(is_pos), pos)
            self._file.release(int(packets.offset[0]) if len(packets) else pos)
            if len(packets) == 0:
                break

    def time_reference(self, max_packets: int = DEFAULT_CHUNK_PACKETS) -> TimeReference:
        """Read every position packet (small) to date the lidar clock."""
        cols, ts, skipped = [], [], SkipCounts()
        for chunk in self.chunks(max_packets):
            if len(chunk.position):
                c, sk = vlp16.decode_position(self.buf, chunk.position.payload_offset)
                c.pop("sentence")  # 128 B a packet: not needed for dating
                cols.append(c)
                ts.append(chunk.position.ts_ns)
                skipped.merge(sk)
        if cols:
            position = {k: np.concatenate([c[k] for c in cols]) for k in cols[0]}
            ts_all = np.concatenate(ts)
        else:
            position = {k: np.zeros(0) for k in ("t_toh", "pps", "nmea_ok", "rmc", "rmc_valid", "rmc_unix")}
            ts_all = np.zeros(0, np.int64)
        dated = np.isfinite(position["rmc_unix"]) & position["rmc"].astype(bool)
        order = np.argsort(ts_all[dated], kind="stable")
        return TimeReference(ts_all[dated][order], position["rmc_unix"][dated][order], position, ts_all, skipped)

    def detect_model(self) -> vlp16.LaserTable:
        """The laser table for this capture, from its first data packets."""
        for chunk in self.chunks(4000):
            if len(chunk.data):
                hdr = vlp16.packet_header(self.buf, chunk.data.payload_offset[:200])
                period = float(np.median(np.diff(hdr["toh_us"].astype(np.int64)))) if len(hdr["toh_us"]) > 1 else None
                step = vlp16.block_step_deg(self.buf, int(chunk.data.payload_offset[0]))
                try:
                    return vlp16.model_for(int(np.bincount(hdr["product_id"]).argmax()), period, step)
                except Vlp16Error as e:
                    raise e.with_path(str(self.path)) from None
        raise Vlp16Error("Velodyne data packets (1206-byte UDP payloads to port "
                         f"{self.data_port})", found="none", path=str(self.path))


def resolve_model(capture: LidarCapture, model: str) -> vlp16.LaserTable:
    if model == "auto":
        return capture.detect_model()
    if model not in vlp16.MODELS:
        raise ConfigError(f"lidar model must be auto or one of {', '.join(vlp16.MODELS)}, got {model!r}")
    return vlp16.MODELS[model]


TIME_SOURCES = {"nmea": "gprmc", "host": "capture clock", "none": "undated: lidar time past the hour"}


@dataclass
class DecodeSummary:
    packets: int = 0
    returns: int = 0
    time_column: str = "t_toh"
    model: str = ""
    skipped: SkipCounts = field(default_factory=SkipCounts)
    time_source: str = TIME_SOURCES["none"]


OUTPUT_COLUMNS = ("x", "y", "z", "distance", "azimuth", "elevation", "intensity", "laser_id", "ring", "return_type",
                  "return_number", "number_of_returns")


def decode_capture(capture: LidarCapture, *, model: str = "auto", time_ref: str = "auto",
                   min_range: float = 0.0, max_range: float = 1e9, keep_zero: bool = False,
                   chunk_packets: int = DEFAULT_CHUNK_PACKETS, with_packet: bool = False,
                   progress: Callable[[int], None] | None = None, ref: TimeReference | None = None,
                   scratch: Scratch | None = None, select_packets: np.ndarray | None = None
                   ) -> Iterator[tuple[dict, DecodeSummary]]:
    """Decode a capture chunk by chunk, yielding output tables (sensor frame).

    ``time_ref``: ``auto`` (the RMC sentences of the position packets when present,
    else seconds past the hour), ``nmea`` (required), ``host`` (the capture clock
    taken as UTC) or ``none``. The time column is ``t_gps`` when dated, else ``t_toh``.
    ``with_packet`` adds ``packet``: the index of each return's data packet in the capture.
    ``select_packets`` (bool per data packet, capture order) decodes only those packets.
    ``ref``: the capture's time reference when already read (saves a pass over the capture).
    ``scratch``: decode into its arrays (a chunk's columns are then valid until the next is asked for).
    """
    table = resolve_model(capture, model)
    if time_ref not in ("auto", "nmea", "host", "none"):
        raise ConfigError(f"time reference must be auto, nmea, host or none, got {time_ref!r}")
    if time_ref not in ("auto", "nmea"):
        ref = None
    elif ref is None:
        ref = capture.time_reference(chunk_packets)
    if time_ref == "nmea" and not ref.dated:
        raise Vlp16Error("position packets with a dated GPRMC sentence", found="none", path=str(capture.path))
    dated = time_ref == "host" or (ref is not None and ref.dated)
    summary = DecodeSummary(time_column="t_gps" if dated else "t_toh", model=table.name,
                            time_source=TIME_SOURCES["host" if time_ref == "host" else "nmea" if dated else "none"])
    if ref is not None:
        summary.skipped.merge(ref.skipped)
    alloc = scratch.empty if scratch is not None else (lambda name, n, dtype: np.empty(n, dtype))
    for chunk in capture.chunks(chunk_packets):
        first_packet = summary.packets
        summary.packets += len(chunk.data)
        chosen = None if select_packets is None else np.flatnonzero(select_packets[first_packet:summary.packets])
        offsets = chunk.data.payload_offset if chosen is None else chunk.data.payload_offset[chosen]
        cols, sk = vlp16.decode_data(capture.buf, offsets, table, min_range=min_range, max_range=max_range,
                                     keep_zero=keep_zero, alloc=alloc)
        if chosen is not None:
            cols["packet"] = chosen[cols["packet"]]
        summary.skipped.merge(sk)
        summary.returns += len(cols["x"])
        out = {}
        if dated:
            ts = chunk.data.ts_ns
            ref_unix = ts / 1e9 if time_ref == "host" else ref.ref_unix_for(ts)  # per packet, then per return
            out["t_gps"] = timebase.toh_to_gps_by_packet(cols["t_toh"], cols["packet"], ref_unix,
                                                         out=alloc("t_gps", len(cols["t_toh"]), np.float64))
        else:
            out["t_toh"] = cols["t_toh"]
        for k in OUTPUT_COLUMNS:
            out[k] = cols[k]
        if with_packet:
            out["packet"] = np.add(cols["packet"], first_packet, out=alloc("packet_in_capture", len(cols["packet"]),
                                                                              np.int64))
        if progress is not None:
            progress(chunk.end)
        yield out, summary
    summary.skipped.merge(capture.skipped)


_SENSOR = "sensor frame: x at azimuth 0, y left, z up (spin axis)"
RETURN_FIELDS = {
    "t_toh": {"unit": "s", "frame": "lidar clock: time past the UTC hour", "description": "firing time"},
    **{k: {"unit": "m", "frame": _SENSOR} for k in ("x", "y", "z")},
    "distance": {"unit": "m", "description": "range along the beam"},
    "azimuth": {"unit": "rad", "frame": _SENSOR, "description": "clockwise about z from x"},
    "elevation": {"unit": "rad", "frame": _SENSOR, "description": "beam angle above the x-y plane"},
    "intensity": {"unit": "1", "description": "calibrated reflectivity 0-255"},
    "laser_id": {"description": "laser in firing order"},
    "ring": {"description": "laser by elevation, 0 = lowest"},
    "return_type": {"values": {str(vlp16.RETURN_STRONGEST): "strongest", str(vlp16.RETURN_LAST): "last",
                               str(vlp16.RETURN_BOTH): "both (dual mode, equal echoes)"}},
    "return_number": {"description": "echo of its pulse, LAS convention (0 = no echo)"},
    "number_of_returns": {"description": "echoes of its pulse, LAS convention"},
}


def write_decoded(capture: LidarCapture, out_path, *, las_version: str = "1.4", wkt: str = "WKT1",
                  **options) -> DecodeSummary:
    """Decode a capture into ``out_path`` (.parquet, .csv, .las or .laz), atomically; Parquet
    files describe their columns and how the times were dated (see :mod:`aeromap.pipeline.tables`)."""
    from aeromap.pipeline.tables import TableWriter, table_kind

    kind = table_kind(out_path)
    if kind in ("las", "laz"):
        return _write_las(capture, out_path, kind == "laz", las_version=las_version, wkt=wkt, **options)
    summary = DecodeSummary()
    with TableWriter(out_path, kind, fields=RETURN_FIELDS) as writer:
        for cols, summary in decode_capture(capture, **options):
            if writer.rows == 0:
                writer.metadata.update(product="lidar returns", capture=str(capture.path), model=summary.model,
                                       time_source=summary.time_source,
                                       **({} if summary.time_column == "t_gps" else
                                          {"time_scale": "lidar clock: s past the UTC hour (t_toh)"}),
                                       configuration={k: v for k, v in options.items() if k != "progress"})
            writer.write(cols)
    return summary


def las_time_ref(capture: LidarCapture, time_ref: str) -> str:
    """How a LAS file's GPS time is dated: ``auto`` takes the GPRMC of the position packets,
    else the capture clock (LAS has no "time past the hour"); ``none`` cannot fill it."""
    if time_ref == "none":
        raise ConfigError("--time-ref none: LAS points carry GPS time; use auto, nmea or host")
    if time_ref == "auto":
        return "nmea" if capture.time_reference().dated else "host"
    return time_ref


def _write_las(capture: LidarCapture, out_path, compress: bool, **options) -> DecodeSummary:
    """Returns in the sensor frame as LAS/LAZ: adjusted standard GPS time (dated by GPRMC or,
    without it, by the capture clock), a local engineering CRS naming the frame."""
    from aeromap.pipeline.files import atomic_path
    from aeromap.pipeline.las_writer import SENSOR_AXES, CloudWriter, local_target, sensor_frame_records

    las_version, wkt = options.pop("las_version", "1.4"), options.pop("wkt", "WKT1")
    options["time_ref"] = las_time_ref(capture, options.get("time_ref", "auto"))
    summary = DecodeSummary()
    with atomic_path(out_path) as tmp:
        writer = None
        try:
            for cols, summary in decode_capture(capture, **options):
                if writer is None:
                    target = local_target(f"{summary.model} sensor frame", SENSOR_AXES, wkt=wkt,
                                          las_version=las_version)
                    writer = CloudWriter(tmp, compress, target, system_identifier=f"{summary.model} capture")
                xyz, columns = sensor_frame_records(cols)
                writer.write(xyz, **columns)
        finally:
            if writer is not None:
                writer.close()
        if writer is None:
            raise Vlp16Error("Velodyne data packets", found="none", path=str(capture.path))
    return summary


@dataclass
class ValidityResult:
    """Per data packet (capture order): ``valid``; the drop counts by reason; valid intervals and the
    span of the data packets' device times (GPS s)."""

    valid: np.ndarray
    dropped: dict
    intervals: np.ndarray
    max_buffered: int
    t_span: tuple = (np.nan, np.nan)


def _data_packet_gps(capture: LidarCapture, chunk: LidarChunk, ref: TimeReference) -> np.ndarray:
    """GPS time (s) of the first firing of each data packet of ``chunk``: its header's time past the
    hour, dated by the RMC sentence nearest in capture time."""
    toh = vlp16.packet_header(capture.buf, chunk.data.payload_offset)["toh_us"] * 1e-6
    return timebase.toh_to_gps(toh, ref.ref_unix_for(chunk.data.ts_ns))


def data_packet_times(capture: LidarCapture, ref: TimeReference,
                      chunk_packets: int = DEFAULT_CHUNK_PACKETS) -> np.ndarray:
    """GPS time (s) of every data packet's first firing, capture order (headers only: no returns decoded)."""
    times = [_data_packet_gps(capture, chunk, ref) for chunk in capture.chunks(chunk_packets)]
    return np.concatenate(times) if times else np.zeros(0)


def capture_validity(capture: LidarCapture, t_u: float = 0.05, chunk_packets: int = DEFAULT_CHUNK_PACKETS,
                     ref: TimeReference | None = None) -> ValidityResult:
    """Thesis 3.2.3 over a whole capture, streamed: see :mod:`aeromap.cloud.validity`.
    ``ref``: the capture's time reference when already read."""
    from aeromap.cloud.validity import ValidityFilter

    ref = capture.time_reference(chunk_packets) if ref is None else ref
    if not ref.dated:
        return ValidityResult(np.zeros(0, bool), {"undated": 1}, np.zeros((0, 2)), 0)
    f = ValidityFilter(t_u=t_u)
    ids_all, valid_all = [], []
    n_data = 0
    t_lo, t_hi = np.inf, -np.inf
    for chunk in capture.chunks(chunk_packets):
        t_data = _data_packet_gps(capture, chunk, ref)
        if len(t_data):
            t_lo, t_hi = min(t_lo, float(t_data.min())), max(t_hi, float(t_data.max()))
        pos, _ = vlp16.decode_position(capture.buf, chunk.position.payload_offset)
        t_pos = timebase.toh_to_gps(pos["t_toh"], ref.ref_unix_for(chunk.position.ts_ns))
        ok = (pos["pps"] == vlp16.PPS_LOCKED) & pos["rmc_valid"].astype(bool)
        # restore arrival order inside the chunk
        ts = np.concatenate([chunk.data.ts_ns, chunk.position.ts_ns])
        order = np.argsort(ts, kind="stable")
        nd = len(t_data)
        t = np.concatenate([t_data, t_pos])[order]
        is_pos = np.concatenate([np.zeros(nd, bool), np.ones(len(t_pos), bool)])[order]
        pos_ok = np.concatenate([np.zeros(nd, bool), ok])[order]
        ids = np.concatenate([n_data + np.arange(nd), np.full(len(t_pos), -1)])[order]
        i, v = f.push(t, is_pos, pos_ok, ids)
        ids_all.append(i)
        valid_all.append(v)
        n_data += nd
    i, v = f.finish()
    ids_all.append(i)
    valid_all.append(v)
    valid = np.zeros(n_data, bool)
    valid[np.concatenate(ids_all)] = np.concatenate(valid_all)
    span = (t_lo, t_hi) if n_data else (np.nan, np.nan)
    return ValidityResult(valid, dict(f.dropped), f.valid_intervals, f.max_pending, span)

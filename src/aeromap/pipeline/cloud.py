"""``aeromap cloud``: georeferenced point clouds from a flight folder (or a bare pcap), as LAS/LAZ.

Streams the capture in chunks: decode, time validity (thesis 3.2.3), georeference each
return at its firing time along a trajectory, project to the output CRS (horizontal +
vertical: ellipsoidal heights or a geoid through PROJ's grids), write LAS 1.4 point format 6
(or 1.2 point format 3; see :mod:`aeromap.pipeline.las_writer`: CRS as WKT1/WKT2 or GeoTIFF
keys, scales from the CRS's units, adjusted standard GPS time, the pulse's return number and
count, the LAS scan angle, point source id = flight line (0 outside the flight lines), ring
and laser id as extra bytes) atomically, plus a JSON summary beside it. Writing a chunk
(LAZ: compressed on both cores by lazrs) overlaps the decoding and georeferencing of the next.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numba as nb
import numpy as np

from aeromap import frames
from aeromap.cloud.georef import PoseTrack, georeference_along
from aeromap.cloud.lines import flight_lines
from aeromap.cloud.selection import RETURN_FILTERS, select_returns, wanted_returns
from aeromap.errors import ConfigError
from aeromap.formats import las, vlp16
from aeromap.pipeline import products
from aeromap.pipeline.config import ProcessingConfig, load_config
from aeromap.pipeline.files import atomic_path
from aeromap.pipeline.flight import Flight
from aeromap.pipeline.las_writer import (NED_AXES, SENSOR_AXES, CloudWriter, bounds, crs_target, local_target,
                                         return_columns, sensor_frame_records)
from aeromap.pipeline.lidar import DEFAULT_CHUNK_PACKETS, LidarCapture, decode_capture
from aeromap.pipeline.scratch import Scratch
from aeromap.rig import load_flight_toml


def utm_epsg(lat_deg: float, lon_deg: float) -> int:
    """WGS84 / UTM zone of a location (EPSG 326zz north, 327zz south)."""
    zone = int(np.floor((lon_deg + 180.0) / 6.0)) % 60 + 1
    return (32600 if lat_deg >= 0 else 32700) + zone


RETURNS = RETURN_FILTERS


class NedToCrs:
    """NED (m, at the flight origin) -> a 3-D CRS, fast and exact to a fraction of the LAS quantum.

    Per chunk, a cubic polynomial in (n, e, d) is fitted to pyproj's exact transform on a grid
    spanning the chunk's points and checked on other points; if its worst error on any axis
    exceeds ``tolerance`` (CRS units per axis) the exact transform is used for that chunk.
    (Map projections and geoid grids are smooth over a survey site: the fit's error is typically
    microns, and it is 10-20x faster.) The exact transform is PROJ's most accurate one; a
    missing grid raises :class:`aeromap.errors.GeoidError` rather than a ballpark result.
    """

    def __init__(self, crs, origin, tolerance):
        from aeromap.geoid import best_transformer

        self.origin = origin
        self.tolerance = np.broadcast_to(np.asarray(tolerance, np.float64), (3,))
        what = f"the output CRS {crs.name!r} (--crs" + (", --vertical)" if crs.is_compound else ")")
        self._to = best_transformer("EPSG:4979", crs, what)
        self.transformation = {"description": self._to.description,
                               "accuracy_m": self._to.accuracy if self._to.accuracy >= 0 else None}
        self.exact_chunks = self.fitted_chunks = 0
        self.worst_fit_error = 0.0  # in units of the tolerance

    def exact(self, pts: np.ndarray) -> np.ndarray:
        lat, lon, h = frames.ned_to_geodetic(pts, *self.origin)
        x, y, z = self._to.transform(np.degrees(lon), np.degrees(lat), h)
        return np.stack([x, y, z], 1)

    @staticmethod
    def _basis(u: np.ndarray) -> np.ndarray:
        n, e, d = u[:, 0], u[:, 1], u[:, 2]
        one = np.ones_like(n)
        return np.stack([one, n, e, d, n * n, n * e, e * e, n * d, e * d, d * d,
                         n ** 3, n * n * e, n * e * e, e ** 3, n * n * d, e * e * d, n * e * d], 1)

    def __call__(self, pts: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The points (n, 3) in the CRS (into ``out`` if given, when the fit is used)."""
        if len(pts) < 500:
            self.exact_chunks += 1
            return self.exact(pts)
        lo, hi = bounds(pts)
        centre, half = 0.5 * (lo + hi), np.maximum(0.5 * (hi - lo), 1.0)
        g = np.linspace(-1, 1, 6)
        grid = np.stack(np.meshgrid(g, g, np.linspace(-1, 1, 4), indexing="ij"), -1).reshape(-1, 3)
        A = self._basis(grid)
        coef, *_ = np.linalg.lstsq(A, self.exact(centre + grid * half), rcond=None)
        check = pts[np.random.default_rng(len(pts)).choice(len(pts), 64, replace=False)]
        err = (np.abs(self._basis((check - centre) / half) @ coef - self.exact(check)) / self.tolerance).max()
        self.worst_fit_error = max(self.worst_fit_error, float(err))
        if err > 1.0:
            self.exact_chunks += 1
            return self.exact(pts)
        self.fitted_chunks += 1
        out = np.empty_like(pts) if out is None else out
        evaluate_cubic(np.asarray(pts, np.float64), centre, half, np.ascontiguousarray(coef), out)
        return out


@nb.njit(cache=True, parallel=True)
def evaluate_cubic(pts, centre, half, coef, out):
    """out = basis((pts − centre) / half) @ coef, with :meth:`NedToCrs._basis`'s 17 terms summed in
    their order, in one pass."""
    for i in nb.prange(len(pts)):
        n = (pts[i, 0] - centre[0]) / half[0]
        e = (pts[i, 1] - centre[1]) / half[1]
        d = (pts[i, 2] - centre[2]) / half[2]
        nn, ne, ee = n * n, n * e, e * e
        for c in range(3):
            acc = 0.0
            acc += 1.0 * coef[0, c]
            acc += n * coef[1, c]
            acc += e * coef[2, c]
            acc += d * coef[3, c]
            acc += nn * coef[4, c]
            acc += ne * coef[5, c]
            acc += ee * coef[6, c]
            acc += n * d * coef[7, c]
            acc += e * d * coef[8, c]
            acc += d * d * coef[9, c]
            acc += nn * n * coef[10, c]
            acc += nn * e * coef[11, c]
            acc += ne * e * coef[12, c]
            acc += ee * e * coef[13, c]
            acc += nn * d * coef[14, c]
            acc += ee * d * coef[15, c]
            acc += ne * d * coef[16, c]
            out[i, c] = acc


def chunk_packets_for(chunk_seconds: float | None) -> int:
    """Capture packets per chunk for about ``chunk_seconds`` of dual-return VLP-16 data."""
    if chunk_seconds is None:
        return DEFAULT_CHUNK_PACKETS
    if chunk_seconds <= 0:
        raise ConfigError("--chunk-seconds must be positive")
    return max(100, int(chunk_seconds * 1650))


def build_cloud(source, out, *, trajectory="ins", crs: str | None = None, t_u: float = 0.05,
                min_range: float = 0.5, max_range: float = 130.0, returns: str = "all",
                chunk_seconds: float | None = None, pose=None, vertical: str = "ellipsoidal",
                las_version: str = "1.4", wkt: str = "WKT1", progress=None,
                config: ProcessingConfig | None = None, threads: int | None = None,
                preview: Path | None = None, preview_points: int = 200_000, rig=None,
                strip_adjust: bool = False) -> dict:
    """Write the cloud of a flight folder (or of a bare pcap, see :func:`build_sensor_cloud`) to
    ``out`` (.las/.laz) and ``out``.json; returns the summary.

    ``trajectory``: a name for :func:`products.resolve_trajectory` (a filtered trajectory is the
    flight's product for ``config``'s ``[trajectory]`` section, made if needed) or a resolved
    :class:`products.Trajectory`. ``threads`` 1: compress on this thread only (batch workers).
    ``preview``: also write a uniform subsample of at most ``preview_points`` points there
    (:func:`read_preview`). ``crs``: utm (default: the flight's zone), ned (local frame at the
    flight origin), or any CRS pyproj reads (projected or geographic; a compound CRS brings its
    own vertical); ``vertical``: ellipsoidal, EGM2008, EGM96 or EPSG:XXXX (heights above that
    geoid, through PROJ's grid); ``las_version``: 1.4 (point format 6) or 1.2 (point format 3,
    GeoTIFF keys); ``wkt``: WKT1 (LAS 1.4 R15, as PDAL writes) or WKT2. ``rig``: a rig file (or
    :class:`Rig`) whose lidar mounting and time offset replace the flight's (the one ``aeromap
    calibrate`` wrote); ``strip_adjust``: add the per-line strip corrections computed with that rig
    (``products/strip_adjustment.json`` for the flight's own calibrated rig, ``RIG.strip_adjustment.json``
    beside any other: :func:`aeromap.pipeline.calibrate.load_strip_adjustment`)."""
    source, out = Path(source) if not isinstance(source, Flight) else source, Path(out)
    if out.suffix.lower() not in (".las", ".laz"):
        raise ConfigError(f"{out}: the cloud is written as .las or .laz")
    if returns not in RETURNS:
        raise ConfigError(f"--returns {returns!r}: one of {', '.join(RETURNS)} (the VLP-16 has no first return)")
    if isinstance(source, Path) and source.is_file():
        if vertical not in (None, "ellipsoidal") or crs not in (None, "ned"):
            raise ConfigError(f"{source}: a bare capture is written in its sensor (or --pose) frame; --crs and "
                              "--vertical need a flight folder")
        if rig is not None or strip_adjust:
            raise ConfigError(f"{source}: a bare capture has no trajectory; --rig and --strip-adjust need a flight "
                              "folder")
        return build_sensor_cloud(source, out, min_range=min_range, max_range=max_range, returns=returns,
                                  chunk_seconds=chunk_seconds, pose=pose, las_version=las_version, wkt=wkt,
                                  progress=progress)
    if isinstance(source, Path) and not (source / "flight.toml").exists():
        raise ConfigError(f"{source}: neither a flight folder (flight.toml) nor a capture file")
    flight = Flight.open(source)
    rig_file = rig if isinstance(rig, (str, Path)) else None  # its strip adjustment lies beside it
    rig, mounting_from = lidar_rig(flight, rig)
    if crs not in (None, "utm", "ned"):  # checked before a trajectory may be computed
        from pyproj import CRS

        try:
            CRS.from_user_input(crs)
        except Exception as e:  # pyproj's CRSError
            raise ConfigError(f"--crs {crs!r}: {e}") from None
    traj = trajectory if isinstance(trajectory, products.Trajectory) else \
        products.resolve_trajectory(flight, trajectory, config or load_config(flight.path))
    corrections = None
    if strip_adjust:
        from aeromap.pipeline.calibrate import load_strip_adjustment

        corrections = load_strip_adjustment(flight.path, rig, traj, rig_path=rig_file)
    origin = traj.origin
    target = output_target(crs, origin, vertical=vertical, wkt=wkt, las_version=las_version)
    to_crs = NedToCrs(target.crs, origin, 0.2 * target.scales) if target.crs is not None else None
    lines = flight_lines(traj.t_gps, traj.pos_ned)
    change = np.flatnonzero(np.diff(lines.astype(np.int32))) + 1  # line ids by the few times they change
    change_t, line_after = traj.t_gps[change - 1], np.concatenate([lines[:1], lines[change]])
    capture = LidarCapture(flight.raw("lidar.pcap"), data_port=rig.lidar.data_port,
                           position_port=rig.lidar.position_port)
    chunk = chunk_packets_for(chunk_seconds)
    lidar_time = products.lidar_time(flight, t_u)
    validity = lidar_time.validity
    track, span = PoseTrack.from_euler(traj.t_gps, traj.pos_ned, traj.rpy), (traj.t_gps[0], traj.t_gps[-1])
    n_in = n_invalid = n_outside = n_filtered = 0
    R, lever = rig.lidar.mounting.C_sensor_to_body, rig.lidar.mounting.lever_arm_m
    timing = {"decode": 0.0, "georeference": 0.0, "project": 0.0, "write": 0.0}
    sample = PreviewSampler(capture.size, preview_points) if preview is not None else None
    scratch = Scratch()  # the columns of one chunk, reused by the next
    with atomic_path(out) as tmp:
        writer = CloudWriter(tmp, out.suffix.lower() == ".laz", target,
                             system_identifier=f"{rig.name}: {rig.lidar.model}", threads=threads)
        try:
            clock = time.perf_counter()
            for cols, _ in decode_capture(capture, time_ref="nmea", min_range=min_range, max_range=max_range,
                                          with_packet=True, chunk_packets=chunk, progress=progress,
                                          ref=lidar_time.ref, scratch=scratch):
                n_in += len(cols["x"])
                if rig.lidar.time_offset_s:  # onto the trajectory's time scale
                    np.add(cols["t_gps"], rig.lidar.time_offset_s, out=cols["t_gps"])
                sel, dropped = select_returns(cols, validity.valid, span, returns, change_t, line_after,
                                              alloc=scratch.empty)
                n_invalid += dropped["invalid"]
                n_outside += dropped["outside"]
                n_filtered += dropped["filtered"]
                now = time.perf_counter()
                timing["decode"] += now - clock
                pts, scan = georeference_along(track, sel["t_gps"], (sel["x"], sel["y"], sel["z"]), R, lever,
                                               elevation=sel["elevation"], alloc=scratch.empty)
                if corrections is not None:
                    pts += corrections.at(sel["t_gps"])
                clock = time.perf_counter()
                timing["georeference"] += clock - now
                xyz = to_crs(pts, scratch.empty("points_crs", (3, len(pts)), np.float64).T) if to_crs is not None \
                    else pts
                now = time.perf_counter()
                timing["project"] += now - clock
                gps_time = np.subtract(sel["t_gps"], las.ADJUSTED_GPS_OFFSET,
                                       out=scratch.empty("gps_time", len(pts), np.float64))
                writer.write(xyz, gps_time=gps_time, point_source_id=sel["line"], **return_columns(sel, scan))
                if sample is not None:
                    sample.add(xyz=xyz, ned=pts, gps_time=sel["t_gps"], intensity=sel["intensity"], line=sel["line"])
                clock = time.perf_counter()
                timing["write"] += clock - now
        finally:
            writer.close()
        if writer.points == 0:
            raise ConfigError(f"{flight.path}: no valid lidar return inside the trajectory's time span")
    result = {"cloud": str(out), "flight": str(flight.path.resolve()), "trajectory": traj.label,
              "lidar_mounting": {**rig.lidar.mounting.to_dict(), "time_offset_s": rig.lidar.time_offset_s,
                                 "from": mounting_from},
              "strip_adjust": corrections is not None,
              "crs": _crs_label(target), "crs_name": target.name, "vertical": target.vertical,
              "las_version": target.las_version, "point_format": las.POINT_FORMATS[target.las_version],
              "crs_record": wkt if target.wkt else ("GeoTIFF keys" if target.geokeys else None),
              "scales": target.scales.tolist(), "origin_lat_lon_rad_h_m": list(map(float, origin)),
              "points_in": n_in, "points_out": writer.points, "dropped_invalid_time": n_invalid,
              "dropped_outside_trajectory": n_outside, "dropped_by_return_filter": n_filtered,
              "packets_dropped": validity.dropped, "valid_intervals": validity.intervals.tolist(),
              "flight_lines": int(lines.max()) if len(lines) else 0,
              "bounds_min": writer.lo.tolist(), "bounds_max": writer.hi.tolist(),
              "stage_seconds": {k: round(v, 3) for k, v in timing.items()}}
    if to_crs is not None:
        result["projection"] = {"fitted_chunks": to_crs.fitted_chunks, "exact_chunks": to_crs.exact_chunks,
                                "worst_fit_error_of_tolerance": to_crs.worst_fit_error,
                                "tolerance": to_crs.tolerance.tolist(), **to_crs.transformation}
    if sample is not None:
        result["preview_points"] = sample.save(preview, crs=result["crs"], origin=origin)
    _write_summary(out, result)
    return result


def lidar_rig(flight: Flight, rig=None):
    """(the flight's rig with the lidar of ``rig`` (a rig file or :class:`Rig`) when given, where that
    lidar came from)."""
    if rig is None:
        return flight.rig, "flight.toml"
    other, where = (load_flight_toml(rig)[0], str(rig)) if isinstance(rig, (str, Path)) else (rig, "the rig given")
    return replace(flight.rig, lidar=other.lidar), where


def output_target(crs: str | None, origin, *, vertical: str, wkt: str, las_version: str):
    """The :class:`~aeromap.pipeline.las_writer.LasTarget` of ``--crs`` at the flight origin."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    lat0_deg, lon0_deg, h0 = np.degrees(origin[0]), np.degrees(origin[1]), origin[2]
    if crs == "ned":
        if vertical not in (None, "ellipsoidal"):
            raise ConfigError(f"--vertical {vertical!r}: the ned frame is local; use a map CRS (utm, EPSG:...)")
        return local_target(f"aeromap local NED at {lat0_deg:.9f} N {lon0_deg:.9f} E {h0:.3f} m WGS84",
                            NED_AXES, wkt=wkt, las_version=las_version)
    try:
        crs_obj = CRS.from_epsg(utm_epsg(lat0_deg, lon0_deg)) if crs in (None, "utm") else CRS.from_user_input(crs)
    except CRSError as e:
        raise ConfigError(f"--crs {crs!r}: {e}") from None
    return crs_target(crs_obj, vertical=vertical, wkt=wkt, las_version=las_version)


def _crs_label(target) -> str:
    """A CRS string pyproj reads back: ``EPSG:32633`` (heights ellipsoidal, see ``vertical``),
    ``EPSG:32633+3855`` (compound), or "local NED"."""
    if target.crs is None:
        return "local NED"
    if target.crs.is_compound:
        codes = [c.to_epsg() for c in target.crs.sub_crs_list]
        return f"EPSG:{codes[0]}+{codes[1]}" if None not in codes else target.crs.to_string()
    return target.crs.to_string() if target.crs.is_geocentric else target.crs.to_2d().to_string()


class PreviewSampler:
    """A uniform subsample of a cloud while it streams: every k-th point, k from an upper bound of
    the returns in the capture, thinned again at the end to at most ``points``. Saved compact:
    coordinates as float32 offsets from ``xyz_offset`` / ``t0_gps`` (sub-millimetre over a survey),
    ``ned`` as float32."""

    def __init__(self, capture_bytes: int, points: int):
        upper = capture_bytes / 1248 * vlp16.BLOCKS * vlp16.CHANNELS  # data packets x slots
        self.points = int(points)
        self.stride = max(1, int(np.ceil(upper / max(self.points, 1))))
        self.parts: dict[str, list] = {}

    def add(self, **cols) -> None:
        for k, v in cols.items():
            self.parts.setdefault(k, []).append(np.asarray(v)[:: self.stride].copy())

    def save(self, path: Path, *, crs: str, origin) -> int:
        cols = {k: np.concatenate(v) for k, v in self.parts.items()} if self.parts else {}
        n = len(cols.get("xyz", ()))
        if n > self.points:
            pick = np.linspace(0, n - 1, self.points).astype(np.int64)
            cols = {k: v[pick] for k, v in cols.items()}
            n = self.points
        offset = np.floor(cols["xyz"].min(0)) if n else np.zeros(3)
        t0 = float(cols["gps_time"].min()) if n else 0.0
        if n:
            cols["ned"] = np.ascontiguousarray(cols["ned"], np.float32)
            cols["xyz"] = np.ascontiguousarray(cols["xyz"] - offset, np.float32)
            cols["gps_time"] = (cols["gps_time"] - t0).astype(np.float32)
        with open(path, "wb") as f:
            np.savez_compressed(f, crs=np.array(crs), origin=np.asarray(origin, np.float64), xyz_offset=offset,
                                t0_gps=np.float64(t0), **cols)
        return n


def read_preview(path) -> dict:
    """A cloud's preview (:class:`PreviewSampler`) with ``xyz`` (float64, output CRS), ``ned``
    (float64, m at ``origin``), ``t_gps``, ``intensity``, ``line``, ``crs``, ``origin``."""
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    if "xyz" in out:
        out["xyz"] = out["xyz"].astype(np.float64) + out.pop("xyz_offset")
        out["ned"] = out["ned"].astype(np.float64)
        out["t_gps"] = out.pop("gps_time").astype(np.float64) + float(out.pop("t0_gps"))
    out["crs"] = str(out["crs"])
    return out


def _write_summary(out: Path, result: dict) -> None:
    with atomic_path(out.with_suffix(out.suffix + ".json")) as tmp:
        tmp.write_text(json.dumps(result, indent=1))


def parse_pose(text: str | None) -> tuple[np.ndarray, np.ndarray]:
    """``N,E,D,ROLL,PITCH,YAW`` (m, deg) -> (position, C_sensor_to_local)."""
    if text is None:
        return np.zeros(3), np.eye(3)
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6:
        raise ConfigError(f"--pose {text!r}: expected N,E,D,ROLL,PITCH,YAW (m, deg)")
    return np.asarray(v[:3]), frames.euler_to_dcm(*np.radians(v[3:]))


def build_sensor_cloud(pcap_path: Path, out: Path, *, min_range: float, max_range: float, returns: str,
                       chunk_seconds: float | None, pose: str | None, las_version: str = "1.4", wkt: str = "WKT1",
                       progress=None) -> dict:
    """A bare capture without a trajectory: points in the sensor frame (x, y, z as decoded), or
    placed by one static pose into a local NED frame; a local engineering CRS names the frame.
    Adjusted standard GPS time, dated by the position packets' GPRMC, else by the capture clock
    (the lidar's time past the hour placed in the capture clock's hour)."""
    capture = LidarCapture(pcap_path)
    ref = capture.time_reference()
    pos = ref.position
    n_pos = len(pos["pps"])
    pps_locked = float(np.mean(pos["pps"] == 2)) if n_pos else 0.0
    rmc_valid = float(np.mean(pos["rmc_valid"].astype(bool))) if n_pos else 0.0
    offset, C = parse_pose(pose)
    target = local_target("sensor frame" if pose is None else f"local NED frame of --pose {pose}",
                          SENSOR_AXES if pose is None else NED_AXES, wkt=wkt, las_version=las_version)
    chunk = chunk_packets_for(chunk_seconds)
    n_in = n_filtered = 0
    summary = None
    with atomic_path(out) as tmp:
        writer = None
        try:
            for cols, summary in decode_capture(capture, time_ref="nmea" if ref.dated else "host", min_range=min_range,
                                                max_range=max_range, chunk_packets=chunk, progress=progress):
                if writer is None:
                    writer = CloudWriter(tmp, out.suffix.lower() == ".laz", target,
                                         system_identifier=f"{summary.model} capture")
                n_in += len(cols["x"])
                wanted = wanted_returns(cols["return_type"], returns)
                n_filtered += int((~wanted).sum())
                sel = {k: v[wanted] for k, v in cols.items()}
                if pose is None:
                    xyz, columns = sensor_frame_records(sel)
                else:
                    xyz, columns = sensor_frame_records(sel, C, offset, down=(0.0, 0.0, 1.0))
                writer.write(xyz, point_source_id=np.ones(len(xyz), np.uint16), **columns)
        finally:
            if writer is not None:
                writer.close()
        if writer is None or writer.points == 0:
            raise ConfigError(f"{pcap_path}: no lidar return to write")
    warnings = []
    if not ref.dated:
        warnings.append("no dated GPRMC in the position packets: times are the lidar clock placed in the capture "
                        "clock's hour (GPS time only as good as both clocks)")
    elif pps_locked < 1.0:
        warnings.append(f"PPS locked in {100 * pps_locked:.0f} % of the position packets: the lidar clock is not "
                        "disciplined by GNSS, so these times cannot be matched to a trajectory")
    result = {"cloud": str(out), "capture": str(pcap_path), "frame": "sensor" if pose is None else f"local (pose {pose})",
              "crs": None, "crs_name": target.name, "las_version": las_version,
              "time": f"adjusted standard GPS time, dated by {summary.time_source}",
              "time_source": summary.time_source, "position_packets": n_pos, "pps_locked_fraction": pps_locked,
              "gprmc_valid_fraction": rmc_valid, "points_in": n_in, "points_out": writer.points,
              "dropped_by_return_filter": n_filtered, "bounds_min": writer.lo.tolist(),
              "bounds_max": writer.hi.tolist(), "warnings": warnings}
    _write_summary(out, result)
    return result

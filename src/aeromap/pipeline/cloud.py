"""``aeromap cloud``: georeferenced point clouds from a flight folder (or a bare pcap), as LAS/LAZ.

Streams the capture in chunks: decode, time validity (thesis 3.2.3), georeference each
return at its firing time along a trajectory, project to the output CRS, write LAS 1.4
(point format 6, mm scale, adjusted standard GPS time, return number/count, scan angle,
point source id = flight line, ring and laser id as extra bytes, CRS as WKT) atomically,
plus a JSON summary beside it. Writing a chunk (LAZ: compressed on both cores by lazrs)
overlaps the decoding and georeferencing of the next.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numba as nb
import numpy as np

from aeromap import frames
from aeromap.cloud.georef import georeference
from aeromap.cloud.lines import flight_lines
from aeromap.errors import ConfigError
from aeromap.formats import las, mip, vlp16
from aeromap.nav.raw_trajectory import raw_trajectory
from aeromap.pipeline import trajectory as trajectories
from aeromap.pipeline.files import atomic_path, map_file
from aeromap.pipeline.navdata import load_gnss
from aeromap.pipeline.lidar import DEFAULT_CHUNK_PACKETS, LidarCapture, capture_validity, decode_capture
from aeromap.pipeline.tables import read_table
from aeromap.rig import load_flight_toml


def utm_epsg(lat_deg: float, lon_deg: float) -> int:
    """WGS84 / UTM zone of a location (EPSG 326zz north, 327zz south)."""
    zone = int(np.floor((lon_deg + 180.0) / 6.0)) % 60 + 1
    return (32600 if lat_deg >= 0 else 32700) + zone


@dataclass
class Trajectory:
    t_gps: np.ndarray
    pos_ned: np.ndarray
    rpy: np.ndarray
    source: str
    pos_sd: np.ndarray | None = None  # (n, 3) m, N E D, when the filter gave them
    rpy_sd: np.ndarray | None = None  # (n, 3) rad


TRAJECTORIES = ("raw", "truth", "kf12", "kf18", "ins")
RETURNS = ("all", "strongest", "last")


def filtered_trajectory(flight: Path, which: str) -> tuple[Path, bool]:
    """The flight's ``products/trajectory_<which>.parquet``: reused when newer than the raw
    files and flight.toml (and smoothed, for ins), else computed and written. (path, reused)."""
    path = trajectories.default_path(flight, which)
    inputs = [flight / "flight.toml"] + sorted((flight / "raw").glob("imu.*")) + sorted((flight / "raw").glob("gnss.*"))
    meta_path = trajectories.sidecars(path)[1]
    if path.exists() and meta_path.exists():
        newest = max(p.stat().st_mtime for p in inputs if p.exists())
        meta = json.loads(meta_path.read_text())
        if path.stat().st_mtime >= newest and (which != "ins" or meta.get("smoothed")) and not meta.get("outages"):
            return path, True
    trajectories.write(trajectories.compute(flight, filter=which), path)
    return path, False


def load_trajectory(flight: Path, which: str, origin) -> Trajectory:
    """``raw`` (GNSS + the IMU's attitude), ``truth`` (simulated flights), ``kf12``/``kf18``/``ins``
    (the flight's filtered trajectory, computed if needed) or a trajectory table file."""
    if which == "raw":
        rig, _ = load_flight_toml(flight / "flight.toml")
        ef = mip.parse(map_file(flight / "raw/imu.mip")).tables.get("filter")
        if ef is None or "roll" not in ef:
            raise ConfigError(f"{flight}: the raw trajectory needs the IMU's attitude output (MIP 0x82 Euler)")
        g = load_gnss(flight, rig)  # the same solution the filters read (.pos, NovAtel or NMEA)
        ant = frames.geodetic_to_ned(g.llh[:, 0], g.llh[:, 1], g.llh[:, 2], *origin)
        ok = np.isfinite(ef["t_gps"])
        rpy = np.stack([ef["roll"], ef["pitch"], ef["yaw"]], 1)[ok]
        cols = raw_trajectory(ef["t_gps"][ok], np.unwrap(rpy, axis=0), g.t, ant, g.lever_body)
        return Trajectory(cols["t_gps"], np.stack([cols["n"], cols["e"], cols["d"]], 1),
                          np.stack([cols["roll"], cols["pitch"], cols["yaw"]], 1), "raw")
    if which in ("kf12", "kf18", "ins"):
        path, reused = filtered_trajectory(flight, which)
        label = f"{which} ({'reused' if reused else 'computed'} {path})"
    else:
        path = flight / "truth/trajectory.parquet" if which == "truth" else Path(which)
        label = str(path)
        if not path.is_file():
            raise ConfigError(f"--trajectory {which}: one of {', '.join(TRAJECTORIES)} or a trajectory file "
                              f"({path} does not exist)")
    t = read_table(path)
    if {"n", "e", "d"} <= set(t):
        pos = np.stack([t["n"], t["e"], t["d"]], 1)
    else:
        pos = frames.geodetic_to_ned(t["lat"], t["lon"], t["h"], *origin)
    sd = {"sd_n", "sd_e", "sd_d", "sd_roll", "sd_pitch", "sd_yaw"} <= set(t)
    return Trajectory(t["t_gps"], pos, np.stack([t["roll"], t["pitch"], t["yaw"]], 1), label,
                      np.stack([t["sd_n"], t["sd_e"], t["sd_d"]], 1) if sd else None,
                      np.stack([t["sd_roll"], t["sd_pitch"], t["sd_yaw"]], 1) if sd else None)


class NedToCrs:
    """NED (m, at the flight origin) -> a projected CRS, fast and exact to well under a millimetre.

    Per chunk, a cubic polynomial in (n, e, d) is fitted to pyproj's exact transform on a grid
    spanning the chunk's points and checked on other points; if its worst error exceeds
    ``tolerance_m`` the exact transform is used for that chunk. (Map projections are smooth
    over a survey site: the fit's error is typically microns, and it is 10-20x faster.)
    """

    def __init__(self, crs, origin, tolerance_m: float = 2e-4):
        from pyproj import Transformer

        self.origin = origin
        self.tolerance_m = tolerance_m
        self._to = Transformer.from_crs("EPSG:4979", crs.to_3d(), always_xy=True)
        self.exact_chunks = self.fitted_chunks = 0
        self.worst_fit_error_m = 0.0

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

    def __call__(self, pts: np.ndarray) -> np.ndarray:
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
        err = np.abs(self._basis((check - centre) / half) @ coef - self.exact(check)).max()
        self.worst_fit_error_m = max(self.worst_fit_error_m, float(err))
        if err > self.tolerance_m:
            self.exact_chunks += 1
            return self.exact(pts)
        self.fitted_chunks += 1
        out = np.empty_like(pts)
        evaluate_cubic(np.ascontiguousarray(pts, np.float64), centre, half, np.ascontiguousarray(coef), out)
        return out


@nb.njit(cache=True)
def bounds(pts):
    """(min, max) per column of an (n, 3) array in one pass."""
    lo = pts[0].copy()
    hi = pts[0].copy()
    for i in range(1, len(pts)):
        for c in range(3):
            v = pts[i, c]
            if v < lo[c]:
                lo[c] = v
            elif v > hi[c]:
                hi[c] = v
    return lo, hi


@nb.njit(cache=True, parallel=True)
def evaluate_cubic(pts, centre, half, coef, out):
    """out = basis((pts − centre) / half) @ coef, with :meth:`NedToCrs._basis`'s 17 terms, in one pass."""
    for i in nb.prange(len(pts)):
        n = (pts[i, 0] - centre[0]) / half[0]
        e = (pts[i, 1] - centre[1]) / half[1]
        d = (pts[i, 2] - centre[2]) / half[2]
        terms = (1.0, n, e, d, n * n, n * e, e * e, n * d, e * d, d * d,
                 n * n * n, n * n * e, n * e * e, e * e * e, n * n * d, e * e * d, n * e * d)
        for c in range(3):
            acc = 0.0
            for k in range(17):
                acc += terms[k] * coef[k, c]
            out[i, c] = acc


class CloudWriter:
    """LAS/LAZ 1.4 written chunk by chunk (atomically, by the caller's temp path); records the
    bounds; the writing of one chunk overlaps the computing of the next (a second thread)."""

    def __init__(self, tmp: Path, compress: bool, wkt: str | None, time_standard: bool = True):
        from concurrent.futures import ThreadPoolExecutor

        self.tmp, self.compress, self.wkt, self.time_standard = tmp, compress, wkt, time_standard
        self.header = self._writer = None
        self._pool = ThreadPoolExecutor(max_workers=1)
        self._pending = None
        self.points = 0
        self.lo, self.hi = np.full(3, np.inf), np.full(3, -np.inf)

    def write(self, xyz, **columns) -> None:
        import laspy

        if not len(xyz):
            return
        if self._writer is None:
            self.header = las.make_header(np.floor(xyz[0] / 1000) * 1000, wkt=self.wkt,
                                          gps_time_standard=self.time_standard)
            self._writer = laspy.open(self.tmp, mode="w", header=self.header, do_compress=self.compress,
                                      laz_backend=laspy.LazBackend.LazrsParallel if self.compress else None)
        if self._pending is not None:
            self._pending.result()
        self._pending = self._pool.submit(self._build_and_write, xyz, columns)
        lo, hi = bounds(np.ascontiguousarray(xyz))
        self.lo, self.hi = np.minimum(self.lo, lo), np.maximum(self.hi, hi)
        self.points += len(xyz)

    def _build_and_write(self, xyz, columns) -> None:
        self._writer.write_points(las.points(self.header, xyz[:, 0], xyz[:, 1], xyz[:, 2], **columns))

    def close(self) -> None:
        try:
            if self._pending is not None:
                self._pending.result()
        finally:
            self._pool.shutdown()
            if self._writer is not None:
                self._writer.close()


_WRITTEN = ("t_gps", "x", "y", "z", "intensity", "return_type", "elevation", "ring", "laser_id")


def _return_columns(sel: dict) -> dict:
    rt = sel["return_type"]
    return {"intensity": sel["intensity"], "return_number": np.where(rt == vlp16.RETURN_LAST, 2, 1),
            "number_of_returns": np.where(rt == vlp16.RETURN_STRONGEST, 1, 2),
            "scan_angle_deg": np.degrees(sel["elevation"]), "extra": {"ring": sel["ring"], "laser_id": sel["laser_id"]}}


def _keep_returns(cols: dict, returns: str) -> np.ndarray:
    rt = cols["return_type"]
    if returns == "strongest":
        return (rt == vlp16.RETURN_STRONGEST) | (rt == vlp16.RETURN_BOTH)
    if returns == "last":
        return (rt == vlp16.RETURN_LAST) | (rt == vlp16.RETURN_BOTH)
    return np.ones(len(rt), bool)


def chunk_packets_for(chunk_seconds: float | None) -> int:
    """Capture packets per chunk for about ``chunk_seconds`` of dual-return VLP-16 data."""
    if chunk_seconds is None:
        return DEFAULT_CHUNK_PACKETS
    if chunk_seconds <= 0:
        raise ConfigError("--chunk-seconds must be positive")
    return max(100, int(chunk_seconds * 1650))


def build_cloud(source, out, *, trajectory: str = "ins", crs: str | None = None, t_u: float = 0.05,
                min_range: float = 0.5, max_range: float = 130.0, returns: str = "all",
                chunk_seconds: float | None = None, pose=None, rig=None, strip_adjust: bool = False,
                progress=None) -> dict:
    """Write the cloud of a flight folder (or of a bare pcap, see :func:`build_sensor_cloud`) to
    ``out`` (.las/.laz) and ``out``.json; returns the summary. ``rig``: a rig file (or Rig) whose
    lidar mounting and time offset replace the flight's (e.g. the one ``aeromap calibrate`` wrote);
    ``strip_adjust``: add the flight's per-line strip corrections (``products/strip_adjustment.json``)."""
    from pyproj import CRS

    source, out = Path(source), Path(out)
    if out.suffix.lower() not in (".las", ".laz"):
        raise ConfigError(f"{out}: the cloud is written as .las or .laz")
    if returns not in RETURNS:
        raise ConfigError(f"--returns {returns!r}: one of {', '.join(RETURNS)} (the VLP-16 has no first return)")
    if source.is_file():
        return build_sensor_cloud(source, out, min_range=min_range, max_range=max_range, returns=returns,
                                  chunk_seconds=chunk_seconds, pose=pose, progress=progress)
    flight = source
    if not (flight / "flight.toml").exists():
        raise ConfigError(f"{flight}: neither a flight folder (flight.toml) nor a capture file")
    lidar_rig, mounting_from = rig, "flight.toml"
    rig, meta = load_flight_toml(flight / "flight.toml")
    if lidar_rig is not None:
        if isinstance(lidar_rig, (str, Path)):
            lidar_rig, mounting_from = load_flight_toml(lidar_rig)[0], str(lidar_rig)
        else:
            mounting_from = "the rig given"
        rig = replace(rig, lidar=lidar_rig.lidar)
    origin = trajectories.flight_origin(meta, None if "origin_lat_deg" in meta else load_gnss(flight, rig))
    traj = load_trajectory(flight, trajectory, origin)
    corrections = None
    if strip_adjust:
        from aeromap.pipeline.calibrate import load_strip_adjustment

        corrections = load_strip_adjustment(flight, rig, trajectory)
    lines = flight_lines(traj.t_gps, traj.pos_ned)
    change = np.flatnonzero(np.diff(lines.astype(np.int32))) + 1  # line ids by the few times they change
    change_t, line_after = traj.t_gps[change - 1], np.concatenate([lines[:1], lines[change]])
    lat0_deg, lon0_deg = np.degrees(origin[0]), np.degrees(origin[1])
    if crs in (None, "utm"):
        crs_obj = CRS.from_epsg(utm_epsg(lat0_deg, lon0_deg))
    elif crs == "ned":
        crs_obj = None
    else:
        try:
            crs_obj = CRS.from_user_input(crs)
        except Exception as e:  # pyproj's CRSError
            raise ConfigError(f"--crs {crs!r}: {e}") from None
    to_crs = NedToCrs(crs_obj, origin) if crs_obj is not None else None
    capture = LidarCapture(flight / "raw/lidar.pcap", data_port=rig.lidar.data_port,
                           position_port=rig.lidar.position_port)
    chunk = chunk_packets_for(chunk_seconds)
    validity = capture_validity(capture, t_u=t_u, chunk_packets=chunk)
    n_in = n_invalid = n_outside = n_filtered = 0
    R, lever = rig.lidar.mounting.C_sensor_to_body, rig.lidar.mounting.lever_arm_m
    timing = {"decode": 0.0, "georeference": 0.0, "project": 0.0, "write": 0.0}
    with atomic_path(out) as tmp:
        writer = CloudWriter(tmp, out.suffix.lower() == ".laz", crs_obj.to_wkt() if crs_obj else None)
        try:
            clock = time.perf_counter()
            for cols, _ in decode_capture(capture, time_ref="nmea", min_range=min_range, max_range=max_range,
                                          with_packet=True, chunk_packets=chunk, progress=progress):
                n_in += len(cols["x"])
                cols["t_gps"] = cols["t_gps"] + rig.lidar.time_offset_s  # the trajectory's time
                valid = validity.valid[cols["packet"]]
                inside = (cols["t_gps"] >= traj.t_gps[0]) & (cols["t_gps"] <= traj.t_gps[-1])
                wanted = _keep_returns(cols, returns)
                n_invalid += int((~valid).sum())
                n_outside += int((valid & ~inside).sum())
                n_filtered += int((valid & inside & ~wanted).sum())
                keep = valid & inside & wanted
                sel = {k: cols[k][keep] for k in _WRITTEN}
                now = time.perf_counter()
                timing["decode"] += now - clock
                pts = georeference(sel["t_gps"], np.stack([sel["x"], sel["y"], sel["z"]], 1), traj.t_gps,
                                   traj.pos_ned, traj.rpy, R, lever)
                if corrections is not None:
                    pts += corrections.at(sel["t_gps"])
                clock = time.perf_counter()
                timing["georeference"] += clock - now
                xyz = to_crs(pts) if to_crs is not None else pts
                now = time.perf_counter()
                timing["project"] += now - clock
                line = line_after[np.searchsorted(change_t, sel["t_gps"], side="left")]
                writer.write(xyz, gps_time=sel["t_gps"] - las.ADJUSTED_GPS_OFFSET, point_source_id=line,
                             **_return_columns(sel))
                clock = time.perf_counter()
                timing["write"] += clock - now
        finally:
            writer.close()
        if writer.points == 0:
            raise ConfigError(f"{flight}: no valid lidar return inside the trajectory's time span")
    result = {"cloud": str(out), "flight": str(flight.resolve()), "trajectory": traj.source,
              "lidar_mounting": {**rig.lidar.mounting.to_dict(), "time_offset_s": rig.lidar.time_offset_s,
                                 "from": mounting_from},
              "strip_adjust": corrections is not None,
              "crs": crs_obj.to_string() if crs_obj else "local NED", "origin_lat_lon_rad_h_m": list(map(float, origin)),
              "points_in": n_in, "points_out": writer.points, "dropped_invalid_time": n_invalid,
              "dropped_outside_trajectory": n_outside, "dropped_by_return_filter": n_filtered,
              "packets_dropped": validity.dropped, "valid_intervals": validity.intervals.tolist(),
              "flight_lines": int(lines.max()) if len(lines) else 0,
              "bounds_min": writer.lo.tolist(), "bounds_max": writer.hi.tolist(),
              "stage_seconds": {k: round(v, 3) for k, v in timing.items()}}
    if to_crs is not None:
        result["projection"] = {"fitted_chunks": to_crs.fitted_chunks, "exact_chunks": to_crs.exact_chunks,
                                "worst_fit_error_m": to_crs.worst_fit_error_m}
    _write_summary(out, result)
    return result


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
                       chunk_seconds: float | None, pose: str | None, progress=None) -> dict:
    """A bare capture without a trajectory: points in the sensor frame (x, y, z as decoded), or
    placed by one static pose into a local frame. No CRS. GPS time when the position packets
    date the lidar clock, else the lidar's time past the hour (LAS week-time encoding)."""
    capture = LidarCapture(pcap_path)
    ref = capture.time_reference()
    pos = ref.position
    n_pos = len(pos["pps"])
    pps_locked = float(np.mean(pos["pps"] == 2)) if n_pos else 0.0
    rmc_valid = float(np.mean(pos["rmc_valid"].astype(bool))) if n_pos else 0.0
    offset, C = parse_pose(pose)
    chunk = chunk_packets_for(chunk_seconds)
    n_in = n_filtered = 0
    dated = None
    with atomic_path(out) as tmp:
        writer = None
        try:
            for cols, summary in decode_capture(capture, time_ref="auto", min_range=min_range, max_range=max_range,
                                                chunk_packets=chunk, progress=progress):
                if writer is None:
                    dated = summary.time_column == "t_gps"
                    writer = CloudWriter(tmp, out.suffix.lower() == ".laz", None, time_standard=dated)
                n_in += len(cols["x"])
                wanted = _keep_returns(cols, returns)
                n_filtered += int((~wanted).sum())
                sel = {k: v[wanted] for k, v in cols.items()}
                xyz = np.stack([sel["x"], sel["y"], sel["z"]], 1) @ C.T + offset
                t = sel["t_gps"] - las.ADJUSTED_GPS_OFFSET if dated else sel["t_toh"]
                writer.write(xyz, gps_time=t, point_source_id=np.ones(len(xyz), np.uint16), **_return_columns(sel))
        finally:
            if writer is not None:
                writer.close()
        if writer is None or writer.points == 0:
            raise ConfigError(f"{pcap_path}: no lidar return to write")
    warnings = []
    if n_pos == 0:
        warnings.append("no position packets: lidar times are the sensor's own clock (time past the hour)")
    elif pps_locked < 1.0:
        warnings.append(f"PPS locked in {100 * pps_locked:.0f} % of the position packets: the lidar clock is not "
                        "disciplined by GNSS, so these times cannot be matched to a trajectory")
    result = {"cloud": str(out), "capture": str(pcap_path), "frame": "sensor" if pose is None else f"local (pose {pose})",
              "crs": None, "time": "adjusted GPS time" if dated else "lidar time past the hour (s)",
              "position_packets": n_pos, "pps_locked_fraction": pps_locked, "gprmc_valid_fraction": rmc_valid,
              "points_in": n_in, "points_out": writer.points, "dropped_by_return_filter": n_filtered,
              "bounds_min": writer.lo.tolist(), "bounds_max": writer.hi.tolist(), "warnings": warnings}
    _write_summary(out, result)
    return result

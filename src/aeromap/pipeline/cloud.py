"""``aeromap cloud``: georeferenced point clouds from a flight folder (or a bare pcap), as LAS/LAZ.

Streams the capture in chunks: decode, time validity (thesis 3.2.3), georeference each
return at its firing time along a trajectory, project to the output CRS, write LAS 1.4
(point format 6, mm scale, adjusted standard GPS time, ring and laser id as extra bytes,
CRS as WKT) atomically, plus a JSON summary beside it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aeromap import frames
from aeromap.cloud.georef import georeference
from aeromap.errors import ConfigError
from aeromap.formats import las, mip, rtklib_pos, vlp16
from aeromap.nav.raw_trajectory import raw_trajectory
from aeromap.pipeline.files import atomic_path, map_file
from aeromap.pipeline.lidar import LidarCapture, capture_validity, decode_capture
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


def flight_origin(flight: Path, meta: dict) -> tuple[float, float, float]:
    """(lat rad, lon rad, h m) of the flight's NED origin: from flight.toml, else the first GNSS epoch."""
    if "origin_lat_deg" in meta:
        return np.radians(meta["origin_lat_deg"]), np.radians(meta["origin_lon_deg"]), meta["origin_h_m"]
    c = rtklib_pos.parse((flight / "raw/gnss.pos").read_bytes()).columns
    return np.radians(c["lat_deg"][0]), np.radians(c["lon_deg"][0]), float(c["h"][0])


def load_trajectory(flight: Path, which: str, origin) -> Trajectory:
    """``truth`` (simulated flights), ``raw`` (GNSS + the IMU's attitude) or a trajectory table file."""
    if which == "raw":
        rig, _ = load_flight_toml(flight / "flight.toml")
        ef = mip.parse(map_file(flight / "raw/imu.mip")).tables.get("filter")
        if ef is None or "roll" not in ef:
            raise ConfigError(f"{flight}: the raw trajectory needs the IMU's attitude output (MIP 0x82 Euler)")
        c = rtklib_pos.parse((flight / "raw/gnss.pos").read_bytes()).columns
        ant = frames.geodetic_to_ned(np.radians(c["lat_deg"]), np.radians(c["lon_deg"]), c["h"], *origin)
        ok = np.isfinite(ef["t_gps"])
        rpy = np.stack([ef["roll"], ef["pitch"], ef["yaw"]], 1)[ok]
        cols = raw_trajectory(ef["t_gps"][ok], np.unwrap(rpy, axis=0), c["t_gps"], ant, rig.gnss.antenna.lever_arm_m)
        return Trajectory(cols["t_gps"], np.stack([cols["n"], cols["e"], cols["d"]], 1),
                          np.stack([cols["roll"], cols["pitch"], cols["yaw"]], 1), "raw")
    path = flight / "truth/trajectory.parquet" if which == "truth" else Path(which)
    if not path.is_file():
        raise ConfigError(f"trajectory must be raw, truth or a trajectory file; {path} does not exist "
                          "(the filtered trajectories kf12/kf18/ins are not built yet)")
    t = read_table(path)
    if {"n", "e", "d"} <= set(t):
        pos = np.stack([t["n"], t["e"], t["d"]], 1)
    else:
        pos = frames.geodetic_to_ned(t["lat"], t["lon"], t["h"], *origin)
    return Trajectory(t["t_gps"], pos, np.stack([t["roll"], t["pitch"], t["yaw"]], 1), str(path))


def build_cloud(flight, out, *, trajectory: str = "truth", crs: str | None = None, t_u: float = 0.05,
                min_range: float = 0.5, max_range: float = 130.0, progress=None) -> dict:
    """Write the cloud of a flight folder to ``out`` (.las/.laz) and ``out``.json; returns the summary."""
    import laspy
    from pyproj import CRS, Transformer

    flight, out = Path(flight), Path(out)
    if out.suffix.lower() not in (".las", ".laz"):
        raise ConfigError(f"{out}: the cloud is written as .las or .laz")
    rig, meta = load_flight_toml(flight / "flight.toml")
    origin = flight_origin(flight, meta)
    traj = load_trajectory(flight, trajectory, origin)
    lat0_deg, lon0_deg = np.degrees(origin[0]), np.degrees(origin[1])
    if crs in (None, "utm"):
        crs_obj = CRS.from_epsg(utm_epsg(lat0_deg, lon0_deg))
    elif crs == "ned":
        crs_obj = None
    else:
        crs_obj = CRS.from_user_input(crs)
    to_crs = Transformer.from_crs("EPSG:4979", crs_obj.to_3d() if crs_obj is not None else "EPSG:4979",
                                  always_xy=True) if crs_obj is not None else None
    capture = LidarCapture(flight / "raw/lidar.pcap", data_port=rig.lidar.data_port,
                           position_port=rig.lidar.position_port)
    validity = capture_validity(capture, t_u=t_u)
    n_in = n_out = n_outside = 0
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    R, lever = rig.lidar.mounting.C_sensor_to_body, rig.lidar.mounting.lever_arm_m
    with atomic_path(out) as tmp:
        writer = None
        try:
            for cols, _ in decode_capture(capture, time_ref="nmea", min_range=min_range, max_range=max_range,
                                          with_packet=True, progress=progress):
                n_in += len(cols["x"])
                keep = validity.valid[cols["packet"]]
                keep &= (cols["t_gps"] >= traj.t_gps[0]) & (cols["t_gps"] <= traj.t_gps[-1])
                n_outside += int((~keep).sum())
                sel = {k: v[keep] for k, v in cols.items()}
                pts = georeference(sel["t_gps"], np.stack([sel["x"], sel["y"], sel["z"]], 1), traj.t_gps,
                                   traj.pos_ned, traj.rpy, R, lever)
                if to_crs is not None:
                    lat, lon, h = frames.ned_to_geodetic(pts, *origin)
                    x, y, z = to_crs.transform(np.degrees(lon), np.degrees(lat), h)
                    xyz = np.stack([x, y, z], 1)
                else:
                    xyz = pts
                if writer is None and len(xyz):
                    header = las.make_header(np.floor(xyz[0] / 1000) * 1000, wkt=crs_obj.to_wkt() if crs_obj else None)
                    writer = laspy.open(tmp, mode="w", header=header, do_compress=out.suffix.lower() == ".laz",
                                        laz_backend=laspy.LazBackend.LazrsParallel if out.suffix.lower() == ".laz" else None)
                if len(xyz):
                    rt = sel["return_type"]
                    writer.write_points(las.points(
                        header, xyz[:, 0], xyz[:, 1], xyz[:, 2], gps_time=sel["t_gps"] - las.ADJUSTED_GPS_OFFSET,
                        intensity=sel["intensity"], return_number=np.where(rt == vlp16.RETURN_LAST, 2, 1),
                        number_of_returns=np.where(rt == vlp16.RETURN_STRONGEST, 1, 2),
                        scan_angle_deg=np.degrees(sel["elevation"]), point_source_id=np.ones(len(xyz), np.uint16),
                        extra={"ring": sel["ring"], "laser_id": sel["laser_id"]}))
                    lo, hi = np.minimum(lo, xyz.min(0)), np.maximum(hi, xyz.max(0))
                    n_out += len(xyz)
        finally:
            if writer is not None:
                writer.close()
        if writer is None:
            raise ConfigError(f"{flight}: no valid lidar return inside the trajectory's time span")
    result = {"cloud": str(out), "trajectory": traj.source, "crs": crs_obj.to_string() if crs_obj else "local NED",
              "points_in": n_in, "points_out": n_out, "dropped_outside_valid_or_trajectory": n_outside,
              "packets_dropped": validity.dropped, "valid_intervals": validity.intervals.tolist(),
              "bounds_min": lo.tolist(), "bounds_max": hi.tolist()}
    with atomic_path(out.with_suffix(out.suffix + ".json")) as tmp:
        tmp.write_text(json.dumps(result, indent=1))
    return result

"""Internal IMU and GNSS tables of a flight folder, in the body frame, on the GPS time scale.

IMU: ``raw/imu.mip`` (gyro rate and specific force, MIP 0x80, rotated from the sensor axes
into FRD body axes with the rig's mounting; the IMU filter's Euler angles (0x82) with
their reported sd when present). GNSS: the post-processed solution ``raw/gnss.pos``
(RTKLIB) when present, else NovAtel BESTPOS (+ BESTVEL) from ``raw/gnss.novatel``, else
NMEA GGA from ``raw/gnss.nmea``. Solution qualities are mapped onto RTKLIB's Q codes
(1 fix, 2 float, 4 DGNSS, 5 single, 0 none).

RTKLIB solutions in every output mode become geodetic WGS84 with ellipsoidal heights and
NED sd/velocity: x/y/z-ecef positions (and ECEF velocity and covariance) are converted at
each epoch; e/n/u baselines are added to the header's base position (``% ref pos``; a clear
error without it); geodetic heights (above RTKLIB's geoid) are made ellipsoidal with the
geoid named by the rig's ``gnss.pos_geoid`` (default ``rtklib``: RTKLIB's own embedded model),
through PROJ's grids (:mod:`aeromap.geoid`; a clear error when the grid is missing). A
velocity whose reported sd is zero on every axis was not estimated (RTKLIB's single mode
writes zeros): it is NaN here, never a zero-velocity measurement.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aeromap import frames, geoid
from aeromap.errors import ConfigError, GeoidError, in_file
from aeromap.formats import mip, nmea, novatel, rtklib_pos
from aeromap.pipeline.files import MappedFile, map_file
from aeromap.rig import Rig


@dataclass
class ImuTable:
    t: np.ndarray  # GPS s
    gyro_body: np.ndarray  # rad/s, FRD body axes
    accel_body: np.ndarray  # m/s² specific force, FRD body axes
    lever_body: np.ndarray  # IMU position in the body frame (m)
    rpy: np.ndarray | None  # (n, 3) IMU-filter roll/pitch/yaw at ``t`` (rad), NaN where absent
    rpy_sd: np.ndarray | None  # (n, 3) rad (float32)
    source: str


@dataclass
class GnssTable:
    t: np.ndarray  # GPS s
    llh: np.ndarray  # (n, 3) antenna lat, lon (rad), h (m, ellipsoidal)
    sd_ned: np.ndarray  # (n, 3) reported 1-sigma (m)
    quality: np.ndarray  # RTKLIB Q codes
    vel_ned: np.ndarray  # (n, 3) m/s, NaN when the source has none
    vel_sd_ned: np.ndarray  # (n, 3) m/s
    lever_body: np.ndarray  # antenna position in the body frame (m)
    source: str
    height: str = "ellipsoidal"  # "geodetic" only from pos_table(..., geoid_model=None)


IMU_CHUNK_BYTES = 1 << 22  # the MIP stream is parsed this much at a time: memory bounded whatever its length


def _mip_columns(path: Path, C_sensor_to_body: np.ndarray) -> tuple[tuple, tuple]:
    """(t, gyro, accel) of the IMU packets (0x80, rotated into the body axes) and (t, roll-pitch-yaw,
    their sds; float32) of the valid filter packets (0x82), parsed chunk by chunk (each chunk ends
    with its last complete packet; the rest starts the next one) into arrays sized by a first
    framing pass: memory follows the output, not the file."""
    mapped = MappedFile(path)
    buf = mapped.buf
    cuts, n_imu, n_filter = [], 0, 0
    start = 0
    while start < len(buf):
        piece = buf[start:start + IMU_CHUNK_BYTES]
        pkt_start, pkt_set, plen, _ = mip.frame(piece)
        cut = len(piece)
        if start + cut < len(buf) and len(pkt_start):
            cut = int(pkt_start[-1] + plen[-1] + 6)
        complete = pkt_start + plen + 6 <= cut
        n_imu += int((complete & (pkt_set == mip.SET_IMU)).sum())
        n_filter += int((complete & (pkt_set == mip.SET_EF)).sum())
        cuts.append((start, start + cut))
        start += cut
        mapped.release(start)
    imu = (np.empty(n_imu), np.empty((n_imu, 3)), np.empty((n_imu, 3)))
    ef = (np.empty(n_filter), np.empty((n_filter, 3), np.float32), np.full((n_filter, 3), np.nan, np.float32))
    R = np.asarray(C_sensor_to_body, np.float64)
    k_imu = k_ef = 0
    for a, b in cuts:
        tables = mip.parse(buf[a:b]).tables
        c = tables.get("imu", {})
        if {"t_gps", "gyro_x", "acc_x"} <= set(c):
            ok = np.isfinite(c["t_gps"])
            k = k_imu + int(ok.sum())
            imu[0][k_imu:k] = c["t_gps"][ok]
            for out, name in ((imu[1], "gyro"), (imu[2], "acc")):
                sensor = np.stack([c[f"{name}_{axis}"][ok] for axis in "xyz"], 1)
                np.matmul(sensor, R.T, out=out[k_imu:k])
            k_imu = k
        c = tables.get("filter", {})
        if {"t_gps", "roll"} <= set(c):
            ok = np.isfinite(c["t_gps"]) & (np.asarray(c.get("euler_valid", np.ones(len(c["t_gps"])))) > 0)
            k = k_ef + int(ok.sum())
            ef[0][k_ef:k] = c["t_gps"][ok]
            for j, name in enumerate(("roll", "pitch", "yaw")):
                ef[1][k_ef:k, j] = c[name][ok]
                if f"sd_{name}" in c:
                    ef[2][k_ef:k, j] = c[f"sd_{name}"][ok]
            k_ef = k
        del tables, c
        mapped.release(b)
    return (tuple(x[:k_imu] for x in imu) if k_imu else None), (tuple(x[:k_ef] for x in ef) if k_ef else None)


def load_imu(flight: Path, rig: Rig) -> ImuTable:
    path = Path(flight) / "raw/imu.mip"
    if not path.exists():
        raise ConfigError(f"{flight}: no raw/imu.mip")
    R = rig.imu.mounting.C_sensor_to_body
    imu, ef = _mip_columns(path, R)
    if imu is None:
        raise ConfigError(f"{path}: needs gyro, accelerometer and GPS-time fields in its IMU packets")
    t, gyro, acc = imu
    del imu
    if not (np.diff(t) > 0).all():
        order = np.argsort(t, kind="stable")
        t, gyro, acc = t[order], gyro[order], acc[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        t, gyro, acc = t[keep], gyro[keep], acc[keep]
    rpy = rpy_sd = None
    if ef is not None and len(ef[0]) >= 2:
        te, ang, sd = ef
        del ef
        rpy = np.empty((len(t), 3))
        for k in range(3):
            rpy[:, k] = np.interp(t, te, np.unwrap(ang[:, k].astype(np.float64)), left=np.nan, right=np.nan)
        rpy[:, 2] = (rpy[:, 2] + np.pi) % (2 * np.pi) - np.pi
        if np.isfinite(sd).any():
            rpy_sd = np.empty((len(t), 3), np.float32)
            for k in range(3):
                rpy_sd[:, k] = np.interp(t, te, sd[:, k])
    return ImuTable(t, gyro, acc, np.asarray(rig.imu.mounting.lever_arm_m, np.float64), rpy, rpy_sd, str(path))


def _novatel_quality(pos_type: np.ndarray) -> np.ndarray:
    q = np.full(len(pos_type), rtklib_pos.Q_SINGLE)
    q[np.isin(pos_type, list(novatel.QUALITY_FIXED))] = rtklib_pos.Q_FIX
    q[np.isin(pos_type, list(novatel.QUALITY_FLOAT))] = rtklib_pos.Q_FLOAT
    q[np.isin(pos_type, list(novatel.QUALITY_DGNSS))] = rtklib_pos.Q_DGPS
    q[pos_type == 0] = 0
    return q


GGA_TO_Q = {0: 0, 1: rtklib_pos.Q_SINGLE, 2: rtklib_pos.Q_DGPS, 4: rtklib_pos.Q_FIX, 5: rtklib_pos.Q_FLOAT}


def pos_table(path: Path, lever_body, *, geoid_model: str | None = geoid.RTKLIB_INTERNAL) -> GnssTable:
    """An RTKLIB solution file (any layout, see the module docstring) -> :class:`GnssTable`.

    ``geoid_model`` None leaves geodetic heights as written (``GnssTable.height`` says which),
    for callers that use no absolute height."""
    with in_file(path):
        pos = rtklib_pos.parse(Path(path).read_bytes())
    c = pos.columns
    n = len(c["t_gps"])
    if pos.datum.upper() != "WGS84":
        raise ConfigError(f"{path}: solution datum {pos.datum!r}; aeromap reads WGS84 solutions only "
                          "(RTKLIB: out-datum=wgs84)")
    if pos.layout == "llh":
        lat, lon, h = np.radians(c["lat_deg"]), np.radians(c["lon_deg"]), c["h"]
        if pos.height == "geodetic" and geoid_model is not None:
            try:
                h = geoid.geoid_to_ellipsoidal(lat, lon, h, geoid_model)
            except GeoidError as e:
                raise GeoidError(f"{path}: heights above the geoid (rig gnss.pos_geoid = {geoid_model!r}): {e}") \
                    from None
        cov_ned = _cov_from_sd(c["sdn"], c["sde"], c["sdu"], c["sdne"], -c["sdeu"], -c["sdun"])
    elif pos.layout == "xyz":
        ecef = np.stack([c["x"], c["y"], c["z"]], 1)
        lat, lon, h = frames.ecef_to_geodetic(ecef)
        C = frames.C_ecef_to_ned(lat, lon)
        cov = _cov_from_sd(c["sdx"], c["sdy"], c["sdz"], c["sdxy"], c["sdyz"], c["sdzx"])
        cov_ned = C @ cov @ np.swapaxes(C, -1, -2)
    else:
        base = _base_ecef(pos, path)
        lat0, lon0, _ = frames.ecef_to_geodetic(base)
        C0 = frames.C_ecef_to_ned(lat0, lon0)
        baseline_ned = np.stack([c["n"], c["e"], -c["u"]], 1)
        lat, lon, h = frames.ecef_to_geodetic(base + baseline_ned @ C0)
        cov_base = _cov_from_sd(c["sdn"], c["sde"], c["sdu"], c["sden"], -c["sdue"], -c["sdnu"])
        R = frames.C_ecef_to_ned(lat, lon) @ C0.T  # base NED -> rover NED
        cov_ned = R @ cov_base @ np.swapaxes(R, -1, -2)
    sd_ned = np.sqrt(np.abs(np.diagonal(cov_ned, axis1=-2, axis2=-1)))
    vel = np.full((n, 3), np.nan)
    vsd = np.full((n, 3), np.nan)
    if "vn" in c:
        vel = np.stack([c["vn"], c["ve"], -c["vu"]], 1)
        vsd = np.stack([c["sdvn"], c["sdve"], c["sdvu"]], 1)
    elif "vx" in c:
        C = frames.C_ecef_to_ned(lat, lon)
        vel = np.einsum("nij,nj->ni", C, np.stack([c["vx"], c["vy"], c["vz"]], 1))
        cov_v = _cov_from_sd(c["sdvx"], c["sdvy"], c["sdvz"], c["sdvxy"], c["sdvyz"], c["sdvzx"])
        vsd = np.sqrt(np.abs(np.diagonal(C @ cov_v @ np.swapaxes(C, -1, -2), axis1=-2, axis2=-1)))
    not_estimated = np.all(vsd == 0, axis=1)
    vel[not_estimated] = np.nan
    vsd[not_estimated] = np.nan
    height = "geodetic" if pos.height == "geodetic" and geoid_model is None else "ellipsoidal"
    return GnssTable(c["t_gps"], np.stack([lat, lon, h], 1), sd_ned, c["q"].astype(np.int64), vel, vsd,
                     np.asarray(lever_body, np.float64), str(path), height)


def _cov_from_sd(s1, s2, s3, s12, s23, s31) -> np.ndarray:
    """(n, 3, 3) covariances from RTKLIB's sd columns (off-diagonals as sign(c)·sqrt|c|)."""
    def c(v):
        return np.asarray(v, np.float64) * np.abs(np.asarray(v, np.float64))

    d1, d2, d3 = c(s1), c(s2), c(s3)
    c12, c23, c31 = c(s12), c(s23), c(s31)
    return np.stack([np.stack([d1, c12, c31], -1), np.stack([c12, d2, c23], -1), np.stack([c31, c23, d3], -1)], -2)


def _base_ecef(pos: rtklib_pos.PosFile, path) -> np.ndarray:
    """The base position (ECEF m) of an e/n/u-baseline solution, from its header."""
    if pos.ref_pos is None:
        raise ConfigError(f"{path}: an e/n/u-baseline solution needs its base position, and the header has no "
                          "'% ref pos' line (RTKLIB omits it in moving-base mode); write the solution as "
                          "lat/lon/height or x/y/z-ecef instead (rnx2rtkp without -a)")
    if pos.ref_pos_kind == "xyz":
        return np.asarray(pos.ref_pos, np.float64)
    lat_deg, lon_deg, h = pos.ref_pos
    return frames.geodetic_to_ecef(np.radians(lat_deg), np.radians(lon_deg), h)


GNSS_FILES = {"pos": "gnss.pos", "novatel": "gnss.novatel", "nmea": "gnss.nmea"}


def gnss_file(flight: Path, source: str = "auto") -> Path:
    """The raw file a GNSS ``source`` (auto | pos | novatel | nmea) reads: for auto the first
    of gnss.pos, gnss.novatel, gnss.nmea that exists."""
    if source != "auto" and source not in GNSS_FILES:
        raise ConfigError(f"GNSS source {source!r}: one of auto, {', '.join(GNSS_FILES)}")
    for kind in (GNSS_FILES if source == "auto" else [source]):
        path = Path(flight) / "raw" / GNSS_FILES[kind]
        if path.exists():
            return path
    raise ConfigError(f"{flight}: no GNSS solution in raw/ (" + (", ".join(GNSS_FILES.values()) if source == "auto"
                                                               else GNSS_FILES[source]) + ")")


def load_gnss(flight: Path, rig: Rig, source: str = "auto") -> GnssTable:
    """The flight's GNSS solution (``source``: auto | pos | novatel | nmea)."""
    raw = Path(flight) / "raw"
    lever = np.asarray(rig.gnss.antenna.lever_arm_m, np.float64)
    candidates = ["pos", "novatel", "nmea"] if source == "auto" else [source]
    for kind in candidates:
        if kind == "pos" and (raw / "gnss.pos").exists():
            return pos_table(raw / "gnss.pos", lever, geoid_model=rig.gnss.pos_geoid)
        if kind == "novatel" and (raw / "gnss.novatel").exists():
            logs = novatel.parse(map_file(raw / "gnss.novatel")).logs
            if "bestpos" not in logs:
                continue
            bp = logs["bestpos"]
            t = bp["t_gps"]
            vel = np.full((len(t), 3), np.nan)
            if "bestvel" in logs:
                bv = logs["bestvel"]
                k = np.clip(np.searchsorted(bv["t_gps"], t), 0, len(bv["t_gps"]) - 1)
                same = np.abs(bv["t_gps"][k] - t) < 1e-3
                trk = np.radians(bv["track_deg"][k])
                vel[same] = np.stack([bv["hor_speed"][k] * np.cos(trk), bv["hor_speed"][k] * np.sin(trk),
                                      -bv["vert_speed"][k]], 1)[same]
            q = _novatel_quality(bp["pos_type"].astype(np.int64))
            q[bp["sol_status"] != 0] = 0
            return GnssTable(t, np.stack([np.radians(bp["lat_deg"]), np.radians(bp["lon_deg"]), bp["h"]], 1),
                             np.stack([bp["sd_lat"], bp["sd_lon"], bp["sd_h"]], 1), q, vel, np.full((len(t), 3), 0.05),
                             lever,
                             str(raw / "gnss.novatel"))
        if kind == "nmea" and (raw / "gnss.nmea").exists():
            gga, _, _ = nmea.parse_log((raw / "gnss.nmea").read_bytes())
            q = np.array([GGA_TO_Q.get(int(v), rtklib_pos.Q_SINGLE) for v in gga["quality"]], np.int64)
            hdop = np.where(np.isfinite(gga["hdop"]), gga["hdop"], 1.0)
            sd_h = np.where(q == rtklib_pos.Q_FIX, 0.02, np.where(q == rtklib_pos.Q_FLOAT, 0.3, 2.0)) * hdop
            sd = np.stack([sd_h, sd_h, 2 * sd_h], 1)
            n = len(q)
            return GnssTable(gga["t_gps"], np.stack([np.radians(gga["lat_deg"]), np.radians(gga["lon_deg"]),
                                                      gga["h"]], 1), sd, q, np.full((n, 3), np.nan),
                             np.full((n, 3), np.nan), lever,
                             str(raw / "gnss.nmea"))
    raise ConfigError(f"{flight}: no GNSS solution in raw/ (gnss.pos, gnss.novatel with BESTPOS, or gnss.nmea)")

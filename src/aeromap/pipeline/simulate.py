"""``aeromap simulate``: a virtual flight written as a flight folder in the real raw formats.

Layout (the same a real recording has)::

    OUT/flight.toml             rig + flight metadata
    OUT/raw/lidar.pcap          VLP-16 data + position packets, arrival order
    OUT/raw/imu.mip             MIP stream: IMU (0x80) and estimation-filter (0x82) packets
    OUT/raw/gnss.novatel        OEM6 binary BESTPOS / BESTVEL / TIME
    OUT/raw/gnss.pos            post-processed RTK solution (RTKLIB)
    OUT/truth/trajectory.parquet  body-origin truth at the IMU rate
    OUT/truth/scene.json        the scene the lidar saw
    OUT/truth/rig.toml          the rig as flown: the lidar's true mounting and time offset

``lidar_mount_error`` (roll, pitch, yaw deg, then optionally dx, dy, dz m) and
``lidar_time_offset_s`` make the flown lidar differ from the rig written to flight.toml
(:meth:`aeromap.rig.Mounting.turned`; the lidar's clock runs that many seconds behind).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from aeromap import frames, timebase
from aeromap.errors import ConfigError
from aeromap.formats import mip, nmea, novatel, pcap, rtklib_pos, vlp16
from aeromap import schema
from aeromap.pipeline.files import atomic_path, staged_folder
from aeromap.pipeline.tables import origin_metadata, write_table
from aeromap.rig import LidarConfig, Mounting, PlatformConfig, Rig, check_rig, dump_flight_toml
from aeromap.sim import MAX_DURATION_S, MAX_SEED, flight, lidar, missions, sensors
from aeromap.sim.environment import Environment
from aeromap.sim.scene import SCENES, Scene

GEOID_UNDULATION_M = 45.0  # constant separation used to write BESTPOS heights above MSL


@dataclass
class SimulationSpec:
    mission: str = "survey"
    # None: one circuit of the mission
    duration_s: float | None = field(default=None, metadata={"gt": 0, "le": MAX_DURATION_S, "unit": "s"})
    seed: int = field(default=0, metadata={"ge": 0, "le": MAX_SEED})
    with_lidar: bool = True
    rig: Rig = field(default_factory=Rig)
    env: Environment = field(default_factory=Environment)
    origin_lat_deg: float = 50.1018
    origin_lon_deg: float = 14.3930
    origin_h_m: float = 150.0  # ellipsoidal height of the NED origin (ground), the thesis's site height
    start_utc: str = "2026-05-04T10:00:00"
    lidar_chunk_s: float = 2.0
    imu_noise_factor: float = 1.0  # the simulated IMU's noise is this times the rig's (which flight.toml keeps)
    imu_attitude: bool = True  # the IMU outputs its own filter's attitude (MIP 0x82)
    # roll, pitch, yaw (deg) then optionally dx, dy, dz (m), body frame
    lidar_mount_error: tuple[float, ...] = field(default=(0.0,) * 6, metadata={"ge": -360, "le": 360})
    # true time = lidar timestamp + this (on top of the rig's time_offset_s)
    lidar_time_offset_s: float = field(default=0.0, metadata={"ge": -1, "le": 1, "unit": "s"})
    # None: calibration for the cross-survey, else survey
    scene: str | None = field(default=None, metadata={"choices": tuple(SCENES)})

    def check(self, where: str) -> None:
        if len(self.lidar_mount_error) not in (3, 6):
            raise ConfigError(f"{where}.lidar_mount_error = {list(self.lidar_mount_error)}: allowed: roll, pitch, yaw "
                              "(deg) and optionally dx, dy, dz (m)")

    def flown_rig(self) -> Rig:
        """The rig as flown: the rig file's, with the lidar mounting and clock errors applied."""
        err = tuple(float(v) for v in self.lidar_mount_error) + (0.0,) * (6 - len(self.lidar_mount_error))
        lid = self.rig.lidar
        lid = replace(lid, mounting=lid.mounting.turned(np.radians(err[:3]), err[3:6]),
                      time_offset_s=lid.time_offset_s + self.lidar_time_offset_s)
        return replace(self.rig, lidar=lid)


@dataclass
class SimulationResult:
    out: Path
    truth: flight.FlightTruth
    duration_s: float
    counts: dict


def _start_unix(spec: SimulationSpec) -> float:
    return float(np.datetime64(spec.start_utc, "ms").astype(np.int64)) / 1e3


def run(spec: SimulationSpec, out, progress: Callable[[float], None] | None = None, *,
        force: bool = False) -> SimulationResult:
    """Simulate and write the flight folder ``out`` (which must be absent or empty unless ``force``:
    then it is replaced whole); nothing is left of a failed or interrupted run. Returns the truth
    and what was written."""
    out = Path(out)
    check_rig(spec.rig)
    schema.check(spec, "simulation")
    with staged_folder(out, force=force) as folder:
        truth, duration, counts = _write_flight(spec, folder, out.name, progress)
    return SimulationResult(out, truth, duration, counts)


def _write_flight(spec: SimulationSpec, out: Path, name: str, progress) -> tuple:
    (out / "raw").mkdir(parents=True, exist_ok=True)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    mission = missions.by_name(spec.mission)
    rig = spec.rig if spec.rig.platform.kind else replace(spec.rig, platform=PlatformConfig(mission.platform))
    spec = replace(spec, rig=rig)
    duration = spec.duration_s or missions.natural_duration(mission)
    rng = np.random.default_rng(spec.seed)
    truth = flight.fly(mission, duration, env=spec.env, seed=spec.seed)
    start_unix = _start_unix(spec)
    start_gps = float(timebase.utc_to_gps(start_unix))
    origin = (np.radians(spec.origin_lat_deg), np.radians(spec.origin_lon_deg), spec.origin_h_m)
    scene_name = spec.scene or ("calibration" if mission.name == "cross-survey" else "survey")
    scene = SCENES[scene_name](spec.seed)
    counts = {}
    k = spec.imu_noise_factor
    imu_cfg = replace(spec.rig.imu, gyro_noise_sd=spec.rig.imu.gyro_noise_sd * k,
                      accel_noise_sd=spec.rig.imu.accel_noise_sd * k)
    imu = sensors.imu(truth, imu_cfg, rng, lat_rad=np.radians(spec.origin_lat_deg))
    _write_bytes(out / "raw/imu.mip", _mip_stream(imu, spec.rig, start_gps, spec.imu_attitude))
    counts["imu_samples"] = len(imu.t)
    gnss = sensors.gnss(truth, spec.rig.gnss, rng)
    nov, pos_text, n_epochs = _gnss_files(gnss, start_gps, origin)
    _write_bytes(out / "raw/gnss.novatel", nov)
    _write_bytes(out / "raw/gnss.pos", pos_text)
    counts["gnss_epochs"] = n_epochs
    counts["gnss_float_epochs"] = int((~gnss.fixed).sum())
    counts["gnss_outliers"] = int(gnss.outlier.sum())
    write_table(out / "truth/trajectory.parquet", _truth_table(truth, spec.rig.imu.rate_hz, start_gps, origin),
                metadata={"product": "simulated truth of the body origin", "origin": origin_metadata(origin),
                          "configuration": {"mission": str(spec.mission), "seed": spec.seed}})
    with atomic_path(out / "truth/scene.json") as tmp:
        tmp.write_text(scene.to_json())
    flown = spec.flown_rig()
    _write_truth_rig(out / "truth/rig.toml", flown, spec)
    if spec.with_lidar:
        counts.update(_write_lidar(out / "raw/lidar.pcap", truth, flown.lidar, spec, scene, start_unix, rng,
                                   progress))
    meta = {"name": name, "simulated": True, "mission": mission.name, "scene_kind": scene_name,
            "duration_s": float(duration),
            "seed": spec.seed, "start_utc": spec.start_utc + "Z", "start_gps": start_gps,
            "origin_lat_deg": spec.origin_lat_deg, "origin_lon_deg": spec.origin_lon_deg,
            "origin_h_m": spec.origin_h_m, "wind_mean_ned": list(spec.env.wind_mean_ned),
            "imu_noise_factor": spec.imu_noise_factor, "imu_attitude": spec.imu_attitude,
            "truth": "truth/trajectory.parquet", "scene": "truth/scene.json"}
    with atomic_path(out / "flight.toml") as tmp:
        tmp.write_text(dump_flight_toml(spec.rig, meta))
    return truth, duration, counts


def _write_truth_rig(path: Path, flown: Rig, spec: SimulationSpec) -> None:
    import tomli_w

    err = list(map(float, spec.lidar_mount_error)) + [0.0] * (6 - len(spec.lidar_mount_error))
    truth = {"about": "the rig as flown; flight.toml holds the rig file the flight was planned with",
             "lidar_mount_error_deg": err[:3], "lidar_lever_error_m": err[3:6],
             "lidar_time_offset_error_s": float(spec.lidar_time_offset_s)}
    with atomic_path(path) as tmp:  # a rig file (load_flight_toml): the errors in its [flight] table
        tmp.write_text(tomli_w.dumps({"flight": truth, "rig": flown.to_dict()}))


def _write_bytes(path: Path, data: bytes) -> int:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return len(data)


def _truth_table(truth: flight.FlightTruth, rate_hz: float, start_gps: float, origin) -> dict:
    idx = sensors.sample_indices(truth, rate_hz)
    b = sensors.body_truth(truth, idx)
    lat, lon, h = frames.ned_to_geodetic(b["pos_ned"], *origin)
    return {"t_gps": start_gps + b["t"], "lat": lat, "lon": lon, "h": h,
            "n": b["pos_ned"][:, 0], "e": b["pos_ned"][:, 1], "d": b["pos_ned"][:, 2],
            "vn": b["vel_ned"][:, 0], "ve": b["vel_ned"][:, 1], "vd": b["vel_ned"][:, 2],
            "roll": b["roll"], "pitch": b["pitch"], "yaw": b["yaw"],
            "wx": b["omega_body"][:, 0], "wy": b["omega_body"][:, 1], "wz": b["omega_body"][:, 2]}


def _mip_stream(imu: sensors.ImuSamples, rig: Rig, start_gps: float, with_filter: bool = True) -> bytes:
    t_gps = start_gps + imu.t
    week, tow = timebase.gps_to_week_tow(t_gps)
    flags = mip.GPS_TIME_PPS_VALID | mip.GPS_TIME_INITIALIZED | mip.GPS_TIME_TOW_VALID | mip.GPS_TIME_WEEK_VALID
    n = len(t_gps)
    imu_bytes = mip.serialize_imu(imu.accel, imu.gyro, week, tow, flags)
    if not with_filter:
        return imu_bytes
    step = max(1, int(round(rig.imu.rate_hz / rig.imu.filter_rate_hz)))
    sel = np.arange(0, n, step)
    m = len(sel)
    ef_cols = {"filter_state": np.full(m, 2), "dynamics_mode": np.full(m, mip.DYNAMICS_AIRBORNE),
               "status_flags": np.zeros(m), "gps_tow": tow[sel], "gps_week": week[sel], "gps_flags": np.ones(m),
               "roll": imu.euler[sel, 0], "pitch": imu.euler[sel, 1], "yaw": imu.euler[sel, 2],
               "euler_valid": np.ones(m), "sd_roll": np.full(m, imu.euler_sd), "sd_pitch": np.full(m, imu.euler_sd),
               "sd_yaw": np.full(m, imu.euler_sd), "sd_euler_valid": np.ones(m)}
    ef_bytes = mip.serialize_data(mip.SET_EF, [0x10, 0x11, 0x05, 0x0A], ef_cols)
    return _interleave([(imu_bytes, t_gps), (ef_bytes, t_gps[sel] + 1e-6)])


def _merge_records(streams):
    """Fixed-size record streams [(bytes, times)] -> (records in time order as uint8, their times, sizes)."""
    bufs, times, sizes, starts = [], [], [], []
    offset = 0
    for data, t in streams:
        t = np.asarray(t, np.float64)
        if len(t) == 0:
            continue
        size = len(data) // len(t)
        bufs.append(np.frombuffer(data, np.uint8))
        times.append(t)
        sizes.append(np.full(len(t), size, np.int64))
        starts.append(offset + np.arange(len(t), dtype=np.int64) * size)
        offset += len(data)
    if not bufs:
        return np.zeros(0, np.uint8), np.zeros(0), np.zeros(0, np.int64)
    buf = np.concatenate(bufs)
    t, size, start = np.concatenate(times), np.concatenate(sizes), np.concatenate(starts)
    order = np.argsort(t, kind="stable")
    t, size, start = t[order], size[order], start[order]
    out_start = np.concatenate([[0], np.cumsum(size)[:-1]])
    index = np.repeat(start - out_start, size) + np.arange(int(size.sum()))
    return buf[index], t, size


def _interleave(streams) -> bytes:
    """Merge fixed-size record streams by time: [(bytes, times)] -> bytes."""
    return _merge_records(streams)[0].tobytes()


def _gnss_files(g: sensors.GnssSamples, start_gps: float, origin) -> tuple[bytes, bytes, int]:
    n = len(g.t)
    t_gps = np.round((start_gps + g.t) * 1000) / 1000
    lat, lon, h = frames.ned_to_geodetic(g.antenna_ned, *origin)
    lat_deg, lon_deg = np.degrees(lat), np.degrees(lon)
    pos_type = np.where(g.fixed, 50, 34)
    bestpos = novatel.body_records(novatel.ID_BESTPOS, {
        "sol_status": np.zeros(n), "pos_type": pos_type, "lat_deg": lat_deg, "lon_deg": lon_deg,
        "h_msl": h - GEOID_UNDULATION_M, "undulation": np.full(n, GEOID_UNDULATION_M),
        "sd_lat": g.sd_ned[:, 0], "sd_lon": g.sd_ned[:, 1], "sd_h": g.sd_ned[:, 2], "station": np.full(n, b"0"),
        "diff_age": np.ones(n), "n_sv": np.full(n, 20), "n_sol_sv": np.full(n, 18), "n_sol_l1": np.full(n, 18),
        "n_sol_multi": np.full(n, 18), "ext_sol_status": np.ones(n), "gps_glo_mask": np.full(n, 0x33)})
    hor = np.hypot(g.vel_ned[:, 0], g.vel_ned[:, 1])
    bestvel = novatel.body_records(novatel.ID_BESTVEL, {
        "sol_status": np.zeros(n), "vel_type": pos_type, "latency": np.full(n, 0.025), "hor_speed": hor,
        "track_deg": np.degrees(np.arctan2(g.vel_ned[:, 1], g.vel_ned[:, 0])) % 360, "vert_speed": -g.vel_ned[:, 2]})
    utc = timebase.unix_to_datetime64(timebase.gps_to_utc(t_gps)).astype("datetime64[ms]")
    parts = np.datetime_as_string(utc)
    year = np.array([int(s[0:4]) for s in parts[:1]] * n) if n else np.zeros(0)
    ms_of_min = (utc - utc.astype("datetime64[m]")).astype(np.int64)
    time_rec = novatel.body_records(novatel.ID_TIME, {
        "clock_status": np.zeros(n), "utc_offset": -timebase.leap_seconds_at_gps(t_gps), "utc_year": year,
        "utc_month": (utc.astype("datetime64[M]").astype(np.int64) % 12) + 1,
        "utc_day": (utc.astype("datetime64[D]") - utc.astype("datetime64[M]")).astype(np.int64) + 1,
        "utc_hour": (utc.astype("datetime64[h]").astype(np.int64) % 24),
        "utc_minute": (utc.astype("datetime64[m]").astype(np.int64) % 60), "utc_ms": ms_of_min,
        "utc_status": np.ones(n)})
    nov = _interleave([(novatel.serialize_binary(novatel.ID_BESTPOS, t_gps, bestpos), t_gps),
                       (novatel.serialize_binary(novatel.ID_BESTVEL, t_gps, bestvel), t_gps + 1e-6),
                       (novatel.serialize_binary(novatel.ID_TIME, t_gps, time_rec), t_gps + 2e-6)])
    pos = rtklib_pos.serialize({"t_gps": t_gps, "lat_deg": lat_deg, "lon_deg": lon_deg, "h": h,
                                "q": np.where(g.fixed, rtklib_pos.Q_FIX, rtklib_pos.Q_FLOAT), "ns": np.full(n, 18),
                                "sdn": g.sd_ned[:, 0], "sde": g.sd_ned[:, 1], "sdu": g.sd_ned[:, 2],
                                "age": np.ones(n), "ratio": np.where(g.fixed, 12.0, 1.5),
                                "vn": g.vel_ned[:, 0], "ve": g.vel_ned[:, 1], "vu": -g.vel_ned[:, 2],
                                "sdvn": np.full(n, 0.05), "sdve": np.full(n, 0.05), "sdvu": np.full(n, 0.05)},
                               program="aeromap simulate (post-processed RTK, simulated)")
    return nov, pos, n


def _write_lidar(path: Path, truth: flight.FlightTruth, cfg: LidarConfig, spec: SimulationSpec, scene: Scene,
                 start_unix: float, rng: np.random.Generator, progress) -> dict:
    table = vlp16.MODELS[cfg.model]
    mode = lidar.MODES[cfg.return_mode]
    period_s = lidar.packet_period_us(table, cfg.return_mode) * 1e-6
    t_end = truth.t[-1] - period_s
    lat0, lon0 = spec.origin_lat_deg, spec.origin_lon_deg
    pos_truth, quat_truth = truth.state[:, 0:3], truth.state[:, 6:10]
    n_data = n_pos = n_swapped = 0
    pending: list = []  # records not yet written (may be overtaken by the next chunk): [(bytes, arrival_ns)]
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(pcap.capture_header("pcap"))
        k0 = 0
        n_total = int(np.floor(t_end / period_s)) + 1
        chunk_n = max(1, int(spec.lidar_chunk_s / period_s))
        pos_period = 1.0 / cfg.position_rate_hz
        while k0 < n_total:
            k1 = min(n_total, k0 + chunk_n)
            t_pkt = np.arange(k0, k1) * period_s
            az, dist, refl = lidar.simulate_packets(t_pkt, cfg, scene, truth.t, pos_truth, quat_truth, rng)
            clock = start_unix - cfg.time_offset_s  # the lidar's clock at flight start
            toh_us = np.round(((clock + t_pkt) % 3600.0) * 1e6).astype(np.int64)
            data_rows = vlp16.serialize_data(az, dist, refl, toh_us, return_mode=mode, product_id=0x22)
            t_lo, t_hi = t_pkt[0], t_pkt[-1] + period_s
            j0, j1 = int(np.ceil(t_lo / pos_period)), int(np.ceil(t_hi / pos_period))
            t_pos = np.arange(j0, j1) * pos_period
            pps = np.full(len(t_pos), vlp16.PPS_LOCKED)
            for a, b in cfg.pps_lost:
                pps[(t_pos >= a) & (t_pos < b)] = 0
            utc_pos = start_unix + t_pos
            sentences = _rmc_for_seconds(np.floor(utc_pos), lat0, lon0)
            pos_rows = vlp16.serialize_position(np.round(((clock + t_pos) % 3600.0) * 1e6).astype(np.int64), pps,
                                                sentences)
            # network: ~0.3 ms latency with jitter, a fraction delayed by 1-4 ms (reordered)
            send = np.concatenate([t_pkt, t_pos])
            delay = 3e-4 + rng.exponential(5e-5, len(send))
            late = rng.random(len(send)) < cfg.reorder_fraction
            delay[late] += rng.uniform(1e-3, 4e-3, int(late.sum()))
            arrival_ns = np.round((start_unix + send + delay) * 1e9).astype(np.int64)
            nd = len(t_pkt)
            rec_data = pcap.serialize_udp(arrival_ns[:nd], data_rows, cfg.data_port, cfg.data_port,
                                          src_ip=cfg.address, header=False)
            rec_pos = pcap.serialize_udp(arrival_ns[nd:], pos_rows, cfg.position_port, cfg.position_port,
                                         src_ip=cfg.address, header=False)
            merged, t_arr, sizes = _merge_records(pending + [(rec_data, arrival_ns[:nd]), (rec_pos, arrival_ns[nd:])])
            if k1 < n_total:  # keep what may still be overtaken by the next chunk's packets
                horizon = (start_unix + t_hi) * 1e9
                n_ready = int(np.searchsorted(t_arr, horizon))
                cut = int(sizes[:n_ready].sum())
                f.write(merged[:cut].tobytes())
                pending = _split_fixed(merged[cut:], t_arr[n_ready:], sizes[n_ready:])
            else:
                f.write(merged.tobytes())
            n_swapped += int(late.sum())
            n_data += len(t_pkt)
            n_pos += len(t_pos)
            k0 = k1
            if progress is not None:
                progress(min(1.0, k1 / n_total))
    return {"lidar_data_packets": n_data, "lidar_position_packets": n_pos, "lidar_delayed_packets": n_swapped}


def _split_fixed(records: np.ndarray, t: np.ndarray, sizes: np.ndarray) -> list:
    """Records of mixed fixed sizes -> one (bytes, times) stream per size, for :func:`_merge_records`."""
    out = []
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    for size in np.unique(sizes):
        sel = sizes == size
        index = (starts[sel][:, None] + np.arange(size)[None, :]).reshape(-1)
        out.append((records[index].tobytes(), t[sel]))
    return out


def _rmc_for_seconds(utc_seconds: np.ndarray, lat_deg: float, lon_deg: float) -> list:
    """GPRMC of the last PPS edge for each packet (one sentence per distinct second)."""
    uniq, inverse = np.unique(utc_seconds, return_inverse=True)
    sentences = [nmea.format_rmc(float(u) - 1.0, lat_deg, lon_deg) for u in uniq]
    return [sentences[i] for i in inverse]


def with_faults(rig: Rig, *, gnss_float_per_min=None, gnss_outlier_rate=None, gnss_outages=None, gnss_latency=None,
                pps_lost=None, return_mode=None, heading_offset_deg=None, reorder_fraction=None,
                imu_mounting_rpy_deg=None) -> Rig:
    """A copy of ``rig`` with the simulator's fault knobs set (None keeps a value);
    ``imu_mounting_rpy_deg`` mounts the IMU rotated (the rig file says so: the data are in its axes)."""
    gnss, lid, imu = rig.gnss, rig.lidar, rig.imu
    if gnss_float_per_min is not None:
        gnss = replace(gnss, float_rate_per_min=gnss_float_per_min)
    if gnss_outlier_rate is not None:
        gnss = replace(gnss, outlier_rate=gnss_outlier_rate)
    if gnss_outages is not None:
        gnss = replace(gnss, outages=tuple(gnss_outages))
    if gnss_latency is not None:
        gnss = replace(gnss, latency_s=gnss_latency)
    if pps_lost is not None:
        lid = replace(lid, pps_lost=tuple(pps_lost))
    if return_mode is not None:
        lid = replace(lid, return_mode=return_mode)
    if reorder_fraction is not None:
        lid = replace(lid, reorder_fraction=reorder_fraction)
    if heading_offset_deg is not None:
        imu = replace(imu, heading_offset_deg=heading_offset_deg)
    if imu_mounting_rpy_deg is not None:
        imu = replace(imu, mounting=Mounting.from_dict({"mounting_rpy_deg": list(imu_mounting_rpy_deg),
                                                        "lever_arm_m": list(imu.mounting.lever_arm_m)},
                                                       "--imu-mounting"))
    return replace(rig, gnss=gnss, lidar=lid, imu=imu)

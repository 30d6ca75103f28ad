"""Test fixture: a static rig on flat ground inside a round wall, every sensor's raw bytes from known truth.

Faster and simpler than ``aeromap simulate`` where a test needs a capture at a chosen
UTC instant (hour wrap) or tiny flight folders: a VLP-16 standing ``height`` m above flat
ground, inside a vertical cylindrical wall of radius ``wall_radius`` m, with PPS
locked and a valid GPRMC; an IMU at rest (250 Hz MIP); GNSS at 20 Hz as NovAtel
BESTPOS and as an RTKLIB solution. Ranges carry Gaussian noise (seeded).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aeromap import timebase
from aeromap.formats import mip, nmea, novatel, pcap, rtklib_pos, vlp16

GRAVITY = 9.80665


@dataclass
class StaticRig:
    lat_deg: float = 50.0755
    lon_deg: float = 14.4378
    h: float = 300.0
    height: float = 2.0  # lidar above the ground (m)
    wall_radius: float = 15.0
    rpm: float = 600.0
    range_noise_m: float = 0.01
    start_unix: float = 1_752_000_000.0  # 2025-07-08T18:40:00Z
    seed: int = 1


def lidar_capture(rig: StaticRig, duration_s: float, pps_lost_s: tuple[float, float] | None = None) -> bytes:
    """A pcap of VLP-16 data packets (strongest return) and position packets, in arrival order.

    ``pps_lost_s``: a window (s from the start) in which the position packets report PPS absent.
    """
    rng = np.random.default_rng(rig.seed)
    table = vlp16.MODELS["VLP-16"]
    packet_us = 24 * table.sequence_us
    n = int(duration_s * 1e6 / packet_us)
    toh0_us = (rig.start_unix % 3600) * 1e6
    t_rel_us = np.arange(n) * packet_us
    fire_us = t_rel_us[:, None, None] + table.firing_table_us(False)[None]  # (n, 12, 32)
    deg_per_us = rig.rpm * 360.0 / 60e6
    az_block_deg = (deg_per_us * (t_rel_us[:, None] + table.firing_table_us(False)[None, :, 0])) % 360.0
    az_cdeg = np.round(az_block_deg * 100).astype(np.int64) % 36000
    laser = np.arange(32) % 16
    el = np.radians(np.asarray(table.elevation_deg))[laser]
    voff = np.asarray(table.vertical_offset_m)[laser]
    # range to the ground plane z = -height (sensor frame, z up) and to the wall
    with np.errstate(divide="ignore"):
        r_ground = np.where(el < 0, (-rig.height - voff) / np.sin(el), np.inf)
    r_wall = rig.wall_radius / np.cos(el)
    r = np.minimum(r_ground, r_wall)
    r = np.broadcast_to(r, fire_us.shape) + rng.normal(0.0, rig.range_noise_m, fire_us.shape)
    dist_raw = np.clip(np.round(r / table.distance_resolution_m), 1, 65535).astype(np.uint16)
    refl = np.where(np.broadcast_to(r_ground < r_wall, fire_us.shape), 40, 100).astype(np.uint8)
    toh_us = np.round(toh0_us + t_rel_us).astype(np.int64) % 3_600_000_000
    data = vlp16.serialize_data(az_cdeg, dist_raw, refl, toh_us, product_id=0x22)
    # position packets at about the real rate (one per ~5 data packets), GPRMC of the last whole second
    pos_t_rel_us = t_rel_us[::5] + 300.0
    pos_unix = rig.start_unix + pos_t_rel_us * 1e-6
    sentences = [nmea.format_rmc(np.floor(u) - 0.0, rig.lat_deg, rig.lon_deg) for u in pos_unix]
    pos_toh = np.round(toh0_us + pos_t_rel_us).astype(np.int64) % 3_600_000_000
    pps = np.full(len(pos_toh), vlp16.PPS_LOCKED)
    if pps_lost_s is not None:
        pps[(pos_t_rel_us >= pps_lost_s[0] * 1e6) & (pos_t_rel_us < pps_lost_s[1] * 1e6)] = 0
    position = vlp16.serialize_position(pos_toh, pps, sentences)
    host_ns_data = np.round((rig.start_unix * 1e6 + t_rel_us + 400.0) * 1e3).astype(np.int64)
    host_ns_pos = np.round((rig.start_unix * 1e6 + pos_t_rel_us + 400.0) * 1e3).astype(np.int64)
    order = np.argsort(np.concatenate([host_ns_data, host_ns_pos]), kind="stable")
    payloads = [bytes(row) for row in data] + [bytes(row) for row in position]
    ts = np.concatenate([host_ns_data, host_ns_pos])[order]
    ports = np.concatenate([np.full(n, vlp16.DATA_PORT), np.full(len(position), vlp16.POSITION_PORT)])[order]
    return pcap.serialize_udp(ts, [payloads[i] for i in order], ports, ports)


def imu_stream(rig: StaticRig, duration_s: float, rate_hz: float = 250.0) -> bytes:
    """MIP IMU packets (accel, gyro, GPS timestamp) of an IMU at rest, level, FRD."""
    rng = np.random.default_rng(rig.seed + 1)
    n = int(duration_s * rate_hz)
    t_gps = timebase.utc_to_gps(rig.start_unix) + np.arange(n) / rate_hz
    week, tow = timebase.gps_to_week_tow(t_gps)
    cols = {"acc_x": rng.normal(0, 0.0067, n), "acc_y": rng.normal(0, 0.0067, n),
            "acc_z": -GRAVITY + rng.normal(0, 0.0067, n),
            "gyro_x": rng.normal(0, 1e-3, n), "gyro_y": rng.normal(0, 1e-3, n), "gyro_z": rng.normal(0, 1e-3, n),
            "gps_tow": tow, "gps_week": week,
            "gps_flags": np.full(n, mip.GPS_TIME_PPS_VALID | mip.GPS_TIME_INITIALIZED | mip.GPS_TIME_TOW_VALID
                                 | mip.GPS_TIME_WEEK_VALID)}
    return mip.serialize_data(mip.SET_IMU, [0x04, 0x05, 0x12], cols)


def gnss_solutions(rig: StaticRig, duration_s: float, rate_hz: float = 20.0) -> tuple[bytes, bytes]:
    """(NovAtel binary BESTPOS frames, RTKLIB .pos text) of the antenna at rest, RTK fixed."""
    rng = np.random.default_rng(rig.seed + 2)
    n = int(duration_s * rate_hz)
    t_gps = timebase.utc_to_gps(rig.start_unix) + np.arange(n) / rate_hz
    sd = 0.02
    m_per_deg = 111_320.0
    lat = rig.lat_deg + rng.normal(0, sd, n) / m_per_deg
    lon = rig.lon_deg + rng.normal(0, sd, n) / (m_per_deg * np.cos(np.radians(rig.lat_deg)))
    h = rig.h + rng.normal(0, sd, n)
    bestpos = novatel.body_records(novatel.ID_BESTPOS, {
        "sol_status": np.zeros(n), "pos_type": np.full(n, 50), "lat_deg": lat, "lon_deg": lon, "h": h,
        "undulation": np.full(n, 44.0), "sd_lat": np.full(n, sd), "sd_lon": np.full(n, sd), "sd_h": np.full(n, sd),
        "n_sv": np.full(n, 18), "n_sol_sv": np.full(n, 16)})
    binary = novatel.serialize_binary(novatel.ID_BESTPOS, t_gps, bestpos)
    pos = rtklib_pos.serialize({"t_gps": t_gps, "lat_deg": lat, "lon_deg": lon, "h": h, "q": np.ones(n),
                                "ns": np.full(n, 16), "sdn": np.full(n, sd), "sde": np.full(n, sd),
                                "sdu": np.full(n, sd), "ratio": np.full(n, 20.0)})
    return binary, pos

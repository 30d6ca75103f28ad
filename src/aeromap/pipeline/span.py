"""A NovAtel SPAN receiver's own INS solution as aeromap tables: a reference trajectory.

Input: a NovAtel byte stream (``raw/gnss.novatel`` or any log file) or a pcap/pcapng of the
receiver's TCP/UDP port, carrying INSPVAX (and optionally CORRIMUDATA, INSCOV). Output, as
self-describing Parquet (or CSV):

- the trajectory table (the columns of ``aeromap trajectory``'s, so ``evaluate trajectory
  --truth`` reads it): ``t_gps``, ``lat``/``lon`` (rad), ``h`` (ellipsoidal: height above MSL
  + undulation), ``n``/``e``/``d`` at the first usable epoch, ``vn``/``ve``/``vd``,
  ``roll``/``pitch``/``yaw``, their sd, ``ins_status`` and ``pos_type``;
- ``<name>.imu.<ext>`` from CORRIMUDATA: increments per IMU sample in FRD body axes;
- ``<name>.cov.<ext>`` from INSCOV: NED position and velocity covariances, attitude
  covariance about the north, east and down axes.

Frames: SPAN reports the attitude of its vehicle frame (x right, y forward, z up) in the
local level frame (x east, y north, z up) as azimuth (clockwise from north), pitch about the
right axis, then roll about the forward axis. That is the same rotation sequence about the
same physical axes as aeromap's ZYX Euler angles of the FRD body in NED, so roll, pitch and
yaw are SPAN's roll, pitch and azimuth in radians (tested through the rotation matrices).
The position is SPAN's output point (the IMU centre unless ``SETINSTRANSLATION`` moved it);
``lever_arm_body`` (m, FRD) is where that point sits in aeromap's body frame, and is removed
with the attitude. The SPAN vehicle frame is taken as aligned with aeromap's body frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aeromap import frames
from aeromap.errors import ConfigError
from aeromap.formats import novatel, pcap
from aeromap.pipeline.detect import detect
from aeromap.pipeline.files import map_file
from aeromap.pipeline.tables import origin_metadata, table_kind, write_table


def read_stream(path) -> novatel.NovatelData:
    """NovAtel logs of a raw stream, or of the TCP/UDP payloads of a pcap/pcapng (per flow)."""
    path = Path(path)
    if detect(path) == "pcap":
        buf = map_file(path)
        packets, _ = pcap.read_all(buf)
        datas = [novatel.parse(stream) for _, stream in pcap.flow_streams(buf, packets)]
        data = max(datas, key=lambda d: len(d.frames["offset"]), default=novatel.parse(b""))
    else:
        data = novatel.parse(map_file(path))
    return novatel.require_frames(data, str(path))


def reference_tables(data: novatel.NovatelData, lever_arm_body=(0.0, 0.0, 0.0), *, usable_only: bool = True):
    """(trajectory, imu, cov, origin) column tables from decoded SPAN logs; imu/cov are None
    without CORRIMUDATA/INSCOV. ``usable_only`` keeps INS states good, free or aligned."""
    iv = data.logs.get("inspvax")
    if iv is None or len(iv["t_gps"]) == 0:
        raise ConfigError("no INSPVAX log in the stream: log INSPVAXB (e.g. 'log inspvaxb ontime 0.05') on the "
                          "SPAN receiver")
    keep = np.isfinite(iv["t_gps"])
    if usable_only:
        keep &= np.isin(iv["ins_status"], list(novatel.INS_USABLE))
    if not keep.any():
        states = {novatel.INS_STATUS.get(int(s), str(s)) for s in np.unique(iv["ins_status"])}
        raise ConfigError(f"no INSPVAX epoch with a usable INS status (found {', '.join(sorted(states))})")
    order = np.argsort(iv["t_gps"][keep], kind="stable")
    sel = {k: np.asarray(v)[keep][order] for k, v in iv.items()}
    lat, lon, h = np.radians(sel["lat_deg"]), np.radians(sel["lon_deg"]), sel["h"]
    roll, pitch = np.radians(sel["roll_deg"]), np.radians(sel["pitch_deg"])
    yaw = frames.wrap_angle(np.radians(sel["azimuth_deg"]))
    origin = (float(lat[0]), float(lon[0]), float(h[0]))
    ned = frames.geodetic_to_ned(lat, lon, h, *origin)
    lever = np.asarray(lever_arm_body, np.float64)
    if np.any(lever != 0):
        ned = ned - frames.euler_to_dcm(roll, pitch, yaw) @ lever
        lat, lon, h = frames.ned_to_geodetic(ned, *origin)
    traj = {"t_gps": sel["t_gps"], "lat": lat, "lon": lon, "h": h, "n": ned[:, 0], "e": ned[:, 1], "d": ned[:, 2],
            "vn": sel["north_vel"], "ve": sel["east_vel"], "vd": -sel["up_vel"], "roll": roll, "pitch": pitch,
            "yaw": yaw, "sd_n": sel["sd_lat"].astype(np.float64), "sd_e": sel["sd_lon"].astype(np.float64),
            "sd_d": sel["sd_h"].astype(np.float64), "sd_vn": sel["sd_north_vel"].astype(np.float64),
            "sd_ve": sel["sd_east_vel"].astype(np.float64), "sd_vd": sel["sd_up_vel"].astype(np.float64),
            "sd_roll": np.radians(sel["sd_roll_deg"].astype(np.float64)),
            "sd_pitch": np.radians(sel["sd_pitch_deg"].astype(np.float64)),
            "sd_yaw": np.radians(sel["sd_azimuth_deg"].astype(np.float64)),
            "ins_status": sel["ins_status"].astype(np.int64), "pos_type": sel["pos_type"].astype(np.int64)}
    imu = cov = None
    ci = data.logs.get("corrimudata")
    if ci is not None and len(ci["t_gps"]):
        # vehicle frame x right, y forward, z up -> FRD: forward = y, right = x, down = -z
        imu = {"t_gps": ci["t_gps"], "dtheta_x": ci["roll_rate"], "dtheta_y": ci["pitch_rate"],
               "dtheta_z": -ci["yaw_rate"], "dvel_x": ci["longitudinal_acc"], "dvel_y": ci["lateral_acc"],
               "dvel_z": -ci["vertical_acc"]}
    ic = data.logs.get("inscov")
    if ic is not None and len(ic["t_gps"]):
        cov = {"t_gps": ic["t_gps"]}
        for name, key, scale in (("pos", "pos_cov", 1.0), ("att", "att_cov", np.radians(1.0) ** 2),
                                 ("vel", "vel_cov", 1.0)):
            c = _enu_to_ned(ic[key].reshape(-1, 3, 3)) * scale
            for (i, a), (j, b) in ((p, q) for p in enumerate("ned") for q in enumerate("ned")):
                if j >= i:
                    cov[f"{name}_cov_{a}{b}"] = c[:, i, j]
    return traj, imu, cov, origin


def _enu_to_ned(c: np.ndarray) -> np.ndarray:
    """3x3 covariances in the local level frame (x east, y north, z up) -> NED."""
    T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    return T @ c @ T.T


_UNIT_SAMPLE = "per IMU sample (the log does not carry the IMU rate)"
IMU_FIELDS = {**{f"dtheta_{k}": {"unit": "rad", "frame": "FRD body", "description": f"angle increment {_UNIT_SAMPLE}"}
                 for k in "xyz"},
              **{f"dvel_{k}": {"unit": "m/s", "frame": "FRD body",
                               "description": f"velocity increment {_UNIT_SAMPLE}, gravity and Earth rate removed"}
                 for k in "xyz"}}
TRAJECTORY_FIELDS = {"ins_status": {"values": {str(k): v for k, v in novatel.INS_STATUS.items()}},
                     "pos_type": {"values": {str(k): v for k, v in novatel.POSITION_TYPE.items()}},
                     "sd_n": {"unit": "m", "frame": "NED", "description": "1-sigma (SPAN's latitude sd)"},
                     "sd_e": {"unit": "m", "frame": "NED", "description": "1-sigma (SPAN's longitude sd)"}}


def cov_fields(cov: dict) -> dict:
    units = {"pos": "m^2", "att": "rad^2", "vel": "(m/s)^2"}
    return {k: {"unit": units[k[:3]], "frame": "NED" if k[:3] != "att" else "about the north, east, down axes"}
            for k in cov if k != "t_gps"}


def write_reference(source, out, *, lever_arm_body=(0.0, 0.0, 0.0), usable_only: bool = True) -> dict:
    """Write the SPAN reference tables of ``source`` next to ``out`` (.parquet or .csv); returns a summary."""
    out = Path(out)
    kind = table_kind(out)
    if kind not in ("parquet", "csv"):
        raise ConfigError(f"{out}: the reference trajectory is written as .parquet or .csv")
    data = read_stream(source)
    traj, imu, cov, origin = reference_tables(data, lever_arm_body, usable_only=usable_only)
    about = {"source": str(source), "origin": origin_metadata(origin),
             "configuration": {"lever_arm_body_m": list(map(float, lever_arm_body)), "usable_only": usable_only},
             "attitude": "SPAN roll, pitch, azimuth = ZYX Euler of the FRD body in NED"}
    out.parent.mkdir(parents=True, exist_ok=True)
    write_table(out, traj, kind, metadata={"product": "SPAN INS reference trajectory (INSPVAX)", **about},
                fields=TRAJECTORY_FIELDS)
    written = [str(out)]
    if imu is not None:
        path = out.with_name(out.stem + ".imu" + out.suffix)
        write_table(path, imu, kind, metadata={"product": "SPAN corrected IMU increments (CORRIMUDATA)", **about},
                    fields=IMU_FIELDS)
        written.append(str(path))
    if cov is not None:
        path = out.with_name(out.stem + ".cov" + out.suffix)
        write_table(path, cov, kind, metadata={"product": "SPAN INS covariances (INSCOV)", **about},
                    fields=cov_fields(cov))
        written.append(str(path))
    states, counts = np.unique(traj["ins_status"], return_counts=True)
    return {"written": written, "epochs": int(len(traj["t_gps"])), "t_start_gps": float(traj["t_gps"][0]),
            "t_end_gps": float(traj["t_gps"][-1]), "imu_records": 0 if imu is None else int(len(imu["t_gps"])),
            "covariances": 0 if cov is None else int(len(cov["t_gps"])),
            "ins_status": {novatel.INS_STATUS.get(int(s), str(s)): int(c) for s, c in zip(states, counts)},
            "origin_lat_lon_rad_h_m": list(origin)}

"""Importers: public GNSS/INS data sets into aeromap flight folders.

``import_imu_csv`` turns an IMU CSV (column order, units and time base given by the
caller) plus an RTKLIB solution into a flight folder with the same layout the simulator
writes: ``raw/imu.mip`` (MIP IMU packets with GPS timestamps, sensor axes, SI values
rounded to float32 as the device would send them), ``raw/gnss.pos`` (the solution
copied byte for byte) and ``flight.toml`` (the rig and where everything came from).
"""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aeromap.errors import ConfigError, in_file
from aeromap.frames import STANDARD_GRAVITY
from aeromap.formats import csv_numeric, mip, rtklib_pos, rtklib_tag
from aeromap.pipeline.files import staged_folder
from aeromap.rig import dump_flight_toml, load_flight_toml
from aeromap.timebase import format_gps, gps_to_week_tow

ACCEL_UNITS = {"g": STANDARD_GRAVITY, "mps2": 1.0}
GYRO_UNITS = {"dps": np.pi / 180.0, "radps": 1.0}
COLUMN_NAMES = ("ax", "ay", "az", "gx", "gy", "gz", "t")


@dataclass
class CsvLayout:
    columns: tuple = COLUMN_NAMES  # names in file order; "_" for a column to ignore
    accel_unit: str = "g"
    gyro_unit: str = "dps"
    time_base: str = "tag"  # tag: device ticks mapped through an RTKLIB .tag file; gps: GPS seconds
    time_offset_s: float = 0.0
    trim_edges: bool = True  # the first and last rows of a live log are often partial

    def check(self) -> None:
        missing = [c for c in COLUMN_NAMES if c not in self.columns]
        if missing:
            raise ConfigError(f"--columns must name {', '.join(COLUMN_NAMES)} (missing {', '.join(missing)})")
        if self.accel_unit not in ACCEL_UNITS or self.gyro_unit not in GYRO_UNITS:
            raise ConfigError(f"units: accel {sorted(ACCEL_UNITS)}, gyro {sorted(GYRO_UNITS)}")
        if self.time_base not in ("tag", "gps"):
            raise ConfigError(f"time base must be tag or gps, got {self.time_base!r}")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def imu_times(ticks: np.ndarray, tag: rtklib_tag.TimeTag) -> np.ndarray:
    """Device ticks -> GPS time: the first and last tick mapped onto the tag's start and end."""
    t0, t1 = float(ticks[0]), float(ticks[-1])
    if t1 <= t0:
        raise ConfigError("IMU ticks do not increase from the first to the last row")
    return tag.t_start_gps + (ticks - t0) * ((tag.t_end_gps - tag.t_start_gps) / (t1 - t0))


def _read(path: Path, what: str) -> bytes:
    if not path.is_file():
        raise ConfigError(f"{path}: {'is a folder' if path.is_dir() else 'no such file'}; expected {what}")
    return path.read_bytes()


def import_imu_csv(csv_path, gnss_path, rig_path, out, layout: CsvLayout, tag_path=None, *, force: bool = False) -> dict:
    """Write the flight folder ``out`` (absent or empty, unless ``force``: then replaced whole; nothing
    is left of a failed import); returns a summary (rows, skipped, span, rates)."""
    layout.check()
    csv_path, gnss_path, out = Path(csv_path), Path(gnss_path), Path(out)
    rig, _ = load_flight_toml(rig_path)
    with in_file(csv_path):
        values, skipped = csv_numeric.parse(_read(csv_path, "an IMU CSV file"), columns=len(layout.columns))
    if layout.trim_edges and len(values) > 2:
        values = values[1:-1]
        skipped.add("edge_row", 2)
    col = {name: values[:, i] for i, name in enumerate(layout.columns) if name != "_"}
    if layout.time_base == "tag":
        if tag_path is None:
            raise ConfigError("--time-base tag needs --tag FILE")
        with in_file(tag_path):
            tag = rtklib_tag.parse(_read(Path(tag_path), "an RTKLIB .tag file"))
        t_gps = imu_times(col["t"], tag)
    else:
        t_gps = col["t"].astype(np.float64)
    t_gps = t_gps + layout.time_offset_s
    backwards = int((np.diff(t_gps) <= 0).sum())
    if backwards:
        keep = np.concatenate([[True], np.diff(t_gps) > 0])
        skipped.add("time_not_increasing", int((~keep).sum()))
        t_gps = t_gps[keep]
        col = {k: v[keep] for k, v in col.items()}
    with in_file(gnss_path):
        solution = rtklib_pos.parse(_read(gnss_path, "an RTKLIB .pos solution"))
    if len(t_gps) < 2:
        raise ConfigError(f"{csv_path}: {len(t_gps)} usable IMU rows; at least 2 are needed")
    gnss_t = solution.columns["t_gps"]
    if t_gps[-1] < gnss_t[0] or t_gps[0] > gnss_t[-1]:
        raise ConfigError(f"{csv_path}: the IMU times {format_gps(t_gps[0])} .. {format_gps(t_gps[-1])} do not overlap "
                          f"the GNSS solution's {format_gps(gnss_t[0])} .. {format_gps(gnss_t[-1])}; check "
                          "--time-base, --tag and --time-offset")
    week, tow = gps_to_week_tow(t_gps)
    a, g = ACCEL_UNITS[layout.accel_unit], GYRO_UNITS[layout.gyro_unit]
    flags = mip.GPS_TIME_TOW_VALID | mip.GPS_TIME_WEEK_VALID | mip.GPS_TIME_INITIALIZED
    stream = mip.serialize_imu(np.stack([col["ax"], col["ay"], col["az"]], 1) * a,
                               np.stack([col["gx"], col["gy"], col["gz"]], 1) * g, week, tow, flags)
    rate = float(1.0 / np.median(np.diff(t_gps)))
    meta = {"name": out.name, "simulated": False, "imported": True, "start_gps": float(t_gps[0]),
            "duration_s": float(t_gps[-1] - t_gps[0]),
            "sources": {"imu_csv": str(csv_path), "imu_csv_sha256": _sha256(csv_path),
                        "gnss": str(gnss_path), "gnss_sha256": _sha256(gnss_path),
                        **({"tag": str(tag_path), "tag_sha256": _sha256(Path(tag_path))} if tag_path else {})},
            "import": {"columns": list(layout.columns), "accel_unit": layout.accel_unit,
                       "gyro_unit": layout.gyro_unit, "time_base": layout.time_base,
                       "time_offset_s": layout.time_offset_s, "trim_edges": layout.trim_edges}}
    if abs(rate - rig.imu.rate_hz) > 0.05 * rig.imu.rate_hz:
        meta["warning"] = f"IMU rate in the data {rate:.2f} Hz differs from the rig's {rig.imu.rate_hz} Hz"
    with staged_folder(out, force=force) as folder:
        (folder / "raw").mkdir()
        (folder / "raw/imu.mip").write_bytes(stream)
        shutil.copyfile(gnss_path, folder / "raw/gnss.pos")
        (folder / "flight.toml").write_text(dump_flight_toml(rig, meta))
    return {"imu_rows": len(t_gps), "imu_rate_hz": rate, "skipped": skipped.as_dict(), "imu_start_gps": float(t_gps[0]),
            "imu_end_gps": float(t_gps[-1]), "gnss_epochs": int(len(gnss_t)), "gnss_start_gps": float(gnss_t[0]),
            "gnss_end_gps": float(gnss_t[-1]), "warning": meta.get("warning")}

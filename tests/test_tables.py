"""Parquet products describe themselves: file metadata and each column's unit and frame."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from aeromap import SOFTWARE
from aeromap.cli.main import app
from aeromap.nav import ins
from aeromap.pipeline import trajectory
from aeromap.pipeline.inspect import inspect_file
from aeromap.pipeline.tables import read_table, read_table_metadata, write_table

runner = CliRunner()


def test_metadata_round_trip_and_standard_fields(tmp_path):
    path = tmp_path / "t.parquet"
    cols = {"t_gps": np.arange(3.0) + 1e9, "lat": np.zeros(3), "x": np.ones(3, np.float32), "code": np.arange(3)}
    write_table(path, cols, metadata={"product": "test", "origin": {"lat_rad": np.float64(0.5)}},
                fields={"x": {"unit": "m", "frame": "sensor"}, "code": {"values": {"0": "a", "1": "b"}},
                        "lat": {"description": "antenna"}})
    m = read_table_metadata(path)
    assert m["rows"] == 3 and m["file"]["producer"] == SOFTWARE and m["file"]["product"] == "test"
    assert m["file"]["origin"] == {"lat_rad": 0.5} and m["file"]["time_scale"].startswith("GPS time")
    assert m["fields"]["t_gps"]["unit"] == "s" and m["fields"]["lat"] == {
        "unit": "rad", "frame": "WGS84 geodetic latitude", "description": "antenna"}
    assert m["fields"]["x"] == {"unit": "m", "frame": "sensor"} and m["fields"]["code"]["values"]["1"] == "b"
    # what a pyarrow (or pandas/polars through pyarrow) user sees
    schema = pq.read_schema(path)
    assert schema.field("x").metadata[b"unit"] == b"m" and json.loads(schema.metadata[b"product"]) == "test"
    back = read_table(path)
    assert back["x"].dtype == np.float32 and np.array_equal(back["code"], cols["code"])
    with pytest.raises(ValueError, match="units"):
        write_table(tmp_path / "bad.parquet", cols, fields={"x": {"units": "m"}})
    write_table(tmp_path / "t.csv", cols, metadata={"product": "test"})  # CSV: plain, no metadata
    assert (tmp_path / "t.csv").read_text().splitlines()[0] == "t_gps,lat,x,code"


def test_trajectory_products_carry_origin_configuration_and_flag_meanings(tmp_path):
    n = 4
    cols = {k: np.zeros(n) for k in ("t_gps", "lat", "lon", "h", "n", "e", "d", "roll", "pitch", "yaw")}
    epochs = {"t_gps": np.zeros(2), "flag": np.array([ins.ACCEPTED, ins.OUTLIER]), "quality": np.array([1, 2])}
    meta = {"flight": "/f", "filter": "ins", "smoothed": True, "imu": "imu.mip", "gnss": "gnss.pos",
            "origin_lat_lon_rad_h_m": [0.87, 0.25, 150.0], "options": {"zupt": False}}
    out = trajectory.write(trajectory.TrajectoryProduct(cols, epochs, meta), tmp_path / "traj.parquet")
    m = read_table_metadata(out)
    assert m["file"]["origin"]["h_m"] == 150.0 and m["file"]["origin"]["lat_deg"] == pytest.approx(np.degrees(0.87))
    assert m["file"]["configuration"] == {"zupt": False} and m["file"]["filter"] == "ins"
    assert m["fields"]["roll"]["unit"] == "rad" and "NED" in m["fields"]["n"]["frame"]
    e = read_table_metadata(trajectory.sidecars(out)[0])
    assert e["fields"]["flag"]["values"][str(ins.OUTLIER)] == ins.FLAG_NAMES[ins.OUTLIER]
    assert e["fields"]["quality"]["values"]["1"] == "fix" and e["file"]["product"] == "trajectory GNSS epochs"


def test_inspect_prints_a_products_metadata(data_dir, tmp_path):
    table = tmp_path / "returns.parquet"
    r = runner.invoke(app, ["lidar", "decode", str(data_dir / "vlp16/rlu_vlp16_100pkts_with_pos.pcap"),
                            "--out", str(table)])
    assert r.exit_code == 0, r.output
    s = inspect_file(table)
    assert s["format"] == "parquet" and s["product"] == "lidar returns" and s["records"] > 10_000
    assert s["metadata"]["time_source"].startswith("undated") and s["metadata"]["time_scale"].startswith("lidar clock")
    assert s["columns"]["azimuth"]["unit"] == "rad" and s["columns"]["return_type"]["values"]["3"].startswith("both")
    r = runner.invoke(app, ["inspect", str(table)])
    assert r.exit_code == 0 and "lidar returns" in r.output and "sensor frame" in r.output

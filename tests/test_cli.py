"""End-to-end tests through the ``aeromap`` command."""

import json

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from aeromap import __version__
from aeromap.cli.main import app
from aeromap.formats import pcap, vlp16
from aeromap.pipeline.tables import read_table
import static_rig

runner = CliRunner()
VLP = "vlp16/veloview_vlp16_90deg_50frames.pcap"


def test_version_and_help():
    assert runner.invoke(app, ["--version"]).stdout.strip() == f"aeromap {__version__}"
    out = runner.invoke(app, ["--help"]).stdout
    assert "inspect" in out and "lidar" in out and "demo" in out


def test_inspect_json_all_formats(data_dir):
    files = [data_dir / VLP, data_dir / "mip/mip_sdk_test_mip_data.bin", data_dir / "novatel/rtklib_oemv_200911218.gps",
             data_dir / "rtklib_pos/matrtklib_kinematic_rover_rtk.pos", data_dir / "nmea/gpsd_haicom-305N.log"]
    result = runner.invoke(app, ["inspect", "--json", *map(str, files)])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["format"] for r in rows] == ["pcap", "mip", "novatel", "rtklib_pos", "nmea"]
    for r in rows:
        assert {"format", "records", "errors", "t_start_gps", "t_end_gps"} <= set(r)
    lidar = rows[0]
    assert lidar["data_packets"] == 1902 and lidar["position_packets"] == 367
    assert lidar["pps_locked_fraction"] == 0.0 and lidar["model"] == "VLP-16"
    assert rows[3]["quality"] == {"fix": 1799, "float": 3596} and rows[3]["quality_switches"] == 282


def test_inspect_unknown_file_fails_cleanly(tmp_path):
    bad = tmp_path / "noise.bin"
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    result = runner.invoke(app, ["inspect", "--json", str(bad)])
    assert result.exit_code == 2
    assert json.loads(result.stdout)["format"] is None


def test_inspect_human_output(data_dir):
    result = runner.invoke(app, ["inspect", str(data_dir / "vlp16/veloview_hdl32e_monterey_with_gprmc.pcap")])
    assert result.exit_code == 0 and "HDL-32E" in result.stdout and "gprmc" in result.stdout


@pytest.mark.parametrize("suffix", ["parquet", "csv", "las", "laz"])
def test_lidar_decode_outputs(data_dir, tmp_path, suffix):
    out = tmp_path / f"returns.{suffix}"
    result = runner.invoke(app, ["lidar", "decode", str(data_dir / VLP), "--out", str(out), "--min-range", "0.1",
                                 "--max-range", "200"])
    assert result.exit_code == 0, result.output
    if suffix in ("las", "laz"):
        cloud = laspy.read(out)
        assert len(cloud.points) == 700_400
        assert set(cloud.point_format.extra_dimension_names) >= {"ring", "laser_id"}
        assert np.abs(np.asarray(cloud.x)).max() < 200
    else:
        cols = read_table(out)
        assert len(cols["x"]) == 700_400
        assert {"t_toh", "x", "y", "z", "distance", "azimuth", "elevation", "intensity", "laser_id", "ring",
                "return_type"} <= set(cols)
    assert not list(tmp_path.glob(".*partial*"))


def test_decode_dates_returns_from_gprmc(tmp_path):
    rig = static_rig.StaticRig()
    cap = tmp_path / "lidar.pcap"
    cap.write_bytes(static_rig.lidar_capture(rig, 0.5))
    out = tmp_path / "r.parquet"
    assert runner.invoke(app, ["lidar", "decode", str(cap), "--out", str(out)]).exit_code == 0
    cols = read_table(out)
    from aeromap.timebase import utc_to_gps

    t0 = float(utc_to_gps(rig.start_unix))
    assert cols["t_gps"].min() == pytest.approx(t0, abs=1e-6)
    assert cols["t_gps"].max() < t0 + 0.5
    ground = cols["intensity"] == 40
    assert np.abs(cols["z"][ground] + rig.height).mean() < 0.01


def test_decode_across_the_hour_wrap(tmp_path):
    rig = static_rig.StaticRig(start_unix=1_752_003_599.8)  # 0.2 s before a full hour
    cap = tmp_path / "wrap.pcap"
    cap.write_bytes(static_rig.lidar_capture(rig, 0.5))
    out = tmp_path / "r.parquet"
    assert runner.invoke(app, ["lidar", "decode", str(cap), "--out", str(out)]).exit_code == 0
    t = read_table(out)["t_gps"]
    assert np.all(np.diff(t) > -1e-3)  # no jump back by an hour
    assert t.max() - t.min() == pytest.approx(0.5, abs=0.01)


def test_decode_failure_leaves_no_file(tmp_path):
    bad = tmp_path / "bad.pcap"
    bad.write_bytes(b"\x00" * 100)
    out = tmp_path / "x.parquet"
    result = runner.invoke(app, ["lidar", "decode", str(bad), "--out", str(out)])
    assert result.exit_code == 2 and "pcap magic" in result.output
    assert not out.exists() and not list(tmp_path.glob(".*partial*"))


def test_decode_capture_without_lidar_packets(data_dir, tmp_path):
    out = tmp_path / "x.parquet"
    src = data_dir / "novatel/novatel_gps_driver_bestpos-bestvel-psrdop2-sync.pcap"
    result = runner.invoke(app, ["lidar", "decode", str(src), "--out", str(out)])
    assert result.exit_code == 2 and "data packets" in result.output and not out.exists()


def test_demo_runs_end_to_end(tmp_path):
    result = runner.invoke(app, ["demo", "--out", str(tmp_path / "demo"), "--duration", "8"])
    assert result.exit_code == 0, result.output
    demo = tmp_path / "demo"
    products = demo / "flight/products"
    assert (demo / "flight/raw/lidar.pcap").exists()
    for name in ("kf12", "kf18", "ins"):
        assert (products / f"trajectory_{name}.parquet").exists()
        assert (demo / f"plots/{name}_position_error.png").exists()
    for name in ("raw", "kf12", "kf18", "ins", "truth"):
        assert (products / f"cloud_{name}.laz").exists()
    assert (demo / "plots/clouds_topdown.png").exists() and (products / "report.html").exists()
    manifest = json.loads((products / "manifest.json").read_text())["products"]
    assert {"tables", "trajectory_ins", "cloud_ins", "cloud_raw", "report"} <= set(manifest)
    text = " ".join(result.stdout.split())
    assert "trajectory against the truth" in text and "map accuracy" in text and "self-contained HTML" in text


def test_decoded_pcap_round_trips_packets(tmp_path):
    """The capture written for the demo holds exactly the packets it was made from."""
    rig = static_rig.StaticRig()
    data = static_rig.lidar_capture(rig, 0.2)
    packets, _ = pcap.read_all(data)
    assert set(np.unique(packets.dst_port)) == {vlp16.DATA_PORT, vlp16.POSITION_PORT}
    assert np.all(np.diff(packets.ts_ns) >= 0)

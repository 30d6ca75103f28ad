import json

import pytest
from typer.testing import CliRunner

from aeromap.cli.main import app
import static_rig

runner = CliRunner()


def _flight(tmp_path, duration, pps_lost=None, with_imu=True):
    rig = static_rig.StaticRig()
    raw = tmp_path / "flight" / "raw"
    raw.mkdir(parents=True)
    (raw / "lidar.pcap").write_bytes(static_rig.lidar_capture(rig, duration, pps_lost_s=pps_lost))
    if with_imu:
        (raw / "imu.mip").write_bytes(static_rig.imu_stream(rig, duration))
    nov, pos = static_rig.gnss_solutions(rig, duration)
    (raw / "gnss.novatel").write_bytes(nov)
    (raw / "gnss.pos").write_bytes(pos)
    return raw.parent


def _stats(flight):
    result = runner.invoke(app, ["stats", str(flight), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_stats_of_a_clean_recording(tmp_path):
    flight = _flight(tmp_path, 6.0)
    before = {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in (flight / "raw").iterdir()}
    s = _stats(flight)
    assert s["duration_s"] == pytest.approx(6.0, abs=0.01)
    for name, rate in (("lidar", 754), ("imu", 250), ("gnss", 20)):
        e = s["sensors"][name]
        assert e["rate_hz"] == pytest.approx(rate, rel=0.01) and e["valid"] > 0 and e["records"] >= e["valid"]
    assert s["all_valid_fraction"] == pytest.approx(1.0, abs=0.02)
    assert s["trajectory_valid_fraction"] == pytest.approx(1.0, abs=0.02)
    assert len(s["all_valid_intervals"]) == 1
    assert before == {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in (flight / "raw").iterdir()}


def test_lost_pps_window_is_excluded(tmp_path):
    s = _stats(_flight(tmp_path, 8.0, pps_lost=(3.0, 5.0)))
    assert s["all_valid_fraction"] == pytest.approx(0.75, abs=0.02)  # 2 of 8 s without PPS lock
    assert s["trajectory_valid_fraction"] == pytest.approx(1.0, abs=0.02)
    assert len(s["all_valid_intervals"]) == 2
    lidar = s["sensors"]["lidar"]
    assert lidar["valid"] == pytest.approx(0.75 * lidar["data_packets"], rel=0.03)


def test_missing_sensor_file(tmp_path):
    s = _stats(_flight(tmp_path, 3.0, with_imu=False))
    assert s["sensors"]["imu"]["missing"] and s["trajectory_valid_fraction"] == 0.0


def test_not_a_flight_folder(tmp_path):
    result = runner.invoke(app, ["stats", str(tmp_path)])
    assert result.exit_code == 2 and "flight folder" in " ".join(result.output.split())

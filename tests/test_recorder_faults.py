"""The recorder's failures: a sensor that cannot start, one allowed to be missing, a sensor thread that
dies. Nothing that reached the machine is lost, and the exit code says whether the recording is complete."""

import json
import socket
import subprocess
import sys
import threading
import urllib.request

import numpy as np
import pytest

from typer.testing import CliRunner

import reliability
from aeromap.cli.main import app
from aeromap.field.bridge import TcpBridge
from aeromap.field.emulators import ImuEmulator, LidarEmulator
from aeromap.field.recorder import INCOMPLETE, Recorder, SensorError
from aeromap.formats import pcap
from aeromap.rig import load_flight_toml
from test_field import _free_tcp_port, _wait

reliability.expect("recorder", 6)
CAPTURE = "vlp16/rlu_vlp16_100pkts_with_pos.pcap"
EXE = [sys.executable, "-m", "aeromap.cli.main"]


def _busy_udp(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("0.0.0.0", port))
    return s


def test_a_sensor_that_cannot_start_stops_the_recording_before_it_begins(rig_file, tmp_path):
    rig, _ = load_flight_toml(rig_file)
    busy = _busy_udp(rig.lidar.data_port)
    try:
        r = CliRunner().invoke(app, ["record", "--rig", str(rig_file), "--out", str(tmp_path / "flights"),
                                     "--no-serial", "--duration", "1"])
    finally:
        busy.close()
    assert r.exit_code == 2 and len(r.output.splitlines()) == 1, r.output
    assert f"lidar: cannot listen on UDP 0.0.0.0:{rig.lidar.data_port}" in r.output
    assert "--allow-missing lidar" in r.output and not (tmp_path / "flights").exists()
    reliability.record("recorder", "lidar UDP port in use", "refused before anything was made (one line naming "
                       "the port and --allow-missing)", "no flight folder", r.exit_code)
    with pytest.raises(SensorError, match="imu: cannot open .*imu-link"):  # the serial ports too
        Recorder(rig_file, tmp_path / "flights", serial=True, host="127.0.0.1", echo=lambda m: None)
    assert not (tmp_path / "flights").exists()
    reliability.record("recorder", "IMU serial port absent", "refused before anything was made", "no flight folder",
                       2)


def test_a_sensor_allowed_to_be_missing_is_said_loudly_and_recorded_when_it_comes(data_dir, rig_file, tmp_path):
    rig, _ = load_flight_toml(rig_file)
    busy = _busy_udp(rig.lidar.data_port)
    status_port = _free_tcp_port()
    proc = subprocess.Popen(EXE + ["record", "--rig", str(rig_file), "--out", str(tmp_path / "flights"), "--no-serial",
                                   "--allow-missing", "lidar", "--duration", "5", "--quiet", "--status-port",
                                   str(status_port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = f"http://127.0.0.1:{status_port}/status"

        def status():
            try:
                return json.loads(urllib.request.urlopen(url, timeout=2).read())
            except OSError:
                return None

        assert _wait(lambda: status() is not None, 60)
        s = status()
        assert s["sensors"]["lidar"]["missing"] is True and s["complete"] is False and "lidar missing" in s["incomplete"]
        busy.close()  # the port is freed: the recorder takes it within a second and records what comes
        assert _wait(lambda: status()["sensors"]["lidar"]["missing"] is False, 5)
        sent = LidarEmulator(data_dir / CAPTURE, data_port=rig.lidar.data_port, position_port=rig.lidar.position_port,
                             speed=20.0).run()
        out, err = proc.communicate(timeout=60)
    finally:
        busy.close()
        if proc.poll() is None:
            proc.kill()
    folder = next((tmp_path / "flights").iterdir())
    log = (folder / "session.log").read_text()
    assert proc.returncode == 3, out + err
    assert "MISSING lidar: cannot listen on UDP" in log and "lidar: started after" in log
    assert "recording INCOMPLETE" in err and "lidar missing for the first" in (folder / INCOMPLETE).read_text()
    assert len(pcap.read_all(np.fromfile(folder / "raw/lidar.pcap", np.uint8))[0]) == sent
    reliability.record("recorder", "lidar port in use, --allow-missing lidar, freed after a while",
                       "MISSING in log and status (complete: false); lidar started when freed; INCOMPLETE kept",
                       f"{sent} of {sent} packets sent after it started recorded", proc.returncode)


def test_a_dead_lidar_thread_is_restarted_and_loses_nothing(data_dir, rig_file, tmp_path):
    rig, _ = load_flight_toml(rig_file)
    rec = Recorder(rig_file, tmp_path / "flights", serial=False, host="127.0.0.1", echo=lambda m: None)
    real_flush, calls = rec._flush_udp, []

    def dies_once(f, batch, c):
        calls.append(len(batch))
        if len(calls) == 2:  # mid-flight, with packets read and not yet written
            raise RuntimeError("injected fault")
        real_flush(f, batch, c)

    rec._flush_udp = dies_once
    rec.start()
    sent = LidarEmulator(data_dir / CAPTURE, data_port=rig.lidar.data_port, position_port=rig.lidar.position_port,
                         loop=5, speed=10.0).run()
    assert _wait(lambda: rec.status()["sensors"]["lidar"]["packets_total"] == sent, 10)
    s = rec.status()
    rec.stop()
    packets, _ = pcap.read_all(np.fromfile(rec.folder / "raw/lidar.pcap", np.uint8))
    log = (rec.folder / "session.log").read_text()
    assert len(calls) > 2 and len(packets) == sent and s["sensors"]["lidar"]["restarts"] == 1
    assert "lidar: recording thread died (RuntimeError: injected fault); restarting it" in log
    assert not s["complete"] and rec.incomplete == ["lidar thread died (RuntimeError) and was restarted"]
    assert (rec.folder / INCOMPLETE).read_text().startswith("lidar thread died")
    reliability.record("recorder", "lidar thread dies mid-flight (exception while writing a batch)",
                       "restarted, logged, counted in the status; the batch it held was written by its successor",
                       f"{sent} of {sent} packets recorded", 3)


def test_a_dead_imu_thread_is_restarted_and_the_stream_stays_byte_for_byte(data_dir, rig_file, tmp_path):
    data = (data_dir / "mip/mip_sdk_test_mip_data.bin").read_bytes()[:120_000]
    em = ImuEmulator(tmp_path / "imu-link", data, speed=5.0)  # about the 921 600-baud port's rate
    bridge = TcpBridge(0, log=lambda m: None)
    rec = Recorder(rig_file, tmp_path / "flights", serial=True, host="127.0.0.1", echo=lambda m: None, bridge=bridge,
                   allow_missing=("gnss",))
    real_feed, calls = rec._feed_bridge, []

    def dies_once(chunk):
        calls.append(len(chunk))
        if len(calls) == 5:
            raise ValueError("injected fault")
        real_feed(chunk)

    rec._feed_bridge = dies_once
    rec.start()
    streamer = threading.Thread(target=em.stream)
    streamer.start()
    streamer.join(30)
    assert _wait(lambda: rec.counters["imu"]["bytes"] >= len(em.sent), 5)
    s = rec.status()
    rec.stop()
    bridge.close()
    em.close()
    recorded = (rec.folder / "raw/imu.mip").read_bytes()
    assert recorded == bytes(em.sent) and em.overflow == 0 and s["sensors"]["imu"]["restarts"] == 1
    assert "imu: recording thread died (ValueError: injected fault)" in (rec.folder / "session.log").read_text()
    assert "imu thread died (ValueError) and was restarted" in rec.incomplete
    reliability.record("recorder", "IMU thread dies mid-flight (exception in the bridge feed)",
                       "restarted on the same open port, logged, counted", f"{len(recorded)} of {len(em.sent)} bytes, "
                       "identical", 3)


def test_the_record_command_maps_an_incomplete_recording_to_exit_3(rig_file, tmp_path):
    """No lidar packet at all: a recording that says it is complete would be lying."""
    r = CliRunner().invoke(app, ["record", "--rig", str(rig_file), "--out", str(tmp_path / "flights"), "--no-serial",
                                 "--duration", "0.5", "--quiet"])
    folder = next((tmp_path / "flights").iterdir())
    assert r.exit_code == 3 and "warning: recording INCOMPLETE: no lidar packet received" in r.output
    assert (folder / INCOMPLETE).read_text() == "no lidar packet received\n"
    reliability.record("recorder", "lidar sends nothing", "recording runs; INCOMPLETE says why",
                       "empty valid capture", r.exit_code)

"""In the field: recorders against the emulators (byte for byte), the IMU command service, live status."""

import json
import socket
import threading
import time
import urllib.request

import numpy as np
import pytest
import serial

from aeromap.field import status as live
from aeromap.field.emulators import ImuEmulator, LidarEmulator, SerialEmulator, novatel_chunks
from aeromap.field.imu_service import ImuCommandError, MipSession, configure
from aeromap.field.recorder import Recorder
from aeromap.formats import mip, pcap
from aeromap.rig import Rig, load_flight_toml

import reliability

reliability.expect("recorder", 4)


def _free_ports(n):
    from bench.soak import _free_udp_ports

    return _free_udp_ports(n)


def _wait(cond, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return False


def test_lidar_recorded_byte_for_byte(data_dir, rig_file, tmp_path):
    rig, _ = load_flight_toml(rig_file)
    rec = Recorder(rig_file, tmp_path / "flights", serial=False, host="127.0.0.1", echo=lambda m: None)
    rec.start()
    time.sleep(0.2)
    em = LidarEmulator(data_dir / "vlp16/rlu_vlp16_100pkts_with_pos.pcap", data_port=rig.lidar.data_port,
                       position_port=rig.lidar.position_port, loop=3, speed=20.0)
    sent = em.run()
    assert _wait(lambda: rec.status()["sensors"]["lidar"]["packets_total"] == sent, 5)
    status = rec.status()
    rec.stop()
    buf = np.fromfile(rec.folder / "raw/lidar.pcap", np.uint8)
    packets, _ = pcap.read_all(buf)
    got = {port: [bytes(buf[o:o + n]) for o, n, p in zip(packets.payload_offset, packets.payload_len,
                                                          packets.dst_port) if p == port]
           for port in (rig.lidar.data_port, rig.lidar.position_port)}
    for port in got:
        want = [p for p, d in zip(em.payloads * 3, np.tile(em.dst, 3)) if d == port]
        assert got[port] == want
    assert np.all(np.diff(packets.ts_ns) >= -5_000_000)  # host capture times, arrival order
    assert (rec.folder / "flight.toml").read_text() == rig_file.read_text()
    assert "recording into" in (rec.folder / "session.log").read_text()
    assert status["sensors"]["lidar"]["position_packets"] > 0 and status["sensors"]["lidar"]["pps"] is not None


def _record_imu(data_dir, rig_file, tmp_path, cycles, speed, copies=3):
    data = (data_dir / "mip/mip_sdk_test_mip_data.bin").read_bytes()
    em = ImuEmulator(tmp_path / "imu-link", data * copies, speed=speed)
    rec = Recorder(rig_file, tmp_path / "flights", serial=True, host="127.0.0.1", echo=lambda m: None,
                   allow_missing=("gnss",))
    rec.start()
    assert _wait(lambda: rec.counters["imu"]["connected"])
    streamer = threading.Thread(target=em.stream)
    streamer.start()
    for _ in range(cycles):
        time.sleep(0.15)
        assert _wait(lambda: rec.counters["imu"]["connected"])
        em.vanish(0.2)
    streamer.join(30)
    assert _wait(lambda: rec.counters["imu"]["connected"])
    time.sleep(0.1)
    marker = mip.build_packet(mip.SET_IMU, [(0x04, bytes(12))])
    assert em.write(marker)  # after the last reconnect, the recorder is still recording
    _wait(lambda: rec.counters["imu"]["bytes"] >= len(em.sent), 2)
    rec.stop()
    em.close()
    return rec, em, marker


def test_serial_recorded_byte_for_byte(data_dir, rig_file, tmp_path):
    # 20x the sample's pace: ~220 kB/s, more than a 921 600-baud port can carry
    rec, em, _ = _record_imu(data_dir, rig_file, tmp_path, cycles=0, speed=20.0, copies=1)
    assert em.overflow == 0
    recorded = (rec.folder / "raw/imu.mip").read_bytes()
    assert len(recorded) == len(em.sent) > 0 and recorded == bytes(em.sent)
    index = np.loadtxt(rec.folder / "raw/imu.mip.index", delimiter=",", skiprows=1, dtype=np.int64, ndmin=2)
    assert index[:, 2].sum() == len(recorded) and np.all(np.diff(index[:, 1]) > 0)
    assert mip.parse(recorded).skipped.garbage_bytes == mip.parse(bytes(em.sent)).skipped.garbage_bytes


def test_serial_recorder_survives_unplugging(data_dir, rig_file, tmp_path):
    """Each unplug loses what was in flight (the kernel's pty buffer), nothing else; every gap is logged."""
    cycles = 10
    rec, em, marker = _record_imu(data_dir, rig_file, tmp_path, cycles=cycles, speed=150.0, copies=8)
    recorded = (rec.folder / "raw/imu.mip").read_bytes()
    log = (rec.folder / "session.log").read_text()
    assert log.count("disappeared at") == cycles and log.count("is back after") == cycles
    assert len(rec.counters["imu"]["gaps"]) == cycles
    sent = bytes(em.sent)
    index = np.loadtxt(rec.folder / "raw/imu.mip.index", delimiter=",", skiprows=1, dtype=np.int64, ndmin=2)
    pos = 0
    for _, offset, n in index:  # every chunk read is a piece of what was sent, in order
        found = sent.find(recorded[offset:offset + n], pos)
        assert found >= 0
        pos = found + n
    assert len(sent) - len(recorded) <= cycles * 65536
    assert recorded.endswith(marker)
    assert f"imu unplugged {cycles} times" in "; ".join(rec.incomplete)
    reliability.record("recorder", f"IMU unplugged {cycles} times", f"{cycles} gaps logged with their UTC times; "
                       "recording goes on", "every chunk a piece of what was sent, in order; lost only what was in "
                       "the pty at each unplug", 3)


def test_gnss_emulator_paces_a_novatel_log(tmp_path):
    from aeromap.formats import novatel
    from aeromap.pipeline.simulate import SimulationSpec, run

    run(SimulationSpec(duration_s=3.0, with_lidar=False), tmp_path / "sim")
    data = (tmp_path / "sim/raw/gnss.novatel").read_bytes()
    chunks, times = novatel_chunks(data, 20.0)
    assert sum(n for _, n in chunks) == len(data) and np.all(np.diff(times) >= 0) and times[-1] > 2.5
    em = SerialEmulator(tmp_path / "gnss-link", data, times, chunks, speed=10.0)
    reader = serial.Serial(str(tmp_path / "gnss-link"), 115200, timeout=0.05)
    got = bytearray()
    t = threading.Thread(target=em.stream)
    started = time.perf_counter()
    t.start()
    while t.is_alive() or len(got) < len(data):
        chunk = reader.read(65536)
        if not chunk and not t.is_alive():
            break
        got += chunk
    elapsed = time.perf_counter() - started
    em.close()
    assert bytes(got) == data and elapsed >= 0.8 * times[-1] / 10.0
    assert len(novatel.parse(bytes(got)).logs["bestpos"]["t_gps"]) == 61  # 0 .. 3 s at 20 Hz


def _configure_against(tmp_path, **faults):
    em = ImuEmulator(tmp_path / "imu-cmd", b"", **faults)
    server = threading.Thread(target=em.serve, args=(20.0,), daemon=True)
    server.start()
    link = serial.Serial(str(tmp_path / "imu-cmd"), 921600, timeout=0.01)
    try:
        return configure(MipSession(link, timeout_s=0.1, retries=8), Rig(), log=lambda m: None), em
    finally:
        em.stop.set()
        link.close()
        server.join(2)
        em.close()


def test_imu_configuration_survives_lost_replies(tmp_path):
    result, em = _configure_against(tmp_path, drop_replies=0.3, seed=3)
    assert result["resends"] > 0 and result["device"]["model_name"] == "3DM-GX4-45"
    assert result["rates_hz"] == {"imu": 250.0, "filter": 250.0}
    names = [(d, c) for d, c in em.commands_seen]
    assert (mip.SET_FILTER, 0x19) in names and names[-1] == (mip.SET_BASE, 0x06)  # auto-init ... resume last


def test_imu_configuration_stops_at_the_nacked_step(tmp_path):
    with pytest.raises(ImuCommandError) as e:
        _configure_against(tmp_path, nack=["set sensor-to-vehicle rotation"], nack_code=0x03)
    assert e.value.step == "set sensor-to-vehicle rotation" and "INVALID_PARAMETER" in str(e.value)


def test_imu_configuration_gives_up_on_silence(tmp_path):
    with pytest.raises(ImuCommandError) as e:
        _configure_against(tmp_path, drop_replies=1.0)
    assert e.value.step == "set idle" and "no ACK" in e.value.reason


def test_status_over_http(rig_file, tmp_path):
    rec = Recorder(rig_file, tmp_path / "flights", serial=False, host="127.0.0.1", echo=lambda m: None)
    server = live.serve(rec.status, _free_tcp_port())
    try:
        port = server.server_address[1]
        s = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=5).read())
        assert {"recording_s", "disk_free_bytes", "sensors", "complete"} <= set(s)
        assert set(s["sensors"]) == {"lidar"}  # --no-serial: the serial sensors are not part of this recording
        assert s["complete"] is False and s["incomplete"] == ["no lidar packet received"]
        assert live.render(s).row_count == 1
    finally:
        server.shutdown()
        rec.stop()


def _free_tcp_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_loopback_soak_loses_nothing(tmp_path):
    """The short version of bench/soak.py: dual-return lidar, 250 Hz IMU and 20 Hz GNSS at once."""
    from bench.soak import soak

    r = soak(3.0, tmp_path, echo=lambda m: None)
    assert r["sent"]["lidar"] == r["recorded"]["lidar"] > 3000
    assert r["lidar_packets_per_s"] > 1400
    assert r["identical"] == {"imu": True, "gnss": True} and r["sent"]["imu"] > 0 and r["sent"]["gnss"] > 0
    assert r["device_overflow_bytes"] == 0


def test_record_and_emulate_through_the_cli(data_dir, rig_file, tmp_path):
    import subprocess
    import sys

    rig, _ = load_flight_toml(rig_file)
    exe = [sys.executable, "-m", "aeromap.cli.main"]
    recorder = subprocess.Popen(exe + ["record", "--rig", str(rig_file), "--out", str(tmp_path / "flights"),
                                       "--no-serial", "--duration", "4", "--quiet"],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(1.5)
    sender = subprocess.run(exe + ["emulate", "lidar", "--pcap", str(data_dir / "vlp16/rlu_vlp16_100pkts_with_pos.pcap"),
                                   "--data-port", str(rig.lidar.data_port), "--position-port",
                                   str(rig.lidar.position_port), "--speed", "10"],
                            capture_output=True, text=True, timeout=60)
    out, _ = recorder.communicate(timeout=60)
    assert recorder.returncode == 0 and sender.returncode == 0, out + sender.stdout + sender.stderr
    sent = int(sender.stdout.split()[1])
    folder = next((tmp_path / "flights").iterdir())
    packets, _ = pcap.read_all(np.fromfile(folder / "raw/lidar.pcap", np.uint8))
    assert len(packets) == sent > 0
    assert "recording finished" in (folder / "session.log").read_text()


def test_bridge_buffers_while_the_client_is_away():
    from aeromap.field.bridge import TcpBridge

    bridge = TcpBridge(0, buffer_packets=500, log=lambda m: None)
    try:
        packets = [mip.build_packet(mip.SET_EF, [(0x05, np.array([i, 0, 0], ">f4").tobytes())]) for i in range(1100)]
        for p in packets[:400]:  # no client yet: kept
            bridge.push(p)
        client = socket.create_connection(("127.0.0.1", bridge.port), timeout=5)
        got = b""
        while len(got) < sum(map(len, packets[:400])):
            got += client.recv(65536)
        assert got == b"".join(packets[:400]) and bridge.status()["dropped"] == 0
        client.close()
        time.sleep(0.3)
        for p in packets[400:]:  # 700 while away, the buffer holds 500: the oldest 200 go, counted
            bridge.push(p)
        client = socket.create_connection(("127.0.0.1", bridge.port), timeout=5)
        got = b""
        end = time.monotonic() + 5
        while time.monotonic() < end and not got.endswith(packets[-1]):
            got += client.recv(65536)
        client.close()
        assert _wait(lambda: bridge.status()["sent"] == 900, 5)
        s = bridge.status()
        assert got == b"".join(packets[-500:]) and s["dropped"] == 200 and s["clients"] == 2
    finally:
        bridge.close()


@pytest.mark.parametrize("sig,words", [("SIGINT", "interrupted (Ctrl-C)"), ("SIGTERM", "terminated (SIGTERM)")])
def test_a_signal_closes_the_recording(data_dir, rig_file, tmp_path, sig, words):
    import signal
    import subprocess
    import sys

    rig, _ = load_flight_toml(rig_file)
    proc = subprocess.Popen([sys.executable, "-m", "aeromap.cli.main", "record", "--rig", str(rig_file), "--out",
                             str(tmp_path / "flights"), "--no-serial", "--quiet"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    flights = tmp_path / "flights"
    assert _wait(lambda: flights.exists() and any("listening" in (f / "session.log").read_text()
                                                  for f in flights.iterdir() if (f / "session.log").exists()), 60)
    folder = next(flights.iterdir())
    assert (folder / "INCOMPLETE").exists()  # while recording, the folder says so
    sent = LidarEmulator(data_dir / "vlp16/rlu_vlp16_100pkts_with_pos.pcap", data_port=rig.lidar.data_port,
                         position_port=rig.lidar.position_port, speed=20.0).run()
    time.sleep(0.5)
    proc.send_signal(getattr(signal, sig))
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert words in (folder / "session.log").read_text() and not (folder / "INCOMPLETE").exists()
    data = np.fromfile(folder / "raw/lidar.pcap", np.uint8)
    assert data[:4].tobytes() == bytes.fromhex("4d3cb2a1")  # a valid, closed capture
    assert len(pcap.read_all(data)[0]) == sent
    reliability.record("recorder", sig, "recording closed cleanly, logged", f"{sent} of {sent} packets in a valid "
                       "capture", proc.returncode)


def test_full_disk_stops_the_recording_cleanly(data_dir, rig_file, tmp_path, monkeypatch):
    import errno

    class FullDisk:
        """A file on a disk that fills up after the capture header."""

        def __init__(self, f):
            self._f = f

        def write(self, data):
            if self._f.tell() > 0:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self._f.write(data)

        def __getattr__(self, name):
            return getattr(self._f, name)

    rig, _ = load_flight_toml(rig_file)
    rec = Recorder(rig_file, tmp_path / "flights", serial=False, host="127.0.0.1", echo=lambda m: None)
    real_open = rec._open

    def open_on_full_disk(rel):
        f = FullDisk(real_open(rel))
        rec._files[rel] = f
        return f

    monkeypatch.setattr(rec, "_open", open_on_full_disk)
    rec.start()
    time.sleep(0.2)
    LidarEmulator(data_dir / "vlp16/rlu_vlp16_100pkts_with_pos.pcap", data_port=rig.lidar.data_port,
                  position_port=rig.lidar.position_port, speed=20.0).run()
    assert _wait(rec.stop_event.is_set, 5)
    rec.stop()
    assert rec.stopped_because == "disk full" and "disk full" in rec.incomplete
    log = (rec.folder / "session.log").read_text()
    assert "disk full while writing" in log and "recording disk full" in log
    packets, _ = pcap.read_all(np.fromfile(rec.folder / "raw/lidar.pcap", np.uint8))
    assert len(packets) == 0  # the capture header, no half record
    reliability.record("recorder", "disk full", "stopped cleanly, logged, files closed", "a valid capture of what "
                       "fitted", 3)


def test_emulate_imu_cli_streams_and_unplugs(data_dir, tmp_path):
    import subprocess
    import sys

    link = tmp_path / "imu-cli"
    proc = subprocess.Popen([sys.executable, "-m", "aeromap.cli.main", "emulate", "imu", "--mip",
                             str(data_dir / "mip/mip_sdk_test_mip_data.bin"), "--link", str(link), "--speed", "20",
                             "--vanish-every", "0.5", "--vanish-for", "0.2"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    assert _wait(link.exists, 60)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    assert "unplugged for 0.2 s" in out and "sent" in out

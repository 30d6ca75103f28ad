"""Who may connect to a recording, and what an abusive client can do: nothing stolen, nothing slowed."""

import json
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest

import reliability
from aeromap.errors import ConfigError
from aeromap.field import status as live
from aeromap.field.bridge import TcpBridge
from aeromap.formats import mip
from aeromap.rig import Rig, dump_flight_toml
from test_field import _free_ports, _free_tcp_port, _wait

reliability.expect("servers", 9)


def _packets(n, start=0, fields=1):
    """``n`` estimation-filter packets numbered from ``start`` (``fields`` attitude fields each, 14 B per field)."""
    return [mip.build_packet(mip.SET_EF, [(0x05, np.array([i, k, 0], ">f4").tobytes()) for k in range(fields)])
            for i in range(start, start + n)]


def _read(sock, n_bytes, timeout=5.0):
    got, end = b"", time.monotonic() + timeout
    sock.settimeout(0.2)
    while len(got) < n_bytes and time.monotonic() < end:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        if not chunk:
            break
        got += chunk
    return got


def _listening(port: int) -> set[str]:
    """Local addresses listening on TCP ``port``, from the kernel's own table (/proc/net/tcp{,6})."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            address, p = local.split(":")
            if int(p, 16) == port and state == "0A":  # LISTEN
                found.add(socket.inet_ntoa(bytes.fromhex(address)[::-1]) if len(address) == 8 else address)
    return found


def test_the_record_command_binds_its_servers_to_loopback(tmp_path):
    rig = Rig()
    rig.lidar.data_port, rig.lidar.position_port = _free_ports(2)
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(dump_flight_toml(rig, {}))
    bridge_port, status_port = _free_tcp_port(), _free_tcp_port()
    proc = subprocess.Popen([sys.executable, "-m", "aeromap.cli.main", "record", "--rig", str(rig_file), "--out",
                             str(tmp_path / "flights"), "--no-serial", "--quiet", "--duration", "60", "--bridge-port",
                             str(bridge_port), "--status-port", str(status_port)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        assert _wait(lambda: _listening(bridge_port) and _listening(status_port), 60)
        bridge, status = _listening(bridge_port), _listening(status_port)
        s = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{status_port}/status", timeout=5).read())
    finally:
        proc.terminate()
        proc.communicate(timeout=30)
    assert bridge == {"127.0.0.1"} and status == {"127.0.0.1"}
    assert s["bridge"]["host"] == "127.0.0.1" and s["bridge"]["port"] == bridge_port
    reliability.record("servers", "`record --bridge-port P --status-port S`: where do they listen (kernel's table)",
                       f"bridge {', '.join(sorted(bridge))}, status {', '.join(sorted(status))}",
                       "loopback only")


def test_opening_the_bridge_needs_a_token_or_an_allow_list():
    with pytest.raises(ConfigError, match="--bridge-token"):
        TcpBridge(0, host="0.0.0.0")
    bridge = TcpBridge(0, host="0.0.0.0", token="s3cret", log=lambda m: None)
    try:
        intruders = []
        for first_line in (b"", b"guess\n", b"s3cret-not\n"):
            c = socket.create_connection(("127.0.0.1", bridge.port), timeout=5)
            c.sendall(first_line)
            intruders.append(c)
        time.sleep(0.1)
        for p in _packets(50):
            bridge.push(p)
        got = [_read(c, 1, timeout=3.0) for c in intruders]  # the silent one is cut after the auth timeout
        friend = socket.create_connection(("127.0.0.1", bridge.port), timeout=5)
        friend.sendall(b"s3cret\n")
        mine = _read(friend, sum(map(len, _packets(50))))
        s = bridge.status()
    finally:
        bridge.close()
    assert got == [b"", b"", b""] and s["refused"] == 3
    assert mine == b"".join(_packets(50)) and s["dropped"] == 0
    reliability.record("servers", "bridge on 0.0.0.0 without --bridge-token/--bridge-allow", "refused to start",
                       "exit 2 (see bad inputs)")
    reliability.record("servers", "3 clients with no, a wrong or a longer token", "all 3 refused, 0 bytes sent to them",
                       "the client with the token got all 50 buffered packets")


def test_an_allow_list_refuses_other_addresses():
    bridge = TcpBridge(0, host="0.0.0.0", allow=["10.99.0.0/16"], log=lambda m: None)
    try:
        c = socket.create_connection(("127.0.0.1", bridge.port), timeout=5)
        bridge.push(_packets(1)[0])
        got = _read(c, 1, timeout=1.0)
        s = bridge.status()
    finally:
        bridge.close()
    assert got == b"" and s["refused"] == 1 and s["buffered"] == 1
    reliability.record("servers", "client from outside --bridge-allow 10.99.0.0/16", "refused", "its packet still "
                       "waits for an allowed client")


def test_a_second_client_gets_its_own_copy():
    bridge = TcpBridge(0, log=lambda m: None)
    try:
        first = socket.create_connection(("127.0.0.1", bridge.port), timeout=5)
        second = socket.create_connection(("127.0.0.1", bridge.port), timeout=5)
        assert _wait(lambda: bridge.status()["connected"] == 2, 5)
        packets = _packets(2000)
        for p in packets:
            bridge.push(p)
        size = sum(map(len, packets))
        got = [_read(first, size), _read(second, size)]
        s = bridge.status()
    finally:
        bridge.close()
    assert got[0] == got[1] == b"".join(packets) and s["dropped"] == 0
    reliability.record("servers", "two clients at once", "each received every packet, in order",
                       f"{len(packets)} of {len(packets)} packets each, nothing taken from the other")


def test_a_client_that_never_reads_slows_nobody():
    bridge = TcpBridge(0, buffer_packets=30_000, send_timeout_s=0.5, log=lambda m: None)
    try:
        idle = socket.socket()
        idle.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        idle.connect(("127.0.0.1", bridge.port))
        reader = socket.create_connection(("127.0.0.1", bridge.port), timeout=5)
        assert _wait(lambda: bridge.status()["connected"] == 2, 5)
        packets = _packets(30_000, fields=15)  # 6 MB: more than the socket buffers hold
        got, slowest = [], 0.0
        collector = threading.Thread(target=lambda: got.append(_read(reader, sum(map(len, packets)), 20.0)))
        collector.start()
        for k in range(0, len(packets), 2000):  # 60 000 packets/s in bursts: 100x the IMU filter's rate
            for p in packets[k:k + 2000]:
                t0 = time.perf_counter()
                bridge.push(p)
                slowest = max(slowest, time.perf_counter() - t0)
            time.sleep(0.03)
        collector.join(30)
        cut = _wait(lambda: bridge.status()["connected"] == 1, 5)  # the idle one, after 0.5 s without progress
    finally:
        bridge.close()
    assert got[0] == b"".join(packets)
    assert cut and slowest < 0.05  # push() never waits for a client
    reliability.record("servers", "one client never reads (4 KB receive buffer), another reads",
                       "push() never waited; the idle one was disconnected after 0.5 s without progress",
                       f"the reader got {len(packets)} of {len(packets)} packets")


def test_the_status_server_caps_connections_and_times_out_idle_ones():
    calls = []
    server = live.serve(lambda: calls.append(1) or {"ok": True}, _free_tcp_port(), max_connections=8, timeout_s=0.5)
    port = server.server_address[1]
    threads_before = threading.active_count()
    try:
        idle = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(100)]
        time.sleep(0.2)
        threads_busy = threading.active_count() - threads_before
        closed = 0
        for c in idle:  # refused at once (beyond the cap) or closed after the timeout
            c.settimeout(3)
            try:
                closed += c.recv(1) == b""
            except OSError:
                closed += 1
        t0 = time.perf_counter()
        body = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=5).read())
        latency = time.perf_counter() - t0
        slow = socket.create_connection(("127.0.0.1", port), timeout=5)  # slowloris: one byte every 0.2 s
        t0, cut = time.perf_counter(), None
        for ch in b"GET /status HTTP/1.1\r\nHost: x\r\n":
            try:
                slow.sendall(bytes([ch]))
            except OSError:
                cut = time.perf_counter() - t0
                break
            time.sleep(0.2)
            slow.settimeout(0.01)
            try:
                if slow.recv(1) == b"":
                    cut = time.perf_counter() - t0
                    break
            except (TimeoutError, BlockingIOError):
                pass
        gave_way = server.refused + server.evicted
    finally:
        server.shutdown()
    assert body == {"ok": True} and latency < 1.0
    assert closed == 100 and gave_way >= 100 - 8 and threads_busy <= 8 + 2
    assert cut is not None and cut < 1.5
    reliability.record("servers", "100 idle connections to the status server",
                       "at most 8 held at once (8 threads): the oldest evicted for a newcomer, or refused, or closed "
                       "at the 0.5-s timeout", "a real request was answered meanwhile")
    reliability.record("servers", "slowloris (one header byte every 0.2 s)", "connection closed at the 0.5-s "
                       "deadline", "no thread held")


def test_a_recording_loses_nothing_while_its_status_server_is_abused(data_dir, tmp_path):
    from aeromap.field.emulators import LidarEmulator
    from aeromap.field.recorder import Recorder
    from aeromap.formats import pcap

    rig = Rig()
    rig.lidar.data_port, rig.lidar.position_port = _free_ports(2)
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(dump_flight_toml(rig, {}))
    rec = Recorder(rig_file, tmp_path / "flights", serial=False, host="127.0.0.1", echo=lambda m: None)
    server = live.serve(rec.status, _free_tcp_port(), max_connections=8, timeout_s=0.5)
    port = server.server_address[1]
    stop, answered = threading.Event(), []

    def hammer(k):
        while not stop.is_set():
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=2).read()
                answered.append(k)
            except OSError:
                pass  # evicted by another poller's newer connection: it tries again

    idle = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(50)]
    workers = [threading.Thread(target=hammer, args=(k,)) for k in range(4)]
    rec.start()
    for w in workers:
        w.start()
    try:
        sent = LidarEmulator(data_dir / "vlp16/rlu_vlp16_100pkts_with_pos.pcap", data_port=rig.lidar.data_port,
                             position_port=rig.lidar.position_port, loop=20, speed=10.0).run()
        assert _wait(lambda: rec.status()["sensors"]["lidar"]["packets_total"] == sent, 10)
    finally:
        stop.set()
        for w in workers:
            w.join(5)
        server.shutdown()
        rec.stop()
        for c in idle:
            c.close()
    recorded = len(pcap.read_all(np.fromfile(rec.folder / "raw/lidar.pcap", np.uint8))[0])
    assert recorded == sent and set(answered) == {0, 1, 2, 3}  # every poller got answers despite the idle ones
    reliability.record("servers", "50 idle connections and 4 clients polling the status server as fast as they can, "
                       "during a recording", "every poller answered (idle connections evicted for them)",
                       f"{sent} of {sent} lidar packets recorded")

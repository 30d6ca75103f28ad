"""``aeromap record``: every sensor's raw bytes into a new flight folder, untouched (thesis ch. 3).

- Lidar: UDP on the data and position ports into ``raw/lidar.pcap`` as received, with host
  capture timestamps (large socket buffers; packets batched to the file every 0.1 s).
- IMU and GNSS: the serial ports of the rig file into ``raw/imu.mip`` and ``raw/gnss.novatel``
  byte for byte, with a side index ``<file>.index`` (CSV: host receive time ns, file offset,
  bytes) per chunk read. A port that vanishes (cable pulled) is reopened every 0.2 s; each
  gap is logged with its start and end times.
- The folder is named by the UTC start time, holds a copy of the rig file as ``flight.toml``
  and ``session.log`` (every message printed). Files are flushed and fsynced every second
  (a power cut loses at most about a second); a full disk stops the recording cleanly with a
  message; :meth:`Recorder.stop` (Ctrl-C) closes every file.
- With a :class:`~aeromap.field.bridge.TcpBridge`, the IMU's estimation-filter packets
  (attitude, position) are forwarded to a remote client as they arrive.
- :meth:`Recorder.status` is the live status: per sensor packets/bytes in the last second,
  totals, errors, lidar PPS and GPRMC validity, GNSS solution type, IMU filter state, disk
  space left, recording time.
"""

from __future__ import annotations

import datetime as dt
import errno
import os
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np

from aeromap.formats import mip, novatel, pcap, vlp16
from aeromap.rig import load_flight_toml


class Recorder:
    def __init__(self, rig_path, flights_dir, *, serial: bool = True, host: str = "0.0.0.0",
                 echo=print, now=None, bridge=None):
        self.rig_path = Path(rig_path)
        self.rig, _ = load_flight_toml(self.rig_path)
        start = now or dt.datetime.now(dt.timezone.utc)
        self.folder = Path(flights_dir) / start.strftime("%Y-%m-%dT%H-%M-%SZ")
        suffix = 1
        while self.folder.exists():
            self.folder = Path(flights_dir) / (start.strftime("%Y-%m-%dT%H-%M-%SZ") + f"_{suffix}")
            suffix += 1
        (self.folder / "raw").mkdir(parents=True)
        shutil.copyfile(self.rig_path, self.folder / "flight.toml")
        self.serial, self.host, self.echo, self.bridge = serial, host, echo, bridge
        self._bridge_buf = b""
        self.stop_event = threading.Event()
        self.started = time.time()
        self.stopped_because = None
        self._lock = threading.Lock()
        self._log_file = open(self.folder / "session.log", "a", buffering=1)
        self.counters = {name: {"packets": 0, "bytes": 0, "errors": 0, "recent": []}
                         for name in ("lidar", "imu", "gnss")}
        self.counters["lidar"].update(data_packets=0, position_packets=0, last_position=None)
        self.counters["imu"].update(connected=False, gaps=[], tail=b"")
        self.counters["gnss"].update(connected=False, gaps=[], tail=b"")
        self._files = {}
        self._threads = []
        self.log(f"recording into {self.folder} (rig {self.rig.name} from {self.rig_path})")

    # ------------------------------------------------------------------ messages and files

    def log(self, message: str) -> None:
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")[:-4] + "Z"
        with self._lock:
            self._log_file.write(f"{stamp} {message}\n")
        self.echo(message)

    def _open(self, rel: str):
        f = open(self.folder / rel, "ab")
        self._files[rel] = f
        return f

    def _write(self, f, data: bytes) -> bool:
        try:
            f.write(data)
            return True
        except OSError as e:
            if e.errno == errno.ENOSPC:
                self.stopped_because = "disk full"
                self.log(f"disk full while writing {Path(f.name).name}: stopping the recording")
                self.stop_event.set()
                return False
            raise

    def _sync_loop(self) -> None:
        while not self.stop_event.wait(1.0):
            self._sync()

    def _sync(self) -> None:
        with self._lock:
            for f in list(self._files.values()):
                try:
                    f.flush()
                    os.fsync(f.fileno())
                except OSError as e:
                    if e.errno == errno.ENOSPC and self.stopped_because is None:
                        self.stopped_because = "disk full"
                        self.stop_event.set()

    # ------------------------------------------------------------------ lidar

    def _udp_loop(self) -> None:
        import selectors

        cfg = self.rig.lidar
        socks = {}
        for port in (cfg.data_port, cfg.position_port):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
            s.bind((self.host, port))
            s.setblocking(False)
            socks[port] = s
        self.log(f"lidar: listening on UDP {cfg.data_port} (data) and {cfg.position_port} (position)")
        f = self._open("raw/lidar.pcap")
        if f.tell() == 0:
            self._write(f, pcap.capture_header("pcap", nanosecond=True))
        sel = selectors.DefaultSelector()
        for port, s in socks.items():
            sel.register(s, selectors.EVENT_READ, port)
        batch, last_flush, last_packet = [], time.monotonic(), time.monotonic()
        silent_logged = False
        c = self.counters["lidar"]
        while not self.stop_event.is_set():
            for key, _ in sel.select(timeout=0.05):
                s, port = key.fileobj, key.data
                while True:
                    try:
                        payload, (ip, src_port) = s.recvfrom(2048)
                    except BlockingIOError:
                        break
                    batch.append((time.time_ns(), payload, ip, src_port, port))
            now = time.monotonic()
            if batch:
                last_packet = now
                if silent_logged:
                    self.log("lidar: packets again")
                    silent_logged = False
            elif now - last_packet > 2.0 and not silent_logged:
                self.log("lidar: no packet for 2 s (is the sensor powered and sending?)")
                silent_logged = True
            if batch and (len(batch) >= 256 or now - last_flush > 0.1):
                self._flush_udp(f, batch, c)
                batch, last_flush = [], now
        if batch:
            self._flush_udp(f, batch, c)
        for s in socks.values():
            s.close()

    def _flush_udp(self, f, batch, c) -> None:
        ts = np.array([b[0] for b in batch], np.int64)
        rec = pcap.serialize_udp(ts, [b[1] for b in batch], np.array([b[3] for b in batch]),
                                 np.array([b[4] for b in batch]), src_ip=batch[0][2], dst_ip="255.255.255.255",
                                 nanosecond=True, header=False)
        if not self._write(f, rec):
            return
        pos_port = self.rig.lidar.position_port
        n_pos = sum(1 for b in batch if b[4] == pos_port)
        with self._lock:
            c["packets"] += len(batch)
            c["position_packets"] += n_pos
            c["data_packets"] += len(batch) - n_pos
            c["bytes"] += sum(len(b[1]) for b in batch)
            c["recent"].append((time.monotonic(), len(batch)))
            for b in reversed(batch):
                if b[4] == pos_port and len(b[1]) == vlp16.POSITION_PACKET_SIZE:
                    c["last_position"] = b[1]
                    break

    # ------------------------------------------------------------------ serial

    def _serial_loop(self, name: str, port: str, baud: int, rel: str) -> None:
        import serial

        f = self._open(rel)
        index = self._open(rel + ".index")
        if index.tell() == 0:
            self._write(index, b"host_time_ns,offset,bytes\n")
        c = self.counters[name]
        waiting_logged = False
        gap_start = None
        while not self.stop_event.is_set():
            try:
                ser = serial.Serial(port, baud, timeout=0.05)
            except (serial.SerialException, OSError) as e:
                if not waiting_logged:
                    self.log(f"{name}: waiting for {port} ({e.__class__.__name__})")
                    waiting_logged = True
                time.sleep(0.2)
                continue
            waiting_logged = False
            if gap_start is not None:
                gap = (gap_start, time.time())
                c["gaps"].append(gap)
                self.log(f"{name}: {port} is back after {gap[1] - gap[0]:.2f} s (gap {_utc(gap[0])} .. {_utc(gap[1])})")
                gap_start = None
            else:
                self.log(f"{name}: recording {port} at {baud} baud")
            c["connected"] = True
            while not self.stop_event.is_set():
                try:  # whatever has arrived, at once (waiting for a full block would let the port overflow)
                    data = ser.read(max(1, min(ser.in_waiting, 65536)))
                except (serial.SerialException, OSError):
                    gap_start = time.time()
                    c["connected"] = False
                    c["errors"] += 1
                    self.log(f"{name}: {port} disappeared at {_utc(gap_start)}")
                    break
                if data:
                    offset = f.tell()
                    if not self._write(f, data) or not self._write(index, f"{time.time_ns()},{offset},{len(data)}\n".encode()):
                        break
                    with self._lock:
                        c["bytes"] += len(data)
                        c["packets"] += 1
                        c["recent"].append((time.monotonic(), len(data)))
                        c["tail"] = (c["tail"] + data)[-4096:]
                    if name == "imu" and self.bridge is not None:
                        self._feed_bridge(data)
            try:
                ser.close()
            except Exception:  # noqa: BLE001 (closing a vanished port may fail in many ways)
                pass

    def _feed_bridge(self, data: bytes) -> None:
        """Complete estimation-filter packets (attitude, position) of the IMU stream -> the bridge."""
        buf = self._bridge_buf + data
        parsed = mip.parse(buf)
        end = 0
        for start, dset in zip(parsed.packet_offset, parsed.packet_set):
            length = buf[start + 3] + 6
            if dset == mip.SET_EF:
                self.bridge.push(buf[start:start + length])
            end = start + length
        self._bridge_buf = buf[end:][-1024:]

    # ------------------------------------------------------------------ control

    def start(self) -> None:
        targets = [("lidar", self._udp_loop, ()), ("sync", self._sync_loop, ())]
        if self.serial:
            targets += [("imu", self._serial_loop, ("imu", self.rig.imu.port, self.rig.imu.baud, "raw/imu.mip")),
                        ("gnss", self._serial_loop, ("gnss", self.rig.gnss.port, self.rig.gnss.baud,
                                                     "raw/gnss.novatel"))]
        for name, fn, args in targets:
            t = threading.Thread(target=fn, args=args, name=f"record-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self, reason: str = "stopped") -> None:
        if self.stopped_because is None:
            self.stopped_because = reason
        self.stop_event.set()
        for t in self._threads:
            t.join(timeout=5)
        self._sync()
        s = self.status()
        self.log(f"recording {self.stopped_because} after {s['recording_s']:.1f} s: lidar "
                 f"{s['sensors']['lidar']['packets_total']} packets, imu {s['sensors']['imu']['bytes_total']} B, "
                 f"gnss {s['sensors']['gnss']['bytes_total']} B")
        with self._lock:
            for f in self._files.values():
                f.close()
            self._files.clear()
            self._log_file.close()

    def status(self) -> dict:
        now = time.monotonic()
        out = {"folder": str(self.folder), "recording_s": time.time() - self.started,
               "disk_free_bytes": shutil.disk_usage(self.folder).free, "stopped": self.stop_event.is_set(),
               "sensors": {}}
        with self._lock:
            for name, c in self.counters.items():
                c["recent"] = [r for r in c["recent"] if now - r[0] <= 1.0]
                s = {"packets_total" if name == "lidar" else "reads_total": c["packets"],
                     "bytes_total": c["bytes"], "errors": c["errors"]}
                if name == "lidar":
                    s.update(packets_last_s=sum(r[1] for r in c["recent"]), data_packets=c["data_packets"],
                             position_packets=c["position_packets"], **_lidar_time_state(c["last_position"]))
                else:
                    s.update(bytes_last_s=sum(r[1] for r in c["recent"]), connected=c["connected"],
                             gaps=len(c["gaps"]))
                    s.update(_imu_state(c["tail"]) if name == "imu" else _gnss_state(c["tail"]))
                out["sensors"][name] = s
        if self.bridge is not None:
            out["bridge"] = self.bridge.status()
        return out


def _utc(t: float) -> str:
    return dt.datetime.fromtimestamp(t, dt.timezone.utc).strftime("%H:%M:%S.%f")[:-3]


def _lidar_time_state(packet: bytes | None) -> dict:
    if packet is None:
        return {"pps": None, "gprmc_valid": None}
    cols, _ = vlp16.decode_position(np.frombuffer(packet, np.uint8), np.array([0]))
    return {"pps": ("absent", "synchronizing", "locked", "error")[int(cols["pps"][0]) & 3],
            "gprmc_valid": bool(cols["rmc_valid"][0])}


def _imu_state(tail: bytes) -> dict:
    if not tail:
        return {"filter_state": None}
    ef = mip.parse(tail).tables.get("filter", {})
    out = {"filter_state": None}
    if "filter_state" in ef and len(ef["filter_state"]):
        out["filter_state"] = mip.FILTER_STATES.get(int(ef["filter_state"][-1]), "unknown")
    has = ef.get("has_euler")
    if has is not None and has.any():
        i = np.flatnonzero(has)[-1]
        out["attitude_deg"] = {k: float(np.degrees(ef[k][i])) for k in ("roll", "pitch", "yaw")}
    return out


def _gnss_state(tail: bytes) -> dict:
    if not tail:
        return {"solution": None}
    bp = novatel.parse(tail).logs.get("bestpos")
    if bp is None or not len(bp["pos_type"]):
        return {"solution": None}
    return {"solution": novatel.POSITION_TYPE.get(int(bp["pos_type"][-1]), "unknown"),
            "position": {"lat_deg": float(bp["lat_deg"][-1]), "lon_deg": float(bp["lon_deg"][-1]),
                         "h_m": float(bp["h"][-1])}}

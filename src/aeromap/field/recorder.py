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
  space left, recording time, and whether the recording is complete so far.

Nothing is lost quietly. Every sensor is opened before the folder is made: one that cannot
start (a UDP port in use, a serial port absent) stops the recording before it begins
(:class:`SensorError`), unless it was allowed to be missing (``allow_missing``): then the rest
is recorded, the sensor keeps being retried, and its absence is logged, shown in the status and
makes the recording incomplete. A sensor thread that dies is restarted (its sockets and ports
stay open, its pending packets are kept, so what reached the machine is still written) and the
recording is incomplete. While recording, the folder holds ``INCOMPLETE`` (removed at a complete
stop; kept, with the reasons, otherwise): a folder left by a crash or a power cut says so.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import os
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np

from aeromap.errors import ConfigError
from aeromap.formats import mip, novatel, pcap, vlp16
from aeromap.rig import load_flight_toml

SENSORS = ("lidar", "imu", "gnss")
INCOMPLETE = "INCOMPLETE"  # present in a flight folder while recording, and after an incomplete recording
RESTART_DELAY_S = 0.01  # before the first restart of a dead sensor thread; doubled for each further one, up to 1 s


class SensorError(ConfigError):
    """A sensor cannot start (its port is in use or absent): nothing was recorded."""


class Recorder:
    def __init__(self, rig_path, flights_dir, *, serial: bool = True, host: str = "0.0.0.0",
                 echo=print, now=None, bridge=None, allow_missing=()):
        self.rig_path = Path(rig_path)
        self.rig, _ = load_flight_toml(self.rig_path)
        unknown = set(allow_missing) - set(SENSORS)
        if unknown:
            raise ConfigError(f"--allow-missing {', '.join(sorted(unknown))}: allowed: {', '.join(SENSORS)}")
        flights_dir = Path(flights_dir)
        if flights_dir.exists() and not flights_dir.is_dir():
            raise ConfigError(f"--out {flights_dir}: is a file; expected the folder that holds the flights")
        self.serial, self.host, self.echo, self.bridge = serial, host, echo, bridge
        self.allow_missing = set(allow_missing)
        self._bridge_buf = b""
        self.stop_event = threading.Event()
        self.stopped_because = None
        self._lock = threading.Lock()
        self.counters = {name: {"packets": 0, "bytes": 0, "errors": 0, "recent": [], "restarts": 0,
                                "missing_since": None, "missing_s": 0.0} for name in SENSORS}
        self.counters["lidar"].update(data_packets=0, position_packets=0, last_position=None, last_packet=None)
        self.counters["imu"].update(connected=False, gaps=[], tail=b"")
        self.counters["gnss"].update(connected=False, gaps=[], tail=b"")
        self.problems: list[str] = []  # why the recording is incomplete, as it happens
        self._udp_pending: list = []
        self._files = {}
        self._threads = []
        self._socks: dict | None = None
        self._links: dict = {}
        missing = self._open_sensors()
        start = now or dt.datetime.now(dt.timezone.utc)
        self.folder = flights_dir / start.strftime("%Y-%m-%dT%H-%M-%SZ")
        suffix = 1
        while self.folder.exists():
            self.folder = flights_dir / (start.strftime("%Y-%m-%dT%H-%M-%SZ") + f"_{suffix}")
            suffix += 1
        try:
            (self.folder / "raw").mkdir(parents=True)
            (self.folder / INCOMPLETE).write_text("recording in progress (or interrupted by a crash or power cut)\n")
            shutil.copyfile(self.rig_path, self.folder / "flight.toml")
            self._log_file = open(self.folder / "session.log", "a", buffering=1)
        except BaseException:
            self._close_sensors()
            shutil.rmtree(self.folder, ignore_errors=True)
            raise
        self.started = time.time()
        self.log(f"recording into {self.folder} (rig {self.rig.name} from {self.rig_path})")
        for name, why in missing.items():
            self._missing(name, why)

    # ------------------------------------------------------------------ sensors at the start

    def _open_sensors(self) -> dict:
        """Bind the lidar's UDP ports and open the serial ports, before anything is written.
        Returns {sensor: why} of the sensors allowed to be missing that could not start; raises
        :class:`SensorError` for one that is not allowed to be missing."""
        failures = {}
        try:
            self._socks = self._bind_udp()
        except OSError as e:
            failures["lidar"] = f"cannot listen on {e.strerror}"
        if self.serial:
            for name, cfg in (("imu", self.rig.imu), ("gnss", self.rig.gnss)):
                try:
                    self._links[name] = _open_serial(cfg.port, cfg.baud)
                except OSError as e:
                    failures[name] = f"cannot open {cfg.port} ({os.strerror(e.errno) if e.errno else e})"
        refused = {k: v for k, v in failures.items() if k not in self.allow_missing}
        if refused:
            self._close_sensors()
            name, why = next(iter(refused.items()))
            raise SensorError(f"{name}: {why}; nothing recorded (fix the rig's port, free or connect it, or "
                              f"give --allow-missing {name} to record the other sensors)")
        return failures

    def _bind_udp(self) -> dict:
        cfg = self.rig.lidar
        socks = {}
        for port in (cfg.data_port, cfg.position_port):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks[port] = s
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
                s.bind((self.host, port))
                s.setblocking(False)
            except OSError as e:
                for opened in socks.values():
                    opened.close()
                raise OSError(e.errno, f"UDP {self.host}:{port} ({e.strerror})") from None
        return socks

    def _close_sensors(self) -> None:
        for s in (self._socks or {}).values():
            s.close()
        self._socks = None
        for link in self._links.values():
            with contextlib.suppress(Exception):
                link.close()
        self._links.clear()

    def _missing(self, name: str, why: str) -> None:
        c = self.counters[name]
        c["missing_since"] = time.time()
        self.log(f"MISSING {name}: {why}; recording the other sensors, retrying {name}")

    def _found(self, name: str) -> None:
        c = self.counters[name]
        if c["missing_since"] is None:
            return
        gap = time.time() - c["missing_since"]
        c["missing_s"] += gap
        c["missing_since"] = None
        self.log(f"{name}: started after {gap:.1f} s missing")

    # ------------------------------------------------------------------ messages and files

    def log(self, message: str) -> None:
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")[:-4] + "Z"
        with self._lock:
            self._log_file.write(f"{stamp} {message}\n")
        self.echo(message)

    def _open(self, rel: str):
        with self._lock:
            old = self._files.pop(rel, None)
        if old is not None:  # reopened by a restarted thread
            with contextlib.suppress(OSError):
                old.close()
        f = open(self.folder / rel, "ab")
        with self._lock:
            self._files[rel] = f
        return f

    def _write(self, f, data: bytes) -> bool:
        if self.stopped_because == "disk full":
            return False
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
        c = self.counters["lidar"]
        while self._socks is None:  # allowed to be missing: retry the ports every second
            if self.stop_event.wait(1.0):
                return
            try:
                self._socks = self._bind_udp()
                self._found("lidar")
            except OSError:
                continue
        self.log(f"lidar: listening on UDP {cfg.data_port} (data) and {cfg.position_port} (position)")
        f = self._open("raw/lidar.pcap")
        if f.tell() == 0:
            self._write(f, pcap.capture_header("pcap", nanosecond=True))
        with selectors.DefaultSelector() as sel:
            for port, s in self._socks.items():
                sel.register(s, selectors.EVENT_READ, port)
            self._receive_udp(sel, f, c)

    def _receive_udp(self, sel, f, c) -> None:
        batch = self._udp_pending  # kept on the recorder: a restarted thread writes what its predecessor read
        last_flush, last_packet = time.monotonic(), time.monotonic()
        silent_logged = False
        while not self.stop_event.is_set():
            for key, _ in sel.select(timeout=0.05):
                self._drain(key.fileobj, key.data, batch)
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
                last_flush = now
        for port, sock in self._socks.items():  # what reached the machine before the stop is recorded too
            self._drain(sock, port, batch)
        if batch:
            self._flush_udp(f, batch, c)

    @staticmethod
    def _drain(sock, port: int, batch: list) -> None:
        """Every datagram waiting in ``sock`` -> ``batch`` (host receive time ns, payload, source, port)."""
        while True:
            try:
                payload, (ip, src_port) = sock.recvfrom(2048)
            except BlockingIOError:
                return
            batch.append((time.time_ns(), payload, ip, src_port, port))

    def _flush_udp(self, f, batch: list, c) -> None:
        """Write the batch to the capture and empty it (only once it is written)."""
        ts = np.array([b[0] for b in batch], np.int64)
        rec = pcap.serialize_udp(ts, [b[1] for b in batch], np.array([b[3] for b in batch]),
                                 np.array([b[4] for b in batch]), src_ip=batch[0][2], dst_ip="255.255.255.255",
                                 nanosecond=True, header=False)
        if not self._write(f, rec):
            return
        pos_port = self.rig.lidar.position_port
        written = list(batch)
        batch.clear()
        n_pos = sum(1 for b in written if b[4] == pos_port)
        with self._lock:
            c["packets"] += len(written)
            c["position_packets"] += n_pos
            c["data_packets"] += len(written) - n_pos
            c["bytes"] += sum(len(b[1]) for b in written)
            c["recent"].append((time.monotonic(), len(written)))
            c["last_packet"] = time.time()
            for b in reversed(written):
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
            ser = self._links.get(name)
            if ser is None:
                try:
                    ser = self._links[name] = _open_serial(port, baud)
                except OSError as e:
                    if not waiting_logged and c["missing_since"] is None:
                        self.log(f"{name}: waiting for {port} ({e.__class__.__name__})")
                    waiting_logged = True
                    self.stop_event.wait(0.2)
                    continue
                if gap_start is not None:
                    gap = (gap_start, time.time())
                    c["gaps"].append(gap)
                    self.log(f"{name}: {port} is back after {gap[1] - gap[0]:.2f} s (gap {_utc(gap[0])} .. "
                             f"{_utc(gap[1])})")
                    gap_start = None
            if c["missing_since"] is not None:
                self._found(name)
            elif not c["connected"] and gap_start is None and not c["gaps"]:
                self.log(f"{name}: recording {port} at {baud} baud")
            waiting_logged = False
            c["connected"] = True
            while not self.stop_event.is_set():
                try:  # whatever has arrived, at once (waiting for a full block would let the port overflow)
                    data = ser.read(max(1, min(ser.in_waiting, 65536)))
                except (serial.SerialException, OSError):
                    gap_start = time.time()
                    c["connected"] = False
                    c["errors"] += 1
                    self.log(f"{name}: {port} disappeared at {_utc(gap_start)}")
                    self._links.pop(name, None)
                    with contextlib.suppress(Exception):  # closing a vanished port may fail in many ways
                        ser.close()
                    break
                if data and not self._record_serial(name, f, index, data):
                    return
        ser = self._links.get(name)
        if ser is not None:  # stopping: what reached the machine before the stop is recorded too
            with contextlib.suppress(OSError):
                waiting = ser.in_waiting
                if waiting:
                    self._record_serial(name, f, index, ser.read(waiting))

    def _record_serial(self, name: str, f, index, data: bytes) -> bool:
        """Append a chunk read from a serial port and its index line; False when the disk is full."""
        c = self.counters[name]
        offset = f.tell()
        if not self._write(f, data) or not self._write(index, f"{time.time_ns()},{offset},{len(data)}\n".encode()):
            return False
        with self._lock:
            c["bytes"] += len(data)
            c["packets"] += 1
            c["recent"].append((time.monotonic(), len(data)))
            c["tail"] = (c["tail"] + data)[-4096:]
        if name == "imu" and self.bridge is not None:
            self._feed_bridge(data)
        return True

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
            t = threading.Thread(target=self._supervised, args=(name, fn, args), name=f"record-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def _supervised(self, name: str, fn, args) -> None:
        """Run a sensor's loop; if it dies, log it, count it and start it again until the recording stops."""
        while not self.stop_event.is_set():
            try:
                fn(*args)
                return
            except Exception as e:  # noqa: BLE001 (any failure of a sensor thread: recorded, then restarted)
                c = self.counters.get(name)
                if c is not None:
                    c["restarts"] += 1
                    c["errors"] += 1
                self.log(f"{name}: recording thread died ({e.__class__.__name__}: {e}); restarting it")
                self.problems.append(f"{name} thread died ({e.__class__.__name__}) and was restarted")
                deaths = sum(1 for p in self.problems if p.startswith(f"{name} thread died"))
                self.stop_event.wait(min(1.0, RESTART_DELAY_S * 2 ** (deaths - 1)))  # no busy loop if it keeps dying

    @property
    def incomplete(self) -> list[str]:
        """Why the recording is not complete (empty when it is): missing sensors, thread deaths,
        unplugged serial ports, no lidar packet at all, a full disk."""
        reasons = list(self.problems)
        for name, c in self.counters.items():
            if name != "lidar" and not self.serial:
                continue
            if c["missing_since"] is not None:
                reasons.append(f"{name} missing")
            elif c["missing_s"] > 0:
                reasons.append(f"{name} missing for the first {c['missing_s']:.1f} s")
            if c.get("gaps"):
                reasons.append(f"{name} unplugged {len(c['gaps'])} times "
                               f"({sum(b - a for a, b in c['gaps']):.1f} s)")
        if self.counters["lidar"]["packets"] == 0 and self.counters["lidar"]["missing_since"] is None:
            reasons.append("no lidar packet received")
        if self.stopped_because == "disk full":
            reasons.append("disk full")
        return reasons

    def stop(self, reason: str = "stopped") -> None:
        if self.stopped_because is None:
            self.stopped_because = reason
        self.stop_event.set()
        for t in self._threads:
            t.join(timeout=5)
        self._sync()
        s = self.status()
        incomplete = self.incomplete
        totals = ", ".join(f"{name} {x['packets_total']} packets" if name == "lidar" else f"{name} {x['bytes_total']} B"
                           for name, x in s["sensors"].items())
        self.log(f"recording {self.stopped_because} after {s['recording_s']:.1f} s: {totals}")
        if incomplete:
            self.log(f"recording INCOMPLETE: {'; '.join(incomplete)}")
            (self.folder / INCOMPLETE).write_text("".join(f"{r}\n" for r in incomplete))
        else:
            (self.folder / INCOMPLETE).unlink(missing_ok=True)
        self._close_sensors()
        with self._lock:
            for f in self._files.values():
                f.close()
            self._files.clear()
            self._log_file.close()

    def status(self) -> dict:
        now = time.monotonic()
        out = {"folder": str(self.folder), "recording_s": time.time() - self.started,
               "disk_free_bytes": shutil.disk_usage(self.folder).free, "stopped": self.stop_event.is_set(),
               "complete": not self.incomplete, "incomplete": self.incomplete, "sensors": {}}
        with self._lock:
            for name, c in self.counters.items():
                if name != "lidar" and not self.serial:
                    continue
                c["recent"] = [r for r in c["recent"] if now - r[0] <= 1.0]
                s = {"packets_total" if name == "lidar" else "reads_total": c["packets"],
                     "bytes_total": c["bytes"], "errors": c["errors"], "restarts": c["restarts"],
                     "missing": c["missing_since"] is not None}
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


def _open_serial(port: str, baud: int):
    """A serial port opened for recording (a failure is an OSError: pyserial's SerialException is one)."""
    import serial

    return serial.Serial(port, baud, timeout=0.05)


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

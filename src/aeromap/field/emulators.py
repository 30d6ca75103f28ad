"""Sensor emulators, for tests, demos and rehearsing a flight without hardware.

- :class:`LidarEmulator`: a VLP-16 sending a capture's data and position packets over UDP at
  their recorded pace (``speed`` times faster if asked), to 127.0.0.1 and the standard ports.
- :class:`SerialEmulator`: a device on a pseudo-terminal, reachable through a stable symlink
  (the rig's port path), streaming recorded bytes at their pace; it can disappear for a while
  (the pty is closed and the link removed, as when a cable is pulled) and come back.
- :class:`ImuEmulator`: a 3DM-GX4-45 on top of that: streams MIP data while not idle and
  answers commands with ACK/NACK; faults: drop a fraction of replies, NACK given commands,
  garble a fraction of reply bytes.
Everything they sent is kept (``sent``) so that tests can compare it with what was recorded.
"""

from __future__ import annotations

import os
import socket
import threading
import time
import tty
from pathlib import Path

import numpy as np

from aeromap.errors import ConfigError, in_file
from aeromap.formats import mip, pcap
from aeromap.pipeline.files import map_file


class LidarEmulator:
    """Replay a capture's UDP payloads to ``host`` (data and position packets by destination port)."""

    def __init__(self, pcap_path, *, host: str = "127.0.0.1", data_port: int = 2368, position_port: int = 8308,
                 loop: int = 1, speed: float = 1.0, ports=(2368, 8308)):
        buf = map_file(pcap_path)
        with in_file(pcap_path):
            packets, _ = pcap.read_all(buf)
        udp = (packets.proto == pcap.PROTO_UDP) & np.isin(packets.dst_port, ports)
        self.payloads = [bytes(buf[o:o + n]) for o, n in zip(packets.payload_offset[udp], packets.payload_len[udp])]
        self.ts = packets.ts_ns[udp].astype(np.float64) / 1e9
        self.dst = np.where(packets.dst_port[udp] == ports[1], position_port, data_port)
        self.host, self.loop, self.speed = host, loop, speed
        self.sent = 0
        self.stop = threading.Event()

    def run(self) -> int:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        span = (self.ts[-1] - self.ts[0]) + np.median(np.diff(self.ts)) if len(self.ts) > 1 else 0.0
        start = time.perf_counter()
        for k in range(self.loop):
            for i, payload in enumerate(self.payloads):
                if self.stop.is_set():
                    return self.sent
                due = (self.ts[i] - self.ts[0] + k * span) / self.speed
                lag = due - (time.perf_counter() - start)
                if lag > 0.002:
                    time.sleep(lag)
                sock.sendto(payload, (self.host, int(self.dst[i])))
                self.sent += 1
        sock.close()
        return self.sent


class SerialEmulator:
    """Stream ``data`` (bytes with per-chunk times, s) on a pty reachable at ``link``."""

    def __init__(self, link, data: bytes = b"", times=None, chunks=None, *, speed: float = 1.0):
        self.link = Path(link)
        self.data, self.speed = data, speed
        self.chunks = chunks if chunks is not None else [(0, len(data))]
        self.times = np.zeros(len(self.chunks)) if times is None else np.asarray(times, np.float64)
        self.sent = bytearray()
        self.overflow = 0  # bytes the device sent while nobody read fast enough (lost, as from a real UART)
        self.stop = threading.Event()
        self.gone = threading.Event()
        self.master = None
        self._lock = threading.Lock()
        self._open()

    def _open(self) -> None:
        if not self.link.parent.is_dir():
            raise ConfigError(f"--link {self.link}: {self.link.parent} is not a folder; allowed: a path in an "
                              "existing folder")
        master, slave = os.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(master, False)
        self.master = master
        tmp = self.link.with_name(self.link.name + ".tmp")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(name, tmp)
        os.replace(tmp, self.link)

    def vanish(self, seconds: float) -> None:
        """Unplug for ``seconds``: the pty closes (readers get an error) and the link disappears."""
        with self._lock:
            self.gone.set()
            os.close(self.master)
            self.link.unlink(missing_ok=True)
        time.sleep(seconds)
        with self._lock:
            self._open()
            self.gone.clear()

    def write(self, b: bytes) -> bool:
        """Send bytes unless unplugged; the bytes sent are remembered. When the pty's buffer is
        full (nobody reading), the rest is lost and counted in ``overflow``, as a UART would."""
        with self._lock:
            if self.gone.is_set():
                return False
            try:
                n = os.write(self.master, b)
            except BlockingIOError:
                n = 0
            except OSError:
                return False
            self.sent += b[:n]
            self.overflow += len(b) - n
            return True

    def read_commands(self, timeout: float = 0.01) -> bytes:
        import select

        with self._lock:
            if self.gone.is_set():
                return b""
            master = self.master
        r, _, _ = select.select([master], [], [], timeout)
        if not r:
            return b""
        try:
            return os.read(master, 4096)
        except OSError:
            return b""

    def stream(self) -> None:
        """Send the chunks at their pace (``speed`` times faster), then return. While
        :meth:`paused` the clock stops; :meth:`on_chunk` runs at least every 5 ms."""
        start = time.perf_counter()
        t0 = self.times[0] if len(self.times) else 0.0
        paused = last_poll = 0.0
        for (off, n), t in zip(self.chunks, self.times):
            while self.paused() and not self.stop.is_set():
                t_pause = time.perf_counter()
                self.on_chunk()
                time.sleep(0.001)
                paused += time.perf_counter() - t_pause
            if self.stop.is_set():
                return
            lag = (t - t0) / self.speed - (time.perf_counter() - start - paused)
            if lag > 0.001:
                time.sleep(lag)
            while not self.write(self.data[off:off + n]):
                if self.stop.is_set():
                    return
                time.sleep(0.005)  # unplugged: the device's buffer waits (bytes are not lost on our side)
            now = time.perf_counter()
            if now - last_poll > 0.005:
                self.on_chunk()
                last_poll = now

    def paused(self) -> bool:
        """Hold the stream (the IMU while idle)."""
        return False

    def on_chunk(self) -> None:
        """Hook between chunks (the IMU answers commands here)."""

    def close(self) -> None:
        self.stop.set()
        with self._lock:
            if not self.gone.is_set():
                os.close(self.master)
            self.link.unlink(missing_ok=True)


def mip_chunks(data: bytes) -> tuple[list, np.ndarray]:
    """(offset, length) of each MIP packet of a stream and its time (GPS s when the packet has it)."""
    frames = mip.parse(data)
    starts = frames.packet_offset.copy()
    if len(starts):
        starts[0] = 0  # any bytes before the first packet go out with it: the stream is sent whole
    ends = np.append(starts[1:], len(data))
    times = np.full(len(starts), np.nan)
    for name in ("imu", "filter"):
        table = frames.tables.get(name)
        if table is not None and "t_gps" in table:
            rows = np.flatnonzero(frames.packet_set == {"imu": mip.SET_IMU, "filter": mip.SET_EF}[name])
            times[rows[:len(table["t_gps"])]] = table["t_gps"][:len(rows)]
    good = np.isfinite(times)
    times = np.interp(np.arange(len(times)), np.flatnonzero(good), times[good]) if good.any() else \
        np.arange(len(times)) * 0.004
    return [(int(a), int(b - a)) for a, b in zip(starts, ends)], times


def novatel_chunks(data: bytes, rate_hz: float) -> tuple[list, np.ndarray]:
    """(offset, length) per NovAtel frame and a send time: frames with the same GPS time go
    together, epochs ``1/rate_hz`` apart when the log has no usable time."""
    from aeromap.formats import novatel

    frames = novatel.parse(data).frames
    starts = np.asarray(frames["offset"], np.int64) if len(frames["offset"]) else np.zeros(1, np.int64)
    starts[0] = 0
    ends = np.append(starts[1:], len(data))
    t = np.asarray(frames.get("t_gps", np.arange(len(starts)) / rate_hz), np.float64)
    if not np.isfinite(t).all() or len(t) != len(starts):
        t = np.arange(len(starts)) / rate_hz
    return [(int(a), int(b - a)) for a, b in zip(starts, ends)], t - t[0]


class ImuEmulator(SerialEmulator):
    """A 3DM-GX4-45: streams ``data`` (MIP) while not idle; answers every command it reads.

    ``drop_replies``: fraction of replies not sent; ``nack``: command names (as in
    :mod:`aeromap.formats.mip` builders) always answered with ``nack_code``; ``garble``:
    fraction of reply bytes flipped. Starts idle when ``idle=True`` (streams after "resume").
    """

    BASE_RATES = {0x06: 1000, 0x07: 4, 0x0B: 500}

    def __init__(self, link, data: bytes = b"", *, speed: float = 1.0, drop_replies: float = 0.0,
                 nack=(), nack_code: int = 0x03, garble: float = 0.0, idle: bool = False, seed: int = 0):
        chunks, times = mip_chunks(data) if data else ([], np.zeros(0))
        super().__init__(link, data, times, chunks, speed=speed)
        self.drop_replies, self.garble, self.nack_code = drop_replies, garble, nack_code
        self.nack_keys = {(c.desc_set, c.desc) for c in _commands_named(nack)}
        self.rng = np.random.default_rng(seed)
        self.idle = threading.Event()
        if idle:
            self.idle.set()
        self.commands_seen = []
        self._cmd_buf = bytearray()

    def serve(self, seconds: float) -> None:
        """Answer commands (and stream when not idle) for ``seconds``."""
        end = time.perf_counter() + seconds
        while time.perf_counter() < end and not self.stop.is_set():
            self.on_chunk()

    def on_chunk(self) -> None:
        self._cmd_buf += self.read_commands(0.0005)
        if len(self._cmd_buf) < 6:
            return
        parsed = mip.parse(bytes(self._cmd_buf))
        for start, dset in zip(parsed.packet_offset, parsed.packet_set):
            if dset >= 0x80:
                continue
            n = self._cmd_buf[start + 3]
            body = bytes(self._cmd_buf[start + 4:start + 4 + n])
            if len(body) < 2:
                continue
            self._answer(int(dset), body[1], body[2:body[0]])
        self._cmd_buf.clear()

    def _answer(self, dset: int, desc: int, args: bytes) -> None:
        self.commands_seen.append((dset, desc))
        if (dset, desc) in self.nack_keys:
            reply = mip.ack_packet(dset, desc, self.nack_code)
        else:
            extra = []
            if (dset, desc) == (mip.SET_BASE, 0x03):
                extra = [(0x81, mip.device_info_field(1108, "3DM-GX4-45", "6236-4220", "6251.12345", "emulated"))]
            elif dset == mip.SET_3DM and desc in self.BASE_RATES:
                extra = [({0x06: 0x83, 0x07: 0x84, 0x0B: 0x8A}[desc], self.BASE_RATES[desc].to_bytes(2, "big"))]
            if (dset, desc) == (mip.SET_BASE, 0x02):
                self.idle.set()
            elif (dset, desc) == (mip.SET_BASE, 0x06):
                self.idle.clear()
            reply = mip.ack_packet(dset, desc, 0, extra)
        if self.rng.random() < self.drop_replies:
            return
        if self.garble > 0:
            b = bytearray(reply)
            flip = self.rng.random(len(b)) < self.garble
            for i in np.flatnonzero(flip):
                b[i] ^= 0xFF
            reply = bytes(b)
        self.write(reply)

    def paused(self) -> bool:
        return self.idle.is_set()


def _commands_named(names) -> list:
    builders = [mip.cmd_ping(), mip.cmd_set_idle(), mip.cmd_device_info(), mip.cmd_resume(),
                mip.cmd_base_rate(mip.STREAM_IMU), mip.cmd_base_rate(mip.STREAM_EF),
                mip.cmd_message_format(mip.STREAM_IMU, []), mip.cmd_message_format(mip.STREAM_EF, []),
                mip.cmd_enable_stream(mip.STREAM_IMU), mip.cmd_sensor_to_vehicle_euler(0, 0, 0),
                mip.cmd_dynamics_mode(), mip.cmd_auto_init(), mip.cmd_reset_filter()]
    wanted = set(names)
    unknown = wanted - {c.name for c in builders}
    if unknown:
        raise ConfigError(f"--nack {', '.join(sorted(unknown))}: unknown command; allowed: "
                          f"{', '.join(sorted(c.name for c in builders))}")
    return [c for c in builders if c.name in wanted]

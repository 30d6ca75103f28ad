"""The IMU service (thesis 3.2.1): MIP commands over the serial link, acknowledged one by one.

:class:`MipSession` sends a command, waits for its ACK/NACK (the reply that names the same
descriptor set and command) for ``timeout_s``, resends up to ``retries`` times, and reports
a NACK's error code by name. Data packets streaming meanwhile are skipped. :func:`configure`
runs the start-up sequence; each step must be acknowledged before the next, and a failure
stops it with :class:`ImuCommandError` naming the step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from aeromap.errors import AeromapError
from aeromap.formats import mip
from aeromap.frames import dcm_to_euler
from aeromap.rig import Rig


class ImuCommandError(AeromapError):
    """A configuration step failed: no reply after every resend, or a NACK."""

    def __init__(self, step: str, reason: str):
        super().__init__(f"IMU configuration failed at '{step}': {reason}")
        self.step, self.reason = step, reason


@dataclass
class SessionStats:
    commands: int = 0
    resends: int = 0
    nacks: int = 0
    skipped_bytes: int = 0
    log: list = field(default_factory=list)


class MipSession:
    """Commands over a byte link with ``write(bytes)`` and ``read(n)`` (returns within its timeout)."""

    def __init__(self, link, *, timeout_s: float = 0.25, retries: int = 5, log=None):
        self.link, self.timeout_s, self.retries = link, timeout_s, retries
        self.stats = SessionStats()
        self._log = log or (lambda msg: None)
        self._buf = bytearray()

    def command(self, cmd: mip.Command) -> mip.Reply:
        """Send ``cmd`` until acknowledged; returns the ACK reply, raises on NACK or silence."""
        self.stats.commands += 1
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats.resends += 1
                self._log(f"imu: no reply to '{cmd.name}', resending ({attempt}/{self.retries})")
            self.link.write(cmd.packet())
            reply = self._await(cmd)
            if reply is None:
                continue
            if not reply.ok:
                self.stats.nacks += 1
                raise ImuCommandError(cmd.name, f"NACK {reply.code_name} (0x{reply.code:02X})")
            return reply
        raise ImuCommandError(cmd.name, f"no ACK after {self.retries + 1} attempts of {self.timeout_s:g} s")

    def _await(self, cmd: mip.Command) -> mip.Reply | None:
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            chunk = self.link.read(256)
            if chunk:
                self._buf += chunk
            replies = self._take_replies()
            for r in replies:
                if r.desc_set == cmd.desc_set and r.command == cmd.desc:
                    return r
        return None

    def _take_replies(self) -> list:
        if len(self._buf) < 6:
            return []
        data = mip.parse(bytes(self._buf))
        consumed = _complete_prefix(bytes(self._buf))
        self.stats.skipped_bytes += data.skipped.garbage_bytes
        del self._buf[:consumed]
        return data.replies


def _complete_prefix(b: bytes) -> int:
    """Bytes that can be dropped: everything up to the last possibly incomplete packet."""
    last = b.rfind(b"\x75\x65")
    if last < 0:
        return max(0, len(b) - 1)
    if last + 4 <= len(b) and last + 4 + b[last + 3] + 2 <= len(b):
        return len(b)
    return last


def sensor_to_vehicle(rig: Rig) -> tuple[float, float, float]:
    """ZYX Euler angles (rad) of the IMU's mounting (sensor axes -> body FRD) from the rig."""
    r, p, y = dcm_to_euler(rig.imu.mounting.C_sensor_to_body)
    return float(r), float(p), float(y)


def configure(session: MipSession, rig: Rig, log=print) -> dict:
    """The start-up sequence; returns the device info and the decimators set."""
    info = {}
    session.command(mip.cmd_set_idle())
    log("imu: idle")
    reply = session.command(mip.cmd_device_info())
    for desc, data in reply.fields:
        if desc == 0x81:
            info = mip.parse_device_info(data)
    log(f"imu: device {info.get('model_name', '?')} serial {info.get('serial_number', '?')} "
        f"firmware {info.get('firmware_version', '?')}")
    roll, pitch, yaw = sensor_to_vehicle(rig)
    session.command(mip.cmd_sensor_to_vehicle_euler(roll, pitch, yaw))
    log(f"imu: sensor-to-vehicle rotation {np.degrees([roll, pitch, yaw]).round(3).tolist()} deg")
    rates = {}
    for stream, wanted, fields in ((mip.STREAM_IMU, rig.imu.rate_hz, (0x04, 0x05, 0x12)),
                                   (mip.STREAM_EF, rig.imu.filter_rate_hz, (0x10, 0x11, 0x05, 0x0A))):
        reply = session.command(mip.cmd_base_rate(stream))
        base = next((int.from_bytes(d[:2], "big") for k, d in reply.fields if len(d) >= 2), 1000)
        decimator = max(1, int(round(base / wanted)))
        session.command(mip.cmd_message_format(stream, [(f, decimator) for f in fields]))
        rates[stream] = base / decimator
        log(f"imu: stream {stream} at {base / decimator:g} Hz (base {base} Hz / {decimator})")
    session.command(mip.cmd_dynamics_mode(mip.DYNAMICS_AIRBORNE))
    session.command(mip.cmd_auto_init(True))
    session.command(mip.cmd_reset_filter())
    log("imu: estimation filter initialized with automatic heading")
    session.command(mip.cmd_enable_stream(mip.STREAM_IMU, True))
    session.command(mip.cmd_enable_stream(mip.STREAM_EF, True))
    session.command(mip.cmd_resume())
    log(f"imu: streaming ({session.stats.commands} commands, {session.stats.resends} resends)")
    return {"device": info, "rates_hz": {"imu": rates[mip.STREAM_IMU], "filter": rates[mip.STREAM_EF]},
            "commands": session.stats.commands, "resends": session.stats.resends}

"""RTKLIB time-tag files (``*.tag``), written beside a logged stream by RTKLIB's str2str/rtknavi.

Layout (little-endian): a 60-byte text header (``TIMETAG RTKLIB <version>``), ``uint32 tick_f``,
``uint32 time`` and ``float64 sec`` (the GPST calendar reading of the start, as POSIX-style
seconds + fraction), then 8-byte records ``(uint32 tick_ms, uint32 file_pos)``: the
receive tick in ms since the start, and the byte position reached in the logged file.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aeromap.errors import FormatError
from aeromap.timebase import civil_to_gps

HEADER = 60


class TagError(FormatError):
    format_name = "RTKLIB time tag"


@dataclass
class TimeTag:
    header: str
    tick_f: int
    t_start_gps: float
    tick_ms: np.ndarray
    file_pos: np.ndarray
    trailing_bytes: int

    @property
    def t_end_gps(self) -> float:
        return self.t_start_gps + (float(self.tick_ms[-1]) / 1000.0 if len(self.tick_ms) else 0.0)


def parse(data: bytes) -> TimeTag:
    if len(data) < HEADER + 16 or not data.startswith(b"TIMETAG"):
        raise TagError("a 'TIMETAG' header of 60 bytes and a start time", found=repr(data[:16]), offset=0)
    header = data[:HEADER].split(b"\x00", 1)[0].decode("ascii", "replace")
    tick_f, t = np.frombuffer(data[HEADER:HEADER + 8], "<u4")
    sec = float(np.frombuffer(data[HEADER + 8:HEADER + 16], "<f8")[0])
    body = data[HEADER + 16:]
    n = len(body) // 8
    rec = np.frombuffer(body[:n * 8], "<u4").reshape(n, 2)
    return TimeTag(header, int(tick_f), float(civil_to_gps(float(t) + sec, "GPST")), rec[:, 0].astype(np.int64),
                   rec[:, 1].astype(np.int64), len(body) - n * 8)


def serialize(tag: TimeTag) -> bytes:
    from aeromap.timebase import gps_to_civil

    civil = float(gps_to_civil(tag.t_start_gps, "GPST"))
    whole = int(np.floor(civil))
    head = tag.header.encode()[:HEADER].ljust(HEADER, b"\x00")
    rec = np.stack([tag.tick_ms, tag.file_pos], 1).astype("<u4")
    return head + np.array([tag.tick_f, whole], "<u4").tobytes() + np.array([civil - whole], "<f8").tobytes() + rec.tobytes()

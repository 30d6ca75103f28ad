"""Recognise a raw file's format from its first bytes (and its name as a hint)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aeromap.errors import RtklibPosError, UnknownFormatError
from aeromap.formats import mip, nmea, novatel, pcap, rtklib_pos

FORMATS = ("pcap", "mip", "novatel", "rtklib_pos", "nmea", "ulog", "dataflash", "parquet", "las")
ULOG_MAGIC = b"ULog\x01\x12\x35"
DATAFLASH_FMT_HEAD = b"\xa3\x95\x80"
_PROBE = 65536


def detect(path, head: np.ndarray | None = None) -> str:
    """One of :data:`FORMATS`; raises :class:`UnknownFormatError` otherwise."""
    path = Path(path)
    if head is None:
        with open(path, "rb") as f:
            head = np.frombuffer(f.read(_PROBE), np.uint8)
    if len(head) == 0:
        raise UnknownFormatError("a non-empty file", found="0 bytes", path=str(path))
    text = head.tobytes()
    if text.startswith(b"PAR1"):
        return "parquet"
    if text.startswith(b"LASF"):
        return "las"
    if text.startswith(ULOG_MAGIC):
        return "ulog"
    if text.startswith(DATAFLASH_FMT_HEAD) or text.lstrip().startswith(b"FMT, "):
        return "dataflash"
    try:
        pcap.open_capture(head)
        return "pcap"
    except Exception:
        pass
    _, _, mip_len, _ = mip.frame(head)
    mip_bytes = int((mip_len + 6).sum())
    nov_bytes = int(novatel.parse(head).frames["length"].sum())
    if mip_bytes or nov_bytes:
        return "mip" if mip_bytes > nov_bytes else "novatel"
    lines = [ln for ln in text.splitlines()[:200] if ln.strip()]
    if any(ln.startswith(b"%") for ln in lines[:50]) and _looks_like_pos(lines):
        return "rtklib_pos"
    content = [ln.strip() for ln in lines if not ln.startswith(b"#")]
    if content and sum(ln.startswith(b"$") for ln in content) * 2 >= len(content) \
            and any(nmea.parse_sentence(ln) is not None for ln in content):
        return "nmea"
    if _looks_like_pos(lines) and path.suffix.lower() == ".pos":
        return "rtklib_pos"
    raise UnknownFormatError("pcap, MIP, NovAtel OEM, RTKLIB .pos, NMEA, PX4 ULog, ArduPilot DataFlash, Parquet or "
                             "LAS/LAZ", found=f"{text[:16]!r}...",
                             offset=0, path=str(path))


def _looks_like_pos(lines) -> bool:
    """Most of the first solution lines parse as RTKLIB solution lines (any output mode)."""
    probe = [ln for ln in lines if ln.startswith(b"%")][-30:] + [ln for ln in lines if not ln.startswith(b"%")][:20]
    try:
        pos = rtklib_pos.parse(b"\n".join(probe))
    except RtklibPosError:
        return False
    return 2 * len(pos.columns["t_gps"]) > sum(1 for ln in probe if not ln.startswith(b"%"))

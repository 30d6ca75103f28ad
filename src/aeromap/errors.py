"""The exceptions aeromap raises.

Every error aeromap raises on purpose is an :class:`AeromapError`. Files that a
parser cannot use raise a :class:`FormatError` subclass whose message names the
file (when known), the byte offset and what was expected there. Damage *inside*
an otherwise usable file never raises: parsers resync, skip, and count what they
skipped (see :class:`aeromap.formats.skips.SkipCounts`).
"""

from __future__ import annotations

import contextlib


class AeromapError(Exception):
    """Base class of every error aeromap raises on purpose."""


class ConfigError(AeromapError):
    """A configuration value (rig file, CLI option) is missing or out of range."""


class GeoidError(ConfigError):
    """A height conversion needs a geoid model or grid that is not available."""


class FormatError(AeromapError):
    """A file or byte buffer cannot be used as the format it was given as.

    Attributes: ``path`` (str or None), ``offset`` (byte offset or None),
    ``expected`` (what the parser looked for), ``found`` (what it saw).
    """

    format_name = "data"

    def __init__(self, expected: str, *, found: str | None = None,
                 offset: int | None = None, path: str | None = None):
        self.expected = expected
        self.found = found
        self.offset = offset
        self.path = path
        super().__init__(self._message())

    def _message(self) -> str:
        where = self.path or "<buffer>"
        if self.offset is not None:
            where += f" at byte {self.offset}"
        msg = f"{where}: not usable as {self.format_name}: expected {self.expected}"
        if self.found is not None:
            msg += f", found {self.found}"
        return msg

    def with_path(self, path: str) -> "FormatError":
        """The same error, naming ``path`` as the file."""
        return type(self)(self.expected, found=self.found, offset=self.offset, path=str(path))


class UnknownFormatError(FormatError):
    format_name = "any known format"


class PcapError(FormatError):
    format_name = "pcap/pcapng"


class Vlp16Error(FormatError):
    format_name = "Velodyne packets"


class MipError(FormatError):
    format_name = "MIP"


class NovatelError(FormatError):
    format_name = "NovAtel OEM log"


class RtklibPosError(FormatError):
    format_name = "RTKLIB .pos solution"


class NmeaError(FormatError):
    format_name = "NMEA 0183"


class LasError(FormatError):
    format_name = "LAS/LAZ"


@contextlib.contextmanager
def in_file(path):
    """Name ``path`` in any :class:`FormatError` raised inside (parsers of bytes do not know the file)."""
    try:
        yield
    except FormatError as e:
        if e.path is not None:
            raise
        raise e.with_path(str(path)) from None

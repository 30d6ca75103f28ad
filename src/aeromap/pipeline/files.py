"""File access shared by the stages: memory maps and atomic writes."""

from __future__ import annotations

import contextlib
import mmap
import os
from pathlib import Path

import numpy as np

from aeromap.errors import AeromapError


class MappedFile:
    """A read-only memory map of a file, as a uint8 array ``buf``.

    :meth:`release` drops the resident pages of a range already processed, so a
    stream through a file of any size keeps a bounded resident set.
    """

    def __init__(self, path):
        path = Path(path)
        if not path.is_file():
            raise AeromapError(f"{path}: no such file")
        self._mmap = None
        if path.stat().st_size == 0:
            self.buf = np.zeros(0, np.uint8)
            return
        with open(path, "rb") as f:
            self._mmap = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        self.buf = np.frombuffer(self._mmap, np.uint8)

    def release(self, end: int) -> None:
        """Drop resident pages of bytes [0, end)."""
        if self._mmap is None or not hasattr(mmap, "MADV_DONTNEED"):
            return
        end = (end // mmap.PAGESIZE) * mmap.PAGESIZE
        if end > 0:
            self._mmap.madvise(mmap.MADV_DONTNEED, 0, end)


def map_file(path) -> np.ndarray:
    """A read-only uint8 memory map of ``path`` (an empty array for an empty file)."""
    return MappedFile(path).buf


@contextlib.contextmanager
def atomic_path(final, suffix: str | None = None):
    """Yield a temporary path beside ``final``; rename it to ``final`` only on success.

    On any exception the temporary file is removed, so no partial output is
    ever left under the final name. ``suffix`` keeps the extension (for writers
    that choose their encoding by it).
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    suffix = final.suffix if suffix is None else suffix
    tmp = final.with_name(f".{final.stem}.partial-{os.getpid()}{suffix}")
    try:
        yield tmp
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise

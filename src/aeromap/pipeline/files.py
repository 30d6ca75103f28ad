"""File access shared by the stages: memory maps and atomic writes."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from aeromap.errors import AeromapError


def map_file(path) -> np.ndarray:
    """A read-only uint8 memory map of ``path`` (an empty array for an empty file)."""
    path = Path(path)
    if not path.is_file():
        raise AeromapError(f"{path}: no such file")
    if path.stat().st_size == 0:
        return np.zeros(0, np.uint8)
    return np.memmap(path, dtype=np.uint8, mode="r")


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

"""Byte-level helpers shared by the binary formats (compiled with numba)."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def u16le(b, i):
    return np.int64(b[i]) | (np.int64(b[i + 1]) << 8)


@nb.njit(cache=True, inline="always")
def u16be(b, i):
    return (np.int64(b[i]) << 8) | np.int64(b[i + 1])


@nb.njit(cache=True, inline="always")
def u32le(b, i):
    return (np.int64(b[i]) | (np.int64(b[i + 1]) << 8) | (np.int64(b[i + 2]) << 16)
            | (np.int64(b[i + 3]) << 24))


@nb.njit(cache=True, inline="always")
def u32be(b, i):
    return ((np.int64(b[i]) << 24) | (np.int64(b[i + 1]) << 16) | (np.int64(b[i + 2]) << 8)
            | np.int64(b[i + 3]))


@nb.njit(cache=True, inline="always")
def u32(b, i, big):
    return u32be(b, i) if big else u32le(b, i)


@nb.njit(cache=True, inline="always")
def u16(b, i, big):
    return u16be(b, i) if big else u16le(b, i)


def as_u8(data) -> np.ndarray:
    """A read-only uint8 view of bytes, bytearray, memoryview or an array."""
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).reshape(-1)
    return np.frombuffer(data, dtype=np.uint8)


def gather_rows(buf: np.ndarray, offsets: np.ndarray, length: int) -> np.ndarray:
    """Rows ``buf[offsets[i] : offsets[i] + length]`` as a (n, length) uint8 array (one copy)."""
    offsets = np.asarray(offsets, dtype=np.int64)
    if len(offsets) == 0:
        return np.empty((0, length), dtype=np.uint8)
    return buf[offsets[:, None] + np.arange(length, dtype=np.int64)[None, :]]


def rows_as(rows: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Reinterpret (n, itemsize) uint8 rows as a structured array of ``dtype``."""
    rows = np.ascontiguousarray(rows)
    return rows.view(dtype).reshape(len(rows))

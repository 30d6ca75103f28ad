"""Helpers to damage byte streams made of known records, for corruption tests."""

from __future__ import annotations

import numpy as np


def with_garbage(records: list[bytes], rng: np.random.Generator, *, every: int = 3, max_len: int = 40,
                 alphabet: bytes | None = None) -> tuple[bytes, list[int]]:
    """Records joined with random garbage before every ``every``-th one; returns (stream, kept indices)."""
    parts = []
    for i, rec in enumerate(records):
        if i % every == 1:
            n = int(rng.integers(1, max_len))
            junk = rng.integers(0, 256, n, dtype=np.uint8).tobytes() if alphabet is None else \
                bytes(rng.choice(list(alphabet), n))
            parts.append(junk)
        parts.append(rec)
    return b"".join(parts), list(range(len(records)))


def with_flipped(records: list[bytes], rng: np.random.Generator, *, every: int = 4) -> tuple[bytes, list[int]]:
    """Flip one bit inside every ``every``-th record; returns (stream, indices of intact records)."""
    parts, intact = [], []
    for i, rec in enumerate(records):
        if i % every == 2 and len(rec) > 0:
            b = bytearray(rec)
            pos = int(rng.integers(0, len(b)))
            b[pos] ^= 1 << int(rng.integers(0, 8))
            parts.append(bytes(b))
        else:
            parts.append(rec)
            intact.append(i)
    return b"".join(parts), intact


def truncated(records: list[bytes], cut: int) -> tuple[bytes, list[int]]:
    """All records, the last one cut ``cut`` bytes short; returns (stream, indices of whole records)."""
    stream = b"".join(records)
    return stream[:len(stream) - cut], list(range(len(records) - 1))

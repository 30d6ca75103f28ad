"""Arrays reused from one chunk to the next.

A chunked loop that allocates its columns afresh for every chunk makes the kernel map and
zero new pages each time (numpy asks for transparent huge pages, 2 MB at a time): over a
10-minute flight that system time rivals the computing itself. A :class:`Scratch` hands the
same memory out again: ``scratch.empty(name, shape, dtype)`` is a view of a named array kept
between calls, grown when a larger one is asked for. What it returns is valid until the same
name is asked for again; memory nobody has written to is zero.
"""

from __future__ import annotations

import numpy as np

HEADROOM = 1.25  # an array grows to this many times the size asked for (chunks vary in size)


class Scratch:
    """Named arrays reused between the chunks of a loop (see the module)."""

    def __init__(self):
        self._arrays: dict[str, np.ndarray] = {}

    def empty(self, name: str, shape, dtype) -> np.ndarray:
        """A C-ordered array of ``shape`` and ``dtype`` in the memory kept under ``name``."""
        shape = (int(shape),) if np.ndim(shape) == 0 else tuple(int(s) for s in shape)
        dtype = np.dtype(dtype)
        size = int(np.prod(shape))
        kept = self._arrays.get(name)
        if kept is None or kept.dtype != dtype or kept.size < size:
            kept = np.zeros(int(size * HEADROOM) + 1, dtype)
            self._arrays[name] = kept
        return kept[:size].reshape(shape)

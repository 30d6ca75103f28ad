"""The INS smoother's node matrices on disk, so that a flight of any length runs in bounded memory.

:class:`DiskNodeStore` has the methods of :class:`aeromap.nav.ins.NodeStore`: the forward pass
appends each chunk's prior and posterior covariances and transitions (float32), the backward
pass reads them back from the last chunk to the first. The files live in a temporary folder
(``TMPDIR``, else the system's) removed by :meth:`close` or when the store is collected.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

MATRICES = ("Pm", "Pp", "gain")


class DiskNodeStore:
    def __init__(self, directory=None):
        self._dir = tempfile.TemporaryDirectory(prefix="aeromap-nodes-", dir=directory)
        self._files = {name: open(Path(self._dir.name) / f"{name}.f32", "w+b") for name in MATRICES}
        self._chunks: list[tuple[int, int]] = []  # (first node, count)
        self._shape: tuple | None = None
        self._nodes = 0

    def append(self, Pm: np.ndarray, Pp: np.ndarray, gain: np.ndarray) -> None:
        self._shape = Pm.shape[1:]
        for name, a in zip(MATRICES, (Pm, Pp, gain)):
            np.ascontiguousarray(a, np.float32).tofile(self._files[name])
        self._chunks.append((self._nodes, len(Pm)))
        self._nodes += len(Pm)

    def reversed_chunks(self):
        """(first node index, Pm, Pp, gain) of each appended chunk, the last first."""
        for f in self._files.values():
            f.flush()
        per_node = int(np.prod(self._shape)) if self._shape else 0
        for first, count in reversed(self._chunks):
            out = []
            for name in MATRICES:
                f = self._files[name]
                f.seek(first * per_node * 4)
                out.append(np.fromfile(f, np.float32, count * per_node).reshape((count,) + self._shape))
            yield first, *out

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._dir.cleanup()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

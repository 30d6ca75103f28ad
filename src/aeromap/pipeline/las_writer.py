"""Writing point clouds as LAS/LAZ: the header (CRS, scales, time encoding), the point
records (return numbers, scan angle, extra bytes) and the chunked, overlapped writer."""

from __future__ import annotations

from pathlib import Path

import numba as nb
import numpy as np

from aeromap.formats import las, vlp16


@nb.njit(cache=True)
def bounds(pts):
    """(min, max) per column of an (n, 3) array in one pass."""
    lo = pts[0].copy()
    hi = pts[0].copy()
    for i in range(1, len(pts)):
        for c in range(3):
            v = pts[i, c]
            if v < lo[c]:
                lo[c] = v
            elif v > hi[c]:
                hi[c] = v
    return lo, hi


class CloudWriter:
    """LAS/LAZ 1.4 written chunk by chunk (atomically, by the caller's temp path); records the
    bounds; the writing of one chunk overlaps the computing of the next (a second thread)."""

    def __init__(self, tmp: Path, compress: bool, wkt: str | None, time_standard: bool = True):
        from concurrent.futures import ThreadPoolExecutor

        self.tmp, self.compress, self.wkt, self.time_standard = tmp, compress, wkt, time_standard
        self.header = self._writer = None
        self._pool = ThreadPoolExecutor(max_workers=1)
        self._pending = None
        self.points = 0
        self.lo, self.hi = np.full(3, np.inf), np.full(3, -np.inf)

    def write(self, xyz, **columns) -> None:
        import laspy

        if not len(xyz):
            return
        if self._writer is None:
            self.header = las.make_header(np.floor(xyz[0] / 1000) * 1000, wkt=self.wkt,
                                          gps_time_standard=self.time_standard)
            self._writer = laspy.open(self.tmp, mode="w", header=self.header, do_compress=self.compress,
                                      laz_backend=laspy.LazBackend.LazrsParallel if self.compress else None)
        if self._pending is not None:
            self._pending.result()
        self._pending = self._pool.submit(self._build_and_write, xyz, columns)
        lo, hi = bounds(np.ascontiguousarray(xyz))
        self.lo, self.hi = np.minimum(self.lo, lo), np.maximum(self.hi, hi)
        self.points += len(xyz)

    def _build_and_write(self, xyz, columns) -> None:
        self._writer.write_points(las.points(self.header, xyz[:, 0], xyz[:, 1], xyz[:, 2], **columns))

    def close(self) -> None:
        try:
            if self._pending is not None:
                self._pending.result()
        finally:
            self._pool.shutdown()
            if self._writer is not None:
                self._writer.close()


def return_columns(sel: dict) -> dict:
    rt = sel["return_type"]
    return {"intensity": sel["intensity"], "return_number": np.where(rt == vlp16.RETURN_LAST, 2, 1),
            "number_of_returns": np.where(rt == vlp16.RETURN_STRONGEST, 1, 2),
            "scan_angle_deg": np.degrees(sel["elevation"]), "extra": {"ring": sel["ring"], "laser_id": sel["laser_id"]}}

"""Streaming writers for column tables: Parquet, CSV, LAS/LAZ (atomic)."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from aeromap.errors import ConfigError, FormatError


class TableError(FormatError):
    format_name = "a table"
from aeromap.pipeline.files import atomic_path

TABLE_SUFFIXES = {".parquet": "parquet", ".pq": "parquet", ".csv": "csv", ".las": "las", ".laz": "laz"}


def table_kind(path) -> str:
    kind = TABLE_SUFFIXES.get(Path(path).suffix.lower())
    if kind is None:
        what = "is a folder" if Path(path).is_dir() else "unknown output type"
        raise ConfigError(f"{path}: {what}; allowed: a file ending in one of {', '.join(sorted(TABLE_SUFFIXES))}")
    return kind


class TableWriter:
    """Write column chunks (dict of equal-length arrays) to Parquet or CSV, atomically.

    Use as a context manager: the file appears under its name only when the
    block ends without an exception.
    """

    def __init__(self, path, kind: str):
        self.path = Path(path)
        self.kind = kind
        self.rows = 0
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_path(self.path))
        self._writer = None
        self._csv = None

    def write(self, cols: dict) -> None:
        n = len(next(iter(cols.values()))) if cols else 0
        if self.kind == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.table({k: np.asarray(v) for k, v in cols.items()})
            if self._writer is None:
                self._writer = pq.ParquetWriter(self._tmp, table.schema, compression="zstd")
            self._writer.write_table(table)
        else:
            if self._csv is None:
                self._csv = open(self._tmp, "w", newline="")
                self._csv.write(",".join(cols) + "\n")
            fmts = [_csv_format(np.asarray(v)) for v in cols.values()]
            np.savetxt(self._csv, np.column_stack([np.asarray(v, np.float64) for v in cols.values()]),
                       fmt=fmts, delimiter=",")
        self.rows += n

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if self._writer is not None:
            self._writer.close()
        if self._csv is not None:
            self._csv.close()
        if exc_type is None and self.rows == 0 and self._writer is None and self._csv is None:
            open(self._tmp, "wb").close()
        return self._stack.__exit__(exc_type, exc, tb)


def _csv_format(v: np.ndarray) -> str:
    if v.dtype.kind in "iub":
        return "%d"
    if v.dtype == np.float32:
        return "%.6g"
    return "%.9f"


def write_table(path, cols: dict, kind: str | None = None) -> None:
    """Write one table in one go (Parquet or CSV by suffix)."""
    kind = kind or table_kind(path)
    with TableWriter(path, kind) as w:
        w.write(cols)


def read_table(path) -> dict:
    """Read a Parquet or CSV table written by :func:`write_table` into numpy columns."""
    import pyarrow as pa

    path = Path(path)
    if path.is_dir():
        raise TableError("a Parquet or CSV table file", found="a folder", path=str(path))
    try:
        if path.suffix.lower() == ".csv":
            import pyarrow.csv as pcsv

            table = pcsv.read_csv(path)
        else:
            import pyarrow.parquet as pq

            table = pq.read_table(path)
    except pa.ArrowException as e:
        raise TableError("a Parquet or CSV table", found=" ".join(str(e).split())[:200], path=str(path)) from None
    return {name: table.column(name).to_numpy() for name in table.column_names}

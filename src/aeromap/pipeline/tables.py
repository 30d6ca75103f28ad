"""Streaming writers for column tables: Parquet, CSV (atomic), and self-describing Parquet.

A Parquet product carries its own description, so pandas/polars/pyarrow users need neither
the README nor a JSON sidecar:

- file level (schema metadata, one key per item, values as JSON text): ``producer``
  (``aeromap <version>``), ``product``, ``time_scale``, and whatever the producer adds
  (``origin`` of NED columns, ``configuration``, ``source`` ...);
- field level (each column's metadata, as text): ``unit``, ``frame``, ``description`` and
  ``values`` (the meaning of enumerated codes, as JSON).

Names that mean the same in every aeromap table (``t_gps``, ``lat``, ``n``, ``roll``,
``sd_n`` ...; see :data:`STANDARD_FIELDS`) are described without being asked; producers add
or override descriptions with ``fields``. CSV stays plain (no place for metadata).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np

from aeromap import SOFTWARE
from aeromap.errors import ConfigError, FormatError


class TableError(FormatError):
    format_name = "a table"
from aeromap.pipeline.files import atomic_path, remove_stale_partials

TABLE_SUFFIXES = {".parquet": "parquet", ".pq": "parquet", ".csv": "csv", ".las": "las", ".laz": "laz"}
FIELD_KEYS = ("unit", "frame", "description", "values")
GPS_TIME_SCALE = "GPS time: s since 1980-01-06 00:00 UTC, no leap seconds"

_NED = "NED at the origin (file metadata 'origin')"
_EULER = "ZYX Euler angle, FRD body to NED"
STANDARD_FIELDS = {
    "t_gps": {"unit": "s", "frame": GPS_TIME_SCALE},
    "lat": {"unit": "rad", "frame": "WGS84 geodetic latitude"},
    "lon": {"unit": "rad", "frame": "WGS84 geodetic longitude"},
    "h": {"unit": "m", "frame": "WGS84 ellipsoidal height"},
    **{k: {"unit": "m", "frame": _NED} for k in ("n", "e", "d")},
    **{k: {"unit": "m/s", "frame": "NED"} for k in ("vn", "ve", "vd")},
    "roll": {"unit": "rad", "frame": _EULER}, "pitch": {"unit": "rad", "frame": _EULER},
    "yaw": {"unit": "rad", "frame": _EULER + " (from north, clockwise)"},
    **{f"sd_{k}": {"unit": "m", "frame": "NED", "description": "1-sigma"} for k in ("n", "e", "d")},
    **{f"sd_{k}": {"unit": "m/s", "frame": "NED", "description": "1-sigma"} for k in ("vn", "ve", "vd")},
    **{f"sd_{k}": {"unit": "rad", "description": "1-sigma"} for k in ("roll", "pitch", "yaw")},
    **{f"cov_{k}": {"unit": "m^2", "frame": "NED", "description": "covariance"} for k in ("ne", "nd", "ed")},
    **{k: {"unit": "rad/s", "frame": "FRD body"} for k in ("wx", "wy", "wz")},
}


def table_kind(path) -> str:
    kind = TABLE_SUFFIXES.get(Path(path).suffix.lower())
    if kind is None:
        what = "is a folder" if Path(path).is_dir() else "unknown output type"
        raise ConfigError(f"{path}: {what}; allowed: a file ending in one of {', '.join(sorted(TABLE_SUFFIXES))}")
    return kind


def origin_metadata(origin) -> dict:
    """File metadata of the NED origin (lat, lon rad; h m WGS84 ellipsoidal)."""
    lat, lon, h = map(float, origin)
    return {"lat_rad": lat, "lon_rad": lon, "h_m": h, "lat_deg": float(np.degrees(lat)),
            "lon_deg": float(np.degrees(lon)), "datum": "WGS84, ellipsoidal height"}


class TableWriter:
    """Write column chunks (dict of equal-length arrays) to Parquet or CSV, atomically.

    Use as a context manager: the file appears under its name only when the
    block ends without an exception. Parquet files get ``metadata`` (file level) and
    ``fields`` ({column: {unit, frame, description, values}}) as described in the module.
    ``staged``: ``path`` is already a temporary name that the caller renames into place (or
    removes) with the files that go with it: written to directly, not staged a second time.
    """

    def __init__(self, path, kind: str, *, metadata: dict | None = None, fields: dict | None = None,
                 staged: bool = False):
        self.path = Path(path)
        self.kind = kind
        self.rows = 0
        self.metadata = {"producer": SOFTWARE, "time_scale": GPS_TIME_SCALE, **(metadata or {})}
        self.fields = fields or {}
        for name, info in self.fields.items():
            unknown = set(info) - set(FIELD_KEYS)
            if unknown:
                raise ValueError(f"field {name!r}: unknown metadata keys {sorted(unknown)} (allowed {FIELD_KEYS})")
        self._stack = contextlib.ExitStack()
        if staged:  # the folder made and swept of dead runs' temporaries, as atomic_path does
            self.path.parent.mkdir(parents=True, exist_ok=True)
            remove_stale_partials(self.path.parent)
            self._tmp = self.path
        else:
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
                # dictionary encoding only for columns that repeat values: on floats it costs 5x the write
                # (written chunk by chunk) and saves nothing
                repeating = [k for k, v in cols.items() if np.asarray(v).dtype.kind != "f"]
                self._schema = _described_schema(table.schema, self.metadata, self.fields)
                self._writer = pq.ParquetWriter(self._tmp, self._schema, compression="zstd", use_dictionary=repeating)
            self._writer.write_table(table.cast(self._schema))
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


def _described_schema(schema, metadata: dict, fields: dict):
    import pyarrow as pa

    described = []
    for f in schema:
        info = {**STANDARD_FIELDS.get(f.name, {}), **fields.get(f.name, {})}
        meta = {k: (v if isinstance(v, str) else json.dumps(v)) for k, v in info.items()}
        described.append(f.with_metadata(meta) if meta else f)
    file_meta = {k: json.dumps(v, default=json_default) for k, v in metadata.items()}
    return pa.schema(described, metadata=file_meta)


def json_default(v):
    """``json.dumps(default=...)`` for numpy scalars and arrays and paths."""
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON-serializable: {type(v).__name__}")


def _csv_format(v: np.ndarray) -> str:
    if v.dtype.kind in "iub":
        return "%d"
    if v.dtype == np.float32:
        return "%.6g"
    return "%.9f"


def write_table(path, cols: dict, kind: str | None = None, *, metadata: dict | None = None,
                fields: dict | None = None, staged: bool = False) -> None:
    """Write one table in one go (Parquet or CSV by suffix); see :class:`TableWriter`."""
    kind = kind or table_kind(path)
    with TableWriter(path, kind, metadata=metadata, fields=fields, staged=staged) as w:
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


def read_table_metadata(path) -> dict:
    """``{"file": {key: value}, "fields": {column: {unit, frame, ...}}, "rows": n, "types": {column: type}}``
    of a Parquet file (any producer: values that are not JSON stay text)."""
    import pyarrow.parquet as pq

    meta = pq.read_metadata(path)
    schema = meta.schema.to_arrow_schema()

    def decode(raw: bytes):
        text = raw.decode("utf-8", "replace")
        try:
            return json.loads(text)
        except ValueError:
            return text

    file_meta = {k.decode(): decode(v) for k, v in (schema.metadata or {}).items() if k != b"ARROW:schema"}
    fields = {f.name: {k.decode(): decode(v) if k == b"values" else v.decode("utf-8", "replace")
                       for k, v in f.metadata.items()} for f in schema if f.metadata}
    return {"file": file_meta, "fields": fields, "rows": int(meta.num_rows),
            "types": {f.name: str(f.type) for f in schema}}

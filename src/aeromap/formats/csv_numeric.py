"""Numeric CSV tables (IMU logs and the like): every well-formed row, the rest counted."""

from __future__ import annotations

import numpy as np

from aeromap.errors import FormatError
from aeromap.formats.skips import SkipCounts


class CsvError(FormatError):
    format_name = "numeric CSV"


def parse(text: bytes | str, *, delimiter: str = ",", columns: int | None = None) -> tuple[np.ndarray, SkipCounts]:
    """Rows of numbers -> (n, columns) float64 array.

    The width is ``columns`` or the most common field count; rows of another width,
    with a non-number, or blank are skipped and counted (logs often start and end with
    a partial line); a header line of names is skipped the same way.
    """
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    skipped = SkipCounts()
    if not lines:
        raise CsvError("rows of numbers", found="no data lines")
    widths = np.array([ln.count(delimiter) + 1 for ln in lines])
    width = columns or int(np.bincount(widths).argmax())
    good = widths == width
    skipped.add("wrong_field_count", int((~good).sum()))
    rows = [ln for ln, ok in zip(lines, good) if ok]
    try:
        values = np.array(delimiter.join(rows).replace("\n", delimiter).split(delimiter), dtype=np.float64)
        values = values.reshape(len(rows), width)
    except ValueError:
        values, bad = [], 0
        for ln in rows:
            try:
                values.append([float(v) for v in ln.split(delimiter)])
            except ValueError:
                bad += 1
        skipped.add("not_a_number", bad)
        values = np.asarray(values, np.float64).reshape(-1, width)
    if len(values) == 0:
        raise CsvError(f"rows of {width} numbers", found=f"{len(lines)} lines, none usable")
    return values, skipped

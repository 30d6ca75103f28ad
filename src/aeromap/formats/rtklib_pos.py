"""RTKLIB solution files (``.pos``): llh, xyz and enu layouts.

Header lines start with ``%``; the last one naming columns decides the layout
(time scale GPST/UTC/JST; lat/lon/height, x/y/z-ecef or e/n/u-baseline;
optional velocity block). Data lines may use calendar (``yyyy/mm/dd hh:mm:ss.sss``)
or week/TOW time, either whitespace or a one-character separator.

Off-diagonal standard deviations are written by RTKLIB as sign(c)·sqrt(|c|);
the parser keeps them as written (``sdne`` ...) and adds the covariances
(``cov_ne`` = sdne·|sdne| ...). Lines that do not fit the layout are skipped
and counted, never fatal.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from aeromap.errors import RtklibPosError
from aeromap.formats.skips import SkipCounts
from aeromap.timebase import SECONDS_PER_WEEK, civil_to_gps, datetime64_to_unix, gps_to_civil, unix_to_datetime64

Q_FIX, Q_FLOAT, Q_SBAS, Q_DGPS, Q_SINGLE, Q_PPP, Q_DR = 1, 2, 3, 4, 5, 6, 7
Q_NAMES = {1: "fix", 2: "float", 3: "sbas", 4: "dgps", 5: "single", 6: "ppp", 7: "dr"}

LAYOUTS = {
    "llh": ("lat_deg", "lon_deg", "h", "q", "ns", "sdn", "sde", "sdu", "sdne", "sdeu", "sdun", "age", "ratio"),
    "xyz": ("x", "y", "z", "q", "ns", "sdx", "sdy", "sdz", "sdxy", "sdyz", "sdzx", "age", "ratio"),
    "enu": ("e", "n", "u", "q", "ns", "sde", "sdn", "sdu", "sden", "sdnu", "sdue", "age", "ratio"),
}
VELOCITY = ("vn", "ve", "vu", "sdvn", "sdve", "sdvu", "sdvne", "sdveu", "sdvun")
_OFFDIAG = {"llh": (("sdne", "cov_ne"), ("sdeu", "cov_eu"), ("sdun", "cov_un")),
            "xyz": (("sdxy", "cov_xy"), ("sdyz", "cov_yz"), ("sdzx", "cov_zx")),
            "enu": (("sden", "cov_en"), ("sdnu", "cov_nu"), ("sdue", "cov_ue"))}
_COLUMN_LINE = re.compile(r"^%\s*(GPST|UTC|JST)\s")


@dataclass
class PosFile:
    """A parsed solution: ``columns`` (``t_gps`` plus the layout's names), its layout
    (``llh``/``xyz``/``enu``), time scale and format, height kind, and skips."""

    columns: dict
    layout: str
    time_scale: str
    time_format: str  # "calendar" or "week"
    height: str  # "ellipsoidal" or "geodetic"
    header: list
    skipped: SkipCounts


def parse(text: bytes | str) -> PosFile:
    """Solution text -> :class:`PosFile`. Raises :class:`RtklibPosError` when no line fits."""
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    lines = text.splitlines()
    header = [ln for ln in lines if ln.startswith("%")]
    data = [ln for ln in lines if ln.strip() and not ln.startswith("%")]
    skipped = SkipCounts()
    layout, scale, velocity, dms, height = "llh", "GPST", None, False, "ellipsoidal"
    col_line = next((ln for ln in reversed(header) if _COLUMN_LINE.match(ln)), None)
    if col_line is not None:
        scale = _COLUMN_LINE.match(col_line).group(1)
        if "x-ecef" in col_line:
            layout = "xyz"
        elif "e-baseline" in col_line:
            layout = "enu"
        dms = "latitude(d'\")" in col_line
        velocity = "vn(m/s)" in col_line
    if any("height=" in ln and "geodetic" in ln for ln in header):
        height = "geodetic"
    if not data:
        raise RtklibPosError("solution lines after the % header", found="none")
    sep = None
    first = data[0].strip()
    if "," in first and len(first.split(",")) >= 14:
        sep = ","
    tokens_first = _split(first, sep)
    calendar = "/" in tokens_first[0]
    n_body = 3 * 3 - 3 + len(LAYOUTS[layout]) if dms else len(LAYOUTS[layout])
    width = 2 + n_body
    if velocity is None:
        velocity = len(tokens_first) == width + len(VELOCITY)
    if velocity:
        width += len(VELOCITY)
    rows, bad = [], 0
    for ln in data:
        tok = _split(ln.strip(), sep)
        if len(tok) == width:
            rows.append(tok)
        else:
            bad += 1
    skipped.add("wrong_field_count", bad)
    if not rows:
        raise RtklibPosError(f"{width}-field solution lines ({layout})", found=f"{len(data)} lines of other widths")
    arr = np.array(rows, dtype=object).reshape(len(rows), width)
    t_gps, time_ok = _times(arr[:, 0], arr[:, 1], calendar, scale)
    body = arr[:, 2:]
    numeric, num_ok = _floats(body)
    ok = time_ok & num_ok
    skipped.add("malformed", int((~ok).sum()))
    numeric, t_gps = numeric[ok], t_gps[ok]
    if len(t_gps) == 0:
        raise RtklibPosError(f"{width}-field solution lines ({layout}, {'calendar' if calendar else 'week/TOW'} time)",
                             found=f"{len(data)} lines, none usable")
    names = list(LAYOUTS[layout])
    cols: dict = {"t_gps": t_gps}
    if dms:
        cols["lat_deg"] = _dms(numeric[:, 0:3])
        cols["lon_deg"] = _dms(numeric[:, 3:6])
        numeric = numeric[:, 6:]
        names = names[2:]
    for j, name in enumerate(names + (list(VELOCITY) if velocity else [])):
        cols[name] = numeric[:, j]
    cols["q"] = np.rint(cols["q"]).astype(np.int8)
    cols["ns"] = np.rint(cols["ns"]).astype(np.int16)
    for sd, cov in _OFFDIAG[layout]:
        cols[cov] = cols[sd] * np.abs(cols[sd])
    return PosFile(cols, layout, scale, "calendar" if calendar else "week", height, header, skipped)


def _split(line: str, sep):
    return line.split(sep) if sep else line.split()


def _dms(dms: np.ndarray) -> np.ndarray:
    sign = np.where(dms[:, 0] < 0, -1.0, 1.0)
    return sign * (np.abs(dms[:, 0]) + dms[:, 1] / 60 + dms[:, 2] / 3600)


def _floats(body: np.ndarray):
    try:
        return body.astype(np.float64), np.ones(len(body), bool)
    except ValueError:
        out = np.full(body.shape, np.nan)
        ok = np.ones(len(body), bool)
        for i, row in enumerate(body):
            try:
                out[i] = np.array(row, dtype=np.float64)
            except ValueError:
                ok[i] = False
        return out, ok


def _times(a: np.ndarray, b: np.ndarray, calendar: bool, scale: str):
    n = len(a)
    ok = np.ones(n, bool)
    if not calendar:
        try:
            return np.array(a, np.float64) * SECONDS_PER_WEEK + np.array(b, np.float64), ok
        except ValueError:
            out = np.full(n, np.nan)
            for i in range(n):
                try:
                    out[i] = float(a[i]) * SECONDS_PER_WEEK + float(b[i])
                except ValueError:
                    ok[i] = False
            return out, ok
    text = np.char.add(np.char.add(np.char.replace(a.astype(str), "/", "-"), "T"), b.astype(str))
    try:
        civil = datetime64_to_unix(text.astype("datetime64[us]"))
    except ValueError:
        civil = np.full(n, np.nan)
        for i, s in enumerate(text):
            try:
                civil[i] = datetime64_to_unix(np.datetime64(s, "us"))
            except ValueError:
                ok[i] = False
    return civil_to_gps(civil, scale), ok


def serialize(columns: dict, *, layout: str = "llh", time_format: str = "calendar", time_scale: str = "GPST",
              velocity: bool | None = None, program: str = "aeromap", decimals: int = 3) -> bytes:
    """Columns (as :func:`parse` returns them) -> RTKPOST-style solution text.

    Off-diagonal terms are taken from ``cov_*`` when present (written signed-sqrt).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {layout!r}")
    t = np.asarray(columns["t_gps"], np.float64)
    n = len(t)
    if velocity is None:
        velocity = "vn" in columns
    names = list(LAYOUTS[layout]) + (list(VELOCITY) if velocity else [])
    values = {}
    for name in names:
        if name in columns:
            values[name] = np.asarray(columns[name], np.float64)
        else:
            cov = dict(_OFFDIAG[layout]).get(name)
            if cov and cov in columns:
                c = np.asarray(columns[cov], np.float64)
                values[name] = np.sign(c) * np.sqrt(np.abs(c))
            else:
                values[name] = np.zeros(n)
    step = 10.0 ** -decimals
    if time_format == "week":
        tr = np.round(t / step) * step
        week = np.floor(tr / SECONDS_PER_WEEK).astype(np.int64)
        tow = tr - week * SECONDS_PER_WEEK
        time_text = [f"{w:4d} {s:{8 + decimals}.{decimals}f}" for w, s in zip(week, tow)]
    elif time_format == "calendar":
        civil = gps_to_civil(t, time_scale)
        unit = {0: "s", 3: "ms", 6: "us"}.get(decimals, "ms")
        stamp = np.datetime_as_string(unix_to_datetime64(np.round(civil / step) * step).astype(f"datetime64[{unit}]"))
        time_text = np.char.replace(np.char.replace(stamp, "-", "/"), "T", " ").tolist()
    else:
        raise ValueError(f"time_format must be 'calendar' or 'week', got {time_format!r}")
    coord = {"llh": ("{:14.9f}", "{:14.9f}", "{:10.4f}"), "xyz": ("{:14.4f}",) * 3, "enu": ("{:14.4f}",) * 3}[layout]
    fmt = " ".join(coord) + " {:3.0f} {:3.0f}" + " {:8.4f}" * 6 + " {:6.2f} {:6.1f}"
    if velocity:
        fmt += " {:10.5f}" * 3 + " {:8.5f}" * 6
    stacked = np.stack([values[k] for k in names], axis=1)
    body = [tt + "   " + fmt.format(*row) for tt, row in zip(time_text, stacked.tolist())]
    legend = {"llh": "lat/lon/height=WGS84/ellipsoidal", "xyz": "x/y/z-ecef=WGS84", "enu": "e/n/u-baseline=WGS84"}[layout]
    heads = {"llh": "latitude(deg) longitude(deg)  height(m)", "xyz": "x-ecef(m)      y-ecef(m)      z-ecef(m)",
             "enu": "e-baseline(m)  n-baseline(m)  u-baseline(m)"}[layout]
    sd = {"llh": "sdn(m)   sde(m)   sdu(m)  sdne(m)  sdeu(m)  sdun(m)", "xyz": "sdx(m)   sdy(m)   sdz(m)  sdxy(m)  sdyz(m)  sdzx(m)",
          "enu": "sde(m)   sdn(m)   sdu(m)  sden(m)  sdnu(m)  sdue(m)"}[layout]
    col_line = f"%  {time_scale:<14s}{heads}   Q  ns   {sd} age(s)  ratio"
    if velocity:
        col_line += "    vn(m/s)    ve(m/s)    vu(m/s)      sdvn     sdve     sdvu    sdvne    sdveu    sdvun"
    text = [f"% program   : {program}", f"% ({legend},Q=1:fix,2:float,3:sbas,4:dgps,5:single,6:ppp,ns=# of satellites)",
            col_line] + body
    return ("\n".join(text) + "\n").encode()

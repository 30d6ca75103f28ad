"""RTKLIB solution files (``.pos``): every output mode of RTKPOST/rnx2rtkp.

Header lines start with ``%``. The last one naming columns decides the layout (time scale
GPST/UTC/JST; lat/lon/height in degrees or ``d m s``, x/y/z-ecef or e/n/u-baseline; the
optional velocity block: ``vn ve vu`` for llh, ``vx vy vz`` (ECEF) for xyz); the legend line
gives the datum and whether heights are ellipsoidal or geodetic (above RTKLIB's geoid);
``ref pos`` gives the base position of relative modes (lat/lon/h, in degrees or d m s, or
ECEF x/y/z). Data lines hold calendar (``yyyy/mm/dd hh:mm:ss.sss``, any decimals) or
week/TOW time, fields split by whitespace or by RTKLIB's field separator (``-s``; RTKLIB
puts a space, not the separator, between date and time). Without a column line the layout is
taken from the field count and values (llh, xyz), and ``layout_from`` says so.

Off-diagonal standard deviations are written by RTKLIB as sign(c)·sqrt(|c|);
the parser keeps them as written (``sdne`` ...) and adds the covariances
(``cov_ne`` = sdne·|sdne| ...). Lines that do not fit the layout are skipped
and counted, never fatal. No coordinate conversion happens here (see
:mod:`aeromap.pipeline.navdata`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from aeromap.errors import RtklibPosError
from aeromap.formats.skips import SkipCounts
from aeromap.timebase import SECONDS_PER_WEEK, civil_to_gps, datetime64_to_unix, gps_to_civil

Q_FIX, Q_FLOAT, Q_SBAS, Q_DGPS, Q_SINGLE, Q_PPP, Q_DR = 1, 2, 3, 4, 5, 6, 7
Q_NAMES = {1: "fix", 2: "float", 3: "sbas", 4: "dgps", 5: "single", 6: "ppp", 7: "dr"}

LAYOUTS = {
    "llh": ("lat_deg", "lon_deg", "h", "q", "ns", "sdn", "sde", "sdu", "sdne", "sdeu", "sdun", "age", "ratio"),
    "xyz": ("x", "y", "z", "q", "ns", "sdx", "sdy", "sdz", "sdxy", "sdyz", "sdzx", "age", "ratio"),
    "enu": ("e", "n", "u", "q", "ns", "sde", "sdn", "sdu", "sden", "sdnu", "sdue", "age", "ratio"),
}
VELOCITY = ("vn", "ve", "vu", "sdvn", "sdve", "sdvu", "sdvne", "sdveu", "sdvun")
VELOCITY_ECEF = ("vx", "vy", "vz", "sdvx", "sdvy", "sdvz", "sdvxy", "sdvyz", "sdvzx")
_OFFDIAG = {"llh": (("sdne", "cov_ne"), ("sdeu", "cov_eu"), ("sdun", "cov_un")),
            "xyz": (("sdxy", "cov_xy"), ("sdyz", "cov_yz"), ("sdzx", "cov_zx")),
            "enu": (("sden", "cov_en"), ("sdnu", "cov_nu"), ("sdue", "cov_ue"))}
_COLUMN_LINE = re.compile(r"^%\s*(GPST|UTC|JST)[\s,;|]")
_LEGEND = re.compile(r"\((lat/lon/height|x/y/z-ecef|e/n/u-baseline)=([^,/)]+)(?:/([^,)]+))?")
_NUMERIC = set("0123456789.+-eE/: ")


@dataclass
class PosFile:
    """A parsed solution: ``columns`` (``t_gps`` plus the layout's names), its layout
    (``llh``/``xyz``/``enu``), time scale and format, height kind (``ellipsoidal`` or
    ``geodetic``), datum, the base position of relative modes (``ref_pos``: (lat deg, lon deg,
    h m ellipsoidal) when ``ref_pos_kind`` is ``llh``, ECEF m when ``xyz``; None when the
    header has none), the field separator, and skips."""

    columns: dict
    layout: str
    time_scale: str
    time_format: str  # "calendar" or "week"
    height: str  # "ellipsoidal" or "geodetic"
    header: list
    skipped: SkipCounts
    datum: str = "WGS84"
    ref_pos: tuple | None = None
    ref_pos_kind: str | None = None
    separator: str | None = None
    dms: bool = False
    layout_from: str = "column line"  # or "field count"

    @property
    def velocity(self) -> bool:
        return "vn" in self.columns or "vx" in self.columns


def parse(text: bytes | str) -> PosFile:
    """Solution text -> :class:`PosFile`. Raises :class:`RtklibPosError` when no line fits."""
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    lines = text.splitlines()
    header = [ln for ln in lines if ln.startswith("%")]
    data = [ln for ln in lines if ln.strip() and not ln.startswith("%")]
    skipped = SkipCounts()
    if not data:
        raise RtklibPosError("solution lines after the % header", found="none")
    sep = _separator(data[:50])
    if sep:
        table = str.maketrans({c: " " for c in sep})
        data = [ln.translate(table) for ln in data]
    tokens = [t for t in (ln.split() for ln in data) if t]
    if not tokens:
        raise RtklibPosError("solution lines after the % header", found="only separators")
    scale, layout, dms, velocity, layout_from = "GPST", None, False, None, "column line"
    col_line = next((ln for ln in reversed(header) if _COLUMN_LINE.match(ln)), None)
    if col_line is not None:
        scale = _COLUMN_LINE.match(col_line).group(1)
        layout = "xyz" if "x-ecef" in col_line else "enu" if "e-baseline" in col_line else "llh"
        dms = "latitude(d'\")" in col_line
        velocity = "vn(m/s)" in col_line or "vx(m/s)" in col_line
    datum, height = "WGS84", "ellipsoidal"
    legend = next((m for m in map(_LEGEND.search, header) if m), None)
    if legend is not None:
        datum = legend.group(2).strip()
        height = "geodetic" if (legend.group(3) or "").strip() == "geodetic" else "ellipsoidal"
    first = tokens[0]
    calendar = "/" in first[0]
    if layout is None:
        layout, dms, velocity = _guess_layout(tokens, calendar)
        layout_from = "field count"
    width = 2 + len(LAYOUTS[layout]) + (4 if dms else 0) + (len(VELOCITY) if velocity else 0)
    widths = np.fromiter(map(len, tokens), np.int64, len(tokens))
    good = widths == width
    skipped.add("wrong_field_count", int((~good).sum()))
    if not good.any():
        raise RtklibPosError(f"{width}-field solution lines ({layout}{', d m s' if dms else ''}"
                             f"{', velocity' if velocity else ''})",
                             found=f"{len(data)} lines of other widths (first: {int(widths[0])} fields)")
    arr = np.array([t for t, ok in zip(tokens, good) if ok], dtype=object)
    t_gps, time_ok = _times(arr[:, 0], arr[:, 1], calendar, scale)
    numeric, num_ok = _floats(arr[:, 2:])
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
    velocity_names = list(VELOCITY_ECEF if layout == "xyz" else VELOCITY) if velocity else []
    for j, name in enumerate(names + velocity_names):
        cols[name] = numeric[:, j]
    cols["q"] = np.rint(cols["q"]).astype(np.int8)
    cols["ns"] = np.rint(cols["ns"]).astype(np.int16)
    for sd, cov in _OFFDIAG[layout]:
        cols[cov] = cols[sd] * np.abs(cols[sd])
    ref_pos, ref_kind = _ref_pos(header, sep)
    return PosFile(cols, layout, scale, "calendar" if calendar else "week", height, header, skipped, datum=datum,
                   ref_pos=ref_pos, ref_pos_kind=ref_kind, separator=sep, dms=dms, layout_from=layout_from)


def _separator(lines) -> str | None:
    """RTKLIB's field separator (``-s``): the characters other than digits, signs, date and time
    marks, letters and blanks that most of the first data lines hold."""
    counts: dict = {}
    for ln in lines:
        for c in set(ln) - _NUMERIC:
            counts[c] = counts.get(c, 0) + 1
    sep = {c for c, k in counts.items() if 2 * k > len(lines) and not c.isalpha() and not c.isspace()}
    return "".join(sorted(sep)) or None


def _guess_layout(tokens, calendar: bool):
    """(layout, dms, velocity) of header-less lines from their field count and values."""
    n = len(tokens[0]) - 2
    base = len(LAYOUTS["llh"])
    for dms, velocity in ((False, False), (True, False), (False, True), (True, True)):
        if n == base + (4 if dms else 0) + (len(VELOCITY) if velocity else 0):
            break
    else:
        raise RtklibPosError("15, 19, 24 or 28 fields per solution line (no column line in the header)",
                             found=f"{n + 2} fields")
    try:
        first = np.array(tokens[0][2:5], np.float64)
    except ValueError:
        raise RtklibPosError("numbers in the first solution line", found=" ".join(tokens[0])) from None
    if not dms and 6.2e6 < np.linalg.norm(first) < 6.5e6:
        return "xyz", False, velocity
    return "llh", dms, velocity


def _ref_pos(header, sep):
    """The ``% ref pos :`` line -> ((lat deg, lon deg, h) or (x, y, z), "llh"/"xyz"), or (None, None)."""
    line = next((ln for ln in header if ln.lstrip("% ").startswith("ref pos")), None)
    if line is None:
        return None, None
    text = line.split(":", 1)[1]
    if sep:
        text = text.translate(str.maketrans({c: " " for c in sep}))
    try:
        v = [float(x) for x in text.split()]
    except ValueError:
        return None, None
    if len(v) == 7:
        lat, lon = _dms(np.array([v[0:3], v[3:6]]))
        v = [float(lat), float(lon), v[6]]
    if len(v) != 3 or not any(v):
        return None, None
    kind = "xyz" if 6.2e6 < float(np.linalg.norm(v)) < 6.5e6 and abs(v[0]) > 360 else "llh"
    return tuple(v), kind


def _dms(dms: np.ndarray) -> np.ndarray:
    sign = np.where(np.signbit(dms[:, 0]), -1.0, 1.0)  # "-0 30 00.0" is south/west too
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
              velocity: bool | None = None, program: str = "aeromap", decimals: int = 3, separator: str = " ",
              ref_pos: tuple | None = None) -> bytes:
    """Columns (as :func:`parse` returns them) -> RTKPOST-style solution text.

    Off-diagonal terms are taken from ``cov_*`` when present (written signed-sqrt). Times are
    rounded to ``decimals`` (0-9) digits of a second; ``separator`` goes between fields as with
    RTKLIB's ``-s`` (a space between date and time); ``ref_pos`` is written as RTKLIB writes the
    base of relative modes (lat deg, lon deg, h; ECEF m for xyz).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {layout!r}")
    if not 0 <= decimals <= 9:
        raise ValueError(f"decimals must be 0..9, got {decimals}")
    t = np.asarray(columns["t_gps"], np.float64)
    n = len(t)
    velocity_names = list(VELOCITY_ECEF if layout == "xyz" else VELOCITY)
    if velocity is None:
        velocity = velocity_names[0] in columns
    names = list(LAYOUTS[layout]) + (velocity_names if velocity else [])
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
    time_text = _time_text(t, time_format, time_scale, decimals, separator)
    coord = {"llh": ("{:14.9f}", "{:14.9f}", "{:10.4f}"), "xyz": ("{:14.4f}",) * 3, "enu": ("{:14.4f}",) * 3}[layout]
    widths = list(coord) + ["{:3.0f}", "{:3.0f}"] + ["{:8.4f}"] * 6 + ["{:6.2f}", "{:6.1f}"]
    if velocity:
        widths += ["{:10.5f}"] * 3 + ["{:8.5f}"] * 6
    fmt = separator.join(widths)
    stacked = np.stack([values[k] for k in names], axis=1)
    gap = "   " if separator == " " else separator
    body = [tt + gap + fmt.format(*row) for tt, row in zip(time_text, stacked.tolist())]
    legend = {"llh": "lat/lon/height=WGS84/ellipsoidal", "xyz": "x/y/z-ecef=WGS84", "enu": "e/n/u-baseline=WGS84"}[layout]
    heads = {"llh": "latitude(deg) longitude(deg)  height(m)", "xyz": "x-ecef(m)      y-ecef(m)      z-ecef(m)",
             "enu": "e-baseline(m)  n-baseline(m)  u-baseline(m)"}[layout]
    sd = {"llh": "sdn(m)   sde(m)   sdu(m)  sdne(m)  sdeu(m)  sdun(m)", "xyz": "sdx(m)   sdy(m)   sdz(m)  sdxy(m)  sdyz(m)  sdzx(m)",
          "enu": "sde(m)   sdn(m)   sdu(m)  sden(m)  sdnu(m)  sdue(m)"}[layout]
    col_line = f"%  {time_scale:<14s}{heads}   Q  ns   {sd} age(s)  ratio"
    if velocity:
        v = velocity_names
        col_line += f"    {v[0]}(m/s)    {v[1]}(m/s)    {v[2]}(m/s)      " + "     ".join(v[3:])
    text = [f"% program   : {program}"]
    if ref_pos is not None:
        text.append("% ref pos   : " + (" ".join(f"{x:14.4f}" for x in ref_pos) if layout == "xyz" else
                                       f"{ref_pos[0]:13.9f} {ref_pos[1]:14.9f} {ref_pos[2]:10.4f}"))
    text += [f"% ({legend},Q=1:fix,2:float,3:sbas,4:dgps,5:single,6:ppp,ns=# of satellites)", col_line] + body
    return ("\n".join(text) + "\n").encode()


def _time_text(t: np.ndarray, time_format: str, time_scale: str, decimals: int, separator: str) -> list:
    """GPS times -> RTKLIB's time fields, rounded (not truncated) to ``decimals`` digits."""
    if time_format == "week":
        ticks = np.round(t * 10.0 ** decimals).astype(np.int64)  # exact integers: no float re-rounding
        per_week = SECONDS_PER_WEEK * 10 ** decimals
        week, tow = np.divmod(ticks, per_week)
        whole, frac = np.divmod(tow, 10 ** decimals)
        tail = [f".{f:0{decimals}d}" if decimals else "" for f in frac.tolist()]
        width = 6 + (decimals + 1 if decimals else 0)
        return [f"{w:4d}{separator}{str(s) + f:>{width}}" for w, s, f in zip(week.tolist(), whole.tolist(), tail)]
    if time_format == "calendar":
        civil = gps_to_civil(t, time_scale)
        ticks = np.round(civil * 10.0 ** decimals).astype(np.int64)
        whole, frac = np.divmod(ticks, 10 ** decimals)
        stamp = np.datetime_as_string(whole.astype("datetime64[s]"))
        tail = [f".{f:0{decimals}d}" if decimals else "" for f in frac.tolist()]
        return [d.replace("-", "/").replace("T", " ") + f for d, f in zip(stamp.tolist(), tail)]
    raise ValueError(f"time_format must be 'calendar' or 'week', got {time_format!r}")

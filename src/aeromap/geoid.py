"""Heights above a geoid (gravity-related, e.g. EGM2008) and WGS84 ellipsoidal heights.

aeromap works in ellipsoidal heights. Geoid heights come in (RTKLIB solutions written with
``out-height=geodetic``) and go out (``aeromap cloud --vertical EGM2008``) only through PROJ's
geoid grids, found by pyproj in its own data folder, ``PROJ_DATA``/``PROJ_LIB``, the user's
PROJ folder and the system's (Debian's ``proj-data``: ``/usr/share/proj``). PROJ falls back to
a "ballpark" transformation that leaves heights unchanged when a grid is missing; here a
missing grid is an error (:class:`GeoidError`) naming the grid and how to get it, never a
silently wrong height.

Models: ``EGM2008`` (EPSG:3855), ``EGM96`` (EPSG:5773), any vertical CRS ``EPSG:XXXX``, and
``rtklib``: RTKLIB's embedded geoid (``out-geoid=internal``, its default), which is EGM96
sampled on a 1° grid and interpolated bilinearly; it is rebuilt here from PROJ's EGM96 grid
(it reproduces RTKLIB's geoid heights to 0.1 mm; PROJ's full 15' EGM96 differs from it by up
to metres in mountains).
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import numpy as np

from aeromap.errors import GeoidError

GEOID_MODELS = {"EGM2008": 3855, "EGM96": 5773}
RTKLIB_INTERNAL = "rtklib"
ELLIPSOIDAL = "ellipsoidal"
SYSTEM_GRID_DIRS = ("/usr/share/proj", "/usr/local/share/proj")


def grid_search_path() -> list[str]:
    """The folders PROJ searches for grids; adds the system's grid folders once (pyproj's
    wheels search only their own data folder by default)."""
    import pyproj.datadir

    current = [d for d in pyproj.datadir.get_data_dir().split(os.pathsep) if d]
    for folder in SYSTEM_GRID_DIRS:
        if Path(folder).is_dir() and folder not in current:
            pyproj.datadir.append_data_dir(folder)
            current.append(folder)
    return current


def vertical_crs(spec: str, option: str = "--vertical"):
    """``EGM2008``, ``EGM96`` or ``EPSG:XXXX`` (a vertical CRS) -> pyproj CRS; ``ellipsoidal`` -> None."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    if spec is None or spec.lower() == ELLIPSOIDAL:
        return None
    code = GEOID_MODELS.get(spec.upper())
    try:
        crs = CRS.from_epsg(code) if code else CRS.from_user_input(spec)
    except CRSError as e:
        raise GeoidError(f"{option} {spec!r}: {e}; allowed: ellipsoidal, {', '.join(GEOID_MODELS)} or "
                         "EPSG:XXXX of a vertical CRS") from None
    if not crs.is_vertical or crs.is_compound:
        raise GeoidError(f"{option} {spec!r} is a {crs.type_name}, not a vertical CRS; allowed: ellipsoidal, "
                         f"{', '.join(GEOID_MODELS)} or EPSG:XXXX of a vertical CRS")
    return crs


def best_transformer(src, dst, what: str):
    """The most accurate PROJ transformation ``src`` -> ``dst`` (x = lon/easting first); raises
    :class:`GeoidError` when it needs a grid that is not installed."""
    import warnings

    from pyproj.transformer import TransformerGroup

    folders = grid_search_path()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # pyproj's "best transformation is not available"
        group = TransformerGroup(src, dst, always_xy=True)
    if not group.best_available or not group.transformers:
        grids = {g.short_name: g.url for op in group.unavailable_operations for g in op.grids if not g.available}
        named = [f"{name} ({url})" if url else name for name, url in sorted(grids.items(), key=lambda kv: not kv[1])]
        raise GeoidError(f"{what}: needs PROJ grid {' or '.join(named) or '(none named)'}, not found in "
                         f"{', '.join(folders)}; put it in one of these folders (`projsync --file <grid>` "
                         "downloads it; Debian's proj-data ships EGM96 but not EGM2008) or name its folder "
                         "in PROJ_DATA")
    return group.transformers[0]


@lru_cache(maxsize=8)
def _geoid_transformer(epsg: int):
    return best_transformer("EPSG:4979", f"EPSG:4326+{epsg}", f"geoid EPSG:{epsg}")


def undulation(lat, lon, model: str) -> np.ndarray:
    """Geoid height N (m) above the WGS84 ellipsoid at ``lat``, ``lon`` (rad): h = H + N."""
    lat = np.asarray(lat, np.float64)
    lon = np.asarray(lon, np.float64)
    if model == RTKLIB_INTERNAL:
        return _rtklib_internal(lat, lon)
    crs = vertical_crs(model, option="geoid")
    epsg = crs.to_epsg()
    if epsg is None:
        raise GeoidError(f"geoid {model!r}: needs an EPSG-registered vertical CRS")
    _, _, H = _geoid_transformer(epsg).transform(np.degrees(lon), np.degrees(lat), np.zeros_like(lat))
    return -np.asarray(H, np.float64)


def _rtklib_internal(lat, lon) -> np.ndarray:
    """RTKLIB's embedded model: EGM96 at whole degrees, bilinear in between."""
    lat_deg, lon_deg = np.degrees(lat), np.degrees(lon) % 360.0
    la0 = np.clip(np.floor(lat_deg), -90.0, 89.0)
    lo0 = np.floor(lon_deg)
    a, b = lat_deg - la0, lon_deg - lo0
    nodes = [undulation(np.radians(la0 + i), np.radians(lo0 + j), "EGM96") for i in (0, 1) for j in (0, 1)]
    return (1 - a) * (1 - b) * nodes[0] + (1 - a) * b * nodes[1] + a * (1 - b) * nodes[2] + a * b * nodes[3]


def geoid_to_ellipsoidal(lat, lon, H, model: str) -> np.ndarray:
    """Height above the geoid ``model`` (m) -> WGS84 ellipsoidal height (m)."""
    return np.asarray(H, np.float64) + undulation(lat, lon, model)

"""``aeromap evaluate cloud``: how far a cloud's points lie from the true scene, and truth-free metrics.

Reads the LAS/LAZ in chunks; points are brought back to the flight's NED frame (the CRS in
the file's header, the origin from the cloud's JSON summary or ``--flight``) to be compared
with the scene (simulated flights: ``truth/scene.json``). The truth-free metrics (plane
thickness, strip offsets, :mod:`aeromap.cloud.accuracy`) work in the file's own coordinates.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from aeromap import frames
from aeromap.cloud.accuracy import plane_thickness, strip_offsets
from aeromap.errors import ConfigError, LasError
from aeromap.pipeline.flight import Flight
from aeromap.sim.scene import SURFACES, Scene, distance_to_scene


def _summary(d):
    a = np.abs(d)
    return {"rmse": float(np.sqrt(np.mean(a ** 2))), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def read_cloud(path: Path) -> tuple[np.ndarray, np.ndarray, object]:
    """(xyz (n, 3) in the file's coordinates, point source ids, CRS or None)."""
    import laspy

    if not path.is_file():
        raise ConfigError(f"{path}: no such cloud")
    xyz, ids = [], []
    try:
        with laspy.open(path) as f:
            crs = f.header.parse_crs()
            for chunk in f.chunk_iterator(2_000_000):
                xyz.append(np.stack([np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z)], 1))
                ids.append(np.asarray(chunk.point_source_id))
    except Exception as e:  # noqa: BLE001 (laspy and its LAZ backends raise many kinds for a damaged file)
        raise LasError("a LAS/LAZ point cloud", found=f"{e.__class__.__name__}: {e}", path=str(path)) from None
    if not xyz:
        raise LasError("a LAS/LAZ point cloud with points", found="no points", path=str(path))
    return np.concatenate(xyz), np.concatenate(ids), crs


def load_scene(path) -> Scene:
    """A scene JSON file (``--scene``); errors name the file."""
    path = Path(path)
    try:
        return Scene.from_json(path.read_bytes().decode("utf-8", "replace"))
    except ConfigError as e:
        raise ConfigError(f"--scene {path}: {e}") from None


def to_ned(xyz: np.ndarray, crs, origin) -> np.ndarray:
    """File coordinates -> NED at ``origin``; a local (engineering) frame is taken as that NED."""
    if crs is None or crs.is_engineering:
        return xyz
    from aeromap.geoid import best_transformer

    back = best_transformer(crs.to_3d(), "EPSG:4979", f"the cloud's CRS {crs.name!r}")
    lon, lat, h = back.transform(xyz[:, 0], xyz[:, 1], xyz[:, 2])
    return frames.geodetic_to_ned(np.radians(lat), np.radians(lon), h, *origin)


def evaluate_cloud(cloud, scene=None, *, flight=None, max_points: int | None = None) -> dict:
    cloud = Path(cloud)
    scene = load_scene(scene) if scene is not None else None
    xyz, ids, crs = read_cloud(cloud)
    summary_path = cloud.with_suffix(cloud.suffix + ".json")
    try:
        meta = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    except ValueError:
        raise ConfigError(f"{summary_path}: not the JSON summary aeromap cloud writes (damaged?)") from None
    out = {"cloud": str(cloud), "points": int(len(xyz)), "trajectory": meta.get("trajectory"),
           "crs": crs.to_string() if crs is not None else "local"}
    if max_points and len(xyz) > max_points:
        pick = np.random.default_rng(0).choice(len(xyz), max_points, replace=False)
        xyz, ids = xyz[np.sort(pick)], ids[np.sort(pick)]
        out["evaluated_points"] = int(max_points)
    out.update(plane_thickness(xyz))
    out.update(strip_offsets(xyz, ids))
    if scene is not None:
        origin = meta.get("origin_lat_lon_rad_h_m")
        if flight is not None or origin is None:
            f = Path(flight or meta.get("flight", ""))
            if not (f / "flight.toml").exists():
                raise ConfigError("the cloud's flight is unknown: give --flight (its origin places the scene)")
            origin = Flight(f).origin()
        ned = to_ned(xyz, crs, origin)
        dist, surface = distance_to_scene(scene, ned)
        s = _summary(dist)
        out.update(dist_rmse_m=s["rmse"], dist_p95_m=s["p95"], dist_max_m=s["max"])
        out["per_surface"] = {SURFACES[int(k)]: {"points": int((surface == k).sum()),
                                                 **{f"{a}_m": b for a, b in _summary(dist[surface == k]).items()}}
                              for k in np.unique(surface)}
    return out

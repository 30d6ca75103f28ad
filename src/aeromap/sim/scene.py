"""A synthetic scene in the local NED frame: sloped ground, box buildings, trees, plates.

Surfaces (ids in :data:`SURFACES`): the ground plane ``d = d0 - slope_n n - slope_e e``;
axis-aligned boxes (walls and roofs); convex polyhedra (``hulls``: houses with gable roofs, as
up to :data:`HULL_PLANES` half-spaces a . p <= c, a the outward unit normal); vertical cylinders
(trees, partly translucent); horizontal rectangular plates on posts (accuracy targets). Stored as
JSON so the cloud evaluation can read it back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from aeromap.errors import ConfigError

SURFACES = {0: "none", 1: "ground", 2: "wall", 3: "roof", 4: "tree", 5: "plate"}
REFLECTIVITY = {1: 30, 2: 60, 3: 45, 4: 20, 5: 120}
HULL_PLANES = 7
_UNUSED = (0.0, 0.0, 0.0, 1.0)  # 0 . p <= 1: always inside


@dataclass
class Scene:
    ground: tuple = (0.0, 0.02, 0.01)  # (d0 m, slope along north, slope along east): height rises with both
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))  # n0 n1 e0 e1 d_top d_bottom
    trees: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))  # n e radius d_top d_bottom opacity
    plates: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # n0 n1 e0 e1 d
    hulls: np.ndarray = field(default_factory=lambda: np.zeros((0, HULL_PLANES, 4)))  # per plane a_n a_e a_d c

    def ground_d(self, n, e):
        d0, sn, se = self.ground
        return d0 - sn * np.asarray(n) - se * np.asarray(e)

    def to_json(self) -> str:
        return json.dumps({"frame": "NED (m) at the flight origin", "surfaces": SURFACES,
                           "ground": {"d0": self.ground[0], "slope_n": self.ground[1], "slope_e": self.ground[2]},
                           "boxes": self.boxes.tolist(), "trees": self.trees.tolist(), "plates": self.plates.tolist(),
                           "hulls": self.hulls.tolist(),
                           "columns": {"boxes": "n0 n1 e0 e1 d_top d_bottom", "trees": "n e radius d_top d_bottom opacity",
                                       "plates": "n0 n1 e0 e1 d",
                                       "hulls": "half-spaces a_n a_e a_d c: a . p <= c inside"}}, indent=1)

    @classmethod
    def from_json(cls, text: str) -> "Scene":
        """The scene of :meth:`to_json`; a ConfigError says what is missing or malformed."""
        try:
            d = json.loads(text)
        except ValueError as e:
            raise ConfigError(f"not JSON ({e}); expected a scene written by aeromap simulate") from None
        try:
            g = d["ground"]
            scene = cls((float(g["d0"]), float(g["slope_n"]), float(g["slope_e"])),
                        np.asarray(d["boxes"], np.float64).reshape(-1, 6),
                        np.asarray(d["trees"], np.float64).reshape(-1, 6),
                        np.asarray(d["plates"], np.float64).reshape(-1, 5),
                        np.asarray(d.get("hulls", []), np.float64).reshape(-1, HULL_PLANES, 4))
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"not a scene (needs ground {{d0, slope_n, slope_e}}, boxes, trees, plates, optional "
                              f"hulls; {e.__class__.__name__}: {e})") from None
        if not all(np.isfinite(a).all() for a in scene.packed()):
            raise ConfigError("not a scene: its numbers must be finite")
        return scene

    def packed(self):
        return (np.asarray(self.ground, np.float64), np.ascontiguousarray(self.boxes, np.float64),
                np.ascontiguousarray(self.trees, np.float64), np.ascontiguousarray(self.plates, np.float64),
                np.ascontiguousarray(self.hulls, np.float64))


def survey_scene(seed: int = 0, half_n: float = 70.0, half_e: float = 60.0) -> Scene:
    """Buildings, trees and plates scattered over the survey area (seeded)."""
    rng = np.random.default_rng(seed)
    scene = Scene()
    boxes = []
    for cn, ce in ((-25.0, -20.0), (20.0, 15.0), (-5.0, 30.0), (30.0, -30.0)):
        ln, le, hgt = rng.uniform(8, 16), rng.uniform(6, 12), rng.uniform(4, 12)
        base = float(scene.ground_d(cn, ce))
        boxes.append((cn - ln / 2, cn + ln / 2, ce - le / 2, ce + le / 2, base - hgt, base + 3.0))
    trees = []
    while len(trees) < 25:
        n, e = rng.uniform(-half_n, half_n), rng.uniform(-half_e, half_e)
        if any(b[0] - 3 < n < b[1] + 3 and b[2] - 3 < e < b[3] + 3 for b in boxes):
            continue
        base = float(scene.ground_d(n, e))
        trees.append((n, e, rng.uniform(1.0, 2.5), base - rng.uniform(5, 12), base + 1.0, 0.5))
    plates = []
    for n, e in ((0.0, 0.0), (10.0, -10.0), (-15.0, 5.0)):
        d = float(scene.ground_d(n, e)) - 1.0
        plates.append((n - 1.0, n + 1.0, e - 1.0, e + 1.0, d))
    scene.boxes, scene.trees, scene.plates = np.asarray(boxes), np.asarray(trees), np.asarray(plates)
    return scene


def gable_house(n0, n1, e0, e1, d_bottom, d_eave, d_ridge, ridge_along_north: bool) -> np.ndarray:
    """A house with a gable roof as half-spaces (HULL_PLANES, 4): four walls, the floor, two roof
    faces rising from the eaves at ``d_eave`` to the ridge at ``d_ridge`` (NED: d_ridge < d_eave)."""
    rows = [(-1, 0, 0, -n0), (1, 0, 0, n1), (0, -1, 0, -e0), (0, 1, 0, e1), (0, 0, 1, d_bottom)]
    rise = d_eave - d_ridge
    if ridge_along_north:
        half = 0.5 * (e1 - e0)
        faces = [(0.0, -rise, -half, -rise * e0 - half * d_eave), (0.0, rise, -half, rise * e1 - half * d_eave)]
    else:
        half = 0.5 * (n1 - n0)
        faces = [(-rise, 0.0, -half, -rise * n0 - half * d_eave), (rise, 0.0, -half, rise * n1 - half * d_eave)]
    for a_n, a_e, a_d, c in faces:
        norm = np.sqrt(a_n ** 2 + a_e ** 2 + a_d ** 2)
        rows.append((a_n / norm, a_e / norm, a_d / norm, c / norm))
    out = np.array(rows + [_UNUSED] * (HULL_PLANES - len(rows)), np.float64)
    return out


def calibration_scene(seed: int = 0, half_n: float = 60.0, half_e: float = 60.0, spacing: float = 24.0) -> Scene:
    """A calibration site: the survey scene's buildings, trees and plates, plus a grid of gable-roofed
    houses with ridges along north and along east (roof faces tilted four ways: what makes a
    boresight's along-track effects visible from every line), seeded sizes."""
    rng = np.random.default_rng(seed + 1000)
    scene = survey_scene(seed, half_n, half_e)
    taken = [(b[0], b[1], b[2], b[3]) for b in scene.boxes]
    hulls = []
    for cn in np.arange(-half_n + 15, half_n - 10, spacing):
        for ce in np.arange(-half_e + 15, half_e - 10, spacing):
            n, e = cn + rng.uniform(-3, 3), ce + rng.uniform(-3, 3)
            ln, le = rng.uniform(8, 13), rng.uniform(7, 11)
            if any(a - 3 < n + ln / 2 and n - ln / 2 < b + 3 and c - 3 < e + le / 2 and e - le / 2 < d + 3
                   for a, b, c, d in taken):
                continue
            base = float(scene.ground_d(n, e))
            eave = base - rng.uniform(3.5, 7.0)
            along_n = bool(rng.random() < 0.5)
            span = le if along_n else ln
            ridge = eave - 0.5 * span * np.tan(np.radians(rng.uniform(25, 45)))
            hulls.append(gable_house(n - ln / 2, n + ln / 2, e - le / 2, e + le / 2, base + 3.0, eave, ridge, along_n))
            taken.append((n - ln / 2, n + ln / 2, e - le / 2, e + le / 2))
    scene.hulls = np.asarray(hulls).reshape(-1, HULL_PLANES, 4)
    keep = [not any(a - 2 < t[0] < b + 2 and c - 2 < t[1] < d + 2 for a, b, c, d in taken[len(scene.boxes):])
            for t in scene.trees]
    scene.trees = scene.trees[np.asarray(keep, bool)] if len(scene.trees) else scene.trees
    return scene


SCENES = {"survey": survey_scene, "calibration": calibration_scene}


def distance_to_scene(scene: Scene, points_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) of each point to the nearest scene surface, and that surface's id."""
    p = np.asarray(points_ned, np.float64)
    n, e, d = p[:, 0], p[:, 1], p[:, 2]
    d0, sn, se = scene.ground
    best = np.abs(d + sn * n + se * e - d0) / np.sqrt(1 + sn * sn + se * se)
    surf = np.full(len(p), 1, np.int8)

    def take(dist, sid):
        nonlocal best, surf
        closer = dist < best
        best = np.where(closer, dist, best)
        surf = np.where(closer, sid, surf)

    for n0, n1, e0, e1, dt, db in scene.boxes:
        # distance to the box surface: outside -> to the box; inside -> to the nearest face
        qn = np.maximum(np.maximum(n0 - n, n - n1), 0)
        qe = np.maximum(np.maximum(e0 - e, e - e1), 0)
        qd = np.maximum(np.maximum(dt - d, d - db), 0)
        outside = np.sqrt(qn**2 + qe**2 + qd**2)
        inside = np.minimum.reduce([n - n0, n1 - n, e - e0, e1 - e, d - dt, db - d])
        dist = np.where(outside > 0, outside, np.abs(inside))
        # roof when the nearest face is the top
        to_top = np.abs(d - dt)
        in_footprint = (n >= n0) & (n <= n1) & (e >= e0) & (e <= e1)
        roof = in_footprint & (to_top <= dist + 1e-9)
        take(dist, np.where(roof, 3, 2).astype(np.int8))
    for planes in scene.hulls:
        # signed distance to a convex polyhedron: the largest of the faces' (exact off the edges)
        signed = p @ planes[:, :3].T - planes[:, 3]
        face = np.argmax(signed, axis=1)
        sloped = np.abs(planes[face, 2]) > 0.5
        take(np.abs(signed[np.arange(len(p)), face]), np.where(sloped, 3, 2).astype(np.int8))
    for tn, te, r, dt, db, _ in scene.trees:
        radial = np.hypot(n - tn, e - te) - r
        qd = np.maximum(np.maximum(dt - d, d - db), 0)
        take(np.hypot(np.abs(radial), qd), np.int8(4))
    for n0, n1, e0, e1, dp in scene.plates:
        qn = np.maximum(np.maximum(n0 - n, n - n1), 0)
        qe = np.maximum(np.maximum(e0 - e, e - e1), 0)
        take(np.sqrt(qn**2 + qe**2 + (d - dp) ** 2), np.int8(5))
    return best, surf

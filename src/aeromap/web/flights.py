"""The flights under the served root: discovery, safe paths, stats (cached), products, chart series."""

from __future__ import annotations

import hashlib
import json
import os
import threading
from pathlib import Path

import numpy as np

from aeromap.errors import AeromapError
from aeromap.pipeline.files import atomic_path
from aeromap.web import pipeline_adapter

CACHE_DIR = ".aeromap-web"  # under the root: stats cache and presets
MAX_DEPTH = 3
CHART_POINTS = 3000
REJECTED_FLAGS = ("outlier", "jump")  # epochs the filter's gate refused (trajectory .json "flags")
PRODUCT_SUFFIXES = (".parquet", ".csv", ".laz", ".las", ".json", ".html", ".png", ".pos", ".txt")


class NotFound(AeromapError):
    """A path outside the root, or nothing there (the API answers 404 either way)."""


def resolve_under(root: Path, rel: str) -> Path:
    """``root / rel`` (as the server decoded it, once) if it stays inside ``root`` with symlinks
    resolved, else NotFound."""
    text = rel or ""
    if "\x00" in text or text.startswith(("/", "\\")) or "\\" in text:
        raise NotFound(rel)
    parts = [p for p in text.split("/") if p not in ("", ".")]
    if any(p == ".." for p in parts):
        raise NotFound(rel)
    root = root.resolve()
    path = root.joinpath(*parts).resolve()
    if path != root and root not in path.parents:
        raise NotFound(rel)
    return path


def is_flight(path: Path) -> bool:
    return (path / "raw").is_dir() or (path / "flight.toml").is_file()


def discover(root: Path) -> list[str]:
    """Flight ids (paths relative to the root, '/'-separated) of every flight folder under it."""
    root = root.resolve()
    found = []
    for dirpath, dirnames, _ in os.walk(root):
        here = Path(dirpath)
        depth = len(here.relative_to(root).parts)
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d not in ("raw", "products", "truth"))
        if here != root and is_flight(here):
            found.append(here.relative_to(root).as_posix())
            dirnames[:] = []
        elif depth >= MAX_DEPTH:
            dirnames[:] = []
    return found


class FlightIndex:
    """Flights under ``root`` with their stats, computed once per version of the raw files."""

    def __init__(self, root: Path):
        self.root = Path(root).resolve()
        self.cache = self.root / CACHE_DIR / "stats"
        self._lock = threading.Lock()
        self._pending: set[str] = set()
        self._errors: dict[str, str] = {}

    def flight_path(self, fid: str) -> Path:
        path = resolve_under(self.root, fid)
        if path == self.root or not path.is_dir() or not is_flight(path):
            raise NotFound(fid)
        return path

    # ------------------------------------------------------------------ stats
    def _stamp(self, path: Path) -> str:
        raw = path / "raw"
        files = [(p.name, p.stat()) for p in raw.glob("*") if p.is_file()] if raw.is_dir() else []
        parts = sorted(f"{name}:{st.st_size}:{st.st_mtime_ns}" for name, st in files)
        return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]

    def _cache_file(self, fid: str) -> Path:
        return self.cache / (hashlib.sha256(fid.encode()).hexdigest()[:20] + ".json")

    def cached_stats(self, fid: str) -> dict | None:
        try:
            entry = json.loads(self._cache_file(fid).read_text())
        except (OSError, ValueError):
            return None
        return entry["stats"] if entry.get("stamp") == self._stamp(self.flight_path(fid)) else None

    def stats(self, fid: str) -> dict:
        """``aeromap stats`` of a flight (cached beside the root, keyed by its raw files' sizes and times)."""
        from aeromap.pipeline.stats import flight_stats

        cached = self.cached_stats(fid)
        if cached is not None:
            return cached
        path = self.flight_path(fid)
        stamp = self._stamp(path)
        stats = flight_stats(path)
        stats["flight"] = fid
        self.cache.mkdir(parents=True, exist_ok=True)
        with atomic_path(self._cache_file(fid)) as tmp:
            tmp.write_text(json.dumps({"stamp": stamp, "stats": stats}))
        return stats

    def stats_in_background(self, fids) -> None:
        """Compute the missing stats of ``fids`` in one worker thread (the list never waits)."""
        with self._lock:
            todo = [f for f in fids if f not in self._pending and f not in self._errors]
            self._pending.update(todo)
        if not todo:
            return

        def work():
            for fid in todo:
                try:
                    self.stats(fid)
                except Exception as e:  # noqa: BLE001 (one unreadable flight must not hide the others)
                    self._errors[fid] = str(e)
                finally:
                    with self._lock:
                        self._pending.discard(fid)

        threading.Thread(target=work, name="flight-stats", daemon=True).start()

    # ------------------------------------------------------------------ listing
    def summary(self, fid: str) -> dict:
        path = self.flight_path(fid)
        stats = self.cached_stats(fid)
        meta = _flight_meta(path)
        entry = {"id": fid, "name": path.name, "date": meta.get("date") or _date_from(path), "rig": meta.get("rig"),
                 "simulated": (path / "truth").is_dir(), "stages": pipeline_adapter.stage_states(path),
                 "products": products(self.root, path), "stats_error": self._errors.get(fid)}
        if stats is not None:
            sensors = stats["sensors"]
            entry.update(duration_s=stats["duration_s"], all_valid_pct=100 * stats["all_valid_fraction"],
                         trajectory_valid_pct=100 * stats["trajectory_valid_fraction"],
                         sensor_valid_pct={k: (100 * v["valid"] / v["records"] if v.get("records") else None)
                                           for k, v in sensors.items()},
                         t_start_gps=stats["t_start_gps"])
        else:
            entry["stats_pending"] = fid not in self._errors
        return entry

    def list(self) -> list[dict]:
        entries = [self.summary(f) for f in discover(self.root)]
        self.stats_in_background([e["id"] for e in entries if e.get("stats_pending")])
        return entries


def _flight_meta(path: Path) -> dict:
    toml_path = path / "flight.toml"
    if not toml_path.is_file():
        return {}
    import tomllib

    try:
        data = tomllib.loads(toml_path.read_text())
    except (OSError, ValueError):
        return {}
    flight = data.get("flight", {}) if isinstance(data.get("flight"), dict) else {}
    rig = data.get("rig", {}) if isinstance(data.get("rig"), dict) else {}
    date = flight.get("date") or flight.get("start_utc")
    return {"date": str(date) if date else None, "rig": rig.get("name")}


def _date_from(path: Path) -> str | None:
    """A recording folder is named by its UTC start (``2024-06-01T10-00-00Z``)."""
    name = path.name
    return name[:10] if len(name) >= 10 and name[4] == "-" and name[7] == "-" else None


def products(root: Path, path: Path) -> list[dict]:
    """Files in ``products/`` (not the tile caches): name, size, download URL."""
    out = []
    folder = path / "products"
    if not folder.is_dir():
        return out
    for p in sorted(folder.iterdir()):
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in PRODUCT_SUFFIXES:
            rel = p.relative_to(root.resolve()).as_posix()
            out.append({"name": p.name, "bytes": p.stat().st_size, "url": f"/files/{rel}"})
    return out


def clouds(path: Path) -> list[Path]:
    folder = path / "products"
    return sorted(p for p in folder.glob("*") if p.suffix.lower() in (".laz", ".las")) if folder.is_dir() else []


# ---------------------------------------------------------------------------- chart series

def _every(n: int, limit: int = CHART_POINTS) -> slice:
    return slice(None, None, max(1, int(np.ceil(n / limit))))


def _floats(a) -> list:
    a = np.asarray(a, np.float64)
    return [None if not np.isfinite(v) else round(float(v), 6) for v in a]


def chart_series(path: Path, stats: dict | None) -> dict:
    """Series for the flight page's charts from its trajectory product and stats (decimated)."""
    from aeromap.pipeline.tables import read_table
    from aeromap.pipeline.trajectory import default_path, sidecars

    out = {"trajectory": None, "epochs": None, "validity": None}
    for name in ("ins", "kf18", "kf12"):
        traj_path = default_path(path, name)
        if traj_path.is_file():
            break
    else:
        traj_path = None
    if traj_path is not None:
        t = read_table(traj_path)
        s = _every(len(t["t_gps"]))
        t0 = float(t["t_gps"][0])
        out["t0_gps"] = t0
        out["trajectory"] = {"name": traj_path.name, "t": _floats(t["t_gps"][s] - t0), "n": _floats(t["n"][s]),
                             "e": _floats(t["e"][s]), "h": _floats(t["h"][s]),
                             **{k: _floats(np.degrees(t[k][s])) for k in ("roll", "pitch", "yaw")},
                             **{f"sd_{k}": _floats(t[f"sd_{k}"][s]) for k in ("n", "e", "d") if f"sd_{k}" in t}}
        epochs_path, meta_path = sidecars(traj_path)
        if epochs_path.is_file():
            g = read_table(epochs_path)
            flag = np.asarray(g["flag"])
            names = json.loads(meta_path.read_text()).get("flags", {}) if meta_path.is_file() else {}
            rejected = np.isin(flag, [int(k) for k, v in names.items() if v in REJECTED_FLAGS])
            s = np.union1d(np.arange(len(flag))[_every(len(flag))], np.flatnonzero(rejected))  # every rejection shown
            out["epochs"] = {"t": _floats(g["t_gps"][s] - t0), "nis": _floats(g["nis"][s]),
                             **{k: _floats(g[k][s]) for k in ("innov_n", "innov_e", "innov_d")},
                             "flag": [int(v) for v in flag[s]], "rejected_mask": [bool(v) for v in rejected[s]],
                             "flag_names": names, "rejected": int(rejected.sum()), "epochs": int(len(flag))}
    if stats is not None:
        t0 = out.get("t0_gps", stats.get("t_start_gps") or 0.0)
        out.setdefault("t0_gps", t0)
        rows = {name: s.get("valid_intervals", []) for name, s in stats["sensors"].items()}
        rows["all three"] = stats.get("all_valid_intervals", [])
        out["validity"] = {"rows": {k: [[a - t0, b - t0] for a, b in v] for k, v in rows.items()},
                           "start": (stats.get("t_start_gps") or t0) - t0, "end": (stats.get("t_end_gps") or t0) - t0}
    return out

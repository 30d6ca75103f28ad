"""PNG figures of a trajectory evaluation (like the thesis's figures 6.5-6.12, against truth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aeromap import frames
from aeromap.pipeline.files import atomic_path


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path


def truth_figures(traj: dict, truth: dict, raw: dict | None, out_dir, label: str) -> list[Path]:
    """Position and attitude errors with ±3σ bands; filtered vs measured vs true roll and down."""
    plt = _figure()
    out_dir = Path(out_dir)  # made by the first figure's atomic write (which refuses a file in the way)
    t = traj["t_gps"]
    inside = (t >= truth["t_gps"][0]) & (t <= truth["t_gps"][-1])
    t = t[inside]
    t0 = t[0]
    paths = []
    tru = {k: np.interp(t, truth["t_gps"], np.unwrap(truth[k]) if k in ("roll", "pitch", "yaw") else truth[k])
           for k in ("n", "e", "d", "roll", "pitch", "yaw")}
    position = {k: (traj[k][inside] - tru[k], 3 * traj[f"sd_{k}"][inside]) for k in ("n", "e", "d")}
    attitude = {k: (np.degrees(frames.wrap_angle(traj[k][inside] - tru[k])), 3 * np.degrees(traj[f"sd_{k}"][inside]))
                for k in ("roll", "pitch", "yaw")}
    for kind, errors, unit, colour, raw_key, raw_label in (
            ("position", position, "m", "C0", "gnss", "raw GNSS"), ("attitude", attitude, "deg", "C1", "imu",
                                                                     "raw IMU attitude")):
        fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 7))
        for ax, (k, (e, s)) in zip(axes, errors.items()):
            if raw is not None and f"{raw_key}_t" in raw:
                ax.plot(raw[f"{raw_key}_t"] - t0, raw[f"{raw_key}_{k}"], "." if raw_key == "gnss" else ",", ms=2,
                        color="0.6", label=raw_label)
            ax.fill_between(t - t0, -s, s, color=colour, alpha=0.2, label="±3σ")
            ax.plot(t - t0, e, color=colour, lw=0.8, label=label)
            ax.set_ylabel(f"{k if kind == 'attitude' else k.upper()} error ({unit})")
        axes[0].legend(loc="upper right", fontsize=8)
        axes[-1].set_xlabel("time since start (s)")
        fig.suptitle(f"{kind} error against truth: {label}")
        fig.tight_layout()
        paths.append(_save(fig, out_dir / f"{label}_{kind}_error.png"))
    # thesis 6.9-6.12: filtered / measured / true over a 10-s window
    w = (t - t0 >= 0.5 * (t[-1] - t0) - 5) & (t - t0 <= 0.5 * (t[-1] - t0) + 5)
    fig, axes = plt.subplots(2, 1, figsize=(10, 6))
    for ax, k, unit, scale in ((axes[0], "roll", "deg", np.degrees), (axes[1], "d", "m", lambda v: v)):
        if raw is not None:
            src_t = raw.get("imu_t" if k == "roll" else "gnss_t")
            src_v = raw.get("imu_roll_value" if k == "roll" else "gnss_d_value")
            if src_t is not None and src_v is not None:
                m = (src_t >= t[w][0]) & (src_t <= t[w][-1])
                ax.plot(src_t[m] - t0, scale(src_v[m]), ".", ms=2, color="0.6", label="measured")
        ax.plot(t[w] - t0, scale(tru[k][w]), color="k", lw=1, label="true")
        ax.plot(t[w] - t0, scale(traj[k][inside][w]), color="C2", lw=1, label=label)
        ax.set_ylabel(f"{k} ({unit})")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time since start (s)")
    fig.tight_layout()
    paths.append(_save(fig, out_dir / f"{label}_filtered_measured_true.png"))
    plt.close("all")
    return paths


def outage_figure(series: dict, windows: list, out_path, label: str) -> Path:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(10, 4))
    t0 = series["t"][0] - windows[0]["start_s"] if windows else series["t"][0]
    ax.plot(series["t"] - t0, series["h"], ".", ms=3, label="horizontal error at held-out fixes")
    ax.plot(series["t"] - t0, np.abs(series["v"]), ".", ms=2, alpha=0.6, label="|vertical error|")
    ax.set_xlabel("time since first GNSS epoch (s)")
    ax.set_ylabel("m")
    ax.set_title(f"GNSS outages: {label}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = _save(fig, Path(out_path))
    plt.close("all")
    return path


def topdown_figure(panels: dict, out_path, *, cell: float = 0.5, vmax: float = 0.3) -> Path:
    """Side-by-side top-down rasters (north up) of clouds: per cell the RMS distance of its points
    to the true scene (m). ``panels``: label -> (points NED (n, 3), distances (n,))."""
    plt = _figure()
    allp = np.concatenate([p for p, _ in panels.values()])
    lo, hi = np.percentile(allp[:, :2], 0.5, axis=0), np.percentile(allp[:, :2], 99.5, axis=0)
    shape = np.maximum(((hi - lo) / cell).astype(int) + 1, 1)
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4.6), squeeze=False, layout="constrained")
    for ax, (label, (p, dist)) in zip(axes[0], panels.items()):
        ij = ((p[:, :2] - lo) / cell).astype(int)
        ok = (ij >= 0).all(1) & (ij < shape).all(1)
        flat = ij[ok, 0] * shape[1] + ij[ok, 1]
        count = np.bincount(flat, minlength=shape[0] * shape[1])
        sq = np.bincount(flat, weights=dist[ok] ** 2, minlength=shape[0] * shape[1])
        img = np.sqrt(np.where(count > 0, sq / np.maximum(count, 1), np.nan)).reshape(shape)
        im = ax.imshow(img, origin="lower", extent=(lo[1], hi[1], lo[0], hi[0]), vmin=0, vmax=vmax, cmap="magma")
        rms = float(np.sqrt(np.mean(dist ** 2)))
        ax.set_title(f"{label}: RMS {100 * rms:.1f} cm")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="RMS distance to the true surface (m)")
    path = _save(fig, Path(out_path))
    plt.close("all")
    return path

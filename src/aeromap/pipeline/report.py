"""``aeromap report``: one self-contained HTML page per flight (images embedded, no network).

Sections: a summary, the sensors' statistics and validity timeline (the ``tables`` product),
the track on a map-like plot, altitude and attitude over time, GNSS residuals (innovations)
with their ±3σ bounds and rejected epochs marked, the NIS against its chi-square gate, a
top-down image of the cloud (its preview subsample), the lidar calibration of ``aeromap
calibrate`` when it was run (parameters, strip offsets before/after, its figures), and, for a
simulated flight, the trajectory's and the cloud's errors against the truth.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

from aeromap import __version__
from aeromap.pipeline.cloud import read_preview
from aeromap.pipeline.tables import read_table

FLAG_COLOURS = {0: "#2a9d8f", 1: "#e63946", 2: "#f4a261", 3: "#adb5bd", 4: "#6c757d", 5: "#ced4da", 6: "#8338ec"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    _plt().close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _img(b64: str, alt: str) -> str:
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}"><figcaption>' \
           f'{html.escape(alt)}</figcaption></figure>'


def _table(rows: list, header: list) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.0f}"
    return str(v)


# --- figures -----------------------------------------------------------------------------

def track_figure(traj: dict, origin) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    t0 = traj["t_gps"][0]
    sc = ax.scatter(traj["e"][::10], traj["n"][::10], c=traj["t_gps"][::10] - t0, s=2, cmap="viridis")
    ax.plot(traj["e"][0], traj["n"][0], "o", color="k", ms=6, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, color="0.9")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    lat, lon = np.degrees(origin[0]), np.degrees(origin[1])
    ax.set_title(f"track, north up; origin {lat:.6f}°, {lon:.6f}°")
    fig.colorbar(sc, ax=ax, shrink=0.7, label="time since start (s)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _png(fig)


def altitude_attitude_figure(traj: dict) -> str:
    plt = _plt()
    t = traj["t_gps"] - traj["t_gps"][0]
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(10, 8))
    axes[0].plot(t, traj["h"], lw=0.8, color="C0")
    axes[0].fill_between(t, traj["h"] - 3 * traj["sd_d"], traj["h"] + 3 * traj["sd_d"], color="C0", alpha=0.2)
    axes[0].set_ylabel("h (m)")
    for ax, k, c in zip(axes[1:], ("roll", "pitch", "yaw"), ("C1", "C2", "C3")):
        v = np.degrees(traj[k])
        ax.plot(t, v, lw=0.8, color=c)
        s = 3 * np.degrees(traj[f"sd_{k}"])
        ax.fill_between(t, v - s, v + s, color=c, alpha=0.2)
        ax.set_ylabel(f"{k} (°)")
    axes[-1].set_xlabel("time since start (s)")
    fig.suptitle("ellipsoidal height and attitude, with ±3σ")
    fig.tight_layout()
    return _png(fig)


def filtered_measured_figure(traj: dict, gnss, origin, window_s: float = 20.0) -> str:
    """N, E, D of the filtered body origin (±3σ) and of the GNSS fixes moved to the body origin
    with the filtered attitude, over ``window_s`` seconds in the middle of the flight."""
    from aeromap import frames

    plt = _plt()
    t = traj["t_gps"]
    mid = 0.5 * (t[0] + t[-1])
    w = (t >= mid - window_s / 2) & (t <= mid + window_s / 2)
    g = (gnss.t >= t[w][0]) & (gnss.t <= t[w][-1]) & (gnss.quality > 0)
    ant = frames.geodetic_to_ned(gnss.llh[g, 0], gnss.llh[g, 1], gnss.llh[g, 2], *origin)
    att = {k: np.interp(gnss.t[g], t, np.unwrap(traj[k])) for k in ("roll", "pitch", "yaw")}
    body = ant - frames.euler_to_dcm(att["roll"], att["pitch"], att["yaw"]) @ gnss.lever_body
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 7))
    for i, (ax, k) in enumerate(zip(axes, ("n", "e", "d"))):
        v, s = traj[k][w], 3 * traj[f"sd_{k}"][w]
        ax.fill_between(t[w] - t[0], v - s, v + s, color="C0", alpha=0.25, label="filtered ±3σ")
        ax.plot(t[w] - t[0], v, color="C0", lw=1, label="filtered")
        ax.plot(gnss.t[g] - t[0], body[:, i], ".", ms=3, color="C3", label="GNSS (at the body origin)")
        ax.set_ylabel(f"{k.upper()} (m)")
    axes[0].legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1].set_xlabel("time since start (s)")
    fig.suptitle(f"filtered against measured, {window_s:g} s in the middle of the flight")
    fig.tight_layout()
    return _png(fig)


def residual_figure(epochs: dict, t0: float) -> str:
    plt = _plt()
    t = epochs["t_gps"] - t0
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 7))
    flag = epochs["flag"]
    for ax, k in zip(axes, ("n", "e", "d")):
        s = 3 * epochs[f"sd_{k}"]
        ax.fill_between(t, -s, s, color="0.85", label="±3σ of the measurement", step="mid")
        for code, name in ((0, "accepted"), (6, "accepted (reset)"), (1, "outlier"), (2, "jump")):
            m = flag == code
            if m.any():
                ax.plot(t[m], epochs[f"innov_{k}"][m], ".", ms=2.5, color=FLAG_COLOURS[code], label=name)
        ax.set_ylabel(f"{k.upper()} residual (m)")
    axes[0].legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1].set_xlabel("time since start (s)")
    fig.suptitle("GNSS residuals: measured minus predicted (innovation)")
    fig.tight_layout()
    return _png(fig)


def nis_figure(epochs: dict, t0: float) -> str:
    from scipy import stats as sps

    plt = _plt()
    t = epochs["t_gps"] - t0
    nis = epochs["nis"]
    fig, ax = plt.subplots(figsize=(10, 3.8))
    ok = np.isfinite(nis) & (nis > 0)
    for code, name in ((0, "accepted"), (6, "accepted (reset)"), (1, "outlier"), (2, "jump")):
        m = ok & (epochs["flag"] == code)
        if m.any():
            ax.semilogy(t[m], nis[m], ".", ms=2.5, color=FLAG_COLOURS[code], label=name)
    for p, style in ((0.95, ":"), (0.9995, "--")):
        ax.axhline(sps.chi2.ppf(p, 3), color="k", ls=style, lw=0.8, label=f"χ²(3) {100 * p:g} %")
    ax.axhline(3, color="0.5", lw=0.8, label="dof (expected mean)")
    if ok.any():
        ax.set_ylim(max(1e-3, float(np.percentile(nis[ok], 1)) / 2), None)
    ax.set_xlabel("time since start (s)")
    ax.set_ylabel("NIS")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax.set_title("normalized innovation squared of every GNSS epoch")
    fig.tight_layout()
    return _png(fig)


def validity_figure(stats: dict) -> str:
    plt = _plt()
    t0 = stats.get("t_start_gps") or 0.0
    rows = [(name, s.get("valid_intervals", [])) for name, s in stats["sensors"].items()]
    rows += [("IMU + GNSS", stats.get("trajectory_valid_intervals", [])),
             ("all sensors", stats.get("all_valid_intervals", []))]
    fig, ax = plt.subplots(figsize=(10, 0.45 * len(rows) + 1.2))
    for i, (name, iv) in enumerate(rows):
        bars = [(a - t0, b - a) for a, b in iv]
        ax.broken_barh(bars, (i - 0.35, 0.7), color="#2a9d8f" if i < len(rows) - 2 else "#264653")
    ax.set_yticks(range(len(rows)), [r[0] for r in rows])
    ax.set_xlim(0, max(stats.get("duration_s") or 1.0, 1e-3))
    ax.set_xlabel("time since the first record (s)")
    ax.set_title("valid data over the flight")
    ax.grid(True, axis="x", color="0.9")
    fig.tight_layout()
    return _png(fig)


def cloud_figure(preview: dict, crs: str) -> str:
    plt = _plt()
    xyz = preview["xyz"]
    fig, ax = plt.subplots(figsize=(8, 7))
    order = np.argsort(xyz[:, 2])
    lo, hi = np.percentile(xyz[:, 2], [1, 99])
    sc = ax.scatter(xyz[order, 0], xyz[order, 1], c=xyz[order, 2], s=0.3, cmap="terrain", vmin=lo, vmax=hi,
                    rasterized=True, linewidths=0)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x / easting (m)")
    ax.set_ylabel("y / northing (m)")
    ax.set_title(f"point cloud from above ({len(xyz):,} of its points; {crs})")
    ax.ticklabel_format(useOffset=False, style="plain")
    fig.colorbar(sc, ax=ax, shrink=0.7, label="height (m)")
    fig.tight_layout()
    return _png(fig)


# --- the page ----------------------------------------------------------------------------

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#1d2a33;background:#f5f7f8}
header{background:#264653;color:#fff;padding:18px 32px}header h1{margin:0;font-size:22px}
header p{margin:4px 0 0;opacity:.8;font-size:13px}
main{max-width:1100px;margin:0 auto;padding:12px 24px 40px}
section{background:#fff;border-radius:8px;padding:14px 20px;margin:16px 0;box-shadow:0 1px 3px rgba(0,0,0,.08)}
h2{font-size:17px;margin:4px 0 10px;color:#264653}
table{border-collapse:collapse;font-size:13px;margin:6px 0}
th,td{padding:4px 10px;border-bottom:1px solid #e5e8eb;text-align:right}th{background:#f0f3f5}
td:first-child,th:first-child{text-align:left}
figure{margin:10px 0}img{max-width:100%;height:auto;border:1px solid #eef0f2}
figcaption{font-size:12px;color:#5c6b77}
.cards{display:flex;flex-wrap:wrap;gap:12px}.card{background:#f0f5f5;border-radius:6px;padding:8px 14px}
.card b{display:block;font-size:18px;color:#264653}.card span{font-size:12px;color:#5c6b77}
"""


def _cards(items: list) -> str:
    return '<div class="cards">' + "".join(f'<div class="card"><b>{html.escape(v)}</b><span>{html.escape(k)}'
                                           f'</span></div>' for k, v in items) + "</div>"


def _stats_table(stats: dict) -> str:
    rows = []
    dur = stats.get("duration_s") or 0.0
    for name, s in stats["sensors"].items():
        valid_s = sum(b - a for a, b in s.get("valid_intervals", []))
        rows.append([name, Path(s.get("file", "")).name, s.get("records"), s.get("valid"), s.get("rate_hz"),
                     s.get("gaps"), s.get("errors"), f"{100 * valid_s / dur:.1f} %" if dur else None,
                     "missing" if s.get("missing") else ""])
    return _table(rows, ["sensor", "file", "records", "valid", "rate (Hz)", "gaps", "errors", "valid time", ""])


def _truth_section(flight, traj_path: Path, preview: dict | None) -> tuple[str, dict]:
    from aeromap.pipeline import evaluate
    from aeromap.sim.scene import Scene, distance_to_scene

    r = evaluate.evaluate(traj_path, flight.path / "truth/trajectory.parquet", flight=flight.path)
    rows = [["filtered", r["pos_rmse_3d_m"], r["pos_rmse_h_m"], r["pos_rmse_v_m"], r["roll_rmse_deg"],
             r["pitch_rmse_deg"], r["yaw_rmse_deg"], r.get("nees_mean")]]
    if r.get("raw_gnss_pos_rmse_3d_m") is not None:
        rows.insert(0, ["raw (GNSS, IMU attitude)", r["raw_gnss_pos_rmse_3d_m"], r["raw_gnss_pos_rmse_h_m"],
                        r["raw_gnss_pos_rmse_v_m"], r.get("raw_imu_roll_rmse_deg"), r.get("raw_imu_pitch_rmse_deg"),
                        r.get("raw_imu_yaw_rmse_deg"), None])
    parts = ["<h2>Against the truth (simulated flight)</h2>",
             _table(rows, ["", "3D (m)", "horiz. (m)", "vert. (m)", "roll (°)", "pitch (°)", "yaw (°)", "NEES"])]
    out = {"pos_rmse_3d_m": r["pos_rmse_3d_m"], "nees_mean": r.get("nees_mean")}
    scene_path = flight.path / "truth/scene.json"
    if preview is not None and scene_path.exists():
        dist, _ = distance_to_scene(Scene.from_json(scene_path.read_text()), preview["ned"])
        a = np.abs(dist)
        out["cloud_dist_rmse_m"] = float(np.sqrt(np.mean(a ** 2)))
        parts.append(_table([["cloud (preview points)", len(a), out["cloud_dist_rmse_m"],
                              float(np.percentile(a, 95)), float(a.max())]],
                            ["distance to the true surfaces", "points", "RMS (m)", "p95 (m)", "max (m)"]))
    plt = _plt()
    import tempfile

    from aeromap.pipeline import plots

    with tempfile.TemporaryDirectory() as tmp:
        for p in plots.truth_figures(r["_traj"], r["_truth"], r.get("_raw_series"), tmp, "filtered"):
            parts.append(_img(base64.b64encode(Path(p).read_bytes()).decode(), p.stem.replace("_", " ")))
    plt.close("all")
    return "<section>" + "".join(parts) + "</section>", out


def _calibration_section(flight) -> str:
    """The last ``aeromap calibrate`` of this flight's own rig (its default report folder), or ''
    (also for a report there of a rig written elsewhere: it does not describe the flight's)."""
    from aeromap.pipeline.calibration_report import FIGURES, REPORT_DIR, STAGES

    folder = flight.path / REPORT_DIR
    if not (folder / "report.json").is_file():
        return ""
    try:
        s = json.loads((folder / "report.json").read_text())
        if not _of_flights_rig(flight, s):
            return ""
        rows = [[r["parameter"], r["value"], r["sd"], r["unit"], r["note"]] for r in s["parameters"]]
        offsets = [[label, s["strip_offsets"][key]["rmse_m"]] for key, label in STAGES]
        parts = ["<h2>Lidar calibration</h2>",
                 f"<p>{html.escape(', '.join(s['estimate']))} from {s['planes']['count']} planes along "
                 f"{html.escape(s['trajectory'])} (mounting relative to the rig file).</p>",
                 _table(rows, ["parameter", "value", "sd", "unit", "note"]),
                 _table(offsets, ["strip offsets", "RMS (m)"])]
    except (ValueError, KeyError, TypeError, AttributeError):
        return (f"<section><h2>Lidar calibration</h2><p>{html.escape(str(folder / 'report.json'))} is not the "
                "report aeromap calibrate writes (damaged?): run aeromap calibrate again.</p></section>")
    parts += [_img(base64.b64encode((folder / name).read_bytes()).decode(), name[:-4].replace("_", " "))
              for name in FIGURES if (folder / name).is_file()]
    return "<section>" + "".join(parts) + "</section>"


def _of_flights_rig(flight, s: dict) -> bool:
    """Whether calibration summary ``s`` wrote the flight's own calibrated rig (``rig_of_flight``;
    a report written before that key: its ``rig`` path)."""
    if "rig_of_flight" in s:
        return s["rig_of_flight"] is True
    from aeromap.pipeline.calibrate import is_flights_rig

    return is_flights_rig(flight.path, s["rig"])


def _reference_section(flight, traj_path: Path) -> tuple[str, dict]:
    """Agreement with a reference estimate (e.g. the autopilot's EKF in ``reference/``): no truth."""
    from aeromap.pipeline import evaluate

    ref = flight.path / "reference/autopilot.parquet"
    r = evaluate.evaluate(traj_path, reference=ref, flight=flight.path)
    rows = [[r.get("reference", "reference"), r.get("pos_rmse_h_m"), r.get("pos_rmse_v_m"), r.get("roll_rmse_deg"),
             r.get("pitch_rmse_deg"), r.get("yaw_rmse_deg")]]
    note = r.get("note", "")
    yaw = r.get("yaw_compared_after_gps")
    if yaw is not None:
        note += f"; yaw compared after the reference's last yaw reset ({yaw - traj_start(traj_path):.1f} s in)"
    html_part = ("<section><h2>Against the reference</h2><p>" + html.escape(note) + "</p>"
                 + _table(rows, ["reference", "horiz. RMS (m)", "vert. RMS (m)", "roll RMS (°)", "pitch RMS (°)",
                                 "yaw RMS (°)"]) + "</section>")
    return html_part, {k: r.get(k) for k in ("pos_rmse_h_m", "pos_rmse_v_m", "roll_rmse_deg", "yaw_rmse_deg")}


def traj_start(traj_path: Path) -> float:
    return float(read_table(traj_path)["t_gps"][0])


def write_report(flight, config, made: dict, out: Path) -> dict:
    """Write the report of ``flight`` from the products ``made`` (stage -> :class:`products.Made`)."""
    sections, figures = [], 0
    title = f"aeromap report — {flight.name}"
    cards = []
    stats = None
    if "tables" in made:
        stats = json.loads(Path(made["tables"].files[0]).read_text())
        cards += [("duration", f"{stats['duration_s']:.1f} s"),
                  ("all sensors valid", f"{100 * stats['all_valid_fraction']:.1f} %"),
                  ("IMU + GNSS valid", f"{100 * stats['trajectory_valid_fraction']:.1f} %")]
    traj = epochs = meta = None
    if "trajectory" in made:
        table = made["trajectory"].files[0]
        traj = read_table(table)
        epochs = read_table(Path(table).with_name(Path(table).stem + ".gnss" + Path(table).suffix))
        meta = json.loads(Path(str(table) + ".json").read_text())
        counts = meta["epoch_counts"]
        cards += [("filter", f"{meta['filter']}{' + RTS' if meta['smoothed'] else ''}"),
                  ("GNSS epochs accepted", f"{counts.get('accepted', 0) + counts.get('reset', 0)}"),
                  ("GNSS epochs rejected", f"{counts.get('outlier', 0) + counts.get('jump', 0)}"),
                  ("median horiz. sd", f"{100 * np.median(np.hypot(traj['sd_n'], traj['sd_e'])):.1f} cm")]
    preview = cloud_meta = None
    if "cloud" in made:
        files = {Path(p).name: Path(p) for p in made["cloud"].files}
        cloud_meta = json.loads(next(p for n, p in files.items() if n.endswith(".json")).read_text())
        prev = next((p for n, p in files.items() if n.endswith(".preview.npz")), None)
        if prev is not None:
            preview = read_preview(prev)
        cards += [("points", f"{cloud_meta['points_out']:,}"),
                  ("lidar packets dropped", f"{sum(cloud_meta['packets_dropped'].values()):,}")]
    sections.append(f"<section><h2>Summary</h2>{_cards(cards)}</section>")
    if stats is not None:
        sections.append("<section><h2>Sensors</h2>" + _stats_table(stats)
                        + _img(validity_figure(stats), "valid data of each sensor over the flight") + "</section>")
        figures += 1
    if traj is not None:
        origin = tuple(meta["origin_lat_lon_rad_h_m"])
        t0 = traj["t_gps"][0]
        flags = ", ".join(f"{v} {k}" for k, v in meta["epoch_counts"].items() if v)
        sections.append("<section><h2>Trajectory</h2>"
                        f"<p>{html.escape(meta['filter'])} filter, GNSS from {html.escape(Path(meta['gnss']).name)}; "
                        f"epochs: {html.escape(flags)}.</p>"
                        + _img(track_figure(traj, origin), "track")
                        + _img(altitude_attitude_figure(traj), "altitude and attitude")
                        + _img(filtered_measured_figure(traj, flight.gnss(config.values["trajectory"]["gnss"]),
                                                        origin), "filtered against measured")
                        + _img(residual_figure(epochs, t0), "GNSS residuals with rejected epochs")
                        + _img(nis_figure(epochs, t0), "NIS of the GNSS epochs") + "</section>")
        figures += 5
    if preview is not None and len(preview.get("xyz", ())):
        sections.append("<section><h2>Point cloud</h2>"
                        + _table([[cloud_meta["points_out"], cloud_meta["points_in"], cloud_meta["flight_lines"],
                                   cloud_meta["crs"], Path(cloud_meta["cloud"]).name]],
                                 ["points written", "returns decoded", "flight lines", "CRS", "file"])
                        + _img(cloud_figure(preview, cloud_meta["crs"]), "the cloud from above") + "</section>")
        figures += 1
    calibration = _calibration_section(flight)
    if calibration:
        sections.append(calibration)
        figures += calibration.count("<figure>")
    evaluation = {}
    if traj is not None and flight.simulated:
        html_part, evaluation = _truth_section(flight, Path(made["trajectory"].files[0]), preview)
        sections.append(html_part)
        figures += 3
    elif traj is not None and (flight.path / "reference/autopilot.parquet").is_file():
        html_part, evaluation = _reference_section(flight, Path(made["trajectory"].files[0]))
        sections.append(html_part)
    page = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{CSS}</style></head><body><header><h1>{html.escape(title)}</h1>"
            f"<p>{html.escape(str(flight.path.resolve()))} · aeromap {__version__}</p></header><main>"
            + "".join(sections) + "</main></body></html>")
    Path(out).write_text(page)
    return {"figures": figures, "evaluation": evaluation, "bytes": len(page)}

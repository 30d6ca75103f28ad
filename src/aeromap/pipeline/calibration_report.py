"""The before/after report of ``aeromap calibrate``: ``report.json`` (everything), ``report.md``
(parameter table, strip offsets per plane kind and per line pair, plane thickness, strip
corrections per line) and two figures (strip offsets before/after; per line pair)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from aeromap.cloud.planes import KINDS
from aeromap.pipeline.files import atomic_path

STAGES = (("before", "rig file"), ("after", "calibrated"), ("after_strip_adjust", "calibrated + strip adjustment"))
REPORT_DIR = "products/calibration"  # the default report folder, inside the flight
FIGURES = ("strip_offsets.png", "line_pairs.png")
# what the flight's HTML report shows of the last calibration (relative to the flight folder)
SHOWN_FILES = (f"{REPORT_DIR}/report.json", *(f"{REPORT_DIR}/{name}" for name in FIGURES))


def _cm(v) -> str:
    return "-" if v is None else f"{100 * v:.2f}"


def markdown(s: dict) -> str:
    kinds = ", ".join(f"{s['planes'][k]} {k}" for k in KINDS)
    out = [f"# Lidar calibration of {s['flight']}", "",
           f"Trajectory: {s['trajectory']}. Estimated: {', '.join(s['estimate'])}. "
           f"{s['points']['returns']} returns from {s['points']['packets_decoded']} of {s['points']['packets_valid']} "
           f"valid packets; {s['planes']['count']} planes ({kinds}).", "",
           "## Mounting (relative to the rig file)", "",
           "| parameter | value | sd | sd of the adjustment alone | 1-sigma point shift | note |",
           "|---|---|---|---|---|---|"]
    for row in s["parameters"]:
        value = "not determined" if row["value"] is None else f"{row['value']:+.5f} {row['unit']}"
        sd, sd_adj = ("-" if row[k] is None else f"{row[k]:.5f}" for k in ("sd", "sd_adjustment"))
        out.append(f"| {row['parameter']} | {value} | {sd} | {sd_adj} | {_cm(row['displacement_sd_m'])} cm | "
                   f"{row['note']} |")
    att = s.get("trajectory_attitude_sd_deg")
    if att is not None:
        tau = ", ".join("whole flight" if v is None else f"{v:.3g} s"
                        for v in s.get("trajectory_attitude_correlation_s") or [None] * 3)
        out += ["", "The trajectory's attitude sd at the plane points ({}): roll {:.4f}, pitch {:.4f}, yaw {:.4f} deg. "
                "An attitude error the trajectory keeps over many lines turns the points as a boresight error does: "
                "the angles' sd includes it, correlated between the lines over its correlation time (roll, pitch, "
                "yaw: {}); the sd of the adjustment alone leaves it out, and fully shared by the flight it would be "
                "this sd itself (docs/calibration.md).".format(s.get("trajectory_attitude_sd_source", "its own"),
                                                               *att, tau)]
    for warning in s.get("warnings", []):
        out += ["", f"Warning: {warning}"]
    if s["tradeoffs"]:
        out += ["", "Correlated beyond 0.9: " + "; ".join(f"{t['a']} / {t['b']} ({t['correlation']:+.2f})"
                                                         for t in s["tradeoffs"])]
    out += ["", "## Strip offsets (RMS over plane / line pairs, cm)", "",
            "| | all | " + " | ".join(KINDS) + " | plane thickness |", "|---|---|" + "---|" * len(KINDS) + "---|"]
    thick = {"before": s["plane_thickness_rmse_before_m"], "after": s["plane_thickness_rmse_after_m"],
             "after_strip_adjust": s["plane_thickness_rmse_after_strip_adjust_m"]}
    for key, label in STAGES:
        so = s["strip_offsets"][key]
        out.append(f"| {label} | {_cm(so['rmse_m'])} | " + " | ".join(_cm(so["per_kind"][k]["rmse_m"]) for k in KINDS)
                   + f" | {_cm(thick[key])} |")
    out += ["", "## Per line pair (RMS cm; planes shared)", "", "| lines | planes | " +
            " | ".join(label for _, label in STAGES) + " |", "|---|---|---|---|---|"]
    for pair, row in s["strip_offsets"]["before"]["per_line_pair"].items():
        vals = [s["strip_offsets"][k]["per_line_pair"].get(pair, {}).get("rms_m") for k, _ in STAGES]
        out.append(f"| {pair} | {row['planes']} | " + " | ".join(_cm(v) for v in vals) + " |")
    out += ["", "## Strip adjustment per line (NED, cm)", "", "| line | offset n | e | d | sd n | e | d | "
            "strip offset after | after adjustment |", "|---|---|---|---|---|---|---|---|---|"]
    for row in s["strip_lines"]:
        o, sd = row["offset_ned_m"], row["offset_sd_m"]
        out.append(f"| {row['line']} | " + " | ".join(_cm(v) for v in o) + " | " + " | ".join(_cm(v) for v in sd)
                   + f" | {_cm(row['strip_offset_rms_after_m'])} | {_cm(row['strip_offset_rms_after_strip_adjust_m'])} |")
    return "\n".join(out) + "\n"


def draw_figures(report_dir: Path, s: dict, offsets: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    fig, axes = plt.subplots(1, len(KINDS), figsize=(13, 3.6), sharey=False)
    all_off = np.concatenate([offsets[k]["offset"] for k, _ in STAGES]) if offsets else np.zeros(0)
    lim = float(np.percentile(np.abs(all_off), 99)) if len(all_off) else 0.1
    bins = np.linspace(-lim, lim, 61) * 100
    for i, (ax, kind) in enumerate(zip(axes, KINDS)):
        for key, label in STAGES:
            v = offsets[key]["offset"][offsets[key]["kind"] == i] * 100
            if len(v):
                ax.hist(v, bins=bins, histtype="step", label=f"{label} (RMS {np.sqrt(np.mean(v ** 2)):.1f} cm)")
        ax.set_title(f"{kind} planes")
        ax.set_xlabel("offset between lines along the normal (cm)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, f"no {kind} plane seen by two lines", ha="center", va="center", transform=ax.transAxes)
    written.append(_save(fig, report_dir / FIGURES[0]))
    pairs = list(s["strip_offsets"]["before"]["per_line_pair"])
    if pairs:
        fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(pairs)), 3.6))
        xs = np.arange(len(pairs))
        for j, (key, label) in enumerate(STAGES):
            vals = [(s["strip_offsets"][key]["per_line_pair"].get(p, {}).get("rms_m") or 0) * 100 for p in pairs]
            ax.bar(xs + (j - 1) * 0.27, vals, 0.27, label=label)
        ax.set_xticks(xs, pairs, rotation=90, fontsize=7)
        ax.set_ylabel("strip offset RMS (cm)")
        ax.set_xlabel("flight line pair")
        ax.legend(fontsize=8)
        written.append(_save(fig, report_dir / FIGURES[1]))
    return written


def _save(fig, path: Path) -> str:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return str(path)


def write_report(report_dir: Path, summary: dict, offsets: dict, *, figures: bool = True) -> None:
    """Write report.json, report.md and (``figures``) the PNGs into ``report_dir``."""
    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    summary["figures"] = draw_figures(report_dir, summary, offsets) if figures else []
    with atomic_path(report_dir / "report.md") as tmp:
        tmp.write_text(markdown(summary))
    with atomic_path(report_dir / "report.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1))

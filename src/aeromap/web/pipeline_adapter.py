"""The one place where the web app meets the desktop pipeline (issue 11): processing, the
processing configuration and the state of a flight's products.

When ``aeromap.pipeline.process`` / ``aeromap.pipeline.config`` exist they are used as they
are. Until then processing falls back to the verbs that exist (``aeromap trajectory`` then
``aeromap cloud``, with their defaults) and the configuration is reported as unavailable;
nothing here re-implements a stage.
"""

from __future__ import annotations

import importlib
import json
import tomllib
from pathlib import Path

from aeromap.errors import AeromapError, ConfigError

STAGES = ("tables", "trajectory", "cloud", "report")


def _module(name: str):
    try:
        return importlib.import_module(f"aeromap.pipeline.{name}")
    except ImportError:
        return None


def capabilities() -> dict:
    """Which parts of the pipeline this installation has."""
    process = _module("process")
    return {"process": process is not None and hasattr(process, "process_flight"),
            "config": _module("config") is not None, "stages": list(STAGES)}


# ---------------------------------------------------------------------------- processing

def process(flight: Path, *, from_stage: str | None = None, on_progress=None) -> dict:
    """Process a flight (reprocess from ``from_stage`` and the stages after it); ``on_progress
    (stage, fraction, message)``. Returns the pipeline's summary."""
    if from_stage is not None and from_stage not in STAGES:
        raise ConfigError(f"from_stage {from_stage!r}: one of {', '.join(STAGES)}")
    mod = _module("process")
    if mod is not None and hasattr(mod, "process_flight"):
        return _process_with_pipeline(mod, flight, from_stage, on_progress)
    return _process_with_verbs(flight, from_stage, on_progress)


def _process_with_pipeline(mod, flight: Path, from_stage, on_progress) -> dict:
    if from_stage is None:
        return mod.process_flight(flight, on_progress=on_progress)
    return mod.process_flight(flight, force=from_stage, on_progress=on_progress)


def _process_with_verbs(flight: Path, from_stage, on_progress) -> dict:
    """Interim: ``trajectory`` (ins + RTS) then ``cloud`` along it, as the CLI verbs do."""
    from aeromap.pipeline import trajectory as trajectories
    from aeromap.pipeline.cloud import build_cloud

    report = on_progress or (lambda *a: None)
    force = from_stage in (None, "tables", "trajectory") if from_stage else False
    traj_path = trajectories.default_path(flight, "ins")
    summary = {"flight": str(flight), "products": {}}
    if force or not traj_path.exists():
        report("trajectory", 0.0, "fusing IMU and GNSS (ins + RTS smoother)")
        trajectories.write(trajectories.compute(flight, filter="ins"), traj_path)
    report("trajectory", 1.0, f"trajectory: {traj_path.name}")
    summary["products"]["trajectory"] = str(traj_path)
    cloud_path = flight / "products" / "cloud_ins.laz"
    if force or from_stage == "cloud" or not cloud_path.exists():
        size = capture_bytes(flight)
        report("cloud", 0.0, "georeferencing the lidar returns")
        build_cloud(flight, cloud_path, trajectory="ins", progress=lambda at: report(
            "cloud", min(1.0, at / size), f"{at / 1e6:.0f} of {size / 1e6:.0f} MB of lidar capture"))
    report("cloud", 1.0, f"cloud: {cloud_path.name}")
    summary["products"]["cloud"] = str(cloud_path)
    return summary


def capture_bytes(flight: Path) -> int:
    """Size of the flight's lidar capture (``build_cloud`` reports progress as a byte position in it)."""
    pcap_path = flight / "raw" / "lidar.pcap"
    return max(1, pcap_path.stat().st_size) if pcap_path.exists() else 1


# ---------------------------------------------------------------------------- products

def stage_states(flight: Path) -> dict:
    """``{stage: "done" | "missing"}`` from ``products/manifest.json`` when the pipeline writes
    one, else from the files the verbs write."""
    products = flight / "products"
    manifest = products / "manifest.json"
    if manifest.is_file():
        try:
            entries = json.loads(manifest.read_text()).get("products", {})
        except (OSError, ValueError):
            entries = {}
        names = " ".join(entries)
        return {s: "done" if any(n == s or n.startswith(s) for n in entries) or s in names else "missing"
                for s in STAGES}
    found = {"tables": any(products.glob("tables*")), "trajectory": any(products.glob("trajectory_*.parquet")),
             "cloud": any(products.glob("*.laz")) or any(products.glob("*.las")),
             "report": (products / "report.html").is_file()}
    return {s: "done" if found[s] else "missing" for s in STAGES}


# ---------------------------------------------------------------------------- configuration

def _config():
    mod = _module("config")
    if mod is None:
        raise AeromapError("the processing configuration arrives with `aeromap process` (issue 11); "
                           "this installation has none yet")
    return mod


def config_view(flight: Path, preset: Path | None = None) -> dict:
    """The effective configuration of a flight (or, with ``preset``, the defaults under that
    preset) as form fields: per section and key, the value, where it came from, its help and
    what is allowed."""
    mod = _config()
    cfg = mod.load_config(None, config_file=preset) if preset is not None else mod.load_config(flight)
    sources = {f"{s}.{k}": str(v) for (s, k), v in cfg.sources.items()}
    schema = getattr(mod, "SCHEMA", {})
    sections = {}
    for section, values in cfg.to_dict().items():
        fields = []
        for key, value in values.items():
            spec = schema.get(section, {}).get(key)
            fields.append({"key": key, "value": value, "source": sources.get(f"{section}.{key}", "default"),
                           "help": getattr(spec, "help", ""), "allowed": spec.allowed() if spec else "",
                           "choices": _choices(spec)})
        sections[section] = fields
    return {"sections": sections, "file": str(flight / getattr(mod, "FLIGHT_CONFIG_NAME", "aeromap.toml"))}


def _choices(spec) -> list | None:
    """The allowed values of a key checked by ``one_of`` (read back from its check's message)."""
    if spec is None or spec.check is None or spec.types != (str,):
        return None
    try:
        message = spec.check(object()) or ""
    except Exception:  # noqa: BLE001 (a check that is not a one_of may reject a non-string any way)
        return None
    if message.startswith("one of "):
        return [c.strip() for c in message[len("one of "):].split(",")]
    return None


def validate_config(values: dict) -> tuple[dict | None, dict]:
    """Check an edited ``{section: {key: value}}``: (checked values, {} ) or (None, {"section.key":
    message}) — one error per field, by checking each key alone, so every bad field is named."""
    mod = _config()
    if not isinstance(values, dict):
        return None, {"": "expected {section: {key: value}}"}
    errors, checked = {}, {}
    for section, keys in values.items():
        if not isinstance(keys, dict):
            errors[section] = f"[{section}] must be a table"
            continue
        for key, value in keys.items():
            try:
                checked.setdefault(section, {}).update(mod.validate({section: {key: value}}, "web form")[section])
            except ConfigError as e:
                errors[f"{section}.{key}"] = str(e).removeprefix("web form: ")
    return (None, errors) if errors else (checked, {})


def save_flight_config(flight: Path, values: dict) -> dict:
    """Validate and write the flight's own configuration file (only the keys that differ from
    the defaults); returns the errors by field (empty when saved)."""
    import tomli_w

    mod = _config()
    checked, errors = validate_config(values)
    if errors:
        return errors
    defaults = mod.defaults() if hasattr(mod, "defaults") else {}
    changed = {s: {k: v for k, v in keys.items() if defaults.get(s, {}).get(k, object()) != v}
               for s, keys in checked.items()}
    changed = {s: keys for s, keys in changed.items() if keys}
    from aeromap.pipeline.files import atomic_path

    with atomic_path(flight / getattr(mod, "FLIGHT_CONFIG_NAME", "aeromap.toml")) as tmp:
        tmp.write_text(tomli_w.dumps(changed))
    return {}


def read_preset(path: Path) -> dict:
    """The values of a preset file, checked."""
    mod = _config()
    if hasattr(mod, "read_layer"):
        return mod.read_layer(path)
    return mod.validate(tomllib.loads(Path(path).read_text()), str(path))

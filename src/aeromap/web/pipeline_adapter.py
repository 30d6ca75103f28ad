"""The one place where the web app meets the desktop pipeline (issue 11): processing, the
processing configuration and the state of a flight's products.

Processing is ``aeromap.pipeline.process.process_flight`` (its per-flight lock, manifest and
progress callback as they are); the configuration is ``aeromap.pipeline.config`` (its schema
gives the form's fields, help and allowed values; its validation checks every edit).
"""

from __future__ import annotations

import json
from pathlib import Path

from aeromap.errors import AeromapError, ConfigError
from aeromap.pipeline import config as configuration
from aeromap.pipeline.files import atomic_path
from aeromap.pipeline import process as processing
from aeromap.pipeline.flight import Flight
from aeromap.pipeline.manifest import processing_lock
from aeromap.pipeline.process import OVERALL, STAGES, process_flight


def capabilities() -> dict:
    return {"process": True, "config": True, "stages": list(STAGES)}


# ---------------------------------------------------------------------------- processing

def process(flight: Path, progress, *, from_stage: str | None = None) -> dict:
    """Process a flight: what is out of date, or (``from_stage``) that stage and the ones after
    it again. ``progress(stage, fraction, message)`` per stage, ``progress.overall(fraction)``
    for the run (a :class:`~aeromap.web.jobs.Progress`). Returns the pipeline's summary."""
    if from_stage is not None and from_stage not in STAGES:
        raise ConfigError(f"from_stage {from_stage!r}: one of {', '.join(STAGES)}")

    def relay(stage, fraction, message):
        if stage == OVERALL:
            progress.overall(fraction)
        else:
            progress(stage, fraction, message)

    return process_flight(flight, force=from_stage or False, on_progress=relay)


def cloud_config(flight: Path, trajectory: str):
    """The flight's configuration with its cloud along ``trajectory`` (``raw``: GNSS + the IMU's
    attitude; ``truth`` for simulated flights...); ConfigError names a trajectory it does not know."""
    return configuration.load_config(flight, overrides={"cloud": {"trajectory": trajectory}})


def comparison_cloud(flight: Path, config, on_progress=None) -> dict:
    """The pipeline's ``cloud_<trajectory>`` product of ``config`` (:func:`cloud_config`), under
    the flight's processing lock."""
    f = Flight(flight)
    with processing_lock(f.products):
        made = processing.cloud(f, config, progress=on_progress)
    return {"product": made.product, "reused": made.reused, "seconds": made.seconds, **made.summary}


# ---------------------------------------------------------------------------- products

def stage_states(flight: Path) -> dict:
    """``{stage: "done" | "stale" | "missing"}`` from the products' keys (``stale``: made under
    other inputs, configuration or code: processing would remake it); when the flight's inputs
    cannot even be read, from what ``products/manifest.json`` records."""
    try:
        states = processing.status(flight, remember_hashes=True)
        return {s: {"current": "done"}.get(states[s]["state"], states[s]["state"]) if s in states else "missing"
                for s in STAGES}
    except (AeromapError, OSError, ValueError):
        pass
    manifest = flight / "products" / "manifest.json"
    try:
        entries = json.loads(manifest.read_text()).get("products", {}) if manifest.is_file() else {}
    except (OSError, ValueError):
        entries = {}
    made = {e.get("stage", name.split("_")[0]) for name, e in entries.items() if isinstance(e, dict)}
    return {s: "done" if s in made else "missing" for s in STAGES}


# ---------------------------------------------------------------------------- configuration

def config_view(flight: Path, preset: Path | None = None) -> dict:
    """The effective configuration of a flight (or, with ``preset``, the defaults under that
    preset) as form fields: per section and key, the value, where it came from, its help and
    what is allowed."""
    cfg = configuration.load_config(None, preset) if preset is not None else configuration.load_config(flight)
    sources = {f"{s}.{k}": str(v) for (s, k), v in cfg.sources.items()}
    sections = {}
    for section, values in cfg.to_dict().items():
        fields = []
        for key, value in values.items():
            spec = configuration.SCHEMA.get(section, {}).get(key)
            fields.append({"key": key, "value": value, "source": sources.get(f"{section}.{key}", "default"),
                           "help": getattr(spec, "help", ""), "allowed": spec.allowed() if spec else "",
                           "choices": _choices(spec)})
        sections[section] = fields
    return {"sections": sections, "file": str(flight / configuration.FLIGHT_CONFIG_NAME)}


def _choices(spec) -> list | None:
    """The values a select offers: the ``one_of`` choices of a string key, or auto/true/false
    for a key that takes either."""
    if spec is None or spec.check is None:
        return None
    if set(spec.types) == {bool, str}:
        return [v for v in ("auto", True, False) if spec.check(v) is None]
    return getattr(spec.check, "choices", None) if spec.types == (str,) else None


def validate_config(values: dict) -> tuple[dict | None, dict]:
    """Check an edited ``{section: {key: value}}``: (checked values, {} ) or (None, {"section.key":
    message}) — one error per field, by checking each key alone, so every bad field is named."""
    if not isinstance(values, dict):
        return None, {"": "expected {section: {key: value}}"}
    errors, checked = {}, {}
    for section, keys in values.items():
        if not isinstance(keys, dict):
            errors[section] = f"[{section}] must be a table"
            continue
        for key, value in keys.items():
            try:
                checked.setdefault(section, {}).update(
                    configuration.validate({section: {key: value}}, "web form")[section])
            except ConfigError as e:
                errors[f"{section}.{key}"] = str(e).removeprefix("web form: ")
    return (None, errors) if errors else (checked, {})


def save_flight_config(flight: Path, values: dict) -> dict:
    """Validate and write the flight's own configuration file (only the keys that differ from
    the defaults); returns the errors by field (empty when saved)."""
    import tomli_w

    checked, errors = validate_config(values)
    if errors:
        return errors
    defaults = configuration.defaults()
    changed = {s: {k: v for k, v in keys.items() if defaults.get(s, {}).get(k, object()) != v}
               for s, keys in checked.items()}
    changed = {s: keys for s, keys in changed.items() if keys}
    with atomic_path(flight / configuration.FLIGHT_CONFIG_NAME) as tmp:
        tmp.write_text(tomli_w.dumps(changed))
    return {}


def read_preset(path: Path) -> dict:
    """The values of a preset file, checked."""
    return configuration.read_layer(path)

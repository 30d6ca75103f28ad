"""Rig files shipped with aeromap (TOML)."""

from pathlib import Path

RIGS_DIR = Path(__file__).parent


def shipped(name: str) -> Path:
    """Path of a shipped rig file by stem (``brus``, ``drive_0708``)."""
    path = RIGS_DIR / f"{name}.toml"
    if not path.is_file():
        raise FileNotFoundError(f"no shipped rig {name!r}; have: {', '.join(p.stem for p in RIGS_DIR.glob('*.toml'))}")
    return path

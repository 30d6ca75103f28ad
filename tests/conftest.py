import sys
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/ helpers used by short soak tests


@pytest.fixture
def data_dir() -> Path:
    return DATA


def pytest_sessionfinish(session, exitstatus):
    """Rewrite docs/reliability.md when this run recorded all of it (see tests/reliability.py)."""
    import reliability

    reliability.write_if_complete(Path(__file__).resolve().parents[1] / "docs" / "reliability.md", exitstatus)

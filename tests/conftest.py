import sys
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/ helpers used by short soak tests


@pytest.fixture
def data_dir() -> Path:
    return DATA


@pytest.fixture
def rig_file(tmp_path) -> Path:
    """The recorder tests' rig: free loopback UDP ports for the lidar, pty links in ``tmp_path``."""
    from aeromap.rig import Rig, dump_flight_toml
    from bench.soak import _free_udp_ports

    rig = Rig()
    rig.lidar.data_port, rig.lidar.position_port = _free_udp_ports(2)
    rig.imu.port, rig.gnss.port = str(tmp_path / "imu-link"), str(tmp_path / "gnss-link")
    path = tmp_path / "rig.toml"
    path.write_text(dump_flight_toml(rig, {}))
    return path


def pytest_sessionfinish(session, exitstatus):
    """Rewrite docs/reliability.md when this run recorded all of it (see tests/reliability.py)."""
    import reliability

    reliability.write_if_complete(Path(__file__).resolve().parents[1] / "docs" / "reliability.md", exitstatus)

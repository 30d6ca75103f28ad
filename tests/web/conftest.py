"""Shared fixtures of the web tests: a simulated flight under a served root, a real server on loopback."""

import pytest

from aeromap.pipeline.simulate import SimulationSpec, run
from webtools import FLIGHT


@pytest.fixture(scope="session")
def web_root(tmp_path_factory):
    """A folder of flights holding one short simulated survey (4 s, with lidar)."""
    root = tmp_path_factory.mktemp("flights")
    run(SimulationSpec(duration_s=4.0, seed=2), root / "survey" / FLIGHT)
    return root

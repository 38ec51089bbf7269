"""Shared fixtures for the simulator tests: the default box and one simulator per test."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from portcas.box import Box, load_box
from services.simulator.sim import SimConfig, Simulator


@pytest.fixture(scope="session")
def box() -> Box:
    return load_box(None)


@pytest.fixture
def sim(box: Box) -> Iterator[Simulator]:
    s = Simulator(box, SimConfig(scenario="normal", seed=1))
    try:
        yield s
    finally:
        s.close()

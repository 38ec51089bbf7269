"""Fixtures shared by every test area."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from lab.router import router_in_process


@pytest.fixture
def router() -> Iterator[str]:
    """A zenoh router on a free loopback port, in-process, multicast off; yields its endpoint."""
    with router_in_process() as (endpoint, _session):
        yield endpoint

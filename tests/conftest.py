"""Fixtures shared by every test area."""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest

from portcas.session import free_port


@pytest.fixture
def router() -> Iterator[str]:
    """A zenoh router on a free loopback port, in-process, multicast off; yields its endpoint."""
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf):
        yield endpoint

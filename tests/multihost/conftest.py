"""Fixtures for the multi-host tests: PortCAS devices as Linux namespaces (see lab/netlab.py)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from lab.netlab import unavailable_reason
from lab.pipelinelab import PipelineLab, build


def require_lab() -> None:
    """Skip, saying why, where namespaces cannot be made (not root, no iproute2)."""
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)


@pytest.fixture
def need_lab() -> None:
    """Skip the test, with the reason, where the lab cannot run."""
    require_lab()


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PipelineLab]:
    """The five-device pipeline through the laptop's router, phone3 behind the fault relay."""
    require_lab()
    pl = build(Path(tmp_path_factory.mktemp("pipeline-lab")))
    try:
        pl.wait_tracking(timeout_s=60.0)
        yield pl
    finally:
        pl.close()

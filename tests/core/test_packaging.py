"""Packaging: each device installs only what it needs."""

from __future__ import annotations

import sys
from pathlib import Path

import tomllib

from tests.processes import run_text

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def test_segmenter_extra_does_not_pull_pybullet() -> None:
    """A phone's `portcas[segmenter]` brings OpenCV, not pybullet or the simulator's meshing."""
    extras = tomllib.loads(PYPROJECT.read_text())["project"]["optional-dependencies"]
    base = tomllib.loads(PYPROJECT.read_text())["project"]["dependencies"]
    for spec in [*extras["segmenter"], *base]:
        assert not spec.lower().startswith(("pybullet", "tetgen", "trimesh")), spec
    assert any(s.startswith("pybullet") for s in extras["simulator"])


def test_segmenter_node_imports_without_the_simulator() -> None:
    """Starting the segmenter never imports pybullet (the CLI imports lazily)."""
    code = (
        "import sys, services.segmenter.node, services.segmenter.cli, apps.cli;"
        "apps.cli.build_parser('segmenter');"
        "assert 'pybullet' not in sys.modules, 'pybullet imported';"
        "assert 'filterpy' not in sys.modules, 'filterpy imported'"
    )
    r = run_text([sys.executable, "-c", code], timeout=60)
    assert r.returncode == 0, r.stderr

"""The layers point one way: core <- libs <- services <- apps; deploy and lab beside them.

Read from the source with ``ast`` (every ``import``, also those inside functions), so a lazy
import that breaks the layering fails here as surely as a top-level one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# package -> top-level packages it must never import
FORBIDDEN: dict[str, set[str]] = {
    "portcas": {"services", "apps", "lab", "libs", "benchmarks", "deploy"},
    "libs": {"services", "apps", "lab", "benchmarks", "deploy"},
    "services": {"apps", "lab", "benchmarks", "deploy"},
    "deploy": {"services", "apps", "lab", "libs", "benchmarks"},
}


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, dotted module) for every absolute import in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            # `from services import filter` names a service module too
            found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return found


def violations(root: Path = ROOT) -> list[str]:
    out: list[str] = []
    for top, banned in FORBIDDEN.items():
        for path in sorted((root / top).rglob("*.py")):
            rel = path.relative_to(root)
            own_service = rel.parts[1] if top == "services" and len(rel.parts) > 2 else None
            for line, mod in imported_modules(path):
                parts = mod.split(".")
                if parts[0] in banned:
                    out.append(f"{rel}:{line}: {top}/ imports {mod}")
                elif (
                    top == "services"
                    and parts[0] == "services"
                    and len(parts) > 1
                    and own_service is not None
                    and parts[1] != own_service
                ):
                    out.append(f"{rel}:{line}: service {own_service} imports {mod}")
    return out


def test_layers_point_one_way() -> None:
    assert violations() == []


@pytest.mark.parametrize(
    ("top", "text", "expected"),
    [
        ("portcas", "from services.filter.core import TipFilter\n", "imports services.filter.core"),
        ("services/segmenter", "def f():\n    import services.virtualbox.node\n", "segmenter"),
        ("services/segmenter", "from services import recorder\n", "services.recorder"),
    ],
)
def test_the_check_catches_a_wrong_import(
    tmp_path: Path, top: str, text: str, expected: str
) -> None:
    """The rule fires on a planted violation (so an empty list above means something)."""
    fake = tmp_path / top
    fake.mkdir(parents=True)
    (fake / "bad.py").write_text(text)
    found = violations(tmp_path)
    assert any(expected in v for v in found), found

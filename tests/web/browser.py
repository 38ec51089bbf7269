"""The browser tests' Chromium (``lab.browser``), skipping, saying why, where it is missing."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

from lab import browser as _lab
from lab.browser import camera_flags

__all__ = ["browsers", "camera_flags", "chromium", "chromium_path"]


def chromium_path() -> str:
    try:
        return _lab.chromium_path()
    except _lab.BrowserMissingError as exc:
        pytest.skip(str(exc))


@contextmanager
def browsers(*flag_sets: list[str]) -> Iterator[list[Any]]:
    chromium_path()
    try:
        import playwright  # noqa: F401
    except ModuleNotFoundError:
        pytest.skip("the playwright package is not installed (pip install playwright)")
    with _lab.browsers(*flag_sets) as launched:
        yield launched


@contextmanager
def chromium(extra_flags: list[str] | None = None) -> Iterator[Any]:
    """A Playwright ``Browser`` on the system Chromium."""
    with browsers(extra_flags or []) as (browser,):
        yield browser

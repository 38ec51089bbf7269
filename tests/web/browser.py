"""Debian's Chromium, headless, driven by Playwright (never a downloaded browser).

``chromium()`` skips the test, saying why, where the browser or the driver is missing. The flags
are the ones this kind of machine needs as root: no sandbox, no GPU, no background networking
(a closed network refuses those connections), a fresh profile per launch.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = "/usr/bin/chromium"
BASE_FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--ignore-certificate-errors",
    "--autoplay-policy=no-user-gesture-required",
    "--disable-renderer-backgrounding",
    "--disable-background-timer-throttling",
    "--disable-backgrounding-occluded-windows",
]


def chromium_path() -> str:
    path = shutil.which("chromium") or (CHROMIUM if Path(CHROMIUM).exists() else None)
    if path is None:
        pytest.skip(
            "Debian's chromium is not installed (apt-get install -y chromium chromium-driver)"
        )
    return path


def camera_flags(video: Path) -> list[str]:
    return [
        "--use-fake-ui-for-media-stream",
        "--use-fake-device-for-media-stream",
        f"--use-file-for-fake-video-capture={video}",
    ]


@contextmanager
def browsers(*flag_sets: list[str]) -> Iterator[list[Any]]:
    """One Playwright ``Browser`` on the system Chromium per flag set (all in one driver)."""
    path = chromium_path()
    try:
        from playwright.sync_api import sync_playwright
    except ModuleNotFoundError:
        pytest.skip("the playwright package is not installed (pip install playwright)")
    with sync_playwright() as p:
        launched: list[Any] = []
        try:
            for flags in flag_sets or ([],):
                launched.append(
                    p.chromium.launch(
                        executable_path=path, headless=True, args=[*BASE_FLAGS, *flags]
                    )
                )
            yield launched
        finally:
            for b in launched:
                b.close()


@contextmanager
def chromium(extra_flags: list[str] | None = None) -> Iterator[Any]:
    """A Playwright ``Browser`` on the system Chromium."""
    with browsers(extra_flags or []) as (browser,):
        yield browser

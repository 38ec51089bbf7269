"""Debian's Chromium, headless, driven by Playwright (never a downloaded browser).

Used by the web tests and ``portcas bench web``. The flags are the ones this kind of machine needs
as root: no sandbox, no GPU, no background networking (a closed network refuses those
connections), a fresh profile per launch; a fake camera plays a Y4M file
(``services.web.fakecam``) through the real camera API.

No GPU here: ``--disable-gpu`` leaves WebGL2 to SwiftShader (software; ``GlThreshold`` reports it
and the camera page does not use it) and the page is composited in software (showing the video
costs ~4 ms of CPU per 1280x720 frame that a phone's GPU does for nothing). The camera frames
arrive as I420 in shared memory, which the page thresholds as they are (``YuvFrames``): no GPU
is needed for that, here or on a phone.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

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


class BrowserMissingError(RuntimeError):
    """Chromium or Playwright is not installed; the message says how to install it."""


def chromium_path() -> str:
    path = shutil.which("chromium") or (CHROMIUM if Path(CHROMIUM).exists() else None)
    if path is None:
        raise BrowserMissingError(
            "Debian's chromium is not installed (apt-get install -y chromium chromium-driver)"
        )
    return path


def camera_flags(video: Path) -> list[str]:
    """Flags that make ``video`` (Y4M or MJPEG) the browser's camera, permission granted."""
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
        raise BrowserMissingError(
            "the playwright package is not installed (pip install playwright)"
        ) from None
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

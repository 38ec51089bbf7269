"""The colour each tissue shows in the laparoscope image (shared by the headless and GUI tests)."""

from __future__ import annotations

import numpy as np


def assert_tissue_colour(name: str, pixels: np.ndarray) -> None:
    """The median of ``pixels`` (N, 3) RGB is liver-red, gallbladder-olive or fat-yellow."""
    r, g, b = np.median(np.asarray(pixels, dtype=float), axis=0)
    if name == "liver":
        assert r > 45 and r > 1.8 * g and r > 1.8 * b, (name, r, g, b)
    elif name == "gallbladder":
        assert g > r and g > b and g > 30, (name, r, g, b)
    else:
        assert r > b + 50 and g > b + 30 and r > 100, (name, r, g, b)

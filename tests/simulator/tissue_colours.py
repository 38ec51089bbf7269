"""The colour each tissue shows in the laparoscope image (shared by the headless and GUI tests).

What a laparoscopic photograph of the right upper quadrant shows: a dark red-brown liver, a pale
grey-green gallbladder wall (not a saturated green), yellow fat, pink-tan bowel behind them.
"""

from __future__ import annotations

import numpy as np


def _saturation(r: float, g: float, b: float) -> float:
    hi, lo = max(r, g, b), min(r, g, b)
    return (hi - lo) / max(hi, 1e-6)


def assert_tissue_colour(name: str, pixels: np.ndarray) -> None:
    """The median of ``pixels`` (N, 3) RGB is the colour ``name`` shows in a patient."""
    r, g, b = np.median(np.asarray(pixels, dtype=float), axis=0)
    if name == "liver":  # red-brown, and dark: neither pink nor a bright red
        assert r > 45 and r > 1.8 * g and r > 1.8 * b, (name, r, g, b)
        assert r < 190 and g > 0.38 * r, (name, r, g, b)  # brown: some green in the red
    elif name == "gallbladder":  # grey-green / blue-green, pale, not saturated
        assert g > r and g > 40 and b > g - 14, (name, r, g, b)  # blue-green, not leaf-green
        assert _saturation(r, g, b) < 0.18, (name, r, g, b)
    elif name == "wall":  # the bowel and peritoneum behind: pink-tan, red over green over blue
        assert r > g > b and r > 40 and _saturation(r, g, b) < 0.5, (name, r, g, b)
    else:  # fat: yellow
        assert r > b + 50 and g > b + 30 and r > 100, (name, r, g, b)

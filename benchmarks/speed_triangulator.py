"""Triangulator core speed on one thread (default box, 3 cameras, 0.3 px noise).

- ``triangulations_per_s``: one point per call, ``lsq``, as the node calls it per group.
- ``triangulations_per_s_paper``: the same with the paper's pair-mean method.
- ``triangulations_per_s_outlier``: one point with one camera 40 px off (subset search runs).
- ``triangulations_per_s_batch``: points per second in batches of 1000 (``lsq``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

import numpy as np


def _rate(fn: Callable[[], object], seconds: float, per_call: int = 1) -> float:
    fn()  # warm-up
    n = 0
    t0 = time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n * per_call / dt


def run(seconds: float = 2.0) -> dict[str, Any]:
    from portcas.box import load_box
    from portcas.triangulation import triangulate

    cams = load_box().cameras
    rng = np.random.default_rng(0)
    P = rng.uniform([-60, -60, 0], [60, 60, 80], size=(1000, 3))
    uv = np.stack([c.project_box(P) for c in cams]) + rng.normal(0.0, 0.3, (len(cams), len(P), 2))
    one = uv[:, :1].copy()
    outlier = one.copy()
    outlier[1, :, 0] += 40.0
    share = seconds / 4.0
    return {
        "triangulations_per_s": round(_rate(lambda: triangulate(cams, one), share), 1),
        "triangulations_per_s_paper": round(
            _rate(lambda: triangulate(cams, one, method="paper"), share), 1
        ),
        "triangulations_per_s_outlier": round(_rate(lambda: triangulate(cams, outlier), share), 1),
        "triangulations_per_s_batch": round(
            _rate(lambda: triangulate(cams, uv), share, per_call=len(P)), 1
        ),
    }


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))

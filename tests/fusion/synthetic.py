"""Unsynchronised synthetic observations: a moving truth projected at each camera's own instants."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from portcas.box import Box


@dataclass(frozen=True)
class Obs:
    cam: str
    inst: str
    t_ns: int
    uv_px: np.ndarray


def reach_path(t_s: np.ndarray, seed: int = 0, reach_mm: float = 40.0) -> np.ndarray:
    """(N, 3) minimum-jerk reaches of ``reach_mm`` in 0.6 s (peak ~125 mm/s), 0.4 s holds."""
    rng = np.random.default_rng(seed)
    period = 1.0
    n = int(np.ceil(t_s.max() / period)) + 2
    pts = [np.array([0.0, 0.0, 30.0])]
    for _ in range(n):
        d = rng.normal(size=3)
        d[2] *= 0.5
        nxt = pts[-1] + reach_mm * d / np.linalg.norm(d)
        nxt = np.clip(nxt, [-50, -50, 10], [50, 50, 70])
        pts.append(nxt)
    P = np.array(pts)
    k = np.floor(t_s / period).astype(int)
    s = np.clip((t_s - k * period) / 0.6, 0.0, 1.0)
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    return P[k] + (P[k + 1] - P[k]) * mj[:, None]


def observe(
    box: Box,
    duration_s: float = 4.0,
    fps: tuple[float, ...] = (30.0, 29.97, 30.03),
    phase_ms: tuple[float, ...] = (0.0, 11.0, 24.0),
    clock_offset_ms: tuple[float, ...] = (0.0, 0.0, 0.0),
    readout_ms: float = 0.0,
    noise_px: float = 0.2,
    seed: int = 0,
    inst: str = "left",
) -> tuple[list[Obs], Callable[[np.ndarray | int], np.ndarray]]:
    """Observations of ``inst`` by every camera and the truth function ``p(t_ns)``."""
    rng = np.random.default_rng(seed + 100)
    t0 = 10**12

    def truth(t_ns: np.ndarray | int) -> np.ndarray:
        t = (np.atleast_1d(np.asarray(t_ns, dtype=np.float64)) - t0) / 1e9
        return reach_path(t, seed)

    obs: list[Obs] = []
    for c, cam in enumerate(box.cameras):
        n = int(duration_s * fps[c])
        t_mid = t0 + 0.2e9 + phase_ms[c] * 1e6 + np.arange(n) * 1e9 / fps[c]
        for tm in t_mid:
            # Rolling shutter: find the row where the marker is, iterating on its own row time.
            t_row = tm
            for _ in range(3):
                uv = cam.project_box(truth(t_row))[0]
                t_row = tm + (uv[1] / (cam.height_px - 1) - 0.5) * readout_ms * 1e6
            uv = uv + rng.normal(scale=noise_px, size=2)
            stamp = round(tm + clock_offset_ms[c] * 1e6)
            obs.append(Obs(cam.id, inst, stamp, uv))
    return obs, truth

"""How a camera captures: frame timing, its host clock, exposure, rolling shutter, compression.

One ``CaptureSettings`` per camera (the box file's ``[cameras.capture]`` table; see
``portcas.box``). Defaults describe an ideal camera: instantaneous global-shutter exposure, a
perfect clock, no compression, no lighting of its own. Real phones differ in every one of these,
and the virtual box renders each of them (``libs/virtualscene``).

Time conventions (binding for every service):

- A frame's ``t_ns`` is the **mid-exposure time of its middle row**.
- Rolling shutter: ``readout_ms`` runs from the top row to the bottom row, so row ``v`` (pixels,
  0 = top) was exposed at ``portcas.fusion.row_time_ns(t_ns, v, height_px, readout_ms)`` =
  ``t_ns + (v / (height_px - 1) - 0.5) * readout_ms``.
- Free-running capture: frame ``k`` is captured at true time
  ``epoch + phase_ms + k * 1e9 / fps`` ns (``fps`` is the camera's true rate).
- The camera host stamps it in its own clock: ``host_time_ns(t_true_ns)`` =
  ``t_true + clock_offset_ms + clock_drift_ppm * 1e-6 * (t_true - epoch)``;
  ``true_time_ns`` inverts that. ``clock_*`` only describe what the virtual box simulates; a real
  box leaves them 0 and measures its offsets (``portcas status``) or aligns recordings offline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from portcas.bounds import bounded, check_bounds

__all__ = ["CaptureSettings"]

NS_PER_MS = 1_000_000


@dataclass(frozen=True)
class CaptureSettings:
    """Capture behaviour of one camera (units in the names; see the module docstring).

    ``exposure_drift`` / ``white_balance_drift`` are relative amplitudes of the slow changes of
    overall gain and of the red/blue gains (auto-exposure and auto white balance that a phone did
    not lock); ``flashlight`` lights the scene from ``flashlight_offset_mm`` (camera frame) beside
    the lens with ``flashlight_power`` (1 = a phone torch 150 mm away gives full brightness).
    ``jpeg_quality`` 0 means frames are not compressed.
    """

    phase_ms: float = bounded(0.0, ge=-1e4, le=1e4)
    exposure_ms: float = bounded(0.0, ge=0, le=1000)
    readout_ms: float = bounded(0.0, ge=0, le=1000)
    clock_offset_ms: float = bounded(0.0, ge=-1e7, le=1e7)
    clock_drift_ppm: float = bounded(0.0, ge=-1e4, le=1e4)
    jpeg_quality: int = bounded(0, ge=0, le=100)
    exposure_drift: float = bounded(0.0, ge=0, le=0.9)
    white_balance_drift: float = bounded(0.0, ge=0, le=0.9)
    flashlight: bool = False
    flashlight_offset_mm: tuple[float, float, float] = (15.0, 0.0, 0.0)
    flashlight_power: float = bounded(1.0, ge=0, le=100)

    def __post_init__(self) -> None:
        check_bounds(self, "capture.")

    @property
    def ideal(self) -> bool:
        """True when frames are instantaneous, global-shutter and uncompressed."""
        return self == CaptureSettings(
            phase_ms=self.phase_ms,
            clock_offset_ms=self.clock_offset_ms,
            clock_drift_ppm=self.clock_drift_ppm,
        )

    def frame_time_ns(self, k: int | ArrayLike, fps: float, epoch_ns: int = 0) -> NDArray[np.int64]:
        """True capture time(s) of frame(s) ``k`` (middle row, mid-exposure), in ns."""
        # Relative to the epoch in float (ns resolution), then the integer epoch: a Unix epoch
        # in float64 would round to 256 ns.
        if isinstance(k, int):  # one frame (a live phone, per frame): the same sums in floats
            one = round(self.phase_ms * NS_PER_MS + float(k) * (1e9 / fps))
            return np.asarray(one + int(epoch_ns), dtype=np.int64)
        kk = np.asarray(k, dtype=np.float64)
        rel = np.round(self.phase_ms * NS_PER_MS + kk * (1e9 / fps)).astype(np.int64)
        return np.asarray(rel + np.int64(epoch_ns), dtype=np.int64)

    def host_time_ns(self, t_true_ns: int | ArrayLike, epoch_ns: int = 0) -> NDArray[np.int64]:
        """Stamp the camera host gives to true time(s) ``t_true_ns``."""
        if isinstance(t_true_ns, int):  # one stamp: the same sums in floats
            one = round(float(t_true_ns - epoch_ns) * (self.clock_drift_ppm * 1e-6))
            out_one = t_true_ns + round(self.clock_offset_ms * NS_PER_MS) + one
            return np.asarray(out_one, dtype=np.int64)
        t = np.asarray(t_true_ns, dtype=np.int64)
        drift = np.round((t - epoch_ns).astype(np.float64) * (self.clock_drift_ppm * 1e-6))
        out = t + np.int64(round(self.clock_offset_ms * NS_PER_MS)) + drift.astype(np.int64)
        return np.asarray(out, dtype=np.int64)

    def true_time_ns(self, t_host_ns: int | ArrayLike, epoch_ns: int = 0) -> NDArray[np.int64]:
        """Inverse of ``host_time_ns`` (exact to a nanosecond for drifts below 1e4 ppm)."""
        t = np.asarray(t_host_ns, dtype=np.int64) - np.int64(
            round(self.clock_offset_ms * NS_PER_MS)
        )
        rel = (t - epoch_ns).astype(np.float64) / (1.0 + self.clock_drift_ppm * 1e-6)
        return np.asarray(np.round(rel).astype(np.int64) + epoch_ns, dtype=np.int64)

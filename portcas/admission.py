"""Admission of camera observations: each camera held to its declared rate and to sane stamps.

Pure core (the caller passes ``now_ns``). A camera that floods, replays or lies about time must
not cost the others their share nor corrupt the estimate, so before anything is fused:

- ``rate``: a token bucket per camera refilled at ``rate_tolerance`` times the camera's declared
  fps, holding at most ``burst`` frames: the excess is dropped (cheap: checked before decoding);
- ``future``: a capture time more than ``max_future_ms`` ahead of the receiver's shared clock
  (it cannot have been taken yet: the camera's clock is wrong);
- ``too_old``: more than ``max_age_ms`` behind (arrived too late to be fused, or a wrong clock);
- ``duplicate``: the same capture time or sequence number as the camera's previous frame;
- ``out_of_order``: older than the camera's previous frame.

Every rejection is counted per camera and reason (``counts``) for ``portcas status``.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field

from portcas import wire
from portcas.bounds import bounded, check_bounds
from portcas.camera import Camera
from portcas.errors import WireFormatError

__all__ = ["REASONS", "Admission", "AdmissionConfig", "decode_markers"]

REASONS = ("rate", "future", "too_old", "duplicate", "out_of_order")


@dataclass(frozen=True)
class AdmissionConfig:
    rate_tolerance: float = bounded(1.5, ge=1, le=100)
    burst: float = bounded(4.0, ge=1, le=1000)  # frames
    max_future_ms: float = bounded(20.0, gt=0, le=1e4)
    max_age_ms: float = bounded(500.0, gt=0, le=6e4)

    def __post_init__(self) -> None:
        check_bounds(self, "admission config: ")


@dataclass
class _Cam:
    rate_hz: float
    tokens: float
    t_refill_ns: int = 0
    last_t_ns: int | None = None
    last_seq: int | None = None
    counts: dict[str, int] = field(default_factory=dict)


class Admission:
    """Per-camera admission (see the module docstring). ``fps_by_camera``: declared rates.

    Thread-safe: a node checks the rate in its subscriber callback and the stamps in its
    handler thread."""

    def __init__(
        self, fps_by_camera: Mapping[str, float], config: AdmissionConfig | None = None
    ) -> None:
        self.config = config or AdmissionConfig()
        self._cams = {
            cam: _Cam(rate_hz=float(fps) * self.config.rate_tolerance, tokens=self.config.burst)
            for cam, fps in fps_by_camera.items()
        }
        self._lock = threading.Lock()

    @property
    def counts(self) -> dict[str, dict[str, int]]:
        """Rejections so far: camera -> reason -> count (reasons that occurred only)."""
        with self._lock:
            return {cam: dict(c.counts) for cam, c in self._cams.items()}

    def _reject(self, c: _Cam, reason: str) -> str:
        c.counts[reason] = c.counts.get(reason, 0) + 1
        return reason

    def take_token(self, cam: str, now_ns: int) -> bool:
        """Rate check alone (before decoding); False (and counted) when over the rate."""
        with self._lock:
            return self._take_token(cam, now_ns)

    def _take_token(self, cam: str, now_ns: int) -> bool:
        c = self._cams.get(cam)
        if c is None:
            return False
        if c.t_refill_ns:
            c.tokens = min(
                self.config.burst, c.tokens + (now_ns - c.t_refill_ns) * 1e-9 * c.rate_hz
            )
        c.t_refill_ns = now_ns
        if c.tokens < 1.0:
            self._reject(c, "rate")
            return False
        c.tokens -= 1.0
        return True

    def check_time(self, cam: str, t_ns: int, seq: int, now_ns: int) -> str | None:
        """Stamp checks of a decoded frame; the rejection reason, or None when admitted."""
        with self._lock:
            return self._check_time(cam, t_ns, seq, now_ns)

    def _check_time(self, cam: str, t_ns: int, seq: int, now_ns: int) -> str | None:
        c = self._cams.get(cam)
        if c is None:
            return "unknown_camera"
        cfg = self.config
        if t_ns - now_ns > cfg.max_future_ms * 1e6:
            return self._reject(c, "future")
        if now_ns - t_ns > cfg.max_age_ms * 1e6:
            return self._reject(c, "too_old")
        if c.last_t_ns is not None:
            if t_ns == c.last_t_ns or seq == c.last_seq:
                return self._reject(c, "duplicate")
            if t_ns < c.last_t_ns:
                return self._reject(c, "out_of_order")
        c.last_t_ns, c.last_seq = t_ns, seq
        return None

    def admit(self, cam: str, t_ns: int, seq: int, now_ns: int) -> str | None:
        """Rate and stamp checks together (offline use and tests)."""
        if not self.take_token(cam, now_ns):
            return "rate" if cam in self._cams else "unknown_camera"
        return self.check_time(cam, t_ns, seq, now_ns)


def decode_markers(
    key: str, payload: bytes, box_id: str, cameras: Mapping[str, Camera]
) -> tuple[wire.Markers, Camera]:
    """A ``Markers`` sample on ``key`` decoded and held to the box file: a known camera at its
    calibrated resolution, each instrument at most once. Raises ``WireFormatError`` saying why."""
    msg = wire.decode_on_key(key, payload, wire.Markers, box_id)
    cam = cameras.get(msg.cam)
    if cam is None:
        raise WireFormatError(f"unknown camera {msg.cam!r}; the box has {', '.join(cameras)}")
    if (msg.width_px, msg.height_px) != (cam.width_px, cam.height_px):
        raise WireFormatError(
            f"camera {msg.cam!r} sends {msg.width_px}x{msg.height_px} images; the box file "
            f"says {cam.width_px}x{cam.height_px} (recalibrate or fix the segmenter's resolution)"
        )
    names = [d.inst for d in msg.detections]
    if len(set(names)) != len(names):
        raise WireFormatError(f"camera {msg.cam!r} reports an instrument twice: {names}")
    return msg, cam

"""Recording known points live: the trainee holds the tip on each point, we wait until it is steady.

``PointRecorder`` is the pure part: it is fed marker centroids per camera with the local receive
time and says when the marker has been steady (within ``steady_px`` of its median for ``steady_s``)
in at least ``min_cameras`` cameras; after a point is recorded it waits until the marker moves
away (or disappears) before it accepts the next one, so one placement is never recorded twice.

``MarkerListener`` is the zenoh side: ``on_payload(key, payload)`` decodes ``Markers`` messages
of ``portcas/<box>/cam/*/markers`` (bad payloads are counted and dropped) and feeds the recorder
with the chosen instrument's marker. ``collect_points`` prompts on stderr point by point.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, TextIO

import numpy as np

from portcas import wire
from portcas.camera import FloatArray
from portcas.errors import CalibrationError, WireFormatError
from services.calibration.extrinsics import PointObservations

__all__ = ["MarkerListener", "PointRecorder", "collect_points"]

log = logging.getLogger("portcas.calibration")


class PointRecorder:
    """Decides when the marker is held still; thread-safe (zenoh feeds it from its own thread)."""

    def __init__(
        self,
        camera_ids: Sequence[str],
        steady_s: float = 1.0,
        steady_px: float = 1.5,
        min_cameras: int = 2,
        move_px: float = 10.0,
        gone_s: float = 0.5,
    ) -> None:
        if min_cameras < 2:
            raise CalibrationError(f"min_cameras = {min_cameras}; a point needs at least 2 cameras")
        self.camera_ids = tuple(camera_ids)
        self.steady_s = steady_s
        self.steady_px = steady_px
        self.min_cameras = min_cameras
        self.move_px = move_px
        self.gone_s = gone_s
        self._samples: dict[str, deque[tuple[float, float, float]]] = {
            c: deque() for c in self.camera_ids
        }
        self._last: FloatArray | None = None  # the previous recording, until the marker moves
        self._lock = threading.Lock()

    def feed(self, cam: str, t_s: float, uv_px: FloatArray | None) -> None:
        """One frame of camera ``cam`` at local time ``t_s``: marker pixel, or None if not seen."""
        if cam not in self._samples:
            return
        with self._lock:
            q = self._samples[cam]
            if uv_px is None:
                q.clear()
                return
            q.append((t_s, float(uv_px[0]), float(uv_px[1])))
            while q and t_s - q[0][0] > 2.0 * self.steady_s:
                q.popleft()

    def _steady(self, now_s: float) -> FloatArray:
        """(C, 2) medians of cameras whose marker is steady now; NaN for the others."""
        out = np.full((len(self.camera_ids), 2), np.nan)
        for i, cam in enumerate(self.camera_ids):
            q = self._samples[cam]
            recent = [(t, u, v) for t, u, v in q if now_s - t <= self.steady_s]
            if len(recent) < 5 or now_s - recent[-1][0] > 0.3:
                continue
            if recent[-1][0] - recent[0][0] < 0.8 * self.steady_s:
                continue
            uv = np.array([[u, v] for _, u, v in recent])
            med = np.median(uv, axis=0)
            if np.max(np.linalg.norm(uv - med, axis=1)) <= self.steady_px:
                out[i] = med
        return out

    def _moved_away(self, now_s: float) -> bool:
        assert self._last is not None  # internal state, set by poll()
        for i, cam in enumerate(self.camera_ids):
            if not np.all(np.isfinite(self._last[i])):
                continue
            q = self._samples[cam]
            if not q or now_s - q[-1][0] > self.gone_s:
                return True
            if np.hypot(q[-1][1] - self._last[i, 0], q[-1][2] - self._last[i, 1]) > self.move_px:
                return True
        return False

    def poll(self, now_s: float) -> FloatArray | None:
        """``(C, 2)`` pixels (NaN = camera not steady) when a new point is held still, else None."""
        with self._lock:
            if self._last is not None:
                if not self._moved_away(now_s):
                    return None
                self._last = None
            steady = self._steady(now_s)
            if int(np.isfinite(steady).all(axis=1).sum()) < self.min_cameras:
                return None
            self._last = steady
            for q in self._samples.values():
                q.clear()
            return steady

    def status(self, now_s: float) -> str:
        with self._lock:
            parts = []
            for cam in self.camera_ids:
                q = self._samples[cam]
                parts.append(f"{cam}:{'seen' if q and now_s - q[-1][0] < 0.3 else '--'}")
            return " ".join(parts) + (" (lift the tip)" if self._last is not None else "")


class MarkerListener:
    """Feeds one instrument's marker from ``Markers`` payloads into a ``PointRecorder``."""

    def __init__(
        self,
        recorder: PointRecorder,
        box_id: str,
        instrument: str,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.recorder = recorder
        self.box_id = box_id
        self.instrument = instrument
        self.clock = clock
        self.received = 0
        self.rejected = 0
        self.last_error = ""

    def on_payload(self, key: str, payload: bytes) -> None:
        self.received += 1
        try:
            msg = wire.decode(payload, wire.Markers)
        except WireFormatError as exc:
            self.rejected += 1
            self.last_error = f"{key}: {exc}"
            log.debug("rejected %s", self.last_error)
            return
        if msg.box != self.box_id:
            return
        uv = next((m.uv_px for m in msg.detections if m.inst == self.instrument), None)
        self.recorder.feed(msg.cam, self.clock(), None if uv is None else np.asarray(uv))


def collect_points(
    recorder: PointRecorder,
    point_ids: Sequence[str],
    points_mm: FloatArray,
    timeout_s: float = 120.0,
    out: TextIO = sys.stderr,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> PointObservations:
    """Prompt for each point in turn and record it; a point not held within ``timeout_s`` is
    skipped (left unseen). Returns the observations in ``recorder.camera_ids`` order."""
    C = len(recorder.camera_ids)
    uv = np.full((C, len(point_ids), 2), np.nan)
    for j, (pid, p) in enumerate(zip(point_ids, points_mm, strict=True)):
        print(
            f"[{j + 1}/{len(point_ids)}] put the tip on {pid} at x={p[0]:.1f} y={p[1]:.1f} "
            f"z={p[2]:.1f} mm and hold it still",
            file=out,
            flush=True,
        )
        t0 = clock()
        last_status = t0
        while True:
            now = clock()
            got = recorder.poll(now)
            if got is not None:
                uv[:, j] = got
                cams = [
                    c for c, g in zip(recorder.camera_ids, got, strict=True) if np.isfinite(g).all()
                ]
                print(f"    recorded in {', '.join(cams)}; lift the tip", file=out, flush=True)
                break
            if now - t0 > timeout_s:
                print(
                    f"    no steady marker within {timeout_s:.0f} s; skipping {pid}",
                    file=out,
                    flush=True,
                )
                break
            if now - last_status > 5.0:
                print(f"    waiting: {recorder.status(now)}", file=out, flush=True)
                last_status = now
            sleep(0.05)
    return PointObservations(tuple(point_ids), np.asarray(points_mm), recorder.camera_ids, uv)


def subscribe(node: Any, listener: MarkerListener) -> Any:
    """Declare the markers subscriber of ``node`` (a ``portcas.session.Node``) for ``listener``."""

    def handler(sample: Any) -> None:
        listener.on_payload(str(sample.key_expr), sample.payload.to_bytes())

    return node.subscriber(wire.key_markers(listener.box_id), handler=handler)

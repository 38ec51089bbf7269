"""Segmenter node: frames from one camera source -> ``Markers`` on ``cam/<cam>/markers``.

The node has no subscriptions. At start it takes the box from ``--box`` or, without one, asks the
``config/box`` queryable (``portcas.session.fetch_box``; the triangulator serves it), so a phone
needs no local configuration. Each frame: segment (``libs.segmentation.core``), build a
``Markers`` with the capture ``t_ns``, a sequence number and the image size, stamp
``t_pub_ns = time.time_ns()`` and put. Live frames' stamps are converted into the box's shared
clock (the router host's, measured by ``portcas.clocksync.ClockSync``; ``--no-clock-sync`` leaves
them as they are). ``node.details`` shows the clock offset, its uncertainty, drift and the
frame-interval jitter, and the source, the instruments seen in
the last frame and the processing rate for ``portcas status``.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from libs.segmentation.core import Segmenter, SegmenterConfig
from portcas import wire
from portcas.box import Box, load_box
from portcas.clock import ClockEstimate
from portcas.clocksync import ClockSync
from portcas.errors import ConfigError
from portcas.session import Node, ZenohSettings, fetch_box
from services.segmenter.sources import (
    FileSource,
    FolderSource,
    FrameSource,
    VirtualOptions,
    open_source,
)

log = logging.getLogger("portcas.segmenter")
# At start, live frames wait at most this long for the first clock exchange (seconds).
CLOCK_WAIT_S = 3.0

__all__ = ["SegmenterNode", "SegmenterSettings"]


@dataclass(frozen=True)
class SegmenterSettings:
    """Everything the segmenter node needs, validated once from the command line."""

    camera_id: str
    source: str = "virtual"
    box_path: Path | None = None
    box_id: str | None = None
    trajectory: str = "grid"
    epoch_ns: int = 0
    max_fps: float = 0.0
    json_stats: bool = False
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    segmenter: SegmenterConfig = field(default_factory=SegmenterConfig)
    virtual: VirtualOptions = field(default_factory=VirtualOptions)
    box_timeout_s: float = 10.0
    # Measure this host's clock against the router host's and publish stamps in that clock.
    clock_sync: bool = True

    def __post_init__(self) -> None:
        if not self.camera_id:
            raise ConfigError("--camera is required: the id of this camera in the box file")
        if self.max_fps < 0:
            raise ConfigError(f"--max-fps = {self.max_fps}; expected >= 0 (0 = no limit)")


def clock_details(est: ClockEstimate | None, intervals_ns: Sequence[int]) -> dict[str, str]:
    """Status details of a camera's clock: offset, uncertainty, drift, state, frame jitter."""
    out: dict[str, str] = {}
    if est is None:
        out["clock"] = "unsynchronised"
    elif not est.known:
        out["clock"] = "unknown"
    else:
        out["clock"] = est.status
        out["clock_offset_ms"] = f"{est.offset_ns / 1e6:.3f}"
        out["clock_unc_ms"] = f"{est.uncertainty_ns / 1e6:.3f}"
        out["clock_drift_ppm"] = f"{est.drift_ppm:.1f}"
    if len(intervals_ns) >= 3:
        out["jitter_ms"] = f"{float(np.std(np.asarray(intervals_ns)) / 1e6):.3f}"
        out["interval_ms"] = f"{float(np.mean(np.asarray(intervals_ns)) / 1e6):.3f}"
    return out


class SegmenterNode:
    """One camera's segmenter over zenoh; ``run()`` blocks until the source ends or ``stop`` is set."""

    def __init__(self, settings: SegmenterSettings, box: Box | None = None) -> None:
        self.settings = settings
        self.box = box
        if self.box is None and settings.box_path is not None:
            self.box = load_box(settings.box_path)
        self.box_id = settings.box_id or (
            self.box.id if self.box is not None else load_box(None).id
        )
        self.frames = 0
        self.seen: dict[str, int] = {}
        self.proc_s = 0.0
        self.started = time.monotonic()
        self.clock: ClockSync | None = None
        # This host's clock (the one the source stamps frames with).
        self.local_clock_ns: Callable[[], int] = time.time_ns
        self._intervals_ns: deque[int] = deque(maxlen=120)
        self._last_t_ns: int | None = None

    def _box(self, node: Node) -> Box:
        if self.box is not None:
            return self.box
        log.info("asking %s for the box file", wire.key_config_box(self.box_id))
        box: Box = fetch_box(node.session, self.box_id, timeout_s=self.settings.box_timeout_s)
        return box

    def _clock_details(self, node: Node) -> None:
        est = self.clock.estimate() if self.clock is not None else None
        node.details.update(clock_details(est, list(self._intervals_ns)))

    def stats(self) -> dict[str, Any]:
        elapsed = max(1e-9, time.monotonic() - self.started)
        return {
            "camera": self.settings.camera_id,
            "source": self.settings.source,
            "frames": self.frames,
            "fps": round(self.frames / elapsed, 2),
            "mean_process_ms": round(1e3 * self.proc_s / max(1, self.frames), 3),
            "seen": dict(self.seen),
        }

    def run(
        self, stop: threading.Event | None = None, max_frames: int | None = None
    ) -> dict[str, Any]:
        s = self.settings
        try:
            # Named by its camera (alive/segmenter/<cam>): the router's ACL lets each phone
            # announce only its own camera, so status can trust which camera an entry is.
            with Node("segmenter", self.box_id, s.zenoh, node_id=s.camera_id) as node:
                box = self._box(node)
                camera = box.camera(s.camera_id)
                seg = Segmenter.for_instruments(box.instruments, s.segmenter, camera.model)
                seg.prepare()
                source = open_source(
                    s.source,
                    box,
                    s.camera_id,
                    s.trajectory,
                    s.epoch_ns,
                    fps=camera.fps,
                    start_ns=s.epoch_ns,
                    virtual=s.virtual,
                )
                node.details["source"] = source.description
                node.details["camera"] = s.camera_id
                pub = node.publisher(wire.key_markers(self.box_id, s.camera_id))
                offline = isinstance(source, FileSource | FolderSource)
                cap = getattr(camera, "capture", None)
                if s.source == "virtual" and cap is not None:
                    # The virtual camera's host clock (``portcas.capture``): the one it stamps
                    # frames with, so the clock exchange measures the offset it simulates.
                    def host_clock_ns(cap: Any = cap, epoch_ns: int = s.epoch_ns) -> int:
                        return int(cap.host_time_ns(time.time_ns(), epoch_ns))

                    self.local_clock_ns = host_clock_ns
                # Recorded files carry their own time base; live frames are stamped on this host.
                self.clock = (
                    ClockSync(node.session, self.box_id, clock_ns=self.local_clock_ns).start()
                    if s.clock_sync and not offline
                    else None
                )
                try:
                    with source:
                        self._loop(
                            node,
                            pub,
                            seg,
                            source,
                            camera.width_px,
                            camera.height_px,
                            stop,
                            max_frames,
                        )
                finally:
                    if self.clock is not None:
                        self.clock.stop()
        finally:
            if s.json_stats:
                print(json.dumps(self.stats()), file=sys.stdout, flush=True)
        return self.stats()

    def _loop(
        self,
        node: Node,
        pub: Any,
        seg: Segmenter,
        source: FrameSource,
        width_px: int,
        height_px: int,
        stop: threading.Event | None,
        max_frames: int | None,
    ) -> None:
        s = self.settings
        min_dt_s = 1.0 / s.max_fps if s.max_fps > 0 else 0.0
        offline = isinstance(source, FileSource | FolderSource)
        next_allowed = 0.0
        last_details = 0.0
        warned_size = False
        self.started = time.monotonic()
        clock_settled = self.clock is None
        for seq, (frame, t_ns) in enumerate(source):
            if stop is not None and stop.is_set():
                break
            now = time.monotonic()
            if not clock_settled:
                # A stamp in this host's uncorrected clock reads downstream as a future or a
                # stale frame: at start, live frames wait (counted) for the first clock
                # exchange, then go out uncorrected (status says "unknown") if none answers.
                known = self.clock is None or self.clock.estimate().known
                clock_settled = known or now - self.started >= CLOCK_WAIT_S
                if not clock_settled:
                    node.count("clock_wait")
                    continue
            if min_dt_s:
                if now < next_allowed:
                    if not offline:
                        continue  # live: drop frames beyond the rate limit
                    time.sleep(next_allowed - now)
                next_allowed = max(now, next_allowed) + min_dt_s
            h, w = frame.shape[:2]
            if (w, h) != (width_px, height_px) and not warned_size:
                log.warning(
                    "source frames are %dx%d but camera %s is calibrated for %dx%d",
                    w,
                    h,
                    s.camera_id,
                    width_px,
                    height_px,
                )
                warned_size = True
            t0 = time.perf_counter()
            dets = seg.process(frame)
            self.proc_s += time.perf_counter() - t0
            self.frames += 1
            node.count("frames")
            for d in dets:
                self.seen[d.inst] = self.seen.get(d.inst, 0) + 1
            if self._last_t_ns is not None and t_ns > self._last_t_ns:
                self._intervals_ns.append(int(t_ns) - self._last_t_ns)
            self._last_t_ns = int(t_ns)
            t_shared = self.clock.to_shared(int(t_ns)) if self.clock is not None else int(t_ns)
            msg = wire.Markers(
                box=self.box_id,
                cam=s.camera_id,
                t_ns=t_shared,
                seq=seq,
                width_px=w,
                height_px=h,
                detections=tuple(
                    wire.MarkerDetection(d.inst, d.uv_px, d.area_px, d.roundness) for d in dets
                ),
                t_pub_ns=time.time_ns(),
            )
            node.put(pub, msg)
            if now - last_details >= 0.5:
                last_details = now
                node.details["seen"] = ",".join(d.inst for d in dets) or "-"
                node.details["occluded"] = ",".join(d.inst for d in dets if d.occluded) or "-"
                node.details["fps"] = f"{self.stats()['fps']:.1f}"
                node.details["roi_hits"] = str(seg.roi_hits)
                node.details["full_searches"] = str(seg.full_searches)
                dropped = getattr(source, "dropped_frames", None)
                if dropped is not None:  # a live virtual phone whose renderer fell behind
                    node.details["dropped_frames"] = str(dropped)
                self._clock_details(node)
            if max_frames is not None and self.frames >= max_frames:
                break

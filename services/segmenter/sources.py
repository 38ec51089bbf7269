"""Frame sources for the segmenter: each yields ``(frame_bgr, t_ns)``.

``open_source(uri, ...)`` understands:

- ``0``, ``/dev/video0``, ``v4l2:0``: a V4L2 camera (``t_ns`` = host clock when the frame arrived);
- ``http://...`` / ``https://...`` (MJPEG, e.g. a phone IP-camera app) and ``rtsp://...``: a network
  stream through ``cv2.VideoCapture``; if it drops, the source logs, reconnects with back-off and
  keeps going;
- a video file: ``t_ns = start_ns +`` each frame's own timestamp in the file;
- an image folder: the frames listed in its ``timestamps.csv`` (``file,t_ns``) at their times, or
  without one its images in sorted order at ``t_ns = start_ns + index / fps``;
- ``virtual``: the virtual box camera rendered from a trajectory (see ``VirtualSource``).

Frames are ``(H, W, 3)`` uint8 BGR (grey and BGRA inputs are converted). A source that cannot be
opened raises ``SourceError`` naming the source and what to check.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import logging
import math
import os
import re
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import cv2
import numpy as np

from portcas.box import Box
from portcas.camera import Camera
from portcas.capture import CaptureSettings
from portcas.errors import ConfigError, SourceError

if TYPE_CHECKING:
    from libs.virtualscene.realistic import RealisticCamera
    from libs.virtualscene.render import VirtualCamera

__all__ = [
    "FileSource",
    "FolderSource",
    "FrameSource",
    "LiveSource",
    "VirtualOptions",
    "VirtualSource",
    "is_ideal",
    "open_source",
    "read_timestamps",
    "release_delay_ns",
    "sensor_delay_ns",
]

log = logging.getLogger("portcas.segmenter.source")

# uint8 BGR images (H, W, 3) and masks (H, W); OpenCV returns untyped arrays, so no dtype here.
U8Image = np.ndarray
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


def _as_bgr(frame: np.ndarray) -> U8Image:
    if frame.dtype != np.uint8:
        frame = np.clip(frame, 0, 255).astype(np.uint8)
    if frame.ndim == 2:
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    if frame.ndim == 3 and frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    if frame.ndim == 3 and frame.shape[2] == 3:
        return frame
    raise SourceError(
        f"frame of shape {frame.shape} is not an image (expected HxW, HxWx3 or HxWx4)"
    )


class FrameSource:
    """Iterable of ``(frame_bgr, t_ns)``; ``close()`` releases the device or file."""

    description = "source"

    def __iter__(self) -> Iterator[tuple[U8Image, int]]:
        raise NotImplementedError

    def close(self) -> None:
        return None

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


TIMESTAMPS_CSV = "timestamps.csv"


def read_timestamps(path: Path) -> list[tuple[str, int]]:
    """Rows ``(file, t_ns)`` of a ``timestamps.csv`` (header ``file,t_ns``; one row per frame).

    ``t_ns`` is the frame's capture time (middle row, mid-exposure) in integer nanoseconds,
    strictly increasing; ``file`` names an image beside the CSV. Every problem raises
    ``SourceError`` naming the file and line and saying how to fix it.
    """
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise SourceError(
            f"{path}: missing; a folder of frames needs {TIMESTAMPS_CSV} with the header "
            "'file,t_ns' and one row per frame (its capture time in ns); or pass --fps to take "
            "the folder's images as evenly spaced frames"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(f"{path}: cannot read it ({exc})") from None
    rows = list(csv.reader(text.splitlines()))
    header = [h.strip() for h in rows[0]] if rows else []
    if header != ["file", "t_ns"]:
        raise SourceError(f"{path}:1: the header must be 'file,t_ns'; got {','.join(header)!r}")
    out: list[tuple[str, int]] = []
    seen: set[str] = set()
    folder = path.parent
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        where = f"{path}:{lineno}"
        if len(row) != 2:
            raise SourceError(f"{where}: expected 2 columns 'file,t_ns'; got {len(row)}: {row}")
        name, t_text = row[0].strip(), row[1].strip()
        if not name:
            raise SourceError(f"{where}: the file column is empty")
        try:
            t_ns = int(t_text)
        except ValueError:
            raise SourceError(
                f"{where}: t_ns {t_text!r} is not an integer number of nanoseconds"
            ) from None
        if name in seen:
            raise SourceError(f"{where}: {name!r} is listed twice")
        if out and t_ns <= out[-1][1]:
            raise SourceError(
                f"{where}: t_ns {t_ns} is not after the previous row's {out[-1][1]}; rows must "
                "be in capture order with increasing times"
            )
        if not (folder / name).is_file():
            raise SourceError(f"{where}: {name!r} does not exist in {folder}")
        seen.add(name)
        out.append((name, t_ns))
    if not out:
        raise SourceError(f"{path}: no frames after the header; add one 'file,t_ns' row per frame")
    return out


class FolderSource(FrameSource):
    """Images of a folder with their capture times.

    With a ``timestamps.csv`` (``read_timestamps``) the frames are its rows, each at its own
    ``t_ns`` (plus ``start_ns``); without one, the folder's images in sorted order at
    ``t_ns = start_ns + round(index * 1e9 / fps)`` unless ``require_timestamps``.
    """

    def __init__(
        self,
        folder: Path,
        fps: float = 30.0,
        start_ns: int = 0,
        require_timestamps: bool = False,
    ) -> None:
        self.times_ns: list[int] | None = None
        stamps = folder / TIMESTAMPS_CSV
        if stamps.exists() or require_timestamps:
            rows = read_timestamps(stamps)
            self.paths = [folder / name for name, _ in rows]
            self.times_ns = [t for _, t in rows]
        else:
            self.paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.paths:
            raise SourceError(
                f"source {str(folder)!r}: the folder has no images ({', '.join(IMAGE_SUFFIXES)})"
            )
        if not fps > 0:
            raise SourceError(f"source {str(folder)!r}: fps = {fps}; expected > 0")
        self.fps = float(fps)
        self.start_ns = int(start_ns)
        timing = TIMESTAMPS_CSV if self.times_ns is not None else f"{self.fps:g} fps assumed"
        self.description = f"image folder {folder} ({len(self.paths)} images, {timing})"

    def __iter__(self) -> Iterator[tuple[U8Image, int]]:
        for i, path in enumerate(self.paths):
            frame = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if frame is None:
                raise SourceError(
                    f"source image {str(path)!r} cannot be read (corrupt or not an image)"
                )
            if self.times_ns is not None:
                t_ns = self.start_ns + self.times_ns[i]
            else:
                t_ns = self.start_ns + round(i * 1e9 / self.fps)
            yield _as_bgr(frame), t_ns


class FileSource(FrameSource):
    """A video file; each frame's ``t_ns = start_ns +`` its presentation time in the container
    (so variable-rate phone videos keep their real timing); ``index / fps`` if it has none."""

    def __init__(self, path: Path, fps: float = 30.0, start_ns: int = 0) -> None:
        self.path = path
        self.cap = cv2.VideoCapture(str(path))
        if not self.cap.isOpened():
            raise SourceError(
                f"source {str(path)!r}: cannot open the video file (unknown format or codec)"
            )
        file_fps = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = file_fps if math.isfinite(file_fps) and 1.0 <= file_fps <= 1000.0 else float(fps)
        self.start_ns = int(start_ns)
        self.description = f"video file {path} ({self.fps:g} fps, frame timestamps)"

    def __iter__(self) -> Iterator[tuple[U8Image, int]]:
        i = 0
        last_ns = -1
        while True:
            ok, frame = self.cap.read()
            if not ok or frame is None:
                if i == 0:
                    raise SourceError(
                        f"source {str(self.path)!r}: the video has no readable frames"
                    )
                return
            pos_ms = float(self.cap.get(cv2.CAP_PROP_POS_MSEC))
            rel_ns = round(pos_ms * 1e6) if math.isfinite(pos_ms) and pos_ms >= 0 else -1
            if rel_ns <= last_ns:  # no (or a broken) timestamp: fall back to the frame rate
                rel_ns = round(i * 1e9 / self.fps)
                rel_ns = max(rel_ns, last_ns + 1)
            last_ns = rel_ns
            yield _as_bgr(frame), self.start_ns + rel_ns
            i += 1

    def close(self) -> None:
        self.cap.release()


class LiveSource(FrameSource):
    """A V4L2 camera or a network stream; reconnects (with back-off) when frames stop."""

    def __init__(
        self,
        target: int | str,
        description: str,
        backend: int = cv2.CAP_ANY,
        reconnect: bool = True,
        max_backoff_s: float = 2.0,
        size_px: tuple[int, int] | None = None,
        fps: float | None = None,
    ) -> None:
        self.target = target
        self.size_px = size_px
        self.fps = fps
        self.backend = backend
        self.reconnect = reconnect
        self.max_backoff_s = max_backoff_s
        self.description = description
        self.reconnects = 0
        self.cap = self._open()
        if self.cap is None:
            hint = (
                "check the device exists (v4l2-ctl --list-devices) and no other program holds it"
                if isinstance(target, int)
                else "check the URL, that the phone's camera app is streaming and the network"
            )
            raise SourceError(f"source {description}: cannot be opened; {hint}")

    def _open(self) -> cv2.VideoCapture | None:
        cap = cv2.VideoCapture(self.target, self.backend)
        if not cap.isOpened():
            cap.release()
            return None
        # Latest frame wins: a deep driver queue only adds latency.
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        if isinstance(self.target, int):  # ask a V4L2 camera for the calibrated mode
            if self.size_px is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size_px[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size_px[1])
            if self.fps:
                cap.set(cv2.CAP_PROP_FPS, self.fps)
        return cap

    def __iter__(self) -> Iterator[tuple[U8Image, int]]:
        backoff = 0.1
        while True:
            if self.cap is not None:
                ok, frame = self.cap.read()
                if ok and frame is not None:
                    backoff = 0.1
                    yield _as_bgr(frame), time.time_ns()
                    continue
                log.warning("source %s stopped delivering frames; reconnecting", self.description)
                self.cap.release()
                self.cap = None
            if not self.reconnect:
                raise SourceError(f"source {self.description}: stream ended")
            time.sleep(backoff)
            backoff = min(self.max_backoff_s, backoff * 2.0)
            self.cap = self._open()
            if self.cap is not None:
                self.reconnects += 1
                log.info("source %s reconnected", self.description)

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


@dataclass(frozen=True)
class VirtualOptions:
    """Rendering options of the virtual camera (see ``libs.virtualscene.render``).

    ``distractor`` is ``""`` or ``INST[:disc|stripe]``: a static blob of that instrument's colour.
    ``supersample`` is the phone renderer's samples per pixel along each axis: 1 in real time
    (each pixel then takes one instant of the exposure; the blur is dithered, the centroids as
    good: 0.11 mm mean on the accuracy bench's moves either way), 3 for recordings.
    """

    noise_dn: float = 2.0
    blur_px: float = 0.7
    exposure: float = 1.0
    distractor: str = ""
    seed: int | None = None
    supersample: int = 1

    def __post_init__(self) -> None:
        if not 1 <= self.supersample <= 8:
            raise ConfigError(f"--supersample {self.supersample}; expected 1-8 samples per pixel")


def is_ideal(box: Box) -> bool:
    """The ``ideal`` scenario: synchronised capture and ideal cameras (``CaptureSettings.ideal``)."""
    return box.sync_capture and all(c.capture.ideal for c in box.cameras)


class VirtualSource(FrameSource):
    """The virtual box camera ``camera_id``, rendering the trajectory in real time.

    Ideal scenario (``box.sync_capture`` and ideal cameras): every virtual camera captures on a
    common frame clock, ``t_ns = floor(now / period) * period``, instantaneous frames rendered by
    ``VirtualCamera``. Otherwise the camera is a free-running phone (``RealisticCamera``): frame
    ``k`` is captured (middle row, mid-exposure) at true time ``epoch + phase_ms + k / fps``, is
    rendered ahead (in real time by its own process) and released when a sensor could
    deliver it (its last row exposed and read out: ``release_delay_ns``; when the host falls
    behind, the newest finished frame wins), and carries the camera host's stamp of that time
    (``clock_offset_ms``, ``clock_drift_ppm``; see ``portcas.capture``). Tips are
    ``trajectory.tips_at((t_true_ns - epoch_ns) / 1e9)`` at each sample's own instant.
    ``realtime=False`` renders back-to-back frames without waiting (tests, benchmarks), starting
    at frame 0 after ``epoch_ns``.
    """

    def __init__(
        self,
        box: Box,
        camera_id: str,
        trajectory_spec: str = "grid",
        epoch_ns: int = 0,
        realtime: bool = True,
        options: VirtualOptions | None = None,
    ) -> None:
        from libs.virtualscene.realistic import RealisticCamera
        from libs.virtualscene.render import VirtualCamera, parse_distractor
        from libs.virtualscene.trajectory import parse_trajectory

        opts = options or VirtualOptions()

        try:
            self.camera = box.camera(camera_id)
        except ConfigError as exc:
            raise SourceError(f"source 'virtual': {exc}") from None
        self.box = box
        self.trajectory = parse_trajectory(trajectory_spec, box)
        self.epoch_ns = int(epoch_ns)
        self.realtime = realtime
        self.period_ns = round(1e9 / self.camera.fps)
        self.ideal = is_ideal(box)
        cam_seed = opts.seed if opts.seed is not None else sum(map(ord, camera_id))
        try:
            distractor = (
                parse_distractor(opts.distractor, box, self.camera) if opts.distractor else None
            )
        except ConfigError as exc:
            raise SourceError(f"source 'virtual': distractor {opts.distractor!r}: {exc}") from None
        # The phone renderer is the ideal one plus rolling shutter, blur, JPEG...: same sensor.
        make: Callable[..., VirtualCamera] = (
            VirtualCamera
            if self.ideal
            else functools.partial(RealisticCamera, supersample=opts.supersample)
        )
        self._make_renderer = functools.partial(
            make,
            self.camera,
            box,
            seed=cam_seed,
            noise_dn=opts.noise_dn,
            blur_px=opts.blur_px,
            exposure=opts.exposure,
            distractor=distractor,
        )
        self._renderer: VirtualCamera | None = None
        self._spec = (camera_id, trajectory_spec, self.epoch_ns, opts)
        self._worker: _RenderWorker | None = None
        self.dropped_frames = 0
        kind = "ideal" if self.ideal else "phone"
        self.description = (
            f"virtual camera {camera_id} ({kind}, {trajectory_spec}, {self.camera.fps:g} fps)"
        )

    @property
    def renderer(self) -> VirtualCamera:
        """This camera's renderer, made on first use (a live phone's lives in its own process)."""
        if self._renderer is None:
            self._renderer = self._make_renderer()
        return self._renderer

    @property
    def phone(self) -> RealisticCamera | None:
        from libs.virtualscene.realistic import RealisticCamera

        return None if self.ideal else cast(RealisticCamera, self.renderer)

    def _tips_at(self, t_s: float) -> dict[str, np.ndarray]:
        return self.trajectory.tips_at(t_s)

    def __iter__(self) -> Iterator[tuple[U8Image, int]]:
        if not self.ideal and self.realtime:
            yield from self._released_by_worker()
            return
        if self.phone is not None:
            yield from self._free_running(self.phone)
            return
        period = self.period_ns
        now = time.time_ns()
        next_ns = (now // period + 1) * period if self.box.sync_capture else now
        while True:
            if self.realtime:
                wait_s = (next_ns - time.time_ns()) / 1e9
                if wait_s > 0:
                    time.sleep(wait_s)
                now = time.time_ns()
                if now - next_ns > period:  # fell behind: skip to the current tick
                    next_ns = (now // period) * period if self.box.sync_capture else now
            t_ns = next_ns
            tips = self.trajectory.tips_at((t_ns - self.epoch_ns) / 1e9)
            yield self.renderer.render(tips), t_ns
            next_ns += period

    def _free_running(self, phone: object) -> Iterator[tuple[U8Image, int]]:
        from libs.virtualscene.realistic import RealisticCamera

        assert isinstance(phone, RealisticCamera)
        cam = self.camera
        cap = cam.capture
        done_ns = release_delay_ns(cap)
        k = 0
        if self.realtime:
            k = self._newest_released(time.time_ns() + done_ns) + 1
        while True:
            t_true = int(cap.frame_time_ns(k, cam.fps, self.epoch_ns))
            if self.realtime and time.time_ns() > t_true + done_ns:
                # The host fell behind (this renderer, not a phone, is slow): the frames already
                # released are dropped, as a phone drops what its app does not take in time.
                k = max(k + 1, self._newest_released(time.time_ns()) + 1)
                continue
            # Rendered ahead (the phone knows its trajectory), released when a sensor could
            # deliver it: the host's rendering time is not the camera's latency, its physics is.
            frame = phone.render_at(self.trajectory.tips_at, (t_true - self.epoch_ns) / 1e9)
            if self.realtime:
                wait_s = (t_true + done_ns - time.time_ns()) / 1e9
                if wait_s > 0:
                    time.sleep(wait_s)
            yield frame, int(cap.host_time_ns(t_true, self.epoch_ns))
            k += 1

    def _released_by_worker(self) -> Iterator[tuple[U8Image, int]]:
        """Real time: a process of its own renders ahead, this one releases on time.

        The phone's rendering stands in for a phone's own hardware, so it runs beside the
        pipeline (on the other core) instead of in front of it: at release time this process
        hands out the finished frame where it lies in shared memory (a read-only view, valid
        until the next frame is taken). ``RENDER_NICE`` is 0: on a busy
        host (the test suite's) a lower priority starved the phones (nice 10: 0.1 fps at load
        14; nice 4 left the multi-host lab's phones below 20 fps). But a phone that is a frame
        ahead yields the host's cores to the pipeline (``SCHED_IDLE``, see ``_RenderWorker``)
        where the host lets it take its priority back when it falls behind.
        """
        cam = self.camera
        cap = cam.capture
        done_ns = release_delay_ns(cap)
        first = self._newest_released(time.time_ns() + done_ns) + 1
        worker = _RenderWorker(_PhoneSpec(self.box, *self._spec), first, cam)
        self._worker = worker
        try:
            while True:
                slot, k = worker.next_frame()
                # The worker renders ahead, so a waiting frame is normal; only when the next
                # frame is already due too has a starved host let this one go stale: the newest
                # due frame wins, as in a phone's one-frame buffer.
                while (
                    time.time_ns()
                    >= int(cap.frame_time_ns(k + 1, cam.fps, self.epoch_ns)) + done_ns
                    and worker.ready()
                ):
                    self.dropped_frames += 1
                    worker.free(slot)
                    slot, k = worker.next_frame()
                t_true = int(cap.frame_time_ns(k, cam.fps, self.epoch_ns))
                late_ns = time.time_ns() - (t_true + done_ns)
                if late_ns > STALE_FRAME_NS:
                    # So starved that no phone would send it (the fusion would reject it).
                    self.dropped_frames += 1
                    worker.free(slot)
                    continue
                # Stamped before the wait, so the released frame goes straight on.
                t_host = int(cap.host_time_ns(t_true, self.epoch_ns))
                view = worker.frame_view(slot)
                if late_ns < 0:
                    time.sleep(-late_ns / 1e9)
                # Segmented where it lies (no 2.7 MB copy on the latency path): the slot goes
                # back to the renderer when the next frame is asked for.
                yield view, t_host
                worker.free(slot)
        finally:
            worker.close()
            self._worker = None

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()
            self._worker = None

    def _newest_released(self, now_ns: int) -> int:
        """Index of the newest frame whose release time is at or before ``now_ns`` (or -1)."""
        cap = self.camera.capture
        since = now_ns - release_delay_ns(cap) - self.epoch_ns - cap.phase_ms * 1e6
        return max(-1, math.floor(since * self.camera.fps / 1e9))


@dataclass(frozen=True)
class _PhoneSpec:
    """What a render process needs to build the same live phone (picklable)."""

    box: Box
    camera_id: str
    trajectory: str
    epoch_ns: int
    options: VirtualOptions


RENDER_NICE = 0  # the live phone renderer's niceness (see ``_released_by_worker``)
RENDER_SLOTS = 4  # frames a live phone renders ahead
# A phone with this many finished frames beyond the one being segmented renders the next at
# idle priority; with fewer, at normal priority (it is due within this many frame periods).
IDLE_LEAD = 2
STALE_FRAME_NS = 250_000_000  # a live frame rendered this late is dropped, not sent


class _RenderWorker:
    """A spawned process rendering one live phone's frames ahead into shared memory.

    ``next_frame()`` -> ``(slot, k)``: frame ``k`` is ready in ``slot``; ``frame_view(slot)``
    shows it and ``free(slot)`` gives the slot back. The process renders the next frame not yet released
    whenever a slot is free, and exits when told to, when its parent is gone or on ``close``.

    Priority: the phone's rendering stands in for a phone's own hardware, not for work of the
    host's. So while it is ahead (``IDLE_LEAD`` frames finished beyond the one being segmented)
    the process renders at ``SCHED_IDLE``: any pipeline work that wakes takes the core from it
    at once. When a frame is taken and fewer are left, this side puts it back to normal priority,
    so on a busy host each frame still has ``IDLE_LEAD`` frame periods at normal priority before
    it is due. Only where the priority can be raised again (``can_raise_priority``); else it
    renders at normal priority throughout.
    """

    def __init__(self, spec: _PhoneSpec, first_k: int, camera: Camera) -> None:
        import multiprocessing
        from multiprocessing import shared_memory

        self.shape = (RENDER_SLOTS, camera.height_px, camera.width_px, 3)
        self.shm = shared_memory.SharedMemory(create=True, size=int(np.prod(self.shape)))
        self.slots: np.ndarray = np.ndarray(self.shape, np.uint8, self.shm.buf)
        ctx = multiprocessing.get_context("spawn")  # never fork a process that runs zenoh
        self.conn, child = ctx.Pipe()
        self.idles = can_raise_priority()
        self.proc = ctx.Process(
            target=_render_worker,
            args=(child, self.shm.name, spec, first_k, self.shape, self.idles),
            name=f"phone-render-{spec.camera_id}",
            daemon=True,
        )
        self.proc.start()
        child.close()
        self._closed = False
        self._unlinked = False
        self._finished: deque[tuple[int, int]] = deque()  # (slot, k) sent, not yet taken

    def _take_messages(self, wait_s: float) -> None:
        """Move what the process has sent into ``_finished`` (waiting up to ``wait_s``)."""
        while self.conn.poll(wait_s):
            wait_s = 0.0
            try:
                msg = self.conn.recv()
            except EOFError:
                raise SourceError("source 'virtual': the phone renderer stopped") from None
            if msg == "attached":
                # Both processes have the memory mapped: its name can go now, so nothing is
                # left behind in /dev/shm however either process ends.
                self._unlink()
                continue
            slot, k = msg
            self._finished.append((int(slot), int(k)))

    def next_frame(self) -> tuple[int, int]:
        self._take_messages(0.0)
        while not self._finished:
            self._raise_priority()
            self._take_messages(1.0)
            if not self._finished and not self.proc.is_alive():
                raise SourceError(
                    f"source 'virtual': the phone renderer exited (code {self.proc.exitcode}); "
                    "see its error above"
                )
        if len(self._finished) <= IDLE_LEAD:
            # Fewer than IDLE_LEAD left once this one is taken: the frame being rendered
            # is due within IDLE_LEAD periods, so it goes on at normal priority.
            self._raise_priority()
        return self._finished.popleft()

    def _raise_priority(self) -> None:
        if self.idles:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(self.proc.pid, os.SCHED_OTHER, os.sched_param(0))

    def _unlink(self) -> None:
        if not self._unlinked:
            self._unlinked = True
            self.shm.unlink()

    def ready(self) -> bool:
        """Whether another finished frame is waiting."""
        self._take_messages(0.0)
        return bool(self._finished)

    def frame_view(self, slot: int) -> U8Image:
        """Read-only view of ``slot``'s frame: valid until the slot is freed."""
        out: U8Image = self.slots[slot].view()
        out.flags.writeable = False
        return out

    def free(self, slot: int) -> None:
        self.conn.send(slot)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        # Nothing to save in the render process: stop it now, not after its current frame
        # (on a busy host that can take longer than a service has to stop).
        self.proc.terminate()
        self.proc.join(1.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(1.0)
        self.conn.close()
        del self.slots
        with contextlib.suppress(BufferError):  # a frame view still held: freed with it
            self.shm.close()
        self._unlink()


def _render_worker(
    conn: Any,
    shm_name: str,
    spec: _PhoneSpec,
    first_k: int,
    shape: tuple[int, int, int, int],
    idles: bool = False,
) -> None:
    """The render process of ``_RenderWorker`` (module level: ``spawn`` imports it); with
    ``idles``, frames rendered ahead are rendered at ``SCHED_IDLE``."""
    from multiprocessing import shared_memory

    if not _seccomp_filtered():  # a unit's SystemCallFilter=~@resources kills on setpriority
        with contextlib.suppress(OSError):
            os.nice(RENDER_NICE)
    parent = os.getppid()
    shm = shared_memory.SharedMemory(name=shm_name)
    slots: np.ndarray = np.ndarray(shape, np.uint8, shm.buf)
    conn.send("attached")
    try:
        src = VirtualSource(
            spec.box, spec.camera_id, spec.trajectory, spec.epoch_ns, False, spec.options
        )
        epoch_ns = spec.epoch_ns
        phone, cam = src.phone, src.camera
        assert phone is not None
        cap = cam.capture
        done_ns = release_delay_ns(cap)
        free = list(range(shape[0]))
        k = first_k
        while True:
            if conn.poll(0.0 if free else 0.5):
                msg = conn.recv()
                if msg is None:
                    return
                free.append(int(msg))
                continue
            if os.getppid() != parent:
                return
            if not free:
                continue
            if time.time_ns() > int(cap.frame_time_ns(k, cam.fps, epoch_ns)) + done_ns:
                k = max(k, src._newest_released(time.time_ns()) + 1)
            t_true = int(cap.frame_time_ns(k, cam.fps, epoch_ns))
            if idles:
                # Finished frames beyond the one being segmented: ahead, or due soon.
                ahead = shape[0] - len(free) - 1 >= IDLE_LEAD
                with contextlib.suppress(OSError):
                    policy = os.SCHED_IDLE if ahead else os.SCHED_OTHER
                    os.sched_setscheduler(0, policy, os.sched_param(0))
            slot = free.pop(0)
            phone.render_at(src.trajectory.tips_at, (t_true - epoch_ns) / 1e9, out=slots[slot])
            conn.send((slot, k))
            k += 1
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        return
    finally:
        del slots
        shm.close()


def can_raise_priority() -> bool:
    """Whether this process may lower its scheduling priority and raise it again: not under a
    seccomp filter, and with ``CAP_SYS_NICE`` or an ``RLIMIT_NICE`` that allows nice 0 (leaving
    ``SCHED_IDLE`` needs the same as lowering one's nice)."""
    import resource

    if _seccomp_filtered() or not hasattr(os, "SCHED_IDLE"):
        return False
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            cap_eff = next((ln.split()[1] for ln in f if ln.startswith("CapEff:")), "0")
        if int(cap_eff, 16) >> 23 & 1:  # CAP_SYS_NICE
            return True
    except (OSError, ValueError, IndexError):
        return False
    soft, _hard = resource.getrlimit(resource.RLIMIT_NICE)
    return soft == resource.RLIM_INFINITY or soft >= 20 - os.getpriority(os.PRIO_PROCESS, 0)


def _seccomp_filtered() -> bool:
    """Whether this process runs under a seccomp syscall filter (``/proc/self/status``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            return any(line.split()[1:2] == ["2"] for line in f if line.startswith("Seccomp:"))
    except OSError:
        return True


def release_delay_ns(cap: CaptureSettings) -> int:
    """From a frame's capture time (middle row, mid-exposure) to when a sensor can deliver it.

    The bottom row is read out ``readout_ms / 2`` after the middle row, at the end of its own
    exposure, ``exposure_ms / 2`` after its mid-exposure: only then does the frame exist.
    """
    return round((cap.exposure_ms + cap.readout_ms) / 2.0 * 1e6)


def sensor_delay_ns(cap: CaptureSettings, v_px: float, height_px: int) -> int:
    """From row ``v_px``'s mid-exposure (an observation's ``t_ns``) to the frame's release.

    ``exposure_ms / 2 + readout_ms * (1 - v / (H - 1))``: 4-14 ms for 8 ms exposure and 10 ms
    readout (a marker at the top row waits for the whole readout).
    """
    row_ms = (v_px / max(1, height_px - 1) - 0.5) * cap.readout_ms
    return release_delay_ns(cap) - round(row_ms * 1e6)


_V4L2_RE = re.compile(r"^(?:v4l2:)?(\d+)$|^(?:v4l2:)?/dev/video(\d+)$")


def open_source(
    uri: str,
    box: Box | None = None,
    camera_id: str = "",
    trajectory: str = "grid",
    epoch_ns: int = 0,
    fps: float = 30.0,
    start_ns: int = 0,
    virtual: VirtualOptions | None = None,
) -> FrameSource:
    """Open the frame source named by ``uri`` (see the module docstring)."""
    text = str(uri).strip()
    if not text:
        raise SourceError(
            "source '': give --source (a camera index, URL, video, folder or virtual)"
        )
    if text == "virtual":
        if box is None or not camera_id:
            raise SourceError("source 'virtual' needs the box and --camera to render")
        return VirtualSource(box, camera_id, trajectory, epoch_ns, options=virtual)
    m = _V4L2_RE.match(text)
    if m:
        index = int(m.group(1) or m.group(2))
        size = None
        if box is not None and camera_id:
            cam = box.camera(camera_id)
            size = (cam.width_px, cam.height_px)
        return LiveSource(
            index, f"V4L2 camera {text!r} (index {index})", cv2.CAP_V4L2, size_px=size, fps=fps
        )
    if re.match(r"^(https?|rtsp|rtmp|udp|tcp)://", text, re.IGNORECASE):
        return LiveSource(text, f"stream {text!r}", cv2.CAP_FFMPEG)
    path = Path(text).expanduser()
    if path.is_dir():
        return FolderSource(path, fps, start_ns)
    if path.is_file():
        return FileSource(path, fps, start_ns)
    raise SourceError(
        f"source {text!r}: no such file, folder or camera; expected a V4L2 index (0, /dev/video0, "
        "v4l2:0), an http(s):// or rtsp:// URL, a video file, an image folder, or 'virtual'"
    )

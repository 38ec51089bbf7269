"""Synthetic cameras for browser tests and benchmarks: a moving scene all pages see in step.

Chromium's file camera (``--use-file-for-fake-video-capture``) cannot show a moving scene to
three pages at once: each browser's file starts when its page opens and slows down when the
machine is busy. Here getUserMedia is replaced, in the page only (``MovingLoop.init_script``,
given to Playwright's ``add_init_script``; the page is served unchanged), by a track of I420
VideoFrames (MediaStreamTrackGenerator): what the virtual box's camera sees along a circle, frame
k due at wall-clock ``t0 + k / fps`` in every page, stamped with that time the way a camera
stamps its sensor time. The truth at time ``t`` is the circle at ``t - t0``. The frames are
fetched from ``serve_files`` (HTTPS on loopback), ~1.4 MB each.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("portcas.lab.synthcam")


@dataclass
class MovingLoop:
    """What the synthetic cameras show: ``n_frames`` of ``trajectory`` at ``fps``, looping.

    Frame ``k`` of every camera is due at wall-clock ``t0_s + k / fps`` (all cameras in step),
    so the truth at time ``t`` is ``trajectory`` at ``(t - t0_s) mod period``. ``frame_uv[cam]``
    is (n_frames, n_insts, 2): where the Python segmenter finds each marker in each frame of
    camera ``cam``'s loop (NaN where it does not), to tell which frame a page segmented.
    """

    trajectory: Any
    fps: int
    n_frames: int
    insts: tuple[str, ...]
    frame_uv: dict[str, np.ndarray]
    frames_i420: dict[str, Path]
    width_px: int
    height_px: int
    speed_mm_s: float
    t0_s: float = 0.0

    @property
    def period_s(self) -> float:
        return self.n_frames / self.fps

    def frame_of(self, cam: str, uv: dict[str, np.ndarray]) -> int | None:
        """The loop frame whose markers lie nearest to ``uv`` (None if nothing to compare)."""
        ref = self.frame_uv[cam]
        d = np.zeros(len(ref))
        n = 0
        for i, inst in enumerate(self.insts):
            if inst in uv:
                di = np.linalg.norm(ref[:, i] - uv[inst], axis=1)
                d += np.where(np.isnan(di), 1e3, di)
                n += 1
        return int(np.argmin(d)) if n else None

    def truth(self, inst: str, t_s: float) -> np.ndarray:
        return np.asarray(self.trajectory.tips_at((t_s - self.t0_s) % self.period_s)[inst])

    def init_script(self, cam: str, url: str) -> str:
        """A page script: getUserMedia gives this camera's loop, frame k at t0 + k / fps."""
        return (
            _SYNTHETIC_CAMERA.replace("URL", json.dumps(url))
            .replace("W_PX", str(self.width_px))
            .replace("H_PX", str(self.height_px))
            .replace("N_FRAMES", str(self.n_frames))
            .replace("FPS", str(self.fps))
            .replace("T0_MS", repr(self.t0_s * 1000))
        )


# The bench's synthetic camera (the page is served unchanged): getUserMedia returns a track of
# I420 VideoFrames (MediaStreamTrackGenerator) of one camera's loop, frame k written at its due
# wall-clock time and stamped with it. A real camera's frames carry their sensor time as
# requestVideoFrameCallback's captureTime; generated frames carry it as their timestamp
# (mediaTime), so the wrapper below hands it to the page as captureTime, as a camera would.
_SYNTHETIC_CAMERA = """(() => {
  const url = URL, w = W_PX, h = H_PX, n = N_FRAMES, fps = FPS, t0 = T0_MS;
  const size = w * h * 3 / 2;
  const md = navigator.mediaDevices;
  if (!md) return;
  md.getUserMedia = async () => {
    const data = new Uint8Array(await (await fetch(url)).arrayBuffer());
    const gen = new MediaStreamTrackGenerator({ kind: "video" });
    const writer = gen.writable.getWriter();
    const wall = () => performance.timeOrigin + performance.now();
    let last = null;
    const tick = async () => {
      const k = Math.floor((wall() - t0) * fps / 1000);
      if (k !== last) {
        last = k;
        const i = ((k % n) + n) % n;
        const due = t0 + k * 1000 / fps;
        const f = new VideoFrame(data.subarray(i * size, (i + 1) * size), { format: "I420",
          codedWidth: w, codedHeight: h, timestamp: Math.round((due - performance.timeOrigin) * 1000) });
        try { await writer.write(f); } catch (e) { return; }
      }
      setTimeout(tick, Math.max(0, t0 + (last + 1) * 1000 / fps - wall()));
    };
    tick();
    return new MediaStream([gen]);
  };
  const rvfc = HTMLVideoElement.prototype.requestVideoFrameCallback;
  HTMLVideoElement.prototype.requestVideoFrameCallback = function (cb) {
    return rvfc.call(this, (now, m) => cb(now, { ...m, captureTime: m.mediaTime * 1000 }));
  };
})();"""


def render_moving_loop(
    box: Any, cams: tuple[str, ...], tmp: Path, fps: int = 30, n_frames: int = 90,
    radius_mm: float = 20.0,
) -> MovingLoop:  # fmt: skip
    """Raw I420 loops of a circle (one turn = ``n_frames``) per camera, with each frame's markers."""
    import cv2

    from libs.segmentation.core import Segmenter
    from libs.virtualscene.render import VirtualCamera
    from libs.virtualscene.trajectory import parse_trajectory

    speed_mm_s = 2 * np.pi * radius_mm / (n_frames / fps)
    traj = parse_trajectory(f"circle:radius_mm={radius_mm},speed_mm_s={speed_mm_s!r}", box)
    insts = tuple(i.name for i in box.instruments)
    files, frame_uv = {}, {}
    for cam in cams:
        camera = box.camera(cam)
        vc = VirtualCamera(camera, box, seed=0)
        seg = Segmenter.for_instruments(box.instruments, camera_model=camera.model)
        uv = np.full((n_frames, len(insts), 2), np.nan)
        files[cam] = tmp / f"{cam}-moving.i420"
        with open(files[cam], "wb") as f:
            for k in range(n_frames):
                frame = vc.render(traj.tips_at(k / fps))
                for d in seg.process(frame):
                    uv[k, insts.index(d.inst)] = d.uv_px
                f.write(cv2.cvtColor(frame, cv2.COLOR_BGR2YUV_I420).tobytes())
        frame_uv[cam] = uv
        log.info("  %s: %d frames of a %.0f mm circle at %.0f mm/s", cam, n_frames, radius_mm,
                 speed_mm_s)  # fmt: skip
    return MovingLoop(
        traj, fps, n_frames, insts, frame_uv, files, camera.width_px, camera.height_px, speed_mm_s
    )


def _wrap(d_s: Any, period_s: float) -> Any:
    """``d_s`` into [-period / 2, period / 2)."""
    return (np.asarray(d_s) + period_s / 2) % period_s - period_s / 2


def frame_time_offsets_ms(
    loop: MovingLoop, markers: dict[str, list[tuple[int, dict[str, np.ndarray]]]]
) -> dict[str, float | None]:
    """Per camera, the median of (capture time the page gave a frame) - (time the frame was due).

    Which frame a page segmented comes from what it found (nearest loop frame), so this checks
    the page's capture times (frame callback + its clock offset) against the synthetic camera.
    """
    out: dict[str, float | None] = {}
    for cam, samples in markers.items():
        d = []
        for t_ns, uv in samples:
            k = loop.frame_of(cam, uv)
            if k is not None:
                d.append(_wrap(t_ns / 1e9 - loop.t0_s - k / loop.fps, loop.period_s))
        out[cam] = round(float(np.median(d)) * 1e3, 2) if d else None
    return out


@contextmanager
def serve_files(files: dict[str, Path], tmp: Path) -> Iterator[str]:
    """HTTPS on a free loopback port serving ``files`` by name (CORS open); yields the base URL.

    The synthetic cameras fetch their frames (~120 MB each) from here: Playwright's request
    interception would push them through its protocol, far too slowly.
    """
    import http.server
    import ssl
    import threading

    from services.web.tls import self_signed, ssl_context

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            path = files.get(self.path.lstrip("/"))
            if path is None:
                self.send_error(404)
                return
            self.send_response(200)
            self.send_header("Access-Control-Allow-Origin", "*")
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(path.stat().st_size))
            self.end_headers()
            with open(path, "rb") as f:
                while chunk := f.read(1 << 20):
                    self.wfile.write(chunk)

        def log_message(self, *args: Any) -> None:
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    tmp.mkdir(parents=True, exist_ok=True)
    cert, key = self_signed(tmp, ["127.0.0.1"])
    ctx: ssl.SSLContext = ssl_context(cert, key)
    srv.socket = ctx.wrap_socket(srv.socket, server_side=True)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    try:
        yield f"https://127.0.0.1:{srv.server_address[1]}"
    finally:
        srv.shutdown()
        srv.server_close()
        t.join(5)

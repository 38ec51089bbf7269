"""``portcas bench web``: camera pages in a real browser and the dashboard under 30 boxes.

Every phase runs the real pieces as processes (router, triangulator, filter, ``portcas web``) and
Debian's Chromium, headless, with a fake camera playing what the virtual box's cameras see
(``services.web.fakecam``, 1280x720 at 30 fps, Y4M 4:2:0):

1. One camera page: ``browser_markers_hz``, the rate at which the gateway publishes that page's
   markers (frames the page segmented), over ``seconds``.
2. Three camera pages at once, the instruments moving (``pose_case``): the instruments run a
   circle (20 mm radius, one turn per 90 frames at 30 fps, ~42 mm/s). Chromium's file camera
   cannot play this (each browser's file starts when its page opens and slows down when the
   machine is busy, so three files never show one scene), so here getUserMedia gives a synthetic
   camera (``_SYNTHETIC_CAMERA``, injected by the bench; the page is served unchanged): I420
   frames of the virtual box's render of that camera, frame k due at wall-clock t0 + k / 30 s in
   all three pages, stamped with that time as a camera stamps its sensor time. The truth of a
   pose at time t is the circle at t - t0. ``browser_pose_error_mm`` is the mean distance of the
   filter's tracking poses to it; ``browser_capture_to_pose_ms`` is the pose received here minus
   its capture time, which the page put on the gateway's clock (same machine), with the capture
   -> markers published (``three_pages_capture_to_markers_ms``) and -> triangulated
   (``three_pages_capture_to_raw_ms``) steps; which frame each page segmented is read back from
   the markers it found, so ``three_pages_frame_time_offset_ms`` checks the pages' capture times
   against the frames' due times; the markers rate of each page (``three_pages_markers_hz``: all
   keep tracking) and the triangulator's error before the filter (``three_pages_raw_error_mm``).
3. Dashboard: ``n_boxes`` synthetic boxes (one process publishing real wire messages: markers of
   3 cameras and poses of 2 instruments at 30 Hz, sim state at 10 Hz, a liveliness token and a
   stats queryable per box) and one dashboard page; ``dashboard_update_ms`` is the age of the
   newest pose when the page has painted an update (p50 / p95), ``dashboard_boxes_shown`` how
   many box cards it drew.

The machine's load matters (the browser segments on the CPU): the JSON carries ``load_avg``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from portcas import wire

log = logging.getLogger("portcas.bench.web")
CAMS = ("cam0", "cam1", "cam2")
ROOT = Path(__file__).resolve().parents[1]


def _pct(a: list[float], q: float) -> float | None:
    return round(float(np.percentile(a, q)), 2) if a else None


def _start_web(pipe: Any, state_dir: Path, *extra: str) -> dict[str, Any]:
    from portcas.session import free_port

    cmd = [
        sys.executable, "-m", "apps.cli", "-q", "web", "--host", "127.0.0.1",
        "--port", str(free_port()), "--public-host", "127.0.0.1", "--state-dir", str(state_dir),
        "--json", "--connect", pipe.endpoint, *extra,
    ]  # fmt: skip
    p = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1")
    )
    pipe.procs.append(("web", p))
    line = p.stdout.readline() if p.stdout else ""
    if not line:
        raise RuntimeError(f"portcas web exited ({p.poll()}) before printing its URLs")
    info: dict[str, Any] = json.loads(line)
    return info


def _pipeline(with_tracking: bool, window_ms: float | None = None) -> Any:
    from apps.launch import Pipeline
    from portcas.session import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pipe = Pipeline(endpoint, time.time_ns())
    pipe.spawn_router()
    if with_tracking:
        w = ["--window-ms", str(window_ms)] if window_ms else []
        pipe.spawn("triangulator", "triangulator", *w, "--connect", endpoint)
        pipe.spawn("filter", "filter", "--connect", endpoint)
    return pipe


def _box_arg() -> list[str]:
    return ["--box", str(ROOT / "portcas" / "data" / "default_box.toml")]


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


def _wrap(d_s: np.ndarray, period_s: float) -> np.ndarray:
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
def _serve_files(files: dict[str, Path], tmp: Path) -> Iterator[str]:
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


def _camera_phase(
    videos: dict[str, Path], cams: tuple[str, ...], seconds: float, warmup_s: float, tmp: Path,
    loop: MovingLoop | None, shots: Path | None,
) -> dict[str, Any]:  # fmt: skip
    """Pages for ``cams``; counts markers per camera and, with ``loop``, poses and latency."""
    from lab.browser import browsers, camera_flags
    from portcas.session import ZenohSettings, session_scope

    with _pipeline(loop is not None, window_ms=17.0) as pipe:
        info = _start_web(pipe, tmp / "state", *_box_arg(), "--no-qr")
        # the synthetic cameras need no camera flags
        flags = [camera_flags(videos[c]) if loop is None else [] for c in cams]
        files = {f"{c}.i420": loop.frames_i420[c] for c in cams} if loop is not None else {}
        with _serve_files(files, tmp / "files") as files_url, browsers(*flags) as launched:
            pages = []
            if loop is not None:
                loop.t0_s = time.time()
            for cam, b in zip(cams, launched, strict=True):
                pg = b.new_page(viewport={"width": 800, "height": 700})
                if loop is not None:
                    pg.add_init_script(loop.init_script(cam, f"{files_url}/{cam}.i420"))
                log.info("opening the camera page of %s", cam)
                pg.goto(info["cameras"][cam])
                pages.append(pg)
            # zenoh callbacks only keep (arrival, payload): decoding there would queue later
            # samples behind it and add to the latencies measured; decoded after the run
            got: dict[str, list[tuple[int, bytes]]] = {"markers": [], "raw": [], "pose": []}
            measuring = [False]

            def keep(kind: str) -> Any:
                def cb(s: Any) -> None:
                    now = time.time_ns()
                    if measuring[0]:
                        got[kind].append((now, s.payload.to_bytes()))

                return cb

            with session_scope(ZenohSettings(connect=(pipe.endpoint,))) as session:
                subs = [
                    session.declare_subscriber(wire.key_markers("box1"), keep("markers")),
                    session.declare_subscriber(wire.key_pose("box1"), keep("pose")),
                    session.declare_subscriber(wire.key_raw("box1"), keep("raw")),
                ]
                log.info("pages %s: warming up %.0f s", ",".join(cams), warmup_s)
                time.sleep(warmup_s)
                measuring[0] = True
                t0 = time.monotonic()
                while time.monotonic() - t0 < seconds:
                    time.sleep(1.0)
                    pipe.check()
                    log.info(
                        "  %.0f/%.0f s: %d markers, %d poses", time.monotonic() - t0, seconds,
                        len(got["markers"]), len(got["pose"]),
                    )  # fmt: skip
                measuring[0] = False
                elapsed = time.monotonic() - t0
                page_states = [
                    pg.evaluate(
                        "({fps: portcasCamera.fps, proc_ms: portcasCamera.procMs,"
                        " link: portcasCamera.link, mode: portcasCamera.mode,"
                        " threshold: portcasCamera.threshold, gl_error: portcasCamera.glError,"
                        " yuv_error: portcasCamera.yuvError, per_frame_ms: portcasCamera.prof,"
                        " time_source: portcasCamera.timeSource, missing: portcasCamera.missing})"
                    )
                    for pg in pages
                ]
                if shots is not None:
                    pages[0].screenshot(path=str(shots / f"bench_camera_{cams[0]}.png"))
                for s in subs:
                    s.undeclare()
    counts = dict.fromkeys(cams, 0)
    marks: dict[str, list[tuple[int, dict[str, np.ndarray]]]] = {c: [] for c in cams}
    lat_ms: dict[str, list[float]] = {"markers": [], "raw": [], "pose": []}
    for now, payload in got["markers"]:
        m = wire.decode(payload, wire.Markers)
        counts[m.cam] = counts.get(m.cam, 0) + 1
        marks.setdefault(m.cam, []).append(
            (m.t_ns, {d.inst: np.asarray(d.uv_px) for d in m.detections})
        )
        lat_ms["markers"].append((now - m.t_ns) / 1e6)
    raws: list[tuple[int, str, np.ndarray, int]] = []
    for now, payload in got["raw"]:
        r = wire.decode(payload, wire.Raw)
        raws.append((r.t_ns, r.inst, np.asarray(r.p_mm), len(r.cameras)))
        lat_ms["raw"].append((now - r.t_ns) / 1e6)
    poses: list[tuple[int, str, np.ndarray]] = []
    statuses: list[str] = []
    for now, payload in got["pose"]:
        pose = wire.decode(payload, wire.Pose)
        statuses.append(pose.status)
        if pose.status == "tracking":
            poses.append((pose.t_ns, pose.inst, np.asarray(pose.p_mm)))
            lat_ms["pose"].append((now - pose.t_ns) / 1e6)
    out: dict[str, Any] = {
        "markers_hz": {c: round(counts[c] / elapsed, 2) for c in cams},
        "pages": dict(zip(cams, page_states, strict=True)),
        "capture_to_markers_ms": {
            "p50": _pct(lat_ms["markers"], 50),
            "p95": _pct(lat_ms["markers"], 95),
        },
    }
    if loop is not None:
        errs: dict[str, list[float]] = {i: [] for i in loop.insts}
        for t_ns, inst, p in poses:
            errs[inst].append(float(np.linalg.norm(p - loop.truth(inst, t_ns / 1e9))))
        allerr = [e for v in errs.values() for e in v]
        raw_all = [float(np.linalg.norm(p - loop.truth(i, t / 1e9))) for t, i, p, _n in raws]
        n_cams = [n for *_x, n in raws]
        out.update(
            pose_error_mm={k: round(float(np.mean(v)), 3) if v else None for k, v in errs.items()},
            pose_error_mean_mm=round(float(np.mean(allerr)), 3) if allerr else None,
            pose_error_p95_mm=_pct(allerr, 95),
            frame_time_offset_ms=frame_time_offsets_ms(loop, marks),
            capture_to_pose_ms={
                "p50": _pct(lat_ms["pose"], 50), "p95": _pct(lat_ms["pose"], 95),
                "n": len(lat_ms["pose"]),
            },
            capture_to_raw_ms={"p50": _pct(lat_ms["raw"], 50), "p95": _pct(lat_ms["raw"], 95)},
            tracking_fraction=round(statuses.count("tracking") / max(1, len(statuses)), 3),
            raw_error_mm=round(float(np.mean(raw_all)), 3) if raw_all else None,
            raw_three_camera_fraction=round(n_cams.count(3) / max(1, len(n_cams)), 3),
        )  # fmt: skip
    return out


def _publish_boxes(endpoint: str, n_boxes: int, seconds: float) -> None:
    """Child process: ``n_boxes`` synthetic boxes publishing real wire messages."""
    import zenoh

    from portcas.session import ZenohSettings, session_scope

    rng = np.random.default_rng(1)
    with session_scope(ZenohSettings(connect=(endpoint,))) as s:
        boxes = [f"bench{k:02d}" for k in range(n_boxes)]
        pubs: dict[str, Any] = {}
        keep = []
        for b in boxes:
            keep.append(s.liveliness().declare_token(wire.key_alive(b, "filter", "synthetic")))
            st = wire.Stats(b, "filter", "synthetic", "bench", os.getpid(), time.time_ns(), {}, {})
            payload = wire.encode(st)
            keep.append(
                s.declare_queryable(
                    wire.key_stats(b, "filter", "synthetic"),
                    lambda q, b=b, p=payload: q.reply(wire.key_stats(b, "filter", "synthetic"), p),
                )
            )
            for cam in CAMS:
                pubs[f"{b}/{cam}"] = s.declare_publisher(wire.key_markers(b, cam))
            for inst in ("left", "right"):
                pubs[f"{b}/{inst}"] = s.declare_publisher(wire.key_pose(b, inst))
            pubs[f"{b}/sim"] = s.declare_publisher(wire.key_sim_state(b))
        del zenoh
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < seconds:
            now = time.time_ns()
            for i, b in enumerate(boxes):
                phase = 2 * np.pi * (k / 90.0 + i / n_boxes)
                tips = {
                    "left": np.array([-20 + 15 * np.cos(phase), 15 * np.sin(phase), 30.0]),
                    "right": np.array([20 + 15 * np.sin(phase), 15 * np.cos(phase), 40.0]),
                }
                for cam in CAMS:
                    dets = tuple(
                        wire.MarkerDetection(inst, rng.uniform(100, 600, 2), 300.0) for inst in tips
                    )
                    m = wire.Markers(b, cam, now, k, 1280, 720, dets, now)
                    pubs[f"{b}/{cam}"].put(wire.encode(m))
                for inst, p in tips.items():
                    pose = wire.Pose(
                        b, inst, now, k, p, np.zeros(3), np.eye(3) * 0.01,
                        np.array([0.0, 0.0, 1.0]), "tracking", now,
                    )  # fmt: skip
                    pubs[f"{b}/{inst}"].put(wire.encode(pose))
                if k % 3 == 0:
                    crit = {"c1": k % 200 > 50, "c2": k % 300 > 120, "c3": False}
                    sim = wire.SimState(b, now, k, k / 30.0, "dissection", crit, 95.0, 1, 0)
                    pubs[f"{b}/sim"].put(wire.encode(sim))
            k += 1
            time.sleep(max(0.0, t0 + k / 30.0 - time.monotonic()))
        for p in pubs.values():
            p.undeclare()
        for x in keep:
            x.undeclare()


def _dashboard_phase(
    n_boxes: int, seconds: float, warmup_s: float, tmp: Path, shots: Path | None
) -> dict[str, Any]:
    from lab.browser import browsers

    with _pipeline(False) as pipe:
        pipe.procs.append(
            (
                "publisher",
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "benchmarks.web",
                        "--publish",
                        pipe.endpoint,
                        "--boxes",
                        str(n_boxes),
                        "--seconds",
                        str(seconds + warmup_s + 300),
                    ],
                ),  # fmt: skip
            )
        )
        info = _start_web(pipe, tmp / "state2", *_box_arg(), "--no-qr")
        with browsers([]) as (browser,):
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(info["dashboard"])
            page.wait_for_function(
                f"() => window.portcasDash && portcasDash.boxes >= {n_boxes}", timeout=30000
            )
            time.sleep(warmup_s)
            page.evaluate(
                "portcasDash.ages_ms.length = portcasDash.render_ms.length ="
                " portcasDash.lag_ms.length = 0"
            )
            n0 = page.evaluate("portcasDash.updates")
            time.sleep(seconds)
            ages = page.evaluate("portcasDash.ages_ms.slice()")
            render_ms = page.evaluate("portcasDash.render_ms.slice()")
            lag_ms = page.evaluate("portcasDash.lag_ms.slice()")
            n1 = page.evaluate("portcasDash.updates")
            shown = page.evaluate("document.querySelectorAll('#grid .box').length")
            if shots is not None:
                page.screenshot(path=str(shots / "bench_dashboard_30_boxes.png"))
            pipe.check()
    return {
        "dashboard_update_ms": {"p50": _pct(ages, 50), "p95": _pct(ages, 95), "n": len(ages)},
        "dashboard_render_ms": {"p50": _pct(render_ms, 50), "p95": _pct(render_ms, 95)},
        "dashboard_push_to_render_ms": {"p50": _pct(lag_ms, 50), "p95": _pct(lag_ms, 95)},
        "dashboard_updates_hz": round((n1 - n0) / seconds, 2),
        "dashboard_boxes_shown": shown,
    }


def run(quick: bool = False, out_dir: Path | None = None) -> dict[str, Any]:
    import tempfile

    from portcas.box import load_box
    from services.web.fakecam import render_camera_video

    seconds, warmup_s, n_boxes = (5.0, 4.0, 30) if quick else (15.0, 6.0, 30)
    box = load_box(None)
    shots = Path(out_dir) if out_dir is not None else None
    with tempfile.TemporaryDirectory(prefix="portcas-bench-web-") as tmp_s:
        tmp = Path(tmp_s)
        log.info("rendering the fake camera videos (1280x720, 30 fps, a moving circle)")
        videos = {}
        videos["cam0"], _tips = render_camera_video(
            box, "cam0", "static", tmp / "cam0.y4m", n_frames=6, fps=30
        )
        loop = render_moving_loop(box, CAMS, tmp)
        log.info("phase 1: one camera page")
        one = _camera_phase(videos, ("cam0",), seconds, warmup_s, tmp, None, shots)
        log.info("phase 2: three camera pages -> triangulator -> filter (moving)")
        three = _camera_phase({}, CAMS, seconds, warmup_s, tmp, loop, shots)
        log.info("phase 3: dashboard with %d boxes publishing", n_boxes)
        dash = _dashboard_phase(n_boxes, seconds, warmup_s, tmp, shots)
    return {
        "browser_markers_hz": one["markers_hz"]["cam0"],
        "browser_pose_error_mm": three["pose_error_mean_mm"],
        "browser_capture_to_pose_ms": three["capture_to_pose_ms"],
        "dashboard_update_ms": dash["dashboard_update_ms"],
        "pose_case": (
            f"moving: circle of 20 mm radius at {loop.speed_mm_s:.0f} mm/s, synthetic cameras in "
            "step with the wall clock, truth at each pose's time"
        ),
        "three_pages_pose_error_p95_mm": three["pose_error_p95_mm"],
        "three_pages_frame_time_offset_ms": three["frame_time_offset_ms"],
        "three_pages_capture_to_markers_ms": three["capture_to_markers_ms"],
        "three_pages_capture_to_raw_ms": three["capture_to_raw_ms"],
        "three_pages_markers_hz": three["markers_hz"],
        "three_pages_pose_error_mm": three["pose_error_mm"],
        "three_pages_tracking_fraction": three["tracking_fraction"],
        "three_pages_raw_error_mm": three["raw_error_mm"],
        "three_pages_raw_three_camera_fraction": three["raw_three_camera_fraction"],
        "one_page": one["pages"]["cam0"],
        "three_pages": three["pages"],
        "dashboard_boxes": n_boxes,
        "dashboard_boxes_shown": dash["dashboard_boxes_shown"],
        "dashboard_updates_hz": dash["dashboard_updates_hz"],
        "dashboard_render_ms": dash["dashboard_render_ms"],
        "dashboard_push_to_render_ms": dash["dashboard_push_to_render_ms"],
        "video": "1280x720 at 30 fps, Y4M 4:2:0, virtual box render of a moving circle",
        "load_avg": [round(x, 2) for x in os.getloadavg()],
        "cpu_count": os.cpu_count(),
    }


def _main() -> None:
    p = argparse.ArgumentParser(description="synthetic boxes for the dashboard benchmark")
    p.add_argument("--publish", metavar="ENDPOINT", required=True)
    p.add_argument("--boxes", type=int, default=30)
    p.add_argument("--seconds", type=float, default=30.0)
    a = p.parse_args()
    _publish_boxes(a.publish, a.boxes, a.seconds)


if __name__ == "__main__":
    _main()

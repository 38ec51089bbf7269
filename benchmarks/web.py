"""``portcas bench web``: camera pages in a real browser and the dashboard under 30 boxes.

Every phase runs the real pieces as processes (router, triangulator, filter, ``portcas web``) and
Debian's Chromium, headless, with a fake camera playing what the virtual box's cameras see
(``services.web.fakecam``, 1280x720 at 30 fps, Y4M 4:2:0):

1. One camera page: ``browser_markers_hz``, the rate at which the gateway publishes that page's
   markers (frames the page segmented) over ``seconds``, per second of the camera's clock (the
   markers' first to last capture time; the camera gives 30 fps, so 30 is the most there is);
   ``browser_markers_hz_wall`` counts them over the bench's wall-clock window instead.
2. Three camera pages at once, the instruments moving (``pose_case``): the instruments run a
   circle (20 mm radius, one turn per 90 frames at 30 fps, ~42 mm/s). Chromium's file camera
   cannot play this (each browser's file starts when its page opens and slows down when the
   machine is busy, so three files never show one scene), so here getUserMedia gives a synthetic
   camera (``lab.synthcam``, injected by the bench; the page is served unchanged): I420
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
from pathlib import Path
from typing import Any

import numpy as np

from lab import synthcam
from portcas import wire

log = logging.getLogger("portcas.bench.web")
CAMS = ("cam0", "cam1", "cam2")
ROOT = Path(__file__).resolve().parents[1]


def _pct(a: list[float], q: float) -> float | None:
    return round(float(np.percentile(a, q)), 2) if a else None


def _capture_rate_hz(t_ns: list[int]) -> float | None:
    """Messages per second between the first and last capture time (None for fewer than 2)."""
    if len(t_ns) < 2:
        return None
    span_s = (max(t_ns) - min(t_ns)) / 1e9
    return round((len(t_ns) - 1) / span_s, 2) if span_s > 0 else None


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


def _camera_phase(
    videos: dict[str, Path], cams: tuple[str, ...], seconds: float, warmup_s: float, tmp: Path,
    loop: synthcam.MovingLoop | None, shots: Path | None,
) -> dict[str, Any]:  # fmt: skip
    """Pages for ``cams``; counts markers per camera and, with ``loop``, poses and latency."""
    from lab.browser import browsers, camera_flags
    from portcas.session import ZenohSettings, session_scope

    with _pipeline(loop is not None, window_ms=17.0) as pipe:
        info = _start_web(pipe, tmp / "state", *_box_arg(), "--no-qr")
        # the synthetic cameras need no camera flags
        flags = [camera_flags(videos[c]) if loop is None else [] for c in cams]
        files = {f"{c}.i420": loop.frames_i420[c] for c in cams} if loop is not None else {}
        with synthcam.serve_files(files, tmp / "files") as files_url, browsers(*flags) as launched:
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
        # published markers per second of the camera's own clock (first to last capture time):
        # the wall-clock count over the window also counts the window's edges
        "markers_hz": {c: _capture_rate_hz([t for t, _uv in marks[c]]) for c in cams},
        "markers_hz_wall": {c: round(counts[c] / elapsed, 2) for c in cams},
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
            frame_time_offset_ms=synthcam.frame_time_offsets_ms(loop, marks),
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
            for i, b in enumerate(boxes):
                # stamped per box as it publishes: a box's filter stamps its own poses, and one
                # stamp for all 30 boxes would count this process's own lateness as the page's
                now = time.time_ns()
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
                    t_ns = time.time_ns()
                    pose = wire.Pose(
                        b, inst, t_ns, k, p, np.zeros(3), np.eye(3) * 0.01,
                        np.array([0.0, 0.0, 1.0]), "tracking", t_ns,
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
        loop = synthcam.render_moving_loop(box, CAMS, tmp)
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
        "browser_markers_hz_wall": one["markers_hz_wall"]["cam0"],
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

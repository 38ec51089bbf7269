"""Three camera pages in real browsers -> gateway -> triangulator -> filter -> pose; the dashboard.

Each Chromium gets a synthetic camera (``lab.synthcam``) showing what one camera of the virtual
box sees while both instruments move along circles (10 mm radius at ~31 mm/s, 15 fps), all three
pages in step with the wall clock, so the truth at each pose's time is known. The pages segment
in the browser, the gateway publishes their markers, and the filtered tips must lie within 1 mm
of the truth at each pose's time. The dashboard, in a fourth
page, must show the live box: its text, and in a screenshot the tips drawn in the instruments'
colours. Screenshots land in ``$PORTCAS_WEB_SCREENSHOTS`` (default: the test's tmp dir).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from apps.launch import Pipeline
from lab import synthcam
from portcas import wire
from portcas.box import load_box
from portcas.session import ZenohSettings, free_port, session_scope
from tests.web.browser import browsers, chromium_path

pytestmark = [pytest.mark.slow, pytest.mark.zenoh]
CAMS = ("cam0", "cam1", "cam2")


def _shots(tmp_path: Path) -> Path:
    d = Path(os.environ.get("PORTCAS_WEB_SCREENSHOTS", tmp_path))
    d.mkdir(parents=True, exist_ok=True)
    return d


def start_web(pipe: Pipeline, state_dir: Path, extra: tuple[str, ...] = ()) -> dict[str, Any]:
    """Start ``portcas web`` in ``pipe`` and return what it prints with ``--json``."""
    port = free_port()
    cmd = [
        sys.executable, "-m", "apps.cli", "-q", "web", "--box",
        str(Path(__file__).parents[2] / "portcas" / "data" / "default_box.toml"),
        "--host", "127.0.0.1", "--port", str(port), "--public-host", "127.0.0.1",
        "--state-dir", str(state_dir), "--json", "--connect", pipe.endpoint, *extra,
    ]  # fmt: skip
    p = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, env=dict(os.environ, PYTHONUNBUFFERED="1"), text=True
    )
    pipe.procs.append(("web", p))  # type: ignore[arg-type]
    line = p.stdout.readline() if p.stdout else ""
    if not line:
        raise RuntimeError(f"portcas web exited ({p.poll()}) before printing its URLs")
    info: dict[str, Any] = json.loads(line)
    return info


def test_three_camera_pages_track_within_1_mm_and_the_dashboard_shows_the_box(
    tmp_path: Path,
) -> None:
    chromium_path()  # skips, saying why, without Debian's chromium
    box = load_box(None)
    # 15 fps keeps three browsers within this machine's two cores
    loop = synthcam.render_moving_loop(box, CAMS, tmp_path, fps=15, n_frames=30, radius_mm=10.0)
    shots = _shots(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Pipeline(endpoint, time.time_ns()) as pipe:
        pipe.spawn_router()
        # free-running fake cameras at 15 fps: group frames within half their period
        pipe.spawn("triangulator", "triangulator", "--window-ms", "33", "--connect", endpoint)
        pipe.spawn("filter", "filter", "--connect", endpoint)
        info = start_web(pipe, tmp_path / "state")
        files = {f"{c}.i420": loop.frames_i420[c] for c in CAMS}
        with (
            synthcam.serve_files(files, tmp_path / "files") as files_url,
            browsers(*([] for _ in CAMS)) as launched,
        ):
            pages = {}
            loop.t0_s = time.time()
            for cam, browser in zip(CAMS, launched, strict=True):
                page = browser.new_page(viewport={"width": 800, "height": 700})
                page.add_init_script(loop.init_script(cam, f"{files_url}/{cam}.i420"))
                page.goto(info["cameras"][cam])
                pages[cam] = (browser, page)
            poses: dict[str, list[float]] = {"left": [], "right": []}
            cams_used: set[tuple[str, ...]] = set()
            with session_scope(ZenohSettings(connect=(endpoint,))) as session:
                statuses: list[tuple[float, str, str]] = []

                def on_pose(s: Any) -> None:
                    p = wire.decode(s.payload.to_bytes(), wire.Pose)
                    statuses.append((time.monotonic(), p.inst, p.status))
                    if p.status == "tracking":
                        err = np.linalg.norm(p.p_mm - loop.truth(p.inst, p.t_ns / 1e9))
                        poses[p.inst].append(float(err))

                def on_raw(s: Any) -> None:
                    cams_used.add(wire.decode(s.payload.to_bytes(), wire.Raw).cameras)

                subs = [
                    session.declare_subscriber(wire.key_pose("box1"), on_pose),
                    session.declare_subscriber(wire.key_raw("box1"), on_raw),
                ]
                deadline = time.monotonic() + 90

                def sent() -> int:
                    return min(int(pg.evaluate("portcasCamera.sent")) for _b, pg in pages.values())

                while time.monotonic() < deadline and (
                    min(len(v) for v in poses.values()) < 60 or sent() <= 20
                ):
                    time.sleep(0.5)
                    pipe.check()
                states = {
                    cam: pg.evaluate(
                        "({link: portcasCamera.link, mode: portcasCamera.mode, sent: portcasCamera.sent,"
                        " fps: portcasCamera.fps, missing: portcasCamera.missing,"
                        " ts: portcasCamera.timeSource, off: portcasCamera.offsetMs,"
                        " threshold: portcasCamera.threshold})"
                    )
                    for cam, (_b, pg) in pages.items()
                }
                pages["cam1"][1].screenshot(path=str(shots / "camera_cam1.png"))
                # the dashboard, in the first browser
                dash = pages["cam0"][0].new_page(viewport={"width": 1000, "height": 600})
                dash.goto(info["dashboard"])
                dash.wait_for_function(
                    "() => document.querySelector('[data-box=box1] .tips')?.textContent.includes('tracking')",
                    timeout=20000,
                )
                time.sleep(1.0)
                text = dash.inner_text("[data-box=box1]")
                dash.screenshot(path=str(shots / "dashboard.png"))
                top = dash.locator("[data-box=box1] canvas.top").screenshot()
                for s in subs:
                    s.undeclare()
    for cam, st in states.items():
        assert st["link"] == "connected" and st["mode"] == "segmenting in page", (cam, st)
        assert st["sent"] > 20 and st["ts"] == "capture", (cam, st)
        # Chromium's camera frames are I420: thresholded as they come (no RGB conversion)
        assert st["threshold"] == "camera I420 table", (cam, st)
    assert any(len(c) == 3 for c in cams_used), (
        f"no triangulation used all three pages: {cams_used}"
    )
    for inst, ps in poses.items():
        assert len(ps) >= 60, f"{inst}: only {len(ps)} tracking poses"
        err = np.array(ps[-60:])
        assert err.mean() < 1.0, f"{inst}: mean error {err.mean():.3f} mm (moving)"
    for word in ("cam0", "cam1", "cam2", "sees left, right", "triangulator", "filter", "web"):
        assert word in text, f"dashboard lacks {word!r}:\n{text}"
    import cv2

    img = cv2.imdecode(np.frombuffer(top, np.uint8), cv2.IMREAD_COLOR)
    # the tips drawn in the instruments' colours (left #28c83c green, right #285adc blue)
    green = np.all(np.abs(img.astype(int) - (0x3C, 0xC8, 0x28)) < 30, axis=2).sum()
    blue = np.all(np.abs(img.astype(int) - (0xDC, 0x5A, 0x28)) < 30, axis=2).sum()
    assert green > 20 and blue > 20, (green, blue)

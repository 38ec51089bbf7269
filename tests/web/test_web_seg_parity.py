"""The in-page segmenter (static/seg.js) in a real browser against the Python segmenter.

Same frames (rendered by the virtual box, passed to the page pixel for pixel), same box file,
both thresholds the page has (the WebGL2 shader and the JS lookup table give identical results):
both find the same markers, with centroids within 0.1 px: clean discs resolved in the page,
markers cut by a shaft resolved by the gateway's fit of the outlines the page sends (most markers
in cam1 and cam2 of the default box are cut by a shaft on the reach trajectory).
"""

from __future__ import annotations

import base64
import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from libs.segmentation.core import Segmenter, fit_partial_marker
from libs.virtualscene.render import VirtualCamera
from libs.virtualscene.trajectory import parse_trajectory
from portcas.box import Box, load_box
from services.web import core
from tests.web.browser import chromium

STATIC = Path(__file__).parents[2] / "services" / "web" / "static"
pytestmark = pytest.mark.slow


def _frames() -> list[tuple[str, np.ndarray]]:
    box = load_box(None)
    traj = parse_trajectory("reach", box)
    out = []
    for cam_id in ("cam0", "cam1", "cam2"):
        cam = box.camera(cam_id)
        vc = VirtualCamera(cam, box, seed=3)
        for t_s in (0.4, 1.3, 2.9, 4.6):
            out.append((cam_id, vc.render(traj.tips_at(t_s))))
    return out


def _scene() -> tuple[Box, list[tuple[str, np.ndarray]], dict[str, Any]]:
    """The default box, the frames both segmenters see, and cam0's page configuration."""
    box = load_box(None)
    return box, _frames(), core.page_config(box, "cam0", {})


@contextlib.contextmanager
def _seg_page() -> Iterator[Any]:
    """A blank page in Chromium with seg.js loaded."""
    with chromium() as browser:
        page = browser.new_page()
        page.set_content("<html><body></body></html>")
        page.add_script_tag(path=str(STATIC / "seg.js"))
        yield page


def _compare(box: Any, cam_id: str, js: dict[str, Any], bgr: np.ndarray) -> int:
    """Page result ``js`` (markers + blobs the gateway fits) vs the Python segmenter on ``bgr``.

    Returns how many of the markers Python found were cut by a shaft or the border (occluded).
    """
    h, w = bgr.shape[:2]
    model = box.camera(cam_id).model
    py = Segmenter.for_instruments(box.instruments, camera_model=model)
    ref = {d.inst: d for d in py.process(bgr)}
    blobs = core.parse_blobs(js["blobs"], ("left", "right"), w, h)
    fitted = core.resolve_blobs(blobs, lambda o, a, m=model: fit_partial_marker(o, a, m), w, h)
    got = {d["inst"]: np.array(d["uv_px"]) for d in js["markers"]}
    got.update({d.inst: d.uv_px for d in fitted if d.inst not in got})
    assert set(got) == set(ref) == {"left", "right"}, (
        f"{cam_id}: page {sorted(got)} vs python {sorted(ref)}"
    )
    for inst, d in ref.items():
        err = float(np.hypot(*(got[inst] - d.uv_px)))
        assert err <= 0.1, f"{cam_id} {inst}: page {got[inst]} vs python {d.uv_px}"
    return sum(d.occluded for d in ref.values())


def test_page_centroids_match_the_python_segmenter_within_0_1_px() -> None:
    box, frames, cfg = _scene()
    with _seg_page() as page:
        page.evaluate(
            f"window.seg = new PortcasSeg.Segmenter({json.dumps(cfg)});"
            f"window.gl = new PortcasSeg.GlThreshold({json.dumps(cfg['colours'])});"
        )
        assert page.evaluate(f"PortcasSeg.glSelfTest(gl, {json.dumps(cfg['colours'])})")
        compared = occluded = 0
        for cam_id, bgr in frames:
            rgba = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGBA)
            h, w = rgba.shape[:2]
            b64 = base64.b64encode(rgba.tobytes()).decode()
            js, js_gl = page.evaluate(
                """([b64, w, h]) => {
                    const bin = atob(b64); const a = new Uint8Array(bin.length);
                    for (let i = 0; i < bin.length; i++) a[i] = bin.charCodeAt(i);
                    const lut = seg.process(a, w, h);
                    const img = new ImageData(new Uint8ClampedArray(a.buffer), w, h);
                    const viaGl = seg.processBits(gl.run(img, w, h), w, h);
                    return [lut, viaGl];
                }""",
                [b64, w, h],
            )
            assert js_gl == js, f"{cam_id}: the WebGL2 threshold and the lookup table disagree"
            occluded += _compare(box, cam_id, js, bgr)
            compared += 2
        assert compared == 24 and occluded >= 12


def test_camera_yuv_path_equals_the_rgba_path_and_the_python_segmenter() -> None:
    """The camera path: I420 planes through the table built from the browser's own conversion.

    The page never converts camera frames to RGB; what it finds must equal what it would find on
    the RGBA the browser makes of the same frame (drawImage, VideoFrame.copyTo), and that RGBA
    through the Python segmenter gives the same centroids within 0.1 px.
    """
    box, frames, cfg = _scene()
    with _seg_page() as page:
        page.evaluate(
            f"""async () => {{
                window.seg = new PortcasSeg.Segmenter({json.dumps(cfg)});
                window.yuvSeg = new PortcasSeg.Segmenter({json.dumps(cfg)}, false);
                window.frames = new PortcasSeg.YuvFrames();
            }}"""
        )
        compared = 0
        for n, (cam_id, bgr) in enumerate(frames):
            i420 = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420)
            h, w = bgr.shape[:2]
            want_rgba = n % 3 == 0  # the RGBA back to Python for a third of the frames
            res = page.evaluate(
                """async ([b64, w, h, wantRgba]) => {
                    const bin = atob(b64); const a = new Uint8Array(bin.length);
                    for (let i = 0; i < bin.length; i++) a[i] = bin.charCodeAt(i);
                    const f = new VideoFrame(a, {format: "I420", codedWidth: w, codedHeight: h,
                        timestamp: 0});
                    if (!window.ylut)
                        window.ylut = await PortcasSeg.buildYuvLut(seg.colours, f.colorSpace.toJSON());
                    const test = await PortcasSeg.YuvFrames.selfTest(f, ylut, seg.colours);
                    const planes = await frames.read(f);
                    const viaYuv = yuvSeg.processYuv(planes, ylut, w, h);
                    const rgba = new Uint8Array(w * h * 4);
                    await f.copyTo(rgba, {format: "RGBA"});
                    f.close();
                    const viaRgba = seg.process(rgba, w, h);
                    let out = "";
                    if (wantRgba) {
                        for (let i = 0; i < rgba.length; i += 0x8000)
                            out += String.fromCharCode.apply(null, rgba.subarray(i, i + 0x8000));
                        out = btoa(out);
                    }
                    return {test, viaYuv, viaRgba, rgba: out};
                }""",
                [base64.b64encode(i420.tobytes()).decode(), w, h, want_rgba],
            )
            assert res["test"] and res["test"]["hits"] > 500, f"{cam_id}: YUV table self-test"
            assert res["viaYuv"] == res["viaRgba"], f"{cam_id}: YUV and RGBA paths disagree"
            if not want_rgba:
                continue
            rgba = np.frombuffer(base64.b64decode(res["rgba"]), np.uint8).reshape(h, w, 4)
            _compare(box, cam_id, res["viaYuv"], cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGR))
            compared += 2
        assert compared == 8

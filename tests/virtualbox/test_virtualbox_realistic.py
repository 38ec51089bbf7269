"""The phone renderer: motion blur, rolling shutter, lens path, torch highlights, JPEG, drift."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from libs.segmentation.core import Segmenter, SegmenterConfig
from libs.virtualscene.realistic import RealisticCamera
from portcas.box import Box, scenario_box
from portcas.capture import CaptureSettings

START_MM = np.array([-20.0, 0.0, 25.0])
PARK = {"right": np.array([60.0, 60.0, 80.0])}


def _box(**capture: object) -> Box:
    """The realistic default box with cam0's capture replaced (others keep theirs)."""
    box = scenario_box("realistic")
    cams = list(box.cameras)
    cams[0] = dataclasses.replace(cams[0], capture=CaptureSettings(**capture))  # type: ignore[arg-type]
    return box.with_cameras(cams)


def _moving(v_mm_s: np.ndarray, start: np.ndarray = START_MM):  # type: ignore[no-untyped-def]
    return lambda t: {"left": start + v_mm_s * t, **PARK}


def _left(box: Box, frame: np.ndarray):  # type: ignore[no-untyped-def]
    seg = Segmenter.for_instruments(box.instruments, SegmenterConfig(use_roi=False), None)
    dets = [d for d in seg.process(frame) if d.inst == "left"]
    assert len(dets) == 1
    return dets[0]


def _mask_axes(frame: np.ndarray, box: Box) -> tuple[float, float]:
    """Major and minor std (px) of the left marker's colour mask."""
    import cv2

    inst = box.instrument("left")
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, np.array(inst.marker_hsv_low), np.array(inst.marker_hsv_high))
    ys, xs = np.nonzero(mask)
    ev = np.linalg.eigvalsh(np.cov(np.stack([xs, ys])))
    return float(np.sqrt(ev[1])), float(np.sqrt(ev[0]))


def test_rolling_shutter_puts_the_marker_where_it_was_at_its_row_time() -> None:
    """A 16 ms readout images a moving marker at its row's instant, not the frame's."""
    box = _box(readout_ms=16.0)
    cam = box.camera("cam0")
    v = np.array([150.0, 0.0, 0.0])
    start = np.array([-20.0, -60.0, 40.0])  # near the top of cam0's image (row ~180)
    phone = RealisticCamera(cam, box, seed=1, supersample=2)
    det = _left(box, phone.render_at(_moving(v, start), 0.0))
    row = det.uv_px[1]
    t_row = (row / (cam.height_px - 1) - 0.5) * 16e-3
    at_row = cam.project_box((start + v * t_row)[None])[0]
    at_frame = cam.project_box(start[None])[0]
    assert np.linalg.norm(det.uv_px - at_row) < 0.5
    assert np.linalg.norm(at_row - at_frame) > 1.5  # the effect is there to be measured


def test_exposure_blurs_a_moving_marker_along_its_motion() -> None:
    """8 ms exposure smears a moving marker along its motion (a uniform smear of length L adds
    L^2 / 12 to the blob's variance along it); a still one stays round."""
    box = _box(exposure_ms=8.0)
    cam = box.camera("cam0")
    v = np.array([0.0, 0.0, 300.0])
    phone = RealisticCamera(cam, box, seed=2, supersample=2)
    still = phone.render_at(_moving(np.zeros(3)), 0.0)
    moving = phone.render_at(_moving(v), 0.0)
    ends = cam.project_box(np.stack([START_MM - v * 4e-3, START_MM + v * 4e-3]))
    smear_px = float(np.linalg.norm(ends[1] - ends[0]))
    major_s, minor_s = _mask_axes(still, box)
    major_m, minor_m = _mask_axes(moving, box)
    assert major_s / minor_s < 1.1
    assert major_m**2 - major_s**2 == pytest.approx(smear_px**2 / 12, rel=0.4)
    assert abs(minor_m - minor_s) < 0.5


def test_still_marker_lands_on_the_lens_model_through_the_forward_path() -> None:
    """With distortion, a still marker's centroid is within 0.3 px of the model's projection."""
    box = _box()
    for cam in box.cameras[:1]:
        phone = RealisticCamera(cam, box, seed=3, supersample=3)
        for p in (START_MM, np.array([35.0, -30.0, 5.0])):
            det = _left(box, phone.render_at(_moving(np.zeros(3), p), 0.0))
            assert np.linalg.norm(det.uv_px - cam.project_box(p[None])[0]) < 0.3


def test_torches_put_highlights_on_the_markers() -> None:
    """With the phones' flashlights on, markers get brighter with a specular highlight."""
    off = _box(flashlight=False)
    on = _box(flashlight=True)
    # The other phones' torches stay on in ``on`` only.
    off = off.with_cameras([dataclasses.replace(c, capture=CaptureSettings()) for c in off.cameras])
    peaks = []
    for box in (off, on):
        cam = box.camera("cam0")
        frame = RealisticCamera(cam, box, seed=4, supersample=2).render_at(
            _moving(np.zeros(3)), 0.0
        )
        det = _left(box, frame)
        u, v = np.round(det.uv_px).astype(int)
        patch = frame[v - 12 : v + 13, u - 12 : u + 13].astype(np.float64)
        peaks.append(patch.min(axis=2).max())  # white-ish highlight: all channels high
    assert peaks[1] > peaks[0] + 40


def test_jpeg_and_drift_change_the_frame_over_time() -> None:
    """JPEG at the set quality and slow exposure/white-balance drift alter what the phone sends."""
    box = _box(jpeg_quality=60, exposure_drift=0.05, white_balance_drift=0.04)
    phone = RealisticCamera(box.camera("cam0"), box, seed=5, supersample=1)
    still = _moving(np.zeros(3))
    raw = phone.render_raw_at(still, 0.0)
    sent = phone.render_at(still, 0.0)
    assert phone.encode(raw)[:2] == b"\xff\xd8"
    assert 0.5 < float(np.abs(sent.astype(float) - raw).mean()) < 8.0
    gains = np.array([phone.gains(t) for t in np.linspace(0.0, 12.0, 49)])
    assert gains.std(axis=0).min() > 0.01
    assert np.all(np.abs(gains - 1.0) <= 0.05 * 1.04 + 0.04 + 1e-9)


def test_live_phone_cheap_path_puts_moving_markers_where_a_whole_frame_trace_does() -> None:
    """render_at (cached background, patches, block JPEG) vs every pixel traced + whole JPEG."""
    from libs.virtualscene.trajectory import parse_trajectory

    box = scenario_box("realistic")
    traj = parse_trajectory("reach", box)
    ts = np.arange(0.0, traj.period_s, 0.01)
    speed = (
        np.array(
            [
                np.linalg.norm(traj.tips_at(t + 5e-3)["left"] - traj.tips_at(t - 5e-3)["left"])
                for t in ts
            ]
        )
        / 1e-2
    )
    fastest = float(ts[int(np.argmax(speed))])
    assert speed.max() > 140.0  # mm/s: the frames below are taken during the fastest reach
    for cam_id, t_s in (("cam0", fastest), ("cam2", fastest + 1.0 / 30.0)):
        cam = box.camera(cam_id)
        cheap = RealisticCamera(cam, box, seed=3, supersample=1)
        full = RealisticCamera(cam, box, seed=3, supersample=1)
        seg = Segmenter.for_instruments(box.instruments, SegmenterConfig(use_roi=False), cam.model)
        got = {d.inst: d.uv_px for d in seg.process(cheap.render_at(traj.tips_at, t_s))}
        ref = {d.inst: d.uv_px for d in seg.process(full.render_full_at(traj.tips_at, t_s))}
        assert set(got) == set(ref) == {"left", "right"}
        for inst in ref:
            assert np.all(np.abs(got[inst] - ref[inst]) <= 0.05), (cam_id, inst)

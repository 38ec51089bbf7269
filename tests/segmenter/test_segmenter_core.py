"""Segmenter core on frames rendered by the virtual box."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from libs.segmentation.core import ColourRange, Segmenter, SegmenterConfig, hsv_mask
from libs.virtualscene.render import Distractor, VirtualCamera
from libs.virtualscene.trajectory import parse_trajectory
from portcas.box import Box, Instrument, load_box


@pytest.fixture(scope="module")
def box() -> Box:
    return load_box()


@pytest.fixture(scope="module")
def cam0(box: Box) -> VirtualCamera:
    """cam0 with hair-thin shafts, so markers are never occluded."""
    return VirtualCamera(box.camera("cam0"), box, seed=3, shaft_diameter_mm=0.1)


def _errors(seg: Segmenter, vc: VirtualCamera, tips: dict[str, np.ndarray]) -> dict[str, float]:
    found = {d.inst: d.uv_px for d in seg.process(vc.render(tips))}
    truth = vc.project_tips(tips)
    return {k: float(np.hypot(*(found[k] - truth[k]))) for k in truth if k in found}


def test_centroid_matches_projected_truth_on_the_grid_in_every_camera(
    box: Box, cam0: VirtualCamera
) -> None:
    """Full-frame centroids of both markers over the 5x5 grid are within 0.4 px (mean < 0.25 px)."""
    traj = parse_trajectory("grid", box)
    errs = []
    for cam in box.cameras:
        vc = cam0 if cam.id == "cam0" else VirtualCamera(cam, box, seed=5, shaft_diameter_mm=0.1)
        seg = Segmenter.for_instruments(box.instruments, SegmenterConfig(use_roi=False))
        for k in range(0, 25, 2):
            e = _errors(seg, vc, traj.tips_at(k + 0.1))
            assert set(e) == {"left", "right"}, f"{cam.id} t={k}: found only {sorted(e)}"
            errs += e.values()
    assert max(errs) < 0.4
    assert float(np.mean(errs)) < 0.25


def test_red_marker_is_found_across_the_hue_wrap(box: Box) -> None:
    """A red marker (hue near 0/179) is segmented whole only when its range wraps through 0."""
    red = Instrument(
        "left", box.instrument("left").port_mm, 8.0, (215, 38, 42), (170, 90, 50), (10, 255, 255)
    )
    red_box = dataclasses.replace(box, instruments=(red,))
    vc = VirtualCamera(red_box.camera("cam0"), red_box, seed=1, shaft_diameter_mm=0.1)
    tips = {"left": np.array([0.0, 0.0, 20.0])}
    img = vc.render(tips)
    truth = vc.project_tips(tips)["left"]
    wrap = ColourRange("left", (170, 90, 50), (10, 255, 255))
    assert wrap.wraps
    seg = Segmenter([wrap], SegmenterConfig(use_roi=False))
    (det,) = seg.process(img)
    assert np.hypot(*(det.uv_px - truth)) < 0.3
    import cv2

    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    whole = hsv_mask(hsv, wrap) > 0
    upper_only = hsv_mask(hsv, ColourRange("left", (170, 90, 50), (179, 255, 255))) > 0
    lower_only = hsv_mask(hsv, ColourRange("left", (0, 90, 50), (10, 255, 255))) > 0
    assert whole.sum() > 0.9 * det.area_px
    assert upper_only.sum() < 0.8 * whole.sum() and lower_only.sum() < 0.8 * whole.sum()


def test_long_stripe_of_marker_colour_is_rejected(box: Box) -> None:
    """A stripe in the left marker's colour is never reported; the real marker still is."""
    cam = box.camera("cam0")
    stripe = Distractor(
        box.instrument("left").marker_rgb, (300.0, 500.0), "stripe", 14.0, 300.0, 20.0
    )
    vc = VirtualCamera(cam, box, seed=2, shaft_diameter_mm=0.1, distractor=stripe)
    seg = Segmenter.for_instruments(box.instruments, SegmenterConfig(use_roi=False))
    assert [d.inst for d in seg.process(vc.render({}))] == []
    tips = {"left": np.array([-20.0, 10.0, 10.0])}
    e = _errors(seg, vc, tips)
    assert e["left"] < 0.4


def test_blob_outside_the_area_limits_is_rejected(box: Box, cam0: VirtualCamera) -> None:
    """The same marker is dropped when max_area_px is below its area or min_area_px above it."""
    tips = {"left": np.array([0.0, 0.0, 20.0])}
    img = cam0.render(tips)
    (det,) = Segmenter.for_instruments(box.instruments[:1], SegmenterConfig(use_roi=False)).process(
        img
    )
    small = SegmenterConfig(use_roi=False, max_area_px=det.area_px * 0.8)
    large = SegmenterConfig(use_roi=False, min_area_px=det.area_px * 1.2)
    assert Segmenter.for_instruments(box.instruments[:1], small).process(img) == []
    assert Segmenter.for_instruments(box.instruments[:1], large).process(img) == []


def test_roi_tracking_follows_a_moving_marker_and_falls_back_when_lost(
    box: Box, cam0: VirtualCamera
) -> None:
    """On a 100 mm/s circle the ROI path finds the markers; a vanished marker triggers full search."""
    traj = parse_trajectory("circle", box)
    seg = Segmenter.for_instruments(box.instruments, SegmenterConfig(use_roi=True))
    errs = []
    for k in range(40):
        e = _errors(seg, cam0, traj.tips_at(k / 30.0))
        assert set(e) == {"left", "right"}
        errs += e.values()
    assert max(errs) < 0.4
    assert seg.full_searches == 1
    assert seg.roi_hits == 2 * 39
    # The left marker disappears, then reappears far from where it was lost.
    tips = traj.tips_at(40 / 30.0)
    assert [d.inst for d in seg.process(cam0.render({"right": tips["right"]}))] == ["right"]
    assert seg.state["left"].misses == 1
    far = {"left": tips["left"] + np.array([40.0, 30.0, 0.0]), "right": tips["right"]}
    before = seg.full_searches
    e = _errors(seg, cam0, far)
    assert e["left"] < 0.4
    assert seg.full_searches > before


def test_shaft_in_front_of_a_marker_hides_it(box: Box) -> None:
    """cam1 looks along the left shaft: a 5 mm shaft hides a third of the marker, a 10 mm one all."""
    import cv2

    cam = box.camera("cam1")
    tips = {"left": np.array([-15.0, -15.0, 10.0])}
    colour = ColourRange.from_instrument(box.instrument("left"))
    areas = {}
    for shaft_mm in (0.1, 5.0, 10.0):
        vc = VirtualCamera(cam, box, seed=1, shaft_diameter_mm=shaft_mm)
        img = vc.render(tips)
        areas[shaft_mm] = int((hsv_mask(cv2.cvtColor(img, cv2.COLOR_BGR2HSV), colour) > 0).sum())
        dets = Segmenter.for_instruments(
            box.instruments[:1], SegmenterConfig(use_roi=False), cam.model
        ).process(img)
        strict = SegmenterConfig(use_roi=False, fit_occluded=False)
        strict_dets = Segmenter.for_instruments(box.instruments[:1], strict).process(img)
        truth = vc.project_tips(tips)["left"]
        if shaft_mm == 0.1:
            assert len(dets) == 1 and not dets[0].occluded
            assert np.hypot(*(dets[0].uv_px - truth)) < 0.4
        elif shaft_mm == 5.0:
            # The crescent fails the shape test; its outer arc still gives the centre.
            assert strict_dets == []
            assert len(dets) == 1 and dets[0].occluded
            assert np.hypot(*(dets[0].uv_px - truth)) < 0.6
        else:
            assert dets == [] and strict_dets == []
    assert areas[5.0] < 0.75 * areas[0.1]
    assert areas[10.0] < 0.2 * areas[0.1]


def test_marker_cut_by_the_image_border_is_centred_from_its_arc(
    box: Box, cam0: VirtualCamera
) -> None:
    """A marker cut by the image border is found at its true centre from its outline's arc."""
    cam = box.camera("cam0")
    # Slide a tip sideways until its projection sits 8 px inside the left image border.
    tip = np.array([0.0, 0.0, 20.0])
    ray = cam.rays_box(np.array([[8.0, 360.0]]))[0]
    depth = float(np.linalg.norm(tip - cam.pose.position_mm))
    tip = cam.pose.position_mm + ray * depth
    tips = {"left": tip}
    img = cam0.render(tips)
    truth = cam0.project_tips(tips)["left"]
    assert 7.0 < truth[0] < 9.0
    cfg = SegmenterConfig(use_roi=False)
    (det,) = Segmenter.for_instruments(box.instruments[:1], cfg, cam.model).process(img)
    assert det.occluded
    assert np.hypot(*(det.uv_px - truth)) < 0.6
    # In pixels the outline near the edge is an ellipse (and the lens bends it), so a circle fit
    # without the camera model is off by pixels or finds no circle at all.
    flat = Segmenter.for_instruments(box.instruments[:1], cfg).process(img)
    assert not flat or np.hypot(*(flat[0].uv_px - truth)) > 1.0


def test_markers_behind_shafts_are_recovered_along_a_trajectory(box: Box) -> None:
    """cam1 sees the left marker past its own shaft on every reach frame, within 0.6 px."""
    cam = box.camera("cam1")
    vc = VirtualCamera(cam, box, seed=4)
    traj = parse_trajectory("reach", box)
    seg = Segmenter.for_instruments(box.instruments, SegmenterConfig(), cam.model)
    errs, occluded = [], 0
    for t in np.linspace(0.0, traj.period_s, 16, endpoint=False):
        tips = traj.tips_at(t)
        dets = {d.inst: d for d in seg.process(vc.render(tips))}
        assert "left" in dets, f"t = {t:.2f} s"
        occluded += dets["left"].occluded
        errs.append(float(np.hypot(*(dets["left"].uv_px - vc.project_tips(tips)["left"]))))
    assert occluded >= 12  # the shaft really is in the way
    assert max(errs) < 0.6


def test_outline_rays_from_the_table_equal_the_camera_models(box: Box) -> None:
    """The cone fit's whole-pixel ray table gives the model's rays (and refuses other points)."""
    from libs.segmentation.core import _RayTable

    model = box.camera("cam1").model
    table = _RayTable(model)
    rng = np.random.default_rng(5)
    pts = np.column_stack(
        [rng.integers(0, model.width_px, 300), rng.integers(0, model.height_px, 300)]
    ).astype(np.float64)
    rays = table.rays(pts)
    assert rays is not None
    np.testing.assert_allclose(rays, model.pixel_to_ray(pts), rtol=0, atol=1e-12)
    assert table.rays(pts + 0.5) is None  # not whole pixels
    assert table.rays(np.array([[model.width_px, 0.0]])) is None  # outside the image
    # Made whole before the first frame: the same rays as tile by tile on first use.
    lazy = table.table.copy()
    whole = _RayTable(model)
    whole.fill_all()
    assert whole.done.all()
    done = np.repeat(np.repeat(table.done, _RayTable.TILE, 0), _RayTable.TILE, 1)
    done = done[: model.height_px, : model.width_px]
    assert done.any() and not done.all()
    assert np.array_equal(whole.table[done], lazy[done])


def test_the_cone_fits_small_solves_equal_numpys(box: Box) -> None:
    """The cone fit's written-out 3x3 solve and its table pixel size match numpy and the model."""
    from libs.segmentation.core import _RayTable, _solve3

    rng = np.random.default_rng(11)
    for _ in range(200):
        m = rng.normal(size=(3, 3))
        m = m @ m.T + 0.1 * np.eye(3)  # a normal-equations matrix
        y = rng.normal(size=3)
        x = _solve3(m, y)
        assert x is not None
        np.testing.assert_allclose(x, np.linalg.solve(m, y), rtol=1e-9, atol=1e-12)
    assert _solve3(np.ones((3, 3)), np.ones(3)) is None  # singular
    model = box.camera("cam1").model
    table = _RayTable(model)
    for uv in ([640.2, 360.4], [3.0, 700.0], [1200.6, 20.1]):
        pair = model.pixel_to_ray(np.array([uv, [uv[0] + 1.0, uv[1]]]))
        want = float(np.arccos(pair[0] @ pair[1]))
        got = table.pixel_angle_rad(np.array(uv))
        assert got is not None and abs(got - want) < 1e-3 * want  # half a pixel away at most
    assert table.pixel_angle_rad(np.array([model.width_px - 0.2, 10.0])) is None

"""Intrinsic calibration on rendered checkerboard images and the OCamCalib export."""

from __future__ import annotations

import numpy as np
import pytest

from portcas.camera import load_ocamcalib, save_ocamcalib
from portcas.errors import CalibrationError
from services.calibration.intrinsics import (
    BoardSpec,
    Coverage,
    calibrate_intrinsics,
    detect_corners,
    fit_scaramuzza,
    ocam_round_trip_px,
)
from services.calibration.synthetic import (
    BOARD_9X6,
    PHONE_TRUTH,
    random_board_poses,
    render_view,
    synthetic_views,
)

TRUTH = PHONE_TRUTH
BOARD = BOARD_9X6


@pytest.fixture(scope="module")
def corners() -> list[np.ndarray | None]:
    views = synthetic_views(TRUTH, BOARD, 16, seed=11)
    return [detect_corners(v, BOARD) for v in views]


def test_calibration_recovers_focal_length_and_principal_point_from_16_rendered_views(
    corners: list[np.ndarray | None],
) -> None:
    """Focal length within 0.5 % and principal point within 2 px of the rendering camera."""
    assert all(c is not None for c in corners)
    res = calibrate_intrinsics(corners, BOARD, 1280, 720)
    m = res.model
    assert abs(m.fx_px / TRUTH.fx_px - 1) < 0.005
    assert abs(m.fy_px / TRUTH.fy_px - 1) < 0.005
    assert abs(m.cx_px - TRUTH.cx_px) < 2.0
    assert abs(m.cy_px - TRUTH.cy_px) < 2.0
    assert res.rms_px < 0.5
    assert res.n_used == 16
    # The recovered camera maps pixels to the same rays as the truth (distortion recovered too).
    uv = np.array([[100.0, 80.0], [1180.0, 650.0], [640.0, 360.0], [1200.0, 100.0]])
    ang = np.degrees(
        np.arccos(np.clip(np.sum(m.pixel_to_ray(uv) * TRUTH.pixel_to_ray(uv), 1), -1, 1))
    )
    assert np.max(ang) < 0.05


def test_a_view_with_corrupted_corners_is_rejected_and_the_rest_still_calibrate(
    corners: list[np.ndarray | None],
) -> None:
    """A view whose corners are off by pixels is dropped, named, and does not spoil the result."""
    bad = [c.copy() for c in corners if c is not None]
    bad[3][::2] += 4.0
    res = calibrate_intrinsics(bad, BOARD, 1280, 720)
    rejected = [v for v in res.views if not v.used]
    assert [v.name for v in rejected] == ["view003"]
    assert "rejected" in rejected[0].reason
    assert abs(res.model.fx_px / TRUTH.fx_px - 1) < 0.005


def test_ocamcalib_file_written_from_the_calibration_reads_back_within_0_01_px(
    corners: list[np.ndarray | None], tmp_path
) -> None:
    """Scaramuzza fit of the calibrated camera; calib_results.txt round trip <= 0.01 px."""
    res = calibrate_intrinsics(corners, BOARD, 1280, 720, zero_tangent=True)
    ocam, fit_px = fit_scaramuzza(res.model)
    assert ocam.ss[1] == 0.0 and ocam.ss[0] < 0  # a1 = 0, C-toolbox sign of a0
    assert fit_px < 0.5
    path = tmp_path / "calib_results.txt"
    save_ocamcalib(ocam, path)
    loaded = load_ocamcalib(path)
    assert ocam_round_trip_px(ocam, loaded) <= 0.01
    uv = np.array([[10.0, 10.0], [640.0, 360.0], [1270.0, 700.0]])
    assert np.max(np.abs(loaded.project(res.model.pixel_to_ray(uv)) - uv)) < 0.5


def test_a_single_view_gives_a_clear_error(corners: list[np.ndarray | None]) -> None:
    """One view cannot calibrate a camera; the error says how many are needed."""
    with pytest.raises(CalibrationError, match="at least 6"):
        calibrate_intrinsics(corners[:1], BOARD, 1280, 720)


def test_views_without_a_board_count_as_unusable() -> None:
    """Blank images: the board is never found and the error names the regions to cover."""
    with pytest.raises(CalibrationError, match="only 0 usable") as exc:
        calibrate_intrinsics([None] * 10, BOARD, 1280, 720)
    assert "top-left" in str(exc.value)


def test_boards_all_square_to_the_camera_are_refused() -> None:
    """Views without tilt leave the focal length unknown; calibration refuses them."""
    poses = random_board_poses(TRUTH, BOARD, 7, seed=3, max_tilt_deg=0.0)
    c = [detect_corners(render_view(TRUTH, BOARD, p), BOARD) for p in poses]
    with pytest.raises(CalibrationError, match="Tilt the board"):
        calibrate_intrinsics(c, BOARD, 1280, 720)


def test_coverage_names_the_regions_the_board_has_not_visited() -> None:
    """Corners only in the top-left cell leave eight regions to visit."""
    cov = Coverage(1280, 720)
    cov.add(np.array([[10.0, 10.0]] * 30))
    assert cov.missing() == [
        "top",
        "top-right",
        "left",
        "centre",
        "right",
        "bottom-left",
        "bottom",
        "bottom-right",
    ]
    assert cov.fraction() == pytest.approx(1 / 9)


def test_board_with_equal_sides_is_refused() -> None:
    """A square corner grid has an ambiguous orientation."""
    with pytest.raises(CalibrationError, match="different"):
        BoardSpec(7, 7, 20.0)


def test_charuco_views_calibrate_even_when_the_board_is_partly_hidden() -> None:
    """ChArUco: corners identified by markers; views with a third of the board covered still
    count, and the camera is recovered within the same tolerances."""
    board = BoardSpec(9, 6, 20.0, kind="charuco", marker_mm=15.0)
    views = synthetic_views(TRUTH, board, 12, seed=4)
    for v in views[::2]:
        full = detect_corners(v, board)
        assert full is not None
        u_lo, u_hi = np.nanmin(full[:, 0]), np.nanmax(full[:, 0])
        v[:, : int(u_lo + (u_hi - u_lo) / 3)] = 110  # cover the left third of the board
    corners = [detect_corners(v, board) for v in views]
    partial = [c for c in corners if c is not None and not np.isfinite(c).all()]
    assert len(partial) >= 2
    res = calibrate_intrinsics(corners, board, 1280, 720)
    assert res.n_used >= 10
    assert abs(res.model.fx_px / TRUTH.fx_px - 1) < 0.005
    assert abs(res.model.cx_px - TRUTH.cx_px) < 2.0
    assert abs(res.model.cy_px - TRUTH.cy_px) < 2.0

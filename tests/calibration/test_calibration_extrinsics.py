"""Extrinsic calibration from known points on a virtual, badly built box."""

from __future__ import annotations

import numpy as np
import pytest

from libs.virtualscene.build_errors import BuildErrors, perturb_box
from portcas.box import load_box, write_box
from portcas.camera import Camera
from portcas.errors import CalibrationError
from services.calibration.check import grid_check
from services.calibration.extrinsics import (
    PointObservations,
    calibrate_extrinsics,
    rotation_angle_deg,
    scale_focal,
)
from services.calibration.geometry import grid_points
from services.calibration.intrinsics import fit_scaramuzza
from services.calibration.observations import load_points, read_observations, write_observations
from services.calibration.synthetic import observe_points

NOMINAL = load_box()


def _pose_errors(truth, calibrated) -> list[tuple[float, float]]:
    return [
        (
            rotation_angle_deg(t.pose.R_box_from_cam, c.pose.R_box_from_cam),
            float(np.linalg.norm(t.pose.position_mm - c.pose.position_mm)),
        )
        for t, c in zip(truth.cameras, calibrated.cameras, strict=True)
    ]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_poses_of_a_box_built_2_deg_and_5_mm_off_are_recovered(seed: int) -> None:
    """Held-out 3-D error <= 1 mm after calibration; poses within 0.3 deg and 1.5 mm of truth."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=seed)
    obs = observe_points(truth, grid_points((0.0, 20.0)), 0.3, seed=100 + seed)
    res = calibrate_extrinsics(NOMINAL, obs)
    assert res.holdout_after is not None and res.holdout_before is not None
    assert res.holdout_after.mean_mm <= 1.0
    assert res.holdout_before.mean_mm > 2.0
    assert res.holdout_after.n_points == 12
    for rot_deg, pos_mm in _pose_errors(truth, res.box):
        assert rot_deg < 0.3
        assert pos_mm < 1.5
    for fit in res.cameras:
        assert fit.rms_px < 0.6  # 0.3 px noise per axis -> ~0.42 px rms distance
        assert 1.9 < fit.rotation_change_deg < 2.1


def test_perturb_box_moves_every_camera_by_exactly_the_given_amounts() -> None:
    """As-built errors have the requested magnitude in every camera; the seed makes them repeat."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0, 4.0), seed=5)
    for rot_deg, pos_mm in _pose_errors(NOMINAL, truth):
        assert rot_deg == pytest.approx(2.0, abs=1e-9)
        assert pos_mm == pytest.approx(5.0, abs=1e-9)
    for a, b in zip(NOMINAL.cameras, truth.cameras, strict=True):
        shift = np.hypot(b.model.cx_px - a.model.cx_px, b.model.cy_px - a.model.cy_px)
        assert shift == pytest.approx(4.0)
    again = perturb_box(NOMINAL, BuildErrors(2.0, 5.0, 4.0), seed=5)
    assert np.allclose(again.cameras[1].pose.R_box_from_cam, truth.cameras[1].pose.R_box_from_cam)


def test_one_grossly_wrong_observation_does_not_spoil_the_fit() -> None:
    """The robust loss keeps a 40 px outlier from pulling the pose; it is counted as an outlier."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=4)
    obs = observe_points(truth, grid_points((0.0, 20.0)), 0.3, seed=9)
    uv = obs.uv_px.copy()
    uv[0, 0] += 40.0
    res = calibrate_extrinsics(
        NOMINAL, PointObservations(obs.point_ids, obs.points_mm, obs.camera_ids, uv)
    )
    assert res.cameras[0].n_outliers == 1
    assert res.holdout_after is not None and res.holdout_after.mean_mm < 0.5


def test_scaramuzza_cameras_calibrate_like_pinhole_ones() -> None:
    """Extrinsics work through any camera model: a box of OCamCalib cameras is recovered too."""
    cams = [Camera(c.id, fit_scaramuzza(c.model)[0], c.pose, c.fps) for c in NOMINAL.cameras]
    nominal = NOMINAL.with_cameras(cams)
    truth = perturb_box(nominal, BuildErrors(2.0, 5.0), seed=6)
    res = calibrate_extrinsics(
        nominal, observe_points(truth, grid_points((0.0, 20.0)), 0.3, seed=6)
    )
    assert res.holdout_after is not None and res.holdout_after.mean_mm <= 1.0


def test_coplanar_points_are_solved_but_flagged() -> None:
    """A single height (a printed board) still gives poses, with a warning to add a height."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=7)
    res = calibrate_extrinsics(NOMINAL, observe_points(truth, grid_points((0.0,)), 0.3, seed=7))
    assert res.coplanar
    assert any("second height" in w for w in res.warnings)
    assert res.holdout_after is not None and res.holdout_after.mean_mm <= 1.0


def test_focal_length_refinement_recovers_a_3_percent_focal_error() -> None:
    """--refine-focal: cameras 3 % off their nominal focal length come back within 1 %."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=11)
    truth = truth.with_cameras(
        [Camera(c.id, scale_focal(c.model, 1.03), c.pose) for c in truth.cameras]
    )
    res = calibrate_extrinsics(
        NOMINAL, observe_points(truth, grid_points((0.0, 20.0)), 0.3, seed=2), refine_focal=True
    )
    for fit in res.cameras:
        assert fit.focal_change_pct == pytest.approx(3.0, abs=1.0)
    assert res.holdout_after is not None and res.holdout_after.mean_mm <= 1.0


def test_focal_refinement_on_coplanar_points_asks_for_a_second_height() -> None:
    """All points at one height cannot separate focal length from distance: a clear error."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=11)
    obs = observe_points(truth, grid_points((0.0,)), 0.3)
    with pytest.raises(CalibrationError, match="second height"):
        calibrate_extrinsics(NOMINAL, obs, refine_focal=True)


def test_collinear_points_are_refused() -> None:
    """Ten points on one line (coplanar and collinear) leave a rotation unknown: an error."""
    row = grid_points((0.0,))[:5]
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=8)
    obs = observe_points(truth, np.concatenate([row, row + np.array([7.5, 0.0, 0.0])]), 0.3)
    with pytest.raises(CalibrationError, match="collinear"):
        calibrate_extrinsics(NOMINAL, obs, holdout_every=0)


def test_too_few_points_are_refused() -> None:
    """Five points cannot give a trustworthy pose."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=8)
    obs = observe_points(truth, grid_points((0.0,))[[0, 4, 12, 20, 24]], 0.3)
    with pytest.raises(CalibrationError, match="at least 6"):
        calibrate_extrinsics(NOMINAL, obs, holdout_every=0)


def test_a_camera_that_sees_no_point_is_named_in_the_error() -> None:
    """cam1 blind: the error names it instead of leaving its nominal pose in the box."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=8)
    obs = observe_points(truth, grid_points((0.0, 20.0)), 0.3)
    uv = obs.uv_px.copy()
    uv[1] = np.nan
    with pytest.raises(CalibrationError, match="'cam1' sees none"):
        calibrate_extrinsics(
            NOMINAL, PointObservations(obs.point_ids, obs.points_mm, obs.camera_ids, uv)
        )


def test_points_recorded_in_the_wrong_order_are_refused() -> None:
    """Shuffled point labels cannot be explained by any pose: error, never a silently wrong box."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=8)
    obs = observe_points(truth, grid_points((0.0, 20.0)), 0.3)
    perm = np.random.default_rng(0).permutation(len(obs.point_ids))
    shuffled = PointObservations(obs.point_ids, obs.points_mm[perm], obs.camera_ids, obs.uv_px)
    with pytest.raises(CalibrationError, match="order"):
        calibrate_extrinsics(NOMINAL, shuffled)


def test_a_written_box_file_loads_and_tracks_the_grid(tmp_path) -> None:
    """Write the calibrated box, load it back, and track fresh grid observations within 0.3 mm."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=10)
    path = tmp_path / "box.toml"
    write_box(NOMINAL, path)
    res = calibrate_extrinsics(
        NOMINAL, observe_points(truth, grid_points((0.0, 20.0)), 0.3, seed=1)
    )
    backup = write_box(res.box, path)
    assert backup is not None and load_box(backup).cameras[0].pose.position_mm == pytest.approx(
        NOMINAL.cameras[0].pose.position_mm
    )
    loaded = load_box(path)
    ids, pts = load_points("grid")
    fresh = observe_points(truth, pts + [1.0, 2.0, 5.0], 0.3, seed=77, point_ids=ids)
    assert grid_check(loaded, fresh).table.mean_mm < 0.3
    assert grid_check(NOMINAL, fresh).table.mean_mm > 2.0


def test_observation_csv_round_trips(tmp_path) -> None:
    """write_observations -> read_observations keeps points, cameras and pixels (NaN = unseen)."""
    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=3)
    obs = observe_points(truth, grid_points((0.0, 20.0)), 0.3)
    uv = obs.uv_px.copy()
    uv[2, 5] = np.nan
    obs = PointObservations(obs.point_ids, obs.points_mm, obs.camera_ids, uv)
    path = tmp_path / "obs.csv"
    write_observations(obs, path)
    back = read_observations(path)
    assert back.point_ids == obs.point_ids and back.camera_ids == obs.camera_ids
    assert np.allclose(back.points_mm, obs.points_mm)
    assert np.allclose(back.uv_px, obs.uv_px, atol=1e-4, equal_nan=True)
    assert np.isnan(back.uv_px[2, 5]).all()


def test_rendered_frames_through_the_segmenter_calibrate_the_as_built_box() -> None:
    """Observations from rendered virtual-box frames and the real segmenter (not projected points):
    held-out error after calibration <= 1 mm."""
    from benchmarks.calibration import rendered_observations

    truth = perturb_box(NOMINAL, BuildErrors(2.0, 5.0), seed=13)
    pts = grid_points((0.0, 20.0))[::3]  # 17 points over both heights
    obs = rendered_observations(truth, pts, seed=4)
    assert np.isfinite(obs.uv_px).all(axis=2).sum(axis=1).min() >= 12
    res = calibrate_extrinsics(NOMINAL, obs)
    assert res.holdout_after is not None and res.holdout_before is not None
    assert res.holdout_after.mean_mm <= 1.0 < res.holdout_before.mean_mm

"""Camera models: OCamCalib loader on the real fixture files, pinhole distortion, poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from portcas.camera import (
    CameraPose,
    OCamCalibModel,
    PinholeModel,
    load_ocamcalib,
    look_at_rotation,
    save_ocamcalib,
)
from portcas.errors import ConfigError

# Real OCamCalib exports (C toolbox format), copied into the repo so a fresh clone has them.
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "ocamcalib"
FILES = sorted(FIXTURES.glob("calib_results_*.txt"))


def _image_grid(w: int, h: int, n: int = 50) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n))
    return np.stack([u.ravel(), v.ravel()], axis=1)


@pytest.fixture(params=FILES, ids=[f.name for f in FILES])
def ocam(request: pytest.FixtureRequest) -> OCamCalibModel:
    return load_ocamcalib(request.param)


def test_fixtures_present() -> None:
    """Both real OCamCalib files are found, so the loader tests below really run."""
    assert len(FILES) == 2


def test_ocamcalib_loader_reads_centre_as_row_column() -> None:
    """The 640x480 file's centre is (row 200.5, column 300.7): v ~ 200, u ~ 300."""
    m = load_ocamcalib(FIXTURES / "calib_results_640x480.txt")
    assert (m.width_px, m.height_px) == (640, 480)
    assert m.center_row_px == pytest.approx(200.499551)
    assert m.center_col_px == pytest.approx(300.705924)
    assert m.ss[0] == pytest.approx(-214.546) and m.ss[1] == 0.0
    # The distortion centre images the optical axis: its ray is +z in our frame.
    ray = m.pixel_to_ray(np.array([[m.center_col_px, m.center_row_px]]))[0]
    assert ray == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)


def test_ocamcalib_axes_follow_image_directions(ocam: OCamCalibModel) -> None:
    """A pixel right of the centre gives a ray with +x; below the centre, +y."""
    c = np.array([ocam.center_col_px, ocam.center_row_px])
    right, below = ocam.pixel_to_ray(np.array([c + [100, 0], c + [0, 100]]))
    assert right[0] > 0.1 and abs(right[1]) < 0.03
    assert below[1] > 0.1 and abs(below[0]) < 0.03


def test_ocamcalib_round_trip_whole_image(ocam: OCamCalibModel) -> None:
    """pixel -> ray -> pixel within 0.01 px over the whole image."""
    uv = _image_grid(ocam.width_px, ocam.height_px)
    back = ocam.project(ocam.pixel_to_ray(uv) * 250.0)
    assert np.nanmax(np.abs(back - uv)) < 0.01
    assert not np.isnan(back).any()


def test_ocamcalib_save_then_load_round_trips(ocam: OCamCalibModel, tmp_path: Path) -> None:
    """A written calib_results.txt reads back to the same projection."""
    out = tmp_path / "calib_results.txt"
    save_ocamcalib(ocam, out)
    again = load_ocamcalib(out)
    uv = _image_grid(ocam.width_px, ocam.height_px, 20)
    assert np.abs(again.pixel_to_ray(uv) - ocam.pixel_to_ray(uv)).max() < 1e-9


def test_ocamcalib_broken_file_names_the_problem(tmp_path: Path) -> None:
    """A truncated file raises ConfigError naming the file."""
    bad = tmp_path / "calib_results.txt"
    bad.write_text("5 -214 0 1e-3\n")
    with pytest.raises(ConfigError, match="calib_results.txt"):
        load_ocamcalib(bad)


def test_pinhole_distortion_round_trip() -> None:
    """Strong radial + tangential distortion still round-trips to 1e-6 px."""
    m = PinholeModel(1280, 720, 910.0, 905.0, 641.0, 358.0, (-0.25, 0.08, 0.001, -0.002, -0.01))
    uv = _image_grid(1280, 720)
    back = m.project(m.pixel_to_ray(uv) * 100.0)
    assert np.abs(back - uv).max() < 1e-6


def test_pinhole_from_fov_matches_paper_focal_length() -> None:
    """70 deg over 1280 px gives f = 640 / tan(35 deg) = 914.01 px."""
    m = PinholeModel.from_fov(1280, 720, 70.0)
    assert m.fx_px == pytest.approx(914.015, abs=0.01)
    with pytest.raises(ConfigError):
        PinholeModel.from_fov(1280, 720, 0.0)


def test_pinhole_project_marks_points_behind_camera_nan() -> None:
    m = PinholeModel.from_fov(640, 480, 60.0)
    uv = m.project(np.array([[0.0, 0.0, -10.0], [0.0, 0.0, 10.0]]))
    assert np.isnan(uv[0]).all() and np.allclose(uv[1], [319.5, 239.5])


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-100, 100),
    st.floats(-100, 100),
    st.floats(20, 400),
    st.floats(-40, 40),
    st.floats(-40, 40),
    st.floats(-40, 40),
)
def test_pose_project_then_ray_points_back(
    x: float, y: float, z: float, tx: float, ty: float, tz: float
) -> None:
    """A box point projected and back-projected lies on the camera ray through it."""
    from portcas.camera import Camera

    pos = np.array([tx, ty, 200.0 + tz])
    pose = CameraPose(look_at_rotation(pos, [0.0, 0.0, 0.0]), pos)
    cam = Camera("c", PinholeModel.from_fov(1280, 720, 70.0), pose)
    p = np.array([[x, y, z - 200.0]])
    uv = cam.project_box(p)
    assume(bool(np.isfinite(uv).all()))  # points behind the camera have no pixel
    ray = cam.rays_box(uv)[0]
    d = p[0] - pos
    assert np.linalg.norm(np.cross(ray, d / np.linalg.norm(d))) < 1e-9


def test_look_at_keeps_up_in_the_image() -> None:
    """A camera looking horizontally along +y sees +z as image up (-v)."""
    R = look_at_rotation([0, -100, 0], [0, 0, 0])
    assert R[:, 2] == pytest.approx([0, 1, 0])
    assert R[:, 1] == pytest.approx([0, 0, -1])  # camera y (down in image) is box -z
    assert np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("analytic", [True, False])
def test_point_jacobian_matches_central_differences_of_project_box(analytic: bool) -> None:
    """The filter's one-point projection: the pinhole's analytic Jacobian (and the numerical
    fallback other models get) against central differences of ``project_box``."""
    from portcas.box import load_box
    from portcas.camera import Camera

    class NoJacobian:  # a model with only ``project`` (as OCamCalib has): the fallback path
        def __init__(self, m: PinholeModel) -> None:
            self.m, self.width_px, self.height_px = m, m.width_px, m.height_px

        def project(self, xyz: np.ndarray) -> np.ndarray:
            return self.m.project(xyz)

    rng = np.random.default_rng(3)
    h = 1e-3
    for cam in load_box().cameras:
        c: Camera = cam if analytic else Camera(cam.id, NoJacobian(cam.model), cam.pose)  # type: ignore[arg-type]
        for p in rng.uniform([-60, -60, 0], [60, 60, 90], size=(50, 3)):
            u, v, ju, jv = c.project_box_jacobian(p)
            steps = np.concatenate([h * np.eye(3), -h * np.eye(3)]) + p
            proj = cam.project_box(np.vstack([p, steps]))
            J = ((proj[1:4] - proj[4:7]) / (2 * h)).T
            assert (u, v) == pytest.approx(tuple(proj[0]), abs=1e-9)
            np.testing.assert_allclose(np.array([ju, jv]), J, rtol=1e-6, atol=1e-6)
    behind = load_box().cameras[0]
    p_behind = behind.pose.box_from_cam(np.array([[0.0, 0.0, -50.0]]))[0]
    assert all(np.isnan(behind.project_box_jacobian(p_behind)[:2]))

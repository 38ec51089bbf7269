"""Triangulation core: exactness, camera subsets, outliers, noise, covariance, layout."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from portcas.box import load_box
from portcas.camera import Camera, CameraPose, PinholeModel, look_at_rotation
from portcas.triangulation import (
    OPTIMUM_PHI_DEG,
    OPTIMUM_THETA_DEG,
    condition_number,
    condition_number_grid,
    eq9_matrix,
    layout_rays,
    optimal_layout,
    triangulate,
)

BOX = load_box()
CAMS = BOX.cameras


def _points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-60, -60, 0], [60, 60, 80], size=(n, 3))


def _project(points: np.ndarray, cams: tuple[Camera, ...] = CAMS) -> np.ndarray:
    return np.stack([c.project_box(points) for c in cams])


@pytest.mark.parametrize("method", ["lsq", "paper"])
def test_exact_projections_triangulate_back_to_the_point(method: str) -> None:
    """Rays through exact projections meet at the point (< 1e-6 mm) for both methods."""
    P = _points(500)
    tri = triangulate(CAMS, _project(P), method=method)
    assert np.abs(tri.p_mm - P).max() < 1e-6
    assert tri.residual_px.max() < 1e-6
    assert (tri.n_used == 3).all()
    assert not tri.flagged.any()


@pytest.mark.parametrize("method", ["lsq", "paper"])
@pytest.mark.parametrize("missing", [0, 1, 2])
def test_any_two_of_three_cameras_suffice(method: str, missing: int) -> None:
    """With one camera blind (NaN), the other two still give the exact point."""
    P = _points(200, seed=1)
    uv = _project(P)
    uv[missing] = np.nan
    tri = triangulate(CAMS, uv, method=method)
    assert np.abs(tri.p_mm - P).max() < 1e-6
    assert (tri.n_used == 2).all()
    assert not tri.used[missing].any()


def test_triangulate_returns_nan_when_seen_by_one_camera() -> None:
    """A point seen by one camera only has no position, covariance or used cameras."""
    P = _points(3, seed=2)
    uv = _project(P)
    uv[1:, 0] = np.nan
    tri = triangulate(CAMS, uv)
    assert np.isnan(tri.p_mm[0]).all() and np.isnan(tri.cov_mm2[0]).all()
    assert tri.n_used[0] == 0 and not tri.ok[0]
    assert np.abs(tri.p_mm[1:] - P[1:]).max() < 1e-6


def test_single_point_shape_c2_is_accepted() -> None:
    """A (C, 2) array is one point."""
    P = _points(1, seed=3)
    tri = triangulate(CAMS, _project(P)[:, 0, :])
    assert tri.p_mm.shape == (1, 3)
    assert np.abs(tri.p_mm - P).max() < 1e-6


def test_outlier_camera_is_rejected_by_lsq_but_moves_the_paper_mean() -> None:
    """One camera 40 px off: lsq drops it (< 0.2 mm shift), the paper mean moves millimetres."""
    P = _points(300, seed=4)
    rng = np.random.default_rng(4)
    uv = _project(P) + rng.normal(0.0, 0.3, (3, len(P), 2))
    clean_lsq = triangulate(CAMS, uv).p_mm
    clean_paper = triangulate(CAMS, uv, method="paper").p_mm
    bad = uv.copy()
    bad[1, :, 0] += 40.0
    lsq = triangulate(CAMS, bad)
    paper = triangulate(CAMS, bad, method="paper")
    shift_lsq = np.linalg.norm(lsq.p_mm - clean_lsq, axis=1)
    shift_paper = np.linalg.norm(paper.p_mm - clean_paper, axis=1)
    assert np.mean(shift_lsq) < 0.2
    assert not lsq.used[1].any() and (lsq.n_used == 2).all()
    assert not lsq.flagged.any()
    assert lsq.residual_px.max() < 2.0
    assert np.mean(shift_paper) > 2.0  # measured ~3.8 mm in this geometry
    assert np.linalg.norm(lsq.p_mm - P, axis=1).mean() < 0.2


def test_two_cameras_that_disagree_are_flagged() -> None:
    """With only two cameras there is nothing to drop: the point is kept and flagged."""
    P = _points(5, seed=5)
    uv = _project(P)
    uv[2] = np.nan
    uv[0, :, 1] += 30.0
    tri = triangulate(CAMS, uv)
    assert tri.ok.all() and tri.flagged.all()
    assert (tri.residual_px > 2.0).all()


def _ring_cameras(n: int) -> tuple[Camera, ...]:
    cams = []
    model = PinholeModel.from_fov(1280, 720, 70.0)
    for k in range(n):
        az = math.radians(90.0 + 360.0 * k / n)
        pol = math.radians(50.0 + 5 * (k % 2))
        pos = np.array([np.sin(pol) * np.cos(az), np.sin(pol) * np.sin(az), np.cos(pol)])
        pos = pos * 180.0 + [0.0, 0.0, 30.0]
        pose = CameraPose(look_at_rotation(pos, (0.0, 0.0, 30.0)), pos)
        cams.append(Camera(f"c{k}", model, pose))
    return tuple(cams)


def test_five_cameras_with_two_outliers_keep_the_three_good_ones() -> None:
    """Subset search works for any camera count: 2 bad of 5 are dropped."""
    cams = _ring_cameras(5)
    P = _points(50, seed=6) * 0.5 + [0.0, 0.0, 10.0]
    uv = _project(P, cams)
    uv[1, :, 0] += 25.0
    uv[3, :, 1] -= 25.0
    tri = triangulate(cams, uv)
    assert np.abs(tri.p_mm - P).max() < 1e-6
    assert (tri.n_used == 3).all()
    assert not tri.used[[1, 3]].any()


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-60, 60),
    y=st.floats(-60, 60),
    z=st.floats(0, 80),
    method=st.sampled_from(["lsq", "paper"]),
)
def test_project_then_triangulate_round_trips(x: float, y: float, z: float, method: str) -> None:
    """Any workspace point projected into the three cameras triangulates back to itself."""
    P = np.array([[x, y, z]])
    tri = triangulate(CAMS, _project(P), method=method)
    assert np.abs(tri.p_mm - P).max() < 1e-6


@pytest.mark.parametrize("method", ["lsq", "paper"])
def test_noise_of_03_px_gives_about_005_mm_error(method: str) -> None:
    """0.3 px centroid noise -> mean 3-D error ~0.05-0.07 mm, matching the covariance."""
    P = _points(2000, seed=7)
    rng = np.random.default_rng(7)
    tri = triangulate(CAMS, _project(P) + rng.normal(0.0, 0.3, (3, len(P), 2)), method=method)
    err = np.linalg.norm(tri.p_mm - P, axis=1)
    assert 0.03 < err.mean() < 0.09
    # Predicted RMS error from the covariance agrees with the measured RMS within 15 %.
    predicted = np.sqrt(np.mean(np.trace(tri.cov_mm2, axis1=1, axis2=2)))
    measured = np.sqrt(np.mean(err**2))
    assert abs(predicted / measured - 1.0) < 0.15
    # residual_px = sqrt(sum_c |r_c|^2 / C); with 6 residuals and 3 fitted parameters
    # E[sum |r|^2] = 3 sigma^2, so the RMS over points is sigma * sqrt(3 / 3) = 0.3 px.
    assert 0.25 < np.sqrt(np.mean(tri.residual_px**2)) < 0.35


def test_covariance_scales_with_sigma_squared() -> None:
    """cov(sigma) = sigma^2 (J^T J)^-1: doubling sigma quadruples it; it is symmetric PD."""
    P = _points(20, seed=8)
    uv = _project(P)
    a = triangulate(CAMS, uv, sigma_px=0.3).cov_mm2
    b = triangulate(CAMS, uv, sigma_px=0.6).cov_mm2
    np.testing.assert_allclose(b, 4.0 * a, rtol=1e-9)
    np.testing.assert_allclose(a, np.transpose(a, (0, 2, 1)), atol=1e-15)
    assert (np.linalg.eigvalsh(a) > 0).all()
    # At the optimal layout the error ellipsoid is nearly round near the centre (cond < 1.5).
    ev = np.linalg.eigvalsh(triangulate(CAMS, _project(np.array([[0.0, 0.0, 30.0]]))).cov_mm2[0])
    assert ev[-1] / ev[0] < 1.5


def test_bad_arguments_raise_value_errors() -> None:
    """Wrong shapes, methods and thresholds are refused with a message."""
    uv = _project(_points(2))
    with pytest.raises(ValueError, match="method"):
        triangulate(CAMS, uv, method="dlt")
    with pytest.raises(ValueError, match="shape"):
        triangulate(CAMS, uv[:2])
    with pytest.raises(ValueError, match="outlier_px"):
        triangulate(CAMS, uv, outlier_px=0.0)
    with pytest.raises(ValueError, match="at least 2 cameras"):
        triangulate(CAMS[:1], uv[:1])


# ---------------------------------------------------------------- layout (Eq. 9)


def test_condition_number_optimum_is_orthogonal_rays() -> None:
    """At theta = atan(sqrt 2), phi = 120 the rays are orthogonal and cond = 1."""
    t = layout_rays(OPTIMUM_THETA_DEG, OPTIMUM_PHI_DEG)
    np.testing.assert_allclose(t @ t.T, np.eye(3), atol=1e-12)
    assert condition_number(OPTIMUM_THETA_DEG, OPTIMUM_PHI_DEG) == pytest.approx(1.0, abs=1e-9)
    theta, phi, cond = optimal_layout(0.05)
    assert theta == pytest.approx(54.74, abs=0.05)
    assert phi == pytest.approx(120.0, abs=0.05)
    assert cond < 1.01


@pytest.mark.parametrize(
    ("theta", "phi", "expected"),
    [
        (54.8, 60, 1.667),
        (54.8, 120, 1.001),
        (54.8, 150, 1.500),
        (80, 60, 1.429),
        (80, 120, 1.372),
        (80, 150, 2.265),
        (85, 60, 1.418),
        (85, 120, 1.404),
        (85, 150, 2.400),
    ],
)
def test_condition_number_matches_the_research_table(
    theta: float, phi: float, expected: float
) -> None:
    """The nine Fig. 6 scenarios reproduce the independently computed table to 1e-3."""
    assert condition_number(theta, phi) == pytest.approx(expected, abs=1.5e-3)


def test_closed_form_grid_equals_svd_of_eq9() -> None:
    """The vectorised closed form agrees with the SVD of the Eq. 9 matrix everywhere."""
    rng = np.random.default_rng(9)
    th = rng.uniform(1, 89, 200)
    ph = rng.uniform(1, 179, 200)
    grid = condition_number_grid(th, ph)
    svd = np.array([condition_number(a, b) for a, b in zip(th, ph, strict=True)])
    np.testing.assert_allclose(grid, svd, rtol=1e-7)
    # M^T M = 3 I - Gram(t).
    t = layout_rays(30.0, 70.0)
    M = eq9_matrix(t)
    np.testing.assert_allclose(M.T @ M, 3 * np.eye(3) - t @ t.T, atol=1e-12)


def test_degenerate_layout_has_infinite_condition_number() -> None:
    """theta = 90, phi = 180: all rays in one plane -> inf."""
    assert math.isinf(condition_number(90.0, 180.0))
    assert math.isinf(float(condition_number_grid(np.array(90.0), np.array(180.0))))


def test_one_point_gives_what_the_batch_gives() -> None:
    """A single point (the triangulator's case, solved in floats) matches the same point in a
    batch: same cameras used and flags, positions within 1e-9 mm, with outliers and gaps."""
    rng = np.random.default_rng(11)
    cams5 = _ring_cameras(5)
    n_flagged = n_subset = 0
    for k in range(300):
        cams = cams5 if k % 3 == 0 else CAMS
        uv = _project(_points(1, seed=k), cams)[:, 0] + rng.normal(0.0, 0.3, (len(cams), 2))
        if k % 4 == 1:
            uv[rng.integers(len(cams))] += rng.normal(0.0, 20.0, 2)  # one camera far off
        if k % 7 == 2:
            uv[rng.integers(len(cams))] = np.nan  # one camera did not see it
        if k % 11 == 3:
            uv += rng.normal(0.0, 15.0, uv.shape)  # nobody agrees: flagged
        one = triangulate(cams, uv[:, None, :])
        batch = triangulate(cams, np.stack([uv, uv], axis=1))
        assert np.array_equal(one.used[:, 0], batch.used[:, 0])
        assert one.flagged[0] == batch.flagged[0] and one.n_used[0] == batch.n_used[0]
        np.testing.assert_allclose(one.p_mm[0], batch.p_mm[0], atol=1e-9)
        np.testing.assert_allclose(one.cov_mm2[0], batch.cov_mm2[0], rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(one.residual_px[0], batch.residual_px[0], atol=1e-9)
        n_flagged += bool(one.flagged[0])
        n_subset += bool(one.n_used[0] < np.isfinite(uv[:, 0]).sum())
    assert n_flagged >= 5 and n_subset >= 30  # both the subset search and the flag were tried

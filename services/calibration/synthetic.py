"""Synthetic calibration input: rendered checkerboard views and noisy known-point observations.

Used by tests, ``portcas bench calibration`` and the ``--virtual`` / ``--source virtual`` modes of
``portcas calibrate``, so every calibration step runs without hardware. Views are rendered through
a known ``PinholeModel`` *with* distortion (each image pixel is undistorted with OpenCV, intersected
with the board plane and looks up a high-resolution board texture), then blurred and noised, so the
corner detector sees real images, not projected corner lists.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from portcas.box import Box
from portcas.camera import FloatArray, PinholeModel
from services.calibration.extrinsics import PointObservations
from services.calibration.geometry import project_points
from services.calibration.intrinsics import BoardSpec

TEXTURE_BLUR_MM = 0.3
# A 720p phone camera with mild barrel distortion and an off-centre principal point, and a
# 9x6 board of 20 mm squares: the truth the intrinsics tests and benchmark recover.
PHONE_TRUTH = PinholeModel(
    1280, 720, 914.0, 912.5, 648.3, 353.2, (-0.06, 0.03, 0.0004, -0.0003, 0.0)
)
BOARD_9X6 = BoardSpec(9, 6, 20.0)

__all__ = [
    "BoardImaging",
    "BoardPose",
    "observe_points",
    "random_board_poses",
    "render_view",
    "synthetic_views",
]


@dataclass(frozen=True)
class BoardImaging:
    """How a rendered view images the board: sensor noise and optical blur of the camera, and the
    resolution of the board texture it looks up."""

    noise_dn: float = 2.0
    blur_px: float = 0.6
    px_per_mm: float = 8.0


@dataclass(frozen=True)
class BoardPose:
    """Board -> camera: ``x_cam = R_cam_from_board @ x_board + t_cam_mm``."""

    R_cam_from_board: FloatArray
    t_cam_mm: FloatArray


def _rot(axis: FloatArray, angle: float) -> FloatArray:
    from libs.virtualscene.build_errors import axis_angle_matrix

    return axis_angle_matrix(axis, angle)


def random_board_poses(
    model: PinholeModel,
    board: BoardSpec,
    n: int,
    seed: int = 0,
    max_tilt_deg: float = 45.0,
    distance_mm: tuple[float, float] = (280.0, 520.0),
    margin_px: float = 25.0,
) -> list[BoardPose]:
    """``n`` board poses spread over the image, tilted up to ``max_tilt_deg``, fully in view."""
    rng = np.random.default_rng(seed)
    obj = board.object_points()
    centre = obj.mean(axis=0)
    out: list[BoardPose] = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 200 * n:
            raise RuntimeError("cannot place the board in view; use a smaller board or longer lens")
        u = rng.uniform(0.15, 0.85) * model.width_px
        v = rng.uniform(0.15, 0.85) * model.height_px
        ray = model.pixel_to_ray(np.array([[u, v]]))[0]
        depth = rng.uniform(*distance_mm)
        tilt_axis = np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a), 0.0])
        tilt = math.radians(rng.uniform(0.35, 1.0) * max_tilt_deg)
        roll = rng.uniform(-0.4, 0.4)
        R = _rot(tilt_axis, tilt) @ _rot(np.array([0.0, 0.0, 1.0]), roll)
        t = ray / ray[2] * depth - R @ centre
        pts = obj @ R.T + t
        uv = model.project(pts)
        ok = (
            np.all(np.isfinite(uv))
            and uv[:, 0].min() > margin_px
            and uv[:, 0].max() < model.width_px - margin_px
            and uv[:, 1].min() > margin_px
            and uv[:, 1].max() < model.height_px - margin_px
        )
        if ok:
            out.append(BoardPose(R, t))
    return out


def _board_texture(board: BoardSpec, px_per_mm: float) -> tuple[np.ndarray, float]:
    """The board's image with a one-square white quiet zone; returns (image, origin_px), where
    ``origin_px`` is the texture coordinate of board point (0, 0) (the first inner corner)."""
    sq = board.square_mm * px_per_mm
    nx, ny = board.cols + 1, board.rows + 1  # squares
    border = sq
    w = round(nx * sq + 2 * border)
    h = round(ny * sq + 2 * border)
    if board.kind == "charuco":
        img = board.charuco_board().generateImage((w, h), marginSize=round(border), borderBits=1)
        tex = np.where(np.asarray(img) > 127, 235, 20).astype(np.uint8)
        return tex, border - 0.5 + sq
    tex = np.full((h, w), 235, dtype=np.uint8)
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                x0 = round(border + i * sq)
                y0 = round(border + j * sq)
                tex[y0 : round(y0 + sq), x0 : round(x0 + sq)] = 20
    return tex, border + sq


@functools.lru_cache(maxsize=4)
def _filtered_texture(board: BoardSpec, px_per_mm: float) -> tuple[np.ndarray, float]:
    import cv2

    tex, origin_px = _board_texture(board, px_per_mm)
    # Anti-aliasing: an image pixel spans ~2-6 texture pixels, so pre-filter the texture (area
    # sampling), otherwise edges snap to pixel centres and corners wobble by ~0.1 px.
    return cv2.GaussianBlur(tex.astype(np.float32), (0, 0), TEXTURE_BLUR_MM * px_per_mm), origin_px


@functools.lru_cache(maxsize=4)
def _normalised_pixels(model: PinholeModel) -> np.ndarray:
    """(H*W, 2) undistorted normalised coordinates of every pixel centre of ``model``."""
    import cv2

    w, h = model.width_px, model.height_px
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    dist = np.array(model._coeffs()[:5] if not any(model._coeffs()[5:]) else model._coeffs())
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    out = cv2.undistortPoints(pix, model.K, dist, None, None, None, crit).reshape(-1, 2)
    return np.asarray(out, dtype=np.float64)


def render_view(
    model: PinholeModel,
    board: BoardSpec,
    pose: BoardPose,
    seed: int = 0,
    imaging: BoardImaging = BoardImaging(),
) -> np.ndarray:
    """A grey ``uint8`` image of ``board`` at ``pose`` as ``model`` (with distortion) sees it;
    ``seed`` draws the sensor noise."""
    import cv2

    px_per_mm = imaging.px_per_mm
    tex, origin_px = _filtered_texture(board, px_per_mm)
    w, h = model.width_px, model.height_px
    norm = _normalised_pixels(model)
    R, t = pose.R_cam_from_board, pose.t_cam_mm
    H = np.column_stack([R[:, 0], R[:, 1], t])  # normalised image <- board plane (X, Y, 1)
    Hinv = np.linalg.inv(H)
    q = norm @ Hinv[:, :2].T + Hinv[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_w = 1.0 / q[:, 2]
    # The ray meets the plane at depth inv_w (z = 1 on the ray); behind the camera -> background.
    mx = (q[:, 0] * inv_w * px_per_mm + origin_px).astype(np.float32)
    my = (q[:, 1] * inv_w * px_per_mm + origin_px).astype(np.float32)
    depth = inv_w
    bad = ~np.isfinite(mx) | ~np.isfinite(my) | (depth <= 0)
    mx[bad] = -1e4
    my[bad] = -1e4
    img = cv2.remap(
        tex,
        mx.reshape(h, w),
        my.reshape(h, w),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=110,
    )
    out = img.astype(np.float32)
    if imaging.blur_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), imaging.blur_px)
    rng = np.random.default_rng(seed)
    out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(imaging.noise_dn)
    return np.clip(out, 0, 255).astype(np.uint8)


def synthetic_views(
    model: PinholeModel, board: BoardSpec, n: int, seed: int = 0
) -> list[np.ndarray]:
    """``n`` rendered views of ``board`` through ``model`` at random, well-spread poses."""
    poses = random_board_poses(model, board, n, seed)
    return [render_view(model, board, p, seed * 1000 + i) for i, p in enumerate(poses)]


def observe_points(
    truth: Box,
    points_mm: FloatArray,
    noise_px: float = 0.3,
    seed: int = 0,
    point_ids: tuple[str, ...] | None = None,
) -> PointObservations:
    """Observations of known points through the as-built ``truth`` box with Gaussian pixel noise."""
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    uv = project_points(truth, pts) + rng.normal(0.0, noise_px, (len(truth.cameras), len(pts), 2))
    ids = point_ids or tuple(f"p{i:02d}" for i in range(len(pts)))
    return PointObservations(ids, pts, truth.camera_ids, uv)

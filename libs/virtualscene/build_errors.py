"""A badly built box: the as-built truth that the virtual box renders and calibration must find.

A plywood box places each camera a little off its nominal pose. ``perturb_box`` turns a nominal box
into such an as-built box: every camera rotated by exactly ``rotation_deg`` about a random axis,
moved by exactly ``position_mm`` in a random direction and, optionally, with its principal point
(distortion centre) shifted by ``principal_point_px`` in a random direction. The software under test
only ever sees the nominal box; the perturbed box is the hidden truth.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from portcas.bounds import bounded, check_bounds
from portcas.box import Box
from portcas.camera import Camera, CameraModel, CameraPose, FloatArray, OCamCalibModel, PinholeModel
from portcas.errors import ConfigError

__all__ = ["BuildErrors", "axis_angle_matrix", "perturb_box", "shift_principal_point"]


def axis_angle_matrix(axis: FloatArray, angle_rad: float) -> FloatArray:
    """Rotation matrix of ``angle_rad`` about the (not necessarily unit) ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(a)
    if n < 1e-12:
        return np.eye(3)
    k = a / n
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)  # type: ignore[no-any-return]


def shift_principal_point(model: CameraModel, du_px: float, dv_px: float) -> CameraModel:
    """The same lens with its principal point (OCamCalib: distortion centre) moved by (du, dv)."""
    if isinstance(model, PinholeModel):
        return dataclasses.replace(model, cx_px=model.cx_px + du_px, cy_px=model.cy_px + dv_px)
    if isinstance(model, OCamCalibModel):
        return dataclasses.replace(
            model,
            center_col_px=model.center_col_px + du_px,
            center_row_px=model.center_row_px + dv_px,
        )
    raise ConfigError(f"cannot shift the principal point of a {type(model).__name__}")


def _unit(rng: np.random.Generator, n: int) -> FloatArray:
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class BuildErrors:
    """How far off its nominal pose the box puts every camera (see the module docstring)."""

    rotation_deg: float = bounded(2.0, ge=0)
    position_mm: float = bounded(5.0, ge=0)
    principal_point_px: float = bounded(0.0, ge=0)

    def __post_init__(self) -> None:
        check_bounds(self, "build errors: ")


def perturb_box(box: Box, errors: BuildErrors = BuildErrors(), seed: int = 0) -> Box:
    """The as-built version of ``box`` (see the module docstring); deterministic for a ``seed``."""
    rng = np.random.default_rng(seed)
    cams = []
    for cam in box.cameras:
        R_err = axis_angle_matrix(_unit(rng, 3), math.radians(errors.rotation_deg))
        R = R_err @ cam.pose.R_box_from_cam
        p = cam.pose.position_mm + errors.position_mm * _unit(rng, 3)
        shift = errors.principal_point_px * _unit(rng, 2)
        model = cam.model
        if errors.principal_point_px > 0:
            model = shift_principal_point(model, float(shift[0]), float(shift[1]))
        cams.append(Camera(cam.id, model, CameraPose(R, p), cam.fps, dict(cam.extra)))
    return box.with_cameras(cams)

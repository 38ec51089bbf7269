"""Camera models behind one interface, and camera poses in the box frame.

Conventions (binding for every service):

- Pixels ``uv_px`` are ``(N, 2)`` arrays, ``u`` = column, ``v`` = row, origin at the centre of the
  top-left pixel.
- The camera frame is right-handed: ``x`` along ``+u`` (right in the image), ``y`` along ``+v``
  (down), ``z`` forward along the optical axis. Rays are ``(N, 3)`` unit vectors in that frame.
- ``CameraPose`` holds ``R_box_from_cam`` (the paper's matrix ``A`` of Eq. 5) and the camera centre
  ``position_mm`` (the paper's ``d_i`` of Eq. 6) in the box frame.

Models:

- ``OCamCalibModel``: Scaramuzza's polynomial model exactly as the OCamCalib toolbox and the paper's
  Eq. 1-4. Files store the centre as (row, column) and use their own axes (x down the rows, y along
  the columns, z out of the lens towards the viewer); we convert at load time.
- ``PinholeModel``: OpenCV pinhole with ``k1, k2, p1, p2[, k3[, k4, k5, k6]]`` distortion, in numpy
  (no OpenCV import) so the triangulator's host needs no OpenCV.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, TypeVar, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from portcas.capture import CaptureSettings
from portcas.errors import ConfigError, read_text

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

FloatArray = NDArray[np.float64]
_F = TypeVar("_F", float, FloatArray)
# (u, v, du/dp, dv/dp) of one point, plain floats (``project_jacobian``).
PointJacobian = tuple[float, float, tuple[float, float, float], tuple[float, float, float]]
_FEW_POINTS = 8  # up to this many points, undistortion runs per point in plain floats
_JAC_STEP_MM = 1e-3  # central differences for models without an analytic Jacobian
_JAC_OFFSETS = np.concatenate(
    [np.zeros((1, 3)), _JAC_STEP_MM * np.eye(3), -_JAC_STEP_MM * np.eye(3)]
)

__all__ = [
    "Camera",
    "CameraModel",
    "CameraPose",
    "OCamCalibModel",
    "PinholeModel",
    "load_ocamcalib",
    "look_at_rotation",
    "save_ocamcalib",
]


def _as_points(a: object, width: int, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == width:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}); got {arr.shape}")
    return arr


@runtime_checkable
class CameraModel(Protocol):
    """Intrinsic model: pixels <-> unit rays in the camera frame."""

    @property
    def width_px(self) -> int: ...

    @property
    def height_px(self) -> int: ...

    def pixel_to_ray(self, uv_px: FloatArray) -> FloatArray:
        """(N, 2) pixels -> (N, 3) unit rays in the camera frame."""
        ...

    def project(self, xyz_cam: FloatArray) -> FloatArray:
        """(N, 3) points in the camera frame -> (N, 2) pixels; NaN for points it cannot image."""
        ...

    def to_dict(self) -> dict[str, object]:
        """Box-file representation (the ``[cameras.intrinsics]`` table)."""
        ...


@dataclass(frozen=True)
class PinholeModel:
    """OpenCV pinhole camera with radial and tangential distortion.

    ``dist`` follows OpenCV's order ``(k1, k2, p1, p2, k3, k4, k5, k6)``; shorter tuples are padded
    with zeros. ``pixel_to_ray`` inverts the distortion by Newton iterations to ~1e-12 in
    normalised coordinates.
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist: tuple[float, ...] = ()

    @classmethod
    def from_fov(cls, width_px: int, height_px: int, hfov_deg: float) -> PinholeModel:
        """Distortion-free camera with the principal point at the image centre."""
        if not 1.0 < hfov_deg < 179.0:
            raise ConfigError(f"fov_deg = {hfov_deg}; expected 1-179 degrees for a pinhole camera")
        fx = (width_px / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width_px, height_px, fx, fx, (width_px - 1) / 2.0, (height_px - 1) / 2.0)

    @classmethod
    def from_matrix(
        cls, width_px: int, height_px: int, K: Sequence[Sequence[float]], dist: Sequence[float]
    ) -> PinholeModel:
        K_arr = np.asarray(K, dtype=np.float64)
        return cls(
            width_px,
            height_px,
            float(K_arr[0, 0]),
            float(K_arr[1, 1]),
            float(K_arr[0, 2]),
            float(K_arr[1, 2]),
            tuple(float(x) for x in np.ravel(dist)),
        )

    @property
    def K(self) -> FloatArray:
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    def _coeffs(self) -> tuple[float, ...]:
        d = tuple(self.dist) + (0.0,) * (8 - len(self.dist))
        return d[:8]

    def _distort(self, xy: FloatArray) -> FloatArray:
        k1, k2, p1, p2, k3, k4, k5, k6 = self._coeffs()
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def _distort_terms(self, x: _F, y: _F) -> tuple[_F, _F, _F, _F, _F]:
        """Distorted ``xd, yd`` and ``dxd/dx, dxd/dy (= dyd/dx), dyd/dy``, for arrays or floats."""
        k1, k2, p1, p2, k3, k4, k5, k6 = self._coeffs()
        r2 = x * x + y * y
        num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        # d(radial)/d(r2); d(r2)/dx = 2x, d(r2)/dy = 2y.
        dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        if k4 or k5 or k6:  # the rational model (with k4-k6 zero, den = 1: the same values)
            den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
            radial = num / den
            drad = (dnum * den - num * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / (den * den)
        else:
            radial, drad = num, dnum
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        cross = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
        a = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
        d = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
        return xd, yd, a, cross, d

    def _undistort(self, xyd: FloatArray) -> FloatArray:
        if not any(self._coeffs()):
            return xyd.copy()
        if len(xyd) <= _FEW_POINTS:
            # A few points (a triangulation, a segmenter's pixel scale): Newton per point in
            # plain floats, where numpy's per-call overhead would be most of the cost.
            pts = [self._undistort_point(xd, yd) for xd, yd in xyd.tolist()]
            return np.array(pts, dtype=np.float64).reshape(-1, 2)
        xy = xyd.copy()
        for _ in range(20):
            xd, yd, a, b, d = self._distort_terms(xy[:, 0], xy[:, 1])  # dxd/dy = dyd/dx = b
            fx, fy = xd - xyd[:, 0], yd - xyd[:, 1]
            det = a * d - b * b
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            xy[:, 0] -= (d * fx - b * fy) / det
            xy[:, 1] -= (-b * fx + a * fy) / det
            if np.nanmax(np.abs(fx)) < 1e-13 and np.nanmax(np.abs(fy)) < 1e-13:
                break
        return xy

    def _undistort_point(self, x0: float, y0: float) -> tuple[float, float]:
        """``_undistort`` of one point (the same Newton steps and stopping rule)."""
        x, y = x0, y0
        for _ in range(20):
            xd, yd, a, b, d = self._distort_terms(x, y)
            fx, fy = xd - x0, yd - y0
            det = a * d - b * b
            if abs(det) < 1e-12:
                det = 1e-12
            x -= (d * fx - b * fy) / det
            y -= (-b * fx + a * fy) / det
            if abs(fx) < 1e-13 and abs(fy) < 1e-13:
                break
        return x, y

    def pixel_to_ray(self, uv_px: FloatArray) -> FloatArray:
        uv = _as_points(uv_px, 2, "uv_px")
        xyd = np.stack(
            [(uv[:, 0] - self.cx_px) / self.fx_px, (uv[:, 1] - self.cy_px) / self.fy_px], axis=1
        )
        xy = self._undistort(xyd)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        out: FloatArray = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        return out

    def project(self, xyz_cam: FloatArray) -> FloatArray:
        p = _as_points(xyz_cam, 3, "xyz_cam")
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / z[:, None]
        uv = self._distort(xy)
        out = np.stack([uv[:, 0] * self.fx_px + self.cx_px, uv[:, 1] * self.fy_px + self.cy_px], 1)
        out[z <= 1e-9] = np.nan
        return out

    def project_jacobian(self, xyz_cam: Sequence[float]) -> PointJacobian:
        """``project`` of one camera-frame point and its analytic Jacobian, in plain floats:
        ``(u, v, du/dxyz, dv/dxyz)``; all NaN behind the camera.

        A filter step projects one point at a time, where numpy's per-call overhead is most of
        the cost. ``u, v`` are computed exactly as ``project`` computes them.
        """
        X, Y, Z = float(xyz_cam[0]), float(xyz_cam[1]), float(xyz_cam[2])
        if not Z > 1e-9:
            nan = math.nan
            return nan, nan, (nan, nan, nan), (nan, nan, nan)
        x, y = X / Z, Y / Z
        xd, yd, a, b, d = self._distort_terms(x, y)
        # d(xd, yd)/d(x, y), then d(x, y)/d(X, Y, Z) = [[1, 0, -x], [0, 1, -y]] / Z.
        iz = 1.0 / Z
        fx, fy = self.fx_px, self.fy_px
        ju = (fx * a * iz, fx * b * iz, -fx * (a * x + b * y) * iz)
        jv = (fy * b * iz, fy * d * iz, -fy * (b * x + d * y) * iz)
        return xd * fx + self.cx_px, yd * fy + self.cy_px, ju, jv

    def to_dict(self) -> dict[str, object]:
        return _model_dict(self, "pinhole")


def _model_dict(
    model: DataclassInstance, name: str, leave_out: tuple[str, ...] = ()
) -> dict[str, object]:
    """A model's box-file table: ``model = name``, then its fields in order (tuples as lists)."""
    out: dict[str, object] = {"model": name}
    for f in dataclasses.fields(model):
        if f.name not in leave_out:
            value = getattr(model, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


# OCamCalib axes (x down the rows, y along columns, z backwards) -> ours (x right, y down, z fwd).
_OURS_FROM_OCAM = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class OCamCalibModel:
    """Scaramuzza / OCamCalib omnidirectional polynomial model (paper Eq. 1-4).

    Attributes follow ``calib_results.txt``: ``ss`` = ``a0, a1(=0), a2, ...`` of the direct
    polynomial (``a0 < 0`` in the C toolbox), ``invpol`` the fitted inverse polynomial (used only as
    Newton's first guess), ``center_row_px`` / ``center_col_px`` the distortion centre in the file's
    (row, column) order, and the affine stretch ``c, d, e``.
    """

    width_px: int
    height_px: int
    ss: tuple[float, ...]
    invpol: tuple[float, ...]
    center_row_px: float
    center_col_px: float
    c: float = 1.0
    d: float = 0.0
    e: float = 0.0

    def _ocam_cam2world(self, rows: FloatArray, cols: FloatArray) -> FloatArray:
        inv_det = 1.0 / (self.c - self.d * self.e)
        dr = rows - self.center_row_px
        dc = cols - self.center_col_px
        xp = inv_det * (dr - self.d * dc)
        yp = inv_det * (-self.e * dr + self.c * dc)
        rho = np.hypot(xp, yp)
        zp = np.polynomial.polynomial.polyval(rho, np.asarray(self.ss))
        v = np.stack([xp, yp, zp], axis=1)
        out: FloatArray = v / np.linalg.norm(v, axis=1, keepdims=True)
        return out

    def pixel_to_ray(self, uv_px: FloatArray) -> FloatArray:
        uv = _as_points(uv_px, 2, "uv_px")
        ocam = self._ocam_cam2world(uv[:, 1], uv[:, 0])
        out: FloatArray = ocam @ _OURS_FROM_OCAM.T
        return out

    def _rho_for_ratio(self, m: FloatArray) -> FloatArray:
        """Solve P(rho) = m * rho for rho > 0, where m = z_ocam / |xy|; vectorised Newton."""
        ss = np.asarray(self.ss)
        theta = np.arctan(m)
        if len(self.invpol):
            rho = np.polynomial.polynomial.polyval(theta, np.asarray(self.invpol))
        else:
            rho = np.full_like(m, 0.25 * max(self.width_px, self.height_px))
        dss = np.polynomial.polynomial.polyder(ss)
        for _ in range(30):
            f = np.polynomial.polynomial.polyval(rho, ss) - m * rho
            fp = np.polynomial.polynomial.polyval(rho, dss) - m
            fp = np.where(np.abs(fp) < 1e-12, 1e-12, fp)
            step = f / fp
            rho = rho - step
            if np.nanmax(np.abs(step), initial=0.0) < 1e-10:
                break
        out: FloatArray = np.asarray(rho, dtype=np.float64)
        return out

    def project(self, xyz_cam: FloatArray) -> FloatArray:
        p = _as_points(xyz_cam, 3, "xyz_cam")
        ocam = p @ _OURS_FROM_OCAM  # ours -> ocam (orthonormal inverse)
        X, Y, Z = ocam[:, 0], ocam[:, 1], ocam[:, 2]
        norm = np.hypot(X, Y)
        out = np.empty((len(p), 2))
        on_axis = norm < 1e-12
        safe = np.where(on_axis, 1.0, norm)
        rho = self._rho_for_ratio(Z / safe)
        x = X / safe * rho
        y = Y / safe * rho
        rows = x * self.c + y * self.d + self.center_row_px
        cols = x * self.e + y + self.center_col_px
        rows = np.where(on_axis, self.center_row_px, rows)
        cols = np.where(on_axis, self.center_col_px, cols)
        out[:, 0] = cols
        out[:, 1] = rows
        bad = ~np.isfinite(rho) | (rho < 0) | (on_axis & (Z >= 0))
        out[bad] = np.nan
        return out

    def to_dict(self) -> dict[str, object]:
        # The box file keeps the affine terms together as affine_cde.
        out = _model_dict(self, "ocamcalib", leave_out=("c", "d", "e"))
        out["affine_cde"] = [self.c, self.d, self.e]
        return out


def _numbers(line: str, path: Path, what: str) -> list[float]:
    try:
        return [float(t) for t in line.split()]
    except ValueError as exc:
        raise ConfigError(f"{path}: cannot read {what} from line {line!r}: {exc}") from None


def load_ocamcalib(path: str | Path) -> OCamCalibModel:
    """Read an OCamCalib ``calib_results.txt`` (C-toolbox format) into an ``OCamCalibModel``."""
    p = Path(path)
    text = read_text(p, "OCamCalib file")
    lines = [
        ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")
    ]
    if len(lines) < 5:
        raise ConfigError(
            f"{p}: expected 5 data lines (ss, invpol, centre, affine, size); found {len(lines)}. "
            "Export calib_results.txt from OCamCalib's 'Export data' button."
        )
    ss_line = _numbers(lines[0], p, "the direct polynomial")
    inv_line = _numbers(lines[1], p, "the inverse polynomial")
    centre = _numbers(lines[2], p, "the centre")
    affine = _numbers(lines[3], p, "the affine parameters")
    size = _numbers(lines[4], p, "the image size")
    n_ss, n_inv = int(ss_line[0]), int(inv_line[0])
    if len(ss_line) != n_ss + 1 or n_ss < 2:
        raise ConfigError(
            f"{p}: direct polynomial says {n_ss} coefficients, has {len(ss_line) - 1}"
        )
    if len(inv_line) != n_inv + 1:
        raise ConfigError(
            f"{p}: inverse polynomial says {n_inv} coefficients, has {len(inv_line) - 1}"
        )
    if len(centre) != 2 or len(affine) != 3 or len(size) != 2:
        raise ConfigError(f"{p}: centre needs 2 numbers, affine 3, image size 2")
    height, width = int(size[0]), int(size[1])
    if width <= 0 or height <= 0:
        raise ConfigError(f"{p}: image size {height}x{width} must be positive (height width)")
    return OCamCalibModel(
        width_px=width,
        height_px=height,
        ss=tuple(ss_line[1:]),
        invpol=tuple(inv_line[1:]),
        center_row_px=centre[0],
        center_col_px=centre[1],
        c=affine[0],
        d=affine[1],
        e=affine[2],
    )


def fit_invpol(model: OCamCalibModel, degree: int = 12) -> tuple[float, ...]:
    """Fit OCamCalib's inverse polynomial rho(theta) over the image, as the toolbox exports it."""
    corners = np.array(
        [
            [0, 0],
            [model.width_px - 1, 0],
            [0, model.height_px - 1],
            [model.width_px - 1, model.height_px - 1],
        ],
        dtype=np.float64,
    )
    rho_max = (
        float(
            np.max(
                np.hypot(corners[:, 1] - model.center_row_px, corners[:, 0] - model.center_col_px)
            )
        )
        * 1.05
    )
    rho = np.linspace(0.0, rho_max, 400)
    z = np.polynomial.polynomial.polyval(rho, np.asarray(model.ss))
    theta = np.arctan2(z, rho)
    coeffs = np.polynomial.polynomial.polyfit(theta, rho, degree)
    return tuple(float(x) for x in coeffs)


def save_ocamcalib(model: OCamCalibModel, path: str | Path) -> None:
    """Write ``model`` as an OCamCalib ``calib_results.txt`` that the toolbox and we both read."""
    invpol = model.invpol or fit_invpol(model)
    ss = " ".join(f"{x:e}" for x in model.ss)
    inv = " ".join(f"{x:f}" for x in invpol)
    text = (
        "#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB). "
        "These are used by cam2world\n\n"
        f"{len(model.ss)} {ss} \n\n"
        "#polynomial coefficients for the inverse mapping function (ocam_model.invpol in MATLAB). "
        "These are used by world2cam\n\n"
        f"{len(invpol)} {inv} \n\n"
        '#center: "row" and "column", starting from 0 (C convention)\n\n'
        f"{model.center_row_px:f} {model.center_col_px:f}\n\n"
        '#affine parameters "c", "d", "e"\n\n'
        f"{model.c:f} {model.d:f} {model.e:f}\n\n"
        '#image size: "height" and "width"\n\n'
        f"{model.height_px} {model.width_px}\n\n"
    )
    Path(path).write_text(text, encoding="utf-8")


def look_at_rotation(
    position_mm: ArrayLike, target_mm: ArrayLike, up: ArrayLike = (0, 0, 1)
) -> FloatArray:
    """``R_box_from_cam`` of a camera at ``position_mm`` looking at ``target_mm``.

    The image's up direction (``-y`` of the camera) is as close to ``up`` as possible.
    """
    c = np.asarray(position_mm, dtype=np.float64)
    z = np.asarray(target_mm, dtype=np.float64) - c
    nz = np.linalg.norm(z)
    if nz < 1e-9:
        raise ConfigError("camera look_at_mm equals position_mm; the camera must look somewhere")
    z /= nz
    up_v = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up_v)  # image right = forward x up
    if np.linalg.norm(x) < 1e-9:
        # Looking straight along 'up' (e.g. down from the lid): let +y of the box be image up.
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


@dataclass(frozen=True)
class CameraPose:
    """Pose of a camera in the box frame: ``x_box = R_box_from_cam @ x_cam + position_mm``."""

    R_box_from_cam: FloatArray
    position_mm: FloatArray

    def __post_init__(self) -> None:
        R = np.asarray(self.R_box_from_cam, dtype=np.float64)
        t = np.asarray(self.position_mm, dtype=np.float64).reshape(3)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise ConfigError("R_box_from_cam must be a 3x3 rotation matrix (orthonormal)")
        if np.linalg.det(R) < 0:
            raise ConfigError("R_box_from_cam has determinant -1 (a reflection); fix the axes")
        object.__setattr__(self, "R_box_from_cam", R)
        object.__setattr__(self, "position_mm", t)

    def cam_from_box(self, p_box_mm: FloatArray) -> FloatArray:
        """(N, 3) box points -> (N, 3) camera-frame points."""
        return (np.asarray(p_box_mm, dtype=np.float64) - self.position_mm) @ self.R_box_from_cam

    def box_from_cam(self, p_cam_mm: FloatArray) -> FloatArray:
        return np.asarray(p_cam_mm, dtype=np.float64) @ self.R_box_from_cam.T + self.position_mm


@dataclass(frozen=True)
class Camera:
    """One camera of a box: id, intrinsic model, pose, frame rate and how it captures."""

    id: str
    model: CameraModel
    pose: CameraPose
    fps: float = 30.0
    extra: dict[str, object] = field(default_factory=dict, compare=False)
    capture: CaptureSettings = field(default_factory=CaptureSettings)

    @property
    def width_px(self) -> int:
        return self.model.width_px

    @property
    def height_px(self) -> int:
        return self.model.height_px

    def rays_box(self, uv_px: FloatArray) -> FloatArray:
        """(N, 2) pixels -> (N, 3) unit ray directions in the box frame (paper Eq. 5)."""
        return self.model.pixel_to_ray(uv_px) @ self.pose.R_box_from_cam.T

    def project_box(self, p_box_mm: FloatArray) -> FloatArray:
        """(N, 3) box points in mm -> (N, 2) pixels; NaN behind the camera."""
        return self.model.project(self.pose.cam_from_box(p_box_mm))

    def project_box_jacobian(self, p_box_mm: Sequence[float]) -> PointJacobian:
        """One box point (mm) -> ``(u, v, du/dp, dv/dp)`` in plain floats (NaN behind the
        camera): analytic for the pinhole model, central differences (1e-3 mm) otherwise."""
        jac = getattr(self.model, "project_jacobian", None)
        if jac is None:
            p = np.asarray(p_box_mm, dtype=np.float64).reshape(1, 3)
            proj = self.project_box(p + _JAC_OFFSETS)
            J = (proj[1:4] - proj[4:7]) / (2 * _JAC_STEP_MM)
            ju, jv = J[:, 0].tolist(), J[:, 1].tolist()
            return (
                float(proj[0, 0]),
                float(proj[0, 1]),
                (ju[0], ju[1], ju[2]),
                (jv[0], jv[1], jv[2]),
            )
        R, c = self._rotation_rows
        d0, d1, d2 = (float(p_box_mm[i]) - c[i] for i in range(3))
        # x_cam = (p - c) @ R, so d x_cam_j / d p_i = R[i][j].
        xc = [d0 * R[0][j] + d1 * R[1][j] + d2 * R[2][j] for j in range(3)]
        u, v, (a0, a1, a2), (b0, b1, b2) = jac(xc)
        r0, r1, r2 = R
        return (
            u,
            v,
            (
                a0 * r0[0] + a1 * r0[1] + a2 * r0[2],
                a0 * r1[0] + a1 * r1[1] + a2 * r1[2],
                a0 * r2[0] + a1 * r2[1] + a2 * r2[2],
            ),
            (
                b0 * r0[0] + b1 * r0[1] + b2 * r0[2],
                b0 * r1[0] + b1 * r1[1] + b2 * r1[2],
                b0 * r2[0] + b1 * r2[1] + b2 * r2[2],
            ),
        )

    @functools.cached_property
    def _rotation_rows(self) -> tuple[list[list[float]], list[float]]:
        """``R_box_from_cam`` and the centre as plain floats (for one-point maths)."""
        return self.pose.R_box_from_cam.tolist(), self.pose.position_mm.tolist()

    def in_image(self, uv_px: FloatArray, margin_px: float = 0.0) -> NDArray[np.bool_]:
        uv = np.asarray(uv_px, dtype=np.float64)
        return (
            np.isfinite(uv).all(axis=1)
            & (uv[:, 0] >= -0.5 + margin_px)
            & (uv[:, 0] <= self.width_px - 0.5 - margin_px)
            & (uv[:, 1] >= -0.5 + margin_px)
            & (uv[:, 1] <= self.height_px - 0.5 - margin_px)
        )

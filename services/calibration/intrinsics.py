"""Intrinsic calibration from checkerboard or ChArUco views (pure core: arrays in, models out).

Steps: ``detect_corners`` (``cv2.findChessboardCorners`` + ``cornerSubPix``, or
``cv2.aruco.CharucoDetector`` for ChArUco boards, which may be partly visible) on each view;
``calibrate_intrinsics`` runs ``cv2.calibrateCamera`` (pinhole + k1, k2, p1, p2, k3), computes each
view's reprojection error, drops the worst view while it is above the threshold and re-solves, and
refuses to answer with too few usable views or with views that do not constrain the focal length
(all boards facing the camera squarely). ``fit_scaramuzza`` then expresses the calibrated camera as
Scaramuzza's polynomial (a0, a2, a3, a4; a1 = 0) with the stretch c = fy/fx, so the result can be
written as an OCamCalib ``calib_results.txt`` that MATLAB/OCamCalib users and PortCAS share.

``Coverage`` counts detected corners in a 3 x 3 grid of the image and tells the user where the
board has not been yet (distortion is only known where the board went).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from portcas.camera import FloatArray, OCamCalibModel, PinholeModel, fit_invpol
from portcas.errors import CalibrationError

__all__ = [
    "BoardSpec",
    "Coverage",
    "IntrinsicsResult",
    "ViewReport",
    "ViewSelector",
    "calibrate_intrinsics",
    "detect_corners",
    "fit_scaramuzza",
    "ocam_round_trip_px",
    "view_is_new",
]

MIN_VIEWS = 6
MIN_TILT_DEG = 10.0


MIN_CORNERS_PER_VIEW = 8


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board with ``cols`` x ``rows`` *inner* corners and squares of ``square_mm``.

    ``kind = "checkerboard"``: a plain chessboard (every corner must be found). ``kind = "charuco"``:
    an OpenCV ChArUco board of (cols + 1) x (rows + 1) squares with ArUco markers of ``marker_mm``
    from ``dictionary`` in the white squares; partly visible boards still count, since every corner
    is identified by its markers.
    """

    cols: int = 9
    rows: int = 6
    square_mm: float = 20.0
    kind: str = "checkerboard"
    marker_mm: float = 0.0
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.kind not in ("checkerboard", "charuco"):
            raise CalibrationError(f"board kind {self.kind!r}; expected checkerboard or charuco")
        if (
            self.cols < 3
            or self.rows < 3
            or (self.kind == "checkerboard" and self.cols == self.rows)
        ):
            raise CalibrationError(
                f"board {self.cols}x{self.rows} inner corners: need at least 3x3 and different "
                "counts along the two sides (e.g. 9x6) so its orientation is unambiguous"
            )
        if not math.isfinite(self.square_mm) or self.square_mm <= 0:
            raise CalibrationError(f"board square_mm = {self.square_mm}; expected a size in mm > 0")
        if self.kind == "charuco":
            if not 0 < self.marker_mm < self.square_mm:
                raise CalibrationError(
                    f"ChArUco marker_mm = {self.marker_mm}; expected 0 < marker < square "
                    f"({self.square_mm} mm), typically 0.75 x the square"
                )
            import cv2

            if not hasattr(cv2.aruco, self.dictionary):
                raise CalibrationError(
                    f"ArUco dictionary {self.dictionary!r} unknown; use e.g. DICT_4X4_50, "
                    "DICT_5X5_100 or DICT_6X6_250"
                )

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    def object_points(self) -> FloatArray:
        """(cols*rows, 3) corner positions on the board plane (z = 0), row-major as OpenCV
        (for ChArUco: indexed by the corner id)."""
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * self.square_mm

    def charuco_board(self) -> Any:
        """The ``cv2.aruco.CharucoBoard`` (lengths in mm)."""
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            (self.cols + 1, self.rows + 1), self.square_mm, self.marker_mm, d
        )


def _detect_charuco(grey: np.ndarray, board: BoardSpec) -> FloatArray | None:
    import cv2

    detector = cv2.aruco.CharucoDetector(board.charuco_board())
    corners, ids, _, _ = detector.detectBoard(grey)
    if ids is None or len(ids) < MIN_CORNERS_PER_VIEW:
        return None
    out = np.full((board.n_corners, 2), np.nan)
    out[np.asarray(ids).ravel()] = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    return out


def detect_corners(image: np.ndarray, board: BoardSpec) -> FloatArray | None:
    """Sub-pixel inner corners ``(cols*rows, 2)`` of ``board`` in ``image`` (grey or BGR), or None.

    ChArUco boards may be partly visible: corners not found are NaN rows (at least 8 are found).
    """
    import cv2

    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if board.kind == "charuco":
        return _detect_charuco(grey, board)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(grey, (board.cols, board.rows), flags=flags)
    if not found or corners is None:
        return None
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60, 1e-4)
    # Search window: a third of the smallest corner spacing, at least 3 px.
    c = corners.reshape(board.rows, board.cols, 2)
    spacing = min(
        np.linalg.norm(np.diff(c, axis=0), axis=2).min(),
        np.linalg.norm(np.diff(c, axis=1), axis=2).min(),
    )
    win = int(max(3, min(11, spacing / 3)))
    corners = cv2.cornerSubPix(grey, corners, (win, win), (-1, -1), crit)
    return np.asarray(corners, dtype=np.float64).reshape(-1, 2)


_CELL_NAMES = (
    ("top-left", "top", "top-right"),
    ("left", "centre", "right"),
    ("bottom-left", "bottom", "bottom-right"),
)


@dataclass
class Coverage:
    """Corner counts in a 3 x 3 grid over the image; guidance for where to move the board."""

    width_px: int
    height_px: int
    counts: np.ndarray = field(default_factory=lambda: np.zeros((3, 3), dtype=int))

    def add(self, corners_px: FloatArray) -> None:
        uv = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
        uv = uv[np.isfinite(uv).all(axis=1)]
        col = np.clip((uv[:, 0] / self.width_px * 3).astype(int), 0, 2)
        row = np.clip((uv[:, 1] / self.height_px * 3).astype(int), 0, 2)
        np.add.at(self.counts, (row, col), 1)

    def missing(self, min_corners: int = 20) -> list[str]:
        return [
            _CELL_NAMES[r][c] for r in range(3) for c in range(3) if self.counts[r, c] < min_corners
        ]

    def fraction(self, min_corners: int = 20) -> float:
        return float((self.counts >= min_corners).mean())

    def text(self) -> str:
        rows = [" ".join(f"{n:5d}" for n in r) for r in self.counts]
        miss = self.missing()
        hint = f"; move the board to: {', '.join(miss)}" if miss else "; every region covered"
        return "corners per image region:\n  " + "\n  ".join(rows) + hint

    def to_dict(self) -> dict[str, object]:
        return {
            "counts": self.counts.tolist(),
            "missing": self.missing(),
            "fraction": self.fraction(),
        }


def mean_shift_px(a: FloatArray, b: FloatArray) -> float:
    """Mean distance between the corners two views share (inf if they share none)."""
    d = np.linalg.norm(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64), axis=1)
    d = d[np.isfinite(d)]
    return float(d.mean()) if len(d) else math.inf


def view_is_new(
    corners_px: FloatArray, accepted: Sequence[FloatArray], min_shift_px: float
) -> bool:
    """True if the board moved at least ``min_shift_px`` (mean corner shift) from every kept view."""
    return all(mean_shift_px(corners_px, a) >= min_shift_px for a in accepted)


class ViewSelector:
    """Chooses views from a stream: the board must be held still (two consecutive detections
    within ``steady_px``) and have moved ``min_shift_px`` from every view kept so far."""

    def __init__(self, min_shift_px: float = 40.0, steady_px: float = 1.5) -> None:
        self.min_shift_px = min_shift_px
        self.steady_px = steady_px
        self.kept: list[FloatArray] = []
        self._prev: FloatArray | None = None

    def offer(self, corners_px: FloatArray | None) -> bool:
        """Feed one frame's corners (None = not found); True if this view should be kept."""
        prev, self._prev = self._prev, corners_px
        if corners_px is None or prev is None or prev.shape != corners_px.shape:
            return False
        if mean_shift_px(corners_px, prev) > self.steady_px:
            return False
        if not view_is_new(corners_px, self.kept, self.min_shift_px):
            return False
        self.kept.append(np.asarray(corners_px, dtype=np.float64))
        return True


@dataclass(frozen=True)
class ViewReport:
    name: str
    found: bool
    used: bool
    error_px: float  # rms reprojection error in the final solve (NaN if not found)
    reason: str = ""

    def to_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "found": self.found,
            "used": self.used,
            "error_px": None if math.isnan(self.error_px) else self.error_px,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class IntrinsicsResult:
    model: PinholeModel
    rms_px: float
    views: tuple[ViewReport, ...]
    coverage: Coverage
    max_tilt_deg: float

    @property
    def n_used(self) -> int:
        return sum(v.used for v in self.views)

    def to_dict(self) -> dict[str, object]:
        return {
            "model": self.model.to_dict(),
            "rms_px": self.rms_px,
            "n_used": self.n_used,
            "n_views": len(self.views),
            "max_tilt_deg": self.max_tilt_deg,
            "views": [v.to_dict() for v in self.views],
            "coverage": self.coverage.to_dict(),
        }


def _view_errors(
    objs: list[FloatArray],
    img: list[FloatArray],
    K: FloatArray,
    dist: FloatArray,
    rvecs: Sequence[np.ndarray],
    tvecs: Sequence[np.ndarray],
) -> FloatArray:
    import cv2

    errs = []
    for obj, pts, r, t in zip(objs, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(obj, r, t, K, dist)
        errs.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - pts) ** 2, axis=1)))))
    return np.asarray(errs)


def calibrate_intrinsics(
    corners: Sequence[FloatArray | None],
    board: BoardSpec,
    width_px: int,
    height_px: int,
    names: Sequence[str] | None = None,
    max_view_error_px: float = 1.0,
    min_views: int = MIN_VIEWS,
    zero_tangent: bool = False,
) -> IntrinsicsResult:
    """Calibrate a pinhole + distortion camera from per-view corners (None = board not found).

    Views whose rms reprojection error exceeds ``max_view_error_px`` (and 3x the median) are dropped
    one at a time, worst first, re-solving each time. ``zero_tangent`` fixes p1 = p2 = 0 (the
    OCamCalib polynomial cannot represent tangential distortion). Raises ``CalibrationError`` with advice when
    fewer than ``min_views`` usable views remain or the views do not constrain the focal length.
    """
    import cv2

    names = list(names) if names is not None else [f"view{i:03d}" for i in range(len(corners))]
    if len(names) != len(corners):
        raise CalibrationError(f"{len(names)} names for {len(corners)} views")
    n_pts = board.n_corners
    obj_all = board.object_points()
    coverage = Coverage(width_px, height_px)
    reports: dict[int, ViewReport] = {}
    usable: list[int] = []
    found: dict[int, np.ndarray] = {}  # view -> mask of the corners it saw
    for i, c in enumerate(corners):
        if c is None:
            reports[i] = ViewReport(names[i], False, False, math.nan, "board not found")
            continue
        arr = np.asarray(c, dtype=np.float64)
        if arr.shape != (n_pts, 2):
            reports[i] = ViewReport(
                names[i], False, False, math.nan, f"expected {n_pts} corners, got {arr.shape}"
            )
            continue
        mask = np.isfinite(arr).all(axis=1)
        partial_ok = board.kind == "charuco" and mask.sum() >= MIN_CORNERS_PER_VIEW
        if not (mask.all() or partial_ok):
            reports[i] = ViewReport(
                names[i], False, False, math.nan, f"only {int(mask.sum())} of {n_pts} corners found"
            )
            continue
        s = np.linalg.svd(obj_all[mask, :2] - obj_all[mask, :2].mean(axis=0), compute_uv=False)
        if s[1] < 1e-3 * s[0]:
            reports[i] = ViewReport(
                names[i], False, False, math.nan, "corners found lie on one line"
            )
            continue
        usable.append(i)
        found[i] = mask
        coverage.add(arr)

    def too_few(k: int, why: str) -> CalibrationError:
        miss = coverage.missing()
        where = f" Cover these image regions too: {', '.join(miss)}." if miss else ""
        return CalibrationError(
            f"only {k} usable checkerboard view(s) of {len(corners)} ({why}); intrinsic "
            f"calibration needs at least {min_views}. Capture more views of the {board.cols}x"
            f"{board.rows} board, tilted 20-45 degrees in different directions.{where}"
        )

    if len(usable) < min_views:
        raise too_few(len(usable), "the board was not found in the others")
    flags = cv2.CALIB_ZERO_TANGENT_DIST if zero_tangent else 0
    while True:
        img = [np.asarray(corners[i], dtype=np.float64)[found[i]] for i in usable]
        objs = [obj_all[found[i]] for i in usable]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            [o.astype(np.float32) for o in objs],
            [p.astype(np.float32) for p in img],
            (width_px, height_px),
            None,
            None,
            flags=flags,
        )
        K = np.asarray(K, dtype=np.float64)
        dist = np.asarray(dist, dtype=np.float64)
        errs = _view_errors(objs, img, K, dist, rvecs, tvecs)
        worst = int(np.argmax(errs))
        limit = max(max_view_error_px, 3.0 * float(np.median(errs)))
        if errs[worst] <= limit:
            break
        if len(usable) - 1 < min_views:
            raise too_few(
                len(usable) - 1,
                f"view {names[usable[worst]]} has {errs[worst]:.2f} px error, above {limit:.2f} px",
            )
        i = usable.pop(worst)
        reports[i] = ViewReport(
            names[i],
            True,
            False,
            float(errs[worst]),
            f"rejected: {errs[worst]:.2f} px > {limit:.2f} px",
        )
    tilts = []
    for r in rvecs:
        R, _ = cv2.Rodrigues(r)
        tilts.append(math.degrees(math.acos(min(1.0, abs(float(R[2, 2]))))))
    max_tilt = float(max(tilts))
    if max_tilt < MIN_TILT_DEG:
        raise CalibrationError(
            f"every usable view shows the board almost square to the camera (largest tilt "
            f"{max_tilt:.1f} deg); the focal length is then unknown. Tilt the board 20-45 degrees "
            "in several directions"
        )
    for k, i in enumerate(usable):
        reports[i] = ViewReport(names[i], True, True, float(errs[k]))
    model = PinholeModel.from_matrix(width_px, height_px, K.tolist(), np.ravel(dist)[:5].tolist())
    return IntrinsicsResult(
        model, float(rms), tuple(reports[i] for i in range(len(corners))), coverage, max_tilt
    )


def _image_grid(width_px: int, height_px: int, n: int = 41) -> FloatArray:
    u = np.linspace(0, width_px - 1, n)
    v = np.linspace(0, height_px - 1, max(3, int(n * height_px / width_px)))
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def fit_scaramuzza(model: PinholeModel, degree: int = 4) -> tuple[OCamCalibModel, float]:
    """Scaramuzza polynomial model of ``model`` (a1 = 0) and its worst pixel error over the image.

    The distortion centre is the principal point, the stretch ``c = fy/fx`` (d = e = 0), and
    a0, a2..a_degree are least-squares fitted to the pinhole camera's rays on a grid of pixels, then
    refined together with the centre and the stretch (c, d, e) on pixel error. Tangential
    distortion has no exact counterpart in the polynomial model; what the centre and stretch cannot
    absorb shows up in the returned error.
    """
    from scipy.optimize import least_squares

    if degree < 2:
        raise CalibrationError(f"Scaramuzza degree {degree}; use 2-8 (OCamCalib default 4)")
    uv = _image_grid(model.width_px, model.height_px)
    rays = model.pixel_to_ray(uv)
    c = model.fy_px / model.fx_px
    x = (uv[:, 1] - model.cy_px) / c  # OCamCalib x runs along the rows
    y = uv[:, 0] - model.cx_px
    rho = np.hypot(x, y)
    # OCamCalib axes: X = our y, Y = our x, Z = -our z.
    m = -rays[:, 2] / np.maximum(np.hypot(rays[:, 0], rays[:, 1]), 1e-12)
    keep = rho > 1e-6
    scale = float(rho.max())
    r = rho[keep] / scale
    powers = [0, *range(2, degree + 1)]
    A = np.stack([r**k for k in powers], axis=1)
    coef, *_ = np.linalg.lstsq(A, m[keep] * r, rcond=None)

    n_c = len(powers)

    def build(x: FloatArray) -> OCamCalibModel:
        ss = np.zeros(degree + 1)
        for k, a in zip(powers, x[:n_c], strict=True):
            ss[k] = a * scale / scale**k
        row0, col0, cc, dd, ee = x[n_c:]
        return OCamCalibModel(
            model.width_px,
            model.height_px,
            tuple(float(s) for s in ss),
            (),
            model.cy_px + row0,
            model.cx_px + col0,
            c + cc,
            dd,
            ee,
        )

    def resid(x: FloatArray) -> FloatArray:
        d = build(x).project(rays) - uv
        return np.where(np.isfinite(d), d, 1e3).ravel()

    # Coefficients first, then centre and stretch too (they absorb tangential distortion).
    x0 = np.concatenate([coef, np.zeros(5)])
    sol = least_squares(resid, x0, x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    ocam = build(sol.x)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", np.exceptions.RankWarning)
        invpol = fit_invpol(ocam)
    ocam = dataclasses.replace(ocam, invpol=invpol)
    err = np.linalg.norm(ocam.project(rays) - uv, axis=1)
    return ocam, float(np.max(err))


def ocam_round_trip_px(written: OCamCalibModel, loaded: OCamCalibModel) -> float:
    """Worst pixel error of pixel -> ray (``written``) -> pixel (``loaded``) over the image, and of
    ``loaded``'s own pixel -> ray -> pixel."""
    uv = _image_grid(written.width_px, written.height_px)
    a = np.linalg.norm(loaded.project(written.pixel_to_ray(uv)) - uv, axis=1)
    b = np.linalg.norm(loaded.project(loaded.pixel_to_ray(uv)) - uv, axis=1)
    return float(max(np.max(a), np.max(b)))

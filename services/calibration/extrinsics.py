"""Extrinsic calibration of a box from known 3-D points (pure core: arrays in, a new box out).

The trainee puts the instrument tip on known points (the 5 x 5 grid at 15 mm pitch at two or more
heights, or the corners of a printed board at a known place). For every camera:

1. pixels -> unit rays through the camera's own intrinsic model (``pixel_to_ray``), so the same code
   serves pinhole and Scaramuzza/OCamCalib cameras; rays -> normalised coordinates (K = I);
2. ``cv2.solvePnP`` (iterative LM) from the nominal pose as the first guess, compared with a
   guess-free ``SOLVEPNP_SQPNP`` solution; the lower robust reprojection cost wins;
3. all camera poses refined together by ``scipy.optimize.least_squares`` on pixel reprojection
   error through ``Camera.project_box`` with a robust ``soft_l1`` loss (``f_scale`` ~ 1 px),
   optionally with each camera's focal length (``refine_focal``; needs two or more heights).

Every ``holdout_every``-th point is kept out of the fit and triangulated with the nominal and the
calibrated box, so the report shows 3-D error on points the fit never saw, not only reprojection.
Inputs that cannot give a trustworthy box raise ``CalibrationError`` (fewer than 6 points, collinear
points, coplanar points when the focal length is refined, a camera that sees too few points, a
fit that does not explain the observations).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from portcas.box import Box
from portcas.camera import Camera, CameraModel, CameraPose, FloatArray, OCamCalibModel, PinholeModel
from portcas.errors import CalibrationError
from services.calibration.geometry import AccuracyTable, accuracy_table, triangulate_box

__all__ = [
    "CameraFit",
    "ExtrinsicsResult",
    "PointObservations",
    "calibrate_extrinsics",
    "check_point_set",
    "rotation_angle_deg",
    "scale_focal",
]

log = logging.getLogger("portcas.calibration")

MIN_POINTS = 6
# Relative singular-value thresholds of the centred point cloud.
COLLINEAR_RATIO = 1e-3
COPLANAR_RATIO = 1e-3


@dataclass(frozen=True)
class PointObservations:
    """Known points and where each camera of a box saw them.

    ``points_mm`` ``(N, 3)`` box frame; ``uv_px`` ``(C, N, 2)`` in the order of ``camera_ids``
    (which must be the box's camera order); NaN = not seen.
    """

    point_ids: tuple[str, ...]
    points_mm: FloatArray
    camera_ids: tuple[str, ...]
    uv_px: FloatArray

    def __post_init__(self) -> None:
        p = np.asarray(self.points_mm, dtype=np.float64)
        uv = np.asarray(self.uv_px, dtype=np.float64)
        n = len(self.point_ids)
        if p.shape != (n, 3) or not np.all(np.isfinite(p)):
            raise CalibrationError(f"points_mm must be ({n}, 3) finite mm; got {p.shape}")
        if uv.shape != (len(self.camera_ids), n, 2):
            raise CalibrationError(
                f"uv_px must be ({len(self.camera_ids)}, {n}, 2) pixels; got {uv.shape}"
            )
        object.__setattr__(self, "points_mm", p)
        object.__setattr__(self, "uv_px", uv)

    def for_box(self, box: Box) -> PointObservations:
        """The same observations with cameras in ``box``'s order (cameras it lacks are all-NaN)."""
        unknown = sorted(set(self.camera_ids) - set(box.camera_ids))
        if unknown:
            raise CalibrationError(
                f"observations name camera(s) {unknown} that box {box.id!r} ({box.source}) does "
                f"not have; its cameras are {list(box.camera_ids)}"
            )
        uv = np.full((len(box.cameras), len(self.point_ids), 2), np.nan)
        for i, cid in enumerate(box.camera_ids):
            if cid in self.camera_ids:
                uv[i] = self.uv_px[self.camera_ids.index(cid)]
        return PointObservations(self.point_ids, self.points_mm, box.camera_ids, uv)

    def subset(self, mask: np.ndarray) -> PointObservations:
        m = np.asarray(mask, dtype=bool)
        ids = tuple(pid for pid, keep in zip(self.point_ids, m, strict=True) if keep)
        return PointObservations(ids, self.points_mm[m], self.camera_ids, self.uv_px[:, m])


@dataclass(frozen=True)
class CameraFit:
    """What calibration did to one camera."""

    camera_id: str
    n_points: int
    n_outliers: int
    rms_nominal_px: float
    rms_px: float
    rotation_change_deg: float
    position_change_mm: float
    focal_change_pct: float = 0.0

    def to_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class ExtrinsicsResult:
    """The calibrated box and the evidence: per-camera fits and 3-D error before and after."""

    box: Box
    cameras: tuple[CameraFit, ...]
    fit_before: AccuracyTable
    fit_after: AccuracyTable
    holdout_before: AccuracyTable | None
    holdout_after: AccuracyTable | None
    holdout_ids: tuple[str, ...]
    coplanar: bool
    warnings: tuple[str, ...] = field(default=())

    def to_dict(self) -> dict[str, object]:
        return {
            "cameras": [c.to_dict() for c in self.cameras],
            "fit_before": self.fit_before.to_dict(),
            "fit_after": self.fit_after.to_dict(),
            "holdout_before": self.holdout_before.to_dict() if self.holdout_before else None,
            "holdout_after": self.holdout_after.to_dict() if self.holdout_after else None,
            "holdout_ids": list(self.holdout_ids),
            "coplanar": self.coplanar,
            "warnings": list(self.warnings),
        }


def rotation_angle_deg(R_a: FloatArray, R_b: FloatArray) -> float:
    """Angle of the rotation taking ``R_a`` to ``R_b`` in degrees."""
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def check_point_set(points_mm: FloatArray, where: str, need_3d: bool = False) -> bool:
    """Raise ``CalibrationError`` for fewer than 6 or collinear points; return True if coplanar.

    ``need_3d`` makes coplanar points an error too (for solvers that need depth variation).
    """
    p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    if len(p) < MIN_POINTS:
        raise CalibrationError(
            f"{where}: {len(p)} known point(s); a camera pose needs at least {MIN_POINTS}. "
            "Place the tip on more grid points."
        )
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if s[0] < 1e-9 or s[1] / s[0] < COLLINEAR_RATIO:
        raise CalibrationError(
            f"{where}: the {len(p)} points are collinear (all on one line), which leaves the "
            "rotation about that line unknown; use points spread over the grid (e.g. the 5 x 5 "
            "grid), not a single row"
        )
    coplanar = bool(s[2] / s[0] < COPLANAR_RATIO)
    if coplanar and need_3d:
        raise CalibrationError(
            f"{where}: all {len(p)} points lie in one plane; this solver needs depth variation. "
            "Add a second height (e.g. --heights 0,20 with a 20 mm spacer block)"
        )
    return coplanar


def _pose_from_rvec(rvec: FloatArray, tvec: FloatArray) -> CameraPose:
    import cv2

    R_cam_from_box, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    R = np.asarray(R_cam_from_box, dtype=np.float64).T
    return CameraPose(R, -R @ np.asarray(tvec, dtype=np.float64).reshape(3))


def _focal_px(model: CameraModel) -> float:
    if isinstance(model, PinholeModel):
        return model.fx_px
    if isinstance(model, OCamCalibModel):
        return -model.ss[0]
    return math.nan


def _residual_px(cam: Camera, pose: CameraPose, pts: FloatArray, uv: FloatArray) -> FloatArray:
    """(N,) pixel distances; a point the pose puts behind the camera counts as 1e4 px."""
    pred = cam.model.project(pose.cam_from_box(pts))
    r = np.linalg.norm(pred - uv, axis=1)
    return np.where(np.isfinite(r), r, 1e4)


def _robust_cost(r_px: FloatArray, f_scale_px: float) -> float:
    z = (r_px / f_scale_px) ** 2
    return float(np.sum(2.0 * (np.sqrt(1.0 + z) - 1.0)))


def _initial_pose(cam: Camera, pts: FloatArray, uv: FloatArray, f_scale_px: float) -> CameraPose:
    """solvePnP on normalised coordinates from the nominal pose, or SQPnP if that fits better."""
    import cv2

    rays = cam.model.pixel_to_ray(uv)
    front = rays[:, 2] > 0.05
    if front.sum() < MIN_POINTS:
        return cam.pose
    xn = (rays[front, :2] / rays[front, 2:3]).reshape(-1, 1, 2)
    obj = pts[front].reshape(-1, 1, 3)
    R0 = cam.pose.R_box_from_cam
    rvec0, _ = cv2.Rodrigues(R0.T)
    tvec0 = (-R0.T @ cam.pose.position_mm).reshape(3, 1)
    candidates = [cam.pose]
    ok, rvec, tvec = cv2.solvePnP(
        obj, xn, np.eye(3), None, rvec0.copy(), tvec0.copy(), True, cv2.SOLVEPNP_ITERATIVE
    )
    if ok:
        candidates.append(_pose_from_rvec(np.asarray(rvec, float), np.asarray(tvec, float)))
    ok, rvec, tvec = cv2.solvePnP(obj, xn, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
    if ok:
        candidates.append(_pose_from_rvec(np.asarray(rvec, float), np.asarray(tvec, float)))
    costs = [_robust_cost(_residual_px(cam, p, pts, uv), f_scale_px) for p in candidates]
    return candidates[int(np.argmin(costs))]


def _rotvec_matrix(w: FloatArray) -> FloatArray:
    from libs.virtualscene.build_errors import axis_angle_matrix

    return axis_angle_matrix(w, float(np.linalg.norm(w)))


def scale_focal(model: CameraModel, k: float) -> CameraModel:
    """The same camera with its focal length (image scale about the centre) multiplied by ``k``."""
    if isinstance(model, PinholeModel):
        return dataclasses.replace(model, fx_px=model.fx_px * k, fy_px=model.fy_px * k)
    if isinstance(model, OCamCalibModel):
        # rho' = k rho: P'(rho') = k P(rho' / k), so a_i' = a_i k^(1 - i); invpol scales by k.
        ss = tuple(a * k ** (1 - i) for i, a in enumerate(model.ss))
        return dataclasses.replace(model, ss=ss, invpol=tuple(a * k for a in model.invpol))
    raise CalibrationError(f"cannot refine the focal length of a {type(model).__name__}")


def _refine(
    cams: list[Camera],
    poses: list[CameraPose],
    pts: FloatArray,
    uv: FloatArray,
    seen: np.ndarray,
    f_scale_px: float,
    refine_focal: bool,
) -> tuple[list[CameraPose], list[CameraModel]]:
    """Joint robust refinement of all poses (and focal lengths); parameters are corrections
    (rotation vector, mm[, log focal scale]) per camera."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    C = len(cams)
    P = 7 if refine_focal else 6
    counts = [int(seen[i].sum()) for i in range(C)]
    offsets = np.concatenate([[0], np.cumsum([2 * n for n in counts])])

    def unpack(x: FloatArray) -> tuple[list[CameraPose], list[CameraModel]]:
        out, models = [], []
        for i in range(C):
            w, dp = x[P * i : P * i + 3], x[P * i + 3 : P * i + 6]
            out.append(
                CameraPose(_rotvec_matrix(w) @ poses[i].R_box_from_cam, poses[i].position_mm + dp)
            )
            models.append(
                scale_focal(cams[i].model, math.exp(x[P * i + 6]))
                if refine_focal
                else cams[i].model
            )
        return out, models

    def fun(x: FloatArray) -> FloatArray:
        res = np.empty(offsets[-1])
        for i, (pose, model) in enumerate(zip(*unpack(x), strict=True)):
            m = seen[i]
            pred = model.project(pose.cam_from_box(pts[m]))
            d = pred - uv[i, m]
            res[offsets[i] : offsets[i + 1]] = np.where(np.isfinite(d), d, 1e4).ravel()
        return res

    sparsity = lil_matrix((int(offsets[-1]), P * C), dtype=int)
    for i in range(C):
        sparsity[offsets[i] : offsets[i + 1], P * i : P * i + P] = 1
    # Scale: 1 mrad of rotation ~ 1 mm of translation at ~180 mm working distance.
    x_scale = np.tile([1e-3, 1e-3, 1e-3, 0.2, 0.2, 0.2, 1e-3][:P], C)
    sol = least_squares(
        fun,
        np.zeros(P * C),
        loss="soft_l1",
        f_scale=f_scale_px,
        method="trf",
        jac_sparsity=sparsity,
        x_scale=x_scale,
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
        max_nfev=200,
    )
    return unpack(sol.x)


def calibrate_extrinsics(
    nominal: Box,
    obs: PointObservations,
    holdout_every: int = 4,
    f_scale_px: float = 1.0,
    outlier_px: float = 5.0,
    max_rms_px: float = 2.0,
    min_inlier_fraction: float = 0.8,
    refine_focal: bool = False,
) -> ExtrinsicsResult:
    """Solve every camera pose of ``nominal`` from ``obs``; see the module docstring.

    ``refine_focal`` also refines each camera's focal length (for boxes whose intrinsics are only
    nominal, e.g. ``fov_deg``); it needs points at two or more heights. Returns the calibrated box
    (intrinsics untouched unless ``refine_focal``) with per-camera fits and 3-D error tables.
    Raises ``CalibrationError`` when the input is degenerate or the fit does not explain it.
    """
    obs = obs.for_box(nominal)
    n = len(obs.point_ids)
    if n == 0:
        raise CalibrationError("no known points were observed; record at least 6 points")
    if holdout_every < 0 or holdout_every == 1:
        raise CalibrationError(
            f"holdout_every = {holdout_every}; use 0 (no held-out points) or >= 2"
        )
    holdout = np.zeros(n, dtype=bool)
    if holdout_every >= 2:
        holdout[holdout_every - 1 :: holdout_every] = True
    train = ~holdout
    pts = obs.points_mm[train]
    uv = obs.uv_px[:, train]
    seen: np.ndarray = np.isfinite(uv).all(axis=2)
    coplanar = check_point_set(pts[seen.any(axis=0)], "training points")
    warnings: list[str] = []
    if coplanar:
        warnings.append(
            "all training points lie in one plane: poses are solved, but a second height "
            "(--heights 0,20) makes them far better conditioned"
        )
    cams = list(nominal.cameras)
    for i, cam in enumerate(cams):
        k = int(seen[i].sum())
        if k == 0:
            raise CalibrationError(
                f"camera {cam.id!r} sees none of the {len(pts)} training points; check that it "
                "is connected, its segmenter runs and it is aimed at the grid"
            )
        check_point_set(
            pts[seen[i]], f"camera {cam.id!r} (sees {k} training points)", need_3d=refine_focal
        )

    poses = [
        _initial_pose(cam, pts[seen[i]], uv[i, seen[i]], f_scale_px) for i, cam in enumerate(cams)
    ]
    poses, models = _refine(cams, poses, pts, uv, seen, f_scale_px, refine_focal)

    fits = []
    for i, cam in enumerate(cams):
        R_new = poses[i].R_box_from_cam
        r0 = _residual_px(cam, cam.pose, pts[seen[i]], uv[i, seen[i]])
        new_cam = Camera(cam.id, models[i], poses[i], cam.fps, dict(cam.extra), cam.capture)
        r = _residual_px(new_cam, poses[i], pts[seen[i]], uv[i, seen[i]])
        inlier = r < outlier_px
        rms = float(np.sqrt(np.mean(r[inlier] ** 2))) if np.any(inlier) else math.inf
        frac = float(inlier.mean())
        if frac < min_inlier_fraction or rms > max_rms_px:
            raise CalibrationError(
                f"camera {cam.id!r}: the best pose explains only {100 * frac:.0f}% of its "
                f"{len(r)} points within {outlier_px} px (inlier rms {rms:.2f} px, limit "
                f"{max_rms_px} px). Check that the points were recorded in the listed order, the "
                "tip was on each point, and the camera's intrinsics are calibrated"
            )
        fits.append(
            CameraFit(
                camera_id=cam.id,
                n_points=len(r),
                n_outliers=int((~inlier).sum()),
                rms_nominal_px=float(np.sqrt(np.mean(np.minimum(r0, 1e4) ** 2))),
                rms_px=rms,
                rotation_change_deg=rotation_angle_deg(cam.pose.R_box_from_cam, R_new),
                position_change_mm=float(
                    np.linalg.norm(poses[i].position_mm - cam.pose.position_mm)
                ),
                focal_change_pct=100.0 * (_focal_px(models[i]) / _focal_px(cam.model) - 1.0),
            )
        )
        if fits[-1].rotation_change_deg > 15 or fits[-1].position_change_mm > 50:
            warnings.append(
                f"camera {cam.id!r} moved {fits[-1].rotation_change_deg:.1f} deg / "
                f"{fits[-1].position_change_mm:.1f} mm from its nominal pose; check it is mounted "
                "where the box file says"
            )
    calibrated = nominal.with_cameras(
        [
            Camera(c.id, m, p, c.fps, dict(c.extra), c.capture)
            for c, m, p in zip(cams, models, poses, strict=True)
        ]
    )
    fit_before = accuracy_table(triangulate_box(nominal, uv), pts)
    fit_after = accuracy_table(triangulate_box(calibrated, uv), pts)
    hb = ha = None
    if np.any(holdout):
        uv_h = obs.uv_px[:, holdout]
        if np.any(np.isfinite(uv_h).all(axis=2).sum(axis=0) >= 2):
            hb = accuracy_table(triangulate_box(nominal, uv_h), obs.points_mm[holdout])
            ha = accuracy_table(triangulate_box(calibrated, uv_h), obs.points_mm[holdout])
        else:
            warnings.append("no held-out point was seen by two cameras; held-out error unknown")
    for w in warnings:
        log.warning("%s", w)
    return ExtrinsicsResult(
        box=calibrated,
        cameras=tuple(fits),
        fit_before=fit_before,
        fit_after=fit_after,
        holdout_before=hb,
        holdout_after=ha,
        holdout_ids=tuple(p for p, h in zip(obs.point_ids, holdout, strict=True) if h),
        coplanar=coplanar,
        warnings=tuple(warnings),
    )

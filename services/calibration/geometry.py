"""Shared geometry of calibration: known point sets, projection, triangulation, accuracy table.

Shapes and units: points ``(N, 3)`` in mm in the box frame; observations ``(C, N, 2)`` pixels per
camera of the box (NaN where a camera did not see a point).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from portcas.box import Box
from portcas.camera import FloatArray
from portcas.errors import CalibrationError

__all__ = [
    "AccuracyTable",
    "accuracy_table",
    "grid_points",
    "project_points",
    "triangulate_box",
]

GRID_N = 5
GRID_PITCH_MM = 15.0


def grid_points(
    heights_mm: Sequence[float] = (0.0,), n: int = GRID_N, pitch_mm: float = GRID_PITCH_MM
) -> FloatArray:
    """The paper's accuracy grid (``n`` x ``n`` at ``pitch_mm``, centred on the box origin), at
    each height in ``heights_mm``; ``(n*n*len(heights), 3)`` mm, row-major (y outer, x inner)."""
    if n < 1 or pitch_mm <= 0 or not len(heights_mm):
        raise CalibrationError(
            f"grid needs n >= 1, pitch > 0 and a height; got {n}, {pitch_mm}, {list(heights_mm)}"
        )
    c = (np.arange(n) - (n - 1) / 2.0) * pitch_mm
    gy, gx = np.meshgrid(c, c, indexing="ij")
    layer = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], axis=1)
    out = [layer + np.array([0.0, 0.0, float(h)]) for h in heights_mm]
    return np.concatenate(out, axis=0)


def project_points(box: Box, points_mm: FloatArray) -> FloatArray:
    """``(C, N, 2)`` pixels of ``points_mm`` in every camera of ``box``; NaN outside the image."""
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    out = np.full((len(box.cameras), len(pts), 2), np.nan)
    for i, cam in enumerate(box.cameras):
        uv = cam.project_box(pts)
        ok = cam.in_image(uv)
        out[i, ok] = uv[ok]
    return out


def triangulate_box(box: Box, uv_px: FloatArray, method: str = "lsq") -> FloatArray:
    """``(C, N, 2)`` observations -> ``(N, 3)`` mm through ``box``, as the triangulator does it."""
    from portcas.triangulation import triangulate

    uv = np.asarray(uv_px, dtype=np.float64)
    if uv.ndim != 3 or uv.shape[0] != len(box.cameras) or uv.shape[2] != 2:
        raise CalibrationError(
            f"observations must have shape ({len(box.cameras)}, N, 2) for box "
            f"{box.id!r}; got {uv.shape}"
        )
    return triangulate(box.cameras, uv, method=method).p_mm


@dataclass(frozen=True)
class AccuracyTable:
    """The paper's accuracy table: mean +- sd of the 3-D error and of each axis's absolute error."""

    n_points: int
    n_missing: int
    mean_mm: float
    sd_mm: float
    max_mm: float
    axis_mean_mm: tuple[float, float, float]
    axis_sd_mm: tuple[float, float, float]

    def to_dict(self) -> dict[str, object]:
        return {
            "n_points": self.n_points,
            "n_missing": self.n_missing,
            "mean_mm": self.mean_mm,
            "sd_mm": self.sd_mm,
            "max_mm": self.max_mm,
            "x_mean_mm": self.axis_mean_mm[0],
            "x_sd_mm": self.axis_sd_mm[0],
            "y_mean_mm": self.axis_mean_mm[1],
            "y_sd_mm": self.axis_sd_mm[1],
            "z_mean_mm": self.axis_mean_mm[2],
            "z_sd_mm": self.axis_sd_mm[2],
        }

    def rows(self) -> list[tuple[str, str]]:
        def ms(m: float, s: float) -> str:
            return f"{m:.2f} ± {s:.2f} mm"

        return [
            ("3-D", ms(self.mean_mm, self.sd_mm) + f" (max {self.max_mm:.2f})"),
            ("x", ms(self.axis_mean_mm[0], self.axis_sd_mm[0])),
            ("y", ms(self.axis_mean_mm[1], self.axis_sd_mm[1])),
            ("z", ms(self.axis_mean_mm[2], self.axis_sd_mm[2])),
        ]


def accuracy_table(estimated_mm: FloatArray, truth_mm: FloatArray) -> AccuracyTable:
    """Compare ``(N, 3)`` estimates (NaN = not triangulated) with the known ``(N, 3)`` points."""
    est = np.asarray(estimated_mm, dtype=np.float64)
    tru = np.asarray(truth_mm, dtype=np.float64)
    if est.shape != tru.shape or est.ndim != 2 or est.shape[1] != 3:
        raise CalibrationError(f"estimates {est.shape} and truth {tru.shape} must both be (N, 3)")
    ok = np.isfinite(est).all(axis=1)
    if not np.any(ok):
        raise CalibrationError(
            "no point was triangulated (each needs two cameras); check that the markers are seen"
        )
    diff = np.abs(est[ok] - tru[ok])
    dist = np.linalg.norm(est[ok] - tru[ok], axis=1)
    return AccuracyTable(
        n_points=int(ok.sum()),
        n_missing=int((~ok).sum()),
        mean_mm=float(dist.mean()),
        sd_mm=float(dist.std()),
        max_mm=float(dist.max()),
        axis_mean_mm=tuple(float(x) for x in diff.mean(axis=0)),  # type: ignore[arg-type]
        axis_sd_mm=tuple(float(x) for x in diff.std(axis=0)),  # type: ignore[arg-type]
    )

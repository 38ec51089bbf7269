"""Known-point sets and observation files (the only file I/O of the calibration core).

Observation CSV (one row per point and camera; a point no camera saw may have empty pixels)::

    point_id,x_mm,y_mm,z_mm,cam,u_px,v_px
    p00,-30,-30,0,cam0,512.31,402.77

Point CSV: ``point_id,x_mm,y_mm,z_mm``. Point specs on the command line: ``grid`` (the paper's
5 x 5 grid at 15 mm pitch, at ``--heights``, default 0), ``grid2`` (the same at 0 and 20 mm), or a
point CSV path.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from portcas.camera import FloatArray
from portcas.errors import CalibrationError, read_text
from services.calibration.extrinsics import PointObservations
from services.calibration.geometry import grid_points

__all__ = ["load_points", "parse_heights", "read_observations", "write_observations"]

OBS_COLUMNS = ("point_id", "x_mm", "y_mm", "z_mm", "cam", "u_px", "v_px")


def parse_heights(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        out = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise CalibrationError(f"--heights {text!r}; expected mm values like 0,20") from None
    if not out or not all(math.isfinite(h) for h in out):
        raise CalibrationError(f"--heights {text!r}; expected mm values like 0,20")
    return out


def load_points(
    spec: str, heights_mm: Sequence[float] | None = None
) -> tuple[tuple[str, ...], FloatArray]:
    """Point ids and ``(N, 3)`` mm for ``grid``, ``grid2`` or a point CSV file."""
    if spec in ("grid", "grid2"):
        hs = tuple(heights_mm) if heights_mm else ((0.0,) if spec == "grid" else (0.0, 20.0))
        pts = grid_points(hs)
        grid_ids = tuple(f"h{round(p[2])}_x{round(p[0])}_y{round(p[1])}" for p in pts)
        return grid_ids, pts
    path = Path(spec)
    if not path.exists():
        raise CalibrationError(f"--points {spec!r}: not 'grid', 'grid2' or an existing CSV file")
    ids: list[str] = []
    rows: list[list[float]] = []
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        need = {"point_id", "x_mm", "y_mm", "z_mm"}
        if not reader.fieldnames or not need <= set(reader.fieldnames):
            raise CalibrationError(f"{path}: needs columns {sorted(need)}; has {reader.fieldnames}")
        for n, row in enumerate(reader, start=2):
            try:
                xyz = [float(row["x_mm"]), float(row["y_mm"]), float(row["z_mm"])]
            except (TypeError, ValueError):
                raise CalibrationError(f"{path}:{n}: x_mm, y_mm, z_mm must be numbers") from None
            if row["point_id"] in ids:
                raise CalibrationError(f"{path}:{n}: point_id {row['point_id']!r} used twice")
            ids.append(row["point_id"])
            rows.append(xyz)
    if not ids:
        raise CalibrationError(f"{path}: no points")
    return tuple(ids), np.asarray(rows, dtype=np.float64)


def read_observations(path: str | Path) -> PointObservations:
    """Read an observation CSV; cameras in order of first appearance."""
    p = Path(path)
    text = read_text(p, "observations", CalibrationError)
    points: dict[str, tuple[float, float, float]] = {}
    cams: list[str] = []
    seen: dict[tuple[str, str], tuple[float, float]] = {}
    reader = csv.DictReader(io.StringIO(text, newline=""))
    if not reader.fieldnames or not set(OBS_COLUMNS) <= set(reader.fieldnames):
        raise CalibrationError(f"{p}: needs columns {list(OBS_COLUMNS)}; has {reader.fieldnames}")
    for n, row in enumerate(reader, start=2):
        pid, cam = row["point_id"], row["cam"]
        try:
            xyz = (float(row["x_mm"]), float(row["y_mm"]), float(row["z_mm"]))
        except (TypeError, ValueError):
            raise CalibrationError(f"{p}:{n}: x_mm, y_mm, z_mm must be numbers") from None
        if pid in points and points[pid] != xyz:
            raise CalibrationError(
                f"{p}:{n}: point {pid!r} given at {xyz}, earlier at {points[pid]}"
            )
        points[pid] = xyz
        if cam and cam not in cams:
            cams.append(cam)
        if not cam or not (row["u_px"] or "").strip():
            continue
        try:
            uv = (float(row["u_px"]), float(row["v_px"]))
        except (TypeError, ValueError):
            raise CalibrationError(f"{p}:{n}: u_px, v_px must be numbers or empty") from None
        if (pid, cam) in seen:
            raise CalibrationError(f"{p}:{n}: point {pid!r} in camera {cam!r} given twice")
        seen[(pid, cam)] = uv
    ids = tuple(points)
    uv_px = np.full((len(cams), len(ids), 2), np.nan)
    for (pid, cam), uv in seen.items():
        uv_px[cams.index(cam), ids.index(pid)] = uv
    return PointObservations(
        ids, np.asarray([points[i] for i in ids]).reshape(-1, 3), tuple(cams), uv_px
    )


def write_observations(obs: PointObservations, path: str | Path) -> None:
    """Write ``obs`` as an observation CSV (unseen point/camera pairs as empty pixels)."""
    with Path(path).open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(OBS_COLUMNS)
        for j, pid in enumerate(obs.point_ids):
            x, y, z = (float(v) for v in obs.points_mm[j])
            for i, cam in enumerate(obs.camera_ids):
                u, v = obs.uv_px[i, j]
                pix = [f"{u:.4f}", f"{v:.4f}"] if np.isfinite(u) and np.isfinite(v) else ["", ""]
                w.writerow([pid, f"{x:g}", f"{y:g}", f"{z:g}", cam, *pix])

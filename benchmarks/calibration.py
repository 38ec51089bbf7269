"""``portcas bench calibration``: extrinsic and intrinsic calibration on the virtual box.

Extrinsics: the default box is built badly (every camera rotated 2 deg about a random axis and
moved 5 mm in a random direction; unknown to the software), the tip is "placed" on the 5 x 5 grid at
0 and 20 mm (0.3 px centroid noise), and the poses are calibrated. ``before_mean_mm`` /
``after_mean_mm`` are the mean 3-D errors on the held-out points (every 4th, never fitted),
averaged over seeds; ``check_*`` replays the paper's grid test (z = 0, fresh noise) through the
nominal and the calibrated box. Intrinsics: 16 rendered checkerboard views through a known camera
with distortion; focal-length error (%), principal-point error (px), and the OCamCalib file's
write -> read round trip (px). ``rendered_*``: the same extrinsic run with observations from
rendered virtual-box frames and the real segmenter instead of projected points plus noise.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("portcas.bench")


def _extrinsics(
    seeds: list[int], out_dir: Path | None, principal_point_px: float = 0.0
) -> dict[str, Any]:
    from libs.virtualscene.build_errors import BuildErrors, perturb_box
    from portcas.box import load_box
    from services.calibration.check import grid_check, plot_fig9
    from services.calibration.extrinsics import calibrate_extrinsics, rotation_angle_deg
    from services.calibration.geometry import grid_points
    from services.calibration.synthetic import observe_points

    nominal = load_box()
    before, after, check_b, check_a, rot, pos, solve_s = [], [], [], [], [], [], []
    axes_b, axes_a = [], []
    for seed in seeds:
        truth = perturb_box(nominal, BuildErrors(2.0, 5.0, principal_point_px), seed=seed)
        obs = observe_points(truth, grid_points((0.0, 20.0)), 0.3, seed=1000 + seed)
        t0 = time.perf_counter()
        res = calibrate_extrinsics(nominal, obs)
        solve_s.append(time.perf_counter() - t0)
        assert res.holdout_before is not None and res.holdout_after is not None
        before.append(res.holdout_before.mean_mm)
        after.append(res.holdout_after.mean_mm)
        grid = observe_points(truth, grid_points((0.0,)), 0.3, seed=2000 + seed)
        cb, ca = grid_check(nominal, grid), grid_check(res.box, grid)
        check_b.append(cb.table.mean_mm)
        check_a.append(ca.table.mean_mm)
        axes_b.append(cb.table.axis_mean_mm)
        axes_a.append(ca.table.axis_mean_mm)
        for t, c in zip(truth.cameras, res.box.cameras, strict=True):
            rot.append(rotation_angle_deg(t.pose.R_box_from_cam, c.pose.R_box_from_cam))
            pos.append(float(np.linalg.norm(t.pose.position_mm - c.pose.position_mm)))
        if out_dir is not None and seed == seeds[0] and principal_point_px == 0.0:
            plot_fig9(
                {"before": cb, "after": ca},
                out_dir / "calibration_fig9.png",
                title="grid test, box built 2 deg / 5 mm off: before and after calibration",
            )
    ab, aa = np.mean(axes_b, axis=0), np.mean(axes_a, axis=0)
    return {
        "before_mean_mm": float(np.mean(before)),
        "after_mean_mm": float(np.mean(after)),
        "after_max_trial_mean_mm": float(np.max(after)),
        "check_before_mean_mm": float(np.mean(check_b)),
        "check_after_mean_mm": float(np.mean(check_a)),
        "check_before_axis_mean_mm": [float(x) for x in ab],
        "check_after_axis_mean_mm": [float(x) for x in aa],
        "pose_rotation_error_deg_max": float(np.max(rot)),
        "pose_position_error_mm_max": float(np.max(pos)),
        "solve_s_mean": float(np.mean(solve_s)),
        "trials": len(seeds),
    }


def rendered_observations(truth: Any, points_mm: np.ndarray, seed: int = 0) -> Any:
    """Observations of the marker at each point: every camera of the as-built ``truth`` box renders
    a frame (noise, blur, shafts) and the segmenter finds the marker. The first instrument is placed
    on each point; a camera whose view of it is blocked (its own shaft) sees the next instrument
    placed on the same point, as a trainee would use the other grasper there."""
    from libs.segmentation.core import Segmenter, SegmenterConfig
    from libs.virtualscene.render import VirtualCamera
    from services.calibration.extrinsics import PointObservations

    park_mm = truth.workspace.max_mm * [0.8, -0.8, 0.9]
    uv = np.full((len(truth.cameras), len(points_mm), 2), np.nan)
    for c, cam in enumerate(truth.cameras):
        vcam = VirtualCamera(cam, truth, seed=seed + c)
        seg = Segmenter.for_instruments(
            truth.instruments, SegmenterConfig(use_roi=False), cam.model
        )
        for n, p in enumerate(points_mm):
            for inst in truth.instruments:
                tips = {i.name: park_mm for i in truth.instruments if i.name != inst.name}
                dets = [
                    d
                    for d in seg.process(vcam.render({inst.name: p, **tips}))
                    if d.inst == inst.name
                ]
                if dets:
                    uv[c, n] = dets[0].uv_px
                    break
    ids = tuple(f"p{i:02d}" for i in range(len(points_mm)))
    return PointObservations(ids, np.asarray(points_mm), truth.camera_ids, uv)


def _rendered(seeds: list[int]) -> dict[str, Any]:
    """The same as ``_extrinsics`` but observed through rendered frames and the real segmenter."""
    from libs.virtualscene.build_errors import BuildErrors, perturb_box
    from portcas.box import load_box
    from services.calibration.check import grid_check
    from services.calibration.extrinsics import calibrate_extrinsics
    from services.calibration.geometry import grid_points

    nominal = load_box()
    before, after, check_b, check_a = [], [], [], []
    for seed in seeds:
        truth = perturb_box(nominal, BuildErrors(2.0, 5.0), seed=seed)
        res = calibrate_extrinsics(
            nominal, rendered_observations(truth, grid_points((0.0, 20.0)), seed)
        )
        assert res.holdout_before is not None and res.holdout_after is not None
        before.append(res.holdout_before.mean_mm)
        after.append(res.holdout_after.mean_mm)
        grid = rendered_observations(truth, grid_points((0.0,)) + [2.0, 3.0, 5.0], seed + 100)
        check_b.append(grid_check(nominal, grid).table.mean_mm)
        check_a.append(grid_check(res.box, grid).table.mean_mm)
    return {
        "rendered_before_mean_mm": float(np.mean(before)),
        "rendered_after_mean_mm": float(np.mean(after)),
        "rendered_check_before_mean_mm": float(np.mean(check_b)),
        "rendered_check_after_mean_mm": float(np.mean(check_a)),
        "rendered_trials": len(seeds),
    }


def _intrinsics(n_views: int) -> dict[str, Any]:
    from portcas.camera import load_ocamcalib, save_ocamcalib
    from services.calibration.intrinsics import (
        calibrate_intrinsics,
        detect_corners,
        fit_scaramuzza,
        ocam_round_trip_px,
    )
    from services.calibration.synthetic import BOARD_9X6, PHONE_TRUTH, synthetic_views

    truth, board = PHONE_TRUTH, BOARD_9X6
    t0 = time.perf_counter()
    views = synthetic_views(truth, board, n_views, seed=21)
    t1 = time.perf_counter()
    corners = [detect_corners(v, board) for v in views]
    res = calibrate_intrinsics(corners, board, truth.width_px, truth.height_px)
    t2 = time.perf_counter()
    m = res.model
    ocam, fit_px = fit_scaramuzza(m)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calib_results.txt"
        save_ocamcalib(ocam, path)
        rt = ocam_round_trip_px(ocam, load_ocamcalib(path))
    # The same views calibrated without tangential terms (the polynomial model has none).
    res0 = calibrate_intrinsics(corners, board, truth.width_px, truth.height_px, zero_tangent=True)
    _, fit0_px = fit_scaramuzza(res0.model)
    return {
        "intrinsics_views": n_views,
        "intrinsics_views_used": res.n_used,
        "intrinsics_rms_px": res.rms_px,
        "focal_error_pct": float(
            max(abs(m.fx_px / truth.fx_px - 1), abs(m.fy_px / truth.fy_px - 1)) * 100
        ),
        "principal_point_error_px": float(np.hypot(m.cx_px - truth.cx_px, m.cy_px - truth.cy_px)),
        "ocam_round_trip_px": rt,
        "ocam_fit_max_px": fit_px,
        "ocam_fit_max_px_zero_tangent": fit0_px,
        "render_s_per_view": (t1 - t0) / n_views,
        "calibrate_s": t2 - t1,
    }


def run(out_dir: Path | None = None, quick: bool = False) -> dict[str, Any]:
    seeds = list(range(3 if quick else 10))
    log.info("calibration: extrinsics over %d as-built boxes", len(seeds))
    result: dict[str, Any] = {
        "rotation_error_deg": 2.0,
        "position_error_mm": 5.0,
        "noise_px": 0.3,
        "points": "5x5 grid at 0 and 20 mm, every 4th held out",
    }
    result.update(_extrinsics(seeds, out_dir))
    pp = _extrinsics(seeds[:3], None, principal_point_px=5.0)
    result["pp5_before_mean_mm"] = pp["before_mean_mm"]
    result["pp5_after_mean_mm"] = pp["after_mean_mm"]
    log.info("calibration: extrinsics through rendered frames and the segmenter")
    result.update(_rendered(seeds[:1] if quick else seeds[:3]))
    log.info("calibration: intrinsics from rendered views")
    result.update(_intrinsics(15 if quick else 16))
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))

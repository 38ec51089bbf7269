"""``portcas calibrate``: intrinsics, extrinsics, the grid check and as-built boxes.

- ``portcas calibrate intrinsics --camera ID --source URI|FOLDER|virtual``: checkerboard views ->
  OpenCV pinhole + distortion and an OCamCalib ``calib_results.txt``; coverage guidance, progress
  and per-view error on stderr; ``--box FILE`` also writes the camera's intrinsics into the box file.
- ``portcas calibrate extrinsics --box FILE``: the tip on known points (live over zenoh, from
  ``--observations CSV``, or ``--virtual``) -> every camera's pose, written into the box file (the
  old file kept as ``<name>.bak-<n>``), with held-out 3-D error before and after.
- ``portcas calibrate check --box FILE``: the paper's grid test through the box; accuracy table and
  Fig. 9-style plots, optionally against ``--before FILE``.
- ``portcas calibrate as-built --box FILE --out FILE``: a badly built version of a box (hidden truth
  for the virtual box and for testing all of the above without hardware).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

log = logging.getLogger("portcas.calibration")

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _board_arg(text: str) -> tuple[int, int]:
    try:
        a, b = text.lower().split("x")
        return int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected inner corners like 9x6") from None


def _add_points_args(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument(
        "--points",
        default=default,
        metavar="grid|grid2|FILE",
        help=f"known points: 'grid' (5x5 at 15 mm), 'grid2' (at 0 and 20 mm) or a CSV "
        f"point_id,x_mm,y_mm,z_mm (default {default})",
    )
    p.add_argument("--heights", metavar="MM,MM", help="grid heights in mm, e.g. 0,20")
    p.add_argument(
        "--marker-offset-mm",
        type=float,
        default=0.0,
        metavar="DZ",
        help="height of the marker centre above the touched point (e.g. 4 for an "
        "8 mm marker resting on it); default 0",
    )


def _add_virtual_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("virtual box (no hardware)")
    g.add_argument(
        "--rotation-deg", type=float, default=2.0, help="as-built rotation error per camera"
    )
    g.add_argument(
        "--position-mm", type=float, default=5.0, help="as-built position error per camera"
    )
    g.add_argument(
        "--principal-point-px",
        type=float,
        default=0.0,
        help="as-built principal point shift per camera",
    )
    g.add_argument("--noise-px", type=float, default=0.3, help="marker centroid noise (px)")
    g.add_argument("--seed", type=int, default=0, help="seed of the as-built errors and noise")


def configure(parser: argparse.ArgumentParser) -> None:
    from portcas.session import add_zenoh_arguments

    sub = parser.add_subparsers(dest="calib_command", metavar="STEP", required=True)

    p = sub.add_parser(
        "intrinsics",
        help="checkerboard views -> pinhole + OCamCalib intrinsics",
        description="Calibrate one camera's intrinsics from checkerboard views.",
    )
    p.add_argument("--camera", required=True, metavar="ID", help="camera id (names the outputs)")
    p.add_argument(
        "--source",
        required=True,
        metavar="URI|FOLDER|virtual",
        help="image folder, video file, V4L2 index, http(s)/rtsp stream URI, or "
        "'virtual' (rendered views of the box's camera)",
    )
    p.add_argument(
        "--board",
        type=_board_arg,
        default=(9, 6),
        metavar="COLSxROWS",
        help="inner corners of the checkerboard (default 9x6)",
    )
    p.add_argument("--square-mm", type=float, default=20.0, help="checkerboard square size (mm)")
    p.add_argument(
        "--charuco",
        action="store_true",
        help="the board is an OpenCV ChArUco board (COLSxROWS inner corners)",
    )
    p.add_argument(
        "--marker-mm",
        type=float,
        default=0.0,
        help="ChArUco marker size (mm; default 0.75 x the square)",
    )
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco ArUco dictionary")
    p.add_argument(
        "--views", type=int, default=20, help="views to capture from a stream (default 20)"
    )
    p.add_argument(
        "--min-shift-px",
        type=float,
        default=40.0,
        help="a stream view is kept only if the board moved this far (mean corner shift)",
    )
    p.add_argument(
        "--timeout-s", type=float, default=300.0, help="give up capturing after this long"
    )
    p.add_argument(
        "--max-view-error-px",
        type=float,
        default=1.0,
        help="reject views whose rms reprojection error is above this (default 1.0)",
    )
    p.add_argument(
        "--zero-tangent",
        action="store_true",
        help="fix p1 = p2 = 0 (the OCamCalib polynomial has no tangential terms)",
    )
    p.add_argument(
        "--ocam-degree", type=int, default=4, help="Scaramuzza polynomial degree (default 4)"
    )
    p.add_argument("--out", type=Path, metavar="DIR", help="output directory (default calib-<ID>)")
    p.add_argument(
        "--box",
        type=Path,
        metavar="FILE",
        help="also write the intrinsics into this box file's camera (keeps a backup)",
    )
    p.add_argument(
        "--model",
        choices=("pinhole", "ocamcalib"),
        default="pinhole",
        help="which model --box receives (default pinhole)",
    )
    p.add_argument(
        "--virtual-principal-point-px",
        type=float,
        default=0.0,
        metavar="PX",
        help="--source virtual: the rendering camera's principal point is this far off "
        "the box file's (hidden truth)",
    )
    p.add_argument("--seed", type=int, default=0, help="--source virtual: seed of poses and shift")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")

    p = sub.add_parser(
        "extrinsics",
        help="tip on known points -> camera poses in the box file",
        description="Solve every camera's pose from the tip placed on known points "
        "and write the poses into the box file.",
    )
    p.add_argument("--box", required=True, type=Path, metavar="FILE", help="box file to calibrate")
    _add_points_args(p, "grid2")
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--observations",
        type=Path,
        metavar="CSV",
        help="recorded observations point_id,x_mm,y_mm,z_mm,cam,u_px,v_px (offline)",
    )
    src.add_argument(
        "--virtual",
        action="store_true",
        help="observe the points through an as-built version of the box (no hardware)",
    )
    p.add_argument(
        "--instrument", metavar="NAME", help="whose marker to follow live (default: first)"
    )
    p.add_argument("--steady-s", type=float, default=1.0, help="hold still this long (live)")
    p.add_argument("--steady-px", type=float, default=1.5, help="allowed marker wobble (live)")
    p.add_argument(
        "--point-timeout-s", type=float, default=120.0, help="skip a point after this (live)"
    )
    p.add_argument("--save-observations", type=Path, metavar="CSV", help="write what was observed")
    p.add_argument(
        "--plots",
        type=Path,
        metavar="DIR",
        help="write fig9_extrinsics.png (all points, before and after) here",
    )
    p.add_argument(
        "--holdout-every",
        type=int,
        default=4,
        help="keep every n-th point out of the fit to measure 3-D error (default 4; 0 = none)",
    )
    p.add_argument("--f-scale-px", type=float, default=1.0, help="robust loss scale (px)")
    p.add_argument(
        "--refine-focal",
        action="store_true",
        help="also refine each camera's focal length (needs two or more heights)",
    )
    p.add_argument("--out", type=Path, metavar="FILE", help="write the calibrated box here instead")
    p.add_argument("--dry-run", action="store_true", help="solve and report, write nothing")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    _add_virtual_args(p)
    add_zenoh_arguments(p)

    p = sub.add_parser(
        "check",
        help="grid test: accuracy table and Fig. 9-style plots",
        description="Replay the grid test through a box and report its accuracy.",
    )
    p.add_argument("--box", required=True, type=Path, metavar="FILE", help="box file to check")
    p.add_argument(
        "--before",
        type=Path,
        metavar="FILE",
        help="also check this box (e.g. the backup) on the same observations",
    )
    _add_points_args(p, "grid")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--observations", type=Path, metavar="CSV", help="recorded observations")
    src.add_argument(
        "--truth-box",
        type=Path,
        metavar="FILE",
        help="virtual: the as-built box the points are observed through",
    )
    p.add_argument("--method", choices=("lsq", "paper"), default="lsq", help="triangulation method")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write fig9.png here")
    p.add_argument(
        "--instrument", metavar="NAME", help="whose marker to follow live (default: first)"
    )
    p.add_argument("--steady-s", type=float, default=1.0, help="hold still this long (live)")
    p.add_argument("--steady-px", type=float, default=1.5, help="allowed marker wobble (live)")
    p.add_argument(
        "--point-timeout-s", type=float, default=120.0, help="skip a point after this (live)"
    )
    p.add_argument("--noise-px", type=float, default=0.3, help="virtual centroid noise (px)")
    p.add_argument("--seed", type=int, default=1, help="virtual noise seed")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    add_zenoh_arguments(p)

    p = sub.add_parser(
        "as-built",
        help="write a badly built version of a box (virtual truth)",
        description="Perturb every camera of a box by the given amounts.",
    )
    p.add_argument(
        "--box", type=Path, metavar="FILE", help="nominal box (default: the default box)"
    )
    p.add_argument("--out", required=True, type=Path, metavar="FILE", help="where to write it")
    _add_virtual_args(p)


def run(args: argparse.Namespace) -> int:
    step = args.calib_command
    if step == "intrinsics":
        return _run_intrinsics(args)
    if step == "extrinsics":
        return _run_extrinsics(args)
    if step == "check":
        return _run_check(args)
    return _run_as_built(args)


# ---------------------------------------------------------------- intrinsics


def _frames_from_folder(folder: Path) -> list[tuple[str, Any]]:
    import cv2

    from portcas.errors import SourceError

    files = sorted(f for f in folder.iterdir() if f.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise SourceError(f"{folder}: no images ({', '.join(IMAGE_EXTS)})")
    out = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            log.warning("%s: not a readable image; skipped", f)
            continue
        out.append((f.name, img))
    return out


def _capture_stream(args: argparse.Namespace, board: Any) -> list[tuple[str, Any, Any]]:
    """Views (name, image, corners) from a live stream, with progress and coverage guidance."""
    import time

    import cv2

    from portcas.errors import SourceError
    from services.calibration.intrinsics import Coverage, ViewSelector, detect_corners

    src: Any = int(args.source) if args.source.isdigit() else args.source
    is_file = isinstance(src, str) and Path(src).exists()
    cap = cv2.VideoCapture(src)
    if not cap.isOpened():
        raise SourceError(f"--source {args.source!r}: cannot open (V4L2 index, video file or URI)")
    kept: list[tuple[str, Any, Any]] = []
    selector = ViewSelector(args.min_shift_px)
    coverage: Coverage | None = None
    t0 = time.monotonic()
    failures = 0
    try:
        print(
            f"show the {board.cols}x{board.rows} board, tilted 20-45 degrees, all over the image, "
            f"holding it still for a moment at each place; {args.views} views needed",
            file=sys.stderr,
        )
        while len(kept) < args.views and time.monotonic() - t0 < args.timeout_s:
            ok, frame = cap.read()
            if not ok:
                if is_file:
                    break  # end of a video file
                failures += 1
                if failures > 100:
                    raise SourceError(f"--source {args.source!r}: stopped delivering frames")
                time.sleep(0.05)
                continue
            failures = 0
            grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
            corners = detect_corners(grey, board)
            if not selector.offer(corners):
                continue
            if corners is None:
                continue
            if coverage is None:
                coverage = Coverage(grey.shape[1], grey.shape[0])
            coverage.add(corners)
            kept.append((f"frame{len(kept):03d}", grey, corners))
            print(f"view {len(kept)}/{args.views} kept. {coverage.text()}", file=sys.stderr)
    finally:
        cap.release()
    return kept


def _run_intrinsics(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from portcas.box import load_box, write_box
    from portcas.camera import Camera, CameraModel, PinholeModel, load_ocamcalib, save_ocamcalib
    from portcas.errors import CalibrationError, ConfigError
    from services.calibration.intrinsics import (
        BoardSpec,
        calibrate_intrinsics,
        detect_corners,
        fit_scaramuzza,
        ocam_round_trip_px,
    )

    if args.charuco:
        board = BoardSpec(
            args.board[0],
            args.board[1],
            args.square_mm,
            kind="charuco",
            marker_mm=args.marker_mm or 0.75 * args.square_mm,
            dictionary=args.dictionary,
        )
    else:
        board = BoardSpec(args.board[0], args.board[1], args.square_mm)
    views: list[tuple[str, Any, Any]] = []
    src_path = Path(args.source)
    if args.source == "virtual":
        from services.calibration.synthetic import synthetic_views

        cam = load_box(args.box).camera(args.camera)
        if not isinstance(cam.model, PinholeModel):
            raise ConfigError(f"--source virtual renders pinhole cameras; {args.camera} is not one")
        model = cam.model
        if args.virtual_principal_point_px > 0:
            from libs.virtualscene.build_errors import shift_principal_point

            rng = np.random.default_rng(args.seed)
            a = rng.uniform(0, 2 * np.pi)
            shifted = shift_principal_point(
                model,
                args.virtual_principal_point_px * np.cos(a),
                args.virtual_principal_point_px * np.sin(a),
            )
            assert isinstance(shifted, PinholeModel)  # shift_principal_point keeps the model type
            model = shifted
            print(
                f"virtual camera: principal point ({model.cx_px:.2f}, {model.cy_px:.2f}) px",
                file=sys.stderr,
            )
        images = synthetic_views(model, board, max(args.views, 6), seed=args.seed + 7)
        views = [(f"virtual{i:03d}", im, detect_corners(im, board)) for i, im in enumerate(images)]
    elif src_path.is_dir():
        frames = _frames_from_folder(src_path)
        for k, (name, img) in enumerate(frames):
            corners = detect_corners(img, board)
            print(
                f"[{k + 1}/{len(frames)}] {name}: "
                f"{'board found' if corners is not None else 'board not found'}",
                file=sys.stderr,
            )
            views.append((name, img, corners))
    else:
        views = _capture_stream(args, board)
    if not views:
        raise CalibrationError(f"--source {args.source!r}: no frames")
    sizes = {im.shape[:2] for _, im, _ in views}
    if len(sizes) != 1:
        raise CalibrationError(
            f"views have different image sizes {sorted(sizes)}; use one camera mode"
        )
    h, w = next(iter(sizes))
    res = calibrate_intrinsics(
        [c for _, _, c in views],
        board,
        w,
        h,
        names=[n for n, _, _ in views],
        max_view_error_px=args.max_view_error_px,
        zero_tangent=args.zero_tangent,
    )
    ocam, ocam_fit_px = fit_scaramuzza(res.model, args.ocam_degree)
    out_dir = args.out or Path(f"calib-{args.camera}")
    out_dir.mkdir(parents=True, exist_ok=True)
    ocam_path = out_dir / "calib_results.txt"
    save_ocamcalib(ocam, ocam_path)
    round_trip = ocam_round_trip_px(ocam, load_ocamcalib(ocam_path))
    report = {
        "camera": args.camera,
        **res.to_dict(),
        "ocamcalib_file": str(ocam_path),
        "ocam_fit_max_px": ocam_fit_px,
        "ocam_round_trip_px": round_trip,
    }
    (out_dir / "intrinsics.json").write_text(json.dumps(report, indent=2), encoding="utf-8")
    if args.box is not None:
        box = load_box(args.box)
        old = box.camera(args.camera)
        model: CameraModel = res.model if args.model == "pinhole" else ocam
        if (model.width_px, model.height_px) != (old.width_px, old.height_px):
            log.warning(
                "camera %s: box says %dx%d, the views are %dx%d; the box now uses %dx%d",
                args.camera,
                old.width_px,
                old.height_px,
                w,
                h,
                w,
                h,
            )
        cams = [
            dataclasses.replace(c, model=model) if c.id == args.camera else c for c in box.cameras
        ]
        backup = write_box(
            box.with_cameras(
                [Camera(c.id, c.model, c.pose, c.fps, capture=c.capture) for c in cams]
            ),
            args.box,
        )
        report["box_written"] = str(args.box)
        report["box_backup"] = str(backup) if backup else None
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        m = res.model
        for v in res.views:
            err = f"{v.error_px:.3f} px" if v.found else "-"
            print(f"  {v.name:<24} {'used' if v.used else 'not used':<9} {err:<10} {v.reason}")
        print(
            f"camera {args.camera}: {res.n_used} of {len(res.views)} views, rms {res.rms_px:.3f} px"
        )
        print(f"  fx {m.fx_px:.2f}  fy {m.fy_px:.2f}  cx {m.cx_px:.2f}  cy {m.cy_px:.2f} px")
        print(f"  dist k1 k2 p1 p2 k3 = {', '.join(f'{d:.5f}' for d in m.dist)}")
        print(f"  {res.coverage.text()}")
        print(
            f"  OCamCalib: {ocam_path} (polynomial fit max {ocam_fit_px:.3f} px, "
            f"file round trip {round_trip:.4f} px)"
        )
        if args.box is not None:
            print(f"  box file {args.box} updated ({args.model}); backup {report['box_backup']}")
    return 0


# ---------------------------------------------------------------- extrinsics / check


def _observe(
    args: argparse.Namespace, box: Any, ids: tuple[str, ...], pts: Any, truth: Any | None
) -> Any:
    """Observations from the CSV, the virtual as-built box, or live over zenoh."""
    from services.calibration.observations import read_observations
    from services.calibration.synthetic import observe_points

    if getattr(args, "observations", None) is not None:
        return read_observations(args.observations).for_box(box)
    if truth is not None:
        return observe_points(truth, pts, args.noise_px, seed=args.seed + 1000, point_ids=ids)
    return _observe_live(args, box, ids, pts)


def _observe_live(args: argparse.Namespace, box: Any, ids: tuple[str, ...], pts: Any) -> Any:
    from portcas.session import Node, settings_from_args
    from services.calibration.live import MarkerListener, PointRecorder, collect_points, subscribe

    box_id = args.box_id or box.id
    inst = args.instrument or box.instruments[0].name
    box.instrument(inst)  # validates the name
    recorder = PointRecorder(box.camera_ids, steady_s=args.steady_s, steady_px=args.steady_px)
    listener = MarkerListener(recorder, box_id, inst)
    with Node("calibration", box_id, settings_from_args(args)) as node:
        subscribe(node, listener)
        print(
            f"listening to the {inst} marker of box {box_id} in cameras "
            f"{', '.join(box.camera_ids)}; Ctrl-C aborts without writing",
            file=sys.stderr,
        )
        obs = collect_points(recorder, ids, pts, timeout_s=args.point_timeout_s)
    if listener.rejected:
        log.warning(
            "%d malformed marker messages dropped (last: %s)",
            listener.rejected,
            listener.last_error,
        )
    return obs


def _run_extrinsics(args: argparse.Namespace) -> int:
    import numpy as np

    from libs.virtualscene.build_errors import perturb_box
    from portcas.box import load_box, write_box
    from services.calibration.check import format_tables
    from services.calibration.extrinsics import calibrate_extrinsics
    from services.calibration.observations import load_points, parse_heights, write_observations

    box = load_box(args.box)
    ids, pts = load_points(args.points, parse_heights(args.heights))
    pts = pts + np.array([0.0, 0.0, args.marker_offset_mm])
    truth = None
    if args.virtual:
        truth = perturb_box(
            box, args.rotation_deg, args.position_mm, args.principal_point_px, seed=args.seed
        )
    obs = _observe(args, box, ids, pts, truth)
    if args.save_observations is not None:
        write_observations(obs, args.save_observations)
    res = calibrate_extrinsics(
        box, obs, holdout_every=args.holdout_every, f_scale_px=args.f_scale_px
    )
    out_path = args.out or args.box
    plot = None
    if args.plots is not None:
        from services.calibration.check import grid_check, plot_fig9

        plot = plot_fig9(
            {"before": grid_check(box, obs), "after": grid_check(res.box, obs)},
            args.plots / "fig9_extrinsics.png",
            title=f"extrinsics: {args.box.name}",
        )
    backup = None
    if not args.dry_run:
        backup = write_box(res.box, out_path)
    report: dict[str, Any] = {
        "box": str(args.box),
        **res.to_dict(),
        "written": None if args.dry_run else str(out_path),
        "backup": str(backup) if backup else None,
        "plot": str(plot) if plot else None,
    }
    if truth is not None:
        from services.calibration.extrinsics import rotation_angle_deg

        report["virtual_pose_error"] = [
            {
                "camera_id": t.id,
                "rotation_deg": rotation_angle_deg(t.pose.R_box_from_cam, c.pose.R_box_from_cam),
                "position_mm": float(((t.pose.position_mm - c.pose.position_mm) ** 2).sum() ** 0.5),
            }
            for t, c in zip(truth.cameras, res.box.cameras, strict=True)
        ]
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(
        f"{'camera':<8} {'points':>6} {'outliers':>8} {'rms before':>11} {'rms after':>10} "
        f"{'moved deg':>9} {'moved mm':>8} {'focal %':>7}"
    )
    for c in res.cameras:
        print(
            f"{c.camera_id:<8} {c.n_points:>6} {c.n_outliers:>8} {c.rms_nominal_px:>8.2f} px "
            f"{c.rms_px:>7.2f} px {c.rotation_change_deg:>9.2f} {c.position_change_mm:>8.2f} "
            f"{c.focal_change_pct:>+7.2f}"
        )
    if res.holdout_before is not None and res.holdout_after is not None:
        print(f"\nheld-out points ({len(res.holdout_ids)}, not used in the fit):")
        print(format_tables({"before": res.holdout_before, "after": res.holdout_after}))
    print("\nfitted points:")
    print(format_tables({"before": res.fit_before, "after": res.fit_after}))
    for w in res.warnings:
        print(f"warning: {w}")
    if args.dry_run:
        print("\ndry run: nothing written")
    else:
        print(f"\nwrote {out_path}" + (f" (previous file kept as {backup})" if backup else ""))
    return 0


def _run_check(args: argparse.Namespace) -> int:
    import numpy as np

    from portcas.box import load_box
    from services.calibration.check import format_tables, grid_check, plot_fig9
    from services.calibration.observations import load_points, parse_heights

    box = load_box(args.box)
    ids, pts = load_points(args.points, parse_heights(args.heights))
    pts = pts + np.array([0.0, 0.0, args.marker_offset_mm])
    truth = load_box(args.truth_box) if args.truth_box is not None else None
    obs = _observe(args, box, ids, pts, truth)
    checks = {}
    if args.before is not None:
        checks["before"] = grid_check(load_box(args.before), obs, args.method)
    checks["after" if args.before is not None else "box"] = grid_check(box, obs, args.method)
    report: dict[str, Any] = {
        "box": str(args.box),
        "method": args.method,
        "tables": {k: c.table.to_dict() for k, c in checks.items()},
    }
    if args.plots is not None:
        path = plot_fig9(checks, args.plots / "fig9.png", title=f"grid test: {args.box.name}")
        report["plot"] = str(path)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_tables({k: c.table for k, c in checks.items()}))
        if "plot" in report:
            print(f"plot: {report['plot']}")
    return 0


def _run_as_built(args: argparse.Namespace) -> int:
    from libs.virtualscene.build_errors import perturb_box
    from portcas.box import load_box, write_box

    box = perturb_box(
        load_box(args.box),
        args.rotation_deg,
        args.position_mm,
        args.principal_point_px,
        seed=args.seed,
    )
    write_box(box, args.out)
    print(
        f"wrote as-built box {args.out} ({args.rotation_deg} deg, {args.position_mm} mm, "
        f"{args.principal_point_px} px per camera, seed {args.seed})",
        file=sys.stderr,
    )
    return 0

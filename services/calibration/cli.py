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
import dataclasses
import json
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from portcas.options import (
    add_box_argument,
    add_choice_argument,
    add_json_argument,
    add_method_argument,
    add_value_argument,
)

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
    add_value_argument(
        p,
        "--marker-offset-mm",
        0.0,
        "height of the marker centre above the touched point, e.g. 4 for an 8 mm marker "
        "resting on it",
        metavar="DZ",
    )


def _add_plots_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--plots", type=Path, metavar="DIR", help=f"write {what} here")


def _add_live_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("live (the tip held on each point, over zenoh)")
    g.add_argument(
        "--instrument", metavar="NAME", help="whose marker to follow live (default: first)"
    )
    add_value_argument(g, "--steady-s", 1.0, "hold still this long")
    add_value_argument(g, "--steady-px", 1.5, "allowed marker wobble")
    add_value_argument(g, "--point-timeout-s", 120.0, "skip a point after this")


def _add_virtual_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("virtual box (no hardware)")
    add_value_argument(g, "--rotation-deg", 2.0, "as-built rotation error per camera")
    add_value_argument(g, "--position-mm", 5.0, "as-built position error per camera")
    add_value_argument(g, "--principal-point-px", 0.0, "as-built principal point shift per camera")
    add_value_argument(g, "--noise-px", 0.3, "marker centroid noise")
    add_value_argument(g, "--seed", 0, "seed of the as-built errors and noise")


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="calib_command", metavar="STEP", required=True)
    for name, add_options, help, description in _STEPS:
        add_options(sub.add_parser(name, help=help, description=description))


def _intrinsics_options(p: argparse.ArgumentParser) -> None:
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
    add_value_argument(p, "--square-mm", 20.0, "checkerboard square size")
    p.add_argument(
        "--charuco",
        action="store_true",
        help="the board is an OpenCV ChArUco board (COLSxROWS inner corners)",
    )
    add_value_argument(p, "--marker-mm", 0.0, "ChArUco marker size; 0 is 0.75 x the square")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco ArUco dictionary")
    add_value_argument(p, "--views", 20, "views to capture from a stream")
    add_value_argument(
        p,
        "--min-shift-px",
        40.0,
        "a stream view is kept only if the board moved this far (mean corner shift)",
    )
    add_value_argument(p, "--timeout-s", 300.0, "give up capturing after this long")
    add_value_argument(
        p, "--max-view-error-px", 1.0, "reject views whose rms reprojection error is above this"
    )
    p.add_argument(
        "--zero-tangent",
        action="store_true",
        help="fix p1 = p2 = 0 (the OCamCalib polynomial has no tangential terms)",
    )
    add_value_argument(p, "--ocam-degree", 4, "Scaramuzza polynomial degree")
    p.add_argument("--out", type=Path, metavar="DIR", help="output directory (default calib-<ID>)")
    add_box_argument(p, "also write the intrinsics into this box file's camera (keeps a backup)")
    add_choice_argument(
        p, "--model", ("pinhole", "ocamcalib"), "which model --box receives (default pinhole)"
    )
    add_value_argument(
        p,
        "--virtual-principal-point-px",
        0.0,
        "--source virtual: the rendering camera's principal point is this far off the box "
        "file's (hidden truth)",
        metavar="PX",
    )
    add_value_argument(p, "--seed", 0, "--source virtual: seed of poses and shift")
    add_json_argument(p)


def _extrinsics_options(p: argparse.ArgumentParser) -> None:
    from portcas.session import add_zenoh_arguments

    add_box_argument(p, "box file to calibrate", required=True)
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
    _add_live_args(p)
    p.add_argument("--save-observations", type=Path, metavar="CSV", help="write what was observed")
    _add_plots_arg(p, "fig9_extrinsics.png (all points, before and after)")
    add_value_argument(
        p,
        "--holdout-every",
        4,
        "keep every n-th point out of the fit to measure 3-D error; 0 = none",
    )
    add_value_argument(p, "--f-scale-px", 1.0, "robust loss scale")
    p.add_argument(
        "--refine-focal",
        action="store_true",
        help="also refine each camera's focal length (needs two or more heights)",
    )
    p.add_argument("--out", type=Path, metavar="FILE", help="write the calibrated box here instead")
    p.add_argument("--dry-run", action="store_true", help="solve and report, write nothing")
    add_json_argument(p)
    _add_virtual_args(p)
    add_zenoh_arguments(p)


def _check_options(p: argparse.ArgumentParser) -> None:
    from portcas.session import add_zenoh_arguments

    add_box_argument(p, "box file to check", required=True)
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
    add_method_argument(p)
    _add_plots_arg(p, "fig9.png")
    _add_live_args(p)
    add_value_argument(p, "--noise-px", 0.3, "virtual centroid noise")
    add_value_argument(p, "--seed", 1, "virtual noise seed")
    add_json_argument(p)
    add_zenoh_arguments(p)


def _as_built_options(p: argparse.ArgumentParser) -> None:
    add_box_argument(p, "nominal box (default: the default box)")
    p.add_argument("--out", required=True, type=Path, metavar="FILE", help="where to write it")
    _add_virtual_args(p)


_STEPS: tuple[tuple[str, Callable[[argparse.ArgumentParser], None], str, str], ...] = (
    (
        "intrinsics",
        _intrinsics_options,
        "checkerboard views -> pinhole + OCamCalib intrinsics",
        "Calibrate one camera's intrinsics from checkerboard views.",
    ),
    (
        "extrinsics",
        _extrinsics_options,
        "tip on known points -> camera poses in the box file",
        "Solve every camera's pose from the tip placed on known points "
        "and write the poses into the box file.",
    ),
    (
        "check",
        _check_options,
        "grid test: accuracy table and Fig. 9-style plots",
        "Replay the grid test through a box and report its accuracy.",
    ),
    (
        "as-built",
        _as_built_options,
        "write a badly built version of a box (virtual truth)",
        "Perturb every camera of a box by the given amounts.",
    ),
)


# ---------------------------------------------------------------- configs (built once)


@dataclass(frozen=True)
class KnownPoints:
    """Which known points the tip visits (``--points``, ``--heights``, ``--marker-offset-mm``)."""

    points: str
    heights: str | None
    marker_offset_mm: float

    def load(self) -> tuple[tuple[str, ...], Any]:
        """(point ids, (N, 3) marker-centre positions in mm)."""
        import numpy as np

        from services.calibration.observations import load_points, parse_heights

        ids, pts = load_points(self.points, parse_heights(self.heights))
        return ids, pts + np.array([0.0, 0.0, self.marker_offset_mm])


@dataclass(frozen=True)
class AsBuilt:
    """How badly the virtual box is built (``--rotation-deg`` ...) and the observation noise."""

    rotation_deg: float
    position_mm: float
    principal_point_px: float
    noise_px: float
    seed: int

    def truth(self, box: Any) -> Any:
        from libs.virtualscene.build_errors import BuildErrors, perturb_box

        errors = BuildErrors(self.rotation_deg, self.position_mm, self.principal_point_px)
        return perturb_box(box, errors, seed=self.seed)


@dataclass(frozen=True)
class LivePoints:
    """Recording the points live: whose marker, how steady, how long, which zenoh."""

    instrument: str | None
    steady_s: float
    steady_px: float
    point_timeout_s: float
    box_id: str | None
    zenoh: Any  # portcas.session.ZenohSettings


@dataclass(frozen=True)
class IntrinsicsConfig:
    camera: str
    source: str
    board: tuple[int, int]
    square_mm: float
    charuco: bool
    marker_mm: float
    dictionary: str
    views: int
    min_shift_px: float
    timeout_s: float
    max_view_error_px: float
    zero_tangent: bool
    ocam_degree: int
    out: Path | None
    box: Path | None
    model: str
    virtual_principal_point_px: float
    seed: int
    json: bool


@dataclass(frozen=True)
class ExtrinsicsConfig:
    box: Path
    known: KnownPoints
    observations: Path | None
    virtual: AsBuilt | None
    live: LivePoints
    save_observations: Path | None
    plots: Path | None
    holdout_every: int
    f_scale_px: float
    refine_focal: bool
    out: Path | None
    dry_run: bool
    json: bool


@dataclass(frozen=True)
class CheckConfig:
    box: Path
    before: Path | None
    known: KnownPoints
    observations: Path | None
    truth_box: Path | None
    noise_px: float
    seed: int
    live: LivePoints
    method: str
    plots: Path | None
    json: bool


@dataclass(frozen=True)
class AsBuiltConfig:
    box: Path | None
    out: Path
    as_built: AsBuilt


def config_from_args(
    args: argparse.Namespace,
) -> IntrinsicsConfig | ExtrinsicsConfig | CheckConfig | AsBuiltConfig:
    """The step's frozen config, checked once; the step functions never see ``args``."""
    from portcas.errors import ConfigError
    from portcas.session import config_from_namespace

    step = args.calib_command
    if step == "intrinsics":
        if args.views < 3 or args.square_mm <= 0:
            raise ConfigError("--views needs at least 3 and --square-mm a positive size")
        return config_from_namespace(IntrinsicsConfig, args)
    if step == "as-built":
        return AsBuiltConfig(args.box, args.out, config_from_namespace(AsBuilt, args))
    from portcas.session import settings_from_args

    live = config_from_namespace(LivePoints, args, zenoh=settings_from_args(args))
    known = config_from_namespace(KnownPoints, args)
    if step == "extrinsics":
        if args.holdout_every < 0:
            raise ConfigError(f"--holdout-every {args.holdout_every}; expected 0 (none) or more")
        virtual = config_from_namespace(AsBuilt, args) if args.virtual else None
        return config_from_namespace(
            ExtrinsicsConfig, args, known=known, virtual=virtual, live=live
        )
    return config_from_namespace(CheckConfig, args, known=known, live=live)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if isinstance(cfg, IntrinsicsConfig):
        return run_intrinsics(cfg)
    if isinstance(cfg, ExtrinsicsConfig):
        return run_extrinsics(cfg)
    if isinstance(cfg, CheckConfig):
        return run_check(cfg)
    return run_as_built(cfg)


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


def _capture_stream(cfg: IntrinsicsConfig, board: Any) -> list[tuple[str, Any, Any]]:
    """Views (name, image, corners) from a live stream, with progress and coverage guidance."""
    import time

    import cv2

    from portcas.errors import SourceError
    from services.calibration.intrinsics import Coverage, ViewSelector, detect_corners

    src: Any = int(cfg.source) if cfg.source.isdigit() else cfg.source
    is_file = isinstance(src, str) and Path(src).exists()
    cap = cv2.VideoCapture(src)
    if not cap.isOpened():
        raise SourceError(f"--source {cfg.source!r}: cannot open (V4L2 index, video file or URI)")
    kept: list[tuple[str, Any, Any]] = []
    selector = ViewSelector(cfg.min_shift_px)
    coverage: Coverage | None = None
    t0 = time.monotonic()
    failures = 0
    try:
        print(
            f"show the {board.cols}x{board.rows} board, tilted 20-45 degrees, all over the image, "
            f"holding it still for a moment at each place; {cfg.views} views needed",
            file=sys.stderr,
        )
        while len(kept) < cfg.views and time.monotonic() - t0 < cfg.timeout_s:
            ok, frame = cap.read()
            if not ok:
                if is_file:
                    break  # end of a video file
                failures += 1
                if failures > 100:
                    raise SourceError(f"--source {cfg.source!r}: stopped delivering frames")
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
            print(f"view {len(kept)}/{cfg.views} kept. {coverage.text()}", file=sys.stderr)
    finally:
        cap.release()
    return kept


def run_intrinsics(cfg: IntrinsicsConfig) -> int:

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

    if cfg.charuco:
        board = BoardSpec(
            cfg.board[0],
            cfg.board[1],
            cfg.square_mm,
            kind="charuco",
            marker_mm=cfg.marker_mm or 0.75 * cfg.square_mm,
            dictionary=cfg.dictionary,
        )
    else:
        board = BoardSpec(cfg.board[0], cfg.board[1], cfg.square_mm)
    views: list[tuple[str, Any, Any]] = []
    src_path = Path(cfg.source)
    if cfg.source == "virtual":
        from services.calibration.synthetic import synthetic_views

        cam = load_box(cfg.box).camera(cfg.camera)
        if not isinstance(cam.model, PinholeModel):
            raise ConfigError(f"--source virtual renders pinhole cameras; {cfg.camera} is not one")
        model = cam.model
        if cfg.virtual_principal_point_px > 0:
            from libs.virtualscene.build_errors import shift_principal_point

            rng = np.random.default_rng(cfg.seed)
            a = rng.uniform(0, 2 * np.pi)
            shifted = shift_principal_point(
                model,
                cfg.virtual_principal_point_px * np.cos(a),
                cfg.virtual_principal_point_px * np.sin(a),
            )
            assert isinstance(shifted, PinholeModel)  # shift_principal_point keeps the model type
            model = shifted
            print(
                f"virtual camera: principal point ({model.cx_px:.2f}, {model.cy_px:.2f}) px",
                file=sys.stderr,
            )
        images = synthetic_views(model, board, max(cfg.views, 6), seed=cfg.seed + 7)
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
        views = _capture_stream(cfg, board)
    if not views:
        raise CalibrationError(f"--source {cfg.source!r}: no frames")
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
        max_view_error_px=cfg.max_view_error_px,
        zero_tangent=cfg.zero_tangent,
    )
    ocam, ocam_fit_px = fit_scaramuzza(res.model, cfg.ocam_degree)
    out_dir = cfg.out or Path(f"calib-{cfg.camera}")
    out_dir.mkdir(parents=True, exist_ok=True)
    ocam_path = out_dir / "calib_results.txt"
    save_ocamcalib(ocam, ocam_path)
    round_trip = ocam_round_trip_px(ocam, load_ocamcalib(ocam_path))
    report = {
        "camera": cfg.camera,
        **res.to_dict(),
        "ocamcalib_file": str(ocam_path),
        "ocam_fit_max_px": ocam_fit_px,
        "ocam_round_trip_px": round_trip,
    }
    (out_dir / "intrinsics.json").write_text(json.dumps(report, indent=2), encoding="utf-8")
    if cfg.box is not None:
        box = load_box(cfg.box)
        old = box.camera(cfg.camera)
        model: CameraModel = res.model if cfg.model == "pinhole" else ocam
        if (model.width_px, model.height_px) != (old.width_px, old.height_px):
            log.warning(
                "camera %s: box says %dx%d, the views are %dx%d; the box now uses %dx%d",
                cfg.camera,
                old.width_px,
                old.height_px,
                w,
                h,
                w,
                h,
            )
        cams = [
            dataclasses.replace(c, model=model) if c.id == cfg.camera else c for c in box.cameras
        ]
        backup = write_box(
            box.with_cameras(
                [Camera(c.id, c.model, c.pose, c.fps, capture=c.capture) for c in cams]
            ),
            cfg.box,
        )
        report["box_written"] = str(cfg.box)
        report["box_backup"] = str(backup) if backup else None
    if cfg.json:
        print(json.dumps(report, indent=2))
    else:
        m = res.model
        for v in res.views:
            err = f"{v.error_px:.3f} px" if v.found else "-"
            print(f"  {v.name:<24} {'used' if v.used else 'not used':<9} {err:<10} {v.reason}")
        print(
            f"camera {cfg.camera}: {res.n_used} of {len(res.views)} views, rms {res.rms_px:.3f} px"
        )
        print(f"  fx {m.fx_px:.2f}  fy {m.fy_px:.2f}  cx {m.cx_px:.2f}  cy {m.cy_px:.2f} px")
        print(f"  dist k1 k2 p1 p2 k3 = {', '.join(f'{d:.5f}' for d in m.dist)}")
        print(f"  {res.coverage.text()}")
        print(
            f"  OCamCalib: {ocam_path} (polynomial fit max {ocam_fit_px:.3f} px, "
            f"file round trip {round_trip:.4f} px)"
        )
        if cfg.box is not None:
            print(f"  box file {cfg.box} updated ({cfg.model}); backup {report['box_backup']}")
    return 0


# ---------------------------------------------------------------- extrinsics / check


def _observe(
    observations: Path | None,
    truth: Any | None,
    noise_px: float,
    seed: int,
    live: LivePoints,
    box: Any,
    ids: tuple[str, ...],
    pts: Any,
) -> Any:
    """Observations from the CSV, through the virtual as-built ``truth`` box, or live."""
    from services.calibration.observations import read_observations
    from services.calibration.synthetic import observe_points

    if observations is not None:
        return read_observations(observations).for_box(box)
    if truth is not None:
        return observe_points(truth, pts, noise_px, seed=seed + 1000, point_ids=ids)
    return _observe_live(live, box, ids, pts)


def _observe_live(live: LivePoints, box: Any, ids: tuple[str, ...], pts: Any) -> Any:
    from portcas.session import Node
    from services.calibration.live import MarkerListener, PointRecorder, collect_points, subscribe

    box_id = live.box_id or box.id
    inst = live.instrument or box.instruments[0].name
    box.instrument(inst)  # validates the name
    recorder = PointRecorder(box.camera_ids, steady_s=live.steady_s, steady_px=live.steady_px)
    listener = MarkerListener(recorder, box_id, inst)
    with Node("calibration", box_id, live.zenoh) as node:
        subscribe(node, listener)
        print(
            f"listening to the {inst} marker of box {box_id} in cameras "
            f"{', '.join(box.camera_ids)}; Ctrl-C aborts without writing",
            file=sys.stderr,
        )
        obs = collect_points(recorder, ids, pts, timeout_s=live.point_timeout_s)
    if listener.rejected:
        log.warning(
            "%d malformed marker messages dropped (last: %s)",
            listener.rejected,
            listener.last_error,
        )
    return obs


def run_extrinsics(cfg: ExtrinsicsConfig) -> int:

    from portcas.box import load_box, write_box
    from services.calibration.check import format_tables
    from services.calibration.extrinsics import calibrate_extrinsics
    from services.calibration.observations import write_observations

    box = load_box(cfg.box)
    ids, pts = cfg.known.load()
    v = cfg.virtual
    truth = v.truth(box) if v is not None else None
    obs = _observe(
        cfg.observations,
        truth,
        v.noise_px if v else 0.0,
        v.seed if v else 0,
        cfg.live,
        box,
        ids,
        pts,
    )
    if cfg.save_observations is not None:
        write_observations(obs, cfg.save_observations)
    res = calibrate_extrinsics(
        box,
        obs,
        holdout_every=cfg.holdout_every,
        f_scale_px=cfg.f_scale_px,
        refine_focal=cfg.refine_focal,
    )
    out_path = cfg.out or cfg.box
    plot = None
    if cfg.plots is not None:
        from services.calibration.check import grid_check, plot_fig9

        plot = plot_fig9(
            {"before": grid_check(box, obs), "after": grid_check(res.box, obs)},
            cfg.plots / "fig9_extrinsics.png",
            title=f"extrinsics: {cfg.box.name}",
        )
    backup = None
    if not cfg.dry_run:
        backup = write_box(res.box, out_path)
    report: dict[str, Any] = {
        "box": str(cfg.box),
        **res.to_dict(),
        "written": None if cfg.dry_run else str(out_path),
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
    if cfg.json:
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
    if cfg.dry_run:
        print("\ndry run: nothing written")
    else:
        print(f"\nwrote {out_path}" + (f" (previous file kept as {backup})" if backup else ""))
    return 0


def run_check(cfg: CheckConfig) -> int:

    from portcas.box import load_box
    from services.calibration.check import format_tables, grid_check, plot_fig9

    box = load_box(cfg.box)
    ids, pts = cfg.known.load()
    truth = load_box(cfg.truth_box) if cfg.truth_box is not None else None
    obs = _observe(cfg.observations, truth, cfg.noise_px, cfg.seed, cfg.live, box, ids, pts)
    checks = {}
    if cfg.before is not None:
        checks["before"] = grid_check(load_box(cfg.before), obs, cfg.method)
    checks["after" if cfg.before is not None else "box"] = grid_check(box, obs, cfg.method)
    report: dict[str, Any] = {
        "box": str(cfg.box),
        "method": cfg.method,
        "tables": {k: c.table.to_dict() for k, c in checks.items()},
    }
    if cfg.plots is not None:
        path = plot_fig9(checks, cfg.plots / "fig9.png", title=f"grid test: {cfg.box.name}")
        report["plot"] = str(path)
    if cfg.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_tables({k: c.table for k, c in checks.items()}))
        if "plot" in report:
            print(f"plot: {report['plot']}")
    return 0


def run_as_built(cfg: AsBuiltConfig) -> int:
    from portcas.box import load_box, write_box

    a = cfg.as_built
    box = a.truth(load_box(cfg.box))
    write_box(box, cfg.out)
    print(
        f"wrote as-built box {cfg.out} ({a.rotation_deg} deg, {a.position_mm} mm, "
        f"{a.principal_point_px} px per camera, seed {a.seed})",
        file=sys.stderr,
    )
    return 0

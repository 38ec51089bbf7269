"""``portcas segmenter``: segment one camera's coloured markers and publish ``Markers``."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from portcas.box import add_trajectory_arguments
from portcas.options import add_box_argument, add_choice_argument, add_supersample_argument
from portcas.session import add_zenoh_arguments

if TYPE_CHECKING:
    from services.segmenter.node import SegmenterSettings


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--camera", required=True, metavar="ID", help="camera id in the box file")
    p.add_argument(
        "--source",
        default="virtual",
        metavar="URI",
        help="V4L2 index (0, /dev/video0, v4l2:0), http(s)/rtsp URL, video file, image "
        "folder, or 'virtual' (default) for the virtual box camera",
    )
    add_box_argument(p, "box file; without it the box is fetched from config/box (triangulator)")
    add_trajectory_arguments(p, "virtual source")
    p.add_argument(
        "--max-fps",
        type=float,
        default=0.0,
        metavar="F",
        help="process at most F frames per second (0 = no limit)",
    )
    add_choice_argument(
        p,
        "--centroid",
        ("contour", "weighted"),
        "centroid from contour moments (default) or colour-weighted",
    )
    p.add_argument("--no-roi", action="store_true", help="search every frame in full")
    p.add_argument("--min-area-px", type=float, default=20.0, help="smallest marker blob (px)")
    p.add_argument("--max-area-px", type=float, default=60000.0, help="largest marker blob (px)")
    p.add_argument(
        "--min-circularity",
        type=float,
        default=0.55,
        help="reject blobs with 4*pi*area/perimeter^2 below this",
    )
    p.add_argument(
        "--json-stats",
        action="store_true",
        help="print frame, rate and detection counts as JSON on stdout at exit",
    )
    p.add_argument(
        "--no-clock-sync",
        action="store_true",
        help="publish frame stamps in this host's clock, without measuring its offset to the "
        "router host's clock (default: measure and correct)",
    )
    v = p.add_argument_group("virtual source (--source virtual)")
    v.add_argument("--noise-dn", type=float, default=2.0, help="sensor noise sigma (default 2 DN)")
    v.add_argument("--blur-px", type=float, default=0.7, help="optical blur sigma (default 0.7 px)")
    v.add_argument("--exposure", type=float, default=1.0, help="brightness gain (default 1.0)")
    add_supersample_argument(
        v, 1, " in real time: 9 ms a frame; the accuracy benchmark and recordings use 3"
    )
    v.add_argument(
        "--distractor",
        default="",
        metavar="INST[:disc|stripe]",
        help="draw a static blob of instrument INST's colour (robustness tests)",
    )
    add_zenoh_arguments(p)


def settings_from(args: argparse.Namespace) -> SegmenterSettings:
    from libs.segmentation.core import SegmenterConfig
    from portcas.session import config_from_namespace, settings_from_args
    from services.segmenter.node import SegmenterSettings
    from services.segmenter.sources import VirtualOptions

    return config_from_namespace(
        SegmenterSettings,
        args,
        camera_id=args.camera,
        box_path=args.box,
        clock_sync=not args.no_clock_sync,
        zenoh=settings_from_args(args),
        segmenter=config_from_namespace(SegmenterConfig, args, use_roi=not args.no_roi),
        virtual=config_from_namespace(VirtualOptions, args),
    )


def run(args: argparse.Namespace) -> int:
    from services.segmenter.node import SegmenterNode

    SegmenterNode(settings_from(args)).run()
    return 0

"""``portcas triangulator``: markers from every camera in, 3-D tip positions out."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from portcas.options import add_box_argument, add_method_argument
from portcas.session import add_zenoh_arguments

if TYPE_CHECKING:
    from services.triangulator.node import TriangulatorConfig


def configure(p: argparse.ArgumentParser) -> None:
    add_box_argument(p, "box file (default: the built-in default box)")
    add_method_argument(
        p,
        "lsq: least squares + reprojection refinement + outlier rejection "
        "(default); paper: mean of pairwise closest points (paper Eq. 6-7)",
    )
    p.add_argument(
        "--window-ms",
        type=float,
        metavar="MS",
        default=None,
        help="grouping window across cameras (default: half the frame period)",
    )
    p.add_argument(
        "--outlier-px",
        type=float,
        metavar="PX",
        default=2.0,
        help="reprojection error above which a camera is dropped (default 2)",
    )
    p.add_argument(
        "--sigma-px",
        type=float,
        metavar="PX",
        default=0.3,
        help="centroid noise used for the published covariance (default 0.3)",
    )
    p.add_argument(
        "--camera-timeout-s",
        type=float,
        metavar="S",
        default=1.0,
        help="stop waiting for a camera silent this long (default 1)",
    )
    p.add_argument(
        "--no-stamp-checks",
        action="store_true",
        help="accept capture times far from the box clock (replaying recordings with their "
        "original stamps); rate, duplicate and out-of-order checks still apply",
    )
    add_zenoh_arguments(p)


def config_from_args(args: argparse.Namespace) -> TriangulatorConfig:
    from portcas.session import config_from_namespace
    from services.triangulator.node import TriangulatorConfig

    return config_from_namespace(
        TriangulatorConfig, args, box_path=args.box, check_stamps=not args.no_stamp_checks
    )


def run(args: argparse.Namespace) -> int:
    from portcas.session import settings_from_args
    from services.triangulator.node import run

    return run(config_from_args(args), settings_from_args(args))

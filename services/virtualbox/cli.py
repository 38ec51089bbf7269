"""``portcas virtualbox``: publish the virtual box's ground-truth tips (``Truth``).

The frames themselves come from ``portcas segmenter --source virtual --camera ID`` (one per camera),
which renders the same trajectory; give every process the same ``--trajectory`` and ``--epoch-ns``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from portcas.session import add_zenoh_arguments


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--box", type=Path, metavar="FILE", help="box file (default: the default box)")
    p.add_argument(
        "--trajectory",
        default="grid",
        metavar="SPEC",
        help="grid (default), reach[:seed=N], circle, static or file:PATH",
    )
    p.add_argument(
        "--epoch-ns",
        type=int,
        default=0,
        metavar="N",
        help="trajectory time zero in ns since the Unix epoch (default 0)",
    )
    p.add_argument("--rate-hz", type=float, default=30.0, help="truth publish rate (default 30)")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from portcas.session import settings_from_args
    from services.virtualbox.node import TruthSettings, VirtualBoxNode

    settings = TruthSettings(
        box_path=args.box,
        box_id=args.box_id,
        trajectory=args.trajectory,
        epoch_ns=args.epoch_ns,
        rate_hz=args.rate_hz,
        zenoh=settings_from_args(args),
    )
    VirtualBoxNode(settings).run()
    return 0

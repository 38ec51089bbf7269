"""``portcas virtualbox``: publish the virtual box's ground-truth tips (``Truth``), or record it.

The frames themselves come from ``portcas segmenter --source virtual --camera ID`` (one per camera),
which renders the same trajectory; give every process the same ``--trajectory`` and ``--epoch-ns``.

``--record DIR --duration S`` instead renders S seconds of every phone offline and writes them as
recordings ``portcas track`` reads (per camera an image folder with ``timestamps.csv`` in that
phone's own clock, plus ``box.toml``, ``truth.csv`` and ``recording.json``), then exits.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from portcas.box import add_scenario_arguments, add_trajectory_arguments
from portcas.options import (
    add_box_argument,
    add_duration_argument,
    add_json_argument,
    add_supersample_argument,
)
from portcas.session import add_zenoh_arguments


def configure(p: argparse.ArgumentParser) -> None:
    add_box_argument(p, "box file (default: the default box)")
    add_trajectory_arguments(p, "instrument motion")
    p.add_argument("--rate-hz", type=float, default=30.0, help="truth publish rate (default 30)")
    add_scenario_arguments(p)
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="render --duration seconds of every camera into DIR (for portcas track) and exit",
    )
    add_duration_argument(p, "length of a --record recording (default 10 s)", default=10.0)
    add_supersample_argument(p, 3)
    add_json_argument(p, "--record's summary")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from portcas.box import box_from_args
    from portcas.errors import ConfigError
    from portcas.session import config_from_namespace, settings_from_args
    from services.virtualbox.node import TruthSettings, VirtualBoxNode

    box = box_from_args(args)
    if args.record is not None:
        import json
        import sys

        from libs.virtualscene.recording import stderr_progress, write_recording

        if not 0 < args.duration <= 3600:
            raise ConfigError(f"--duration {args.duration}; expected 0-3600 seconds")
        if not 1 <= args.supersample <= 8:
            raise ConfigError(f"--supersample {args.supersample}; expected 1-8")
        summary = write_recording(
            box,
            args.record,
            args.trajectory,
            args.duration,
            supersample=args.supersample,
            progress=stderr_progress,
        )
        print(f"\nrecorded {summary['frames']} frames -> {args.record}", file=sys.stderr)
        if args.json:
            print(json.dumps(summary))
        return 0
    settings = config_from_namespace(
        TruthSettings, args, box_path=args.box, zenoh=settings_from_args(args)
    )
    VirtualBoxNode(settings, box=box).run()
    return 0

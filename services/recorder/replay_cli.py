"""``portcas replay``: republish an MCAP recording with its original timing.

``--rescore`` (re-simulating the recording) composes the recorder with the simulator, so it is
added by ``apps.replay``, the command the CLI runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from portcas.options import add_json_argument, add_list_argument
from portcas.session import add_zenoh_arguments

if TYPE_CHECKING:
    from services.recorder.node import ReplayConfig


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE.mcap", help="recording made by portcas record")
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="X",
        help="time factor: 2 = twice as fast, 0 = as fast as possible (default 1)",
    )
    add_list_argument(
        p,
        "--topics",
        "GLOB",
        "only keys matching this glob, e.g. 'portcas/*/cam/*/markers' (repeatable)",
    )
    p.add_argument(
        "--as-box",
        default=None,
        metavar="ID",
        help="republish under another box id (keys and payloads), e.g. to re-track "
        "next to a live box",
    )
    p.add_argument(
        "--serve-config",
        action="store_true",
        help="answer config/box with the recorded box file (when no triangulator does)",
    )
    add_json_argument(p, "a summary at the end")
    add_zenoh_arguments(p, box_id=False)


def config_from_args(args: argparse.Namespace) -> ReplayConfig:
    from services.recorder.node import ReplayConfig

    return ReplayConfig(
        path=args.file,
        speed=args.speed,
        topics=tuple(args.topics),
        as_box=args.as_box,
        serve_config=args.serve_config,
    )


def run(args: argparse.Namespace) -> int:
    from portcas.session import settings_from_args
    from services.recorder.node import replay

    summary = replay(config_from_args(args), settings_from_args(args))
    if args.json:
        json.dump(summary, sys.stdout)
        print()
    return 0

"""``portcas record``: every topic of a box into an MCAP file that survives ``kill -9``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from portcas.options import add_duration_argument, add_json_argument, add_value_argument
from portcas.session import add_zenoh_arguments

if TYPE_CHECKING:
    from services.recorder.node import RecordConfig


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", type=Path, required=True, metavar="FILE.mcap", help="recording to write"
    )
    add_value_argument(
        p,
        "--flush-s",
        0.5,
        "close the chunk, flush and fsync at least this often, the most a kill -9 can lose",
    )
    add_value_argument(p, "--chunk-kb", 64, "chunk size in KiB before an early flush")
    add_duration_argument(p, "stop after S seconds (default: until SIGTERM / Ctrl-C)")
    p.add_argument("--no-compress", action="store_true", help="store chunks uncompressed")
    add_json_argument(p, "a summary at the end")
    add_zenoh_arguments(p)


def config_from_args(args: argparse.Namespace) -> RecordConfig:
    from portcas.errors import ConfigError
    from services.recorder.node import RecordConfig

    if not args.box_id:
        raise ConfigError("--box-id is required: which box to record (portcas/<box>/**)")
    return RecordConfig(
        box_id=args.box_id,
        out=args.out,
        flush_interval_s=args.flush_s,
        chunk_bytes=args.chunk_kb * 1024,
        duration_s=args.duration,
        compress=not args.no_compress,
    )


def run(args: argparse.Namespace) -> int:
    from portcas.session import settings_from_args
    from services.recorder.node import record

    config = config_from_args(args)
    summary = record(config, settings_from_args(args))
    if args.json:
        json.dump(summary, sys.stdout)
        print()
    return 0

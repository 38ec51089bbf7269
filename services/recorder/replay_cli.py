"""``portcas replay``: republish an MCAP recording with its original timing."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from portcas.session import add_zenoh_arguments


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE.mcap", help="recording made by portcas record")
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="X",
        help="time factor: 2 = twice as fast, 0 = as fast as possible (default 1)",
    )
    p.add_argument(
        "--topics",
        action="append",
        default=[],
        metavar="GLOB",
        help="only keys matching this glob, e.g. 'portcas/*/cam/*/markers' (repeatable)",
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
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout at the end")
    g = p.add_argument_group("re-scoring (offline, no zenoh)")
    g.add_argument(
        "--rescore",
        action="store_true",
        help="re-simulate the recorded poses and inputs in a fresh simulator and compare "
        "its score with the recorded one, frame by frame (exit 1 if any differs)",
    )
    g.add_argument(
        "--scenario",
        default="normal",
        metavar="NAME",
        help="the session's anatomical scenario (default normal)",
    )
    g.add_argument("--seed", type=int, default=0, help="the session's anatomy seed (default 0)")
    g.add_argument(
        "--box",
        type=Path,
        metavar="FILE",
        help="box file (default: the recorded config/box, else the built-in box)",
    )
    add_zenoh_arguments(p, box_id=False)


def run(args: argparse.Namespace) -> int:
    from portcas.session import settings_from_args
    from services.recorder.node import ReplayConfig, replay

    if args.rescore:
        from portcas.box import load_box
        from services.recorder.rescore import rescore

        result = rescore(
            args.file, args.scenario, args.seed, load_box(args.box) if args.box else None
        )
        if args.json:
            json.dump(result, sys.stdout)
            print()
        else:
            print(
                f"{result['frames']} frames re-simulated, final score {result['final_score']} "
                f"(recorded {result['recorded_final_score']}), {result['mismatched_frames']} "
                "frames differ from the recording"
            )
        return 0 if result["mismatched_frames"] == 0 else 1

    config = ReplayConfig(
        path=args.file,
        speed=args.speed,
        topics=tuple(args.topics),
        as_box=args.as_box,
        serve_config=args.serve_config,
    )
    summary = replay(config, settings_from_args(args))
    if args.json:
        json.dump(summary, sys.stdout)
        print()
    return 0

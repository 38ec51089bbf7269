"""``portcas replay``: the recorder's replay, plus ``--rescore`` (re-simulate and compare scores).

Re-scoring runs the simulator on a recording, so it composes two services and lives here; plain
replay is ``services.recorder.replay_cli``.
"""

from __future__ import annotations

import argparse
import json
import sys

from portcas.options import add_box_argument
from services.recorder import replay_cli


def configure(p: argparse.ArgumentParser) -> None:
    replay_cli.configure(p)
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
    add_box_argument(g, "box file (default: the recorded config/box, else the built-in box)")


def run(args: argparse.Namespace) -> int:
    if not args.rescore:
        return replay_cli.run(args)
    from apps.rescore import rescore
    from portcas.box import load_box

    result = rescore(args.file, args.scenario, args.seed, load_box(args.box) if args.box else None)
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

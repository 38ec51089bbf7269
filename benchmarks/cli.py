"""``portcas bench NAME``: benchmarks that print JSON (and write it to ``--out``).

Speed goals live here, never in timed tests. Each benchmark module has ``run(**options) -> dict``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
import time
from pathlib import Path

# Name -> what it measures; the code is in benchmarks/<name>.py unless _MODULES says otherwise.
BENCHMARKS: dict[str, str] = {
    "accuracy": "paper Fig. 9 grid test on the virtual box, both methods",
    "speed": "segmenter frames/s, triangulations/s, filter updates/s",
    "latency": "frame published -> pose published over zenoh",
    "filter": "filter jitter reduction and lag",
    "sim": "simulator real-time factor and scripted-run outcomes",
    "gui": "instruments' and --gui window's CPU per frame; window frames/s",
    "calibration": "extrinsic / intrinsic calibration on the virtual box",
    "faults": "recovery after kills, router restarts and link faults",
    "scale": "many boxes through one router",
    "web": "camera pages in Chromium -> pose; dashboard with 30 boxes",
    "security": "secured router: rogues, spoofed identities, oversize, a flooding camera",
}
_MODULES = {"filter": "filter_quality"}

log = logging.getLogger("portcas.bench")


def configure(p: argparse.ArgumentParser) -> None:
    from portcas.options import add_json_argument, add_value_argument

    p.add_argument("name", choices=sorted(BENCHMARKS), help="which benchmark")
    add_json_argument(p)
    add_value_argument(
        p, "--out", Path("bench-out"), "directory for <name>.json and plots", metavar="DIR"
    )
    p.add_argument(
        "--quick", action="store_true", help="shorter run (fewer samples), for smoke tests"
    )


def run(args: argparse.Namespace) -> int:
    mod = importlib.import_module(f"benchmarks.{_MODULES.get(args.name, args.name)}")
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    log.info("benchmark %s: running (progress on stderr)", args.name)
    kwargs = {}
    import inspect

    params = inspect.signature(mod.run).parameters
    if "out_dir" in params:
        kwargs["out_dir"] = args.out
    if "quick" in params:
        kwargs["quick"] = args.quick
    result = mod.run(**kwargs)
    result.setdefault("benchmark", args.name)
    result.setdefault("elapsed_s", round(time.monotonic() - t0, 2))
    path = args.out / f"{args.name}.json"
    path.write_text(json.dumps(result, indent=2, default=float))
    log.info("benchmark %s: wrote %s", args.name, path)
    if args.json:
        print(json.dumps(result, indent=2, default=float))
    else:
        for k, v in result.items():
            print(f"{k}: {v}", file=sys.stdout)
    return 0

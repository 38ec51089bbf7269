"""``portcas clock``: measure this host's clock against the router host's (the box's clock).

Runs ``--bursts`` bursts of NTP-style exchanges with the router's clock queryable
(``portcas.clocksync``) and prints the offset (router minus this host), its uncertainty, the
smallest round trip and, over a long enough run, the drift. Segmenters do the same continuously
and correct their stamps; this command checks a device by hand (or in the namespace lab).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from portcas.options import add_json_argument, add_value_argument
from portcas.session import add_zenoh_arguments, settings_from_args


def configure(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p)
    add_value_argument(p, "--bursts", 5, "bursts of exchanges, 1-1000")
    add_value_argument(p, "--interval", 0.5, "seconds between bursts", metavar="S")
    add_value_argument(
        p,
        "--simulate-offset-ms",
        0.0,
        "pretend this host's clock is MS off (checks the measurement itself)",
    )
    add_json_argument(p, "the measurement")


def run(args: argparse.Namespace) -> int:
    from portcas.clock import HostClock
    from portcas.clocksync import ClockSync
    from portcas.session import session_scope

    if not 1 <= args.bursts <= 1000:
        raise SystemExit("--bursts: expected 1-1000")
    clock = HostClock(offset_ns=round(args.simulate_offset_ms * 1e6))
    box_id = args.box_id or "box1"
    with session_scope(settings_from_args(args)) as session:
        sync = ClockSync(session, box_id, clock_ns=clock.now_ns)
        deadline = time.monotonic() + 5.0
        while sync.exchange() is None:  # the router's queryable may take a moment to be seen
            if time.monotonic() > deadline:
                print(
                    "no reply from the router's clock (portcas/<box>/clock): is `portcas router` "
                    "running on the host given by --connect?",
                    file=sys.stderr,
                )
                return 1
            time.sleep(0.1)
        delays = []
        for k in range(args.bursts):
            best = sync.sync_once()
            if best is not None:
                delays.append(best.delay_ns)
            if k + 1 < args.bursts:
                time.sleep(args.interval)
        est = sync.estimate()
    out = {
        "offset_ms": round(est.offset_ns / 1e6, 4),
        "uncertainty_ms": round(est.uncertainty_ns / 1e6, 4),
        "drift_ppm": round(est.drift_ppm, 2),
        "min_delay_ms": round(min(delays) / 1e6, 4) if delays else None,
        "bursts": len(delays),
        "status": est.status,
        "simulated_offset_ms": args.simulate_offset_ms,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"router clock - this host = {out['offset_ms']:+.3f} ms +- {out['uncertainty_ms']:.3f} "
            f"ms (min round trip {out['min_delay_ms']} ms, drift {out['drift_ppm']} ppm, "
            f"{out['status']})"
        )
    return 0 if est.known else 1

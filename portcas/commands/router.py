"""``portcas router``: a zenoh router run with zenoh-python (zenohd is not needed).

It also serves the box's shared clock (``portcas.clocksync.serve_clock``).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

from portcas.errors import ConfigError
from portcas.session import install_sigterm

log = logging.getLogger("portcas.router")


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="JSON5",
        help="router JSON5 config (TLS, auth, ACL); --listen overrides its endpoints",
    )
    p.add_argument("--scouting", action="store_true", help="answer multicast scouting (LAN only)")


def build_router_config(args: argparse.Namespace) -> Any:
    import zenoh

    if args.zenoh_config is not None:
        try:
            conf = zenoh.Config.from_file(str(args.zenoh_config))
        except Exception as exc:  # zenoh raises ZError for any config problem
            raise ConfigError(
                f"{args.zenoh_config}: not a valid zenoh JSON5 config: {exc}"
            ) from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(args.scouting)))
    conf.insert_json5("mode", '"router"')
    listen = args.listen or ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if args.scouting:
        conf.insert_json5("scouting/multicast/enabled", "true")
    return conf


def run(args: argparse.Namespace) -> int:
    import zenoh

    install_sigterm()
    conf = build_router_config(args)
    try:
        session: Any = zenoh.open(conf)
    except Exception as exc:
        raise ConfigError(f"cannot start the router ({exc}); is the port already in use?") from None
    try:
        from portcas.clocksync import serve_clock

        # This host's clock is the box's shared clock: camera hosts measure theirs against it.
        clock_q = serve_clock(session)
        log.info("router %s listening on %s", session.zid(), args.listen or "config endpoints")
        try:
            while True:
                time.sleep(0.5)
        finally:
            clock_q.undeclare()
    finally:
        session.close()
        log.info("router stopped")

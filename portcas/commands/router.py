"""``portcas router``: a zenoh router run with zenoh-python (zenohd is not needed).

It also serves the box's shared clock (``portcas.clocksync.serve_clock``).

With ``--zenoh-config`` (the secured templates) the router also keeps an audit trail: refused
connections and ACL denials with the remote identity and the key, logged on stderr (rate-limited)
and served as JSON on ``portcas/_router/audit`` (``portcas status --denials``; the instructor's ACL
rule may read it). See ``portcas.audit``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

from portcas.errors import ConfigError
from portcas.options import add_choice_argument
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
    add_choice_argument(
        p,
        "--audit",
        ("auto", "on", "off"),
        "log refused connections and ACL denials and serve them on portcas/_router/audit "
        "(auto: on with --zenoh-config)",
    )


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
    install_sigterm()
    conf = build_router_config(args)
    if args.audit == "on" or (args.audit == "auto" and args.zenoh_config is not None):
        from portcas.audit import AuditLog, capture_stdout, init_zenoh_audit_logs

        audit = AuditLog()
        # zenoh's logs must be switched on before the first session, and go to fd 1; a user's own
        # RUST_LOG still reaches the terminal
        with capture_stdout(audit.feed, echo=bool(os.environ.get("RUST_LOG"))):
            init_zenoh_audit_logs()
            return _serve(conf, args, audit)
    return _serve(conf, args, None)


def _serve(conf: Any, args: argparse.Namespace, audit: Any) -> int:
    import zenoh

    try:
        session: Any = zenoh.open(conf)
    except Exception as exc:
        raise ConfigError(f"cannot start the router ({exc}); is the port already in use?") from None
    try:
        from portcas.clocksync import serve_clock

        # This host's clock is the box's shared clock: camera hosts measure theirs against it.
        clock_q = serve_clock(session)
        if audit is not None:
            from portcas.audit import KEY_AUDIT

            def reply(query: Any) -> None:
                query.reply(
                    KEY_AUDIT,
                    json.dumps(audit.snapshot()).encode(),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                )

            queryable = session.declare_queryable(KEY_AUDIT, reply)
        log.info(
            "router %s listening on %s%s",
            session.zid(),
            args.listen or "config endpoints",
            "; audit on" if audit is not None else "",
        )
        try:
            while True:
                time.sleep(0.5)
        finally:
            clock_q.undeclare()
    finally:
        if audit is not None:
            queryable.undeclare()
        session.close()
        log.info("router stopped")

"""``portcas web``: HTTPS gateway for phone camera pages and the live dashboard."""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path

from portcas.session import add_zenoh_arguments, config_from_namespace, settings_from_args


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--box", type=Path, metavar="FILE", help="box file (default: ask config/box)")
    p.add_argument("--host", default="0.0.0.0", help="address to listen on (default 0.0.0.0)")
    p.add_argument("--port", type=int, default=8443, help="HTTPS port (default 8443)")
    p.add_argument(
        "--public-host",
        default="",
        metavar="HOST",
        help="host name or IP the phones reach, used in the QR links (default: this machine's)",
    )
    p.add_argument("--cert", type=Path, metavar="PEM", help="certificate (e.g. from portcas certs)")
    p.add_argument("--key", type=Path, metavar="PEM", help="private key of --cert")
    p.add_argument(
        "--state-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="where the token secret and the self-signed certificate live "
        "(default ~/.local/state/portcas/web)",
    )
    p.add_argument(
        "--password",
        default="",
        help="dashboard password (also env PORTCAS_WEB_PASSWORD); none: open dashboard",
    )
    p.add_argument(
        "--own-box-only",
        action="store_true",
        help="dashboard of this box only (what the web identity of a secured box may read; "
        "run under the instructor's identity for every box)",
    )
    p.add_argument("--dashboard-hz", type=float, default=10.0, help="dashboard updates per second")
    p.add_argument("--no-qr", action="store_true", help="do not print the QR codes")
    p.add_argument("--json", action="store_true", help="print the camera URLs as JSON on stdout")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    import os

    from services.web.node import WebGateway, WebSettings
    from services.web.tls import default_state_dir

    settings = config_from_namespace(
        WebSettings,
        args,
        box_path=args.box,
        state_dir=args.state_dir or default_state_dir(),
        password=args.password or os.environ.get("PORTCAS_WEB_PASSWORD", ""),
        all_boxes=not args.own_box_only,
        print_qr=not args.no_qr,
        json_out=args.json,
        zenoh=settings_from_args(args),
    )
    gw = WebGateway(settings)
    try:
        asyncio.run(gw.run())
    except KeyboardInterrupt:
        return 130
    return 0

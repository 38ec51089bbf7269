"""``portcas deploy install``: put a device's systemd units and configs in place.

Examples::

    sudo /opt/portcas/bin/portcas deploy install --role laptop
    sudo /opt/portcas/bin/portcas deploy install --role pi --router tcp/192.168.1.10:7447
    sudo /opt/portcas/bin/portcas deploy install --role pi --router tcp/192.168.1.10:7447 \\
        --camera cam0 --source http://192.168.1.21:8080/video
    portcas deploy install --role camera --camera cam1 --source 0 --prefix /tmp/root --dry-run
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def configure(p: argparse.ArgumentParser) -> None:
    from portcas.options import (
        add_box_argument,
        add_json_argument,
        add_list_argument,
        add_value_argument,
    )

    sub = p.add_subparsers(dest="deploy_command", metavar="ACTION")
    i = sub.add_parser(
        "install",
        help="write units to <prefix>/etc/systemd/system, configs to <prefix>/etc/portcas",
        description="Install PortCAS systemd units and configuration for a device role.",
    )
    i.add_argument(
        "--role",
        required=True,
        choices=("pi", "laptop", "camera"),
        help="laptop: router + simulator; pi: triangulator + filter; camera: segmenters only",
    )
    add_value_argument(
        i,
        "--prefix",
        Path("/"),
        "filesystem root to install under; a directory for staging or tests",
        metavar="DIR",
    )
    i.add_argument(
        "--dry-run", action="store_true", help="print what would be written, write nothing"
    )
    add_list_argument(
        i,
        "--camera",
        "ID",
        "add a segmenter for camera ID (repeatable; pair each with --source)",
    )
    add_list_argument(
        i,
        "--source",
        "URI",
        "that camera's source: V4L2 index, http://phone:8080/video, rtsp://..., virtual",
    )
    i.add_argument(
        "--router",
        metavar="ENDPOINT",
        help="router endpoint, e.g. tcp/192.168.1.10:7447 (default: the local router on the "
        "laptop, multicast scouting elsewhere)",
    )
    i.add_argument(
        "--zenoh",
        choices=("client", "peer", "scouting"),
        help="how services join: client = all through the router (default with a router), "
        "peer = meshed peers + router, scouting = multicast, no endpoints (default "
        "without a router)",
    )
    i.add_argument(
        "--zenoh-file",
        type=Path,
        metavar="JSON5",
        help="install this zenoh client config (e.g. TLS / credentials from deploy/security) "
        "as /etc/portcas/zenoh-client.json5",
    )
    add_list_argument(
        i,
        "--add",
        "SERVICE",
        "also install SERVICE on this device (repeatable), e.g. triangulator on the laptop",
        choices=("router", "triangulator", "filter", "simulator", "virtualbox"),
    )
    add_box_argument(
        i,
        "box file to install as /etc/portcas/box.toml (default: the default box, kept if present)",
    )
    i.add_argument(
        "--box-id",
        metavar="ID",
        help="box id a camera-only device asks the network for (default: the default box's id)",
    )
    i.add_argument(
        "--exec",
        dest="portcas_exec",
        type=Path,
        metavar="PATH",
        help="absolute path of the portcas script in the units (default: this installation's)",
    )
    i.add_argument(
        "--user", default="portcas", help="system user the services run as (default portcas)"
    )
    add_list_argument(
        i,
        "--args",
        "SERVICE=ARGS",
        "extra command-line arguments for one service's env file, e.g. "
        "'filter=--max-gap-s 0.5' or 'segmenter@cam0=--fps 15' (repeatable)",
    )
    i.add_argument(
        "--enable",
        action="store_true",
        help="run systemctl daemon-reload and enable --now the units (real installs, as root)",
    )
    add_json_argument(i)


def _options(args: argparse.Namespace) -> object:
    from deploy.install import InstallOptions, default_portcas_exec
    from portcas.errors import ConfigError

    if len(args.camera) != len(args.source):
        raise ConfigError(
            f"{len(args.camera)} --camera but {len(args.source)} --source; give one --source per --camera"
        )
    extra: dict[str, str] = {}
    for item in args.args:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--args {item!r}; expected SERVICE=ARGS, e.g. filter=--verbose")
        extra[name] = value
    box_id = args.box_id
    if box_id is None and args.role == "camera" and args.box is None:
        from portcas.box import load_box

        box_id = load_box(None).id
    return InstallOptions(
        role=args.role,
        prefix=args.prefix,
        portcas_exec=args.portcas_exec or default_portcas_exec(),
        user=args.user,
        router=args.router,
        cameras=tuple(zip(args.camera, args.source, strict=True)),
        add=tuple(args.add),
        box_file=args.box,
        box_id=box_id,
        zenoh=args.zenoh,
        zenoh_file=args.zenoh_file,
        extra_args=extra,
    )


def run(args: argparse.Namespace) -> int:
    from deploy.install import InstallOptions, apply, enable, plan, unit_names
    from portcas.errors import ConfigError

    if args.deploy_command != "install":
        print(
            "usage: portcas deploy install --role pi|laptop|camera [...]; see --help",
            file=sys.stderr,
        )
        return 2
    opts = _options(args)
    if not isinstance(opts, InstallOptions):
        raise ConfigError("internal: install options not built")
    actions = apply(plan(opts), opts, dry_run=args.dry_run)
    units = unit_names(opts)
    real = opts.prefix.resolve() == Path("/")
    if args.enable and not args.dry_run:
        if not real:
            raise ConfigError("--enable only makes sense with --prefix / (the running system)")
        actions += enable(opts)
        next_steps: list[str] = []
    else:
        next_steps = ["systemctl daemon-reload", f"systemctl enable --now {' '.join(units)}"]
    if args.json:
        json.dump(
            {
                "role": opts.role,
                "prefix": str(opts.prefix),
                "units": units,
                "actions": actions,
                "next": next_steps,
                "dry_run": bool(args.dry_run),
            },
            sys.stdout,
            indent=2,
        )
        print()
    else:
        for line in actions:
            print(line)
        if next_steps:
            print("next (as root on the device):")
            for line in next_steps:
                print(f"  {line}")
    return 0

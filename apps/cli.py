"""``portcas`` command line: one console script, one subcommand per service or tool.

Each subcommand lives in a module with ``configure(parser)`` (argparse only, cheap to import) and
``run(args) -> int`` (imports the heavy parts). So ``portcas segmenter --help`` on a phone never
imports pybullet, and a missing extra gives a message naming the extra to install.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from portcas import __version__
from portcas.errors import PortcasError

# name -> (module, one-line help, extra that provides its dependencies)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "router": ("portcas.commands.router", "run a zenoh router (the laptop's hub)", ""),
    "segmenter": (
        "services.segmenter.cli",
        "segment coloured markers from one camera",
        "segmenter",
    ),
    "triangulator": (
        "services.triangulator.cli",
        "triangulate markers across cameras",
        "triangulator",
    ),
    "filter": ("services.filter.cli", "Kalman-filter raw tip positions into poses", "filter"),
    "virtualbox": (
        "services.virtualbox.cli",
        "publish the virtual box's ground truth",
        "segmenter",
    ),
    "simulator": ("services.simulator.cli", "soft-body cholecystectomy simulator", "simulator"),
    "input": (
        "services.simulator.input_cli",
        "keyboard / pedal input for tool, jaw and energy",
        "",
    ),
    "demo": ("apps.demo", "run the whole pipeline on the virtual box", "all"),
    "status": ("portcas.commands.status", "list live services, rates and errors", ""),
    "clock": ("portcas.commands.clock", "measure this host's clock against the router's", ""),
    "layout": ("portcas.commands.layout", "camera-layout condition number (paper Fig. 7)", ""),
    "track": ("apps.track", "track offline from videos or image folders to CSV", "all"),
    "bench": ("benchmarks.cli", "benchmarks that print JSON", "all"),
    "calibrate": ("services.calibration.cli", "intrinsic and extrinsic calibration", "calibration"),
    "deploy": ("deploy.cli", "install systemd units and configs on a device", ""),
    "certs": ("portcas.commands.certs", "create a CA and per-device certificates", "security"),
    "web": ("services.web.cli", "HTTPS camera pages for phones and a live dashboard", "web"),
    "record": ("services.recorder.record_cli", "record every topic of a box to MCAP", "recorder"),
    "replay": (
        "apps.replay",
        "replay an MCAP recording with its timing",
        "recorder",
    ),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="portcas",
        description="PortCAS: camera-tracked laparoscopic trainer (zenoh services + simulator).",
    )
    parser.add_argument("--version", action="version", version=f"portcas {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (stderr)"
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text, _extra) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is not None and name != only:
            continue
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if only == name:
                raise
            p.set_defaults(_missing=str(exc))
            continue
        mod.configure(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    only = chosen if chosen in COMMANDS else None
    try:
        parser = build_parser(only)
    except ModuleNotFoundError as exc:
        extra = COMMANDS[only][2] if only else ""
        hint = f"; install it with: pip install 'portcas[{extra}]'" if extra else ""
        print(f"portcas {only}: missing dependency {exc.name!r}{hint}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    from portcas.session import setup_logging

    setup_logging(-1 if args.quiet else args.verbose)
    mod = importlib.import_module(args._module)
    try:
        return int(mod.run(args) or 0)
    except PortcasError as exc:
        print(f"portcas {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        extra = COMMANDS[args.command][2]
        print(
            f"portcas {args.command}: missing dependency {exc.name!r}; install it with: "
            f"pip install 'portcas[{extra or 'all'}]'",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        return 130
    except SystemExit as exc:
        # SIGTERM is turned into SystemExit(0): a clean stop, like systemd expects.
        return int(exc.code or 0) if isinstance(exc.code, int) else 1
    finally:
        logging.shutdown()


if __name__ == "__main__":
    sys.exit(main())

"""Command-line options that mean the same in every command that takes them.

One definition each, so that the flag, its type and its wording agree across commands:

- ``--box FILE``: the box file (each command says what it uses without one);
- ``--json``: machine-readable output on stdout (logs and progress stay on stderr);
- ``--method``: the triangulation method (``portcas.triangulation``);
- ``--duration S``: stop after S seconds.

The zenoh options are ``portcas.session.add_zenoh_arguments``; the built-in box and the virtual
trajectory are ``portcas.box.add_scenario_arguments`` and ``add_trajectory_arguments``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

TRIANGULATION_METHODS = ("lsq", "paper")


def add_box_argument(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    help: str = "box file (default: the built-in box)",
    *,
    required: bool = False,
) -> None:
    p.add_argument("--box", type=Path, required=required, metavar="FILE", help=help)


def add_json_argument(
    p: argparse.ArgumentParser | argparse._ArgumentGroup, what: str = "the result"
) -> None:
    p.add_argument("--json", action="store_true", help=f"print {what} as JSON on stdout")


def add_method_argument(
    p: argparse.ArgumentParser | argparse._ArgumentGroup, help: str = "triangulation method"
) -> None:
    p.add_argument("--method", choices=TRIANGULATION_METHODS, default="lsq", help=help)


def add_duration_argument(
    p: argparse.ArgumentParser | argparse._ArgumentGroup, help: str, default: float | None = None
) -> None:
    p.add_argument("--duration", type=float, default=default, metavar="S", help=help)

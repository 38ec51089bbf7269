"""Command-line options that mean the same in every command that takes them.

One definition each, so that the flag, its type and its wording agree across commands:

- ``--box FILE``: the box file (each command says what it uses without one);
- ``--json``: machine-readable output on stdout (logs and progress stay on stderr);
- ``--method``: the triangulation method (``portcas.triangulation``);
- ``--duration S``: stop after S seconds;
- ``--supersample N``: the virtual phone renderer's samples per pixel;
- choices whose default is the first choice, repeatable options that collect a list, and options
  that take one number or path whose type and stated default come from the default itself.

The zenoh options are ``portcas.session.add_zenoh_arguments``; the built-in box and the virtual
trajectory are ``portcas.box.add_scenario_arguments`` and ``add_trajectory_arguments``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

TRIANGULATION_METHODS = ("lsq", "paper")
# Unit suffixes of flag names (``--timeout-s``) that serve as the metavar.
_UNITS = ("s", "ms", "ns", "px", "mm", "deg", "hz", "kb", "ppm")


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


def add_choice_argument(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    flag: str,
    choices: Sequence[str],
    help: str,
    default: str | None = None,
) -> None:
    """``flag {a,b,...}``; the default is the first choice unless given (argparse itself does not
    check that a default is one of the choices, so this does)."""
    default = choices[0] if default is None else default
    if default not in choices:
        raise ValueError(f"{flag}: default {default!r} is not one of {tuple(choices)}")
    p.add_argument(flag, choices=choices, default=default, help=help)


def add_list_argument(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    flag: str,
    metavar: str,
    help: str,
    **kwargs: Any,
) -> None:
    """A repeatable ``flag VALUE``: the values in order, ``[]`` when it is not given."""
    p.add_argument(flag, action="append", default=[], metavar=metavar, help=help, **kwargs)


def add_supersample_argument(
    p: argparse.ArgumentParser | argparse._ArgumentGroup, default: int, why: str = ""
) -> None:
    """``--supersample N``: the virtual phone renderer's N x N samples per pixel (1-8)."""
    p.add_argument(
        "--supersample",
        type=int,
        default=default,
        metavar="N",
        help=f"phone renderer: N x N samples per pixel (default {default}{why})",
    )


def add_value_argument(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    flag: str,
    default: float | Path,
    help: str,
    *,
    metavar: str | None = None,
) -> None:
    """``flag VALUE`` parsed as ``default``'s type (int, float or Path); the help ends with
    ``(default ...)`` so the stated default cannot drift from the real one. The metavar is the
    flag's unit (``--steady-s S``, ``--noise-px PX``), else ``N``, ``X`` or ``PATH``."""
    if isinstance(default, bool):
        raise TypeError(f"{flag}: a bool default wants action='store_true'")
    kind = Path if isinstance(default, Path) else type(default)
    if metavar is None:
        unit = flag.rsplit("-", 1)[-1]
        metavar = unit.upper() if unit in _UNITS else {int: "N", float: "X"}.get(kind, "PATH")
    p.add_argument(
        flag, type=kind, default=default, metavar=metavar, help=f"{help} (default {default})"
    )

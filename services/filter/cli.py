"""``portcas filter``: raw tip positions in, Kalman-filtered poses (tip, velocity, shaft) out."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import TYPE_CHECKING

from portcas.options import add_choice_argument
from portcas.session import add_zenoh_arguments

if TYPE_CHECKING:
    from services.filter.node import FilterNodeConfig


@dataclass(frozen=True)
class _Override:
    """A flag that overrides one ``FilterConfig`` field; left out, the field keeps its default."""

    flag: str
    type: type
    metavar: str
    field: str
    help: str
    in_ms: bool = False  # the flag is in milliseconds, the field in seconds


_OVERRIDES = (
    _Override(
        "--accel-var",
        float,
        "MM2_S4",
        "accel_var_mm2_s4",
        "process noise of the moving model, mm^2/s^4 (default 3e5)",
    ),
    _Override(
        "--rest-var",
        float,
        "MM2_S",
        "rest_var_mm2_s",
        "position random walk of the rest model, mm^2/s (default 0.003)",
    ),
    _Override(
        "--gate",
        float,
        "SIGMA",
        "gate_sigma",
        "Mahalanobis gate on the prior (default 3.37 = sqrt(chi2_3(0.99)))",
    ),
    _Override(
        "--max-rejections",
        int,
        "N",
        "max_rejections",
        "re-initialise on the measurement after N gated ones in a row (default 5)",
    ),
    _Override(
        "--predict-timeout-ms",
        float,
        "MS",
        "predict_timeout_s",
        "no measurement this long: status predicting (default 100)",
        in_ms=True,
    ),
    _Override(
        "--lost-timeout-ms",
        float,
        "MS",
        "lost_timeout_s",
        "no measurement this long: status lost, position held (default 500)",
        in_ms=True,
    ),
)


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--box",
        metavar="FILE",
        help="box file, or 'default' for the built-in box (default: ask the "
        "triangulator's config/box, else the built-in box with a warning)",
    )
    add_choice_argument(
        p,
        "--model",
        ("cv", "ca"),
        "moving model: constant velocity (default) or constant acceleration",
    )
    p.add_argument(
        "--no-rest-model",
        action="store_true",
        help="plain single Kalman filter (no rest model; noisier at rest)",
    )
    p.add_argument(
        "--no-noise-estimate",
        action="store_true",
        help="trust the triangulator's covariance alone (default: raise it to the noise "
        "measured from the data)",
    )
    for o in _OVERRIDES:
        p.add_argument(o.flag, type=o.type, metavar=o.metavar, default=None, help=o.help)
    add_choice_argument(
        p,
        "--fusion",
        ("on", "off"),
        "on (default): fuse every camera's markers at their own capture times (EKF on "
        "pixels); off: smooth the triangulator's raw positions",
    )
    p.add_argument(
        "--tick-ms",
        type=float,
        metavar="MS",
        default=1000.0 / 30.0,
        help="period of predicting/lost poses when measurements stop (default 33)",
    )
    p.add_argument(
        "--fetch-timeout-s",
        type=float,
        metavar="S",
        default=3.0,
        help="how long to ask for the box file when --box is not given (default 3)",
    )
    add_zenoh_arguments(p)


def config_from_args(args: argparse.Namespace) -> FilterNodeConfig:
    from services.filter.core import FilterConfig
    from services.filter.node import FilterNodeConfig

    kw: dict[str, object] = {
        "model": args.model,
        "rest_model": not args.no_rest_model,
        "noise_estimate": not args.no_noise_estimate,
    }
    for o in _OVERRIDES:
        value = getattr(args, o.flag[2:].replace("-", "_"))
        if value is not None:
            kw[o.field] = value / 1e3 if o.in_ms else value
    return FilterNodeConfig(
        box=args.box,
        box_id=args.box_id,
        filter=FilterConfig(**kw),  # type: ignore[arg-type]
        tick_period_s=args.tick_ms / 1e3,
        fetch_timeout_s=args.fetch_timeout_s,
        fusion=args.fusion == "on",
    )


def run(args: argparse.Namespace) -> int:
    from portcas.session import install_sigterm, settings_from_args

    install_sigterm()  # before the heavy imports, so an early SIGTERM is a clean stop too
    from services.filter.node import run

    return run(config_from_args(args), settings_from_args(args))

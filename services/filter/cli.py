"""``portcas filter``: raw tip positions in, Kalman-filtered poses (tip, velocity, shaft) out."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from portcas.session import add_zenoh_arguments

if TYPE_CHECKING:
    from services.filter.node import FilterNodeConfig


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--box",
        metavar="FILE",
        help="box file, or 'default' for the built-in box (default: ask the "
        "triangulator's config/box, else the built-in box with a warning)",
    )
    p.add_argument(
        "--model",
        choices=("cv", "ca"),
        default="cv",
        help="moving model: constant velocity (default) or constant acceleration",
    )
    p.add_argument(
        "--accel-var",
        type=float,
        metavar="MM2_S4",
        default=None,
        help="process noise of the moving model, mm^2/s^4 (default 3e5)",
    )
    p.add_argument(
        "--rest-var",
        type=float,
        metavar="MM2_S",
        default=None,
        help="position random walk of the rest model, mm^2/s (default 0.003)",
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
    p.add_argument(
        "--gate",
        type=float,
        metavar="SIGMA",
        default=None,
        help="Mahalanobis gate on the prior (default 3.37 = sqrt(chi2_3(0.99)))",
    )
    p.add_argument(
        "--max-rejections",
        type=int,
        metavar="N",
        default=None,
        help="re-initialise on the measurement after N gated ones in a row (default 5)",
    )
    p.add_argument(
        "--predict-timeout-ms",
        type=float,
        metavar="MS",
        default=None,
        help="no measurement this long: status predicting (default 100)",
    )
    p.add_argument(
        "--lost-timeout-ms",
        type=float,
        metavar="MS",
        default=None,
        help="no measurement this long: status lost, position held (default 500)",
    )
    p.add_argument(
        "--fusion",
        choices=("on", "off"),
        default="on",
        help="on (default): fuse every camera's markers at their own capture times (EKF on "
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
    if args.accel_var is not None:
        kw["accel_var_mm2_s4"] = args.accel_var
    if args.rest_var is not None:
        kw["rest_var_mm2_s"] = args.rest_var
    if args.gate is not None:
        kw["gate_sigma"] = args.gate
    if args.max_rejections is not None:
        kw["max_rejections"] = args.max_rejections
    if args.predict_timeout_ms is not None:
        kw["predict_timeout_s"] = args.predict_timeout_ms / 1e3
    if args.lost_timeout_ms is not None:
        kw["lost_timeout_s"] = args.lost_timeout_ms / 1e3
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

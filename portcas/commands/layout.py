"""``portcas layout``: the camera-layout condition number of the paper's Eq. 9 (Section 3.1, Fig. 7).

Three cameras on a sphere about the target: polar angle ``theta`` from the vertical axis, one
camera on the symmetry plane and two at ``+-phi`` azimuth from it. Prints the condition number at
``--theta``/``--phi``, the optimum of a 0.05-degree grid search (theta 0-90, phi 0-180) polished by
finer local grids, and with ``--map`` writes a Fig. 7-style contour map with the paper's nine
Fig. 6 scenarios A-I marked (theta 80 / 54.8 / 85 degrees for columns A,D,G / B,E,H / C,F,I; phi
150 / 120 / 60 degrees for rows A-C / D-F / G-I, as stated in the captions of Figs. 6 and 7).

Note: with these values the middle column is not lowest in every row: H (54.8, 60) = 1.667 is
above G (80, 60) = 1.429 and I (85, 60) = 1.418, whereas the paper's text says B, E, H are all
lower than the other six. E is the optimum either way.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from portcas.options import add_json_argument

# Fig. 6 caption: a 3 x 3 grid, theta by column, phi by row.
_THETA_DEG = (80.0, 54.8, 85.0)  # columns A,D,G / B,E,H / C,F,I
_PHI_DEG = (150.0, 120.0, 60.0)  # rows A-C / D-F / G-I
SCENARIOS: dict[str, tuple[float, float]] = {
    "ABCDEFGHI"[3 * row + col]: (theta, phi)
    for row, phi in enumerate(_PHI_DEG)
    for col, theta in enumerate(_THETA_DEG)
}


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--theta",
        type=float,
        default=54.7356,
        metavar="DEG",
        help="polar angle of the cameras from the vertical, 0-90 (default 54.7356)",
    )
    p.add_argument(
        "--phi",
        type=float,
        default=120.0,
        metavar="DEG",
        help="azimuth between the middle camera and the other two, 0-180 (default 120)",
    )
    p.add_argument(
        "--step",
        type=float,
        default=0.05,
        metavar="DEG",
        help="grid step of the optimum search (default 0.05)",
    )
    p.add_argument("--map", type=Path, metavar="PNG", help="write a Fig. 7-style contour map")
    add_json_argument(p)


def _check(args: argparse.Namespace) -> None:
    from portcas.errors import ConfigError

    if not (math.isfinite(args.theta) and 0.0 <= args.theta <= 90.0):
        raise ConfigError(f"--theta {args.theta}: expected a polar angle of 0-90 degrees")
    if not (math.isfinite(args.phi) and 0.0 <= args.phi <= 180.0):
        raise ConfigError(f"--phi {args.phi}: expected an azimuth spread of 0-180 degrees")
    if not (0.001 <= args.step <= 5.0):
        raise ConfigError(f"--step {args.step}: expected 0.001-5 degrees")


def write_map(
    path: Path, theta_deg: float, phi_deg: float, optimum: tuple[float, float, float]
) -> None:
    """Contour map of the condition number over theta 0-90, phi 0-180 with scenarios A-I."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from portcas.triangulation import condition_number_grid

    theta = np.linspace(0.0, 90.0, 361)
    phi = np.linspace(0.0, 180.0, 721)
    cond = condition_number_grid(theta[None, :], phi[:, None])
    shown = np.log10(np.clip(cond, 1.0, 100.0))
    fig, ax = plt.subplots(figsize=(7.5, 6.0), dpi=120)
    levels = np.log10([1.0, 1.05, 1.1, 1.2, 1.35, 1.5, 1.75, 2, 2.5, 3, 4, 6, 10, 20, 50, 100])
    filled = ax.contourf(theta, phi, shown, levels=levels, cmap="viridis_r")
    lines = ax.contour(theta, phi, shown, levels=levels, colors="k", linewidths=0.4)
    ax.clabel(lines, fmt=lambda v: f"{10**v:.3g}", fontsize=7)
    bar = fig.colorbar(filled, ax=ax)
    bar.set_ticks(list(levels))
    bar.set_ticklabels([f"{10**v:.3g}" for v in levels])
    bar.set_label("condition number of Eq. 9 (clipped at 100)")
    for name, (th, ph) in SCENARIOS.items():
        ax.plot(th, ph, "o", color="red", ms=5)
        ax.annotate(
            name,
            (th, ph),
            textcoords="offset points",
            xytext=(-10, 5),
            color="red",
            fontweight="bold",
        )
    ax.plot(
        optimum[0],
        optimum[1],
        "*",
        color="white",
        mec="k",
        ms=14,
        label=f"optimum θ={optimum[0]:.2f}°, φ={optimum[1]:.2f}° (cond {optimum[2]:.4f})",
    )
    ax.plot(
        theta_deg,
        phi_deg,
        "x",
        color="orange",
        ms=10,
        mew=2,
        label=f"given θ={theta_deg:g}°, φ={phi_deg:g}°",
    )
    ax.set_xlabel("polar angle θ (deg)")
    ax.set_ylabel("azimuth spread φ (deg)")
    ax.set_xlim(0, 90)
    ax.set_ylim(0, 180)
    ax.set_title(
        "Camera layout condition number (Eq. 9); scenarios A-I of Fig. 6\n"
        "θ: A,D,G = 80°, B,E,H = 54.8°, C,F,I = 85°;  φ: A-C = 150°, D-F = 120°, "
        "G-I = 60°",
        fontsize=9,
    )
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from portcas.triangulation import condition_number, optimal_layout

    _check(args)
    cond = condition_number(args.theta, args.phi)
    opt = optimal_layout(args.step, refine=True)
    if args.map is not None:
        write_map(args.map, args.theta, args.phi, opt)
    if args.json:
        result = {
            "theta_deg": args.theta,
            "phi_deg": args.phi,
            "condition_number": cond if math.isfinite(cond) else None,
            "optimum": {"theta_deg": opt[0], "phi_deg": opt[1], "condition_number": opt[2]},
            "scenarios": {
                k: {"theta_deg": th, "phi_deg": ph, "condition_number": condition_number(th, ph)}
                for k, (th, ph) in SCENARIOS.items()
            },
        }
        if args.map is not None:
            result["map"] = str(args.map)
        print(json.dumps(result, indent=2))
        return 0
    print(f"condition number at theta = {args.theta:g} deg, phi = {args.phi:g} deg: {cond:.4f}")
    print(
        f"optimum ({args.step:g} deg grid + local refinement): theta = {opt[0]:.4f} deg, "
        f"phi = {opt[1]:.4f} deg, condition number {opt[2]:.6f}"
    )
    print("(exact optimum: theta = atan(sqrt 2) = 54.7356 deg, phi = 120 deg, condition number 1)")
    print("paper scenarios (Fig. 6/7):")
    for name, (th, ph) in SCENARIOS.items():
        print(f"  {name}: theta = {th:4g} deg, phi = {ph:3g} deg -> {condition_number(th, ph):.3f}")
    if args.map is not None:
        print(f"map written to {args.map}")
    return 0

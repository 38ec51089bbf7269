"""The grid test (paper Section 3.2, Fig. 9): triangulate known points through a box and compare.

``grid_check`` triangulates observations of known points with a box and returns the accuracy table
(mean +- sd of the 3-D error and of each axis); ``format_tables`` prints several boxes side by side
(before / after calibration); ``plot_fig9`` writes the paper's four panels (xy, yz, xz, 3-D) with
the known points as a red grid and each box's estimates as points.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from portcas.box import Box
from portcas.camera import FloatArray
from services.calibration.extrinsics import PointObservations
from services.calibration.geometry import AccuracyTable, accuracy_table, triangulate_box

__all__ = ["GridCheck", "format_tables", "grid_check", "plot_fig9"]


@dataclass(frozen=True)
class GridCheck:
    estimated_mm: FloatArray  # (N, 3), NaN where not triangulated
    truth_mm: FloatArray  # (N, 3)
    table: AccuracyTable


def grid_check(box: Box, obs: PointObservations, method: str = "lsq") -> GridCheck:
    """Triangulate ``obs`` through ``box`` and compare with the known points."""
    o = obs.for_box(box)
    est = triangulate_box(box, o.uv_px, method=method)
    return GridCheck(est, o.points_mm, accuracy_table(est, o.points_mm))


def format_tables(tables: Mapping[str, AccuracyTable]) -> str:
    """Plain-text accuracy table, one column per labelled box."""
    labels = list(tables)
    rows = {lab: dict(t.rows()) for lab, t in tables.items()}
    names = ["3-D", "x", "y", "z"]
    w0 = 6
    widths = [max(len(lab), *(len(rows[lab][n]) for n in names)) for lab in labels]
    out = [
        "error".ljust(w0)
        + "  "
        + "  ".join(lab.ljust(w) for lab, w in zip(labels, widths, strict=True))
    ]
    for n in names:
        out.append(
            n.ljust(w0)
            + "  "
            + "  ".join(rows[lab][n].ljust(w) for lab, w in zip(labels, widths, strict=True))
        )
    counts = "  ".join(
        f"{t.n_points} pts" + (f" ({t.n_missing} missing)" if t.n_missing else "")
        for t in tables.values()
    )
    out.append("points".ljust(w0) + "  " + counts)
    return "\n".join(out)


_STYLES = (("tab:orange", "x"), ("tab:blue", "o"), ("tab:green", "^"), ("tab:purple", "s"))


def plot_fig9(checks: Mapping[str, GridCheck], path: str | Path, title: str = "") -> Path:
    """Write the Fig. 9-style figure (xy, yz, xz planes and a 3-D view) to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(checks.values()))
    truth = first.truth_mm
    fig = plt.figure(figsize=(11, 9))
    planes = (("x", "y", 0, 1), ("y", "z", 1, 2), ("x", "z", 0, 2))
    for k, (a, b, i, j) in enumerate(planes):
        ax = fig.add_subplot(2, 2, k + 1)
        ax.scatter(truth[:, i], truth[:, j], marker="+", s=80, c="red", label="known points")
        for (label, chk), (colour, mark) in zip(checks.items(), _STYLES, strict=False):
            t = chk.table
            ax.scatter(
                chk.estimated_mm[:, i],
                chk.estimated_mm[:, j],
                s=18,
                c=colour,
                marker=mark,
                label=f"{label}: {t.mean_mm:.2f} ± {t.sd_mm:.2f} mm",
            )
        ax.set_xlabel(f"{a} (mm)")
        ax.set_ylabel(f"{b} (mm)")
        ax.set_title(f"({'ABC'[k]}) {a}{b}-plane")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        if k == 0:
            ax.legend(fontsize=8, loc="best")
    ax3 = fig.add_subplot(2, 2, 4, projection="3d")
    ax3.scatter(truth[:, 0], truth[:, 1], truth[:, 2], marker="+", s=60, c="red")
    for (_label, chk), (colour, mark) in zip(checks.items(), _STYLES, strict=False):
        e = chk.estimated_mm
        ax3.scatter(e[:, 0], e[:, 1], e[:, 2], s=14, c=colour, marker=mark)
    L = 15.0
    for vec, colour in (
        (np.array([L, 0, 0]), "red"),
        (np.array([0, L, 0]), "green"),
        (np.array([0, 0, L]), "blue"),
    ):
        ax3.quiver(0, 0, 0, *vec, color=colour)
    ax3.set_xlabel("x (mm)")
    ax3.set_ylabel("y (mm)")
    ax3.set_zlabel("z (mm)")
    ax3.set_title("(D) 3-D view")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

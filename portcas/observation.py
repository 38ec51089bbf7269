"""What offline fusion takes and gives: marker observations and tip estimates, each at its time.

``Observation``: one camera saw one instrument's marker at ``uv_px`` in the frame stamped
``t_ns`` (mid-exposure of the middle row, every observation in one clock). The marker's own
instant under a rolling shutter is ``portcas.fusion.row_time_ns(t_ns, uv_px[1], height_px,
readout_ms)`` with the camera's ``capture.readout_ms`` from the box.

``Estimate``: the fused tip of one instrument at ``t_ns`` (filtered ``p_mm``; ``raw_p_mm`` the
unfiltered point it came with, if any), the cameras that contributed and their reprojection
residual.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["Estimate", "Observation"]


@dataclass(frozen=True)
class Observation:
    cam: str
    inst: str
    t_ns: int
    uv_px: NDArray[np.float64]
    seq: int = 0


@dataclass(frozen=True)
class Estimate:
    inst: str
    t_ns: int
    p_mm: NDArray[np.float64]
    status: str
    cameras: tuple[str, ...] = ()
    residual_px: float = math.nan
    raw_p_mm: NDArray[np.float64] | None = field(default=None)

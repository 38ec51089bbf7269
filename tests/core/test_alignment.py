"""Clock offsets (and drift) of unsynchronised recordings, found from the moving markers."""

from __future__ import annotations

import numpy as np
import pytest

from portcas.alignment import align_offsets
from portcas.box import Box, override_capture, scenario_box
from portcas.observation import Observation
from tests.fusion.synthetic import reach_path

T0_NS = 1_765_000_000_000_000_000


def _recording(
    box: Box,
    offsets_ms: dict[str, float],
    drift_ppm: dict[str, float],
    duration_s: float,
    still: bool = False,
) -> list[Observation]:
    """Each camera's observations of a reaching tip, stamped in that camera's own clock."""
    rng = np.random.default_rng(7)
    obs = []
    for cam in box.cameras:
        cap = cam.capture
        n = int(duration_s * cam.fps)
        rel_s = cap.phase_ms / 1e3 + np.arange(n) / cam.fps
        p = reach_path(rel_s, seed=2) if not still else np.tile([0.0, 0.0, 30.0], (n, 1))
        uv = cam.project_box(p) + rng.normal(scale=0.2, size=(n, 2))
        off, ppm = offsets_ms.get(cam.id, 0.0), drift_ppm.get(cam.id, 0.0)
        stamps = T0_NS + np.round(rel_s * 1e9 + off * 1e6 + ppm * 1e-6 * rel_s * 1e9)
        for k in range(n):
            obs.append(Observation(cam.id, "left", int(stamps[k]), uv[k], k))
    return obs


@pytest.fixture(scope="module")
def box() -> Box:
    # Global-shutter phones: the synthetic frames are instantaneous.
    return override_capture(scenario_box("realistic"), ["readout_ms=0"])


def test_offsets_and_drift_are_recovered_from_moving_markers(box: Box) -> None:
    """-41 ms / +63 ms offsets drifting -150 / +250 ppm over 20 s: every corrected stamp is
    within 1 ms of the reference clock (the offsets alone would leave up to 2.5 ms)."""
    offsets = {"cam1": -41.0, "cam2": 63.0}
    drifts = {"cam1": -150.0, "cam2": 250.0}
    obs = _recording(box, offsets, drifts, 20.0)
    res = align_offsets(box, obs)
    assert res.reference == "cam0" and all(res.aligned[c] for c in offsets)
    for cam, ppm in drifts.items():
        assert res.drift_ppm[cam] == pytest.approx(ppm, abs=50.0)
    for o in obs:
        if o.cam == "cam0":
            continue
        rel_true = (o.t_ns - T0_NS - offsets[o.cam] * 1e6) / (1 + drifts[o.cam] * 1e-6)
        assert abs(res.correct_ns(o.cam, o.t_ns) - T0_NS - rel_true) < 1e6


def test_given_offsets_are_kept_and_a_still_recording_is_not_aligned(box: Box) -> None:
    """A camera with a known offset is not searched; still markers give no offset, said so."""
    obs = _recording(box, {"cam1": -41.0, "cam2": 63.0}, {}, 4.0)
    res = align_offsets(box, obs, fixed_ns={"cam2": -63_000_000})
    assert res.offsets_ns["cam2"] == -63_000_000 and res.messages["cam2"] == "given"
    assert res.offsets_ns["cam1"] == pytest.approx(41e6, abs=1e6)
    still = align_offsets(box, _recording(box, {"cam1": 20.0}, {}, 3.0, still=True))
    assert not still.aligned["cam1"] and "barely moved" in still.messages["cam1"]
    assert still.offsets_ns["cam1"] == 0

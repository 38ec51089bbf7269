"""Fusion across time against truth on unsynchronised, moving, synthetic observations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from portcas.box import Box, load_box, override_capture
from portcas.fusion import Fusion, FusionConfig, fuse_offline, row_time_ns
from tests.fusion.synthetic import observe

T0_NS = 10**12


@pytest.fixture(scope="module")
def box() -> Box:
    # The default box's phones with a global shutter: the synthetic frames are taken that way.
    return override_capture(load_box(), ["readout_ms=0"])


def _with_readout(box: Box, readout: float) -> Box:
    return override_capture(box, [f"readout_ms={readout}"])


def _errors(est: list, truth) -> np.ndarray:  # type: ignore[type-arg]
    ok = [e for e in est if e.ok and e.t_ns > T0_NS + 0.5e9]  # after the start-up transient
    return np.array([np.linalg.norm(e.p_mm - truth(e.t_ns)[0]) for e in ok])


def test_row_time_of_a_rolling_shutter() -> None:
    assert row_time_ns(1_000_000_000, 0.0, 721, 16.0) == 1_000_000_000 - 8_000_000
    assert row_time_ns(1_000_000_000, 360.0, 721, 16.0) == 1_000_000_000
    assert row_time_ns(1_000_000_000, 720.0, 721, 0.0) == 1_000_000_000


def test_free_running_cameras_moving_tip(box: Box) -> None:
    """30 / 29.97 / 30.03 fps, 11 and 24 ms phases, reaches at ~125 mm/s, 0.2 px noise."""
    obs, truth = observe(box, duration_s=5.0, seed=3)
    est = fuse_offline(box, obs)
    assert len(est) == len(obs)
    assert [e.t_ns for e in est] == sorted(e.t_ns for e in est)
    err = _errors(est, truth)
    assert len(err) > 0.85 * len(obs)
    assert err.mean() < 0.2, err.mean()
    assert np.percentile(err, 95) < 0.4


def test_grouped_triangulation_is_worse_on_the_same_data(box: Box) -> None:
    """The bar the fusion clears: one triangulation per group of frames, at the mean time."""
    from portcas.fusion import intersect_rays

    obs, truth = observe(box, duration_s=3.0, seed=4)
    by_cam = {c.id: [o for o in obs if o.cam == c.id] for c in box.cameras}
    errs = []
    for k in range(min(len(v) for v in by_cam.values())):
        group = [by_cam[c.id][k] for c in box.cameras]
        p, _ = intersect_rays(box.cameras, np.stack([o.uv_px for o in group]))
        t = int(np.mean([o.t_ns for o in group]))
        errs.append(np.linalg.norm(p - truth(t)[0]))
    fused = _errors(fuse_offline(box, obs), truth)
    assert np.mean(errs) > 1.8 * fused.mean()
    assert np.percentile(errs, 95) > 1.8 * np.percentile(fused, 95)


def test_rolling_shutter_rows_are_fused_at_their_own_time(box: Box) -> None:
    rs_box = _with_readout(box, 16.0)
    obs, truth = observe(box, duration_s=5.0, readout_ms=16.0, seed=0)
    err_rs = _errors(fuse_offline(rs_box, obs), truth)
    err_ignored = _errors(fuse_offline(box, obs), truth)
    assert err_rs.mean() < 0.2
    assert np.percentile(err_rs, 95) < 0.4
    assert np.percentile(err_ignored, 99) > 2 * np.percentile(err_rs, 99)


def test_one_camera_alone_still_corrects(box: Box) -> None:
    """For 0.3 s of every second only cam0 sees the marker: it still follows across cam0's ray."""
    obs, truth = observe(box, duration_s=4.0, seed=6)

    def alone(t_ns: int) -> bool:
        return 0.6 < ((t_ns - T0_NS) / 1e9) % 1.0 < 0.9

    kept = [o for o in obs if o.cam == "cam0" or not alone(o.t_ns)]
    est = fuse_offline(box, kept)
    late = [e for e in est if alone(e.t_ns) and e.t_ns > T0_NS + 0.5e9]
    assert late and all(e.event == "update" and e.status == "tracking" for e in late)
    cam0 = box.cameras[0]
    p_true = np.array([truth(e.t_ns)[0] for e in late])
    d = np.array([e.p_mm for e in late]) - p_true
    ray = cam0.rays_box(cam0.project_box(p_true))
    across = np.linalg.norm(d - np.einsum("ni,ni->n", d, ray)[:, None] * ray, axis=1)
    # Across cam0's ray the estimate follows the marker; along it (unobservable) it stays bounded.
    assert np.median(across) < 0.3
    assert np.linalg.norm(d, axis=1).max() < 8.0


def test_late_observations_are_fused_in_time_order(box: Box) -> None:
    obs, _ = observe(box, duration_s=3.0, seed=7)
    obs.sort(key=lambda o: o.t_ns)
    shuffled = list(obs)
    rng = np.random.default_rng(0)
    for i in range(0, len(shuffled) - 3, 3):  # swap neighbours (arrival order != capture order)
        if rng.random() < 0.5:
            shuffled[i], shuffled[i + 1] = shuffled[i + 1], shuffled[i]
    f = Fusion(box)
    live = [f.add(o) for o in shuffled]
    assert f.counters.get("reordered", 0) > 10
    in_order = fuse_offline(box, obs)
    last_live = live[-1] if live[-1].t_ns == in_order[-1].t_ns else live[-2]
    assert np.linalg.norm(last_live.p_mm - in_order[-1].p_mm) < 0.05


def test_camera_50ms_off_is_excluded_and_does_not_corrupt(box: Box) -> None:
    obs, truth = observe(box, duration_s=6.0, clock_offset_ms=(0.0, 0.0, 50.0), seed=8)
    f = Fusion(box)
    est = [f.add(o) for o in sorted(obs, key=lambda o: o.t_ns)]
    assert f.health["cam2"].state == "excluded"
    assert f.health["cam2"].lag_ms == pytest.approx(50.0, abs=8.0)
    assert f.health["cam0"].state == f.health["cam1"].state == "ok"
    err = _errors(est, truth)
    assert err.mean() < 0.25
    assert np.percentile(err, 99) < 1.0


def test_outlier_blobs_are_gated(box: Box) -> None:
    obs, truth = observe(box, duration_s=4.0, seed=9)
    rng = np.random.default_rng(1)
    bad = []
    n_bad = 0
    for o in obs:
        if o.cam == "cam1" and rng.random() < 0.2:
            o = dataclasses.replace(o, uv_px=o.uv_px + rng.uniform(20, 60, size=2))
            n_bad += 1
        bad.append(o)
    f = Fusion(box, FusionConfig())
    est = [f.add(o) for o in sorted(bad, key=lambda o: o.t_ns)]
    assert n_bad >= 10
    assert f.counters["rejected_by_gate"] >= n_bad
    err = _errors(est, truth)
    assert err.mean() < 0.2

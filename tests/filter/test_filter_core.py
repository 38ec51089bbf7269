"""Tip filter core: smoothing, ramp tracking, gating, dropouts, variable dt, R, shaft direction."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from portcas.errors import ConfigError
from services.filter.core import (
    DEFAULT_SHAFT_DIR,
    GATE_CHI2_3_099,
    FilterBank,
    FilterConfig,
    TipFilter,
    shaft_direction,
)

MS = 1_000_000
FRAME_NS = 33_333_333
P0 = np.array([10.0, -20.0, 40.0])
R03 = np.eye(3) * 0.3**2


def _run(f: TipFilter, t_ns: np.ndarray, z: np.ndarray, R: np.ndarray | None = R03) -> np.ndarray:
    return np.array([f.step(int(t), zi, R).p_mm for t, zi in zip(t_ns, z, strict=True)])


def _settled(f: TipFilter, n: int = 90, sigma: float = 0.3, seed: int = 0) -> int:
    """Feed ``n`` noisy frames at rest at P0; return the last time stamp."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * FRAME_NS
    _run(f, t, P0 + rng.normal(scale=sigma, size=(n, 3)), np.eye(3) * sigma**2)
    return int(t[-1])


@pytest.mark.parametrize("sigma", [0.3, 1.0])
def test_constant_position_converges_and_jitter_drops_at_least_3x(sigma: float) -> None:
    """At rest the estimate converges on the true point and its jitter is >= 3x below raw."""
    rng = np.random.default_rng(42)
    n = 300
    t = np.arange(n) * FRAME_NS
    z = P0 + rng.normal(scale=sigma, size=(n, 3))
    p = _run(TipFilter(), t, z, np.eye(3) * sigma**2)
    raw = np.sqrt(np.mean((z[60:] - P0) ** 2))
    filt = np.sqrt(np.mean((p[60:] - P0) ** 2))
    assert raw / filt >= 3.0
    assert np.linalg.norm(p[-30:].mean(axis=0) - P0) < 0.15 * sigma


def test_plain_filter_is_noisier_at_rest_than_the_default() -> None:
    """The rest model is what buys the jitter: without it the same data is >= 1.5x noisier."""
    rng = np.random.default_rng(5)
    t = np.arange(300) * FRAME_NS
    z = P0 + rng.normal(scale=0.3, size=(300, 3))
    plain = _run(TipFilter(FilterConfig(rest_model=False)), t, z)
    imm = _run(TipFilter(), t, z)
    e_plain = np.sqrt(np.mean((plain[60:] - P0) ** 2))
    e_imm = np.sqrt(np.mean((imm[60:] - P0) ** 2))
    assert e_plain > 1.5 * e_imm


@pytest.mark.parametrize(
    "config",
    [FilterConfig(), FilterConfig(model="ca"), FilterConfig(rest_model=False)],
    ids=["cv-imm", "ca-imm", "cv-plain"],
)
def test_constant_velocity_ramp_is_tracked_with_small_bias(config: FilterConfig) -> None:
    """A 100 mm/s ramp: after 1 s the mean error is < 0.15 mm and velocity within 3 mm/s."""
    rng = np.random.default_rng(1)
    n = 120
    t = np.arange(n) * FRAME_NS
    v = np.array([100.0, 0.0, 0.0])
    truth = P0 + (t / 1e9)[:, None] * v
    f = TipFilter(config)
    outs = [
        f.step(int(ti), zi, R03)
        for ti, zi in zip(t, truth + rng.normal(scale=0.3, size=(n, 3)), strict=True)
    ]
    err = np.array([o.p_mm for o in outs[30:]]) - truth[30:]
    vel = np.array([o.v_mm_s for o in outs[30:]])
    assert np.linalg.norm(err.mean(axis=0)) < 0.15
    assert np.linalg.norm(vel.mean(axis=0) - v) < 3.0
    assert all(o.status == "tracking" and o.accepted for o in outs[30:])


def test_outlier_of_20mm_is_rejected_without_moving_the_estimate() -> None:
    """A single 20 mm outlier fails the gate and moves the estimate by < 0.5 mm."""
    f = TipFilter()
    t = _settled(f)
    before = f.step(t + FRAME_NS // 2, None).p_mm
    out = f.step(t + FRAME_NS, P0 + np.array([20.0, 0.0, 0.0]), R03)
    assert not out.accepted
    assert out.event == "rejected"
    assert out.mahalanobis > GATE_CHI2_3_099
    assert out.status == "tracking"
    assert np.linalg.norm(out.p_mm - before) < 0.5
    # the next good measurement is accepted and the estimate stays on the point
    nxt = f.step(t + 2 * FRAME_NS, P0, R03)
    assert nxt.accepted
    assert np.linalg.norm(nxt.p_mm - P0) < 0.5


def test_real_jump_of_60mm_reinitialises_after_k_rejections() -> None:
    """A 60 mm jump that persists is gated max_rejections - 1 times, then re-initialises on it."""
    f = TipFilter(FilterConfig(max_rejections=5))
    t = _settled(f)
    new = P0 + np.array([0.0, 60.0, -5.0])
    events = [f.step(t + k * FRAME_NS, new, R03).event for k in range(1, 6)]
    assert events == ["rejected"] * 4 + ["reinit"]
    np.testing.assert_allclose(f.x[:3], new)
    out = f.step(t + 6 * FRAME_NS, new, R03)
    assert out.accepted and out.event == "update"


def test_real_step_of_20mm_is_accepted_within_k_frames_and_settles() -> None:
    """A 20 mm step is gated at first, accepted by the K-th frame, then settles within 0.5 mm."""
    rng = np.random.default_rng(8)
    f = TipFilter(FilterConfig(max_rejections=5))
    t = _settled(f)
    new = P0 + np.array([0.0, 20.0, -5.0])
    outs = [
        f.step(t + k * FRAME_NS, new + rng.normal(scale=0.3, size=3), R03) for k in range(1, 16)
    ]
    assert not outs[0].accepted and outs[0].event == "rejected"
    assert any(o.accepted for o in outs[:5])
    assert all(o.accepted for o in outs[5:])
    assert all(np.linalg.norm(o.p_mm - new) < 0.5 for o in outs[10:])
    assert np.linalg.norm(outs[-1].v_mm_s) < 20.0


def test_dropout_goes_tracking_predicting_lost_and_back() -> None:
    """No measurement: tracking up to 100 ms, predicting to 500 ms, then lost (held); a new
    measurement re-initialises to tracking."""
    f = TipFilter(FilterConfig(predict_timeout_s=0.1, lost_timeout_s=0.5))
    rng = np.random.default_rng(2)
    v = np.array([0.0, 100.0, 0.0])
    t_last = 0
    for k in range(60):
        t_last = k * FRAME_NS
        f.step(t_last, P0 + v * t_last / 1e9 + rng.normal(scale=0.3, size=3), R03)
    p_last = f.step(t_last, None).p_mm
    status = {
        dt_ms: f.step(t_last + dt_ms * MS, None) for dt_ms in (50, 99, 101, 200, 499, 501, 900)
    }
    assert [status[k].status for k in (50, 99)] == ["tracking", "tracking"]
    assert [status[k].status for k in (101, 200, 499)] == ["predicting"] * 3
    assert [status[k].status for k in (501, 900)] == ["lost", "lost"]
    # predicting extrapolates along the motion, but with a decaying velocity
    moved = [status[k].p_mm[1] - p_last[1] for k in (101, 200, 499)]
    assert 0 < moved[0] < moved[1] < moved[2] < 100.0 * 0.499
    assert np.linalg.norm(status[200].v_mm_s) < np.linalg.norm(status[101].v_mm_s)
    # covariance grows while predicting
    assert (
        np.trace(status[499].cov_mm2) > np.trace(status[101].cov_mm2) > np.trace(status[50].cov_mm2)
    )
    # lost: position held, no velocity
    np.testing.assert_allclose(status[900].p_mm, status[501].p_mm)
    np.testing.assert_allclose(status[900].v_mm_s, 0.0)
    back = f.step(t_last + 1000 * MS, P0 + 30.0, R03)
    assert back.status == "tracking" and back.accepted and back.event == "init"
    np.testing.assert_allclose(back.p_mm, P0 + 30.0)


def test_measurement_during_predicting_recovers_tracking() -> None:
    """A measurement after 200 ms of silence, close to the prediction, is used (no re-init)."""
    f = TipFilter()
    t = _settled(f)
    assert f.step(t + 200 * MS, None).status == "predicting"
    out = f.step(t + 230 * MS, P0 + 0.2, R03)
    assert out.accepted and out.event == "update" and out.status == "tracking"


def test_irregular_timestamps_track_a_ramp() -> None:
    """Frames 10-80 ms apart (variable dt): a 50 mm/s ramp is tracked below the raw error and
    the velocity comes out right (it would not if dt were assumed constant)."""
    rng = np.random.default_rng(3)
    dt_ms = rng.uniform(10.0, 80.0, size=150)
    t = np.cumsum(np.round(dt_ms * MS)).astype(np.int64)
    v = np.array([30.0, -40.0, 0.0])
    truth = P0 + ((t - t[0]) / 1e9)[:, None] * v
    z = truth + rng.normal(scale=0.3, size=truth.shape)
    f = TipFilter()
    outs = [f.step(int(ti), zi, R03) for ti, zi in zip(t, z, strict=True)]
    p = np.array([o.p_mm for o in outs])
    rms = np.sqrt(np.mean(np.sum((p[30:] - truth[30:]) ** 2, axis=1)))
    rms_raw = np.sqrt(np.mean(np.sum((z[30:] - truth[30:]) ** 2, axis=1)))
    assert rms < 0.95 * rms_raw
    vel = np.array([o.v_mm_s for o in outs[30:]]).mean(axis=0)
    assert np.linalg.norm(vel - v) < 3.0
    assert sum(not o.accepted for o in outs) <= 3


def test_stale_and_duplicate_measurements_are_ignored() -> None:
    """A measurement not newer than the last accepted one changes nothing."""
    f = TipFilter()
    t = _settled(f)
    x = f.x
    out = f.step(t, P0 + 5.0, R03)
    assert out.event == "stale" and not out.accepted
    out = f.step(t - FRAME_NS, P0 + 5.0, R03)
    assert out.event == "stale"
    np.testing.assert_array_equal(f.x, x)


def test_large_measurement_covariance_gives_smoother_output() -> None:
    """Same data: declaring R = 2^2 mm^2 gives steadier output than R = 0.1^2 mm^2, per axis too."""
    rng = np.random.default_rng(4)
    n = 240
    t = np.arange(n) * FRAME_NS
    z = P0 + rng.normal(scale=0.5, size=(n, 3))
    small = _run(TipFilter(), t, z, np.eye(3) * 0.1**2)
    large = _run(TipFilter(), t, z, np.eye(3) * 2.0**2)
    aniso = _run(TipFilter(), t, z, np.diag([0.1**2, 0.1**2, 2.0**2]))

    def jitter(p: np.ndarray) -> np.ndarray:
        return np.std(np.diff(p[60:], axis=0), axis=0)

    assert np.all(jitter(large) < 0.5 * jitter(small))
    ja = jitter(aniso)
    assert ja[2] < 0.5 * ja[0] and ja[2] < 0.5 * ja[1]


def test_missing_or_degenerate_covariance_uses_default_and_floor() -> None:
    """R = None uses R_default; a zero R is floored so the filter stays finite."""
    config = FilterConfig(R_default_mm2=0.7**2, R_floor_mm2=0.05**2)
    f = TipFilter(config)
    out = f.step(0, P0, None)
    np.testing.assert_allclose(np.diag(out.cov_mm2), 0.49)
    g = TipFilter(config)
    out = g.step(0, P0, np.zeros((3, 3)))
    np.testing.assert_allclose(np.diag(out.cov_mm2), 0.05**2)
    for k in range(1, 20):
        out = g.step(k * FRAME_NS, P0, np.zeros((3, 3)))
    assert out.accepted and np.all(np.isfinite(out.cov_mm2))
    assert np.all(np.linalg.eigvalsh(out.cov_mm2) > 0)


def test_before_first_measurement_output_is_nan_and_lost() -> None:
    """No data yet: status lost, NaN estimate, nothing accepted."""
    out = TipFilter().step(5, None)
    assert out.status == "lost" and out.event == "none" and not out.accepted
    assert np.all(np.isnan(out.p_mm))


def test_bad_measurement_and_config_raise_config_error() -> None:
    """Non-finite z, a wrong-shape R and bad settings raise ConfigError naming the field."""
    f = TipFilter()
    with pytest.raises(ConfigError, match="z_mm"):
        f.step(0, np.array([1.0, np.nan, 2.0]), None)
    with pytest.raises(ConfigError, match="R_mm2"):
        f.step(0, P0, np.eye(2))
    with pytest.raises(ConfigError, match="model"):
        FilterConfig(model="kalman")
    with pytest.raises(ConfigError, match="accel_var_mm2_s4"):
        FilterConfig(accel_var_mm2_s4=-1.0)
    with pytest.raises(ConfigError, match="predict_timeout_s"):
        FilterConfig(predict_timeout_s=0.6, lost_timeout_s=0.5)
    with pytest.raises(ConfigError, match="max_rejections"):
        FilterConfig(max_rejections=0)


def test_state_layout_is_grouped_by_derivative() -> None:
    """cv: [x y z vx vy vz]; ca adds [ax ay az] (order_by_dim=False)."""
    for model, n in (("cv", 6), ("ca", 9)):
        f = TipFilter(FilterConfig(model=model))
        f.step(0, P0, R03)
        x = f.x
        assert x.shape == (n,)
        np.testing.assert_allclose(x[:3], P0)
        np.testing.assert_allclose(x[3:], 0.0)


def test_shaft_direction_is_a_unit_vector_from_port_to_tip() -> None:
    """Vectorised over (N, 3); correct direction; tip on the port gives the default unit vector."""
    port = np.array([-70.0, -120.0, 160.0])
    tips = np.array(
        [[-70.0, -120.0, 60.0], [30.0, -120.0, 160.0], [-70.0, -120.0, 160.0], [np.nan, 0.0, 0.0]]
    )
    d = shaft_direction(port, tips)
    assert d.shape == (4, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    np.testing.assert_allclose(d[0], [0.0, 0.0, -1.0])
    np.testing.assert_allclose(d[1], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(d[2], DEFAULT_SHAFT_DIR)
    np.testing.assert_allclose(d[3], DEFAULT_SHAFT_DIR)
    rng = np.random.default_rng(6)
    ports, tips = rng.normal(size=(50, 3)) * 100, rng.normal(size=(50, 3)) * 100
    d = shaft_direction(ports, tips)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    np.testing.assert_allclose(
        np.sum(d * (tips - ports), axis=1), np.linalg.norm(tips - ports, axis=1)
    )
    with pytest.raises(ConfigError):
        shaft_direction(port, np.zeros(2))


def test_filter_bank_keeps_one_independent_filter_per_instrument() -> None:
    """Each instrument has its own state and port."""
    bank = FilterBank(
        FilterConfig(), {"left": np.array([-70.0, -120, 160]), "right": np.array([70.0, -120, 160])}
    )
    assert set(bank) == {"left", "right"} and "left" in bank and "middle" not in bank
    a = bank.step("left", 0, np.array([-10.0, 0, 30]), R03)
    b = bank.step("right", 0, np.array([10.0, 0, 30]), R03)
    assert a.p_mm[0] == -10.0 and b.p_mm[0] == 10.0
    assert bank.shaft_dir("left", a.p_mm)[0] > 0 > bank.shaft_dir("right", b.p_mm)[0]
    with pytest.raises(KeyError):
        bank.step("middle", 0, P0, R03)
    assert dataclasses.asdict(bank.config) == dataclasses.asdict(FilterConfig())


def test_understated_covariance_is_raised_to_the_measured_noise() -> None:
    """Told 0.05 mm while the noise is 0.3 mm: the filter measures ~0.3 mm, keeps >= 3x jitter
    reduction and gates out < 3 % of frames; without the estimate it gates out a third."""
    rng = np.random.default_rng(9)
    n = 300
    t = np.arange(n) * FRAME_NS + rng.integers(-2 * MS, 2 * MS, n)
    t[0] = 0
    z = P0 + rng.normal(scale=0.3, size=(n, 3))
    told = np.eye(3) * 0.05**2
    f = TipFilter()
    outs = [f.step(int(ti), zi, told) for ti, zi in zip(t, z, strict=True)]
    sigma = np.sqrt(f.noise_var_mm2)
    np.testing.assert_allclose(sigma, 0.3, rtol=0.3)
    p = np.array([o.p_mm for o in outs])
    assert np.sqrt(np.mean((z[60:] - P0) ** 2)) / np.sqrt(np.mean((p[60:] - P0) ** 2)) >= 3.0
    assert sum(not o.accepted for o in outs) < 0.03 * n
    g = TipFilter(FilterConfig(noise_estimate=False))
    rejected = sum(not g.step(int(ti), zi, told).accepted for ti, zi in zip(t, z, strict=True))
    assert rejected > 0.2 * n
    assert g.noise_var_mm2 is None


def test_noise_estimate_ignores_smooth_motion_and_single_outliers() -> None:
    """A 100 mm/s ramp with 0.2 mm noise and a 20 mm outlier every second still measures ~0.2 mm."""
    rng = np.random.default_rng(10)
    n = 240
    t = np.arange(n) * FRAME_NS
    z = P0 + (t / 1e9)[:, None] * np.array([100.0, 0.0, 0.0]) + rng.normal(scale=0.2, size=(n, 3))
    z[::30, 1] += 20.0
    f = TipFilter()
    _run(f, t, z, np.eye(3) * 0.2**2)
    np.testing.assert_allclose(np.sqrt(f.noise_var_mm2), 0.2, rtol=0.3)

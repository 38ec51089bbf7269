"""Filter node data path fed with bytes: bad input is counted, good input yields Pose."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from portcas import wire
from portcas.box import load_box
from portcas.errors import ConfigError
from portcas.session import Node
from services.filter.cli import config_from_args
from services.filter.core import FilterConfig
from services.filter.node import FilterNode, FilterNodeConfig
from tests.fakes import FakeClock, cli_args, malformed, offline_filter

BOX = load_box()
MS = 1_000_000
FRAME_NS = 33_333_333


def _make(
    config: FilterNodeConfig | None = None,
) -> tuple[FilterNode, list[wire.Pose], Node, FakeClock]:
    clock = FakeClock(5_000 * MS)
    flt, out, node = offline_filter(BOX, config, clock)
    return flt, out, node, clock


def _raw(inst: str, p_mm: np.ndarray, t_ns: int, seq: int = 0, box: str = BOX.id) -> wire.Raw:
    return wire.Raw(
        box=box,
        inst=inst,
        t_ns=t_ns,
        seq=seq,
        p_mm=np.asarray(p_mm, dtype=float),
        cov_mm2=np.eye(3) * 0.09,
        residual_px=0.2,
        cameras=("cam0", "cam1", "cam2"),
        t_obs_pub_ns=t_ns + 3 * MS,
    )


def test_bad_payloads_are_counted_and_a_valid_raw_still_gives_a_pose() -> None:
    """Garbage, NaN, wrong types, unknown instruments and key mismatches are rejected and
    counted; a valid Raw afterwards produces a tracking Pose at the measurement."""
    flt, out, node, _ = _make()
    key = wire.key_raw(BOX.id, "left")
    good = _raw("left", np.array([1.0, 2.0, 30.0]), 10 * FRAME_NS).to_wire()
    nan_msg = dict(good, p_mm=[float("nan"), 2.0, 30.0])
    wrong_vec = dict(good, p_mm=["a", "b", "c"])
    bad_payloads = [
        *malformed(key, good),
        (key, msgpack.packb(nan_msg)),
        (key, msgpack.packb(wrong_vec)),
        (key, msgpack.packb(dict(good, v=99))),
        (wire.key_raw(BOX.id, "middle"), wire.encode(_raw("middle", good["p_mm"], 10))),
        (wire.key_raw(BOX.id, "right"), msgpack.packb(good)),  # inst differs from the key
        (
            wire.key_raw("otherbox", "left"),
            wire.encode(_raw("left", good["p_mm"], 10, box="otherbox")),
        ),
        (wire.key_pose(BOX.id, "left"), msgpack.packb(good)),  # not a raw key
        ("garbage/key", msgpack.packb(good)),
    ]
    for k, payload in bad_payloads:
        flt.on_payload(k, payload)
    assert node.counters["rejected"] == len(bad_payloads)
    assert node.counters["received"] == len(bad_payloads)
    assert out == []
    assert "left" in node.last_error or "key" in node.last_error
    flt.on_payload(key, msgpack.packb(good))
    assert len(out) == 1
    pose = out[0]
    assert pose.inst == "left" and pose.status == "tracking" and pose.box == BOX.id
    np.testing.assert_allclose(pose.p_mm, [1.0, 2.0, 30.0])
    assert pose.t_ns == 10 * FRAME_NS and pose.t_obs_pub_ns == 10 * FRAME_NS + 3 * MS
    port = BOX.instrument("left").port_mm
    expected = (pose.p_mm - port) / np.linalg.norm(pose.p_mm - port)
    np.testing.assert_allclose(pose.shaft_dir, expected)
    # the pose is a valid wire message
    assert wire.decode(wire.encode(pose), wire.Pose).status == "tracking"
    assert node.counters["rejected"] == len(bad_payloads)
    assert node.details["left"] == "tracking" and node.details["right"] == "waiting"


def test_outlier_raw_gives_a_prediction_pose_and_is_counted() -> None:
    """A 20 mm outlier after a steady track yields a pose near the track, counted as rejected
    by the gate (not as a bad message)."""
    flt, out, node, clock = _make()
    key = wire.key_raw(BOX.id, "right")
    p = np.array([5.0, 0.0, 30.0])
    for k in range(30):
        clock.now_ns += FRAME_NS
        flt.on_payload(key, wire.encode(_raw("right", p, k * FRAME_NS, k)))
    clock.now_ns += FRAME_NS
    flt.on_payload(key, wire.encode(_raw("right", p + [20.0, 0, 0], 30 * FRAME_NS, 30)))
    assert node.counters["rejected"] == 0
    assert node.counters["update"] == 29 and node.counters["init"] == 1
    assert node.counters["rejected_by_gate"] == 1
    assert np.linalg.norm(out[-1].p_mm - p) < 0.5
    assert [q.seq for q in out] == list(range(31))


def test_timer_publishes_predicting_then_lost_when_measurements_stop() -> None:
    """With no Raw for > 100 ms tick() publishes predicting poses, after 500 ms lost (once,
    then once a second); a new Raw brings tracking back."""
    flt, out, node, clock = _make()
    key = wire.key_raw(BOX.id, "left")
    for k in range(20):
        clock.now_ns += FRAME_NS
        flt.on_payload(key, wire.encode(_raw("left", [0.0, 10.0 + k, 30.0], k * FRAME_NS, k)))
    n0 = len(out)
    statuses = []
    for _ in range(30):  # 1 s of ticks
        clock.now_ns += FRAME_NS
        before = len(out)
        flt.tick()
        statuses.append(out[-1].status if len(out) > before else None)
    assert statuses[:3] == [None, None, None]  # within 100 ms: no timer poses
    assert set(statuses[3:14]) == {"predicting"}
    assert statuses[15] == "lost" or statuses[14] == "lost"
    assert statuses.count("lost") == 1
    assert all(q.t_obs_pub_ns == 0 for q in out[n0:])
    assert node.details["left"] == "lost"
    clock.now_ns += 1_100 * MS
    before = len(out)
    flt.tick()
    assert len(out) == before + 1 and out[-1].status == "lost"  # the once-a-second reminder
    clock.now_ns += FRAME_NS
    flt.on_payload(key, wire.encode(_raw("left", [0.0, 50.0, 30.0], 60 * FRAME_NS, 60)))
    assert out[-1].status == "tracking"
    np.testing.assert_allclose(out[-1].p_mm, [0.0, 50.0, 30.0])
    assert node.details["left"] == "tracking"


def test_cli_flags_reach_the_config() -> None:
    """Every portcas filter flag ends up in FilterNodeConfig / FilterConfig."""
    args = cli_args(
        "filter",
        "--box",
        "my_box.toml",
        "--box-id",
        "trainer2",
        "--model",
        "ca",
        "--accel-var",
        "1e4",
        "--rest-var",
        "0.01",
        "--gate",
        "4.0",
        "--max-rejections",
        "7",
        "--predict-timeout-ms",
        "150",
        "--lost-timeout-ms",
        "800",
        "--tick-ms",
        "20",
        "--fetch-timeout-s",
        "1.5",
        "--connect",
        "tcp/127.0.0.1:7999",
    )
    c = config_from_args(args)
    assert c.box == "my_box.toml" and c.box_id == "trainer2"
    assert c.tick_period_s == pytest.approx(0.020) and c.fetch_timeout_s == 1.5
    f = c.filter
    assert (f.model, f.accel_var_mm2_s4, f.rest_var_mm2_s, f.gate_sigma, f.max_rejections) == (
        "ca",
        1e4,
        0.01,
        4.0,
        7,
    )
    assert f.predict_timeout_s == pytest.approx(0.15) and f.lost_timeout_s == pytest.approx(0.8)
    assert f.rest_model
    assert not config_from_args(cli_args("filter", "--no-rest-model")).filter.rest_model
    assert f.noise_estimate
    assert not config_from_args(cli_args("filter", "--no-noise-estimate")).filter.noise_estimate
    assert config_from_args(cli_args("filter")).filter == FilterConfig()
    with pytest.raises(ConfigError, match="gate"):
        config_from_args(cli_args("filter", "--gate", "-1"))
    with pytest.raises(ConfigError, match="box-id"):
        config_from_args(cli_args("filter", "--box-id", "bad id!"))


_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True),
    st.text(max_size=8),
    st.binary(max_size=8),
)


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    field_name=st.sampled_from(
        [
            "v",
            "box",
            "inst",
            "t_ns",
            "seq",
            "p_mm",
            "cov_mm2",
            "residual_px",
            "cameras",
            "method",
            "t_obs_pub_ns",
        ]
    ),
    value=st.one_of(_scalars, st.lists(_scalars, max_size=10)),
    junk=st.binary(max_size=64),
)
def test_mutated_or_random_payloads_never_raise(
    field_name: str, value: object, junk: bytes
) -> None:
    """Any mutation of one field, or random bytes, is either a valid Raw or a counted reject."""
    flt, out, node, _ = _make()
    key = wire.key_raw(BOX.id, "left")
    good = _raw("left", np.array([1.0, 2.0, 30.0]), 10 * FRAME_NS).to_wire()
    flt.on_payload(key, msgpack.packb(dict(good, **{field_name: value}), use_bin_type=True))
    flt.on_payload(key, junk)
    assert node.counters["received"] == 2
    assert node.counters["rejected"] + len(out) == 2
    for pose in out:
        assert np.all(np.isfinite(pose.p_mm)) and abs(np.linalg.norm(pose.shaft_dir) - 1) < 1e-9

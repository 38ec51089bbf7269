"""Triangulator node data path fed with bytes: bad input is counted, good input yields Raw."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from portcas import wire
from portcas.box import load_box, loads_box
from portcas.errors import ConfigError
from portcas.session import Node
from services.triangulator.cli import config_from_args
from services.triangulator.node import TriangulatorConfig, TriangulatorNode
from tests.fakes import FakeClock, cli_args, malformed, offline_triangulator

BOX = load_box()
MS = 1_000_000


def _make(method: str = "lsq") -> tuple[TriangulatorNode, list[wire.Raw], Node, FakeClock]:
    clock = FakeClock(1_000 * MS)
    tri, out, node = offline_triangulator(BOX, TriangulatorConfig(method=method), clock)
    return tri, out, node, clock


def _markers(
    cam: str,
    dets: dict[str, np.ndarray],
    t_ns: int,
    seq: int = 0,
    width: int = 1280,
    height: int = 720,
) -> bytes:
    msg = wire.Markers(
        box=BOX.id,
        cam=cam,
        t_ns=t_ns,
        seq=seq,
        width_px=width,
        height_px=height,
        detections=tuple(wire.MarkerDetection(i, uv, 50.0) for i, uv in dets.items()),
        t_pub_ns=t_ns + 2 * MS,
    )
    return wire.encode(msg)


def _truth_uv(p_mm: np.ndarray) -> dict[str, np.ndarray]:
    return {c.id: c.project_box(p_mm[None, :])[0] for c in BOX.cameras}


def test_bad_payloads_are_counted_and_valid_ones_still_triangulate() -> None:
    """Garbage, NaN, wrong types, out-of-image pixels and unknown cameras are rejected; then
    three valid cameras still produce a Raw at the true point."""
    tri, out, node, clock = _make()
    key0 = wire.key_markers(BOX.id, "cam0")
    good = wire.Markers(BOX.id, "cam0", 5, 0, 1280, 720, ()).to_wire()
    nan_msg = dict(good, markers=[{"inst": "left", "uv_px": [float("nan"), 3.0], "area_px": 5.0}])
    outside_msg = dict(good, markers=[{"inst": "left", "uv_px": [1400.0, 3.0], "area_px": 5.0}])
    bad_payloads = [
        *malformed(key0, good),
        (key0, msgpack.packb(nan_msg)),
        (key0, msgpack.packb(outside_msg)),
        # Small image: the pixel is inside the message's 640x480 but the box camera is 1280x720.
        (key0, _markers("cam0", {"left": np.array([100.0, 100.0])}, 7, width=640, height=480)),
        (wire.key_markers(BOX.id, "cam7"), _markers("cam7", {}, 8)),  # unknown camera
        (key0, _markers("cam1", {}, 9)),  # camera on another camera's key
        (wire.key_markers("otherbox", "cam0"), _markers("cam0", {}, 10)),
        ("portcas/box1/track/left/raw", b"\x80"),
    ]
    for key, payload in bad_payloads:
        tri.on_payload(key, payload)
    assert node.counters["rejected"] == len(bad_payloads)
    assert node.counters["received"] == len(bad_payloads)
    assert out == []
    assert node.last_error

    p_true = np.array([10.0, -5.0, 40.0])
    uv = _truth_uv(p_true)
    t0 = 2_000 * MS
    for k, cam in enumerate(BOX.camera_ids):
        clock.now_ns += MS
        tri.on_payload(wire.key_markers(BOX.id, cam), _markers(cam, {"left": uv[cam]}, t0 + k * MS))
    assert len(out) == 1
    raw = out[0]
    assert raw.inst == "left" and raw.box == BOX.id and raw.seq == 0
    assert np.abs(raw.p_mm - p_true).max() < 1e-6
    assert raw.cameras == BOX.camera_ids
    assert raw.t_ns == t0 + MS
    assert raw.t_obs_pub_ns == t0 + 2 * MS + 2 * MS
    assert raw.residual_px < 1e-6
    # The Raw we publish is valid on the wire (the filter will accept it).
    back = wire.decode(wire.encode(raw), wire.Raw)
    np.testing.assert_allclose(back.cov_mm2, raw.cov_mm2)
    assert node.counters["rejected"] == len(bad_payloads)
    assert node.details["cam0"] == "left" and node.details["cam2"] == "left"


def test_unknown_instrument_is_rejected_but_the_rest_of_the_frame_is_used() -> None:
    """A detection of an instrument not in the box is counted; known ones still triangulate."""
    tri, out, node, _ = _make()
    p = np.array([-20.0, 15.0, 20.0])
    uv = _truth_uv(p)
    for k, cam in enumerate(BOX.camera_ids):
        dets = {"left": uv[cam], "scalpel": np.array([5.0, 5.0])}
        tri.on_payload(wire.key_markers(BOX.id, cam), _markers(cam, dets, 3_000 * MS + k))
    assert node.counters["rejected"] == 3
    assert len(out) == 1 and np.abs(out[0].p_mm - p).max() < 1e-6


def test_missing_camera_yields_a_two_camera_raw_after_the_window() -> None:
    """With cam2 silent for one frame, flush() after the window publishes a 2-camera Raw."""
    tri, out, node, clock = _make()
    p = np.array([0.0, 0.0, 30.0])
    uv = _truth_uv(p)
    tri.on_payload(
        wire.key_markers(BOX.id, "cam0"), _markers("cam0", {"right": uv["cam0"]}, 4_000 * MS)
    )
    tri.on_payload(
        wire.key_markers(BOX.id, "cam1"), _markers("cam1", {"right": uv["cam1"]}, 4_001 * MS)
    )
    tri.flush()
    assert out == []
    clock.now_ns += 20 * MS
    tri.flush()
    assert len(out) == 1
    assert out[0].cameras == ("cam0", "cam1")
    assert np.abs(out[0].p_mm - p).max() < 1e-6
    assert node.counters["partial_groups"] == 1


@pytest.mark.parametrize("method", ["lsq", "paper"])
def test_outlier_camera_is_dropped_by_lsq_node_only(method: str) -> None:
    """The node's lsq Raw leaves out a camera 40 px off; the paper method keeps all three."""
    tri, out, _, _ = _make(method)
    p = np.array([5.0, 5.0, 25.0])
    uv = _truth_uv(p)
    uv["cam1"] = uv["cam1"] + [40.0, 0.0]
    for k, cam in enumerate(BOX.camera_ids):
        tri.on_payload(
            wire.key_markers(BOX.id, cam), _markers(cam, {"left": uv[cam]}, 5_000 * MS + k)
        )
    assert len(out) == 1
    if method == "lsq":
        assert out[0].cameras == ("cam0", "cam2")
        assert np.abs(out[0].p_mm - p).max() < 1e-6
    else:
        assert out[0].cameras == BOX.camera_ids
        assert np.linalg.norm(out[0].p_mm - p) > 1.0


def test_box_queryable_payload_parses_back_to_the_box() -> None:
    """The config/box reply is a BoxConfig whose TOML loads to the same cameras."""
    tri, _, _, _ = _make()
    cfg = wire.decode(tri.box_payload, wire.BoxConfig)
    box = loads_box(cfg.toml)
    assert cfg.box == BOX.id and box.camera_ids == BOX.camera_ids
    np.testing.assert_allclose(box.cameras[1].pose.position_mm, BOX.cameras[1].pose.position_mm)


def test_every_cli_flag_reaches_the_config() -> None:
    """portcas triangulator flags map onto TriangulatorConfig; bad values are ConfigErrors."""
    args = cli_args(
        "triangulator",
        "--box",
        "b.toml",
        "--box-id",
        "trainer2",
        "--method",
        "paper",
        "--window-ms",
        "12",
        "--outlier-px",
        "3.5",
        "--sigma-px",
        "0.5",
        "--camera-timeout-s",
        "2",
    )
    cfg = config_from_args(args)
    assert str(cfg.box_path) == "b.toml" and cfg.box_id == "trainer2" and cfg.method == "paper"
    assert cfg.window_ms == 12 and cfg.outlier_px == 3.5 and cfg.sigma_px == 0.5
    assert cfg.camera_timeout_s == 2
    assert cfg.window_ns(BOX) == 12 * MS
    # Half the frame period of the fastest camera (the default phones run at 30.03 fps at most).
    assert TriangulatorConfig().window_ns(BOX) == int(0.5e9 / max(c.fps for c in BOX.cameras))
    with pytest.raises(ConfigError, match="--outlier-px"):
        TriangulatorConfig(outlier_px=-1)
    with pytest.raises(ConfigError, match="--window-ms"):
        TriangulatorConfig(window_ms=0)
    with pytest.raises(ConfigError, match="--box-id"):
        TriangulatorConfig(box_id="bad id!")

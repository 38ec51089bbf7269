"""Every `portcas segmenter` flag reaches the node's settings."""

from __future__ import annotations

from pathlib import Path

import pytest

from apps.cli import build_parser
from portcas.box import load_box
from portcas.errors import ConfigError, SourceError
from services.segmenter.cli import settings_from
from services.segmenter.sources import VirtualOptions, VirtualSource


def test_segmenter_flags_reach_the_settings(tmp_path: Path) -> None:
    """Each flag ends up in SegmenterSettings, SegmenterConfig, VirtualOptions or ZenohSettings."""
    box_file = tmp_path / "box.toml"
    args = build_parser("segmenter").parse_args(
        [
            "segmenter",
            "--camera",
            "cam2",
            "--source",
            "http://127.0.0.1:8080/video",
            "--box",
            str(box_file),
            "--box-id",
            "trainer7",
            "--trajectory",
            "reach:seed=3",
            "--epoch-ns",
            "42",
            "--max-fps",
            "12.5",
            "--json-stats",
            "--centroid",
            "weighted",
            "--no-roi",
            "--min-area-px",
            "30",
            "--max-area-px",
            "9000",
            "--min-circularity",
            "0.7",
            "--noise-dn",
            "4",
            "--blur-px",
            "1.5",
            "--exposure",
            "0.6",
            "--distractor",
            "left:stripe",
            "--supersample",
            "4",
            "--connect",
            "tcp/127.0.0.1:7999",
            "--mode",
            "client",
        ]
    )
    s = settings_from(args)
    assert (s.camera_id, s.source, s.box_path, s.box_id) == (
        "cam2",
        "http://127.0.0.1:8080/video",
        box_file,
        "trainer7",
    )
    assert (s.trajectory, s.epoch_ns, s.max_fps, s.json_stats) == ("reach:seed=3", 42, 12.5, True)
    c = s.segmenter
    assert (c.centroid, c.use_roi, c.min_area_px, c.max_area_px, c.min_circularity) == (
        "weighted",
        False,
        30.0,
        9000.0,
        0.7,
    )
    assert s.virtual == VirtualOptions(4.0, 1.5, 0.6, "left:stripe", supersample=4)
    assert s.zenoh.connect == ("tcp/127.0.0.1:7999",) and s.zenoh.mode == "client"


def test_bad_flag_values_are_config_errors() -> None:
    """Negative --max-fps and inverted area limits are refused with the flag named."""
    p = build_parser("segmenter")
    with pytest.raises(ConfigError, match="max-fps"):
        settings_from(p.parse_args(["segmenter", "--camera", "cam0", "--max-fps", "-1"]))
    with pytest.raises(ConfigError, match="min_area_px"):
        settings_from(
            p.parse_args(
                ["segmenter", "--camera", "cam0", "--min-area-px", "500", "--max-area-px", "100"]
            )
        )


def test_virtual_source_draws_the_requested_distractor() -> None:
    """--distractor right:disc puts a disc of the right marker's hue into the virtual frames."""
    import cv2

    box = load_box()
    opts = VirtualOptions(distractor="right:disc")
    frame, _ = next(iter(VirtualSource(box, "cam0", "static", realtime=False, options=opts)))
    plain, _ = next(iter(VirtualSource(box, "cam0", "static", realtime=False)))
    u, v = round(0.22 * 1280), round(0.7 * 720)  # where parse_distractor places it
    lo, hi = box.instrument("right").marker_hsv_low[0], box.instrument("right").marker_hsv_high[0]
    assert lo <= int(cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)[v, u, 0]) <= hi
    assert not lo <= int(cv2.cvtColor(plain, cv2.COLOR_BGR2HSV)[v, u, 0]) <= hi
    with pytest.raises(SourceError, match="middle"):
        VirtualSource(box, "cam0", options=VirtualOptions(distractor="middle"))

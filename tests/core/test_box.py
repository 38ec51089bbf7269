"""Box file: the default box, round trips, and validation messages that name the field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from portcas.box import dump_box, load_box, loads_box, write_box
from portcas.errors import ConfigError


def test_default_box_matches_the_paper_layout() -> None:
    """Three cameras 180 mm from (0, 0, 30), polar 54.74 deg, mutually orthogonal view rays."""
    box = load_box()
    assert box.camera_ids == ("cam0", "cam1", "cam2")
    centre = np.array([0.0, 0.0, 30.0])
    axes = []
    for cam in box.cameras:
        assert np.linalg.norm(cam.pose.position_mm - centre) == pytest.approx(180.0)
        axis = cam.pose.R_box_from_cam[:, 2]
        axes.append(axis)
        # The optical axis passes through the workspace centre (at the principal point).
        pp = [cam.model.cx_px, cam.model.cy_px]  # type: ignore[attr-defined]
        assert cam.project_box(centre[None])[0] == pytest.approx(pp, abs=1e-6)
    gram = np.array(axes) @ np.array(axes).T
    assert np.abs(gram - np.eye(3)).max() < 1e-4
    assert [i.name for i in box.instruments] == ["left", "right"]
    assert box.instrument("left").port_mm == pytest.approx([-70.0, -120.0, 160.0])


def test_dump_then_load_gives_the_same_box() -> None:
    box = load_box()
    again = loads_box(dump_box(box))
    for a, b in zip(box.cameras, again.cameras, strict=True):
        assert np.allclose(a.pose.R_box_from_cam, b.pose.R_box_from_cam)
        assert np.allclose(a.pose.position_mm, b.pose.position_mm)
        assert a.model == b.model
        assert a.capture == b.capture and a.fps == b.fps


def test_write_box_keeps_a_backup(tmp_path: Path) -> None:
    path = tmp_path / "box.toml"
    write_box(load_box(), path)
    backup = write_box(load_box(), path)
    assert backup is not None and backup.exists()
    assert load_box(path).id == "box1"


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("fov_deg = 70.0", "fov_deg = 0", 1), r"cameras\[0\]\.intrinsics\.fov_deg = 0"),
        (('id = "cam1"', 'id = "cam0"', 1), r"cameras\[1\]\.id = 'cam0'.*once"),
        (("marker_hsv_low = [45, 90, 50]", "marker_hsv_low = [200, 90, 50]", 1), "hue 0-179"),
        (("port_mm = [-70.0, -120.0, 160.0]", "port_mm = [1, 2]", 1), r"instruments\[0\]\.port_mm"),
        (("[workspace]", "[workspace]\nbogus = 1", 1), r"unknown field\(s\) \['bogus'\]"),
    ],
)
def test_invalid_box_names_field_and_fix(edit: tuple[str, str, int], message: str) -> None:
    """Each broken field gives a ConfigError naming the field path."""
    from portcas.box import ideal_box_path

    text = ideal_box_path().read_text().replace(*edit)
    with pytest.raises(ConfigError, match=message):
        loads_box(text, "box.toml")


def test_missing_box_file_says_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--box"):
        load_box(tmp_path / "nope.toml")


def test_broken_toml_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        loads_box("[box\nid=", "box.toml")


def test_ocamcalib_camera_from_file_relative_to_box(tmp_path: Path) -> None:
    """A box may point at a calib_results.txt next to it."""
    import shutil

    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "ocamcalib"
    shutil.copy(fixture / "calib_results_640x480.txt", tmp_path / "cam0.txt")
    from portcas.box import ideal_box_path

    text = (
        ideal_box_path()
        .read_text()
        .replace(
            'model = "pinhole"\nwidth_px = 1280\nheight_px = 720\nfov_deg = 70.0',
            'model = "ocamcalib"\nfile = "cam0.txt"',
            1,
        )
    )
    (tmp_path / "box.toml").write_text(text)
    box = load_box(tmp_path / "box.toml")
    assert box.cameras[0].width_px == 640
    assert loads_box(dump_box(box)).cameras[0].model == box.cameras[0].model


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            ("readout_ms = 10.0", "readout_ms = -3"),
            r"cameras\[0\]\.capture\.readout_ms = -3; expected",
        ),
        (("readout_ms = 10.0", "readout_ms = 40"), r"readout_ms = 40.*one frame period"),
        (("exposure_ms = 8.0", "exposure_ms = 50"), r"capture\.exposure_ms = 50.*frame period"),
        (("jpeg_quality = 85", "jpeg_quality = 101"), r"capture\.jpeg_quality = 101; expected"),
        (("jpeg_quality = 85", "jpeg_quality = 8.5"), r"capture\.jpeg_quality = 8.5; expected"),
        (("flashlight = true", "flashlight = 1"), r"capture\.flashlight = 1; expected true or"),
        (("phase_ms = 0.0", "phase_ms = 0.0\nshutter = 1"), r"capture has unknown field.*shutter"),
        (("clock_drift_ppm = 0.0", 'clock_drift_ppm = "x"'), r"capture\.clock_drift_ppm = 'x'"),
    ],
)
def test_invalid_capture_settings_name_the_field_and_the_range(
    edit: tuple[str, str], message: str
) -> None:
    """A broken [cameras.capture] value is a ConfigError naming the field and what is allowed."""
    from portcas.box import default_box_path

    text = default_box_path().read_text().replace(*edit, 1)
    with pytest.raises(ConfigError, match=message):
        loads_box(text, "box.toml")


def test_default_box_is_free_running_phones_and_ideal_is_a_scenario() -> None:
    """Default: free-running phones with exposure, rolling shutter, JPEG, torch, distortion."""
    from portcas.box import ideal_box_path, scenario_box

    box = load_box()
    assert not box.sync_capture
    assert sorted(c.fps for c in box.cameras) == [29.97, 30.0, 30.03]
    assert len({c.capture.phase_ms for c in box.cameras}) == 3
    # Host clocks off the router's by tens of ms and drifting (the clock exchange corrects them).
    assert sorted(abs(c.capture.clock_offset_ms) for c in box.cameras)[1:] == [41.0, 63.0]
    assert all(abs(c.capture.clock_drift_ppm) < 100 for c in box.cameras)
    for cam in box.cameras:
        cap = cam.capture
        assert cap.exposure_ms == 8.0 and cap.readout_ms == 10.0 and cap.jpeg_quality == 85
        assert cap.flashlight and cap.exposure_drift > 0 and cap.white_balance_drift > 0
        assert any(abs(k) > 0.01 for k in cam.model.dist)  # type: ignore[attr-defined]
    ideal = scenario_box("ideal")
    assert ideal.sync_capture and all(c.capture.ideal for c in ideal.cameras)
    assert load_box(ideal_box_path()).camera_ids == box.camera_ids


def test_capture_overrides_reach_every_camera_or_one() -> None:
    """--capture FIELD=V sets every camera, CAM.FIELD=V one; bad ones name the option."""
    from portcas.box import scenario_box

    box = scenario_box(
        "realistic", capture=["readout_ms=16", "cam1.clock_offset_ms=-41.5", "cam2.fps=29.5"]
    )
    assert [c.capture.readout_ms for c in box.cameras] == [16.0, 16.0, 16.0]
    assert [c.capture.clock_offset_ms for c in box.cameras] == [0.0, -41.5, 63.0]
    assert box.camera("cam2").fps == 29.5
    ideal = scenario_box("ideal", capture=["flashlight=true"])
    assert all(c.capture.flashlight for c in ideal.cameras)
    for bad, msg in (
        ("cam9.readout_ms=1", "no camera 'cam9'"),
        ("shutter_ms=1", "unknown field 'shutter_ms'"),
        ("readout_ms", "expected \\[CAM.\\]FIELD=VALUE"),
        ("readout_ms=fast", "'fast' is not a number"),
        ("cam0.readout_ms=-2", "readout_ms = -2"),
    ):
        with pytest.raises(ConfigError, match=msg):
            scenario_box("realistic", capture=[bad])

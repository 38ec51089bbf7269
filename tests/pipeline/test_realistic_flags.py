"""The realistic-box options reach what they configure: --scenario, --capture, --record and the
offline tracker's clock options."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest

from apps.cli import build_parser
from portcas.box import box_from_args, load_box
from portcas.errors import ConfigError


def _args(*argv: str) -> argparse.Namespace:
    return build_parser(argv[0]).parse_args(list(argv))


def test_virtualbox_scenario_capture_and_record_flags_reach_the_recorder(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """--scenario/--capture choose the box; --record/--duration/--supersample/--trajectory reach
    write_recording."""
    import libs.virtualscene.recording as recording
    from services.virtualbox import cli

    seen: dict[str, Any] = {}

    def fake_write(box: Any, out: Path, traj: str, dur: float, **kw: Any) -> dict[str, Any]:
        seen.update(box=box, out=out, traj=traj, dur=dur, **kw)
        return {"frames": {}}

    monkeypatch.setattr(recording, "write_recording", fake_write)
    args = _args(
        "virtualbox",
        "--scenario",
        "ideal",
        "--capture",
        "readout_ms=3",
        "--capture",
        "cam2.clock_offset_ms=-12.5",
        "--record",
        str(tmp_path / "rec"),
        "--duration",
        "4.5",
        "--supersample",
        "2",
        "--trajectory",
        "circle",
    )
    assert cli.run(args) == 0
    box = seen["box"]
    assert box.sync_capture  # the ideal scenario's box
    assert [c.capture.readout_ms for c in box.cameras] == [3.0, 3.0, 3.0]
    assert box.camera("cam2").capture.clock_offset_ms == -12.5
    assert (seen["out"], seen["traj"], seen["dur"], seen["supersample"]) == (
        tmp_path / "rec",
        "circle",
        4.5,
        2,
    )
    with pytest.raises(ConfigError, match="--duration"):
        cli.run(_args("virtualbox", "--record", str(tmp_path), "--duration", "0"))


def test_default_scenario_is_the_realistic_box() -> None:
    """Without --box or --scenario every command runs the realistic phones."""
    box = box_from_args(_args("virtualbox"))
    assert not box.sync_capture and all(c.capture.readout_ms > 0 for c in box.cameras)
    box = box_from_args(_args("demo", "--capture", "cam0.jpeg_quality=50"))
    assert box.camera("cam0").capture.jpeg_quality == 50
    assert box.camera("cam1").capture.jpeg_quality == 85


def test_demo_writes_the_chosen_box_for_every_service() -> None:
    """portcas demo --scenario/--capture runs every process on one written box file."""
    from apps.demo import demo_box

    box, path = demo_box(_args("demo"))
    assert path is None and not box.sync_capture
    box, path = demo_box(_args("demo", "--scenario", "ideal"))
    assert path is not None and load_box(path).sync_capture
    box, path = demo_box(_args("demo", "--capture", "cam1.readout_ms=16"))
    assert path is not None
    written = load_box(path)
    assert written.camera("cam1").capture.readout_ms == 16.0
    assert written.camera("cam0").capture.readout_ms == 10.0


def test_track_clock_flags_reach_alignment_and_fusion(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """--offset, --align, --align-search-s and --fps reach the tracker (sources in order)."""
    import apps.track as track

    seen: dict[str, Any] = {}

    def fake_segment(box: Any, sources: dict[str, str], fps: float | None) -> Any:
        seen.update(sources=sources, fps=fps)
        return track.Segmented([], {c: 0 for c in sources})

    def fake_track(box: Any, obs: Any, cams: Any, given: Any, align: Any, search: Any) -> Any:
        seen.update(cams=cams, given=given, align=align, search=search)
        return [], {"offsets_s": {}, "shifted": []}

    monkeypatch.setattr(track, "segment_recordings", fake_segment)
    monkeypatch.setattr(track, "track", fake_track)
    args = _args(
        "track",
        "--source",
        "cam2=b",
        "--source",
        "cam0=a",
        "--offset",
        "cam0=-0.0415",
        "--align",
        "none",
        "--align-search-s",
        "2.5",
        "--fps",
        "29.97",
        "--out",
        str(tmp_path / "o.csv"),
    )
    track.run(args)
    assert seen["sources"] == {"cam2": "b", "cam0": "a"} and seen["fps"] == 29.97
    assert seen["cams"] == ("cam2", "cam0")  # the first --source is the reference clock
    assert seen["given"] == {"cam0": -41_500_000}
    assert (seen["align"], seen["search"]) == (False, 2.5)
    for bad, msg in (
        ("cam5=1", "not a --source"),
        ("cam0", "expected CAM=SECONDS"),
        ("cam0=soon", "not a number"),
    ):
        with pytest.raises(ConfigError, match=msg):
            track.parse_offsets([bad], ("cam0", "cam2"))

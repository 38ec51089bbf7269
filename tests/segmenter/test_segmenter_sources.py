"""Frame sources: image folders, video files, the virtual camera and clear errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from portcas.box import load_box
from portcas.errors import SourceError
from services.segmenter.sources import FileSource, FolderSource, VirtualSource, open_source


def _frames(n: int) -> list[np.ndarray]:
    out = []
    for i in range(n):
        f = np.full((48, 64, 3), 40, np.uint8)
        cv2.circle(f, (10 + 8 * i, 24), 5, (0, 200, 0), -1)
        out.append(f)
    return out


def test_image_folder_yields_sorted_frames_with_times_from_index_and_fps(tmp_path: Path) -> None:
    """Images come in name order; t_ns = start + index / fps."""
    frames = _frames(4)
    for i, f in reversed(list(enumerate(frames))):
        cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), f)
    (tmp_path / "notes.txt").write_text("not an image")
    src = open_source(str(tmp_path), fps=25.0, start_ns=1_000)
    assert isinstance(src, FolderSource)
    got = list(src)
    assert [t for _, t in got] == [1_000 + i * 40_000_000 for i in range(4)]
    for (img, _), want in zip(got, frames, strict=True):
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8
        assert np.array_equal(img, want)


def test_video_file_yields_every_frame_with_the_file_fps(tmp_path: Path) -> None:
    """A video written with cv2 plays back all frames, timed by its own fps."""
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert writer.isOpened()
    for f in _frames(5):
        writer.write(f)
    writer.release()
    src = open_source(str(path))
    assert isinstance(src, FileSource)
    with src:
        got = list(src)
    assert len(got) == 5
    assert [t for _, t in got] == [i * 100_000_000 for i in range(5)]
    img = got[2][0]
    assert img.shape == (48, 64, 3)
    assert img[24, 26, 1] > 150  # the green dot of frame 2 at x = 26


def test_missing_source_names_the_source(tmp_path: Path) -> None:
    """A path that does not exist raises SourceError naming it."""
    missing = str(tmp_path / "nope.mp4")
    with pytest.raises(SourceError, match="nope.mp4"):
        open_source(missing)


def test_empty_folder_and_absent_camera_raise_source_error(tmp_path: Path) -> None:
    """An image-less folder and a V4L2 index with no device give SourceError with the source."""
    with pytest.raises(SourceError, match="no images"):
        open_source(str(tmp_path))
    with pytest.raises(SourceError, match="video63"):
        open_source("/dev/video63")


def test_unreadable_video_raises_source_error(tmp_path: Path) -> None:
    """A file that is not a video gives SourceError naming the file."""
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"this is not a video")
    with pytest.raises(SourceError, match="broken.mp4"):
        list(open_source(str(bad)))


def test_virtual_source_renders_the_trajectory_on_the_common_frame_clock() -> None:
    """Ideal scenario: 1280x720 BGR frames with t_ns on multiples of the frame period."""
    from portcas.box import ideal_box_path

    box = load_box(ideal_box_path())
    src = VirtualSource(box, "cam0", "circle", epoch_ns=0, realtime=False)
    it = iter(src)
    (f1, t1), (f2, t2) = next(it), next(it)
    period = round(1e9 / 30.0)
    assert f1.shape == (720, 1280, 3) and f1.dtype == np.uint8
    assert t1 % period == 0 and t2 - t1 == period
    assert not np.array_equal(f1, f2)


def test_virtual_source_for_an_unknown_camera_is_a_source_error() -> None:
    """--camera must name a camera of the box."""
    with pytest.raises(SourceError, match="cam9"):
        open_source("virtual", load_box(), "cam9")


def test_free_running_virtual_source_when_capture_is_not_synchronised() -> None:
    """A phone captures at its own rate and phase and stamps frames in its host's clock."""
    from portcas.box import scenario_box

    box = scenario_box(
        capture=["cam2.clock_offset_ms=63", "cam2.clock_drift_ppm=35", "cam2.phase_ms=24"]
    )
    epoch = 5_000_000_000
    src = VirtualSource(box, "cam2", "static", epoch_ns=epoch, realtime=False)
    assert not src.ideal
    it = iter(src)
    frames = [next(it) for _ in range(3)]
    cam = box.camera("cam2")
    for k, (frame, t_ns) in enumerate(frames):
        t_true = epoch + 24_000_000 + k * 1e9 / 30.03
        drift_ns = 35e-6 * (t_true - epoch)
        assert t_ns == pytest.approx(t_true + 63_000_000 + drift_ns, abs=2)
        assert frame.shape == (cam.height_px, cam.width_px, 3)
    assert frames[1][1] - frames[0][1] != round(1e9 / 30.0)


def test_sensor_delay_is_half_the_exposure_plus_the_readout_still_to_come() -> None:
    """A marker row waits for its exposure to end and the rows below it to be read out."""
    from services.segmenter.sources import release_delay_ns, sensor_delay_ns

    cap = load_box().camera("cam0").capture  # 8 ms exposure, 10 ms readout, 720 rows
    assert (cap.exposure_ms, cap.readout_ms) == (8.0, 10.0)
    assert release_delay_ns(cap) == 9_000_000
    assert sensor_delay_ns(cap, 0.0, 720) == 14_000_000  # top row: the whole readout
    assert sensor_delay_ns(cap, 359.5, 720) == 9_000_000
    assert sensor_delay_ns(cap, 719.0, 720) == 4_000_000  # bottom row: half its exposure


def test_live_phone_releases_each_frame_when_its_last_row_is_read_out() -> None:
    """Real time: never before the sensor could deliver the frame, and no frame twice."""
    import time

    from services.segmenter.sources import release_delay_ns

    box = load_box()
    epoch = time.time_ns()
    src = VirtualSource(box, "cam1", "reach", epoch_ns=epoch, realtime=True)
    cap = box.camera("cam1").capture
    it = iter(src)
    stamps = []
    for _ in range(4):
        _frame, t_host = next(it)
        now_ns = time.time_ns()
        t_true = int(cap.true_time_ns(t_host, epoch))
        assert now_ns >= t_true + release_delay_ns(cap)
        stamps.append(t_true)
    assert np.all(np.diff(stamps) > 0)


def test_live_phone_ahead_renders_at_idle_priority_and_normal_when_its_lead_runs_short() -> None:
    """The phone's rendering stands in for a phone's own hardware: ahead, it yields the host's
    cores; once the host has taken all but IDLE_LEAD of its frames, it is back to normal."""
    import os
    import time

    from services.segmenter import sources

    if not sources.can_raise_priority():
        pytest.skip("this host may not raise a process's priority again (CAP_SYS_NICE)")
    box = load_box()
    src = VirtualSource(box, "cam0", "reach", epoch_ns=time.time_ns(), realtime=True)
    it = iter(src)
    next(it)
    worker = src._worker
    assert worker is not None and worker.idles
    pid = worker.proc.pid
    policies = set()
    for _ in range(12):  # at the phone's pace: it gets ahead
        next(it)
        policies.add(os.sched_getscheduler(pid))
        if os.SCHED_IDLE in policies:
            break
    assert os.SCHED_IDLE in policies
    # The phone fills its slots and waits (the iterator holds one); then the host takes frames
    # without giving slots back: the phone stays idle with 2 left, is raised with 1 left.
    t_end = time.monotonic() + 20.0
    while len(worker._finished) < sources.RENDER_SLOTS - 1 and time.monotonic() < t_end:
        worker.ready()
        time.sleep(0.01)
    assert len(worker._finished) == sources.RENDER_SLOTS - 1
    os.sched_setscheduler(pid, os.SCHED_IDLE, os.sched_param(0))
    worker.next_frame()
    assert os.sched_getscheduler(pid) == os.SCHED_IDLE
    worker.next_frame()
    assert os.sched_getscheduler(pid) == os.SCHED_OTHER
    src.close()

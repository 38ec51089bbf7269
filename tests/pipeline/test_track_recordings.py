"""`portcas track` on unsynchronised phone recordings: timestamps, offsets and auto-alignment."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from libs.virtualscene.trajectory import parse_trajectory
from portcas.box import load_box
from services.segmenter.sources import FileSource, FolderSource, SourceError, read_timestamps

# Host clocks of the recorded phones: cam1 41 ms behind, cam2 63 ms ahead, both drifting.
CLOCKS = {"cam1": (-41.0, -22.0), "cam2": (63.0, 35.0)}
DURATION_S = 2.5


def _portcas(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "apps.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2.5 s of the realistic box's three phones moving, recorded by `portcas virtualbox`."""
    out = tmp_path_factory.mktemp("rec") / "rec"
    clocks = []
    for cam, (off, ppm) in CLOCKS.items():
        clocks += ["--capture", f"{cam}.clock_offset_ms={off}"]
        clocks += ["--capture", f"{cam}.clock_drift_ppm={ppm}"]
    r = _portcas(
        "virtualbox",
        "--record",
        str(out),
        "--duration",
        str(DURATION_S),
        "--trajectory",
        "reach",
        "--supersample",
        "2",
        *clocks,
        "--json",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["frames"]["cam0"] == round(DURATION_S * 30)
    return out


def _track(recording: Path, out: Path, *extra: str) -> dict[str, object]:
    r = _portcas(
        "track",
        "--box",
        str(recording / "box.toml"),
        *(f"--source=cam{k}={recording / f'cam{k}'}" for k in range(3)),
        "--out",
        str(out),
        "--json",
        *extra,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    result: dict[str, object] = json.loads(r.stdout.strip().splitlines()[-1])
    return result


def test_recording_has_jpeg_frames_and_timestamps_in_each_phone_clock(recording: Path) -> None:
    """Each camera folder holds JPEGs and a timestamps.csv stamped in its own host clock."""
    info = json.loads((recording / "recording.json").read_text())
    epoch = info["epoch_ns"]
    box = load_box(recording / "box.toml")
    for cam in box.cameras:
        rows = read_timestamps(recording / cam.id / "timestamps.csv")
        assert (recording / cam.id / rows[0][0]).read_bytes()[:2] == b"\xff\xd8"  # JPEG SOI
        k = np.arange(len(rows))
        rel_true = cam.capture.phase_ms * 1e6 + k * 1e9 / cam.fps  # ns after the epoch
        off, ppm = CLOCKS.get(cam.id, (0.0, 0.0))
        expected = rel_true + off * 1e6 + ppm * 1e-6 * rel_true
        got = np.array([t - epoch for _, t in rows], dtype=np.float64)
        assert np.abs(got - expected).max() < 2.0


def test_auto_alignment_recovers_known_offsets_within_2_ms(recording: Path, tmp_path: Path) -> None:
    """Offsets found from the moving markers are within 2 ms of the phones' true clock offsets;
    every CSV row's t_s is its estimate's time in the reference clock, close to the truth."""
    out = tmp_path / "track.csv"
    summary = _track(recording, out)
    offsets = summary["offsets_s"]
    assert isinstance(offsets, dict)
    assert summary["offset_source"] == {"cam0": "reference", "cam1": "auto", "cam2": "auto"}
    for cam, (off_ms, _ppm) in CLOCKS.items():
        # To bring cam's stamps onto cam0's clock, subtract its offset (drift adds < 0.1 ms).
        assert offsets[cam] == pytest.approx(-off_ms / 1e3, abs=2e-3), (cam, offsets)
    info = json.loads((recording / "recording.json").read_text())
    box = load_box(recording / "box.toml")
    traj = parse_trajectory(info["trajectory"], box)
    rows = list(csv.DictReader(out.open()))
    assert len(rows) > 2 * 60 * DURATION_S  # about one estimate per observation
    t_s = np.array([float(r["t_s"]) for r in rows])
    assert np.all(np.diff(t_s) >= 0)
    errs = []
    for row, t in zip(rows, t_s, strict=True):
        rel = t - info["epoch_ns"] / 1e9
        assert -0.05 < rel < DURATION_S + 0.05
        if rel > 0.5:
            p = np.array([float(row[k]) for k in ("x_mm", "y_mm", "z_mm")])
            errs.append(np.linalg.norm(p - traj.tips_at(rel)[row["instrument"]]))
    assert float(np.mean(errs)) < 0.5


def test_given_offsets_are_used_as_given(recording: Path, tmp_path: Path) -> None:
    """--offset CAM=SECONDS with --align none shifts exactly those cameras."""
    summary = _track(
        recording,
        tmp_path / "t.csv",
        "--align",
        "none",
        "--offset",
        "cam1=0.041",
        "--offset",
        "cam2=-0.063",
    )
    assert summary["offsets_s"] == {"cam0": 0.0, "cam1": 0.041, "cam2": -0.063}
    assert summary["offset_source"] == {"cam0": "reference", "cam1": "given", "cam2": "given"}


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ("frame,time\nf0.png,1\n", r"timestamps.csv:1: the header must be 'file,t_ns'"),
        ("file,t_ns\nf0.png,100\nf1.png,1.5e9\n", r"timestamps.csv:3: t_ns '1.5e9' is not an"),
        ("file,t_ns\nf0.png,100\nf1.png,100\n", r"timestamps.csv:3: t_ns 100 is not after"),
        ("file,t_ns\nf0.png,100\nnope.png,200\n", r"timestamps.csv:3: 'nope.png' does not exist"),
        ("file,t_ns\nf0.png,100,7\n", r"timestamps.csv:2: expected 2 columns"),
        ("file,t_ns\nf0.png,100\nf0.png,200\n", r"timestamps.csv:3: 'f0.png' is listed twice"),
        ("file,t_ns\n", r"timestamps.csv: no frames after the header"),
    ],
)
def test_malformed_timestamps_csv_names_the_file_and_line(
    tmp_path: Path, text: str, where: str
) -> None:
    """Every malformed timestamps.csv is a SourceError naming the file and the line."""
    for name in ("f0.png", "f1.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "timestamps.csv").write_text(text)
    with pytest.raises(SourceError, match=str(tmp_path).replace("\\", "\\\\") + "/" + where):
        FolderSource(tmp_path, require_timestamps=True)


def test_missing_timestamps_csv_is_an_error_from_portcas_track(tmp_path: Path) -> None:
    """Without timestamps.csv (and no --fps) portcas track exits 2 naming the missing file;
    a malformed one names its line."""
    for cam in ("cam0", "cam1"):
        (tmp_path / cam).mkdir()
        cv2.imwrite(str(tmp_path / cam / "a.png"), np.zeros((720, 1280, 3), np.uint8))
    (tmp_path / "cam1" / "timestamps.csv").write_text("file,t_ns\na.png,12x\n")
    base = ["track", "--out", str(tmp_path / "o.csv"), f"--source=cam1={tmp_path / 'cam1'}"]
    r = _portcas(*base, f"--source=cam0={tmp_path / 'cam0'}")
    assert r.returncode == 2
    assert f"{tmp_path / 'cam1' / 'timestamps.csv'}:2: t_ns '12x'" in r.stderr
    (tmp_path / "cam1" / "timestamps.csv").write_text("file,t_ns\na.png,12\n")
    r = _portcas(*base, f"--source=cam0={tmp_path / 'cam0'}")
    assert r.returncode == 2
    assert f"{tmp_path / 'cam0' / 'timestamps.csv'}: missing" in r.stderr


def test_image_folder_frames_carry_their_timestamps(tmp_path: Path) -> None:
    """Frames of a folder with timestamps.csv come in its order at its times (irregular ok)."""
    times = [1_000, 34_000_123, 66_900_000, 140_000_000]
    for i in range(4):
        cv2.imwrite(str(tmp_path / f"{3 - i}.png"), np.full((8, 8, 3), i, np.uint8))
    rows = "".join(f"{3 - i}.png,{t}\n" for i, t in enumerate(times))
    (tmp_path / "timestamps.csv").write_text("file,t_ns\n" + rows)
    got = [(int(f[0, 0, 0]), t) for f, t in FolderSource(tmp_path)]
    assert got == list(enumerate(times))


def test_video_frames_carry_their_own_timestamps(tmp_path: Path) -> None:
    """A video's frames are stamped with the container's presentation times."""
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for i in range(5):
        w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    w.release()
    src = FileSource(path, fps=30.0, start_ns=7)
    stamps = [t for _f, t in src]
    src.close()
    assert stamps == [7 + k * 40_000_000 for k in range(5)]

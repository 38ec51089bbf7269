"""`portcas track` over image folders rendered by the virtual box writes CSV close to truth."""

from __future__ import annotations

import csv
import subprocess
from pathlib import Path

import cv2
import numpy as np

from lab.router import PORTCAS
from libs.virtualscene.render import VirtualCamera
from libs.virtualscene.trajectory import parse_trajectory
from portcas.box import ideal_box_path, load_box


def test_track_image_folders_to_csv(tmp_path: Path) -> None:
    """Ideal synchronised folders (no timestamps.csv, --fps): rows within 0.5 mm of the truth."""
    box = load_box(ideal_box_path())
    traj = parse_trajectory("circle:speed_mm_s=30", box)
    fps = 30.0
    truth = {}
    for cam in box.cameras:
        folder = tmp_path / cam.id
        folder.mkdir()
        vcam = VirtualCamera(cam, box, seed=3)
        for k in range(20):
            tips = traj.tips_at(k / fps)
            truth[k] = tips
            cv2.imwrite(str(folder / f"{k:04d}.png"), vcam.render(tips))
    out = tmp_path / "tracks.csv"
    cmd = [
        *PORTCAS,
        "track",
        "--box",
        str(ideal_box_path()),
        "--out",
        str(out),
        "--no-filter",
        "--fps",
        "30",
        "--align",
        "none",
        *(f"--source={c.id}={tmp_path / c.id}" for c in box.cameras),
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-1000:]
    rows = list(csv.DictReader(out.open()))
    assert len(rows) >= 30
    errs = []
    for row in rows:
        k = round(float(row["t_s"]) * fps)
        p = np.array([float(row["x_mm"]), float(row["y_mm"]), float(row["z_mm"])])
        errs.append(np.linalg.norm(p - truth[k][row["instrument"]]))
        assert len(row["cameras"].split(";")) >= 2
    assert float(np.median(errs)) < 0.5


def test_track_rejects_a_single_camera(tmp_path: Path) -> None:
    r = subprocess.run(
        [*PORTCAS, "track", "--out", str(tmp_path / "x.csv"), "--source", f"cam0={tmp_path}"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "at least 2 cameras" in r.stderr

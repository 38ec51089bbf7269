"""Recordings of the virtual box, laid out as phones would leave them (``portcas track`` input).

``write_recording(box, out_dir, trajectory_spec, duration_s)`` renders every camera offline with
its free-running timing and writes::

    DIR/box.toml               the box the frames were rendered with (capture settings included)
    DIR/<cam>/000000.jpg ...   each phone's frames as it compressed them (PNG if jpeg_quality = 0)
    DIR/<cam>/timestamps.csv   file,t_ns: one row per frame, the capture time (middle row,
                               mid-exposure) in that camera host's clock (offset and drift applied)
    DIR/truth.csv              t_s,inst,x_mm,y_mm,z_mm: the tips every 5 ms in true time since the
                               epoch (a ``file:`` trajectory)
    DIR/recording.json         trajectory, epoch_ns, duration and each camera's true clock offset
                               and drift, to check what ``portcas track`` aligns

``frames(box, cam, trajectory, duration_s)`` yields the same frames in memory.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from libs.virtualscene.realistic import RealisticCamera
from libs.virtualscene.trajectory import Trajectory, parse_trajectory
from portcas.box import Box, write_box
from portcas.camera import Camera

__all__ = ["DEFAULT_EPOCH_NS", "RecordedFrame", "frames", "write_recording"]

# Recordings start at a plausible Unix time, so host stamps stay positive whatever the offsets.
DEFAULT_EPOCH_NS = 1_765_000_000_000_000_000
TRUTH_STEP_S = 0.005


@dataclass(frozen=True)
class RecordedFrame:
    """One frame: its index, true capture time, host stamp and encoded image bytes."""

    k: int
    t_true_ns: int
    t_host_ns: int
    data: bytes
    suffix: str


def frames(
    box: Box,
    cam: Camera,
    trajectory: Trajectory,
    duration_s: float,
    epoch_ns: int = DEFAULT_EPOCH_NS,
    seed: int = 0,
    supersample: int = 3,
) -> Iterator[RecordedFrame]:
    """Frames of ``cam`` captured (true time) within ``[epoch, epoch + duration)``."""
    phone = RealisticCamera(cam, box, seed=seed, supersample=supersample)
    cap = cam.capture
    suffix = ".jpg" if cap.jpeg_quality > 0 else ".png"
    end_ns = epoch_ns + round(duration_s * 1e9)
    k = 0
    while True:
        t_true = int(cap.frame_time_ns(k, cam.fps, epoch_ns))
        if t_true >= end_ns:
            return
        if t_true >= epoch_ns:
            raw = phone.render_raw_at(trajectory.tips_at, (t_true - epoch_ns) / 1e9)
            host = int(cap.host_time_ns(t_true, epoch_ns))
            yield RecordedFrame(k, t_true, host, phone.encode(raw), suffix)
        k += 1


def write_recording(
    box: Box,
    out_dir: Path,
    trajectory_spec: str = "reach",
    duration_s: float = 10.0,
    epoch_ns: int = DEFAULT_EPOCH_NS,
    supersample: int = 3,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Render and write a recording of every camera (see the module docstring); its summary."""
    trajectory = parse_trajectory(trajectory_spec, box)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_box(box, out_dir / "box.toml", backup=False)
    t0 = time.monotonic()
    counts: dict[str, int] = {}
    for c, cam in enumerate(box.cameras):
        folder = out_dir / cam.id
        folder.mkdir(exist_ok=True)
        rows = []
        for n, fr in enumerate(
            frames(box, cam, trajectory, duration_s, epoch_ns, seed=c, supersample=supersample)
        ):
            name = f"{n:06d}{fr.suffix}"
            (folder / name).write_bytes(fr.data)
            rows.append((name, fr.t_host_ns))
            if progress is not None and n % 30 == 0:
                progress(f"{cam.id}: {n} frames ({time.monotonic() - t0:.0f} s)")
        with (folder / "timestamps.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["file", "t_ns"])
            w.writerows(rows)
        counts[cam.id] = len(rows)
    with (out_dir / "truth.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "inst", "x_mm", "y_mm", "z_mm"])
        for t in np.arange(0.0, duration_s, TRUTH_STEP_S):
            for inst, p in trajectory.tips_at(float(t)).items():
                w.writerow([f"{t:.6f}", inst, *(f"{x:.5f}" for x in p)])
    summary: dict[str, Any] = {
        "out": str(out_dir),
        "trajectory": trajectory_spec,
        "epoch_ns": int(epoch_ns),
        "duration_s": float(duration_s),
        "frames": counts,
        "clocks": {
            cam.id: {
                "clock_offset_ms": cam.capture.clock_offset_ms,
                "clock_drift_ppm": cam.capture.clock_drift_ppm,
                "fps": cam.fps,
                "phase_ms": cam.capture.phase_ms,
            }
            for cam in box.cameras
        },
        "seconds": round(time.monotonic() - t0, 1),
    }
    (out_dir / "recording.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def stderr_progress(text: str) -> None:
    print(f"\rrecord: {text}", end="", file=sys.stderr, flush=True)

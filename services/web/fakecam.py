"""Fake camera files for browsers: what the virtual box's cameras see, as Y4M video.

Chromium plays ``--use-file-for-fake-video-capture=FILE.y4m`` as its camera, looping at the file's
frame rate, so a browser test or benchmark gets the virtual box through the real camera API.
Y4M is 4:2:0 (chroma at half resolution), as a phone camera's video is.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from portcas.box import Box


def write_y4m(path: Path, frames_bgr: Sequence[np.ndarray], fps: int) -> Path:
    """Write BGR frames (all the same even size) as a 4:2:0 Y4M file."""
    import cv2

    h, w = frames_bgr[0].shape[:2]
    if w % 2 or h % 2:
        raise ValueError(f"frame size {w}x{h}: Y4M 4:2:0 needs even sides")
    with open(path, "wb") as f:
        f.write(f"YUV4MPEG2 W{w} H{h} F{int(fps)}:1 Ip A1:1 C420jpeg\n".encode())
        for frame in frames_bgr:
            f.write(b"FRAME\n")
            f.write(cv2.cvtColor(frame, cv2.COLOR_BGR2YUV_I420).tobytes())
    return path


def render_camera_video(
    box: Box,
    cam: str,
    trajectory: str,
    path: Path,
    n_frames: int = 6,
    fps: int | None = None,
    t0_s: float = 0.0,
    seed: int = 0,
) -> tuple[Path, dict[str, list[float]]]:
    """Render camera ``cam`` along ``trajectory`` (frame k at ``t0_s + k / fps``) into ``path``.

    Returns the path and the tips at the first frame. A static trajectory with ``n_frames`` equal
    to the renderer's noise bank (6) loops without a seam.
    """
    from libs.virtualscene.render import VirtualCamera
    from libs.virtualscene.trajectory import parse_trajectory

    camera = box.camera(cam)
    rate = int(fps or camera.fps)
    traj = parse_trajectory(trajectory, box)
    vc = VirtualCamera(camera, box, seed=seed)
    frames = [vc.render(traj.tips_at(t0_s + k / rate)) for k in range(n_frames)]
    tips = {k: [float(x) for x in v] for k, v in traj.tips_at(t0_s).items()}
    return write_y4m(path, frames, rate), tips

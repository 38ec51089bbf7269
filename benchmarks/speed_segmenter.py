"""Segmenter speed on virtual-box frames (one thread), plus render time and centroid error.

``run(seconds)`` returns::

    segmenter_fps_720p   full-frame search of every 1280x720 frame (ROI tracking off); goal >= 150
    segmenter_fps_roi    ROI tracking of markers moving on a 100 mm/s circle; goal >= 1000
    render_ms_per_frame  virtual camera render time per 1280x720 frame (3 cameras x 30 fps budget)
    centroid_err_px_mean / _max   centroid error against the projected tip over the frames used
"""

from __future__ import annotations

import json
import time
from typing import Any

import cv2
import numpy as np

from portcas.box import load_box
from services.segmenter.core import Segmenter, SegmenterConfig
from services.virtualbox.render import VirtualCamera
from services.virtualbox.trajectory import parse_trajectory


def _rate(seg: Segmenter, frames: list[np.ndarray], seconds: float) -> float:
    n = 0
    t0 = time.perf_counter()
    while True:
        for f in frames:
            seg.process(f)
        n += len(frames)
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n / dt


def run(seconds: float = 3.0) -> dict[str, Any]:
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        box = load_box()
        cam = box.camera("cam0")
        vc = VirtualCamera(cam, box, seed=7)
        traj = parse_trajectory("circle", box)
        times = [k / cam.fps for k in range(60)]
        tips = [traj.tips_at(t) for t in times]
        t0 = time.perf_counter()
        frames = [vc.render(tp) for tp in tips]
        render_ms = 1e3 * (time.perf_counter() - t0) / len(frames)
        errs = []
        seg = Segmenter.for_instruments(box.instruments, SegmenterConfig(use_roi=False))
        for f, tp in zip(frames, tips, strict=True):
            truth = vc.project_tips(tp)
            for d in seg.process(f):
                errs.append(float(np.hypot(*(d.uv_px - truth[d.inst]))))
        full = _rate(seg, frames, seconds / 2.0)
        roi_seg = Segmenter.for_instruments(box.instruments, SegmenterConfig(use_roi=True))
        roi = _rate(roi_seg, frames, seconds / 2.0)
    finally:
        cv2.setNumThreads(threads)
    return {
        "segmenter_fps_720p": round(full, 1),
        "segmenter_fps_roi": round(roi, 1),
        "roi_hit_fraction": round(
            roi_seg.roi_hits / max(1, roi_seg.roi_hits + roi_seg.full_searches), 3
        ),
        "render_ms_per_frame": round(render_ms, 3),
        "centroid_err_px_mean": round(float(np.mean(errs)), 4) if errs else None,
        "centroid_err_px_max": round(float(np.max(errs)), 4) if errs else None,
        "frame_size": [cam.width_px, cam.height_px],
    }


if __name__ == "__main__":
    print(json.dumps(run()))

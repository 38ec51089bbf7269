"""Segmenter speed on virtual-box frames (one thread), plus render time and centroid error.

``run(seconds)`` returns::

    segmenter_fps_720p   full-frame search of every 1280x720 frame (ROI tracking off); goal >= 150
    segmenter_fps_roi    ROI tracking of markers moving on a 100 mm/s circle; goal >= 1000
    *_mean               the same as an average over the whole run (includes time other
                         processes took from the core)
    render_ms_per_frame  median virtual-camera render time of a 1280x720 frame (_mean: average)
    centroid_err_px_*    centroid error against the projected tip (the circle passes shafts in
                         front of markers in a few frames: that is the maximum)
"""

from __future__ import annotations

import json
import time
from typing import Any

import cv2
import numpy as np

from libs.segmentation.core import Segmenter, SegmenterConfig
from libs.virtualscene.render import VirtualCamera
from libs.virtualscene.trajectory import parse_trajectory
from portcas.box import load_box


def _rates(seg: Segmenter, frames: list[np.ndarray], seconds: float) -> tuple[float, float]:
    """(frames/s of the fastest quarter of passes, mean frames/s) over repeated passes.

    On a shared machine other processes steal the core now and then; the fastest quarter of the
    passes measures what one core does, the mean what this run got.
    """
    passes: list[float] = []
    t_start = time.perf_counter()
    while time.perf_counter() - t_start < seconds or len(passes) < 4:
        t0 = time.perf_counter()
        for f in frames:
            seg.process(f)
        passes.append(time.perf_counter() - t0)
    quarter = float(np.percentile(passes, 25))
    return len(frames) / quarter, len(frames) * len(passes) / float(np.sum(passes))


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
        frames = []
        render_s = []
        for tp in tips:
            t0 = time.perf_counter()
            frames.append(vc.render(tp))
            render_s.append(time.perf_counter() - t0)
        render_ms = 1e3 * float(np.median(render_s))
        render_mean_ms = 1e3 * float(np.mean(render_s))
        errs = []
        seg = Segmenter.for_instruments(box.instruments, SegmenterConfig(use_roi=False), cam.model)
        for f, tp in zip(frames, tips, strict=True):
            truth = vc.project_tips(tp)
            for d in seg.process(f):
                errs.append(float(np.hypot(*(d.uv_px - truth[d.inst]))))
        full, full_mean = _rates(seg, frames[:20], seconds / 2.0)
        roi_seg = Segmenter.for_instruments(
            box.instruments, SegmenterConfig(use_roi=True), cam.model
        )
        roi, roi_mean = _rates(roi_seg, frames, seconds / 2.0)
    finally:
        cv2.setNumThreads(threads)
    return {
        "segmenter_fps_720p": round(full, 1),
        "segmenter_fps_roi": round(roi, 1),
        "segmenter_fps_720p_mean": round(full_mean, 1),
        "segmenter_fps_roi_mean": round(roi_mean, 1),
        "roi_full_searches_per_frame": round(roi_seg.full_searches / max(1, roi_seg.frames), 4),
        "render_ms_per_frame": round(render_ms, 3),
        "render_ms_per_frame_mean": round(render_mean_ms, 3),
        "centroid_err_px_median": round(float(np.median(errs)), 4),
        "centroid_err_px_p95": round(float(np.percentile(errs, 95)), 4),
        "centroid_err_px_max": round(float(np.max(errs)), 4),
        "markers_found_fraction": round(len(errs) / (2 * len(frames)), 4),
        "frame_size": [cam.width_px, cam.height_px],
    }


if __name__ == "__main__":
    print(json.dumps(run()))

"""Speed of each core on one thread: segmenter frames/s, triangulations/s, filter updates/s."""

from __future__ import annotations

from typing import Any


def run(quick: bool = False) -> dict[str, Any]:
    from benchmarks import filter_quality, speed_segmenter, speed_triangulator

    seconds = 1.0 if quick else 3.0
    out: dict[str, Any] = {}
    out.update(speed_segmenter.run(seconds=seconds))
    out.update(speed_triangulator.run(seconds=seconds))
    fq = filter_quality.run()
    out["filter_updates_per_s"] = fq["filter_updates_per_s"]
    out["targets"] = {
        "segmenter_fps_720p": ">= 150",
        "segmenter_fps_roi": ">= 1000",
    }
    return out

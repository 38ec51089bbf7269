"""``portcas track``: track instruments offline from recordings of each camera, to CSV.

Each camera's recording is one ``--source CAM=PATH``: an image folder with a ``timestamps.csv``
(``file,t_ns``: one row per frame, its capture time in that phone's clock) or a video file (its
frames' own timestamps). Phones are not synchronised, so:

1. every frame of every camera is segmented (the segmenter core), giving one observation per
   marker at the frame's time;
2. the cameras' clocks are put on the reference camera's (the first ``--source``): offsets given
   with ``--offset CAM=SECONDS`` are added to that camera's stamps; with ``--align auto``
   (default) every other camera's offset is found from the moving markers themselves
   (``portcas.alignment``: the offset at which its rays meet the reference camera's);
3. the observations are fused across time (``portcas.fusion.fuse_offline``: each at its own
   instant, rolling-shutter row time included);
4. one CSV row per estimate: ``t_s, instrument, x_mm, y_mm, z_mm, cameras, residual_px,
   raw_x_mm, raw_y_mm, raw_z_mm, status``. ``t_s`` is the estimate's own time, ``t_ns / 1e9`` in
   the recordings' (reference camera's) clock; ``cameras`` the camera whose observation it took.
   ``--no-filter`` instead writes raw triangulations at the reference camera's instants (the
   other cameras' rays interpolated to them), with raw_* equal to x/y/z.

The JSON summary (``--json``) reports the offsets used (``offsets_s``, at the middle of the
recording when a drift was found), how each was obtained (``offset_source``: reference / given /
auto / not found), each clock's drift against the reference (``drift_ppm``, fitted on recordings
of 20 s or more, when significant) and the alignment cost. No zenoh.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from portcas.box import Box
from portcas.errors import ConfigError
from portcas.observation import Observation
from portcas.options import (
    add_box_argument,
    add_choice_argument,
    add_json_argument,
    add_list_argument,
    add_method_argument,
)

log = logging.getLogger("portcas.track")

CSV_FIELDS = (
    "t_s",
    "instrument",
    "x_mm",
    "y_mm",
    "z_mm",
    "cameras",
    "residual_px",
    "raw_x_mm",
    "raw_y_mm",
    "raw_z_mm",
    "status",
)


def configure(p: argparse.ArgumentParser) -> None:
    add_box_argument(p)
    p.add_argument(
        "--source",
        action="append",
        required=True,
        metavar="CAM=PATH",
        help="a camera's image folder (with timestamps.csv) or video file; repeat for each "
        "camera (>= 2); the first is the reference clock",
    )
    p.add_argument("--out", type=Path, required=True, help="CSV file to write")
    add_list_argument(
        p,
        "--offset",
        "CAM=SECONDS",
        "add SECONDS to camera CAM's timestamps (repeatable); not searched by --align",
    )
    add_choice_argument(
        p,
        "--align",
        ("auto", "none"),
        "find the other cameras' clock offsets from the moving markers (default auto)",
    )
    p.add_argument(
        "--align-search-s",
        type=float,
        default=1.0,
        metavar="S",
        help="search offsets within +-S seconds (default 1)",
    )
    add_method_argument(p)
    p.add_argument(
        "--fps",
        type=float,
        default=None,
        help="image folders without timestamps.csv: assume evenly spaced frames at this rate",
    )
    p.add_argument(
        "--no-filter",
        action="store_true",
        help="write raw triangulations at the reference camera's instants",
    )
    add_json_argument(p, "a summary")


def parse_sources(items: list[str], camera_ids: tuple[str, ...]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        cam, sep, path = item.partition("=")
        if not sep or not path:
            raise ConfigError(f"--source {item!r}: expected CAM=PATH, e.g. cam0=videos/cam0.mp4")
        if cam not in camera_ids:
            raise ConfigError(
                f"--source {item!r}: camera {cam!r} is not in the box ({', '.join(camera_ids)})"
            )
        if cam in out:
            raise ConfigError(f"--source: camera {cam!r} given twice")
        out[cam] = path
    if len(out) < 2:
        raise ConfigError("portcas track needs at least 2 cameras (--source CAM=PATH, repeated)")
    return out


def parse_offsets(items: Sequence[str], camera_ids: Sequence[str]) -> dict[str, int]:
    """``CAM=SECONDS`` items -> ``{cam: offset_ns}``."""
    out: dict[str, int] = {}
    for item in items:
        cam, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--offset {item!r}: expected CAM=SECONDS, e.g. cam1=-0.041")
        if cam not in camera_ids:
            raise ConfigError(
                f"--offset {item!r}: camera {cam!r} is not a --source ({', '.join(camera_ids)})"
            )
        try:
            sec = float(value)
        except ValueError:
            raise ConfigError(f"--offset {item!r}: {value!r} is not a number of seconds") from None
        if not np.isfinite(sec) or abs(sec) > 1e6:
            raise ConfigError(f"--offset {item!r}: expected a finite number of seconds")
        if cam in out:
            raise ConfigError(f"--offset: camera {cam!r} given twice")
        out[cam] = round(sec * 1e9)
    return out


@dataclass
class Segmented:
    """Every camera's observations (own stamps) and frame counts."""

    observations: list[Observation]
    frames: dict[str, int]


def segment_recordings(
    box: Box, sources: dict[str, str], fps: float | None, progress: bool = True
) -> Segmented:
    """Segment every frame of every camera's recording into observations (own clocks)."""
    from libs.segmentation.core import Segmenter
    from services.segmenter.sources import FolderSource, FrameSource, open_source

    obs: list[Observation] = []
    frames: dict[str, int] = {}
    t0 = time.monotonic()
    last = t0
    for cam_id, path in sources.items():
        cam = box.camera(cam_id)
        p = Path(path)
        src: FrameSource
        if p.is_dir():
            src = FolderSource(p, fps or 30.0, require_timestamps=fps is None)
        else:
            src = open_source(path, box, cam_id, fps=fps or 30.0)
        seg = Segmenter.for_instruments(box.instruments, None, cam.model)
        n = 0
        with src:
            for frame, t_ns in src:
                if (frame.shape[1], frame.shape[0]) != (cam.width_px, cam.height_px):
                    raise ConfigError(
                        f"{path}: frames are {frame.shape[1]}x{frame.shape[0]} but the box says "
                        f"{cam_id} is {cam.width_px}x{cam.height_px}"
                    )
                for det in seg.process(frame):
                    obs.append(Observation(cam_id, det.inst, int(t_ns), det.uv_px.copy(), n))
                n += 1
                if progress and time.monotonic() - last > 1.0:
                    last = time.monotonic()
                    print(f"\rtrack: segmenting {cam_id}: {n} frames", end="", file=sys.stderr)
        frames[cam_id] = n
    if progress:
        print(
            f"\rtrack: segmented {sum(frames.values())} frames "
            f"({time.monotonic() - t0:.1f} s)        ",
            file=sys.stderr,
        )
    return Segmented(obs, frames)


def shift(
    observations: Sequence[Observation], correct: Callable[[str, int], int]
) -> list[Observation]:
    """Observations with each stamp put on the reference clock by ``correct(cam, t_ns)``."""
    return [
        Observation(o.cam, o.inst, correct(o.cam, o.t_ns), o.uv_px, o.seq) for o in observations
    ]


def raw_points(
    box: Box, observations: Sequence[Observation], reference: str, method: str = "lsq"
) -> list[tuple[str, int, np.ndarray, tuple[str, ...], float]]:
    """Triangulations at the reference camera's instants, others' pixels interpolated to them."""
    from portcas.triangulation import triangulate

    by: dict[tuple[str, str], list[Observation]] = {}
    for o in observations:
        by.setdefault((o.cam, o.inst), []).append(o)
    cams = list(box.cameras)
    out = []
    for inst in box.instrument_names:
        ref = sorted(by.get((reference, inst), []), key=lambda o: o.t_ns)
        if not ref:
            continue
        t = np.asarray([o.t_ns for o in ref], dtype=np.int64)
        uv = np.full((len(cams), len(ref), 2), np.nan)
        for c, cam in enumerate(cams):
            track = sorted(by.get((cam.id, inst), []), key=lambda o: o.t_ns)
            if len(track) < 2 and cam.id != reference:
                continue
            if cam.id == reference:
                uv[c] = np.asarray([o.uv_px for o in ref])
                continue
            tt = np.asarray([o.t_ns for o in track], dtype=np.int64)
            pp = np.asarray([o.uv_px for o in track])
            i = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, len(tt) - 2)
            gap = tt[i + 1] - tt[i]
            ok = (t >= tt[i]) & (t <= tt[i + 1]) & (gap <= 1.5e9 / cam.fps)
            w = ((t - tt[i]) / np.maximum(gap, 1))[:, None]
            interp = pp[i] * (1 - w) + pp[i + 1] * w
            uv[c, ok] = interp[ok]
        tri = triangulate(cams, uv, method=method)
        for k in range(len(ref)):
            if tri.ok[k]:
                used = tuple(cams[c].id for c in range(len(cams)) if tri.used[c, k])
                out.append((inst, int(t[k]), tri.p_mm[k], used, float(tri.residual_px[k])))
    out.sort(key=lambda r: r[1])
    return out


def track(
    box: Box,
    observations: Sequence[Observation],
    camera_ids: Sequence[str],
    given_ns: dict[str, int] | None = None,
    align: bool = True,
    search_s: float = 1.0,
) -> tuple[list[Any], dict[str, Any]]:
    """Align (unless ``align`` is False) and fuse; ``(fused estimates, alignment summary)``.

    Observations carry each camera's own stamps; the first of ``camera_ids`` is the reference.
    """
    from portcas.alignment import align_offsets
    from portcas.fusion import fuse_offline

    given = dict(given_ns or {})
    reference = camera_ids[0]
    sources = {c: "given" for c in given}
    drift_ppm: dict[str, float] = {}
    if align:
        res = align_offsets(
            box, observations, reference=reference, fixed_ns=given, search_s=search_s
        )
        offsets = {c: int(res.offsets_ns.get(c, given.get(c, 0))) for c in camera_ids}
        drift_ppm = dict(res.drift_ppm)
        for c in camera_ids:
            if c == reference:
                sources.setdefault(c, "reference")
            elif c not in given:
                sources[c] = "auto" if res.aligned.get(c) else "not found"
                if not res.aligned.get(c):
                    log.warning("could not align %s: %s", c, res.messages.get(c, "?"))
        extra = {"cost_mm": res.cost_mm, "contrast_mm": res.contrast_mm, "pairs": res.pairs}

        def correct(cam: str, t_ns: int) -> int:
            return res.correct_ns(cam, t_ns) if cam in res.offsets_ns else t_ns
    else:
        offsets = {c: given.get(c, 0) for c in camera_ids}
        for c in camera_ids:
            sources.setdefault(c, "reference" if c == reference else "none")
        extra = {}

        def correct(cam: str, t_ns: int) -> int:
            return t_ns + offsets.get(cam, 0)

    shifted = shift(observations, correct)
    fused = fuse_offline(box, shifted)
    summary = {
        "reference": reference,
        "offsets_s": {c: round(offsets[c] / 1e9, 6) for c in camera_ids},
        "offset_source": sources,
        "drift_ppm": {c: drift_ppm.get(c, 0.0) for c in camera_ids},
        "align": extra,
        "shifted": shifted,
    }
    return fused, summary


def run(args: argparse.Namespace) -> int:
    from portcas.box import load_box

    box = load_box(args.box)
    sources = parse_sources(args.source, box.camera_ids)
    cam_ids = tuple(sources)
    given = parse_offsets(args.offset, cam_ids)
    if not args.align_search_s > 0:
        raise ConfigError(f"--align-search-s {args.align_search_s}; expected > 0 seconds")
    t0 = time.monotonic()
    seg = segment_recordings(box, sources, args.fps)
    sub = box.with_cameras([box.camera(c) for c in cam_ids])
    fused, summary = track(
        sub, seg.observations, cam_ids, given, args.align == "auto", args.align_search_s
    )
    shifted = summary.pop("shifted")
    n_rows = 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CSV_FIELDS)
        if args.no_filter:
            for inst, t_ns, p, used, res in raw_points(sub, shifted, cam_ids[0], args.method):
                xyz = [f"{x:.4f}" for x in p]
                writer.writerow(
                    [f"{t_ns / 1e9:.6f}", inst, *xyz, ";".join(used), f"{res:.4f}", *xyz, "raw"]
                )
                n_rows += 1
        else:
            for f in fused:
                if not f.ok:
                    continue
                writer.writerow(
                    [
                        f"{f.t_ns / 1e9:.6f}",
                        f.inst,
                        *(f"{x:.4f}" for x in f.p_mm),
                        f.cam,
                        f"{f.residual_px:.4f}" if np.isfinite(f.residual_px) else "",
                        "",
                        "",
                        "",
                        f.status,
                    ]
                )
                n_rows += 1
    print(f"track: {n_rows} rows -> {args.out}", file=sys.stderr)
    out: dict[str, Any] = {
        "frames": seg.frames,
        "observations": len(seg.observations),
        "rows": n_rows,
        "out": str(args.out),
        "cameras": list(cam_ids),
        **summary,
        "seconds": round(time.monotonic() - t0, 2),
    }
    if args.json:
        print(json.dumps(out))
    return 0 if n_rows else 1

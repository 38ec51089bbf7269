"""``portcas track``: the tracking cores offline, over recorded videos or image folders, to CSV.

Each camera's frames come from one ``--source CAM=PATH`` (a video file or an image folder, frame
``k`` of every camera taken as the same instant). Per frame set: segment every camera, triangulate
each instrument, filter, and write one CSV row per instrument:
``t_s, instrument, x_mm, y_mm, z_mm, cameras, residual_px, raw_x_mm, raw_y_mm, raw_z_mm, status``
(x/y/z are filtered; raw_* are the triangulator's). No zenoh: the same cores, no network.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from portcas.errors import ConfigError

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
    p.add_argument("--box", type=Path, default=None, help="box file (default: the built-in box)")
    p.add_argument(
        "--source",
        action="append",
        required=True,
        metavar="CAM=PATH",
        help="a camera's video file or image folder (repeat for each camera, >= 2)",
    )
    p.add_argument("--out", type=Path, required=True, help="CSV file to write")
    p.add_argument("--method", choices=("lsq", "paper"), default="lsq", help="triangulation method")
    p.add_argument(
        "--fps", type=float, default=30.0, help="frame rate of image folders (default 30)"
    )
    p.add_argument("--no-filter", action="store_true", help="write raw triangulations only")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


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


def run(args: argparse.Namespace) -> int:
    from libs.segmentation.core import Segmenter
    from portcas.box import load_box
    from portcas.triangulation import triangulate
    from services.filter.core import FilterBank, FilterConfig
    from services.segmenter.sources import open_source

    box = load_box(args.box)
    sources = parse_sources(args.source, box.camera_ids)
    cams = [box.camera(c) for c in sources]
    insts = box.instrument_names
    opened = [open_source(sources[c.id], box, c.id, fps=args.fps) for c in cams]
    iters = [iter(s) for s in opened]
    segs = [Segmenter.for_instruments(box.instruments, None, c.model) for c in cams]
    bank = FilterBank(FilterConfig(), {i.name: i.port_mm for i in box.instruments})
    n_frames = 0
    n_rows = 0
    t0 = time.monotonic()
    last_progress = t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with args.out.open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(CSV_FIELDS)
            while True:
                frames = []
                for it in iters:
                    frames.append(next(it, None))
                if any(f is None for f in frames):
                    break
                uv = np.full((len(cams), len(insts), 2), np.nan)
                t_ns = int(np.mean([f[1] for f in frames if f is not None]))
                for c, (frame, _t) in enumerate(f for f in frames if f is not None):
                    if (frame.shape[1], frame.shape[0]) != (cams[c].width_px, cams[c].height_px):
                        raise ConfigError(
                            f"{sources[cams[c].id]}: frames are {frame.shape[1]}x{frame.shape[0]} but "
                            f"the box says {cams[c].id} is {cams[c].width_px}x{cams[c].height_px}"
                        )
                    for det in segs[c].process(frame):
                        uv[c, insts.index(det.inst)] = det.uv_px
                tri = triangulate(cams, uv, method=args.method)
                for k, inst in enumerate(insts):
                    ok = bool(tri.ok[k])
                    raw = tri.p_mm[k]
                    if args.no_filter:
                        if not ok:
                            continue
                        p, status = raw, "raw"
                    else:
                        out = bank.step(
                            inst, t_ns, raw if ok else None, tri.cov_mm2[k] if ok else None
                        )
                        if not np.all(np.isfinite(out.p_mm)):
                            continue
                        p, status = out.p_mm, out.status
                    used = ";".join(cams[c].id for c in range(len(cams)) if tri.used[c, k])
                    writer.writerow(
                        [
                            f"{t_ns / 1e9:.6f}",
                            inst,
                            *(f"{x:.4f}" for x in p),
                            used,
                            f"{tri.residual_px[k]:.4f}" if ok else "",
                            *((f"{x:.4f}" for x in raw) if ok else ("", "", "")),
                            status,
                        ]
                    )
                    n_rows += 1
                n_frames += 1
                if time.monotonic() - last_progress > 1.0:
                    last_progress = time.monotonic()
                    print(
                        f"\rtrack: {n_frames} frame sets, {n_rows} rows",
                        end="",
                        file=sys.stderr,
                        flush=True,
                    )
    finally:
        for s in opened:
            s.close()
    print(f"\rtrack: {n_frames} frame sets, {n_rows} rows -> {args.out}", file=sys.stderr)
    summary: dict[str, Any] = {
        "frames": n_frames,
        "rows": n_rows,
        "out": str(args.out),
        "cameras": list(sources),
        "seconds": round(time.monotonic() - t0, 2),
    }
    if args.json:
        print(json.dumps(summary))
    return 0 if n_frames else 1

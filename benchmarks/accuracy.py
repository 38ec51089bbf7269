"""Accuracy of the tracking on the virtual box: the realistic headline, then the ideal grid.

Headline (``realistic_mean_mm``, ``realistic_p95_mm``): what a user with three phones gets. The
default box's free-running phones (30.00 / 29.97 / 30.03 fps, own phases, host clocks off by
tens of ms and drifting, 8 ms exposure with motion blur, 10 ms rolling shutter, JPEG, torches,
lens distortion) record ``reach`` moves (tips up to 150 mm/s) as image folders with
``timestamps.csv``; ``portcas track``'s path then segments them (the real segmenter), aligns the
clocks from the markers, fuses across time (the real fusion), and every filtered estimate is
compared with the truth at its own time. ``realistic_rolling16_*``: the same with a 16 ms
readout. ``ideal``: the static grid below, with synchronised, instantaneous, distortion-free
cameras (an easy case, never the headline).

Ideal grid, the paper's Fig. 9 experiment: a 5 x 5 grid at 15 mm pitch on the ground board; the left instrument's marker is placed on each
point, every camera renders a frame (noise, blur, shafts), the segmenter finds the marker and the
triangulator estimates it, with both methods. Scenarios: nominal geometry; each camera hidden in
turn; mounting errors the software does not know (1 deg rotation and 2 mm displacement per
camera); and a distractor blob of the marker colour in one camera. Plots like Fig. 9 (xy, yz, xz,
3-D) are written as PNG.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

from portcas.box import Box
from portcas.camera import FloatArray

log = logging.getLogger("portcas.bench.accuracy")

GRID_PITCH_MM = 15.0
GRID_N = 5


def grid_points_mm(z_mm: float = 0.0) -> FloatArray:
    """(25, 3) the paper's 5 x 5 grid, 15 mm pitch, centred on the box origin."""
    half = (GRID_N - 1) / 2 * GRID_PITCH_MM
    xs = np.linspace(-half, half, GRID_N)
    gx, gy = np.meshgrid(xs, xs)
    return np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z_mm)], axis=1)


def observe(
    truth_box: Box,
    points_mm: FloatArray,
    inst: str = "left",
    seed: int = 0,
    distractor_cam: str | None = None,
) -> FloatArray:
    """(C, N, 2) segmented centroids of ``inst`` at each point, rendered through ``truth_box``."""
    from libs.segmentation.core import Segmenter, SegmenterConfig
    from libs.virtualscene.render import VirtualCamera, parse_distractor

    uv = np.full((len(truth_box.cameras), len(points_mm), 2), np.nan)
    others = [i.name for i in truth_box.instruments if i.name != inst]
    park = {name: truth_box.workspace.max_mm * [0.8, -0.8, 0.9] for name in others}
    for c, cam in enumerate(truth_box.cameras):
        dis = parse_distractor(inst, truth_box, cam) if cam.id == distractor_cam else None
        vcam = VirtualCamera(cam, truth_box, seed=seed + c, distractor=dis)
        seg = Segmenter.for_instruments(
            truth_box.instruments, SegmenterConfig(use_roi=False), cam.model
        )
        for n, p in enumerate(points_mm):
            frame = vcam.render({inst: p, **park})
            for det in seg.process(frame):
                if det.inst == inst:
                    uv[c, n] = det.uv_px
    return uv


def error_stats(est_mm: FloatArray, truth_mm: FloatArray) -> dict[str, Any]:
    ok = np.isfinite(est_mm).all(axis=1)
    d = est_mm[ok] - truth_mm[ok]
    e = np.linalg.norm(d, axis=1)
    if not len(e):
        return {"mean_mm": None, "sd_mm": None, "n": 0, "n_missing": int((~ok).sum())}
    return {
        "mean_mm": round(float(e.mean()), 4),
        "sd_mm": round(float(e.std()), 4),
        "max_mm": round(float(e.max()), 4),
        "axis_mean_mm": [round(float(x), 4) for x in np.abs(d).mean(axis=0)],
        "axis_sd_mm": [round(float(x), 4) for x in np.abs(d).std(axis=0)],
        "n": len(e),
        "n_missing": int((~ok).sum()),
    }


def plot_fig9(est_mm: FloatArray, truth_mm: FloatArray, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 3.4))
    for k, (a, b, name) in enumerate(((0, 1, "xy"), (1, 2, "yz"), (0, 2, "xz"))):
        ax = fig.add_subplot(1, 4, k + 1)
        ax.scatter(
            truth_mm[:, a],
            truth_mm[:, b],
            marker="s",
            s=30,
            facecolors="none",
            edgecolors="red",
            label="target",
        )
        ax.scatter(est_mm[:, a], est_mm[:, b], s=8, color="blue", label="estimate")
        ax.set_xlabel(f"{name[0]} (mm)")
        ax.set_ylabel(f"{name[1]} (mm)")
        ax.set_title(f"{name}-plane")
        ax.set_aspect("equal", adjustable="datalim")
    ax3 = fig.add_subplot(1, 4, 4, projection="3d")
    ax3.scatter(*truth_mm.T, marker="s", color="red", s=10)
    ax3.scatter(*est_mm.T, color="blue", s=6)
    ax3.set_title("3-D")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


REALISTIC_TRAJECTORY = "reach"  # minimum-jerk reaches, peak 150 mm/s
SETTLE_S = 0.5  # the first estimates of a recording are the filter starting


def realistic(
    box: Box, duration_s: float, label: str, work_dir: Path, stage: Any
) -> dict[str, Any]:
    """Record ``box``'s phones, track the recording as ``portcas track`` does, score it."""
    from apps.track import raw_points, segment_recordings, track
    from libs.virtualscene.recording import write_recording
    from libs.virtualscene.trajectory import parse_trajectory

    rec = work_dir / label
    stage(f"{label}: rendering {duration_s:g} s of {len(box.cameras)} phones")
    info = write_recording(box, rec, REALISTIC_TRAJECTORY, duration_s, supersample=3)
    stage(f"{label}: segmenting, aligning, fusing")
    sources = {c.id: str(rec / c.id) for c in box.cameras}
    seg = segment_recordings(box, sources, None, progress=False)
    fused, summary = track(box, seg.observations, box.camera_ids)
    traj = parse_trajectory(REALISTIC_TRAJECTORY, box)
    epoch = int(info["epoch_ns"])
    ref = box.camera(summary["reference"])

    def truth_at(t_ref_ns: int, inst: str) -> tuple[FloatArray, float]:
        t_s = (int(ref.capture.true_time_ns(t_ref_ns, epoch)) - epoch) / 1e9
        p = traj.tips_at(t_s)[inst]
        v = (traj.tips_at(t_s + 1e-3)[inst] - traj.tips_at(t_s - 1e-3)[inst]) / 2e-3
        return p, float(np.linalg.norm(v))

    errs: list[float] = []
    speeds: list[float] = []
    statuses: dict[str, int] = {}
    for f in fused:
        statuses[f.status] = statuses.get(f.status, 0) + 1
        if not f.ok:
            continue
        p, v = truth_at(f.t_ns, f.inst)
        if (int(ref.capture.true_time_ns(f.t_ns, epoch)) - epoch) / 1e9 < SETTLE_S:
            continue
        errs.append(float(np.linalg.norm(f.p_mm - p)))
        speeds.append(v)
    raw_errs = []
    for inst, t_ns, p_raw, _used, _res in raw_points(box, summary["shifted"], ref.id):
        p, _v = truth_at(t_ns, inst)
        raw_errs.append(float(np.linalg.norm(p_raw - p)))
    e = np.asarray(errs)
    true_offsets = {
        c.id: -c.capture.clock_offset_ms / 1e3 + ref.capture.clock_offset_ms / 1e3
        for c in box.cameras
    }
    # What the alignment is for: each corrected stamp against the reference clock's reading of
    # the true capture instant (offset and drift together), over every observation.
    stamp_err: dict[str, list[float]] = {c.id: [] for c in box.cameras}
    for o in summary["shifted"]:
        cam = box.camera(o.cam)
        t_true = int(cam.capture.frame_time_ns(o.seq, cam.fps, epoch))
        stamp_err[o.cam].append(abs(o.t_ns - int(ref.capture.host_time_ns(t_true, epoch))) / 1e6)
    align_err_ms = {c: round(max(v), 3) for c, v in stamp_err.items() if v}
    fps = {c.id: c.fps for c in box.cameras}
    return {
        "mean_mm": round(float(e.mean()), 4) if e.size else None,
        "p95_mm": round(float(np.percentile(e, 95)), 4) if e.size else None,
        "max_mm": round(float(e.max()), 4) if e.size else None,
        "n": int(e.size),
        "estimates_per_s": round(len(fused) / duration_s, 1),
        "statuses": statuses,
        "raw_interpolated_mean_mm": round(float(np.mean(raw_errs)), 4) if raw_errs else None,
        "max_tip_speed_mm_s": round(float(max(speeds)), 1) if speeds else None,
        "duration_s": duration_s,
        "trajectory": REALISTIC_TRAJECTORY,
        "fps": fps,
        "readout_ms": {c.id: c.capture.readout_ms for c in box.cameras},
        "exposure_ms": {c.id: c.capture.exposure_ms for c in box.cameras},
        "jpeg_quality": {c.id: c.capture.jpeg_quality for c in box.cameras},
        "offsets_found_s": summary["offsets_s"],
        "offsets_true_s": {c: round(v, 6) for c, v in true_offsets.items()},
        "drift_found_ppm": summary["drift_ppm"],
        "drift_true_ppm": {
            c.id: c.capture.clock_drift_ppm - ref.capture.clock_drift_ppm for c in box.cameras
        },
        "align_error_ms": align_err_ms,
        "frames": seg.frames,
    }


def run(out_dir: Path = Path("bench-out"), quick: bool = False) -> dict[str, Any]:
    import tempfile

    from portcas.box import scenario_box

    def stage(msg: str) -> None:
        print(f"accuracy: {msg}", file=sys.stderr, flush=True)

    duration_s = 4.0 if quick else 13.0
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="portcas-bench-accuracy-") as tmp:
        for label, extra in (("realistic", ()), ("realistic_rolling16", ("readout_ms=16",))):
            box = scenario_box("realistic", capture=extra)
            r = realistic(box, duration_s, label, Path(tmp), stage)
            result[f"{label}_mean_mm"] = r["mean_mm"]
            result[f"{label}_p95_mm"] = r["p95_mm"]
            result[label] = r
    result["ideal"] = ideal_grid(out_dir, quick, stage)
    result["targets"] = {
        "realistic_mean_mm": "<= 0.3",
        "realistic_p95_mm": "<= 0.6",
        "realistic_rolling16_mean_mm": "<= 0.4",
        "realistic.align_error_ms": "<= 2 per camera (worst corrected stamp)",
        "ideal.mean_mm": "<= 0.5 (paper 8.2 +- 3.9)",
        "ideal.one_camera_hidden_worst_mean_mm": "<= 1.5",
        "ideal.distractor.lsq.max_shift_mm": "<= 1.0",
    }
    return result


def ideal_grid(out_dir: Path, quick: bool, stage: Any) -> dict[str, Any]:
    """The paper's still grid with ideal cameras (synchronised, instantaneous, no distortion)."""
    from libs.virtualscene.build_errors import BuildErrors, perturb_box
    from portcas.box import ideal_box_path, load_box
    from portcas.triangulation import triangulate

    box = load_box(ideal_box_path())
    pts = grid_points_mm()
    result: dict[str, Any] = {
        "scenario": "ideal: still markers, synchronised instantaneous distortion-free cameras",
        "grid": {"n": GRID_N, "pitch_mm": GRID_PITCH_MM, "z_mm": 0.0},
    }

    stage("ideal grid: nominal geometry")
    uv = observe(box, pts)
    for method in ("lsq", "paper"):
        tri = triangulate(box.cameras, uv, method=method)
        result[f"nominal_{method}"] = error_stats(tri.p_mm, pts)
        plot_fig9(
            tri.p_mm,
            pts,
            f"nominal box, method {method}: {result[f'nominal_{method}']['mean_mm']:.3f} mm mean",
            out_dir / f"accuracy_nominal_{method}.png",
        )
    # The ideal case's summary keys: the default method on the nominal box.
    result.update({k: result["nominal_lsq"][k] for k in ("mean_mm", "sd_mm", "axis_mean_mm")})

    stage("one camera hidden")
    hidden: dict[str, Any] = {}
    for c, cam in enumerate(box.cameras):
        uv_h = uv.copy()
        uv_h[c] = np.nan
        hidden[cam.id] = {
            m: error_stats(triangulate(box.cameras, uv_h, method=m).p_mm, pts)
            for m in ("lsq", "paper")
        }
    result["one_camera_hidden"] = hidden
    result["one_camera_hidden_worst_mean_mm"] = max(v["lsq"]["mean_mm"] for v in hidden.values())

    stage("mounting errors unknown to the software (1 deg, 2 mm per camera)")
    seeds = (1,) if quick else (1, 2, 3)
    mount = []
    for seed in seeds:
        as_built = perturb_box(box, BuildErrors(rotation_deg=1.0, position_mm=2.0), seed=seed)
        uv_m = observe(as_built, pts, seed=10 * seed)
        mount.append(
            {
                m: error_stats(triangulate(box.cameras, uv_m, method=m).p_mm, pts)
                for m in ("lsq", "paper")
            }
        )
        if seed == seeds[0]:
            plot_fig9(
                triangulate(box.cameras, uv_m).p_mm,
                pts,
                "as-built box 1 deg / 2 mm off, nominal calibration, lsq",
                out_dir / "accuracy_mounting_errors.png",
            )
    result["mounting_errors"] = {
        "rotation_deg": 1.0,
        "position_mm": 2.0,
        "trials": mount,
        "mean_mm_lsq": round(float(np.mean([t["lsq"]["mean_mm"] for t in mount])), 4),
        "mean_mm_paper": round(float(np.mean([t["paper"]["mean_mm"] for t in mount])), 4),
    }

    stage("distractor blob of the marker colour in cam0")
    uv_d = observe(box, pts, distractor_cam=box.cameras[0].id)
    shifts = {}
    for method in ("lsq", "paper"):
        clean = triangulate(box.cameras, uv, method=method).p_mm
        dirty = triangulate(box.cameras, uv_d, method=method).p_mm
        s = np.linalg.norm(dirty - clean, axis=1)
        shifts[method] = {
            "max_shift_mm": round(float(np.nanmax(s)), 4),
            "mean_shift_mm": round(float(np.nanmean(s)), 4),
            "n_missing": int(np.isnan(s).sum()),
        }
    result["distractor"] = shifts
    result["plots"] = sorted(str(p) for p in out_dir.glob("accuracy_*.png"))
    return result

"""The educator's report: JSON plus an HTML page readable on screen and printable.

Contents: per-phase times (Cholec80 phase names), the error timeline with a screenshot of each major
or critical error, the CVS doublet (the anterior and posterior photographs of each time-out, each
criterion judged by sight, with the segmentation images as evidence), and the trainee's motion
metrics beside the expert procedure's on the same variant (``expert_reference.json``, written by
``python -m services.simulator.report --expert-reference``).

``session_summary(sim, screenshots)`` is pure (a dict); ``write_report(sim, out_dir, screenshots)``
writes ``report.json``, ``report.html``, ``paths.png`` and the images (PNG) into ``out_dir``.
"""

from __future__ import annotations

import html
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from services.simulator.sim import Simulator
from services.simulator.task_model import CRITERIA

EXPERT_REFERENCE = Path(__file__).with_name("expert_reference.json")
PHASE_NAMES = (
    ("calot_triangle_dissection", "Calot triangle dissection", None, "cvs_confirmed"),
    ("clipping_and_cutting", "Clipping and cutting", "cvs_confirmed", "cystic_structures_divided"),
    (
        "gallbladder_dissection",
        "Gallbladder dissection",
        "cystic_structures_divided",
        "procedure_complete",
    ),
)


def phase_times(sim: Simulator) -> dict[str, float | None]:
    """Seconds spent in each phase (None: not reached), from the procedure's step events."""
    at = {}
    for e in sim.task.events:
        if e.kind == "step":
            at.setdefault(e.name, e.t_s)
    out: dict[str, float | None] = {}
    for key, _, start, end in PHASE_NAMES:
        t0 = 0.0 if start is None else at.get(start)
        if t0 is None:
            out[key] = None
            continue
        t1 = at.get(end, sim.t_s)
        out[key] = round(float(t1 - t0), 2)
    return out


def expert_reference(scenario: str) -> dict[str, Any] | None:
    try:
        ref = json.loads(EXPERT_REFERENCE.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    got = ref.get(scenario)
    return got if isinstance(got, dict) else None


def _doublet(sim: Simulator) -> dict[str, Any] | None:
    """The time-out whose photographs go in the report: the confirmed one, else the last."""
    if not sim.cvs_doublets:
        return None
    confirmed = [d for d in sim.cvs_doublets if all(d[1].criteria.values())]
    t_s, seen = (confirmed or sim.cvs_doublets)[0 if confirmed else -1]
    return {"t_s": round(t_s, 2), "n_timeouts": len(sim.cvs_doublets), **seen.summary()}


def session_summary(sim: Simulator, screenshots: dict[str, str] | None = None) -> dict[str, Any]:
    task = sim.task
    errors = task.errors
    return {
        "v": 1,
        "mode": sim.config.mode,
        "phases": phase_times(sim),
        "cvs_doublet": _doublet(sim),
        "expert": expert_reference(sim.anatomy.scenario),
        "scenario": sim.anatomy.scenario,
        "seed": sim.anatomy.seed,
        "notes": list(sim.anatomy.notes),
        "sim_time_s": round(sim.t_s, 3),
        "phase": task.phase,
        "complete": task.complete,
        "cvs_confirmed": task.cvs_confirmed,
        "cvs_time_s": task.cvs_time_s,
        "criteria": dict(task.criteria),
        "score": task.score,
        "n_errors": len(errors),
        "n_critical": task.n_critical,
        "error_names": sorted({e.name for e in errors}),
        "clips": {s.name: task.clips(s.name) for s in sim.structures if task.clips(s.name)},
        "facts": sim.live_metrics(),
        "motion": sim.metrics(),
        "events": [
            {
                "t_s": round(e.t_s, 3),
                "kind": e.kind,
                "name": e.name,
                "severity": e.severity,
                "message": e.message,
                "inst": e.inst,
            }
            for e in task.events
            if not (e.kind == "info" and e.name == "grasp")
        ],
        "screenshots": dict(screenshots or {}),
    }


def save_png(path: Path, rgb: np.ndarray) -> Path:
    import cv2

    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise OSError(f"{path}: could not write the PNG")
    return path


def _plot_paths(sim: Simulator, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    colours = {0: "tab:green", 1: "tab:blue"}
    a = sim.anatomy
    for ax, (i, j, title) in zip(
        axes, [(0, 1, "top view (x-y)"), (0, 2, "front view (x-z)")], strict=True
    ):
        for s in a.structures:
            ax.plot(
                s.points_mm[:, i],
                s.points_mm[:, j],
                color="goldenrod" if s.kind == "duct" else "firebrick",
                lw=2,
                alpha=0.5,
            )
        for k, (name, h) in enumerate(sim.hands.items()):
            if h.path_mm:
                p = np.asarray(h.path_mm)
                ax.plot(p[:, i], p[:, j], color=colours.get(k, "black"), lw=0.8, label=name)
        ax.set_title(title)
        ax.set_xlabel("xyz"[i] + " (mm)")
        ax.set_ylabel("xyz"[j] + " (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _html(summary: dict[str, Any]) -> str:
    e = html.escape
    shots = summary["screenshots"]
    d = summary.get("cvs_doublet")
    verdict = (d or {}).get("criteria", {})
    crit = "".join(
        f"<tr><td>{e(n.replace('_', ' '))}</td><td>{'met' if summary['criteria'][n] else 'not met'}</td>"
        f"<td>{'' if not verdict else ('met' if verdict.get(n) else 'not met')}</td></tr>"
        for n in CRITERIA
    )
    rows = []
    for ev in summary["events"]:
        cls = ev["severity"] if ev["kind"] == "error" else ev["kind"]
        shot = shots.get(f"error_{ev['name']}") if ev["kind"] == "error" else None
        img = f"<img src='{e(shot)}' class='thumb'>" if shot else ""
        rows.append(
            f"<tr class='{e(cls)}'><td>{ev['t_s']:.2f}</td><td>{e(ev['kind'])}</td><td>{e(ev['name'])}</td>"
            f"<td>{e(ev['severity'])}</td><td>{e(ev['message'])}</td><td>{e(ev['inst'])}</td><td>{img}</td></tr>"
        )
    phases = "".join(
        f"<tr><td>{e(label)}</td><td>{_fmt_s(summary['phases'].get(key))}</td>"
        f"<td>{_ref_phase(summary, key)}</td></tr>"
        for key, label, _, _ in PHASE_NAMES
    )
    expert = summary.get("expert") or {}
    mkeys = list(next(iter(summary["motion"].values()), {}))
    mhead = "".join(f"<th>{e(k)}</th>" for k in mkeys)
    motion = ""
    for h, m in summary["motion"].items():
        motion += (
            f"<tr><td>{e(h)} (trainee)</td>"
            + "".join(f"<td>{m[k]:.2f}</td>" for k in mkeys)
            + "</tr>"
        )
        ref = expert.get("motion", {}).get(h)
        if ref:
            motion += (
                f"<tr class='ref'><td>{e(h)} (expert)</td>"
                + "".join(f"<td>{float(ref.get(k, float('nan'))):.2f}</td>" for k in mkeys)
                + "</tr>"
            )
    doublet = "<p>No CVS time-out was declared: no doublet.</p>"
    if d is not None:
        ev_a, ev_p = d["anterior"], d["posterior"]
        doublet = f"""<p>Time-out at {d["t_s"]:.1f} s ({d["n_timeouts"]} time-out(s) in all). Judged by
sight from the segmentation of both photographs: structures seen entering the gallbladder:
<b>{e(", ".join(x.replace("_", " ") for x in d["seen_entering"]) or "none")}</b>; fat in the
hepatocystic window {100 * ev_a["window_fat"]:.0f} % (anterior) / {100 * ev_p["window_fat"]:.0f} %
(posterior); lower-third attachments seen attached {ev_a["plate_attached"]}/{ev_a["plate_seen"]} (anterior),
{ev_p["plate_attached"]}/{ev_p["plate_seen"]} (posterior).</p>
<div class='doublet'>
<figure><img src='{e(shots.get("cvs_anterior", ""))}'><figcaption>Anterior view</figcaption></figure>
<figure><img src='{e(shots.get("cvs_posterior", ""))}'><figcaption>Posterior view (gallbladder flipped)</figcaption></figure>
<figure><img src='{e(shots.get("cvs_anterior_classes", ""))}'><figcaption>Anterior: what was recognised</figcaption></figure>
<figure><img src='{e(shots.get("cvs_posterior_classes", ""))}'><figcaption>Posterior: what was recognised</figcaption></figure>
</div>"""
    others = "".join(
        f"<figure><img src='{e(p)}'><figcaption>{e(k.replace('_', ' '))}</figcaption></figure>"
        for k, p in shots.items()
        if not k.startswith("cvs_") and not k.startswith("error_")
    )
    mode = summary.get("mode", "training")
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>PortCAS session report</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1100px;color:#222}} td,th{{padding:2px 8px;text-align:left;vertical-align:top}}
table{{border-collapse:collapse}} tr{{border-bottom:1px solid #ddd}}
tr.critical{{background:#f4b6b6}} tr.major{{background:#f8d9b0}} tr.minor{{background:#fbf0c0}}
tr.step{{background:#d9f0d9}} tr.criterion{{background:#dde8f8}} tr.ref{{color:#555;font-style:italic}}
figure{{display:inline-block;margin:4px;vertical-align:top}} figure img{{width:480px;max-width:100%}}
img.thumb{{width:200px}} .doublet figure img{{width:520px}}
@media print{{body{{margin:0;max-width:none;font-size:10pt}} h2{{page-break-after:avoid}}
.doublet,table{{page-break-inside:avoid}} figure img{{width:300px}} .doublet figure img{{width:330px}} img.thumb{{width:140px}}}}</style>
</head><body><h1>PortCAS laparoscopic cholecystectomy: session report</h1>
<p>Scenario <b>{e(summary["scenario"])}</b> (seed {summary["seed"]}) {e("; ".join(summary["notes"]))}, {e(mode)} mode<br>
Time {summary["sim_time_s"]:.1f} s, phase <b>{e(summary["phase"])}</b>, score <b>{summary["score"]:.0f}</b>,
errors {summary["n_errors"]} (critical {summary["n_critical"]}), CVS time-out
{f"confirmed at {summary['cvs_time_s']:.1f} s" if summary["cvs_confirmed"] else "not confirmed"}.</p>
<h2>Phases</h2><table><tr><th>phase</th><th>trainee</th><th>expert</th></tr>{phases}</table>
<h2>Critical View of Safety</h2><table><tr><th>criterion</th><th>scene (end)</th><th>by sight at the time-out</th></tr>{crit}</table>
<h3>CVS doublet</h3>{doublet}
<h2>Timeline</h2><table><tr><th>t (s)</th><th>kind</th><th>name</th><th>severity</th><th>message</th>
<th>hand</th><th>view</th></tr>{"".join(rows)}</table>
<h2>Motion (trainee beside the expert procedure on this variant)</h2><table><tr><th>hand</th>{mhead}</tr>{motion}</table>
<h2>Instrument paths</h2><img src="paths.png" style="width:900px;max-width:100%">
<h2>Laparoscope views</h2>{others}
</body></html>
"""


def _fmt_s(t_s: float | None) -> str:
    return "-" if t_s is None else f"{float(t_s):.1f} s"


def _ref_phase(summary: dict[str, Any], key: str) -> str:
    return _fmt_s((summary.get("expert") or {}).get("phases", {}).get(key))


def write_report(
    sim: Simulator, out_dir: str | Path, screenshots: dict[str, np.ndarray] | None = None
) -> dict[str, Any]:
    """Write the report into ``out_dir``; returns the summary (with screenshot file names)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shots = dict(screenshots or {})
    if "end" not in shots:
        shots["end"] = sim.render()
    if sim.cvs_doublets:
        from services.simulator.visual_cvs import class_colours

        confirmed = [d for d in sim.cvs_doublets if all(d[1].criteria.values())]
        _, seen = (confirmed or sim.cvs_doublets)[0 if confirmed else -1]
        for view, frame in seen.frames.items():
            shots[f"cvs_{view}"] = frame.rgb
            if frame.classes is not None:
                shots[f"cvs_{view}_classes"] = class_colours(frame.classes)
    names = {}
    for k, img in shots.items():
        name = f"view_{k}.png"
        save_png(out / name, img)
        names[k] = name
    _plot_paths(sim, out / "paths.png")
    summary = session_summary(sim, names)
    (out / "report.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    (out / "report.html").write_text(_html(summary), encoding="utf-8")
    return summary


def write_expert_reference(path: Path = EXPERT_REFERENCE) -> dict[str, Any]:
    """Play the expert script on each variant (seed 1) and store its phase times and motion."""
    from portcas.box import load_box
    from services.simulator.anatomy import SCENARIOS
    from services.simulator.scripts import build_script, run_script
    from services.simulator.sim import SimConfig

    box = load_box(None)
    ref: dict[str, Any] = {}
    for scenario in SCENARIOS:
        sim = Simulator(box, SimConfig(scenario=scenario, seed=1))
        try:
            run_script(sim, build_script("expert", sim.anatomy, box))
            ref[scenario] = {
                "seed": 1,
                "complete": sim.task.complete,
                "n_errors": len(sim.task.errors),
                "sim_time_s": round(sim.t_s, 2),
                "phases": phase_times(sim),
                "motion": {
                    h: {k: round(v, 3) for k, v in m.items()} for h, m in sim.metrics().items()
                },
            }
            errors = [e.name for e in sim.task.errors]
            print(
                f"expert on {scenario}: complete {sim.task.complete}, errors {errors}",
                file=sys.stderr,
            )
        finally:
            sim.close()
    path.write_text(json.dumps(ref, indent=2) + "\n", encoding="utf-8")
    return ref


if __name__ == "__main__":
    if "--expert-reference" in sys.argv:
        write_expert_reference()
    else:
        print("usage: python -m services.simulator.report --expert-reference", file=sys.stderr)

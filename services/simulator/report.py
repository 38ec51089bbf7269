"""Session report: JSON plus a human-readable HTML page (timeline, path plots, screenshots).

``session_summary(sim, screenshots)`` is pure (a dict); ``write_report(sim, out_dir, screenshots)``
writes ``report.json``, ``report.html``, ``paths.png`` and the screenshots (PNG) into ``out_dir``.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

import numpy as np

from services.simulator.sim import Simulator
from services.simulator.task_model import CRITERIA


def session_summary(sim: Simulator, screenshots: dict[str, str] | None = None) -> dict[str, Any]:
    task = sim.task
    errors = task.errors
    return {
        "v": 1,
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
    crit = "".join(
        f"<li>{e(n.replace('_', ' '))}: <b>{'met' if summary['criteria'][n] else 'not met'}</b></li>"
        for n in CRITERIA
    )
    rows = []
    for ev in summary["events"]:
        cls = ev["severity"] if ev["kind"] == "error" else ev["kind"]
        rows.append(
            f"<tr class='{e(cls)}'><td>{ev['t_s']:.2f}</td><td>{e(ev['kind'])}</td><td>{e(ev['name'])}</td>"
            f"<td>{e(ev['severity'])}</td><td>{e(ev['message'])}</td><td>{e(ev['inst'])}</td></tr>"
        )
    motion = "".join(
        f"<tr><td>{e(h)}</td>" + "".join(f"<td>{v:.2f}</td>" for v in m.values()) + "</tr>"
        for h, m in summary["motion"].items()
    )
    mhead = "".join(f"<th>{e(k)}</th>" for k in next(iter(summary["motion"].values()), {}))
    shots = "".join(
        f"<figure><img src='{e(p)}' width='480'><figcaption>{e(k)}</figcaption></figure>"
        for k, p in summary["screenshots"].items()
    )
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>PortCAS session report</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1100px}} td,th{{padding:2px 8px;text-align:left}}
tr.critical{{background:#f4b6b6}} tr.major{{background:#f8d9b0}} tr.minor{{background:#fbf0c0}}
tr.step{{background:#d9f0d9}} tr.criterion{{background:#dde8f8}} figure{{display:inline-block;margin:4px}}</style>
</head><body><h1>PortCAS laparoscopic cholecystectomy: session report</h1>
<p>Scenario <b>{e(summary["scenario"])}</b> (seed {summary["seed"]}) {e("; ".join(summary["notes"]))}<br>
Time {summary["sim_time_s"]:.1f} s, phase <b>{e(summary["phase"])}</b>, score <b>{summary["score"]:.0f}</b>,
errors {summary["n_errors"]} (critical {summary["n_critical"]}), CVS time-out
{f"confirmed at {summary['cvs_time_s']:.1f} s" if summary["cvs_confirmed"] else "not confirmed"}.</p>
<h2>Critical View of Safety</h2><ul>{crit}</ul>
<h2>Timeline</h2><table><tr><th>t (s)</th><th>kind</th><th>name</th><th>severity</th><th>message</th>
<th>hand</th></tr>{"".join(rows)}</table>
<h2>Motion</h2><table><tr><th>hand</th>{mhead}</tr>{motion}</table>
<h2>Instrument paths</h2><img src="paths.png" width="900">
<h2>Laparoscope views</h2>{shots}
</body></html>
"""


def write_report(
    sim: Simulator, out_dir: str | Path, screenshots: dict[str, np.ndarray] | None = None
) -> dict[str, Any]:
    """Write the report into ``out_dir``; returns the summary (with screenshot file names)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shots = dict(screenshots or {})
    if "end" not in shots:
        shots["end"] = sim.render()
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

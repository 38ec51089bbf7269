"""``portcas status``: live services of a box (or of every box) from liveliness tokens and stats.

Per service: host, uptime, message rates, counters, last error, and which cameras see which marker.
``--all`` is the instructor view: every box on the network with its trainee's progress (from
``sim/state``). Each entry shows its identity: the camera a segmenter belongs to (its key is
``alive/segmenter/<camera>``, which the secured router lets only that camera's phone declare) or
the service. ``--denials`` adds the router's recent refused connections and ACL denials (secured
routers only; the instructor's identity may read them).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from portcas import wire
from portcas.errors import WireFormatError
from portcas.options import add_json_argument
from portcas.session import add_zenoh_arguments, settings_from_args

TRIANGULATOR_SETTINGS = frozenset({"method", "window_ms", "outlier_px", "box_source"})


def configure(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p)
    p.add_argument("--all", action="store_true", help="every box on the network (instructor view)")
    add_json_argument(p, "the status")
    p.add_argument(
        "--watch", type=float, metavar="S", default=0.0, help="refresh every S seconds until Ctrl-C"
    )
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for replies")
    p.add_argument(
        "--denials",
        action="store_true",
        help="also show the router's recent refused connections and ACL denials",
    )


def _uptime(started_ns: int) -> str:
    s = max(0, int((time.time_ns() - started_ns) / 1e9))
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s"


def collect(session: Any, box_id: str, timeout_s: float = 1.0) -> dict[str, Any]:
    """Snapshot of one box (``box_id``) or all boxes (``"*"``) as plain data."""
    from portcas.session import alive_tokens, query_stats

    alive = alive_tokens(session, box_id, timeout_s)
    # One stats query per box: a secured router forwards a box's queries only to that box's
    # devices (portcas/<box>/stats/**), so a query on portcas/*/stats would reach none of them.
    box_ids = sorted({t["box"] for t in alive}) if box_id == "*" else [box_id]
    stats = {
        (s.box, s.service, s.node_id): s
        for b in box_ids
        for s in query_stats(session, b, timeout_s)
    }
    progress: dict[str, dict[str, Any]] = {}
    # Per box too: a box's laptop learns only of subscriptions inside its box, and its publisher
    # sends nothing nobody it knows of wants.
    # (The wildcard also finds boxes without live tokens where the router allows it.)
    keys = [wire.key_sim_state(b) for b in box_ids]
    if box_id == "*":
        keys.append("portcas/*/sim/state")
    subs = [session.declare_subscriber(k, _collector(progress)) for k in keys]
    try:
        time.sleep(min(timeout_s, 0.5))
    finally:
        for sub in subs:
            sub.undeclare()
    boxes: dict[str, dict[str, Any]] = {}
    for tok in alive:
        b = boxes.setdefault(tok["box"], {"services": [], "progress": None, "cameras": {}})
        st = stats.get((tok["box"], tok["service"], tok["node_id"]))
        entry: dict[str, Any] = {
            "service": tok["service"],
            "node_id": tok["node_id"],
            "identity": identity_of(tok["service"], tok["node_id"]),
        }
        if st is not None:
            entry.update(
                host=st.host,
                pid=st.pid,
                uptime=_uptime(st.started_ns),
                counters=st.counters,
                rates_hz=st.rates_hz,
                last_error=st.last_error,
                details=st.details,
            )
            if st.service == "triangulator":
                # The triangulator's details map each camera id to the instruments it saw
                # recently ("-" for none); its other details are settings.
                for k, v in st.details.items():
                    if k not in TRIANGULATOR_SETTINGS:
                        b["cameras"][k] = v
        b["services"].append(entry)
    for box, prog in progress.items():
        boxes.setdefault(box, {"services": [], "progress": None, "cameras": {}})["progress"] = prog
    for b in boxes.values():
        b["services"].sort(key=lambda e: (e["service"], e["node_id"]))
        b["camera_health"], b["warnings"] = camera_health(b["services"])
    return {"t_ns": time.time_ns(), "boxes": boxes}


def identity_of(service: str, node_id: str) -> str:
    """What a live entry is, as its key names it (the secured ACL enforces the naming)."""
    return f"camera {node_id}" if service == "segmenter" else service


def collect_denials(session: Any, timeout_s: float = 1.0) -> dict[str, Any] | None:
    """The router's audit trail (``portcas.audit``), or None when no router serves one to us."""
    from portcas.audit import KEY_AUDIT

    for reply in session.get(KEY_AUDIT, timeout=timeout_s):
        if reply.ok is not None:
            try:
                data: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                continue
            return data
    return None


def render_denials(audit: dict[str, Any] | None) -> str:
    if audit is None:
        return (
            "router audit: not available (an insecure router, or this identity may not read it: "
            "use the instructor's certificate / user)"
        )
    lines = [f"router audit: {len(audit['refused'])} refused, {len(audit['denials'])} denied"]
    for r in audit["refused"][-20:]:
        lines.append(f"  refused  {r['remote']}: {r['reason']} (x{r['count']})")
    for d in audit["denials"][-20:]:
        lines.append(f"  denied   {d['identity']}: {d['action']} on {d['key']} (x{d['count']})")
    return "\n".join(lines)


def camera_health(services: list[dict[str, Any]]) -> tuple[dict[str, Any], list[str]]:
    """Per camera: clock (from its segmenter), fusion state and admission rejections (from the
    filter); and the warnings they call for (offset unknown, drifting, camera excluded)."""
    cams: dict[str, dict[str, Any]] = {}
    for e in services:
        det = e.get("details", {}) or {}
        if e["service"] == "segmenter" and det.get("camera"):
            c = cams.setdefault(det["camera"], {})
            c["clock"] = det.get("clock", "unknown")
            for k in ("clock_offset_ms", "clock_unc_ms", "clock_drift_ppm", "jitter_ms"):
                if k in det:
                    c[k] = float(det[k])
        if e["service"] == "filter":
            for k, v in det.items():
                if k.startswith("fusion."):
                    cams.setdefault(k[len("fusion.") :], {})["fusion"] = v
            for k, n in (e.get("counters", {}) or {}).items():
                cam, dot, what = k.partition(".")
                if dot and what.startswith("rejected_") and n:
                    rej = cams.setdefault(cam, {}).setdefault("rejected", {})
                    rej[what[len("rejected_") :]] = n
    warnings = []
    for cam, c in sorted(cams.items()):
        clock = c.get("clock")
        if clock in ("unknown", "unsynchronised"):
            warnings.append(
                f"{cam}: clock offset {clock} (no reply from the router's clock, or "
                "--no-clock-sync): its stamps are not in the box's clock"
            )
        elif clock == "drifting":
            warnings.append(f"{cam}: clock drifting ({c.get('clock_drift_ppm', 0):.0f} ppm)")
        state = str(c.get("fusion", "")).split(",")[0]
        if state in ("excluded", "downweighted"):
            warnings.append(
                f"{cam}: {state} by the fusion, its observations disagree with the other "
                f"cameras ({c['fusion']}); check its clock and calibration"
            )
    return cams, warnings


def _collector(into: dict[str, dict[str, Any]]) -> Any:
    def on_sample(sample: Any) -> None:
        try:
            st = wire.decode(sample.payload.to_bytes(), wire.SimState)
        except WireFormatError:
            return
        into[st.box] = {
            "phase": st.phase,
            "criteria": st.criteria,
            "score": st.score,
            "errors": st.n_errors,
            "critical": st.n_critical,
            "sim_time_s": round(st.sim_time_s, 1),
        }

    return on_sample


def render_text(snapshot: dict[str, Any]) -> str:
    lines: list[str] = []
    if not snapshot["boxes"]:
        return "no PortCAS services found (is the router running and --connect right?)"
    for box, b in sorted(snapshot["boxes"].items()):
        lines.append(f"box {box}")
        prog = b["progress"]
        if prog:
            met = sum(bool(v) for v in prog["criteria"].values())
            lines.append(
                f"  trainee: phase {prog['phase']}, CVS {met}/{len(prog['criteria'])}, score "
                f"{prog['score']:.0f}, errors {prog['errors']} ({prog['critical']} critical), "
                f"t {prog['sim_time_s']} s"
            )
        for e in b["services"]:
            rates = ", ".join(f"{k} {v:.1f}/s" for k, v in sorted(e.get("rates_hz", {}).items()))
            head = (
                f"  {e['service']:<13} {e['node_id']:<28} [{e.get('identity', '?')}] "
                f"host {e.get('host', '?'):<12} up {e.get('uptime', '?')}"
            )
            lines.append(head)
            if rates:
                lines.append(f"      rates: {rates}")
            c = e.get("counters", {})
            if c:
                lines.append("      counts: " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
            det = e.get("details", {})
            if det and e["service"] != "triangulator":
                lines.append("      " + ", ".join(f"{k} {v}" for k, v in sorted(det.items())))
            if e.get("last_error"):
                lines.append(f"      last error: {e['last_error']}")
        for cam, c in sorted(b.get("camera_health", {}).items()):
            parts = []
            if "clock_offset_ms" in c:
                parts.append(
                    f"clock {c['clock_offset_ms']:+.3f} ms +- {c.get('clock_unc_ms', 0):.3f} "
                    f"({c.get('clock')}, drift {c.get('clock_drift_ppm', 0):.1f} ppm)"
                )
            elif "clock" in c:
                parts.append(f"clock {c['clock']}")
            if "jitter_ms" in c:
                parts.append(f"frame jitter {c['jitter_ms']:.2f} ms")
            if "fusion" in c:
                parts.append(f"fusion {c['fusion']}")
            if c.get("rejected"):
                parts.append(
                    "rejected " + ", ".join(f"{k} {v}" for k, v in sorted(c["rejected"].items()))
                )
            lines.append(f"  camera {cam}: " + "; ".join(parts))
        for w in b.get("warnings", []):
            lines.append(f"  WARNING {w}")
        if b["cameras"]:
            lines.append(
                "  cameras: "
                + "; ".join(
                    f"{cam} sees {v if v and v != '-' else 'nothing'}"
                    for cam, v in sorted(b["cameras"].items())
                )
            )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from portcas.session import session_scope

    box_id = "*" if args.all else (args.box_id or "box1")
    with session_scope(settings_from_args(args)) as session:
        time.sleep(0.3)  # let the router forward declarations before we ask
        while True:
            snap = collect(session, box_id, args.timeout)
            for _ in range(2 if args.watch <= 0 else 0):
                if snap["boxes"]:
                    break
                # A fresh session's first liveliness query has come back empty while every
                # service published: ask again before reporting that nothing runs.
                time.sleep(0.5)
                snap = collect(session, box_id, args.timeout)
            if args.denials:
                snap["audit"] = collect_denials(session, args.timeout)
            if args.json:
                print(json.dumps(snap), flush=True)
            else:
                print(render_text(snap), flush=True)
                if args.denials:
                    print(render_denials(snap["audit"]), flush=True)
            if args.watch <= 0:
                return 0 if snap["boxes"] else 1
            time.sleep(args.watch)
            if not args.json:
                print("", file=sys.stdout)

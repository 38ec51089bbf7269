"""``portcas demo``: the whole pipeline on the virtual box, each service its own process.

Starts a router on a free loopback port, the virtual box's truth publisher, one segmenter per
camera reading the virtual box, the triangulator, the filter and (unless ``--no-sim``) the
simulator, then shows a live status: rate per stage, latency, and error against truth. Every
process is started before this process opens its own zenoh session (never fork after zenoh).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from portcas import wire
from portcas.box import Box, add_scenario_arguments
from portcas.errors import WireFormatError
from portcas.options import (
    add_box_argument,
    add_choice_argument,
    add_duration_argument,
    add_json_argument,
    add_method_argument,
    add_value_argument,
)

log = logging.getLogger("portcas.demo")


def configure(p: argparse.ArgumentParser) -> None:
    add_duration_argument(p, "stop after S seconds (default: run until Ctrl-C)", default=0.0)
    add_json_argument(p, "a summary at the end")
    add_box_argument(p)
    add_scenario_arguments(p)
    p.add_argument(
        "--trajectory",
        default="reach",
        help="virtual-box trajectory: grid, reach, circle, file:CSV",
    )
    add_method_argument(p)
    p.add_argument(
        "--port", type=int, default=0, help="router port on 127.0.0.1 (default: a free one)"
    )
    p.add_argument("--no-sim", action="store_true", help="tracking only, without the simulator")
    p.add_argument(
        "--gui",
        action="store_true",
        help="show the simulator in a window (laparoscope image, keys)",
    )
    add_choice_argument(
        p,
        "--script",
        ("none", "expert", "careless"),
        "scripted tool/jaw/energy inputs the simulator plays (default expert)",
        default="expert",
    )
    add_value_argument(
        p,
        "--report",
        Path("portcas-report"),
        "directory for the simulator's session report",
        metavar="DIR",
    )


@dataclass
class Stage:
    """Counts and timings for one stage of the pipeline, seen from the demo's subscriber."""

    name: str
    times: list[float] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)

    def tick(self, now: float) -> None:
        self.times.append(now)

    def rate_hz(self, now: float, window_s: float = 2.0) -> float:
        n = sum(1 for t in self.times[-400:] if now - t <= window_s)
        return n / window_s


@dataclass
class DemoMonitor:
    """What the demo shows: stage rates, latency and error against the virtual truth."""

    box: Any
    trajectory: Any
    epoch_ns: int
    stages: dict[str, Stage] = field(default_factory=dict)
    error_mm: dict[str, list[float]] = field(default_factory=dict)
    status: dict[str, str] = field(default_factory=dict)
    sim: dict[str, Any] = field(default_factory=dict)
    events: list[str] = field(default_factory=list)
    rejected: int = 0

    def stage(self, name: str) -> Stage:
        return self.stages.setdefault(name, Stage(name))

    def on_sample(self, sample: Any) -> None:
        now = time.time()
        key = str(sample.key_expr)
        try:
            parts = wire.parse_key(key)
            kind = parts["kind"]
            payload = sample.payload.to_bytes()
            if kind == "markers":
                wire.decode(payload, wire.Markers)
                self.stage("markers").tick(now)
            elif kind == "raw":
                wire.decode(payload, wire.Raw)
                self.stage("raw").tick(now)
            elif kind == "pose":
                pose = wire.decode(payload, wire.Pose)
                st = self.stage("pose")
                st.tick(now)
                self.status[pose.inst] = pose.status
                if pose.t_obs_pub_ns:
                    st.latency_ms.append((time.time_ns() - pose.t_obs_pub_ns) / 1e6)
                if pose.status == "tracking":
                    t_s = (pose.t_ns - self.epoch_ns) / 1e9
                    truth = self.trajectory.tips_at(t_s).get(pose.inst)
                    if truth is not None:
                        err = float(np.linalg.norm(pose.p_mm - truth))
                        self.error_mm.setdefault(pose.inst, []).append(err)
            elif kind == "truth":
                wire.decode(payload, wire.Truth)
                self.stage("truth").tick(now)
            elif kind == "sim/state":
                s = wire.decode(payload, wire.SimState)
                self.stage("sim/state").tick(now)
                self.sim = {
                    "phase": s.phase,
                    "criteria": s.criteria,
                    "score": s.score,
                    "errors": s.n_errors,
                    "critical": s.n_critical,
                }
            elif kind == "sim/event":
                e = wire.decode(payload, wire.SimEvent)
                self.events.append(f"{e.sim_time_s:6.1f}s {e.kind}:{e.name} {e.message}")
        except WireFormatError:
            # Alive/stats keys and malformed payloads are not part of the live view.
            self.rejected += 1

    def summary(self) -> dict[str, Any]:
        now = time.time()
        errs = {k: np.asarray(v[len(v) // 5 :]) for k, v in self.error_mm.items() if v}
        lat = np.asarray(self.stages["pose"].latency_ms) if "pose" in self.stages else np.zeros(0)
        return {
            "rates_hz": {k: round(s.rate_hz(now), 1) for k, s in self.stages.items()},
            "latency_ms": {
                "p50": round(float(np.percentile(lat, 50)), 2) if lat.size else None,
                "p99": round(float(np.percentile(lat, 99)), 2) if lat.size else None,
            },
            "error_mm": {
                k: {
                    "median": round(float(np.median(v)), 3),
                    "p95": round(float(np.percentile(v, 95)), 3),
                    "n": int(v.size),
                }
                for k, v in errs.items()
            },
            "status": dict(self.status),
            "sim": dict(self.sim),
            "events": self.events[-10:],
        }


PRESSURE_FILE = Path("/proc/pressure/cpu")
# The demo's own ten processes keep the CPU queue busy (CPU wait 68-89 %, load 2.0-2.9 per core
# in idle runs on 2 cores), so only a load above that says another job shares the host (beside a
# full test suite: 4.8 per core, and the expert failed). The CPU wait is reported, not judged.
BUSY_LOAD_PER_CORE = 3.5


def cpu_pressure_some_us(text: str) -> int | None:
    """Total time (µs) some runnable task waited for a CPU, from ``/proc/pressure/cpu``."""
    for line in text.splitlines():
        if line.startswith("some "):
            for field_ in line.split()[1:]:
                key, _, value = field_.partition("=")
                if key == "total" and value.isdigit():
                    return int(value)
    return None


def _read_pressure_us() -> int | None:
    try:
        return cpu_pressure_some_us(PRESSURE_FILE.read_text())
    except OSError:
        return None  # no PSI (older kernel, container): the load average still tells


@dataclass
class HostLoad:
    """How busy the host was while the demo ran.

    The scripted expert is played in real time through the tracking, so a starved host fails
    it; the demo says so instead of blaming the procedure."""

    t0_s: float
    wait0_us: int | None
    load_per_core: list[float] = field(default_factory=list)

    @classmethod
    def start(cls) -> HostLoad:
        return cls(time.monotonic(), _read_pressure_us())

    def sample(self) -> None:
        self.load_per_core.append(os.getloadavg()[0] / (os.cpu_count() or 1))

    def summary(self) -> dict[str, Any]:
        wait_pct = None
        wait1_us = _read_pressure_us()
        elapsed_s = time.monotonic() - self.t0_s
        if self.wait0_us is not None and wait1_us is not None and elapsed_s > 0:
            wait_pct = round(100.0 * (wait1_us - self.wait0_us) / 1e6 / elapsed_s, 1)
        load = self.load_per_core
        return {
            "cpu_count": os.cpu_count(),
            "cpu_wait_pct": wait_pct,
            "load_per_core_mean": round(float(np.mean(load)), 2) if load else None,
        }

    @staticmethod
    def too_busy(summary: dict[str, Any]) -> bool:
        load = summary.get("load_per_core_mean")
        return load is not None and load > BUSY_LOAD_PER_CORE


# Scripted procedures play slower than written so tracked poses (a few frames behind) keep up
# on a busy host: at 1.5 an idle 2-core host once left the lower third on the plate at the
# time-out (CPU wait 89 %, before frames that catch up took their poses at their own time), and
# at 1.0 a loaded one (CPU wait 94 %) failed the case. The slower play also doubles every
# energised dwell: the default scene (normal, seed 0) never rests the hook on the wall, but seeds
# whose plan touches it for 0.35 s offline would burn through (0.6 s) when played live.
SCRIPT_TIME_SCALE = 2.0
SIM_STARTUP_S = 12.0


def _export_script(name: str, scale: float, out_dir: Path, box_args: list[str]) -> dict[str, Any]:
    """Write the scripted procedure's box-frame trajectory CSV (before any zenoh session)."""
    cmd = [
        sys.executable,
        "-m",
        "apps.cli",
        "-q",
        "simulator",
        *box_args,
        "--script",
        name,
        "--script-time-scale",
        str(scale),
        "--export-script",
        str(out_dir),
        "--json",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    if r.returncode != 0:
        raise RuntimeError(f"could not export the {name} script: {r.stderr.strip()[-500:]}")
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def _line(summary: dict[str, Any]) -> str:
    r = summary["rates_hz"]
    lat = summary["latency_ms"]
    errs = "  ".join(f"{k} {v['median']:.2f} mm" for k, v in summary["error_mm"].items())
    status = " ".join(f"{k}:{v}" for k, v in summary["status"].items())
    sim = summary["sim"]
    sim_txt = ""
    if sim:
        met = sum(bool(v) for v in sim.get("criteria", {}).values())
        sim_txt = f" | sim {sim['phase']} CVS {met}/{len(sim.get('criteria', {}))} score {sim['score']:.0f}"
    return (
        f"markers {r.get('markers', 0):5.1f}/s  raw {r.get('raw', 0):5.1f}/s  pose {r.get('pose', 0):5.1f}/s"
        f"  latency p50 {lat['p50'] or 0:.1f} ms p99 {lat['p99'] or 0:.1f} ms  error {errs or '-'}"
        f"  [{status}]{sim_txt}"
    )


def _outcome(summary: dict[str, Any], judge_procedure: bool) -> int:
    """Exit code: poses flowed and (a whole scripted run) the procedure completed. When it did
    not and the host was busy, the busy host is named as the likely cause."""
    host = summary["host"]
    busy_txt = (
        f"the host was busy (CPU wait {host['cpu_wait_pct']} %, load "
        f"{host['load_per_core_mean']} per core on {host['cpu_count']} cores)"
    )
    busy = HostLoad.too_busy(host)
    if summary["rates_hz"].get("pose", 0) <= 0:
        log.error(
            "no poses arrived: see the services' logs above%s", f"; {busy_txt}" if busy else ""
        )
        return 1
    procedure = summary.get("procedure")
    failed = judge_procedure and procedure is not None and not procedure["completed"]
    if procedure is not None:
        sim = summary["sim"]
        met = sum(bool(v) for v in sim.get("criteria", {}).values())
        result = (
            f"the {procedure['script']} procedure "
            f"{'completed' if procedure['completed'] else 'ended without completing'} "
            f"(phase {sim.get('phase', 'not started')}, CVS {met}/{len(sim.get('criteria', {}))}, "
            f"score {sim.get('score', 0.0):.0f}, errors {sim.get('errors', 0)})"
        )
        (log.error if failed else log.info)("%s", result)
    if failed:
        if busy:
            # The expert is played in real time through the tracking: a starved host fails it.
            log.error(
                "most likely because %s: the simulator and the tracking could not keep real "
                "time; run the demo on an otherwise idle machine",
                busy_txt,
            )
        return 1
    log.info(
        "host: CPU wait %s %%, load %s per core on %s cores%s",
        host["cpu_wait_pct"],
        host["load_per_core_mean"],
        host["cpu_count"],
        " (busy: the figures above reflect that)" if busy else "",
    )
    return 0


def demo_box(args: argparse.Namespace) -> tuple[Box, Path | None]:
    """The box every demo process runs (``--box``/``--scenario``/``--capture``) and its file.

    The built-in realistic box needs no file; any other choice is written to a temporary box file
    that every service is started with, so they all see the same cameras.
    """
    from portcas.box import box_from_args, write_box

    box = box_from_args(args)
    if args.scenario == "realistic" and not args.capture:
        return box, args.box
    path = Path(tempfile.mkdtemp(prefix="portcas-demo-box-")) / "box.toml"
    write_box(box, path, backup=False)
    return box, path


def run(args: argparse.Namespace) -> int:
    from apps.launch import start_tracking
    from libs.virtualscene.trajectory import parse_trajectory
    from portcas.session import ZenohSettings, install_sigterm, session_scope

    install_sigterm()
    box, box_path = demo_box(args)
    box_args = ["--box", str(box_path)] if box_path else []
    traj_spec = args.trajectory
    scripted = not args.no_sim and args.script != "none"
    exported: dict[str, Any] = {}
    if scripted:
        # The virtual box plays the scripted procedure's tool paths; the simulator takes only the
        # script's jaw/tool/energy inputs and follows the tracked poses (timed by capture time).
        script_dir = Path(tempfile.mkdtemp(prefix="portcas-demo-"))
        exported = _export_script(args.script, SCRIPT_TIME_SCALE, script_dir, box_args)
        traj_spec = f"file:{exported['trajectory']}"
        log.info(
            "playing the %s procedure (%.0f s) through the virtual box",
            args.script,
            exported["duration_s"],
        )
    trajectory = parse_trajectory(traj_spec, box)
    # A scripted procedure starts once the simulator is up (it takes a few seconds to build).
    delay_s = SIM_STARTUP_S if scripted else 0.0
    pipe = start_tracking(
        box.camera_ids, box_path, traj_spec, args.method, args.port, epoch_delay_s=delay_s
    )
    endpoint = pipe.endpoint
    try:
        if not args.no_sim:
            sim = ["simulator", *box_args, "--connect", endpoint]
            if args.gui:
                sim.append("--gui")
            if scripted:
                sim += [
                    "--script",
                    args.script,
                    "--script-poses",
                    "zenoh",
                    "--script-time-scale",
                    str(SCRIPT_TIME_SCALE),
                    "--epoch-ns",
                    str(pipe.epoch_ns),
                ]
            if args.report:
                sim += ["--report", str(args.report.resolve())]
            pipe.spawn("simulator", *sim)

        monitor = DemoMonitor(box, trajectory, pipe.epoch_ns)
        host = HostLoad.start()
        with session_scope(ZenohSettings(connect=(endpoint,))) as session:
            sub = session.declare_subscriber(wire.key_all(box.id), monitor.on_sample)
            try:
                t0 = time.monotonic()
                last = 0.0
                interactive = sys.stderr.isatty()
                # Without --duration a scripted procedure runs to its end; otherwise until Ctrl-C.
                limit_s = args.duration or (
                    exported["duration_s"] + SIM_STARTUP_S + 20.0 if scripted else 0.0
                )
                while not limit_s or time.monotonic() - t0 < limit_s:
                    time.sleep(0.1)
                    # The scripted simulator stops by itself at its script's end, done or not.
                    if pipe.check(may_finish=("simulator",) if scripted else ()):
                        log.info("the simulator reached the end of the %s script", args.script)
                        break
                    if scripted and not args.duration and monitor.sim.get("phase") == "complete":
                        time.sleep(1.0)  # let the last events arrive
                        break
                    if time.monotonic() - last >= 1.0:
                        last = time.monotonic()
                        host.sample()
                        text = _line(monitor.summary())
                        print(
                            ("\r" + text[:200]) if interactive else text,
                            file=sys.stderr,
                            end="" if interactive else "\n",
                            flush=True,
                        )
            finally:
                sub.undeclare()
        summary = monitor.summary()
        summary["services"] = [name for name, _ in pipe.procs]
        summary["endpoint"] = endpoint
        summary["host"] = host.summary()
        if scripted:
            completed = monitor.sim.get("phase") == "complete"
            summary["procedure"] = {"script": args.script, "completed": completed}
        if args.json:
            print(json.dumps(summary, indent=2))
        else:
            print("", file=sys.stderr)
            print(_line(summary), file=sys.stderr)
        # Only the expert is expected to complete; another script (careless) shows its errors.
        return _outcome(summary, scripted and not args.duration and args.script == "expert")
    finally:
        # The simulator writes its session report (plots, screenshots) when it is stopped.
        pipe.stop(timeout_s=30.0)

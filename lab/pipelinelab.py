"""The five-device PortCAS pipeline in network namespaces, and the fault measurements on it.

Devices (``lab.netlab``): ``laptop`` (router, virtual-box truth publisher, the measuring probe),
``pi`` (triangulator, filter) and ``phone1..3`` (segmenters of cam0..cam2 rendering the virtual
box). Every device is installed with ``portcas deploy install`` and every service runs with its
unit's command line. ``phone3``'s cable runs through the fault relay (``lab.faultrelay``),
which forwards untouched until faults are switched on.

Each measurement returns plain numbers; the multi-host tests assert on them and
``portcas bench faults`` writes them to JSON. "Recovered" always means the pipeline's output is
back to what it was before the fault: for every instrument a ``Raw`` from at least the cameras
that saw it before, followed by a ``tracking`` pose, both received by the probe on the laptop.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import math
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lab.netlab import RELAY_ADDR, ROUTER_PORT, Lab, Service
from portcas.errors import ConfigError

log = logging.getLogger("portcas.pipelinelab")

PHONES = {"phone1": "cam0", "phone2": "cam1", "phone3": "cam2"}
RELAYED_PHONE = "phone3"
POSE_RATE_HZ = 30.0


class ProbeLog:
    """Incremental reader of the probe's JSON lines."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._partial = ""
        self.records: dict[str, list[dict[str, Any]]] = {}

    def poll(self) -> None:
        if not self.path.exists():
            return
        with self.path.open() as f:
            f.seek(self._offset)
            data = f.read()
            self._offset = f.tell()
        data = self._partial + data
        lines = data.split("\n")
        self._partial = lines.pop()
        for line in lines:
            if line.strip():
                rec = json.loads(line)
                self.records.setdefault(rec["kind"], []).append(rec)

    def since(self, kind: str, t_s: float) -> list[dict[str, Any]]:
        """Records of ``kind`` received after wall-clock time ``t_s``."""
        t_ns = int(t_s * 1e9)
        return [r for r in self.records.get(kind, []) if r["rx_ns"] > t_ns]


@dataclass
class PipelineLab:
    lab: Lab
    epoch_ns: int
    trajectory: str
    probe: ProbeLog
    pipeline_hosts: dict[str, str]  # service key -> host
    relay: subprocess.Popen[bytes] | None = None
    services: dict[str, Service] = field(default_factory=dict)
    zenoh_args: tuple[str, ...] = ()
    zenoh: str = "client"
    install_args: dict[str, list[str]] = field(default_factory=dict)

    # ---------------------------------------------------------------- waiting and reading
    def poll(self) -> None:
        self.probe.poll()

    def wait_for(self, cond: Any, timeout_s: float, what: str, step_s: float = 0.05) -> float:
        """Poll the probe until ``cond()`` is truthy; returns the wall-clock time it became so."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.poll()
            if cond():
                return time.time()
            self.check_alive()
            time.sleep(step_s)
        raise ConfigError(
            f"timed out after {timeout_s} s waiting for {what}; logs in {self.lab.workdir / 'logs'}"
        )

    def check_alive(self) -> None:
        for svc in self.lab.services:
            if len(svc.exits) > 20:
                raise ConfigError(
                    f"{svc.name} keeps exiting (code {svc.exits[-1].returncode}); see {svc.log_path}"
                )

    def instruments(self) -> list[str]:
        from portcas.box import load_box

        return list(load_box(self.lab.hosts["pi"].etc / "box.toml").instrument_names)

    def wait_tracking(self, timeout_s: float = 60.0, n: int = 30) -> dict[str, tuple[str, ...]]:
        """Wait until every instrument has ``n`` tracking poses; returns each one's camera set."""
        insts = self.instruments()
        t0 = time.time()

        def ready() -> bool:
            poses = self.probe.since("pose", t0 - 3600)
            counts = Counter(p["inst"] for p in poses if p["status"] == "tracking")
            return all(counts[i] >= n for i in insts)

        self.wait_for(ready, timeout_s, f"{n} tracking poses of {insts}")
        return self.camera_sets(1.0)

    def camera_sets(self, window_s: float) -> dict[str, tuple[str, ...]]:
        """The cameras each instrument's ``Raw`` used over the last ``window_s``.

        Every camera in at least a tenth of them counts: free-running cameras drift through each
        other's phases, so at one moment an instrument is triangulated from all three in each Raw
        and a few seconds later from alternating pairs, with the same cameras in use.
        """
        self.poll()
        recent = self.probe.since("raw", time.time() - window_s)
        out: dict[str, tuple[str, ...]] = {}
        for inst in self.instruments():
            mine = [r for r in recent if r["inst"] == inst]
            uses = Counter(c for r in mine for c in r["cameras"])
            out[inst] = tuple(sorted(c for c, n in uses.items() if n >= 0.1 * len(mine)))
        return out

    @staticmethod
    def _all_used_ns(raws: list[dict[str, Any]], inst: str, cams: tuple[str, ...]) -> int | None:
        """Receive time by which each of ``cams`` has been in some Raw of ``inst`` (None: not yet)."""
        first: dict[str, int] = {}
        for r in raws:
            if r["inst"] == inst:
                for c in r["cameras"]:
                    first.setdefault(c, r["rx_ns"])
        if not cams or any(c not in first for c in cams):
            return None
        return max(first[c] for c in cams)

    def back_to(self, baseline: dict[str, tuple[str, ...]], after_s: float) -> bool:
        """Every instrument has, after ``after_s``, used each of its baseline cameras again in a
        Raw, then a tracking pose."""
        return math.isfinite(self.first_back(baseline, after_s))

    def first_back(self, baseline: dict[str, tuple[str, ...]], after_s: float) -> float:
        """Wall-clock time at which ``back_to`` first became true (from the records, not polling)."""
        raws = self.probe.since("raw", after_s)
        poses = self.probe.since("pose", after_s)
        t_back = after_s
        for inst, cams in baseline.items():
            used_ns = self._all_used_ns(raws, inst, cams)
            track = [
                p["rx_ns"]
                for p in poses
                if p["inst"] == inst
                and p["status"] == "tracking"
                and used_ns is not None
                and p["rx_ns"] >= used_ns
            ]
            if not track:
                return float("nan")
            t_back = max(t_back, track[0] / 1e9)
        return t_back

    def pose_gaps(self, t0_s: float, t1_s: float) -> dict[str, float]:
        """Longest gap between tracking poses of each instrument within [t0, t1] (s)."""
        out = {}
        for inst in self.instruments():
            ts = [
                p["rx_ns"] / 1e9
                for p in self.probe.since("pose", t0_s)
                if p["inst"] == inst and p["status"] == "tracking" and p["rx_ns"] / 1e9 <= t1_s
            ]
            edges = [t0_s, *ts, t1_s]
            out[inst] = round(float(np.max(np.diff(edges))), 3)
        return out

    @staticmethod
    def missed(gaps: dict[str, float]) -> int:
        """Poses a gap cost at the nominal rate."""
        return int(sum(max(0, round(g * POSE_RATE_HZ) - 1) for g in gaps.values()))

    # ---------------------------------------------------------------- measurements
    def accuracy(self, duration_s: float = 4.0) -> dict[str, dict[str, float]]:
        """Pose error against the virtual box's trajectory at each pose's capture time (mm)."""
        from libs.virtualscene.trajectory import parse_trajectory
        from portcas.box import load_box

        box = load_box(self.lab.hosts["pi"].etc / "box.toml")
        traj = parse_trajectory(self.trajectory, box)
        t0 = time.time()
        time.sleep(duration_s)
        self.poll()
        out: dict[str, dict[str, float]] = {}
        truth = self.probe.since("truth", t0)
        for inst in box.instrument_names:
            poses = [
                p
                for p in self.probe.since("pose", t0)
                if p["inst"] == inst and p["status"] == "tracking"
            ]
            err = np.array(
                [
                    np.linalg.norm(
                        np.asarray(p["p_mm"])
                        - traj.tips_at((p["t_ns"] - self.epoch_ns) / 1e9)[inst]
                    )
                    for p in poses
                ]
            )
            tr = [t for t in truth if t["inst"] == inst]
            tr_err = np.array(
                [
                    np.linalg.norm(
                        np.asarray(t["p_mm"])
                        - traj.tips_at((t["t_ns"] - self.epoch_ns) / 1e9)[inst]
                    )
                    for t in tr
                ]
            )
            out[inst] = {
                "poses": len(poses),
                "median_mm": float(np.median(err)) if len(err) else float("nan"),
                "p95_mm": float(np.percentile(err, 95)) if len(err) else float("nan"),
                "max_mm": float(np.max(err)) if len(err) else float("nan"),
                "truth_samples": len(tr),
                "truth_vs_trajectory_max_mm": float(np.max(tr_err))
                if len(tr_err)
                else float("nan"),
                "rate_hz": len(poses) / duration_s,
            }
        return out

    def status(self) -> dict[str, Any]:
        """``portcas status --json`` run on the laptop with the laptop's zenoh settings."""
        argv = [str(self.lab.portcas_exec), "-q", "status", "--json", *self.zenoh_args]
        result = self.lab.run("laptop", argv, timeout_s=20.0)
        if not result.stdout.strip():
            raise ConfigError(
                f"portcas status printed nothing (code {result.returncode}): {result.stderr[-400:]}"
            )
        snap: dict[str, Any] = json.loads(result.stdout.strip().splitlines()[-1])
        return snap

    def kill(self, key: str) -> dict[str, Any]:
        """``kill -9`` service ``key`` (e.g. ``filter``, ``segmenter@cam1``); measure its recovery."""
        svc = self.services[key]
        baseline = self.camera_sets(1.0)
        t_kill = svc.kill9()
        t_start = svc.restarted_after(t_kill)
        if key == "virtualbox":
            self.wait_for(lambda: self.probe.since("truth", t_start), 15.0, "truth after restart")
            t_back = self.probe.since("truth", t_start)[0]["rx_ns"] / 1e9
        else:
            self.wait_for(
                lambda: self.back_to(baseline, t_start), 15.0, f"pipeline back after kill of {key}"
            )
            t_back = self.first_back(baseline, t_start)
        time.sleep(0.3)
        gaps = self.pose_gaps(t_kill - 0.5, t_back + 0.2)
        # The restarted node's liveliness token: process start + imports + session open.
        service = key.split("@", 1)[0]
        alive = [
            a["rx_ns"] / 1e9
            for a in self.probe.since("alive", t_start)
            if a["up"] and a["service"] == service and a["node_id"].startswith(f"{svc.host.name}-")
        ]
        t_alive = alive[0] if alive else float("nan")
        return {
            "service": key,
            "host": svc.host.name,
            "recovery_s": round(t_back - t_kill, 3),
            "restart_delay_s": round(t_start - t_kill, 3),
            "start_to_alive_s": round(t_alive - t_start, 3),
            "alive_to_output_s": round(t_back - t_alive, 3),
            "pose_gap_s": gaps,
            "lost_poses": self.missed(gaps),
        }

    def restart_router(self) -> dict[str, Any]:
        """``kill -9`` the router (systemd restarts it); everything must come back."""
        svc = self.services["router"]
        baseline = self.camera_sets(1.0)
        t_kill = svc.kill9()
        t_start = svc.restarted_after(t_kill)
        self.wait_for(
            lambda: self.back_to(baseline, t_start) and self.probe.since("truth", t_start),
            15.0,
            "pipeline back after router restart",
        )
        t_back = max(
            self.first_back(baseline, t_start), self.probe.since("truth", t_start)[0]["rx_ns"] / 1e9
        )
        markers = self.probe.since("markers", t_start)
        cams_back = {m["cam"]: m["rx_ns"] / 1e9 - t_kill for m in reversed(markers)}
        time.sleep(0.3)
        gaps = self.pose_gaps(t_kill - 0.5, t_back + 0.2)
        return {
            "recovery_s": round(t_back - t_kill, 3),
            "restart_delay_s": round(t_start - t_kill, 3),
            "markers_back_s": {c: round(v, 3) for c, v in sorted(cams_back.items())},
            "pose_gap_s": gaps,
            "lost_poses": self.missed(gaps),
        }

    def markers_lost(self, cam: str, t0_s: float, t1_s: float) -> dict[str, int]:
        """Markers of ``cam`` lost in transit in [t0, t1] from their sequence numbers."""
        seqs = [
            m["seq"]
            for m in self.probe.since("markers", t0_s)
            if m["cam"] == cam and m["rx_ns"] / 1e9 <= t1_s
        ]
        if len(seqs) < 2:
            return {"received": len(seqs), "lost": 0, "restarts": 0}
        lost = 0
        restarts = 0
        for a, b in itertools.pairwise(seqs):
            if b > a:
                lost += b - a - 1
            else:
                restarts += 1
        return {"received": len(seqs), "lost": lost, "restarts": restarts}

    def link_down_up(self, host: str, down_s: float = 5.0) -> dict[str, Any]:
        """Pull ``host``'s cable for ``down_s``; tracking must go on without its camera, then return."""
        cam = PHONES[host]
        baseline = self.camera_sets(1.0)
        t_down = time.time()
        self.lab.link(host, up=False)
        time.sleep(down_s)
        self.poll()
        window = [
            r for r in self.probe.since("raw", t_down + 0.5) if r["rx_ns"] / 1e9 < time.time()
        ]
        during = Counter((r["inst"], tuple(sorted(r["cameras"]))) for r in window)
        status_down = self.status()
        t_up = time.time()
        self.lab.link(host, up=True)
        self.wait_for(lambda: self.back_to(baseline, t_up), 20.0, f"{cam} back after link up")
        t_back = self.first_back(baseline, t_up)
        status_up = self.status()
        return {
            "host": host,
            "camera": cam,
            "down_s": down_s,
            "baseline": {k: list(v) for k, v in baseline.items()},
            "raw_during": {f"{i}:{'+'.join(c)}": n for (i, c), n in during.items()},
            "raw_rate_during_hz": {
                i: sum(n for (j, _c), n in during.items() if j == i) / max(down_s - 0.5, 0.1)
                for i in baseline
            },
            "with_camera_during": sum(n for (_i, c), n in during.items() if cam in c),
            "status_down": status_down,
            "status_up": status_up,
            "back_after_up_s": round(t_back - t_up, 3),
            "markers": self.markers_lost(cam, t_down - 0.5, t_back),
        }

    def relay_command(self, cmd: dict[str, Any]) -> dict[str, Any]:
        if self.relay is None or self.relay.stdin is None or self.relay.stdout is None:
            raise ConfigError("this lab has no fault relay")
        self.relay.stdin.write((json.dumps(cmd) + "\n").encode())
        self.relay.stdin.flush()
        reply: dict[str, Any] = json.loads(self.relay.stdout.readline())
        return reply

    def relay_fault(self, faults: dict[str, Any], duration_s: float) -> dict[str, Any]:
        """Apply ``faults`` to phone3's cable for ``duration_s``; measure what got through."""
        cam = PHONES[RELAYED_PHONE]
        baseline = self.camera_sets(1.0)
        before = self.relay_command({"stats": True})
        t0 = time.time()
        self.relay_command(faults)
        time.sleep(duration_s)
        t1 = time.time()
        self.relay_command({"delay_ms": 0, "jitter_ms": 0, "flap_period_s": 0, "flap_down_s": 0})
        after = self.relay_command({"stats": True})
        self.wait_for(
            lambda: self.back_to(baseline, t1), 20.0, "baseline after the link faults ended"
        )
        t_back = self.first_back(baseline, t1)
        lat = [
            (m["rx_ns"] - m["t_ns"]) / 1e6
            for m in self.probe.since("markers", t0)
            if m["cam"] == cam and m["rx_ns"] / 1e9 <= t1
        ]
        lat_other = [
            (m["rx_ns"] - m["t_ns"]) / 1e6
            for m in self.probe.since("markers", t0)
            if m["cam"] != cam and m["rx_ns"] / 1e9 <= t1
        ]
        raws = [r for r in self.probe.since("raw", t0) if r["rx_ns"] / 1e9 <= t1]
        poses = [p for p in self.probe.since("pose", t0) if p["rx_ns"] / 1e9 <= t1]
        tri = self._stats_of("triangulator")
        gaps = self.pose_gaps(t0, t1)
        return {
            "faults": faults,
            "duration_s": duration_s,
            "markers": self.markers_lost(cam, t0, t1),
            "marker_latency_ms": _summary(lat),
            "other_camera_latency_ms": _summary(lat_other),
            "raw_with_camera": sum(1 for r in raws if cam in r["cameras"]),
            "raw_total": len(raws),
            "pose_tracking_rate_hz": {
                i: sum(1 for p in poses if p["inst"] == i and p["status"] == "tracking")
                / duration_s
                for i in self.instruments()
            },
            "pose_gap_s": gaps,
            "lost_poses": self.missed(gaps),
            "relay": {
                k: after[k] - before[k]
                for k in ("connections", "cut", "down_events", "chunks")
                if k in after
            },
            "relay_max_hold_ms": after.get("max_hold_ms"),
            "back_after_clear_s": round(t_back - t1, 3),
            "triangulator_counters": tri.get("counters", {}),
        }

    def _stats_of(self, service: str) -> dict[str, Any]:
        with contextlib.suppress(ConfigError, json.JSONDecodeError):
            for box in self.status()["boxes"].values():
                for s in box["services"]:
                    if s["service"] == service:
                        return dict(s)
        return {}

    # ---------------------------------------------------------------- moving services
    def stop(self, key: str) -> None:
        self.services.pop(key).stop()

    def device_files(self) -> dict[str, dict[str, str]]:
        """sha256 of every installed file, per device (to show what a change touched)."""
        import hashlib

        out: dict[str, dict[str, str]] = {}
        for name, host in self.lab.hosts.items():
            files = sorted(
                p for p in host.root.rglob("*") if p.is_file() and not p.name.endswith(".bak")
            )
            out[name] = {
                str(p.relative_to(host.root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in files
            }
        return out

    def move_tracking(self, to_host: str) -> dict[str, Any]:
        """Stop the triangulator and filter where they run; install and start them on ``to_host``.

        Only ``to_host``'s installation changes (``portcas deploy install ... --add triangulator
        --add filter``); returns how long until the pipeline was back.
        """
        baseline = self.camera_sets(1.0)
        t0 = time.time()
        for key in ("triangulator", "filter"):
            self.stop(key)
        args = list(self.install_args[to_host])
        if to_host == "laptop":
            args += ["--add", "triangulator", "--add", "filter"]
        else:
            raise ConfigError(f"moving tracking to {to_host}: only the laptop is prepared for it")
        if self.zenoh != "scouting" and "--router" not in args:
            pass  # the laptop's services use its own router (tcp/127.0.0.1:7447)
        self.lab.install(to_host, *args)
        self.install_args[to_host] = args
        t_start = time.time()
        self.services["triangulator"] = self.lab.start(to_host, "portcas-triangulator.service")
        self.services["filter"] = self.lab.start(to_host, "portcas-filter.service")
        self.wait_for(lambda: self.back_to(baseline, t_start), 30.0, f"tracking back on {to_host}")
        return {
            "to": to_host,
            "stopped_at": t0,
            "back_after_start_s": round(self.first_back(baseline, t_start) - t_start, 3),
        }

    def close(self) -> None:
        self.lab.close()


def _summary(values: Iterable[float]) -> dict[str, float]:
    a = np.asarray(list(values), dtype=float)
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "median": round(float(np.median(a)), 2),
        "p95": round(float(np.percentile(a, 95)), 2),
        "max": round(float(a.max()), 2),
    }


def zenoh_args_for(mode: str) -> tuple[str, ...]:
    """The zenoh flags the installer writes into the env files for ``mode``."""
    if mode == "client":
        return ("--mode", "client", "--zenoh-config", "/etc/portcas/zenoh-client.json5")
    return ("--zenoh-config", f"/etc/portcas/zenoh-{mode}.json5")


def build(
    workdir: Path,
    zenoh: str = "client",
    trajectory: str = "static",
    relay: bool = True,
    tracking_host: str = "pi",
    start: bool = True,
) -> PipelineLab:
    """Create the five devices, install them, start every service and the probe.

    ``zenoh``: ``client`` (through the laptop's router) or ``scouting`` (no router, multicast, no
    endpoints). ``tracking_host`` is where the triangulator and filter are installed.
    """
    lab = Lab(workdir)
    try:
        lab.open()
        for name in ("laptop", "pi", *PHONES):
            lab.add_host(name)
        epoch_ns = time.time_ns()
        traj = f"--trajectory {trajectory} --epoch-ns {epoch_ns}"
        router = ["--router", lab.router_endpoint("laptop")] if zenoh != "scouting" else []
        zen = ["--zenoh", zenoh]
        laptop_add = ["--add", "virtualbox"]
        if tracking_host == "laptop":
            laptop_add += ["--add", "triangulator", "--add", "filter"]
        install_args = {
            "laptop": ["laptop", *zen, *laptop_add, "--args", f"virtualbox={traj}"],
            "pi": ["pi", *zen, *router],
        }
        relay_endpoint = f"tcp/{RELAY_ADDR}:{ROUTER_PORT}"
        for host, cam in PHONES.items():
            phone_router = router
            if relay and host == RELAYED_PHONE and zenoh != "scouting":
                phone_router = ["--router", relay_endpoint]
            install_args[host] = [
                "camera",
                "--camera",
                cam,
                "--source",
                "virtual",
                *zen,
                *phone_router,
                "--args",
                f"segmenter={traj}",
            ]
        for host, args in install_args.items():
            lab.install(host, *args)
        pl = PipelineLab(
            lab,
            epoch_ns,
            trajectory,
            ProbeLog(workdir / "probe.jsonl"),
            {},
            zenoh_args=zenoh_args_for(zenoh),
            zenoh=zenoh,
            install_args=install_args,
        )
        if relay and zenoh != "scouting":
            pl.relay = lab.exec_in_switch(
                [
                    sys.executable,
                    "-m",
                    "lab.faultrelay",
                    "--listen",
                    f"{RELAY_ADDR}:{ROUTER_PORT}",
                    "--upstream",
                    f"{lab.hosts['laptop'].addr}:{ROUTER_PORT}",
                ],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
            )
            assert_ready = json.loads(pl.relay.stdout.readline()) if pl.relay.stdout else {}
            if not assert_ready.get("ready"):
                raise ConfigError(f"fault relay did not start: {assert_ready}")
        if start:
            start_all(pl, tracking_host)
        return pl
    except BaseException:
        lab.close()
        raise


def start_all(pl: PipelineLab, tracking_host: str = "pi") -> None:
    lab = pl.lab
    if pl.zenoh != "scouting":
        pl.services["router"] = lab.start("laptop", "portcas-router.service")
    pl.services["virtualbox"] = lab.start("laptop", "portcas-virtualbox.service")
    pl.services["triangulator"] = lab.start(tracking_host, "portcas-triangulator.service")
    pl.services["filter"] = lab.start(tracking_host, "portcas-filter.service")
    for host, cam in PHONES.items():
        pl.services[f"segmenter@{cam}"] = lab.start(host, f"portcas-segmenter@{cam}.service")
    lab.spawn(
        "laptop",
        [sys.executable, "-m", "lab.probe", "--out", str(pl.probe.path), *pl.zenoh_args],
        "probe",
    )

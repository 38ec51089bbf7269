"""Classroom scale: N virtual boxes (3 cameras x 30 Hz of ``Markers`` each) through one router.

For each N a ``portcas router`` subprocess listens on a free loopback port; one publisher process
declares ``3 N`` publishers (``portcas/box-<i>/cam/cam<j>/markers``, staggered phases, the services'
own ``DROP`` congestion control) and one subscriber process declares one subscriber per box
(``wire.key_markers(box)``); its callback runs on zenoh's thread and only stamps the arrival, and
every sample is decoded with ``portcas.wire`` afterwards (rejections counted). Both join as zenoh
*clients*, so every message crosses the router. Latency = receive ``time.time_ns()`` minus the
message's ``t_pub_ns`` (one host, one clock).

Result (``portcas bench scale --json``)::

    {"boxes": [1, 10, 30], "loss": [...], "p99_ms": [...],
     "runs": [{"boxes", "cameras", "rate_hz", "seconds", "sent", "received", "loss",
               "msgs_per_s", "p50_ms", "p99_ms", "max_ms", "rejected"}, ...]}

``loss`` is the fraction of sent messages never received (per (box, camera) sequence numbers).
``mtls`` repeats the largest N with mutual TLS between the clients and the router. Each run notes
the host's load average: the p99 tail measures the host as much as zenoh when other work competes
for the cores. Targets: 30 boxes with 0 loss and p99 <= 20 ms on loopback.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lab.router import start_router
from portcas.session import free_port

log = logging.getLogger("portcas.bench.scale")

CAMERAS = 3
RATE_HZ = 30.0


def _box_id(i: int) -> str:
    return f"box-{i:03d}"


def _session(endpoint: str, config: Path | None = None) -> Any:
    from portcas.session import ZenohSettings, open_session

    return open_session(
        ZenohSettings(mode="client", connect=(endpoint,), config_file=config, require_router=True)
    )


# ---------------------------------------------------------------- worker processes


def _publisher(
    endpoint: str, n_boxes: int, seconds: float, rate_hz: float, config: Path | None = None
) -> dict[str, Any]:
    import zenoh

    from portcas import wire

    det = (
        wire.MarkerDetection("left", np.array([640.5, 360.25]), 52.0, 0.93),
        wire.MarkerDetection("right", np.array([300.0, 200.0]), 48.0, 0.91),
    )
    session = _session(endpoint, config)
    try:
        pubs = []
        for b in range(n_boxes):
            for c in range(CAMERAS):
                pubs.append(
                    (
                        _box_id(b),
                        f"cam{c}",
                        session.declare_publisher(
                            wire.key_markers(_box_id(b), f"cam{c}"),
                            encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("msgpack"),
                            congestion_control=zenoh.CongestionControl.DROP,
                            priority=zenoh.Priority.DATA,
                        ),
                    )
                )
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not all(
            p.matching_status.matching for _, _, p in pubs
        ):
            time.sleep(0.02)
        time.sleep(0.2)
        period = 1.0 / rate_hz
        n_frames = int(seconds * rate_hz)
        # staggered phases: camera k of all boxes spread over one frame period
        phase = np.arange(len(pubs)) * (period / len(pubs))
        events = sorted(
            (f * period + phase[i], i, f) for f in range(n_frames) for i in range(len(pubs))
        )
        sent = [0] * len(pubs)
        t0 = time.monotonic()
        late = 0.0
        for t_due, i, f in events:
            wait = t0 + t_due - time.monotonic()
            if wait > 0.0005:
                time.sleep(wait)
            elif wait < 0:
                late = max(late, -wait)
            box, cam, pub = pubs[i]
            now = time.time_ns()
            pub.put(wire.encode(wire.Markers(box, cam, now, f, 1280, 720, det, now)))
            sent[i] += 1
        elapsed = time.monotonic() - t0
        time.sleep(0.3)
        for _, _, p in pubs:
            p.undeclare()
    finally:
        session.close()
    return {"sent": sum(sent), "per_stream": sent, "elapsed_s": elapsed, "max_late_ms": late * 1e3}


def _subscriber(endpoint: str, n_boxes: int, config: Path | None = None) -> dict[str, Any]:
    import zenoh

    from portcas import wire
    from portcas.errors import WireFormatError

    seen: dict[tuple[str, str], set[int]] = {}
    lat_ns: list[int] = []
    rejected = [0]
    arrived: list[tuple[int, bytes]] = []

    def on_sample(sample: Any) -> None:
        # runs on zenoh's own thread (indirect=False): stamp and keep, decode afterwards
        arrived.append((time.time_ns(), sample.payload.to_bytes()))

    def account() -> None:
        for t_rx, payload in arrived:
            try:
                m = wire.decode(payload, wire.Markers)
            except WireFormatError:
                rejected[0] += 1
                continue
            seen.setdefault((m.box, m.cam), set()).add(m.seq)
            lat_ns.append(t_rx - m.t_pub_ns)

    session = _session(endpoint, config)
    try:
        subs = [
            session.declare_subscriber(
                wire.key_markers(_box_id(b)), zenoh.handlers.Callback(on_sample, indirect=False)
            )
            for b in range(n_boxes)
        ]
        print("ready", flush=True)
        sys.stdin.readline()  # the orchestrator says when the publisher is done
        time.sleep(0.3)
        for s in subs:
            s.undeclare()
    finally:
        session.close()
    account()  # list.append is atomic under the GIL; zenoh's threads are done after close()
    return {
        "received": sum(len(v) for v in seen.values()),
        "latency_ns": lat_ns,
        "rejected": rejected[0],
        "streams": len(seen),
    }


# ---------------------------------------------------------------- orchestration


def _tls_configs(tmp: Path, endpoint: str) -> tuple[Path, Path]:
    """mTLS router config and client config (certificates from ``portcas certs``), no ACL."""
    from deploy.security import render
    from portcas.commands.certs import DeviceSpec, make_certs

    d = tmp / "certs"
    make_certs(d, "bench CA", [DeviceSpec("router", "router"), DeviceSpec("bench", "laptop")], 2)
    router = tmp / "router.json5"
    router.write_text(
        json.dumps(
            {
                "mode": "router",
                "listen": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                "transport": {
                    "link": {
                        "tls": {
                            "root_ca_certificate": str(d / "ca.pem"),
                            "listen_certificate": str(d / "router.pem"),
                            "listen_private_key": str(d / "router.key"),
                            "enable_mtls": True,
                        }
                    }
                },
            }
        )
    )
    client = tmp / "client.json5"
    render(
        "peer-mtls-laptop.json5",
        client,
        CONNECT=endpoint,
        CA=str(d / "ca.pem"),
        CERT=str(d / "bench.pem"),
        KEY=str(d / "bench.key"),
    )
    return router, client


def run_one(
    n_boxes: int, seconds: float = 5.0, rate_hz: float = RATE_HZ, tls: bool = False
) -> dict[str, Any]:
    """One router, one publisher process, one subscriber process, ``n_boxes`` boxes.

    ``tls``: mutual TLS between the clients and the router (certificates made on the fly).
    """
    import os
    import tempfile

    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="portcas-scale-") as tmp:
        scheme = "tls" if tls else "tcp"
        endpoint = f"{scheme}/127.0.0.1:{free_port()}"
        router_cfg, client_cfg = _tls_configs(Path(tmp), endpoint) if tls else (None, None)
        me = [
            sys.executable,
            "-m",
            "benchmarks.scale",
            "--endpoint",
            endpoint,
            "--boxes",
            str(n_boxes),
        ]
        if client_cfg is not None:
            me += ["--zenoh-config", str(client_cfg)]
        with start_router(endpoint, router_cfg):
            sub = subprocess.Popen(
                [*me, "--worker", "sub"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
            )
            try:
                assert sub.stdout is not None and sub.stdin is not None
                if sub.stdout.readline().strip() != "ready":
                    raise RuntimeError("scale subscriber did not start")
                pub = subprocess.run(
                    [*me, "--worker", "pub", "--seconds", str(seconds), "--rate", str(rate_hz)],
                    capture_output=True,
                    text=True,
                    timeout=seconds + 60,
                    check=True,
                )
                sent = json.loads(pub.stdout)
                sub.stdin.write("stop\n")
                sub.stdin.flush()
                got = json.loads(sub.stdout.read())
                sub.wait(10)
            finally:
                if sub.poll() is None:
                    sub.kill()
                    sub.wait()
    lat_ms = np.asarray(got["latency_ns"], dtype=np.float64) / 1e6
    n_sent = int(sent["sent"])
    n_recv = int(got["received"])
    out = {
        "boxes": n_boxes,
        "transport": "mtls" if tls else "tcp",
        "cameras": n_boxes * CAMERAS,
        "rate_hz": rate_hz,
        "seconds": seconds,
        "sent": n_sent,
        "received": n_recv,
        "loss": round(1.0 - n_recv / n_sent, 6) if n_sent else 1.0,
        "msgs_per_s": round(n_recv / sent["elapsed_s"], 1),
        "p50_ms": round(float(np.percentile(lat_ms, 50)), 3) if lat_ms.size else None,
        "p99_ms": round(float(np.percentile(lat_ms, 99)), 3) if lat_ms.size else None,
        "max_ms": round(float(lat_ms.max()), 3) if lat_ms.size else None,
        "rejected": got["rejected"],
        "publisher_max_late_ms": round(sent["max_late_ms"], 3),
        # other processes on the host inflate the tail: the 1-minute load average, before/after
        "load_avg_1m": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "cpus": os.cpu_count(),
    }
    log.info("scale N=%d: %s", n_boxes, out)
    return out


def run(
    boxes: Sequence[int] = (1, 10, 30),
    seconds: float = 5.0,
    quick: bool = False,
    out_dir: Path | None = None,
    tls_too: bool = True,
) -> dict[str, Any]:
    """The scale table for each N in ``boxes`` over plain TCP (quick: 2 s per N), plus (``tls_too``)
    the largest N again over mutual TLS, as a shared-Wi-Fi deployment would run."""
    dur = 2.0 if quick else seconds
    runs = [run_one(int(n), dur) for n in boxes]
    secure = run_one(int(max(boxes)), dur, tls=True) if tls_too else None
    return {
        "boxes": [r["boxes"] for r in runs],
        "loss": [r["loss"] for r in runs],
        "p99_ms": [r["p99_ms"] for r in runs],
        "msgs_per_s": [r["msgs_per_s"] for r in runs],
        "runs": runs,
        "mtls": secure,
        "target": {"boxes": 30, "loss": 0.0, "p99_ms": 20.0},
        "meets_target": any(
            r["boxes"] >= 30 and r["loss"] == 0 and (r["p99_ms"] or 1e9) <= 20.0 for r in runs
        ),
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="scale benchmark worker (used by portcas bench scale)")
    p.add_argument("--worker", choices=("pub", "sub"))
    p.add_argument("--endpoint", default="tcp/127.0.0.1:7447")
    p.add_argument("--boxes", type=int, default=1)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--rate", type=float, default=RATE_HZ)
    p.add_argument("--zenoh-config", type=Path, default=None)
    p.add_argument("--tls", action="store_true", help="(orchestrator) run over mutual TLS")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.worker == "pub":
        print(
            json.dumps(
                _publisher(args.endpoint, args.boxes, args.seconds, args.rate, args.zenoh_config)
            )
        )
    elif args.worker == "sub":
        print(json.dumps(_subscriber(args.endpoint, args.boxes, args.zenoh_config)))
    else:
        print(json.dumps(run_one(args.boxes, args.seconds, args.rate, args.tls), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

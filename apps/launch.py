"""Start the pipeline's services as separate local processes (demo, benchmarks, tests).

Each service runs ``python -m apps.cli <service> ...`` exactly as a user or a systemd unit would.
Start every process before opening a zenoh session in the caller: never fork after zenoh.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from portcas.session import free_port, wait_accepting

log = logging.getLogger("portcas.launch")


@dataclass
class Pipeline:
    """A set of running service processes; stop() sends SIGTERM and waits, then kills."""

    endpoint: str
    epoch_ns: int
    procs: list[tuple[str, subprocess.Popen[bytes]]] = field(default_factory=list)

    def spawn(self, name: str, *argv: str, quiet: bool = True) -> subprocess.Popen[bytes]:
        cmd = [sys.executable, "-m", "apps.cli", *(["-q"] if quiet else []), *argv]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        log.info("starting %s: %s", name, " ".join(cmd))
        p = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL)
        self.procs.append((name, p))
        return p

    def spawn_router(self) -> subprocess.Popen[bytes]:
        """``portcas router`` on this pipeline's endpoint; returns once it accepts connections."""
        p = self.spawn("router", "router", "--listen", self.endpoint)
        if not wait_accepting(self.endpoint):
            raise RuntimeError(f"the router on {self.endpoint} did not start (see its log above)")
        return p

    def check(self, may_finish: tuple[str, ...] = ()) -> list[str]:
        """Raise if a service has stopped; return the ``may_finish`` services that ended cleanly.

        A scripted simulator ends by itself (exit 0) when its script does: that is a finished
        run, not a crash."""
        finished = []
        for name, p in self.procs:
            code = p.poll()
            if code is None:
                continue
            if code == 0 and name in may_finish:
                finished.append(name)
            else:
                raise RuntimeError(f"{name} exited with code {code}")
        return finished

    def stop(self, timeout_s: float = 5.0) -> None:
        """The services first, then the router they talk through (stopped together, a service
        still shutting down lost its clock exchange and warned of a missing router)."""
        services = [p for name, p in self.procs if name != "router"]
        routers = [p for name, p in self.procs if name == "router"]
        for group in (services, routers):
            for p in reversed(group):
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + timeout_s
            for p in group:
                try:
                    p.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()

    def __enter__(self) -> Pipeline:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_tracking(
    camera_ids: list[str] | tuple[str, ...],
    box: Path | None = None,
    trajectory: str = "reach",
    method: str = "lsq",
    port: int = 0,
    extra_segmenter_args: tuple[str, ...] = (),
    epoch_delay_s: float = 0.0,
) -> Pipeline:
    """Router, triangulator, filter, virtual-box truth and one virtual segmenter per camera.

    The trajectory's time zero is ``epoch_delay_s`` from now, so services that take a while to
    start (the simulator) can be ready when a scripted procedure begins.
    """
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    pipe = Pipeline(endpoint, time.time_ns() + int(epoch_delay_s * 1e9))
    box_args = ["--box", str(box)] if box else []
    z = ["--connect", endpoint]
    traj = ["--trajectory", trajectory, "--epoch-ns", str(pipe.epoch_ns)]
    try:
        pipe.spawn_router()
        pipe.spawn("triangulator", "triangulator", *box_args, "--method", method, *z)
        pipe.spawn("filter", "filter", *box_args, *z)
        pipe.spawn("virtualbox", "virtualbox", *box_args, *traj, *z)
        for cam in camera_ids:
            pipe.spawn(
                f"segmenter {cam}",
                "segmenter",
                "--camera",
                cam,
                "--source",
                "virtual",
                *box_args,
                *traj,
                *extra_segmenter_args,
                *z,
            )
    except BaseException:
        pipe.stop()
        raise
    return pipe

"""A local zenoh router for tests and benchmarks, started once and waited for properly.

``start_router()`` runs ``portcas router`` as its own process (as a user or a systemd unit would)
on a free loopback port and returns once the port accepts connections; ``router_in_process()``
opens one inside the caller (cheaper, for tests that only need a hub). Both use multicast
scouting off and explicit ``tcp/127.0.0.1`` endpoints.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from portcas.session import free_port, wait_accepting

PORTCAS = (sys.executable, "-m", "apps.cli")


@dataclass
class Router:
    endpoint: str
    proc: subprocess.Popen[bytes]

    def stop(self, timeout_s: float = 5.0) -> None:
        stop_process(self.proc, timeout_s)


def stop_process(proc: subprocess.Popen[Any], timeout_s: float = 5.0) -> int | None:
    """SIGTERM ``proc`` (as systemd stops a unit); its exit code if it ends within ``timeout_s``,
    else it is killed and the result is None. Already ended: its exit code."""
    if proc.poll() is None:
        proc.terminate()
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return None
    return proc.returncode


def stop_processes(procs: list[subprocess.Popen[Any]], timeout_s: float = 5.0) -> None:
    """SIGTERM every process (the last started first), then wait for each; kill stragglers."""
    for p in reversed(procs):
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def portcas_status(*args: str, timeout_s: float = 60.0) -> dict[str, Any]:
    """``portcas status --json ARGS`` run as a user would; its JSON report (exit 0 or 1: 1 only
    says that something is unhealthy)."""
    r = subprocess.run(
        [*PORTCAS, "-q", "status", "--json", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    assert r.returncode in (0, 1), r.stderr
    report: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return report


@contextlib.contextmanager
def running_processes(timeout_s: float = 5.0) -> Iterator[list[subprocess.Popen[Any]]]:
    """A list to append started processes to; every one is stopped (``stop_processes``) on exit."""
    procs: list[subprocess.Popen[Any]] = []
    try:
        yield procs
    finally:
        stop_processes(procs, timeout_s)


@contextlib.contextmanager
def start_router(
    endpoint: str | None = None,
    config: Path | None = None,
    env: dict[str, str] | None = None,
    timeout_s: float = 20.0,
    quiet: bool = True,
) -> Iterator[Router]:
    """``portcas router`` on ``endpoint`` (default: a free loopback port) or with a zenoh JSON5
    ``config`` (TLS, ACL; ``endpoint`` then names the port it listens on); stopped on exit."""
    endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
    args = ["--listen", endpoint] if config is None else ["--zenoh-config", str(config)]
    # stderr to a file, not a pipe: a pipe nobody reads would stall a chatty router
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            [*PORTCAS, *(["-q"] if quiet else []), "router", *args],
            env=env,
            stdin=subprocess.DEVNULL,
            stderr=err,
        )
        router = Router(endpoint, proc)
        try:
            if not wait_accepting(endpoint, timeout_s):
                router.stop()
                err.seek(0)
                text = err.read().decode(errors="replace").strip()
                raise RuntimeError(f"router on {endpoint} did not accept connections: {text}")
            yield router
        finally:
            router.stop()


@contextlib.contextmanager
def router_in_process(endpoint: str | None = None) -> Iterator[tuple[str, Any]]:
    """A zenoh router session in this process; yields ``(endpoint, session)``."""
    import zenoh

    endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        yield endpoint, session

"""A LAN of emulated PortCAS devices made of Linux namespaces, for multi-host tests and benchmarks.

Each device ("host") is a container built from namespaces, with no container engine:

- its own network namespace with one interface ``eth0`` and its own address on a bridge (the
  bridge lives in a separate "switch" namespace, so nothing touches the machine's own network),
  ``lo`` up;
- for each service: its own PID, mount and UTS namespaces (``unshare --pid --mount --uts --fork
  --mount-proc``), the device's own ``/etc/portcas`` bind-mounted over ``/etc/portcas`` and its
  hostname set, so ``portcas status`` shows which device a service runs on; a small shell init
  is PID 1 and the service its child (as under systemd, the service is not PID 1), with the
  unit's ``NoNewPrivileges=`` (``setpriv --no-new-privs``) and ``MemoryDenyWriteExecute=``
  (``lab/mdwe_exec.py``) applied.

A device's files come from the real installer (``portcas deploy install --prefix <root>``) and
each service runs with exactly the argv and environment systemd would give it, read from the
installed unit and its ``EnvironmentFile`` (``deploy.units``). A supervisor thread restarts an
exited service after the unit's ``RestartSec`` (``Restart=always``), like systemd.

Needs root, ``ip`` (iproute2) and ``unshare`` (util-linux). ``Lab.close()`` kills every process
it started and deletes every namespace it made; namespaces left behind by a crashed run (named
after a PID that no longer exists) are removed by the next ``Lab``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from deploy.units import ServiceCommand, service_command
from portcas.errors import ConfigError

log = logging.getLogger("portcas.netlab")

NS_PREFIX = "pcl"
ETC_PORTCAS = Path("/etc/portcas")
SUBNET = "10.77.0"
ROUTER_PORT = 7447
RELAY_ADDR = f"{SUBNET}.254"
# PID 1 of each service's PID namespace: a tiny init that mounts the device's /etc/portcas, sets
# the hostname, runs the service as its child and passes SIGTERM on (a namespace's PID 1 ignores
# signals it has no handler for, so the service itself must not be PID 1 or an early SIGTERM
# would be lost), then exits with the service's status.
_INIT_SCRIPT = """\
mount --bind "$1" /etc/portcas && hostname "$2" && shift 2 || exit 1
"$@" &
child=$!
trap 'kill -TERM $child 2>/dev/null' TERM INT
rc=0
while kill -0 $child 2>/dev/null; do wait $child; rc=$?; done
exit $rc
"""
BASE_ENV = {
    "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
    "LANG": "C.UTF-8",
}


def unavailable_reason() -> str | None:
    """Why a lab cannot run here (``None`` when it can)."""
    if os.geteuid() != 0:
        return "network-namespace tests need root (ip netns, unshare); run them as root"
    for tool in ("ip", "unshare", "mount"):
        if shutil.which(tool) is None:
            return f"{tool} not found; install iproute2 / util-linux"
    probe = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=False)
    if probe.returncode != 0:
        return f"ip netns unavailable: {probe.stderr.strip()}"
    # Listing works in containers that may not create namespaces: try one for real.
    name = f"{NS_PREFIX}probe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True, check=False)
    if made.returncode != 0:
        return f"cannot create a network namespace here: {made.stderr.strip()}"
    try:
        pid_ns = subprocess.run(
            ["ip", "netns", "exec", name, "unshare", "--pid", "--mount", "--fork", "true"],
            capture_output=True,
            text=True,
            check=False,
            timeout=20,
        )
        if pid_ns.returncode != 0:
            return f"cannot create PID and mount namespaces here: {pid_ns.stderr.strip()}"
    finally:
        subprocess.run(["ip", "netns", "delete", name], capture_output=True, check=False)
    return None


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(list(argv), capture_output=True, text=True, check=False)
    if check and result.returncode != 0:
        raise ConfigError(f"{' '.join(argv)} failed ({result.returncode}): {result.stderr.strip()}")
    return result


def remove_stale_namespaces() -> list[str]:
    """Delete lab namespaces whose creating process is gone (a crashed earlier run)."""
    removed = []
    listing = _run("ip", "netns", "list", check=False).stdout
    for line in listing.splitlines():
        name = line.split()[0] if line.split() else ""
        if not name.startswith(NS_PREFIX) or "-" not in name:
            continue
        pid_text = name[len(NS_PREFIX) :].split("-", 1)[0].split("x", 1)[0]
        if pid_text.isdigit() and not Path(f"/proc/{pid_text}").exists():
            _kill_namespace_processes(name)
            _run("ip", "netns", "del", name, check=False)
            removed.append(name)
    return removed


def _kill_namespace_processes(ns: str) -> None:
    pids = _run("ip", "netns", "pids", ns, check=False).stdout.split()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)


def _protections(cmd: ServiceCommand) -> list[str]:
    """Command prefix applying the unit's ``NoNewPrivileges=`` and ``MemoryDenyWriteExecute=``."""
    prefix: list[str] = []
    if cmd.no_new_privileges:
        prefix += ["setpriv", "--no-new-privs"]
    if cmd.memory_deny_write_execute:
        prefix += [sys.executable, "-S", str(Path(__file__).with_name("mdwe_exec.py"))]
    return prefix


def _children(pid: int) -> list[int]:
    with contextlib.suppress(FileNotFoundError, ProcessLookupError):
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    return []


def _term_then_kill(
    proc: subprocess.Popen[bytes], term: Callable[[], None], timeout_s: float
) -> None:
    """``term()`` (SIGTERM to whom it concerns), then SIGKILL to the group after ``timeout_s``."""
    with contextlib.suppress(ConfigError, ProcessLookupError):
        term()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.kill()
        proc.wait()


@dataclass
class Host:
    """One emulated device: its namespace, address and filesystem root (the install prefix)."""

    name: str
    ns: str
    addr: str
    port: str  # its cable's end on the switch
    root: Path

    @property
    def etc(self) -> Path:
        return self.root / "etc" / "portcas"

    @property
    def unit_dir(self) -> Path:
        return self.root / "etc" / "systemd" / "system"


@dataclass
class Exit:
    t_s: float
    returncode: int


@dataclass
class Service:
    """A unit running on a host under a systemd-like supervisor (``Restart=always``)."""

    host: Host
    command: ServiceCommand
    log_path: Path
    wrap: list[str]
    proc: subprocess.Popen[bytes] | None = None
    starts: list[float] = field(default_factory=list)
    exits: list[Exit] = field(default_factory=list)
    _stopping: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def name(self) -> str:
        return f"{self.command.unit}@{self.host.name}"

    def start(self) -> Service:
        self._thread = threading.Thread(target=self._supervise, name=self.name, daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 5.0
        while not self.starts and time.monotonic() < deadline:
            time.sleep(0.01)
        return self

    def _supervise(self) -> None:
        with self.log_path.open("ab") as logf:
            while not self._stopping.is_set():
                env = dict(BASE_ENV, **self.command.environment)
                with self._lock:
                    if self._stopping.is_set():
                        break
                    logf.write(
                        f"--- start {time.time():.3f}: {' '.join(self.command.argv)}\n".encode()
                    )
                    logf.flush()
                    self.proc = subprocess.Popen(
                        [*self.wrap, *self.command.argv],
                        stdin=subprocess.DEVNULL,
                        stdout=logf,
                        stderr=subprocess.STDOUT,
                        env=env,
                        start_new_session=True,
                    )
                    self.starts.append(time.time())
                rc = self.proc.wait()
                self.exits.append(Exit(time.time(), rc))
                logf.write(f"--- exit {time.time():.3f}: code {rc}\n".encode())
                logf.flush()
                if self.command.restart not in ("always", "on-failure") or (
                    self.command.restart == "on-failure" and rc == 0
                ):
                    break
                if self._stopping.wait(self.command.restart_sec_s):
                    break

    def main_pid(self, timeout_s: float = 3.0) -> int:
        """Host PID of the service process (the child of its PID namespace's init)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            proc = self.proc
            if proc is not None and proc.poll() is None:
                init = _children(proc.pid)  # unshare -> the namespace's init (sh)
                service = _children(init[0]) if init else []
                if service:
                    return service[0]
            time.sleep(0.02)
        raise ConfigError(f"{self.name}: no running process found")

    def kill9(self) -> float:
        """``kill -9`` the service; returns the wall-clock time of the kill."""
        pid = self.main_pid()
        t = time.time()
        os.kill(pid, signal.SIGKILL)
        return t

    def restarted_after(self, t_s: float, timeout_s: float = 10.0) -> float:
        """Wall-clock start time of the first start after ``t_s`` (waits for it)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            later = [s for s in self.starts if s > t_s]
            if later:
                return later[0]
            time.sleep(0.02)
        raise ConfigError(f"{self.name} did not restart within {timeout_s} s of {t_s}")

    def stop(self, timeout_s: float = 5.0) -> None:
        """Like ``systemctl stop``: SIGTERM, then SIGKILL after ``timeout_s``; no restart."""
        with self._lock:
            self._stopping.set()
        proc = self.proc
        if proc is not None and proc.poll() is None:
            _term_then_kill(proc, lambda: os.kill(self.main_pid(0.5), signal.SIGTERM), timeout_s)
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


class Lab:
    """Hosts on one bridge. Use as a context manager; ``close()`` always cleans up."""

    def __init__(self, workdir: Path, portcas_exec: Path | None = None) -> None:
        self.workdir = workdir
        self.portcas_exec = portcas_exec or Path(sys.executable).parent / "portcas"
        self.run_id = f"{NS_PREFIX}{os.getpid()}x{os.urandom(2).hex()}"
        self.switch = f"{self.run_id}-sw"
        self.hosts: dict[str, Host] = {}
        self.services: list[Service] = []
        self.procs: list[subprocess.Popen[bytes]] = []
        self._namespaces: list[str] = []

    # ---------------------------------------------------------------- topology
    def __enter__(self) -> Lab:
        try:
            self.open()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        reason = unavailable_reason()
        if reason:
            raise ConfigError(reason)
        for name in remove_stale_namespaces():
            log.info("removed stale namespace %s", name)
        # An empty mount point for each device's own directory (left in place: other labs may use it).
        ETC_PORTCAS.mkdir(parents=True, exist_ok=True)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._add_ns(self.switch)
        sw = ["ip", "-n", self.switch]
        _run(*sw, "link", "set", "lo", "up")
        _run(*sw, "link", "add", "br0", "type", "bridge")
        _run(*sw, "link", "set", "br0", "up")
        # The switch itself has an address too: the fault relay listens on it.
        _run(*sw, "addr", "add", f"{RELAY_ADDR}/24", "dev", "br0")

    def _add_ns(self, ns: str) -> None:
        _run("ip", "netns", "add", ns)
        self._namespaces.append(ns)

    def add_host(self, name: str) -> Host:
        """A new device on the bridge with address 10.77.0.<n> (n = 2, 3, ...)."""
        if name in self.hosts:
            raise ConfigError(f"host {name!r} exists already")
        n = len(self.hosts) + 2
        ns = f"{self.run_id}-{name}"
        port = f"p{n}"
        self._add_ns(ns)
        _run(
            "ip",
            "-n",
            self.switch,
            "link",
            "add",
            port,
            "type",
            "veth",
            "peer",
            "name",
            "eth0",
            "netns",
            ns,
        )
        _run("ip", "-n", self.switch, "link", "set", port, "master", "br0")
        _run("ip", "-n", self.switch, "link", "set", port, "up")
        addr = f"{SUBNET}.{n}"
        h = ["ip", "-n", ns]
        _run(*h, "link", "set", "lo", "up")
        _run(*h, "addr", "add", f"{addr}/24", "dev", "eth0")
        _run(*h, "link", "set", "eth0", "up")
        # Multicast (zenoh scouting) leaves through the LAN interface.
        _run(*h, "route", "add", "224.0.0.0/4", "dev", "eth0")
        host = Host(name, ns, addr, port, self.workdir / "hosts" / name)
        host.etc.mkdir(parents=True, exist_ok=True)
        self.hosts[name] = host
        return host

    def router_endpoint(self, host: str) -> str:
        return f"tcp/{self.hosts[host].addr}:{ROUTER_PORT}"

    def link(self, host: str, up: bool) -> None:
        """Pull (or plug back) the device's cable: its switch port goes down (up)."""
        _run("ip", "-n", self.switch, "link", "set", self.hosts[host].port, "up" if up else "down")

    # ---------------------------------------------------------------- installing and running
    def install(self, host: str, role: str, *args: str) -> dict[str, object]:
        """Run ``portcas deploy install --role ROLE --prefix <host root>`` for a device."""
        h = self.hosts[host]
        cmd = [
            str(self.portcas_exec),
            "-q",
            "deploy",
            "install",
            "--role",
            role,
            "--prefix",
            str(h.root),
            "--exec",
            str(self.portcas_exec),
            "--json",
            *args,
        ]
        result = _run(*cmd)
        out: dict[str, object] = json.loads(result.stdout)
        return out

    def _wrap(self, host: Host, hostname: str | None = None) -> list[str]:
        script = _INIT_SCRIPT
        return [
            "ip",
            "netns",
            "exec",
            host.ns,
            "unshare",
            "--pid",
            "--mount",
            "--uts",
            "--fork",
            "--mount-proc",
            "--propagation",
            "private",
            "sh",
            "-c",
            script,
            "sh",
            str(host.etc),
            hostname or host.name,
        ]

    def command(self, host: str, unit: str) -> ServiceCommand:
        """What systemd on ``host`` would run for ``unit`` (``portcas-segmenter@cam0.service``)."""
        h = self.hosts[host]
        instance = ""
        file_name = unit
        if "@" in unit:
            base, rest = unit.split("@", 1)
            instance = rest.rsplit(".", 1)[0]
            file_name = f"{base}@.service"
        path = h.unit_dir / file_name
        if not path.exists():
            raise ConfigError(f"{host}: unit {unit} is not installed ({path} missing)")
        return service_command(path, h.root, instance)

    def start(self, host: str, unit: str) -> Service:
        """Start ``unit`` on ``host`` under the supervisor (like ``systemctl start``)."""
        h = self.hosts[host]
        cmd = self.command(host, unit)
        logs = self.workdir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        svc = Service(h, cmd, logs / f"{host}-{cmd.unit}.log", [*self._wrap(h), *_protections(cmd)])
        self.services.append(svc)
        return svc.start()

    def spawn(self, host: str, argv: Sequence[str], log_name: str) -> subprocess.Popen[bytes]:
        """A one-off process on ``host`` (probes, ``portcas status``); stopped by ``close()``."""
        h = self.hosts[host]
        logs = self.workdir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        with (logs / f"{host}-{log_name}.log").open("ab") as logf:
            p = subprocess.Popen(
                [*self._wrap(h), *argv],
                stdin=subprocess.DEVNULL,
                stdout=logf,
                stderr=subprocess.STDOUT,
                env=dict(os.environ),
                start_new_session=True,
            )
        self.procs.append(p)
        return p

    def stop_process(self, p: subprocess.Popen[bytes], timeout_s: float = 5.0) -> int:
        """SIGTERM a process from ``spawn`` (its whole group: unshare ignores SIGTERM), then SIGKILL."""
        if p.poll() is None:
            _term_then_kill(p, lambda: os.killpg(p.pid, signal.SIGTERM), timeout_s)
        return int(p.returncode)

    def run(
        self, host: str, argv: Sequence[str], timeout_s: float = 30.0
    ) -> subprocess.CompletedProcess[str]:
        """Run a command on ``host`` to completion and capture its output."""
        h = self.hosts[host]
        return subprocess.run(
            [*self._wrap(h), *argv],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            env=dict(os.environ),
            check=False,
        )

    def exec_in_switch(self, argv: Sequence[str], **popen: object) -> subprocess.Popen[bytes]:
        """A process in the switch namespace (the fault relay)."""
        p: subprocess.Popen[bytes] = subprocess.Popen(
            ["ip", "netns", "exec", self.switch, *argv], start_new_session=True, **popen
        )  # type: ignore[call-overload]
        self.procs.append(p)
        return p

    def find(self, host: str, unit_prefix: str) -> Service:
        for svc in self.services:
            if (
                svc.host.name == host
                and svc.command.unit.startswith(unit_prefix)
                and not svc._stopping.is_set()
            ):
                return svc
        raise ConfigError(f"no running {unit_prefix} on {host}")

    # ---------------------------------------------------------------- cleanup
    def close(self) -> None:
        for svc in reversed(self.services):
            try:
                svc.stop(timeout_s=3.0)
            except (OSError, subprocess.SubprocessError) as exc:
                log.warning("stopping %s: %s", svc.name, exc)
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.kill()
                p.wait(timeout=3.0)
            for stream in (p.stdin, p.stdout, p.stderr):
                if stream is not None:
                    stream.close()
        for ns in reversed(self._namespaces):
            _kill_namespace_processes(ns)
            _run("ip", "netns", "del", ns, check=False)
        self._namespaces.clear()

    def namespaces(self) -> list[str]:
        return list(self._namespaces)

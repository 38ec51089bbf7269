"""Put PortCAS's systemd units and configuration onto a device.

``plan(options)`` is pure: it returns every file to write (path on the device, text, mode) for a
role; ``apply(plan, options)`` writes them under ``options.prefix`` (``/`` on a real device) and
creates the service user when installing for real. Layout on the device::

    /etc/systemd/system/portcas-<service>.service     units (segmenters: portcas-segmenter@.service)
    /etc/portcas/box.toml                            the box file (kept if already there)
    /etc/portcas/zenoh-router.json5                  router config (laptop)
    /etc/portcas/zenoh-client.json5                  services: everything through the router (default)
    /etc/portcas/zenoh-peer.json5                    services: meshed peers that also join the router
    /etc/portcas/zenoh-scouting.json5                services: find each other by multicast, no router
    /etc/portcas/<service>.env, segmenter-<cam>.env  each unit's settings (EnvironmentFile=)

Roles: ``laptop`` = router + simulator, ``pi`` = triangulator + filter, ``camera`` = segmenters
only; ``--camera ID --source URI`` adds a segmenter on any role and ``--add SERVICE`` moves any
other service onto the device (e.g. the triangulator and filter onto the laptop).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from portcas.errors import ConfigError

ROLES: dict[str, tuple[str, ...]] = {
    "laptop": ("router", "simulator"),
    "pi": ("triangulator", "filter"),
    "camera": (),
}
SERVICES = ("router", "triangulator", "filter", "simulator", "virtualbox", "segmenter")
# Services that read the box file; the rest need none.
BOX_SERVICES = ("triangulator", "filter", "simulator", "virtualbox", "segmenter")
ETC = Path("/etc/portcas")
UNIT_DIR = Path("/etc/systemd/system")
DATA_DIR = Path(__file__).resolve().parent
DEFAULT_USER = "portcas"
LOCAL_ROUTER = "tcp/127.0.0.1:7447"
# How services join the network: through the router (client), meshed peers plus the router
# (peer), or multicast scouting without any endpoint (scouting).
ZENOH_MODES = ("client", "peer", "scouting")
_CAMERA_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


@dataclass(frozen=True)
class InstallOptions:
    """Validated install request (built once from the command line)."""

    role: str
    prefix: Path = Path("/")
    portcas_exec: Path = Path("/opt/portcas/bin/portcas")
    user: str = DEFAULT_USER
    router: str | None = None
    cameras: tuple[tuple[str, str], ...] = ()
    add: tuple[str, ...] = ()
    box_file: Path | None = None
    box_id: str | None = None
    zenoh: str | None = None
    zenoh_file: Path | None = None
    extra_args: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ConfigError(f"--role {self.role!r}; expected one of {', '.join(ROLES)}")
        for svc in self.add:
            if svc not in SERVICES or svc == "segmenter":
                raise ConfigError(
                    f"--add {svc!r}; expected one of "
                    f"{', '.join(s for s in SERVICES if s != 'segmenter')} (segmenters: --camera/--source)"
                )
        for cam, source in self.cameras:
            if not _CAMERA_RE.match(cam):
                raise ConfigError(f"--camera {cam!r}: use 1-32 letters, digits, '-' or '_'")
            if not source or any(ch.isspace() for ch in source):
                raise ConfigError(
                    f"--source {source!r} for camera {cam}: expected a URI without spaces"
                )
        if self.role == "camera" and not self.cameras:
            raise ConfigError("--role camera needs at least one --camera ID --source URI pair")
        if self.router is not None and "/" not in self.router:
            raise ConfigError(
                f"--router {self.router!r}; expected an endpoint like tcp/192.168.1.10:7447"
            )
        if self.zenoh is not None and self.zenoh not in ZENOH_MODES:
            raise ConfigError(f"--zenoh {self.zenoh!r}; expected one of {', '.join(ZENOH_MODES)}")
        if (
            self.zenoh in ("client", "peer")
            and self.router is None
            and "router" not in self.services
        ):
            raise ConfigError(
                f"--zenoh {self.zenoh} needs --router ENDPOINT (no router on this device)"
            )
        if self.zenoh_file is not None and not self.zenoh_file.is_file():
            raise ConfigError(f"--zenoh-file {self.zenoh_file}: no such file")
        if self.zenoh_file is not None and self.zenoh not in (None, "client"):
            raise ConfigError("--zenoh-file replaces the client config; use it with --zenoh client")
        if not self.portcas_exec.is_absolute():
            raise ConfigError(f"--exec {self.portcas_exec}: systemd needs an absolute path")
        if not re.match(r"^[a-z_][a-z0-9_-]{0,31}$", self.user):
            raise ConfigError(f"--user {self.user!r}: not a valid system user name")

    @property
    def services(self) -> tuple[str, ...]:
        """Services installed on the device, segmenters excluded."""
        out = list(ROLES[self.role])
        out += [s for s in self.add if s not in out]
        return tuple(out)


@dataclass(frozen=True)
class PlannedFile:
    """One file to put on the device: ``path`` as the device sees it."""

    path: Path
    text: str
    mode: int = 0o644
    keep_existing: bool = False
    group_readable_by_user: bool = False


def _template(name: str) -> str:
    path = DATA_DIR / name
    if not path.exists():
        raise ConfigError(f"{path}: deploy data file missing; reinstall portcas")
    return path.read_text()


def _unit_text(service: str, opts: InstallOptions) -> str:
    name = "portcas-segmenter@.service" if service == "segmenter" else f"portcas-{service}.service"
    return (
        _template(f"systemd/{name}")
        .replace("@PORTCAS@", str(opts.portcas_exec))
        .replace("@USER@", opts.user)
    )


def router_endpoint(opts: InstallOptions) -> str | None:
    """The router services connect to: ``--router``, the local one on a router host, else none."""
    if opts.router is not None:
        return opts.router
    if "router" in opts.services:
        return LOCAL_ROUTER
    return None


def zenoh_mode(opts: InstallOptions) -> str:
    """``--zenoh``, else client mode when a router is known, else multicast scouting."""
    if opts.zenoh is not None:
        return opts.zenoh
    if opts.zenoh_file is not None:
        return "client"
    return "client" if router_endpoint(opts) is not None else "scouting"


def _zenoh_args(opts: InstallOptions) -> str:
    mode = zenoh_mode(opts)
    if mode == "client":
        # The command line's --mode wins over the file's (portcas.session.build_config).
        return f"--mode client --zenoh-config {ETC / 'zenoh-client.json5'}"
    return f"--zenoh-config {ETC / f'zenoh-{mode}.json5'}"


def _box_args(opts: InstallOptions, service: str) -> str:
    if service not in BOX_SERVICES:
        return ""
    if service == "segmenter" and opts.role == "camera" and opts.box_file is None:
        # A phone needs no local config: it asks the triangulator for the box file.
        return f"--box-id {opts.box_id}" if opts.box_id else ""
    return f"--box {ETC / 'box.toml'}"


def _env_text(title: str, values: dict[str, str]) -> str:
    lines = [
        f"# {title}",
        "# Read by systemd (EnvironmentFile=); edit and `systemctl restart` the unit.",
    ]
    lines += [f"{k}={v}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def _default_box_text() -> str:
    from portcas.box import default_box_path

    return default_box_path().read_text()


def plan(opts: InstallOptions) -> list[PlannedFile]:
    """Every file the install writes, in order (pure apart from reading templates)."""
    files: list[PlannedFile] = []
    services = opts.services
    for svc in services:
        files.append(PlannedFile(UNIT_DIR / f"portcas-{svc}.service", _unit_text(svc, opts)))
    if opts.cameras:
        files.append(
            PlannedFile(UNIT_DIR / "portcas-segmenter@.service", _unit_text("segmenter", opts))
        )
    needs_box = any(s in BOX_SERVICES for s in services) or (opts.cameras and opts.role != "camera")
    if needs_box or opts.box_file is not None:
        text = opts.box_file.read_text() if opts.box_file is not None else _default_box_text()
        files.append(
            PlannedFile(ETC / "box.toml", text, 0o644, keep_existing=opts.box_file is None)
        )
    if "router" in services:
        files.append(
            PlannedFile(
                ETC / "zenoh-router.json5", _template("zenoh/router.json5"), 0o640, False, True
            )
        )
    endpoint = router_endpoint(opts) or LOCAL_ROUTER
    for name in ("client", "peer"):
        text = _template(f"zenoh/{name}.json5").replace("@ROUTER@", endpoint)
        if name == "client" and opts.zenoh_file is not None:
            text = (
                opts.zenoh_file.read_text()
            )  # e.g. a TLS / credentials config from deploy/security
        files.append(PlannedFile(ETC / f"zenoh-{name}.json5", text, 0o640, False, True))
    files.append(
        PlannedFile(
            ETC / "zenoh-scouting.json5", _template("zenoh/scouting.json5"), 0o640, False, True
        )
    )
    zenoh = _zenoh_args(opts)
    for svc in services:
        values: dict[str, str] = {}
        if svc == "router":
            values["PORTCAS_ZENOH"] = f"--zenoh-config {ETC / 'zenoh-router.json5'}"
        else:
            values["PORTCAS_BOX"] = _box_args(opts, svc)
            values["PORTCAS_ZENOH"] = zenoh
        values["PORTCAS_ARGS"] = opts.extra_args.get(svc, "")
        files.append(
            PlannedFile(
                ETC / f"{svc}.env",
                _env_text(f"PortCAS {svc} (portcas-{svc}.service)", values),
                0o640,
                False,
                True,
            )
        )
    for cam, source in opts.cameras:
        values = {
            "PORTCAS_SOURCE": source,
            "PORTCAS_BOX": _box_args(opts, "segmenter"),
            "PORTCAS_ZENOH": zenoh,
            "PORTCAS_ARGS": opts.extra_args.get(
                f"segmenter@{cam}", opts.extra_args.get("segmenter", "")
            ),
        }
        title = f"PortCAS segmenter for camera {cam} (portcas-segmenter@{cam}.service)"
        files.append(
            PlannedFile(ETC / f"segmenter-{cam}.env", _env_text(title, values), 0o640, False, True)
        )
    return files


def unit_names(opts: InstallOptions) -> list[str]:
    """The unit (instance) names to enable for this install."""
    names = [f"portcas-{s}.service" for s in opts.services]
    names += [f"portcas-segmenter@{cam}.service" for cam, _ in opts.cameras]
    return names


def _target(prefix: Path, path: Path) -> Path:
    return prefix / path.relative_to("/")


def _ensure_user(user: str) -> str:
    import pwd

    try:
        pwd.getpwnam(user)
        return f"system user {user} exists"
    except KeyError:
        pass
    useradd = shutil.which("useradd") or "/usr/sbin/useradd"
    cmd = [
        useradd,
        "--system",
        "--user-group",
        "--no-create-home",
        "--home-dir",
        "/nonexistent",
        "--shell",
        "/usr/sbin/nologin",
        "--comment",
        "PortCAS services",
        user,
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise ConfigError(
            f"useradd {user} failed: {result.stderr.strip()}; create the user by hand"
        )
    return f"created system user {user}"


def apply(files: list[PlannedFile], opts: InstallOptions, dry_run: bool = False) -> list[str]:
    """Write ``files`` under ``opts.prefix``; returns one line per action taken (or planned)."""
    actions: list[str] = []
    real = opts.prefix.resolve() == Path("/")
    if real and os.geteuid() == 0:
        actions.append(
            f"would ensure system user {opts.user}" if dry_run else _ensure_user(opts.user)
        )
    elif real:
        actions.append(
            f"not root: create the system user yourself (useradd --system --user-group {opts.user})"
        )
    gid = None
    if real and os.geteuid() == 0 and not dry_run:
        import grp

        gid = grp.getgrnam(opts.user).gr_gid
    for f in files:
        dest = _target(opts.prefix, f.path)
        if f.keep_existing and dest.exists():
            actions.append(f"kept existing {dest}")
            continue
        verb = "would write" if dry_run else "wrote"
        actions.append(f"{verb} {dest} (mode {f.mode:o})")
        if dry_run:
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        if dest.exists():
            backup = dest.with_name(dest.name + ".bak")
            if dest.read_text() != f.text:
                shutil.copy2(dest, backup)
                actions.append(f"backed up the previous version to {backup}")
        tmp = dest.with_name(f".{dest.name}.tmp")
        tmp.write_text(f.text)
        os.chmod(tmp, f.mode)
        if gid is not None and f.group_readable_by_user:
            os.chown(tmp, 0, gid)
        os.replace(tmp, dest)
    return actions


def enable(opts: InstallOptions) -> list[str]:
    """``systemctl daemon-reload`` and ``enable --now`` the installed units (real installs)."""
    names = unit_names(opts)
    cmds = [["systemctl", "daemon-reload"], ["systemctl", "enable", "--now", *names]]
    for cmd in cmds:
        result = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            raise ConfigError(f"{' '.join(cmd)} failed: {result.stderr.strip()}")
    return [" ".join(c) for c in cmds]


def default_portcas_exec() -> Path:
    """The ``portcas`` script of the running installation (e.g. /opt/portcas/bin/portcas)."""
    candidate = Path(sys.executable).parent / "portcas"
    if candidate.exists():
        return candidate
    found = shutil.which("portcas")
    return Path(found).resolve() if found else Path("/opt/portcas/bin/portcas")

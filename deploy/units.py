"""Reading PortCAS unit files the way systemd does: sections, environment files, ExecStart.

The multi-host tests and ``portcas bench faults`` run each service with exactly the command line
its installed unit would give systemd, so this module implements the parts of systemd's
semantics our units use (see ``systemd.service(5)``, ``systemd.exec(5)``, ``systemd.unit(5)``):

- ``EnvironmentFile=``: ``KEY=VALUE`` lines, ``#``/``;`` comments, optional single or double
  quotes around the value, a leading ``-`` on the path meaning "optional".
- ``ExecStart=``: specifiers (``%i`` instance, ``%n`` unit name, ``%%``) are replaced first; the
  line is split into words with shell-like quoting; a word that is exactly ``$NAME`` becomes the
  variable's whitespace-separated words (none when empty), ``${NAME}`` is replaced in place and
  stays one word.
- ``RestartSec=``: ``250ms``, ``1s``, ``1min 5s`` or a bare number of seconds.
"""

from __future__ import annotations

import re
import shlex
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from portcas.errors import ConfigError

_TIME_UNITS_S = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0}
_BRACED = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")
_BARE = re.compile(r"^\$([A-Za-z_][A-Za-z0-9_]*)$")


@dataclass(frozen=True)
class Unit:
    """A parsed unit file: ``sections[section][key]`` is the list of values in file order."""

    name: str
    sections: dict[str, dict[str, list[str]]]

    def get(self, section: str, key: str, default: str | None = None) -> str | None:
        values = self.sections.get(section, {}).get(key)
        return values[-1] if values else default

    def all(self, section: str, key: str) -> list[str]:
        return list(self.sections.get(section, {}).get(key, []))


def parse_unit(text: str, name: str) -> Unit:
    """Parse unit-file text (``name`` is the file name, e.g. ``portcas-segmenter@.service``)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    pending = ""
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        if "=" not in line or current is None:
            raise ConfigError(f"{name}:{lineno}: {raw!r} is neither [Section] nor Key=Value")
        key, value = line.split("=", 1)
        current.setdefault(key.strip(), []).append(value.strip())
    return Unit(name, sections)


def parse_env_file(text: str, source: str = "<env>") -> dict[str, str]:
    """``KEY=VALUE`` lines of a systemd ``EnvironmentFile``."""
    env: dict[str, str] = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("export "):
            line = line[len("export ") :].lstrip()
        key, sep, value = line.partition("=")
        key = key.strip()
        if not sep or not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", key):
            raise ConfigError(f"{source}:{lineno}: {raw!r}; expected NAME=VALUE")
        value = value.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]
        env[key] = value
    return env


def expand_specifiers(text: str, unit_name: str, instance: str = "") -> str:
    """Replace the unit specifiers our units use (``%i``, ``%I``, ``%n``, ``%N``, ``%p``, ``%%``)."""
    prefix = unit_name.split("@", 1)[0] if "@" in unit_name else unit_name.rsplit(".", 1)[0]
    full = unit_name.replace("@.", f"@{instance}.") if instance else unit_name
    table = {
        "i": instance,
        "I": instance,
        "n": full,
        "N": full.rsplit(".", 1)[0],
        "p": prefix,
        "%": "%",
    }

    def sub(m: re.Match[str]) -> str:
        spec = m.group(1)
        if spec not in table:
            raise ConfigError(f"{unit_name}: specifier %{spec} is not supported here")
        return table[spec]

    return re.sub(r"%(.)", sub, text)


def expand_exec(line: str, env: Mapping[str, str]) -> list[str]:
    """The argv systemd runs for an ``ExecStart=`` line (specifiers already expanded)."""
    line = line.lstrip("-@:+!")
    argv: list[str] = []
    for word in shlex.split(line):
        bare = _BARE.match(word)
        if bare:
            argv.extend(env.get(bare.group(1), "").split())
            continue
        argv.append(_BRACED.sub(lambda m: env.get(m.group(1), ""), word))
    return argv


def parse_timespan_s(text: str) -> float:
    """Seconds of a systemd time span such as ``250ms``, ``2s``, ``1min 5s`` or ``0.5``."""
    total = 0.0
    parts = re.findall(r"([0-9.]+)\s*([a-z]*)", text.strip())
    if not parts:
        raise ConfigError(f"time span {text!r}; expected e.g. 250ms or 2s")
    for number, unit in parts:
        if unit not in _TIME_UNITS_S and unit != "":
            raise ConfigError(f"time span {text!r}: unknown unit {unit!r}")
        total += float(number) * _TIME_UNITS_S.get(unit, 1.0)
    return total


@dataclass(frozen=True)
class ServiceCommand:
    """What systemd would run for one unit (instance): argv, environment and restart policy."""

    unit: str
    argv: tuple[str, ...]
    environment: dict[str, str]
    restart: str
    restart_sec_s: float
    env_files: tuple[str, ...]
    no_new_privileges: bool = False
    memory_deny_write_execute: bool = False


def service_command(unit_path: Path, root: Path, instance: str = "") -> ServiceCommand:
    """Resolve ``unit_path`` as systemd would, reading ``EnvironmentFile=`` paths under ``root``.

    ``root`` is the device's filesystem root (``/`` on a real device, the install prefix in
    tests); the returned argv still names the paths the unit names (``/etc/portcas/...``).
    """
    unit = parse_unit(unit_path.read_text(), unit_path.name)
    env: dict[str, str] = {}
    for value in unit.all("Service", "Environment"):
        for item in shlex.split(expand_specifiers(value, unit.name, instance)):
            key, _, val = item.partition("=")
            env[key] = val
    env_files = []
    for value in unit.all("Service", "EnvironmentFile"):
        optional = value.startswith("-")
        path = expand_specifiers(value.lstrip("-"), unit.name, instance)
        env_files.append(path)
        host_path = root / path.lstrip("/")
        if not host_path.exists():
            if optional:
                continue
            raise ConfigError(f"{unit.name}: EnvironmentFile {path} is missing under {root}")
        env.update(parse_env_file(host_path.read_text(), str(host_path)))
    exec_start = unit.get("Service", "ExecStart")
    if not exec_start:
        raise ConfigError(f"{unit.name}: no ExecStart= in [Service]")
    argv = expand_exec(expand_specifiers(exec_start, unit.name, instance), env)
    return ServiceCommand(
        unit=unit.name.replace("@.", f"@{instance}.") if instance else unit.name,
        argv=tuple(argv),
        environment=env,
        restart=unit.get("Service", "Restart", "no") or "no",
        restart_sec_s=parse_timespan_s(unit.get("Service", "RestartSec", "100ms") or "100ms"),
        env_files=tuple(env_files),
        no_new_privileges=_yes(unit.get("Service", "NoNewPrivileges")),
        memory_deny_write_execute=_yes(unit.get("Service", "MemoryDenyWriteExecute")),
    )


def _yes(value: str | None) -> bool:
    return (value or "").strip().lower() in ("yes", "true", "on", "1")

"""Router and node configs for an authenticated PortCAS network.

Templates in this directory (``${NAME}`` placeholders, JSON5; ``python -m deploy.security``
fills them, see README.md):

- ``router-mtls-acl.json5``: TLS with mutual authentication; the ACL names devices by certificate
  common name (``portcas certs`` issues the certificates).
- ``router-usrpwd-acl.json5``: user/password; the ACL names devices by user name.
- ``peer-mtls-{phone,pi,laptop}.json5`` / ``peer-usrpwd-{phone,pi,laptop}.json5``: the matching
  node configs (client mode, not listening: every message passes the router's ACL). The
  instructor uses the laptop template with its own certificate / user.

The access-control list is deny-by-default: a phone may only put its own camera's markers, query
``config/box`` and announce its own camera's segmenter; only the Pi may put ``track/**``; only the
laptop may put ``sim/**`` (and ``input/**``); the web gateway may put its box's markers and reads
its box; the instructor reads every box. The router also caps
each camera's marker rate and every message's size. ``render`` fills a template;
``render_classroom`` makes one router config for many boxes (each box's rules and identities, ids
prefixed by the box id); ``write_dictionary`` writes a usrpwd dictionary.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import string
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from portcas.errors import ConfigError

HERE = Path(__file__).resolve().parent
TEMPLATES = (
    "router-mtls-acl.json5",
    "router-usrpwd-acl.json5",
    "peer-mtls-phone.json5",
    "peer-mtls-pi.json5",
    "peer-mtls-laptop.json5",
    "peer-usrpwd-phone.json5",
    "peer-usrpwd-pi.json5",
    "peer-usrpwd-laptop.json5",
)
_PLACEHOLDER = re.compile(r"\$\{([A-Z0-9_]+)\}")


def template_path(name: str) -> Path:
    """Path of a template shipped in ``deploy/security``."""
    if name not in TEMPLATES:
        raise ConfigError(f"unknown security template {name!r}; expected one of {list(TEMPLATES)}")
    return HERE / name


def placeholders(name: str) -> set[str]:
    """The ``${NAME}`` placeholders a template needs."""
    return set(_PLACEHOLDER.findall(template_path(name).read_text()))


def render(name: str, out: Path | None = None, **values: str) -> str:
    """Fill template ``name`` with ``values`` (JSON-escaped); write to ``out`` if given.

    Raises ``ConfigError`` naming every placeholder left without a value.
    """
    text = template_path(name).read_text()
    missing = sorted(placeholders(name) - set(values))
    if missing:
        raise ConfigError(f"{name}: no value for {', '.join(missing)}")
    escaped = {k: json.dumps(str(v))[1:-1] for k, v in values.items()}
    result = string.Template(text).substitute(escaped)
    if out is not None:
        # a config holding a password is as secret as the password
        mode = 0o600 if "PASSWORD" in values else 0o644
        fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
        with os.fdopen(fd, "w") as f:
            f.write(result)
        os.chmod(out, mode)
    return result


def new_password(n_bytes: int = 18) -> str:
    """A random URL-safe password."""
    return secrets.token_urlsafe(n_bytes)


def write_dictionary(path: Path, users: dict[str, str]) -> Path:
    """Write a usrpwd dictionary (``user:password`` lines) readable only by its owner."""
    for user, password in users.items():
        if not user or ":" in user or "\n" in user + password or not password:
            raise ConfigError(
                f"usrpwd user {user!r}: names and passwords must be non-empty, "
                "without ':' or newlines"
            )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.writelines(f"{u}:{p}\n" for u, p in users.items())
    return path


BOX_KEYS = ("BOX", "CAM0", "CAM1", "CAM2", "PHONE0", "PHONE1", "PHONE2", "PI", "LAPTOP", "WEB")
# Rules, subjects and policies shared by every box of a classroom (the instructor's).
SHARED_PREFIX = "instructor"


def render_classroom(
    name: str, boxes: Sequence[Mapping[str, str]], out: Path | None = None, **values: str
) -> str:
    """One router config (``name`` = a router template) for every box of a classroom.

    ``boxes``: per box the ``BOX_KEYS`` values (box id, camera ids, device identities); ``values``:
    the shared ones (``LISTEN``, certificate paths or ``DICTIONARY``, ``INSTRUCTOR``). Each box
    contributes its own rules, subjects and policies (ids prefixed with ``<box>:``), so a phone of
    one box can never publish into another; the instructor's come once and read every box.
    Identities must differ between boxes.
    """
    import zenoh

    if not name.startswith("router-") or not boxes:
        raise ConfigError(f"{name}: render_classroom needs a router template and at least one box")
    merged: dict[str, Any] = {
        "enabled": True,
        "default_permission": "deny",
        "rules": [],
        "subjects": [],
        "policies": [],
    }
    seen_ids: dict[str, str] = {}
    text = ""
    for b in boxes:
        missing = sorted(set(BOX_KEYS) - set(b))
        if missing:
            raise ConfigError(
                f"classroom box {dict(b).get('BOX', '?')!r}: no value for {', '.join(missing)}"
            )
        for k in ("PHONE0", "PHONE1", "PHONE2", "PI", "LAPTOP", "WEB"):
            other = seen_ids.setdefault(b[k], b["BOX"])
            if other != b["BOX"]:
                raise ConfigError(
                    f"identity {b[k]!r} is used by boxes {other!r} and {b['BOX']!r}; "
                    "give every device of every box its own certificate / user"
                )
        text = render(name, None, **values, **{k: b[k] for k in BOX_KEYS})
        acl = json.loads(zenoh.Config.from_json5(text).get_json("access_control"))
        prefix = f"{b['BOX']}:"
        # The instructor reads every box with one identity: its rules (on portcas/**), subject and
        # policy are the same in every box, so they are taken once, from the first box.
        first = not merged["rules"]
        for section in ("rules", "subjects", "policies"):
            for entry in acl[section]:
                entry_id = str(entry.get("id", ""))
                if entry_id.startswith(SHARED_PREFIX):
                    if first:
                        merged[section].append(entry)
                    continue
                renamed = {**entry, "id": prefix + entry_id}
                if section == "policies":  # a policy names its rules and subjects by id
                    renamed["rules"] = [prefix + r for r in entry["rules"]]
                    renamed["subjects"] = [prefix + sj for sj in entry["subjects"]]
                merged[section].append(renamed)
    head = text[: text.index("  access_control: {")]
    result = head + "  access_control: " + json.dumps(merged, indent=2) + ",\n}\n"
    zenoh.Config.from_json5(result)  # must still be a valid config
    if out is not None:
        out.write_text(result)
    return result

"""``portcas certs``: a certificate authority and one certificate per device, for zenoh mTLS.

Writes into ``--out DIR``::

    ca.pem  ca.key               the CA (created once; reused when the directory already has one)
    <device>.pem  <device>.key   one per ``--device NAME[:ROLE]``; CN = NAME, OU = ROLE
    devices.json                 name -> role, certificate paths, SANs (for rendering router configs)

Every device certificate is X.509 v3 with both ``serverAuth`` and ``clientAuth`` extended key
usages (rustls silently rejects a v1 client certificate, or one without ``clientAuth``), subject
alternative names ``DNS:<name>``, ``DNS:localhost`` and ``IP:127.0.0.1`` plus any ``--san``, and an
ECDSA P-256 key. The router's ACL names devices by ``cert_common_names``, so the CN is the identity:
keep device names unique. Private keys are written with mode 0600.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import logging
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from portcas.errors import ConfigError
from portcas.options import add_json_argument, add_list_argument

log = logging.getLogger("portcas.certs")

ROLES = ("phone", "pi", "laptop", "instructor", "router", "device")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")


@dataclass(frozen=True)
class DeviceSpec:
    """One certificate to issue: common name, role and extra subject alternative names."""

    name: str
    role: str = "device"
    sans: tuple[str, ...] = ()


def parse_device(text: str) -> DeviceSpec:
    """``NAME[:ROLE]`` -> ``DeviceSpec``; raises ``ConfigError`` naming the bad part."""
    name, _, role = text.partition(":")
    role = role or "device"
    if not _NAME_RE.match(name):
        raise ConfigError(
            f"--device {text!r}: name {name!r} must be 1-63 letters, digits, '.', '-', '_'"
        )
    if role not in ROLES:
        raise ConfigError(f"--device {text!r}: role {role!r}; expected one of {', '.join(ROLES)}")
    return DeviceSpec(name, role)


def parse_sans(items: list[str]) -> dict[str, tuple[str, ...]]:
    """``NAME=HOST[,HOST...]`` items -> {name: hosts}."""
    out: dict[str, tuple[str, ...]] = {}
    for item in items:
        name, sep, hosts = item.partition("=")
        if not sep or not hosts:
            raise ConfigError(
                f"--san {item!r}: expected NAME=HOST[,HOST...], e.g. laptop=192.168.1.10"
            )
        out[name] = out.get(name, ()) + tuple(h.strip() for h in hosts.split(",") if h.strip())
    return out


def san_entries(hosts: tuple[str, ...]) -> list[Any]:
    """Subject alternative names: an IP address entry for each address, DNS for the rest."""
    from cryptography import x509

    entries: list[Any] = []
    seen: set[str] = set()
    for host in hosts:
        if host in seen:
            continue
        seen.add(host)
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            entries.append(x509.DNSName(host))
    return entries


def write_key(path: Path, key: Any) -> None:
    """The private key as unencrypted PKCS#8 PEM, readable by its owner only (0600)."""
    from cryptography.hazmat.primitives import serialization

    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def write_cert(path: Path, cert: Any) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def self_signed_builder(name: Any, key: Any, days: int) -> Any:
    """An ``x509.CertificateBuilder`` for a certificate ``key`` signs itself (subject = issuer =
    ``name``), valid from 5 minutes ago (clock skew) for ``days``; add extensions, then sign."""
    from cryptography import x509

    now = dt.datetime.now(dt.timezone.utc)
    return (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
    )


def _load_ca(out: Path) -> tuple[Any, Any] | None:
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    cert_path, key_path = out / "ca.pem", out / "ca.key"
    if not cert_path.exists() and not key_path.exists():
        return None
    if not (cert_path.exists() and key_path.exists()):
        raise ConfigError(f"{out}: has only one of ca.pem / ca.key; remove it or restore the other")
    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except ValueError as exc:
        raise ConfigError(f"{out}/ca.pem or ca.key is not a PEM certificate / key: {exc}") from None
    return cert, key


def _key_usage(ca: bool) -> Any:
    """A CA signs certificates; a device signs and agrees keys (ECDHE in TLS)."""
    from cryptography import x509

    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=not ca,
        key_cert_sign=ca,
        crl_sign=ca,
        encipher_only=False,
        decipher_only=False,
    )


def create_ca(out: Path, ca_name: str, days: int) -> tuple[Any, Any]:
    """Load the CA in ``out`` or create a new self-signed one (ECDSA P-256, v3, CA:TRUE)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    existing = _load_ca(out)
    if existing is not None:
        log.info("reusing the CA in %s (%s)", out, existing[0].subject.rfc4514_string())
        return existing
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "PortCAS"),
            x509.NameAttribute(NameOID.COMMON_NAME, ca_name),
        ]
    )
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        self_signed_builder(name, key, days)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(ca=True), critical=True)
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    write_key(out / "ca.key", key)
    write_cert(out / "ca.pem", cert)
    log.info("created CA %r in %s", ca_name, out)
    return cert, key


def issue_device(out: Path, ca: tuple[Any, Any], spec: DeviceSpec, days: int) -> dict[str, Any]:
    """Issue ``<name>.pem`` / ``<name>.key`` signed by ``ca``; returns its ``devices.json`` entry."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    ca_cert, ca_key = ca
    key = ec.generate_private_key(ec.SECP256R1())
    hosts = (spec.name, "localhost", "127.0.0.1", *spec.sans)
    now = dt.datetime.now(dt.timezone.utc)
    not_after = min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(
            x509.Name(
                [
                    x509.NameAttribute(NameOID.ORGANIZATION_NAME, "PortCAS"),
                    x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, spec.role),
                    x509.NameAttribute(NameOID.COMMON_NAME, spec.name),
                ]
            )
        )
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(ca=False), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName(san_entries(hosts)), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    cert_path, key_path = out / f"{spec.name}.pem", out / f"{spec.name}.key"
    write_key(key_path, key)
    write_cert(cert_path, cert)
    return {
        "name": spec.name,
        "role": spec.role,
        "certificate": str(cert_path),
        "private_key": str(key_path),
        "sans": list(dict.fromkeys(hosts)),
        "not_after": not_after.isoformat(),
    }


def make_certs(
    out: Path, ca_name: str, devices: list[DeviceSpec], days: int = 825
) -> dict[str, Any]:
    """Create (or reuse) the CA in ``out`` and issue every device; returns the manifest."""
    if days < 1 or days > 36500:
        raise ConfigError(f"--days {days}: expected 1..36500")
    names = [d.name for d in devices]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup or "ca" in names:
        raise ConfigError(f"--device names must be unique and not 'ca' (repeated: {dup or ['ca']})")
    out.mkdir(parents=True, exist_ok=True)
    ca = create_ca(out, ca_name, days)
    manifest_path = out / "devices.json"
    manifest: dict[str, Any] = {"ca": str(out / "ca.pem"), "devices": {}}
    if manifest_path.exists():
        try:
            manifest["devices"] = dict(json.loads(manifest_path.read_text())["devices"])
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{manifest_path}: unreadable manifest ({exc}); delete it") from None
    for spec in devices:
        manifest["devices"][spec.name] = issue_device(out, ca, spec, days)
        log.info("issued %s (%s)", spec.name, spec.role)
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="directory for the PEM files"
    )
    p.add_argument("--ca-name", default="PortCAS CA", metavar="NAME", help="CA common name")
    add_list_argument(
        p,
        "--device",
        "NAME[:ROLE]",
        f"device to issue a certificate for (repeatable); ROLE in {', '.join(ROLES)}",
    )
    add_list_argument(
        p,
        "--san",
        "NAME=HOST[,HOST]",
        "extra DNS names / IPs for a device (e.g. the laptop's LAN address)",
    )
    p.add_argument("--days", type=int, default=825, help="validity in days (default 825)")
    add_json_argument(p, "the manifest")


def run(args: argparse.Namespace) -> int:
    sans = parse_sans(args.san)
    devices = []
    for text in args.device:
        spec = parse_device(text)
        devices.append(DeviceSpec(spec.name, spec.role, sans.pop(spec.name, ())))
    if sans:
        raise ConfigError(f"--san for unknown device(s) {sorted(sans)}; add them with --device")
    manifest = make_certs(args.out, args.ca_name, devices, args.days)
    if args.json:
        json.dump(manifest, sys.stdout, indent=2)
        print()
    else:
        for name, entry in manifest["devices"].items():
            print(f"{name} ({entry['role']}): {entry['certificate']}")
    return 0

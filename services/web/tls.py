"""The gateway's HTTPS certificate and its token secret, kept in a state directory.

Browsers give the camera API only to secure contexts, so the gateway always serves HTTPS: with the
certificate and key given (e.g. ``portcas certs --device web:laptop`` output), or with a
self-signed certificate made on first run and reused after (phones accept it once). The secret
that signs camera tokens lives beside it, so QR codes stay valid across restarts.
"""

from __future__ import annotations

import logging
import os
import secrets
import ssl
from pathlib import Path

from portcas.commands.certs import san_entries, self_signed_builder, write_cert, write_key
from portcas.errors import ConfigError

log = logging.getLogger("portcas.web")


def default_state_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "portcas" / "web"


def load_secret(state_dir: Path) -> bytes:
    """The token secret (32 random bytes, mode 0600), made on first run."""
    path = state_dir / "secret.bin"
    if path.exists():
        data = path.read_bytes()
        if len(data) >= 16:
            return data
        log.warning("%s is too short; making a new secret (old QR codes stop working)", path)
    state_dir.mkdir(parents=True, exist_ok=True)
    data = secrets.token_bytes(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    return data


def self_signed(state_dir: Path, hosts: list[str]) -> tuple[Path, Path]:
    """``(cert, key)`` paths of a self-signed certificate for ``hosts``, made once and reused."""
    cert_path, key_path = state_dir / "web-selfsigned.pem", state_dir / "web-selfsigned.key"
    names_path = state_dir / "web-selfsigned.hosts"
    wanted = ",".join(sorted(set(hosts)))
    if (
        cert_path.exists()
        and key_path.exists()
        and names_path.exists()
        and names_path.read_text().strip() == wanted
    ):
        return cert_path, key_path
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ModuleNotFoundError:
        raise ConfigError(
            "a self-signed certificate needs the 'cryptography' package: pip install "
            "'portcas[web]', or pass --cert and --key"
        ) from None
    state_dir.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "portcas-web")])
    sans = san_entries(tuple(sorted(set(hosts))))
    cert = (
        self_signed_builder(name, key, days=825)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    write_key(key_path, key)
    write_cert(cert_path, cert)
    names_path.write_text(wanted + "\n")
    log.info("made a self-signed certificate for %s in %s", wanted, cert_path)
    return cert_path, key_path


def ssl_context(cert: Path, key: Path) -> ssl.SSLContext:
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        ctx.load_cert_chain(str(cert), str(key))
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(
            f"cannot load the HTTPS certificate {cert} / key {key}: {exc}; give the files "
            "'portcas certs' wrote (--cert DIR/NAME.pem --key DIR/NAME.key) or leave both out"
        ) from None
    return ctx

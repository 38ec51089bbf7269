"""``portcas certs`` and the security templates: certificate contents, CLI flags, rendering."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from apps.cli import main
from deploy.security import TEMPLATES, placeholders, render, write_dictionary
from portcas.commands.certs import DeviceSpec, make_certs, parse_device
from portcas.errors import ConfigError


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_cli_issues_v3_device_certificates_for_client_and_server(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Every device certificate is v3, signed by the CA, with clientAuth + serverAuth and SANs."""
    rc = main(
        [
            "certs",
            "--out",
            str(tmp_path),
            "--ca-name",
            "Lab CA",
            "--device",
            "laptop:router",
            "--device",
            "phone-cam0:phone",
            "--san",
            "laptop=192.168.1.10,lab.local",
            "--days",
            "30",
            "--json",
        ]
    )
    assert rc == 0
    manifest = json.loads(capsys.readouterr().out)
    assert set(manifest["devices"]) == {"laptop", "phone-cam0"}
    ca = _cert(tmp_path / "ca.pem")
    assert ca.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "Lab CA"
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    laptop = _cert(tmp_path / "laptop.pem")
    assert laptop.version == x509.Version.v3
    assert laptop.issuer == ca.subject
    laptop.verify_directly_issued_by(ca)
    eku = laptop.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.CLIENT_AUTH in eku and ExtendedKeyUsageOID.SERVER_AUTH in eku
    assert not laptop.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    san = laptop.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"laptop", "localhost", "lab.local"}
    assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} == {
        "127.0.0.1",
        "192.168.1.10",
    }
    days = (laptop.not_valid_after_utc - laptop.not_valid_before_utc).total_seconds() / 86400
    assert 30.0 <= days <= 30.01
    phone = _cert(tmp_path / "phone-cam0.pem")
    assert phone.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "phone-cam0"
    assert (
        phone.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)[0].value == "phone"
    )
    for key in ("ca.key", "laptop.key", "phone-cam0.key"):
        assert stat.S_IMODE((tmp_path / key).stat().st_mode) == 0o600


def test_second_run_reuses_the_ca_and_adds_devices(tmp_path: Path) -> None:
    """Issuing a new device later keeps the CA, so earlier certificates stay valid."""
    make_certs(tmp_path, "CA", [DeviceSpec("pi", "pi")], days=10)
    ca_before = (tmp_path / "ca.pem").read_bytes()
    manifest = make_certs(tmp_path, "CA", [DeviceSpec("phone-cam1", "phone")], days=10)
    assert (tmp_path / "ca.pem").read_bytes() == ca_before
    assert set(manifest["devices"]) == {"pi", "phone-cam1"}
    _cert(tmp_path / "pi.pem").verify_directly_issued_by(_cert(tmp_path / "ca.pem"))


@pytest.mark.parametrize("text", ["bad name:phone", "pi:wizard", ":phone", "x" * 70])
def test_bad_device_specs_are_refused_with_the_reason(text: str) -> None:
    """Names with spaces, unknown roles and empty or long names raise ConfigError."""
    with pytest.raises(ConfigError, match="--device"):
        parse_device(text)


def test_duplicate_devices_are_refused(tmp_path: Path) -> None:
    """Two certificates with one CN would share an ACL identity."""
    with pytest.raises(ConfigError, match="unique"):
        make_certs(tmp_path, "CA", [DeviceSpec("pi"), DeviceSpec("pi")])


@pytest.mark.parametrize("name", TEMPLATES)
def test_every_template_renders_to_valid_zenoh_config(name: str) -> None:
    """Each shipped template fills completely and zenoh parses the result."""
    import zenoh

    values = {p: f"value-{p.lower()}" for p in placeholders(name)}
    values.update({k: "tcp/127.0.0.1:7447" for k in ("LISTEN", "CONNECT") if k in values})
    text = render(name, None, **values)
    assert "${" not in text
    conf = zenoh.Config.from_json5(text)
    assert json.loads(conf.get_json("mode")) in ("router", "client")
    if name.startswith("router"):
        acl = json.loads(conf.get_json("access_control"))
        assert acl["enabled"] is True and acl["default_permission"] == "deny"


def test_render_names_missing_placeholders() -> None:
    """A missing value is reported by name."""
    with pytest.raises(ConfigError, match="CAM1"):
        render("router-usrpwd-acl.json5", None, LISTEN="tcp/127.0.0.1:1")


def test_dictionary_file_is_private_and_refuses_colons(tmp_path: Path) -> None:
    """usrpwd dictionaries are 0600 and cannot hold an ambiguous 'user:name'."""
    path = write_dictionary(tmp_path / "users.txt", {"pi": "s3cret"})
    assert path.read_text() == "pi:s3cret\n"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    with pytest.raises(ConfigError):
        write_dictionary(tmp_path / "u2.txt", {"a:b": "x"})

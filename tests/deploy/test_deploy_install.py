"""`portcas deploy install`: files per role, env files, zenoh configs, and systemd-analyze verify."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from apps.cli import main as portcas_main
from deploy.install import InstallOptions, plan, unit_names
from deploy.units import expand_exec, parse_env_file, parse_timespan_s, service_command
from portcas.errors import ConfigError
from tests.processes import run_text

PORTCAS = Path(sys.executable).parent / "portcas"
ALL_SERVICES = ("router", "triangulator", "filter", "simulator", "virtualbox")


def install_argv(prefix: Path, *args: str) -> list[str]:
    """``portcas deploy install`` into ``prefix`` with ``args``."""
    return ["deploy", "install", "--prefix", str(prefix), *args]


def install(tmp_path: Path, *args: str) -> dict[str, object]:
    """Run the real CLI into ``tmp_path`` and return its JSON report."""
    out = run_text(
        [str(PORTCAS), "-q", *install_argv(tmp_path, "--exec", str(PORTCAS), "--json", *args)]
    )
    assert out.returncode == 0, out.stderr
    report: dict[str, object] = json.loads(out.stdout)
    return report


def test_pi_role_installs_triangulator_filter_and_their_configs(tmp_path: Path) -> None:
    """--role pi writes the two units, the box file, zenoh configs and one env file per unit."""
    report = install(tmp_path, "--role", "pi", "--router", "tcp/192.168.1.10:7447")
    assert report["units"] == ["portcas-triangulator.service", "portcas-filter.service"]
    units = sorted(p.name for p in (tmp_path / "etc/systemd/system").iterdir())
    assert units == ["portcas-filter.service", "portcas-triangulator.service"]
    etc = tmp_path / "etc/portcas"
    assert sorted(p.name for p in etc.iterdir()) == [
        "box.toml",
        "filter.env",
        "triangulator.env",
        "zenoh-client.json5",
        "zenoh-peer.json5",
        "zenoh-scouting.json5",
    ]
    env = parse_env_file((etc / "triangulator.env").read_text())
    assert env == {
        "PORTCAS_BOX": "--box /etc/portcas/box.toml",
        "PORTCAS_ZENOH": "--mode client --zenoh-config /etc/portcas/zenoh-client.json5",
        "PORTCAS_ARGS": "",
    }
    assert '"tcp/192.168.1.10:7447"' in (etc / "zenoh-client.json5").read_text()
    assert (etc / "triangulator.env").stat().st_mode & 0o777 == 0o640


def test_installed_unit_runs_the_command_line_systemd_would(tmp_path: Path) -> None:
    """ExecStart + EnvironmentFile resolve to the portcas command with the /etc/portcas paths."""
    install(
        tmp_path,
        "--role",
        "pi",
        "--router",
        "tcp/10.0.0.1:7447",
        "--args",
        "triangulator=--method paper",
        "--camera",
        "cam0",
        "--source",
        "http://10.0.0.21:8080/video",
    )
    units = tmp_path / "etc/systemd/system"
    tri = service_command(units / "portcas-triangulator.service", tmp_path)
    assert tri.argv == (
        str(PORTCAS),
        "triangulator",
        "--box",
        "/etc/portcas/box.toml",
        "--mode",
        "client",
        "--zenoh-config",
        "/etc/portcas/zenoh-client.json5",
        "--method",
        "paper",
    )
    assert tri.restart == "always"
    assert tri.restart_sec_s == pytest.approx(0.25)
    seg = service_command(units / "portcas-segmenter@.service", tmp_path, "cam0")
    assert seg.argv[:6] == (
        str(PORTCAS),
        "segmenter",
        "--camera",
        "cam0",
        "--source",
        "http://10.0.0.21:8080/video",
    )
    assert seg.env_files == ("/etc/portcas/segmenter-cam0.env",)


def test_camera_role_fetches_the_box_from_the_network(tmp_path: Path) -> None:
    """A phone gets no box file: its segmenter asks config/box for the default box id."""
    install(
        tmp_path,
        "--role",
        "camera",
        "--camera",
        "cam2",
        "--source",
        "0",
        "--router",
        "tcp/10.0.0.1:7447",
    )
    etc = tmp_path / "etc/portcas"
    assert not (etc / "box.toml").exists()
    env = parse_env_file((etc / "segmenter-cam2.env").read_text())
    assert env["PORTCAS_BOX"] == "--box-id box1"
    assert env["PORTCAS_SOURCE"] == "0"


def test_laptop_role_runs_the_router_and_services_use_it_locally(tmp_path: Path) -> None:
    """--role laptop: router + simulator; the laptop's services connect to its own router."""
    report = install(tmp_path, "--role", "laptop")
    assert report["units"] == ["portcas-router.service", "portcas-simulator.service"]
    etc = tmp_path / "etc/portcas"
    assert parse_env_file((etc / "router.env").read_text())["PORTCAS_ZENOH"] == (
        "--zenoh-config /etc/portcas/zenoh-router.json5"
    )
    assert '"tcp/127.0.0.1:7447"' in (etc / "zenoh-client.json5").read_text()


def test_without_a_router_services_use_multicast_scouting(tmp_path: Path) -> None:
    """--role pi with no --router: no endpoint anywhere, multicast scouting on."""
    install(tmp_path, "--role", "pi")
    env = parse_env_file((tmp_path / "etc/portcas/filter.env").read_text())
    assert env["PORTCAS_ZENOH"] == "--zenoh-config /etc/portcas/zenoh-scouting.json5"


def test_zenoh_configs_parse_and_say_what_the_units_expect(tmp_path: Path) -> None:
    """Every installed JSON5 is valid for zenoh and has the intended mode, endpoints and scouting."""
    import zenoh

    install(tmp_path, "--role", "laptop", "--add", "triangulator")
    etc = tmp_path / "etc/portcas"
    conf = {
        name: zenoh.Config.from_file(str(etc / f"zenoh-{name}.json5"))
        for name in ("router", "client", "peer", "scouting")
    }
    assert json.loads(conf["router"].get_json("mode")) == "router"
    assert json.loads(conf["router"].get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(conf["client"].get_json("mode")) == "client"
    assert json.loads(conf["client"].get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf["client"].get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf["client"].get_json("connect/retry"))["period_max_ms"] <= 250
    assert json.loads(conf["peer"].get_json("listen/endpoints")) == ["tcp/0.0.0.0:0"]
    assert json.loads(conf["scouting"].get_json("connect/endpoints")) == []
    assert json.loads(conf["scouting"].get_json("scouting/multicast/enabled")) is True
    for c in conf.values():
        assert json.loads(c.get_json("transport/link/tx/lease")) == 3000


def test_existing_box_file_is_kept_and_changed_files_are_backed_up(tmp_path: Path) -> None:
    """A calibrated box.toml survives a reinstall; an edited env file is saved as .bak."""
    install(tmp_path, "--role", "pi")
    etc = tmp_path / "etc/portcas"
    (etc / "box.toml").write_text((etc / "box.toml").read_text() + "\n# calibrated\n")
    (etc / "filter.env").write_text("PORTCAS_ARGS=--my-edit\n")
    report = install(tmp_path, "--role", "pi")
    assert (etc / "box.toml").read_text().endswith("# calibrated\n")
    assert f"kept existing {etc / 'box.toml'}" in report["actions"]  # type: ignore[operator]
    assert (etc / "filter.env.bak").read_text() == "PORTCAS_ARGS=--my-edit\n"


def test_dry_run_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--dry-run lists the files and leaves the prefix empty."""
    rc = portcas_main(["deploy", "install", "--role", "pi", "--prefix", str(tmp_path), "--dry-run"])
    assert rc == 0
    assert list(tmp_path.iterdir()) == []
    assert "would write" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"role": "phone"}, "--role"),
        ({"role": "camera"}, "at least one --camera"),
        ({"role": "pi", "cameras": (("cam 0", "0"),)}, "--camera"),
        ({"role": "pi", "router": "192.168.1.10"}, "--router"),
        ({"role": "pi", "zenoh": "client"}, "needs --router"),
        ({"role": "pi", "add": ("segmenter",)}, "--add"),
        ({"role": "pi", "portcas_exec": Path("portcas")}, "absolute"),
    ],
)
def test_bad_install_options_are_rejected_with_a_fix(
    kwargs: dict[str, object], fragment: str
) -> None:
    """Each invalid option raises ConfigError naming the flag."""
    with pytest.raises(ConfigError, match=fragment):
        InstallOptions(**kwargs)  # type: ignore[arg-type]


def test_camera_and_source_counts_must_match(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two --camera with one --source is an error, not a silent pairing."""
    rc = portcas_main(
        install_argv(
            tmp_path, "--role", "pi", "--camera", "cam0", "--camera", "cam1", "--source", "0"
        )
    )
    assert rc == 2
    assert "one --source per --camera" in capsys.readouterr().err


def test_add_moves_any_service_onto_a_device() -> None:
    """--add puts the triangulator and filter on the laptop next to the router."""
    opts = InstallOptions(role="laptop", add=("triangulator", "filter"))
    assert unit_names(opts) == [
        "portcas-router.service",
        "portcas-simulator.service",
        "portcas-triangulator.service",
        "portcas-filter.service",
    ]
    paths = {str(f.path) for f in plan(opts)}
    assert "/etc/portcas/triangulator.env" in paths


def test_exec_line_expansion_follows_systemd_rules() -> None:
    """$VAR splits into words (none when empty), ${VAR} stays one word."""
    env = {"A": "--x 1", "B": "two words", "E": ""}
    assert expand_exec("/bin/p run $A ${B} $E --y=${E}z", env) == [
        "/bin/p",
        "run",
        "--x",
        "1",
        "two words",
        "--y=z",
    ]
    assert parse_env_file("# c\nK='quoted value'\nexport L=2\n") == {"K": "quoted value", "L": "2"}
    assert parse_timespan_s("1min 5s") == pytest.approx(65.0)
    assert parse_timespan_s("250ms") == pytest.approx(0.25)


needs_systemd_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze not installed (apt install systemd)",
)


@needs_systemd_analyze
def test_systemd_analyze_verify_passes_on_every_unit(tmp_path: Path) -> None:
    """Every unit we ship (each service, a segmenter instance) verifies without a warning."""
    args = [
        "--role",
        "laptop",
        "--router",
        "tcp/10.0.0.1:7447",
        "--camera",
        "cam0",
        "--source",
        "0",
    ]
    for svc in ALL_SERVICES[1:]:
        args += ["--add", svc]
    report = install(tmp_path, *args)
    units = report["units"]
    assert isinstance(units, list)
    assert len(units) == 6
    unit_dir = tmp_path / "etc/systemd/system"
    result = run_text(["systemd-analyze", "verify", *units], cwd=unit_dir)
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip() == ""


@needs_systemd_analyze
def test_systemd_analyze_verify_catches_a_missing_executable(tmp_path: Path) -> None:
    """The verify check is real: a unit pointing at a missing portcas fails it."""
    subprocess.run(
        [
            str(PORTCAS),
            "-q",
            *install_argv(tmp_path, "--role", "pi", "--exec", "/nonexistent/portcas"),
        ],
        check=True,
        capture_output=True,
    )
    result = run_text(
        ["systemd-analyze", "verify", "portcas-filter.service"],
        cwd=tmp_path / "etc/systemd/system",
    )
    assert result.returncode != 0
    assert "/nonexistent/portcas" in result.stderr


@needs_systemd_analyze
def test_units_are_hardened(tmp_path: Path) -> None:
    """systemd-analyze security rates every service unit at most 2.0 exposure (all measure 1.3-1.7)."""
    args = ["--role", "laptop", "--camera", "cam0", "--source", "0"]
    for svc in ALL_SERVICES[1:]:
        args += ["--add", svc]
    report = install(tmp_path, *args)
    units = report["units"]
    assert isinstance(units, list)
    unit_dir = tmp_path / "etc/systemd/system"
    for unit in units:
        result = run_text(
            ["systemd-analyze", "security", "--offline=yes", "--threshold=20", unit], cwd=unit_dir
        )
        assert result.returncode == 0, f"{unit}: {result.stdout[-400:]}"
    text = (unit_dir / "portcas-filter.service").read_text()
    for line in (
        "User=portcas",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "Restart=always",
        "EnvironmentFile=/etc/portcas/filter.env",
    ):
        assert line in text


def test_zenoh_file_installs_a_secured_client_config(tmp_path: Path) -> None:
    """--zenoh-file puts the given JSON5 in place of the client config, the units use it."""
    secured = tmp_path / "pi-mtls.json5"
    secured.write_text('{ mode: "client", connect: { endpoints: ["tls/192.168.1.10:7447"] } }\n')
    root = tmp_path / "root"
    install(root, "--role", "pi", "--zenoh-file", str(secured))
    etc = root / "etc/portcas"
    assert (etc / "zenoh-client.json5").read_text() == secured.read_text()
    env = parse_env_file((etc / "filter.env").read_text())
    assert env["PORTCAS_ZENOH"] == "--mode client --zenoh-config /etc/portcas/zenoh-client.json5"

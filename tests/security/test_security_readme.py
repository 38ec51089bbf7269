"""deploy/security/README.md followed step by step on loopback, for both schemes.

The README's marked blocks run as written: the set-up block in bash (with ``LAPTOP_IP=127.0.0.1``
and a free port, as "Try it on one computer first" says), then each start command in the
directory its comment names (segmenters with ``--source virtual --max-fps 10``, as that section
says), then the instructor's ``portcas status --all --denials``. The trainee's simulator (the view
block's first line) is left out to spare the CPU; the laptop identity is exercised by
``test_security_attempts``.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lab.router import running_processes
from portcas.session import free_port
from tests.processes import run_text

pytestmark = pytest.mark.zenoh

README = Path(__file__).resolve().parents[2] / "deploy" / "security" / "README.md"
REPO = README.parents[2]


def readme_block(step: str) -> str:
    """The fenced code block after ``<!-- step: STEP -->``."""
    m = re.search(rf"<!-- step: {step} -->\n```sh\n(.*?)```", README.read_text(), re.S)
    assert m, f"README has no {step!r} block"
    return m.group(1)


def commands(step: str) -> list[tuple[str, str]]:
    """(command, directory) per line of a block; the directory from its ``# ..., in DIR/``."""
    out = []
    for line in readme_block(step).splitlines():
        cmd, _, comment = line.partition("#")
        where = re.search(r"in (\S+)/", comment)
        out.append((cmd.strip(), where.group(1) if where else "."))
    return out


def _env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = f"{REPO}{os.pathsep}{env.get('PYTHONPATH', '')}"
    return env


@pytest.mark.parametrize("scheme", ["mtls", "usrpwd"])
def test_readme_secured_setup_on_loopback(tmp_path: Path, scheme: str) -> None:
    env = _env(tmp_path)
    port = free_port()
    setup = readme_block(f"setup-{scheme}")
    setup = setup.replace("LAPTOP_IP=192.168.1.10 PORT=7447", f"LAPTOP_IP=127.0.0.1 PORT={port}")
    r = run_text(["bash", "-euo", "pipefail", "-c", setup], cwd=tmp_path, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    for dev in ("laptop", "instructor", "web", "pi", "phone-cam0", "phone-cam1", "phone-cam2"):
        assert (tmp_path / dev / "zenoh.json5").exists()
    if scheme == "usrpwd":
        assert (tmp_path / "pi" / "zenoh.json5").stat().st_mode & 0o077 == 0  # holds a password

    start = commands("start")
    assert [c.split()[1] for c, _ in start] == ["router", "triangulator", "filter"] + [
        "segmenter"
    ] * 3
    with running_processes(10) as procs:
        logs = []
        for cmd, where in start:
            cmd = cmd.replace("--source 0", "--source virtual --max-fps 10")
            log = tmp_path / f"{len(procs)}.log"
            logs.append(log)
            with log.open("wb") as f:
                procs.append(
                    subprocess.Popen(
                        shlex.split(cmd), cwd=tmp_path / where, env=env, stdout=f, stderr=f
                    )
                )
            if cmd.startswith("portcas router"):
                deadline = time.monotonic() + 20
                while "listening" not in log.read_text() and time.monotonic() < deadline:
                    time.sleep(0.1)
        (status_cmd, status_dir) = commands("view")[1]
        assert status_cmd.startswith("portcas status --all --denials")
        snap: dict[str, object] = {}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            r = run_text(
                [*shlex.split(status_cmd), "--json"], cwd=tmp_path / status_dir, env=env, timeout=60
            )
            assert r.returncode in (0, 1), r.stderr
            snap = json.loads(r.stdout.strip().splitlines()[-1])
            box = snap["boxes"].get("box1", {})  # type: ignore[attr-defined]
            services = {(e["service"], e.get("identity")) for e in box.get("services", [])}
            published = {
                e["service"]: e.get("counters", {}).get("published", 0)
                for e in box.get("services", [])
            }
            if len(services) == 5 and min(published.values()) > 0:
                break
            time.sleep(1.0)
        text = ""
        for _ in range(3):  # the line as written (on a loaded host a reply can miss its 1 s)
            text = subprocess.run(
                shlex.split(status_cmd),
                cwd=tmp_path / status_dir,
                env=env,
                capture_output=True,
                text=True,
                timeout=60,
            ).stdout
            if "box box1" in text:
                break
        for p in procs:
            assert p.poll() is None, "a node stopped: " + "\n".join(
                log.read_text(errors="replace")[-2000:] for log in logs
            )
    assert services == {
        ("triangulator", "triangulator"),
        ("filter", "filter"),
        ("segmenter", "camera cam0"),
        ("segmenter", "camera cam1"),
        ("segmenter", "camera cam2"),
    }
    assert published["filter"] > 0 and published["triangulator"] > 0  # poses flow end to end
    assert snap["audit"] is not None  # the instructor may read the router's audit
    # honest nodes doing their jobs (box file, clock exchange, tokens, stats) are never refused
    assert snap["audit"]["denials"] == [] and snap["audit"]["refused"] == []  # type: ignore[index]
    assert "box box1" in text and "[camera cam0]" in text and "router audit:" in text

"""One router for a classroom: each box's identities reach only their own box."""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deploy.security import new_password, render, render_classroom, write_dictionary
from lab.router import start_router
from portcas import wire
from portcas.errors import ConfigError, WireFormatError
from portcas.session import ZenohSettings, free_port, open_session

pytestmark = pytest.mark.zenoh


def _box(b: str) -> dict[str, str]:
    return {
        "BOX": b,
        "CAM0": "cam0",
        "CAM1": "cam1",
        "CAM2": "cam2",
        "PHONE0": f"{b}-phone0",
        "PHONE1": f"{b}-phone1",
        "PHONE2": f"{b}-phone2",
        "PI": f"{b}-pi",
        "LAPTOP": f"{b}-laptop",
        "WEB": f"{b}-web",
    }


def test_classroom_router_keeps_boxes_apart(tmp_path: Path) -> None:
    """A phone or Pi of box A cannot inject into box B; a laptop of B cannot read box A."""
    boxes = [_box("lab-a"), _box("lab-b")]
    users = {
        b[k]: new_password()
        for b in boxes
        for k in ("PHONE0", "PHONE1", "PHONE2", "PI", "LAPTOP", "WEB")
    }
    write_dictionary(tmp_path / "users.txt", users)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    render_classroom(
        "router-usrpwd-acl.json5",
        boxes,
        tmp_path / "router.json5",
        LISTEN=ep,
        DICTIONARY=str(tmp_path / "users.txt"),
        INSTRUCTOR="teacher",
    )

    def join(user: str) -> Any:
        role = "phone" if "phone" in user else user.rsplit("-", 1)[1]
        f = tmp_path / f"{user}.json5"
        render(f"peer-usrpwd-{role}.json5", f, CONNECT=ep, USER=user, PASSWORD=users[user])
        return open_session(
            ZenohSettings(mode="client", connect=(), config_file=f, require_router=True)
        )

    sessions: list[Any] = []
    with start_router(ep, tmp_path / "router.json5"):
        try:
            phone_a, pi_b, lap_a, lap_b = (
                join(u) for u in ("lab-a-phone0", "lab-b-pi", "lab-a-laptop", "lab-b-laptop")
            )
            sessions += [phone_a, pi_b, lap_a, lap_b]
            got: dict[str, list[str]] = {"a": [], "b": [], "b_reads_a": []}

            def keep(into: list[str], cls: type[wire.Message]) -> Any:
                def on(sample: Any) -> None:
                    with contextlib.suppress(WireFormatError):
                        wire.decode(sample.payload.to_bytes(), cls)
                        into.append(str(sample.key_expr))

                return on

            subs = [
                lap_a.declare_subscriber(wire.key_markers("lab-a"), keep(got["a"], wire.Markers)),
                lap_a.declare_subscriber(wire.key_pose("lab-a"), keep(got["a"], wire.Pose)),
                lap_b.declare_subscriber(wire.key_markers("lab-b"), keep(got["b"], wire.Markers)),
                lap_b.declare_subscriber(wire.key_pose("lab-b"), keep(got["b"], wire.Pose)),
                lap_b.declare_subscriber(
                    wire.key_all("lab-a"), keep(got["b_reads_a"], wire.Markers)
                ),
            ]
            time.sleep(0.5)
            det = (wire.MarkerDetection("left", np.array([640.0, 360.0]), 50.0),)
            for box in ("lab-a", "lab-b"):
                phone_a.put(
                    wire.key_markers(box, "cam0"),
                    wire.encode(wire.Markers(box, "cam0", 1, 0, 1280, 720, det)),
                )
                pose = wire.Pose(
                    box,
                    "left",
                    1,
                    0,
                    np.zeros(3),
                    np.zeros(3),
                    np.eye(3),
                    np.array([0.0, 0, 1]),
                    "tracking",
                )
                pi_b.put(wire.key_pose(box, "left"), wire.encode(pose))
            deadline = time.monotonic() + 10
            while (len(got["a"]) < 1 or len(got["b"]) < 1) and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.3)  # anything that should not arrive has had its chance
            for s in subs:
                s.undeclare()
        finally:
            for s in sessions:
                s.close()
    assert got["a"] == [wire.key_markers("lab-a", "cam0")]  # phone A into A only; Pi B not into A
    assert got["b"] == [wire.key_pose("lab-b", "left")]  # Pi B into B; phone A not into B
    assert got["b_reads_a"] == []  # laptop B cannot read box A


def test_classroom_refuses_shared_identities() -> None:
    """Two boxes naming the same device identity would share permissions: refused."""
    a, b = _box("lab-a"), _box("lab-b")
    b["PI"] = a["PI"]
    with pytest.raises(ConfigError, match="lab-a-pi"):
        render_classroom(
            "router-mtls-acl.json5",
            [a, b],
            LISTEN="tls/127.0.0.1:1",
            CA="c",
            CERT="c",
            KEY="k",
            INSTRUCTOR="teacher",
        )


def test_classroom_config_prefixes_every_id() -> None:
    """Rules, subjects and policies of each box carry the box id, once per box."""
    import zenoh

    text = render_classroom(
        "router-mtls-acl.json5",
        [_box("b1"), _box("b2"), _box("b3")],
        LISTEN="tls/127.0.0.1:1",
        CA="c",
        CERT="c",
        KEY="k",
        INSTRUCTOR="teacher",
    )
    acl = json.loads(zenoh.Config.from_json5(text).get_json("access_control"))
    assert len(acl["subjects"]) == 19 and len(acl["policies"]) == 19  # + the instructor, once
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))
    assert all(i.split(":")[0] in ("b1", "b2", "b3") or i.startswith("instructor") for i in ids)
    # every rule of box b2 is about b2's keys, except learning of subscriptions (no data)
    assert all(
        k.startswith("portcas/b2/") or (r["id"] == "b2:any-matching" and r["flows"] == ["egress"])
        for r in acl["rules"]
        if r["id"].startswith("b2:")
        for k in r["key_exprs"]
    )

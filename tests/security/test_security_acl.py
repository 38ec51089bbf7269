"""Authenticated routers on loopback: who may inject and who may read, per identity.

A ``portcas router`` subprocess runs each shipped router template (mTLS and user/password, both
with the deny-by-default ACL), rendered with a free ``127.0.0.1`` port and temporary credentials.
Devices join with the shipped node templates. Receivers decode every sample with ``portcas.wire``
and count what they accepted.
"""

from __future__ import annotations

import time

import pytest

from lab.security import (
    BOX,
    RATE_S,
    Inbox,
    Net,
    listening,
    markers,
    paced,
    pose,
    sessions,
    sim,
    wait,
)
from portcas import wire
from portcas.errors import ConfigError

pytestmark = pytest.mark.zenoh


def test_authorised_identities_deliver_their_own_topics(net: Net) -> None:
    """A phone's own markers reach the Pi and the laptop; the Pi's poses and laptop's sim state arrive."""
    with sessions(net, "phone-cam0", "pi", "laptop", "laptop") as (phone, pi, laptop, laptop2):
        pi_markers, lap_markers, lap_poses, lap_sim = listening(
            (pi, "markers"), (laptop, "markers"), (laptop, "pose"), (laptop2, "sim")
        )
        for i in paced(5):
            phone.put(wire.key_markers(BOX, "cam0"), markers("cam0", i))
            pi.put(wire.key_pose(BOX, "left"), pose(i))
            laptop.put(wire.key_sim_state(BOX), sim(i))
        wait(
            lambda: min(len(x.accepted) for x in (pi_markers, lap_markers, lap_poses, lap_sim)) >= 5
        )
        assert len(pi_markers.accepted) == 5
        assert len(lap_markers.accepted) == 5
        assert len(lap_poses.accepted) == 5
        assert len(lap_sim.accepted) == 5


def test_phone_cannot_publish_another_cameras_markers_or_tracks(net: Net) -> None:
    """phone-cam0 putting cam1 markers, a pose or a sim state is dropped by the router."""
    with sessions(net, "phone-cam0", "pi", "laptop") as (phone, pi, laptop):
        pi_markers, lap_poses, lap_sim, lap_markers = listening(
            (pi, "markers"), (laptop, "pose"), (laptop, "sim"), (laptop, "markers")
        )
        for i in paced(5):
            for cam in ("cam1", "cam2"):
                phone.put(wire.key_markers(BOX, cam), markers(cam, i))
            phone.put(wire.key_pose(BOX, "left"), pose(i))
            phone.put(wire.key_sim_state(BOX), sim(i))
        time.sleep(RATE_S)
        phone.put(wire.key_markers(BOX, "cam0"), markers("cam0", 99))  # control: allowed
        wait(lambda: len(pi_markers.accepted) >= 1 and len(lap_markers.accepted) >= 1)
        assert pi_markers.received_keys() == [wire.key_markers(BOX, "cam0")]
        assert lap_markers.received_keys() == [wire.key_markers(BOX, "cam0")]
        assert lap_poses.accepted == []
        assert lap_sim.accepted == []


def test_only_pi_publishes_track_and_only_laptop_publishessim(net: Net) -> None:
    """The Pi's sim/markers puts and the laptop's track puts are dropped (their allowed ones pass)."""
    with sessions(net, "pi", "laptop", "laptop") as (pi, laptop, laptop2):
        lap_sim, lap_poses, lap_markers = listening(
            (laptop2, "sim"), (laptop2, "pose"), (laptop2, "markers")
        )
        for i in paced(5):
            pi.put(wire.key_sim_state(BOX), sim(i))
            pi.put(wire.key_markers(BOX, "cam0"), markers("cam0", i))
            laptop.put(wire.key_pose(BOX, "left"), pose(i))
        pi.put(wire.key_pose(BOX, "right"), pose(99))  # control: allowed, sent last
        laptop.put(wire.key_sim_state(BOX), sim(99))  # control: allowed, sent last
        wait(lambda: len(lap_poses.accepted) >= 1 and len(lap_sim.accepted) >= 1)
        assert [m.seq for _, m in lap_sim.accepted] == [99]
        assert [m.seq for _, m in lap_poses.accepted] == [99]
        assert lap_markers.accepted == []


def test_phone_identity_cannot_read_poses(net: Net) -> None:
    """A phone subscribing to track/** or sim/** receives nothing while the laptop does."""
    with sessions(net, "phone-cam1", "pi", "laptop") as (phone, pi, laptop):
        phone_poses, phone_markers, lap_poses = listening(
            (phone, "pose"), (phone, "markers"), (laptop, "pose")
        )
        for i in range(5):
            pi.put(wire.key_pose(BOX, "left"), pose(i))
        wait(lambda: len(lap_poses.accepted) >= 5)
        assert len(lap_poses.accepted) == 5
        assert phone_poses.accepted == []
        assert phone_markers.accepted == []


@pytest.mark.parametrize("rogue", ["rogue-none", "rogue-pi"])
def test_rogue_fails_at_start_up_with_a_reason(net: Net, rogue: str) -> None:
    """No credentials or wrong ones (other CA / wrong password): opening fails and says why."""
    for mode in ("client", "peer"):
        with pytest.raises(ConfigError, match="router|credentials"):
            net.join(rogue, mode=mode).close()


@pytest.mark.parametrize("rogue", ["rogue-none", "rogue-pi"])
def test_rogue_peer_can_neither_inject_nor_read(net: Net, rogue: str) -> None:
    """A rogue peer that opens anyway (no router check) reaches no one and hears nothing."""
    with sessions(net, "pi", "laptop") as (pi, laptop):
        rogue_session = net.join(rogue, mode="peer", require_router=False)
        try:
            assert list(rogue_session.info.routers_zid()) == []
            rogue_poses = Inbox(rogue_session, wire.key_all(BOX), wire.Pose)
            lap_poses, lap_markers = listening((laptop, "pose"), (laptop, "markers"))
            for i in range(5):
                rogue_session.put(wire.key_pose(BOX, "left"), pose(100 + i))
                rogue_session.put(wire.key_markers(BOX, "cam0"), markers("cam0", 100 + i))
                pi.put(wire.key_pose(BOX, "right"), pose(i))
            wait(lambda: len(lap_poses.accepted) >= 5)
            assert [m.seq for _, m in lap_poses.accepted] == [0, 1, 2, 3, 4]  # only the Pi's
            assert lap_markers.accepted == []
            # the rogue hears only its own local puts, never the Pi's
            assert all(m.seq >= 100 for _, m in rogue_poses.accepted)
        finally:
            rogue_session.close()

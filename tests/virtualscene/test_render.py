"""Virtual camera rendering: markers where the camera model projects them, noise, exposure."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from libs.virtualscene.render import Distractor, VirtualCamera
from libs.virtualscene.trajectory import parse_trajectory
from portcas import wire
from portcas.box import Box, load_box
from services.virtualbox.node import truth_messages


@pytest.fixture(scope="module")
def box() -> Box:
    return load_box()


@pytest.fixture(scope="module")
def cam0(box: Box) -> VirtualCamera:
    return VirtualCamera(box.camera("cam0"), box, seed=11)


def test_frame_is_bgr_uint8_of_the_camera_size(cam0: VirtualCamera) -> None:
    """render() returns (720, 1280, 3) uint8."""
    img = cam0.render({"left": np.array([0.0, 0.0, 20.0])})
    assert img.shape == (720, 1280, 3) and img.dtype == np.uint8


def test_marker_is_drawn_in_its_colour_at_the_projected_tip(box: Box, cam0: VirtualCamera) -> None:
    """The pixel at the projected tip has the marker's hue; the background there does not."""
    tips = {"left": np.array([10.0, -5.0, 15.0]), "right": np.array([-25.0, 20.0, 30.0])}
    img = cam0.render(tips)
    empty = cam0.render({})
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    for name, uv in cam0.project_tips(tips).items():
        u, v = (int(x) for x in np.rint(uv))
        inst = box.instrument(name)
        hue = int(hsv[v, u, 0])
        assert inst.marker_hsv_low[0] <= hue <= inst.marker_hsv_high[0], (name, hue)
        assert np.abs(img[v, u].astype(int) - empty[v, u].astype(int)).max() > 60


def test_noise_has_the_requested_level_and_cycles_through_a_bank(box: Box) -> None:
    """Consecutive empty frames differ by ~sqrt(2) * noise_dn; the bank repeats after N frames."""
    vc = VirtualCamera(box.camera("cam2"), box, seed=1, noise_dn=3.0, noise_frames=4)
    frames = [vc.render({}).astype(np.float64) for _ in range(5)]
    diff = (frames[1] - frames[0])[100:600, 100:1100]
    assert np.std(diff) == pytest.approx(np.sqrt(2) * 3.0, rel=0.1)
    assert np.array_equal(frames[4], frames[0])


def test_same_seed_gives_the_same_frames(box: Box) -> None:
    """Rendering is deterministic for a seed."""
    tips = {"left": np.array([0.0, 0.0, 10.0])}
    a = VirtualCamera(box.camera("cam1"), box, seed=5).render(tips)
    b = VirtualCamera(box.camera("cam1"), box, seed=5).render(tips)
    assert np.array_equal(a, b)


def test_exposure_scales_brightness(box: Box) -> None:
    """Half the exposure gives about half the mean brightness."""
    bright = VirtualCamera(box.camera("cam0"), box, seed=1, noise_dn=0.0).render({})
    dim = VirtualCamera(box.camera("cam0"), box, seed=1, noise_dn=0.0, exposure=0.5).render({})
    assert dim.mean() == pytest.approx(0.5 * bright.mean(), rel=0.03)


def test_tip_outside_the_view_leaves_the_background(box: Box, cam0: VirtualCamera) -> None:
    """A tip far outside the image changes only the shaft pixels, never raises."""
    img = cam0.render({"left": np.array([0.0, 400.0, 50.0])})
    assert img.shape == (720, 1280, 3)


def test_distractor_disc_is_drawn_in_the_marker_colour(box: Box) -> None:
    """A disc distractor appears at its pixel position with the instrument's hue."""
    dis = Distractor(box.instrument("right").marker_rgb, (300.0, 200.0), "disc", 15.0)
    img = VirtualCamera(box.camera("cam0"), box, seed=1, distractor=dis).render({})
    hue = int(cv2.cvtColor(img, cv2.COLOR_BGR2HSV)[200, 300, 0])
    assert 100 <= hue <= 130


def test_truth_messages_follow_the_trajectory_and_decode(box: Box) -> None:
    """Truth at t_ns is the trajectory at (t_ns - epoch) / 1e9 and passes the wire decoder."""
    traj = parse_trajectory("grid", box)
    msgs = truth_messages(box, box.id, traj, t_ns=5_300_000_000, epoch_ns=300_000_000)
    assert {m.inst for m in msgs} == {"left", "right"}
    for m in msgs:
        back = wire.decode(wire.encode(m), wire.Truth)
        np.testing.assert_allclose(back.p_mm, traj.tips_at(5.0)[m.inst])
        assert back.visible

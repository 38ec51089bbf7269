"""The laparoscope's image: colours where the anatomy is, the standard LC orientation, the scope."""

from __future__ import annotations

import numpy as np

from services.simulator.render import CLASS_ID
from services.simulator.scope import Laparoscope
from services.simulator.sim import Simulator


def _centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


def test_screenshot_colours_show_liver_gallbladder_and_fat_where_they_are(sim: Simulator) -> None:
    """Where the segmentation says liver, the pixels are liver-red; gallbladder olive; fat yellow."""
    f = sim.render_frame(480, 270, segmentation=True)
    assert f.classes is not None
    rgb = f.rgb.astype(float)
    n = f.field.sum()
    seen = {}
    for name in ("liver", "gallbladder", "fat"):
        m = (f.classes == CLASS_ID[name]) & f.field
        seen[name] = m.sum() / n
        r, g, b = np.median(rgb[m], axis=0)
        if name == "liver":
            assert r > 45 and r > 1.8 * g and r > 1.8 * b, (name, r, g, b)
        elif name == "gallbladder":
            assert g > r and g > b and g > 30, (name, r, g, b)
        else:
            assert r > b + 50 and g > b + 30 and r > 100, (name, r, g, b)
    assert seen["liver"] > 0.10 and seen["gallbladder"] > 0.02 and seen["fat"] > 0.01, seen
    # Outside the scope's round field the frame is black (the optic's image is a circle).
    assert rgb[~f.field].mean() < 2.0
    for corner in (rgb[:30, :30], rgb[:30, -30:], rgb[-30:, :30], rgb[-30:, -30:]):
        assert corner.max() == 0


def test_default_view_is_the_standard_lc_orientation(sim: Simulator) -> None:
    """Liver above the gallbladder; the patient's right (-x) on the screen's left."""
    f = sim.render_frame(480, 270, segmentation=True)
    assert f.classes is not None
    liver = _centroid(f.classes == CLASS_ID["liver"])
    gb = _centroid(f.classes == CLASS_ID["gallbladder"])
    assert liver[1] < gb[1] - 20, (liver, gb)  # image rows grow downwards
    cam = sim.camera
    target = sim.anatomy.view_target_mm
    px, z = cam.project(np.array([target + [-30.0, 0, 0], target + [30.0, 0, 0]]), 480, 270)
    assert np.all(z > 0)
    assert px[0, 0] < 240 - 40 and px[1, 0] > 240 + 40  # patient's right left, left right
    # Cephalad and anterior is up: a point 30 mm cephalad of the target sits higher.
    up, _ = cam.project(target + np.array([0.0, 30.0, 10.0]), 480, 270)
    assert up[0, 1] < 135 - 20


def test_scope_pivots_about_the_umbilical_port_and_the_optic_is_angled() -> None:
    target = np.array([0.0, 20.0, 30.0])
    cam = Laparoscope.aimed_at(target)
    # The 30° view axis passes through the target.
    d = target - cam.tip_mm
    assert np.degrees(np.arccos(d @ cam.view_dir / np.linalg.norm(d))) < 0.5
    assert abs(np.degrees(np.arccos(cam.view_dir @ cam.shaft_dir)) - 30.0) < 1e-6
    port = cam.port_mm.copy()
    for move in ((10.0, 0, 0, 0), (0, -8.0, 0, 0), (0, 0, 25.0, 0), (0, 0, 0, 90.0)):
        cam.move(*move)
        # The tip stays on the shaft line through the port, whatever the move.
        off = cam.tip_mm - port
        assert np.linalg.norm(np.cross(off, cam.shaft_dir)) < 1e-6
        assert abs(np.linalg.norm(off) - cam.depth_mm) < 1e-6
    # Rolling the angled optic turns the view about the shaft but keeps the horizon level.
    before = cam.view_dir.copy()
    cam.move(roll_deg=90.0)
    assert abs(before @ cam.shaft_dir - cam.view_dir @ cam.shaft_dir) < 1e-9
    assert np.linalg.norm(before - cam.view_dir) > 0.3
    assert abs(cam.right_dir[2]) < 1e-9

"""The CVS judge's own geometry (pure numpy on synthetic images) and the expert's clip spots."""

from __future__ import annotations

import numpy as np

from services.simulator.render import CLASS_ID, Frame
from services.simulator.visual_cvs import (
    FreeCamera,
    _emerges_from_under_tool,
    _entering,
    _seen_past,
    _visible_fraction,
    _window_fat,
)


def _camera() -> FreeCamera:
    return FreeCamera(np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))


def test_a_tube_running_towards_the_scope_is_seen_in_front_of_its_centre_line() -> None:
    """Foreshortened, the ray through a centre-line sample meets the tube's surface r / sin(angle)
    in front of the axis; the sample is seen (the rule square to the view called it hidden)."""
    cam, w, h = _camera(), 320, 180
    radius = 3.0
    # A tube at 14.5° to the line of sight (sin = 0.25): its surface 12 mm in front of the axis.
    tang = np.array([0.0, 0.25, np.sqrt(1 - 0.25**2)])
    pts = np.array([0.0, -2.0, 100.0]) + np.linspace(0.0, 16.0, 9)[:, None] * tang
    classes = np.zeros((h, w), np.uint8)
    depth = np.full((h, w), 500.0, np.float32)
    dense = np.array([0.0, -2.0, 100.0]) + np.linspace(-1.0, 17.0, 400)[:, None] * tang
    px, z = cam.project(dense, w, h)
    ij = np.round(px).astype(int)
    classes[ij[:, 1], ij[:, 0]] = CLASS_ID["cystic_artery"]
    depth[ij[:, 1], ij[:, 0]] = z - radius / 0.25  # the ray through the axis meets the surface
    frame = Frame(np.zeros((h, w, 3), np.uint8), classes, depth, np.ones((h, w), bool))
    cid = CLASS_ID["cystic_artery"]
    seen, counted = _visible_fraction(frame, cam, pts, radius, cid, np.tile(tang, (9, 1)))
    assert counted == 9 and seen == 1.0
    square, _ = _visible_fraction(frame, cam, pts, radius, cid)  # taken square to the view
    assert square < 0.5  # most of it called hidden
    # Fat 8 mm in front of the surface still hides it.
    depth[classes == cid] -= 8.0
    classes[classes == cid] = CLASS_ID["fat"]
    hidden, _ = _visible_fraction(frame, cam, pts, radius, cid, np.tile(tang, (9, 1)))
    assert hidden == 0.0


def test_a_freed_attachment_is_seen_past_whatever_lies_behind_it() -> None:
    """Where a freed band ran, the image shows what lies behind: another band farther away, the
    liver, or a backdrop of a class the judge does not know; never tissue in front."""
    z = np.full(6, 90.0)
    plate, gb, tool = CLASS_ID["cystic_plate"], CLASS_ID["gallbladder"], CLASS_ID["tool"]
    backdrop = max(CLASS_ID.values()) + 1  # an unknown class (a new backdrop body)
    c = np.array([plate, CLASS_ID["liver"], backdrop, plate, gb, tool])
    d = np.array([98.0, 89.0, 140.0, 90.5, 70.0, 140.0])
    assert _seen_past(c, d, z).tolist() == [True, True, True, False, False, False]


def test_fat_on_the_edge_of_the_duct_is_its_sheath_not_the_window() -> None:
    h, w = 100, 160
    cls = np.zeros((h, w), np.uint8)
    cls[20:24, 20:140] = CLASS_ID["cystic_artery"]
    cls[76:80, 20:140] = CLASS_ID["cystic_duct"]
    open_px = np.zeros((h, w), bool)
    open_px[24:76, 20:140] = True
    cls[24:28, 60:100] = CLASS_ID["fat"]  # a strand's end on the artery's edge
    assert _window_fat(open_px, cls, margin_px=6.0) == 0.0
    assert _window_fat(open_px, cls, margin_px=0.0) > 0.02
    cls[45:55, 60:100] = CLASS_ID["peritoneum"]  # across the middle of the window
    assert _window_fat(open_px, cls, margin_px=6.0) > 0.08


class _Line:
    """A straight tube from ``a`` (its gallbladder end) to ``b``."""

    def __init__(self, a: np.ndarray, b: np.ndarray) -> None:
        self.a, self.b = a, b

    def point_at(self, t: float) -> np.ndarray:
        return self.a + t * (self.b - self.a)  # type: ignore[no-any-return]


def test_a_second_artery_entering_under_the_grasper_is_seen_coming_out_from_under_it() -> None:
    """double_artery: the small branch runs into the gallbladder under the grasper holding the
    neck; its end is hidden, but it comes out from under the instrument, so it counts."""
    cam, w, h = _camera(), 320, 180
    cls = np.zeros((h, w), np.uint8)
    cls[60:120, 40:200] = CLASS_ID["gallbladder"]
    tool = np.zeros((h, w), bool)
    tool[70:100, 150:210] = True  # the grasper's jaws on the neck
    branch = _Line(np.array([-25.0, 0.0, 100.0]), np.array([60.0, 0.0, 100.0]))
    px, _ = cam.project(np.array([branch.point_at(t) for t in np.linspace(0, 1, 200)]), w, h)
    ij = np.round(px).astype(int)
    cid = CLASS_ID["cystic_artery"]
    cls[ij[:, 1], ij[:, 0]] = cid
    cls[tool] = CLASS_ID["tool"]
    near_gb = cls == CLASS_ID["gallbladder"]
    assert tool[ij[0, 1], ij[0, 0]]  # its gallbladder end is under the instrument
    assert _emerges_from_under_tool(cls, tool, near_gb, cam, branch, 0, cid, 12.0)
    # The same instrument away from the gallbladder: nothing is seen entering.
    assert not _emerges_from_under_tool(
        cls, tool, np.zeros_like(near_gb), cam, branch, 0, cid, 12.0
    )
    # Under the instrument and never seen coming out: not seen.
    cls[ij[:, 1], ij[:, 0]] = 0
    assert not _emerges_from_under_tool(cls, tool, near_gb, cam, branch, 0, cid, 12.0)


def test_a_third_structure_glimpsed_entering_blocks_two_and_only_two() -> None:
    names = ["cystic_duct", "cystic_artery", "cystic_artery_2"]
    touching = list(names)
    two, glimpsed = _entering(
        names, touching, {"cystic_duct": 1.0, "cystic_artery": 0.95, "cystic_artery_2": 0.46}
    )
    assert two == ["cystic_duct", "cystic_artery"] and glimpsed == ["cystic_artery_2"]
    seen, glimpsed = _entering(
        names, touching[:2], {"cystic_duct": 1.0, "cystic_artery": 0.95, "cystic_artery_2": 0.46}
    )
    assert len(seen) == 2 and not glimpsed  # not touching the gallbladder: not entering it


def test_the_expert_clips_the_short_artery_square_where_it_lies_under_traction() -> None:
    """short_duct's artery is square to the applier only near its origin, beside the common
    hepatic duct: both patient-side clips go there (they used to fall back to a fixed 0.72,
    32° oblique), each within the limit wherever within a millimetre it lands."""
    from portcas.box import load_box
    from services.simulator.anatomy import build_anatomy, point_polyline_distance_mm
    from services.simulator.scripts import artery_clip_fractions, opening_traction_mm
    from services.simulator.task_model import CLIP_MAX_OBLIQUE_DEG
    from services.simulator.tissue import build_skin

    box = load_box(None)
    trocar = box.patient.to_patient(box.instrument(box.instrument_names[1]).port_mm)
    rest = build_anatomy("short_duct", 1)
    held = build_skin(rest).displaced(rest, opening_traction_mm(rest))
    ca = held.structure("cystic_artery")
    n = float(ca.arc_lengths_mm()[-1])
    p1, p2, spec, cut = artery_clip_fractions(held, trocar)

    def oblique(f: float) -> float:
        p = ca.point_at(f)
        u = (trocar - p) / np.linalg.norm(trocar - p)
        return float(np.degrees(np.arcsin(abs(float(ca.tangent_at(f) @ u)))))

    for f in (p1, p2):
        worst = max(oblique(g) for g in np.linspace(f - 1.0 / n, f + 1.0 / n, 5))
        assert worst < CLIP_MAX_OBLIQUE_DEG, (f, worst)
        chd = held.structure("common_hepatic_duct")
        assert point_polyline_distance_mm(ca.point_at(f)[None], chd.points_mm)[0] > chd.radius_mm
    assert abs(p1 - p2) * n >= 2.0  # two clips side by side, not on top of each other
    assert spec < cut < min(p1, p2)

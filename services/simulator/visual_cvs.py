"""The Critical View of Safety judged from what the scope shows (segmentation images).

At the CVS time-out the simulator renders two views, as SAGES asks surgeons to record them (the
CVS "doublet"): the **anterior** view (the trainee's laparoscope as it is) and the **posterior**
view (the hepatocystic triangle seen from behind, as when the gallbladder's neck is flipped; here a
virtual camera below and behind the triangle, with the cavity floor hidden). Each Strasberg
criterion is judged from the class-id images of those views (Endoscapes2023 definitions):

* ``triangle_cleared`` -- "only liver seen through the window between duct, artery and
  gallbladder": the window is the image polygon bounded by the cystic duct, the cystic artery and
  the neck; in each view it must be open (at least ``MIN_WINDOW_PX`` visible pixels) and fat or
  peritoneum may cover at most ``MAX_WINDOW_FAT`` of it, counted ``WINDOW_MARGIN_MM`` inside the
  duct and artery (tissue on their edge is their sheath: a divided strand's stump);
* ``lower_third_off_plate`` -- "the cystic plate visible behind the lower third": where each
  areolar attachment of the lower third runs from the gallbladder to its bed, the images show
  either the attachment (still attached: its own pixels in the instance image), or what lies
  past that path (freed: the plate, the liver, the cavity or anything farther, by depth), or
  tissue in front (not judged); at most ``MAX_PLATE_ATTACHED`` of the judged ones may be
  attached, and at least ``MIN_PLATE_SEEN`` must be judged;
* ``two_structures`` -- "exactly two tubular structures seen entering the gallbladder": a tubular
  structure is *seen entering* when its image touches the gallbladder's and at least
  ``MIN_SEEN_FRACTION`` of its length near the gallbladder is visible in the anterior view (a
  sample on its centre line counts when the pixel it projects to shows that structure at that
  depth, the tube's surface lying up to ``radius / sin(angle to the ray)`` in front of its axis
  where it runs towards the scope); the criterion needs exactly two such structures.
  ``neck_fat`` (fat round the neck in the image) is reported as evidence.

Pure apart from the renders (``judge(sim)`` renders; ``judge_frames`` is numpy on two ``Frame``s).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import tomllib

from services.simulator.anatomy import COLOURS_FILE, point_polyline_distance_mm
from services.simulator.render import CLASS_ID, CLASSES, TUBULAR, Frame
from services.simulator.scope import FOV_DEG, CameraOptics, _unit

WIDTH_PX = 960
HEIGHT_PX = 540
MIN_WINDOW_PX = 120  # at 960x540 (~11 px square): below this nothing to judge is shown
MAX_WINDOW_FAT = 0.04
WINDOW_MARGIN_MM = 2.0  # next to the duct and artery: their sheath, not the window
MAX_PLATE_ATTACHED = 0.2  # Strasberg: the lower third off the plate (task model's threshold)
MIN_PLATE_SEEN = 3  # attachments of the lower third that must be judged (attached or freed)
MIN_SEEN_FRACTION = 0.85
MIN_GLIMPSE_FRACTION = 0.2  # of a tube touching the gallbladder: seen, if only in part
MIN_RAY_SIN = 0.25  # a tube within ~15° of the line of sight: its depth no longer says much
END_PX = 24  # at 960x540: how near a tube's end its image must meet the gallbladder's
POSTERIOR_DISTANCE_MM = 80.0
_COVER_IDS = [CLASS_ID["fat"], CLASS_ID["peritoneum"]]
# What lies behind the lower third once it is off the plate: the plate (liver) or the cavity.
_PLATE_IDS = [CLASS_ID["liver"], CLASS_ID["wall"], CLASS_ID["background"]]
PLATE_SAMPLES = 9  # along each attachment's path, wall to bed
MIN_PLATE_GAP_SAMPLES = 3  # of those, seen past the path: the attachment is seen freed
PLATE_DEPTH_MM = 3.0  # beyond the path by this much: the image shows what lies behind it


@dataclass
class FreeCamera(CameraOptics):
    """A camera pose without a port (the posterior view): same optics as ``Laparoscope``."""

    tip_mm: np.ndarray
    view_dir: np.ndarray
    up_dir: np.ndarray
    fov_deg: float = FOV_DEG


@dataclass
class ViewJudgement:
    window_px: int
    window_fat: float
    plate_seen: int  # lower-third attachments judged in this view
    plate_attached: int  # of those, seen still attached
    seen: dict[str, float]  # tubular structure -> visible fraction of its length near the GB
    touching: list[str]  # tubular structures whose image touches the gallbladder's
    neck_fat: float
    plate_status: dict[int, bool] = field(default_factory=dict)  # attachment -> attached


@dataclass
class VisualCVS:
    """The visual judgement: per-criterion verdicts, the evidence, and the two photographs."""

    criteria: dict[str, bool]
    anterior: ViewJudgement
    posterior: ViewJudgement
    seen_entering: list[str]
    frames: dict[str, Frame] = field(default_factory=dict, repr=False)

    def summary(self) -> dict[str, Any]:
        def view(v: ViewJudgement) -> dict[str, Any]:
            return {
                "window_px": v.window_px,
                "window_fat": round(v.window_fat, 3),
                "plate_seen": v.plate_seen,
                "plate_attached": v.plate_attached,
                "seen": {k: round(x, 2) for k, x in v.seen.items()},
                "touching": v.touching,
                "neck_fat": round(v.neck_fat, 3),
            }

        return {
            "criteria": dict(self.criteria),
            "seen_entering": list(self.seen_entering),
            "anterior": view(self.anterior),
            "posterior": view(self.posterior),
        }


# ---------------------------------------------------------------- geometry of the judgement
def _triangle_polygon_mm(anatomy: Any) -> np.ndarray:
    """The hepatocystic window's outline: up the cystic duct, back down the cystic artery."""
    cd = anatomy.structure("cystic_duct")
    ca = anatomy.structure("cystic_artery")
    duct = np.array([cd.point_at(s) for s in np.linspace(0.0, 0.7, 12)])
    artery = np.array([ca.point_at(s) for s in np.linspace(0.7, 0.0, 12)])
    return np.vstack([duct, artery])


def triangle_centre_mm(anatomy: Any) -> np.ndarray:
    return _triangle_polygon_mm(anatomy).mean(axis=0)  # type: ignore[no-any-return]


def posterior_camera(anatomy: Any, fov_deg: float = FOV_DEG) -> FreeCamera:
    """The virtual 'gallbladder flipped' view: below and behind the triangle, looking up at it."""
    centre = triangle_centre_mm(anatomy)
    view = _unit(np.array([0.0, -0.25, 1.0]))  # from posterior-caudal towards anterior-cephalad
    tip = centre - POSTERIOR_DISTANCE_MM * view
    up = np.array([0.0, 1.0, 0.0]) - view[1] * view
    return FreeCamera(tip, view, _unit(up), fov_deg)


def _attachment_segments_mm(anatomy: Any, nodes_mm: np.ndarray) -> np.ndarray:
    """(A, 2, 3): where each lower-third attachment runs, from its node on the wall (as the
    mesh is now) to where it joins the liver bed."""
    which = anatomy.attachment_lower_third
    p0 = nodes_mm[anatomy.attachments[which]]
    liver = np.asarray(anatomy.attachment_liver_mm)
    if len(liver) != len(anatomy.attachments):  # no bed points: a short band off the wall
        return np.stack(  # type: ignore[no-any-return]
            [
                p0 + 0.8 * anatomy.gallbladder.shape.bed_dir,
                p0 + 3.5 * anatomy.gallbladder.shape.bed_dir,
            ],
            axis=1,
        )
    return np.stack([p0, liver[which]], axis=1)  # type: ignore[no-any-return]


def _focal_px(cam: Any, height_px: int) -> float:
    """Pixels per mm at 1 mm depth (so a length in mm at depth z spans f / z px)."""
    return 0.5 * height_px / float(np.tan(np.radians(cam.fov_deg) / 2))


def _fill(px: np.ndarray, shape: tuple[int, int], poly: bool) -> np.ndarray:
    import cv2

    mask = np.zeros(shape, np.uint8)
    ok = np.all(np.isfinite(px), axis=1)
    if ok.sum() < 3:
        return mask.astype(bool)
    pts = np.round(px[ok]).astype(np.int32)
    if poly:
        cv2.fillPoly(mask, [pts], 1)
    else:
        hull = cv2.convexHull(pts)
        cv2.fillConvexPoly(mask, hull, 1)
    return mask.astype(bool)


def _surface_depth_tolerance_mm(
    cam: Any, pts_mm: np.ndarray, tangents: np.ndarray, radius_mm: float
) -> np.ndarray:
    """How far in front of a centre-line sample its tube's visible surface may lie (N,): the ray
    through the sample meets the tube ``radius / sin(angle between ray and tube)`` before its
    axis, so a tube running towards the scope is seen well in front of its centre line."""
    ray = pts_mm - cam.tip_mm
    ray = ray / np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
    sin = np.linalg.norm(np.cross(ray, tangents), axis=1)
    return radius_mm / np.maximum(sin, MIN_RAY_SIN) + 3.0  # type: ignore[no-any-return]


def _visible_fraction(
    frame: Frame,
    cam: Any,
    pts_mm: np.ndarray,
    radius_mm: float,
    class_id: int,
    tangents: np.ndarray | None = None,
) -> tuple[float, int]:
    """Fraction of the centre-line samples that the image shows as this structure (and how many
    samples were not hidden by an instrument); ``tangents`` (N, 3): the tube's direction at each
    sample (foreshortening; without them the tube is taken as square to the view)."""
    assert frame.classes is not None and frame.depth_mm is not None
    h, w = frame.classes.shape
    px, z = cam.project(pts_mm, w, h)
    if tangents is None:
        tol = np.full(len(pts_mm), radius_mm + 3.0)
    else:
        tol = _surface_depth_tolerance_mm(cam, pts_mm, tangents, radius_mm)
    ok = (z > 5) & np.all(np.isfinite(px), axis=1)
    ij = np.round(px).astype(np.int64)
    # The neighbourhood looked at round each sample: 3x3 px at 960x540, the same part of the
    # field at any other size (at half size, the pixel itself).
    r = round(np.sqrt(w * h / (WIDTH_PX * HEIGHT_PX)) - 1e-9)
    b = max(r, 1)
    ok &= (ij[:, 0] >= b) & (ij[:, 0] < w - b) & (ij[:, 1] >= b) & (ij[:, 1] < h - b)
    seen = 0
    counted = 0
    for k in np.flatnonzero(ok):
        x, y = ij[k]
        patch = frame.classes[y - r : y + r + 1, x - r : x + r + 1]
        if np.all(patch == CLASS_ID["tool"]):
            continue  # an instrument in front: neither seen nor hidden by tissue
        if not np.isin(patch, _COVER_IDS + [class_id]).any():
            # Something that is not dissected away (liver, gallbladder, another tube) is in
            # front: the sample is neither seen nor hidden by fat.
            continue
        counted += 1
        dpatch = frame.depth_mm[y - r : y + r + 1, x - r : x + r + 1]
        hit = (patch == class_id) & (np.abs(dpatch - z[k]) < tol[k])
        if hit.any() and bool(frame.field[y, x]):
            seen += 1
    return (seen / counted if counted else 0.0), counted


def _seen_past(c: np.ndarray, d_mm: np.ndarray, z_mm: np.ndarray) -> np.ndarray:
    """Samples (N,) along where an attachment ran, with the class ``c`` and depth ``d_mm`` the
    image shows there and the place's own depth ``z_mm``: True where the image shows what lies
    past that place (anything farther; or the plate, liver or cavity just behind it). An
    instrument, or tissue at or in front of the place, tells nothing either way."""
    past = (d_mm > z_mm + PLATE_DEPTH_MM) | (
        np.isin(c, _PLATE_IDS) & (d_mm > z_mm - PLATE_DEPTH_MM)
    )
    return past & (c != CLASS_ID["tool"])  # type: ignore[no-any-return]


def _window_fat(open_px: np.ndarray, cls: np.ndarray, margin_px: float) -> float:
    """Fraction of the open window covered by fat or peritoneum, counted ``margin_px`` inside
    the cystic duct and artery: tissue on a bounding structure's edge is its sheath, not the
    window."""
    import cv2

    bounds = np.isin(cls, [CLASS_ID["cystic_duct"], CLASS_ID["cystic_artery"]])
    k = 2 * round(margin_px) + 1
    if k > 1:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        bounds = cv2.dilate(bounds.astype(np.uint8), disc).astype(bool)
    inner = open_px & ~bounds
    fatlike = np.isin(cls, _COVER_IDS)
    return float((inner & fatlike).sum() / max(int(inner.sum()), 1))


def _emerges_from_under_tool(
    cls: np.ndarray,
    tool: np.ndarray,
    near_gb: np.ndarray,
    cam: Any,
    s: Any,
    end: int,
    cid: int,
    end_px: float,
) -> bool:
    """The tube's ``end`` (0: its first point) lies under an instrument that lies on the
    gallbladder (the grasper holding the neck), and the image shows the tube coming out from
    under that instrument: it is seen running into the gallbladder under it."""
    h, w = cls.shape
    t = np.linspace(0.0, 0.5, 26) if end == 0 else np.linspace(1.0, 0.5, 26)
    px, z = cam.project(np.array([s.point_at(float(x)) for x in t]), w, h)
    ij = np.round(px).astype(np.int64)
    ok = (z > 5) & np.all(np.isfinite(px), axis=1)
    ok &= (ij[:, 0] >= 1) & (ij[:, 0] < w - 1) & (ij[:, 1] >= 1) & (ij[:, 1] < h - 1)
    if not ok[0] or not tool[ij[0, 1], ij[0, 0]]:
        return False
    x0, y0 = ij[0]
    r = max(1, round(end_px))
    if not near_gb[max(0, y0 - r) : y0 + r + 1, max(0, x0 - r) : x0 + r + 1].any():
        return False  # an instrument over the end, but not on the gallbladder
    for k in range(1, len(t)):
        if not ok[k]:
            return False
        x, y = ij[k]
        if tool[y, x]:
            continue
        return bool((cls[y - 1 : y + 2, x - 1 : x + 2] == cid).any())  # out from under it
    return False


def judge_view(
    frame: Frame,
    cam: Any,
    anatomy: Any,
    nodes_mm: np.ndarray,
    attachment_ids: list[int] | None = None,
) -> ViewJudgement:
    import cv2

    assert frame.classes is not None
    cls = frame.classes
    h, w = cls.shape
    scale = (w * h) / (WIDTH_PX * HEIGHT_PX)
    tool = cls == CLASS_ID["tool"]
    fatlike = (cls == CLASS_ID["fat"]) | (cls == CLASS_ID["peritoneum"])
    gbm = cls == CLASS_ID["gallbladder"]
    tube = np.isin(cls, [CLASS_ID[n] for n in TUBULAR])
    # 1. The window between duct, artery and gallbladder.
    px, z = cam.project(_triangle_polygon_mm(anatomy), w, h)
    window = _fill(px, (h, w), poly=True) & frame.field if np.all(z > 5) else np.zeros_like(gbm)
    open_px = window & ~tube & ~gbm & ~tool
    window_px = int(open_px.sum())
    zs = z[z > 5]
    margin_px = WINDOW_MARGIN_MM * _focal_px(cam, h) / float(np.median(zs)) if len(zs) else 0.0
    window_fat = _window_fat(open_px, cls, margin_px)
    # 2. The cystic plate behind the lower third: per attachment, is it seen (its own pixels in
    # the instance image), or is the plate seen through the gap where it ran?
    plate_seen = plate_attached = 0
    status: dict[int, bool] = {}
    lower = np.flatnonzero(anatomy.attachment_lower_third)
    for j, seg in enumerate(_attachment_segments_mm(anatomy, nodes_mm)):
        body = attachment_ids[lower[j]] if attachment_ids is not None else -1
        if (
            body >= 0
            and frame.instances is not None
            and int(np.sum((frame.instances == body) & frame.field)) >= 3
        ):
            plate_seen += 1
            plate_attached += 1
            status[j] = True
            continue
        # Freed: the image shows what lies past the place where it ran (the plate, the liver,
        # the cavity or anything else behind it); something in front of that place tells
        # nothing either way.
        pts = seg[0] + np.linspace(0.1, 0.9, PLATE_SAMPLES)[:, None] * (seg[1] - seg[0])
        px, z = cam.project(pts, w, h)
        ij = np.round(px).astype(np.int64)
        inside = (z > 5) & np.all(np.isfinite(px), axis=1)
        inside &= (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        ij, z = ij[inside], z[inside]
        if not len(ij):
            continue
        c = cls[ij[:, 1], ij[:, 0]]
        d = (
            frame.depth_mm[ij[:, 1], ij[:, 0]]
            if frame.depth_mm is not None
            else np.full(len(ij), np.inf)
        )
        seen_past = _seen_past(c, d, z) & frame.field[ij[:, 1], ij[:, 0]]
        if int(seen_past.sum()) >= MIN_PLATE_GAP_SAMPLES:
            plate_seen += 1
            status[j] = False
    # 3. Tubular structures seen entering the gallbladder.
    near_gb = cv2.dilate(gbm.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    seen: dict[str, float] = {}
    touching: list[str] = []
    for s in anatomy.structures:
        name = getattr(s, "cls", s.name)  # the physics' class for it (variants name theirs)
        if name not in CLASS_ID:
            name = "other_duct" if s.kind == "duct" else "other_artery"
        cid = CLASS_ID[name]
        # Entering, not passing by: the tube's image meets the gallbladder's where it ends
        # (a bile duct running behind the neck touches the gallbladder's image mid-length).
        ends_px, ends_z = cam.project(s.points_mm[[0, -1]], w, h)
        at_end = np.zeros((h, w), dtype=np.uint8)
        for (ex, ey), ez in zip(ends_px, ends_z, strict=True):
            if ez > 5 and -w < ex < 2 * w and -h < ey < 2 * h:
                cv2.circle(at_end, (int(ex), int(ey)), int(END_PX * np.sqrt(scale)), 1, -1)
        if (near_gb & (cls == cid) & at_end.astype(bool)).sum() >= 6 * scale or any(
            _emerges_from_under_tool(cls, tool, near_gb, cam, s, end, cid, END_PX * np.sqrt(scale))
            for end in (0, 1)
        ):
            touching.append(s.name)
        ts = np.linspace(0.02, 0.8, 20)
        pts = np.array([s.point_at(t) for t in ts])
        tangents = np.array([s.tangent_at(t) for t in ts])
        # Where it runs into another tube (the junction) it cannot be seen apart from it.
        free = np.ones(len(pts), dtype=bool)
        for o in anatomy.structures:
            if o is not s:
                d = point_polyline_distance_mm(pts, o.points_mm)
                free &= d > o.radius_mm + s.radius_mm + 1.0
        if free.sum() >= 5:
            pts, tangents = pts[free], tangents[free]
        seen[s.name], _ = _visible_fraction(frame, cam, pts, s.radius_mm, cid, tangents)
    # Fat on the neck: the ring round the gallbladder's neck third in the image.
    shape = anatomy.gallbladder.shape
    neck_pts = shape.point(
        np.repeat(np.linspace(0.0, 0.3, 6), 12), np.tile(np.linspace(0, 2 * np.pi, 12), 6), 1.25
    )
    px, z = cam.project(neck_pts, w, h)
    ring = _fill(px[z > 5], (h, w), poly=False) & frame.field & ~gbm & ~tool & ~tube
    neck_fat = float((ring & fatlike).sum() / max(int(ring.sum()), 1))
    return ViewJudgement(
        window_px, window_fat, plate_seen, plate_attached, seen, touching, neck_fat, status
    )


def _entering(
    names: list[str], touching: list[str], seen: dict[str, float]
) -> tuple[list[str], list[str]]:
    """The tubes seen entering the gallbladder (touching it where they end, and seen along
    ``MIN_SEEN_FRACTION`` of their length), and those only glimpsed entering (partly seen): one
    more structure that may enter, so "two and only two" cannot be confirmed while it is hidden."""
    entering = [n for n in names if n in touching and seen[n] >= MIN_SEEN_FRACTION]
    glimpsed = [
        n for n in names if n in touching and MIN_GLIMPSE_FRACTION <= seen[n] < MIN_SEEN_FRACTION
    ]
    return entering, glimpsed


def judge_frames(
    anterior: Frame,
    posterior: Frame,
    cams: tuple[Any, Any],
    anatomy: Any,
    nodes_mm: np.ndarray | None = None,
    attachment_ids: list[int] | None = None,
) -> VisualCVS:
    """Judge the doublet; ``attachment_ids``: the pybullet body of each cystic-plate attachment
    (-1 once freed), to read attachments in the instance image."""
    nodes = anatomy.gallbladder.mesh.nodes_mm if nodes_mm is None else nodes_mm
    a = judge_view(anterior, cams[0], anatomy, nodes, attachment_ids)
    p = judge_view(posterior, cams[1], anatomy, nodes, attachment_ids)
    scale = anterior.rgb.shape[0] * anterior.rgb.shape[1] / (WIDTH_PX * HEIGHT_PX)
    # The window must be shown in the trainee's (anterior) view; where a view shows it, no fat.
    shown = [v for v in (a, p) if v.window_px >= MIN_WINDOW_PX * scale]
    cleared = a in shown and all(v.window_fat <= MAX_WINDOW_FAT for v in shown)
    # Each attachment judged in the views that show it: attached if either shows it attached.
    status = {**p.plate_status, **a.plate_status}
    for j, att in p.plate_status.items():
        status[j] = status[j] or att
    n_judged, n_attached = len(status), sum(status.values())
    plate_ok = n_judged >= MIN_PLATE_SEEN and n_attached <= MAX_PLATE_ATTACHED * n_judged
    # Seen in the trainee's (anterior) view: fat and peritoneum lie in front of the structures,
    # and from behind the neck hides their entry (a bile duct running behind the neck looks as
    # if it ran into it there).
    seen_entering, glimpsed = _entering([s.name for s in anatomy.structures], a.touching, a.seen)
    two = len(seen_entering) == 2 and not glimpsed
    crit = {"triangle_cleared": cleared, "lower_third_off_plate": plate_ok, "two_structures": two}
    return VisualCVS(crit, a, p, seen_entering, {"anterior": anterior, "posterior": posterior})


def judge(sim: Any, width_px: int = WIDTH_PX, height_px: int = HEIGHT_PX) -> VisualCVS:
    """Render the CVS doublet of ``sim`` (a ``Simulator``) and judge each criterion from it."""
    r = sim.renderer
    r.effects.advance(sim.t_s)
    # The scope as it is now, with its axes fixed: the same rays, and each projection below
    # costs no rotations (the scope recomputes them per call).
    front_cam: Any = sim.camera
    if hasattr(front_cam, "frame_axes"):
        tip, _, up, view = front_cam.frame_axes()
        front_cam = FreeCamera(tip, view, up, front_cam.fov_deg)
    front = r.render(front_cam, width_px, height_px, segmentation=True)
    now = getattr(sim, "now", sim.anatomy)  # the anatomy as traction holds it now
    back_cam = posterior_camera(now, sim.camera.fov_deg)
    physics = sim.physics
    # The cavity floor would block the view from behind, and the instruments work from the
    # front: neither is in this photograph.
    hidden = [
        b for b in (getattr(physics, "wall_body", -1), getattr(physics, "back_body", -1)) if b >= 0
    ]
    hidden += list(getattr(physics, "backdrop", {}))  # the bowel and omentum on the floor
    hidden += [int(b) for b in getattr(physics, "tool_body", {}).values()]
    saved = [physics.c.getBasePositionAndOrientation(b) for b in hidden]
    for b in hidden:
        physics.c.resetBasePositionAndOrientation(b, [0.0, 0.0, -5.0], [0, 0, 0, 1])
    try:
        back = r.render(back_cam, width_px, height_px, segmentation=True)
    finally:
        for b, (pos, orn) in zip(hidden, saved, strict=True):
            physics.c.resetBasePositionAndOrientation(b, pos, orn)
    ids = [int(b) for b in getattr(physics, "attachment_bodies", [])] or None
    return judge_frames(front, back, (front_cam, back_cam), now, sim.nodes_mm, ids)


def class_colours(classes: np.ndarray) -> np.ndarray:
    """A false-colour RGB image of a class-id image (for the report's evidence panel)."""
    rng = np.random.default_rng(7)
    pal = rng.integers(40, 255, (len(CLASSES), 3)).astype(np.uint8)
    pal[CLASS_ID["background"]] = 0
    fixed = tomllib.loads(COLOURS_FILE.read_text(encoding="utf-8"))["classes"]
    for k, v in fixed.items():
        pal[CLASS_ID[k]] = v
    return pal[classes]  # type: ignore[no-any-return]

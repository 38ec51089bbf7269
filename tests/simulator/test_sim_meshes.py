"""What the trainee sees is tissue, not a model: smooth tubes, uneven plate bands, no void."""

from __future__ import annotations

import numpy as np

from services.simulator.meshes import TILE_MM, capsule, plate_band
from services.simulator.render import CLASS_ID
from services.simulator.sim import Simulator


def test_a_chain_link_is_a_smooth_round_capsule_whose_texture_runs_on() -> None:
    """Every vertex on the capsule's surface (radius from its axis segment), normals outward,
    rounded ends (not pybullet's pointed hull), and two links meet at the same texture v."""
    r, length = 2.0, 3.0
    m = capsule(length, r, v0_mm=10.0)
    v = m.vertices_mm
    axis = np.stack([np.zeros(len(v)), np.zeros(len(v)), np.clip(v[:, 2], -1.5, 1.5)], 1)
    radial = v - axis
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), r, atol=1e-9)
    cos = np.einsum("ij,ij->i", m.normals, radial / r)
    assert cos.min() > 0.999
    # Round ends: 0.3 r from the tip the end is already about 0.7 r wide (a point: 0.3 r).
    tip = v[:, 2].max()
    assert tip == 1.5 + r
    near_tip = v[v[:, 2] > tip - 0.3 * r]
    assert np.linalg.norm(near_tip[:, :2], axis=1).max() > 0.45 * r
    # The next link starts where this one ends: the same v at the shared ring.
    nxt = capsule(length, r, v0_mm=10.0 + length)
    v_end = m.uv[np.isclose(v[:, 2], 1.5) & np.isclose(np.linalg.norm(radial, axis=1), r), 1]
    v_start = nxt.uv[np.isclose(nxt.vertices_mm[:, 2], -1.5), 1]
    np.testing.assert_allclose(v_end.max(), (10.0 + length) / TILE_MM)
    np.testing.assert_allclose(v_start.min(), (10.0 + length) / TILE_MM)


def test_cystic_plate_bands_are_uneven_webs_not_a_comb() -> None:
    """Bands of one row differ in width (seeded), are wider than thick, fan out towards the
    liver and run the whole way from the gallbladder to the bed."""
    rng = np.random.default_rng(1)
    p0, p1, across = np.zeros(3), np.array([0.0, 0.0, 20.0]), np.array([1.0, 0.0, 0.0])
    widths, fans = [], []
    for _ in range(12):
        b = plate_band(p0, p1, 1.0, across, 2.0, rng).vertices_mm
        assert b[:, 2].min() < 0.5 and b[:, 2].max() > 19.5
        low, high = b[b[:, 2] < 5.0], b[b[:, 2] > 15.0]
        widths.append(np.ptp(b[:, 0]))
        fans.append(np.ptp(high[:, 0]) / np.ptp(low[:, 0]))
        assert np.ptp(b[:, 0]) > 2.0 * np.ptp(b[:, 1])  # a web, not a rod
    assert np.std(widths) / np.mean(widths) > 0.08
    assert np.median(fans) > 1.1


def test_drawn_structures_are_meshes_and_the_posterior_view_has_no_void(sim: Simulator) -> None:
    """No duct, artery or plate band is drawn as pybullet's capsule (a faceted hull), and the
    posterior CVS photograph shows tissue all round the triangle, not black space."""
    from services.simulator import visual_cvs

    ph = sim.physics
    c = ph.c
    bodies = [b for group in ph.structure_bodies for b in group] + list(ph.attachment_bodies)
    assert bodies
    for b in bodies:
        assert c.getVisualShapeData(b)[0][2] == ph.pb.GEOM_MESH
    r = sim.renderer
    back = visual_cvs.posterior_camera(sim.now, sim.camera.fov_deg)
    hidden = [ph.wall_body, ph.back_body, *ph.backdrop]
    saved = [c.getBasePositionAndOrientation(b) for b in hidden]
    for b in hidden:  # as the judge takes it
        c.resetBasePositionAndOrientation(b, [0.0, 0.0, -5.0], [0, 0, 0, 1])
    try:
        f = r.render(back, 480, 270, segmentation=True)
    finally:
        for b, (pos, orn) in zip(hidden, saved, strict=True):
            c.resetBasePositionAndOrientation(b, pos, orn)
    assert f.classes is not None
    void = (f.classes == CLASS_ID["background"]) & f.field
    assert void.sum() / f.field.sum() < 0.02
    # What fills it is dim tissue, not black.
    wall = (f.classes == CLASS_ID["wall"]) & f.field
    assert wall.sum() / f.field.sum() > 0.1
    assert np.median(f.rgb[wall].astype(float).sum(axis=1)) > 30

"""Procedural anatomy: valid tet meshes, seeded variants, our VTK writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from portcas.errors import ConfigError
from services.simulator.anatomy import (
    SCENARIOS,
    build_anatomy,
    orient_tets,
    pick_scenario,
    point_polyline_distance_mm,
    read_vtk,
    segment_segment_distance_mm,
    tet_volumes_mm3,
    write_vtk,
)


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("seed", [0, 7])
def test_every_tet_of_every_generated_mesh_has_positive_volume(scenario: str, seed: int) -> None:
    """All tets positively oriented, FEM body within the real-time node budget, finer render mesh."""
    a = build_anatomy(scenario, seed)
    m = a.gallbladder.mesh
    vol = m.volumes_mm3()
    assert np.all(vol > 1e-3)
    assert 80 <= m.n_nodes <= 400
    assert len(a.gallbladder.render.vertices_mm) > 4 * m.n_nodes
    # The tets fill the gallbladder: total volume close to the body of revolution's.
    t = np.linspace(0, 1, 2001)
    r = a.gallbladder.shape.radius_mm(t)
    exact = float(np.sum(np.pi * r**2) * (t[1] - t[0]) * a.gallbladder.shape.length_mm)
    assert vol.sum() == pytest.approx(exact, rel=0.12)


def test_orient_tets_flips_inverted_tets() -> None:
    """A tet given in left-handed order comes back right-handed."""
    nodes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    bad = np.array([[0, 2, 1, 3]])
    assert tet_volumes_mm3(nodes, bad)[0] < 0
    assert tet_volumes_mm3(nodes, orient_tets(nodes, bad))[0] == pytest.approx(1 / 6)


def test_vtk_writer_round_trips(tmp_path: Path) -> None:
    """Our VTK file reads back to the same nodes and tets."""
    m = build_anatomy("normal", 0).gallbladder.mesh
    path = write_vtk(tmp_path / "gb.vtk", m.nodes_mm * 1e-3, m.tets)
    nodes, tets = read_vtk(path)
    np.testing.assert_allclose(nodes, m.nodes_mm * 1e-3, atol=1e-7)
    np.testing.assert_array_equal(tets, m.tets)
    assert "4 " in path.read_text().split("CELLS")[1].splitlines()[1][:2]


def test_seed_makes_anatomy_reproducible_and_different() -> None:
    """Same seed -> same scene; another seed moves the landmarks and redraws the strands."""
    a, b, c = build_anatomy("normal", 3), build_anatomy("normal", 3), build_anatomy("normal", 4)
    np.testing.assert_array_equal(a.strands.p0_mm, b.strands.p0_mm)
    assert not np.allclose(a.gallbladder.shape.neck_mm, c.gallbladder.shape.neck_mm)


def test_variants_change_what_the_trainee_must_see() -> None:
    """Short duct brings the bile duct near the neck; the crossing artery runs through the triangle."""
    normal, short, cross = (
        build_anatomy(s, 2) for s in ("normal", "short_duct", "crossing_artery")
    )

    def length(a, name):  # type: ignore[no-untyped-def]
        return float(a.structure(name).arc_lengths_mm()[-1])

    assert length(short, "cystic_duct") < 0.6 * length(normal, "cystic_duct")

    def rha_to_neck(a):  # type: ignore[no-untyped-def]
        neck = a.gallbladder.shape.neck_mm
        return float(
            point_polyline_distance_mm(neck[None], a.structure("right_hepatic_artery").points_mm)[0]
        )

    assert rha_to_neck(cross) < 0.5 * rha_to_neck(normal)
    for a in (normal, short, cross):
        entering = [s.name for s in a.structures if s.enters_gallbladder]
        assert entering == ["cystic_duct", "cystic_artery"]


def test_random_scenario_is_chosen_by_seed_and_unknown_is_rejected() -> None:
    picked = {pick_scenario("random", s) for s in range(30)}
    assert picked == set(SCENARIOS)
    assert build_anatomy("random", 1).scenario == pick_scenario("random", 1)
    with pytest.raises(ConfigError, match="scenario"):
        build_anatomy("situs_inversus", 0)


def test_strands_cover_the_structures_entering_the_gallbladder() -> None:
    """Each entering structure has covering strands; web strands keep clear of every structure
    where the hook divides them (the triangle opened by traction) and, pressed together in the
    folded rest pose, still lie outside each one."""
    from services.simulator.anatomy import build_open_anatomy

    a = build_anatomy("normal", 1)
    for name in ("cystic_duct", "cystic_artery"):
        assert np.sum(a.strands.covers == a.structure_index(name)) >= 3
    web = a.strands.covers < 0
    assert web.sum() >= 8
    for pose, clear_mm in ((build_open_anatomy("normal", 1), 2.0), (a, 0.5)):
        mids = pose.strands.midpoints_mm[web]
        for s in pose.structures:
            assert np.all(point_polyline_distance_mm(mids, s.points_mm) > s.radius_mm + clear_mm)


def test_segment_distance_matches_known_cases() -> None:
    p0, p1 = np.array([[0.0, 0, 0]]), np.array([[10.0, 0, 0]])
    q0, q1 = np.array([[5.0, 3, -5]]), np.array([[5.0, 3, 5]])
    assert segment_segment_distance_mm(p0, p1, q0, q1)[0] == pytest.approx(3.0)
    q0, q1 = np.array([[13.0, 4, 0]]), np.array([[20.0, 4, 0]])
    assert segment_segment_distance_mm(p0, p1, q0, q1)[0] == pytest.approx(5.0)


def test_rest_pose_folds_the_triangle_and_the_opening_traction_unfolds_it() -> None:
    """At rest Hartmann's pouch sags medially over the hepatocystic triangle and the duct, the
    artery and the junction are carried with it; the expert's traction on the neck puts them back
    where the open construction has them, and the triangle's outline seen from the standard view
    grows by the unfolding (not by any change of camera)."""
    from benchmarks.sim import triangle_window_mm
    from services.simulator.anatomy import build_open_anatomy
    from services.simulator.scope import Laparoscope
    from services.simulator.scripts import opening_traction_mm
    from services.simulator.tissue import build_skin

    rest, open_ = build_anatomy("normal", 1), build_open_anatomy("normal", 1)
    pull = opening_traction_mm(rest)
    neck_rest = rest.gallbladder.shape.neck_point_mm
    sagged = neck_rest - open_.gallbladder.shape.neck_point_mm
    assert float(sagged @ pull) / float(np.linalg.norm(pull)) < -15.0  # medially, against it
    assert sagged[2] > 5.0  # up against the liver's edge: the duct lies close under the liver
    # Undoing the sag puts them back; the expert's pull goes on past that (``BEYOND_MM``).
    unfolded = build_skin(rest).displaced(rest, -rest.gallbladder.shape.sag_mm)
    for name in ("cystic_duct", "cystic_artery", "common_bile_duct"):
        np.testing.assert_allclose(
            unfolded.structure(name).points_mm, open_.structure(name).points_mm, atol=1.5
        )
    pulled = build_skin(rest).displaced(rest, pull)
    cam = Laparoscope.standard_view(rest)

    def area_px(a):  # type: ignore[no-untyped-def]
        px, _ = cam.project(triangle_window_mm(a), 480, 270)
        x, y = px[:, 0], px[:, 1]
        return 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))

    assert area_px(unfolded) > 1.6 * area_px(rest)  # 1.79 for this seed
    assert area_px(pulled) > 1.03 * area_px(unfolded)  # 1.04


def test_cystic_plate_bands_are_irregular() -> None:
    """The cystic-plate bands vary in thickness (not a comb of equal teeth), the same for the
    same seed."""
    a = build_anatomy("normal", 1)
    r = a.attachment_radius_mm
    assert len(r) == len(a.attachments) and r.min() >= 0.7 and r.max() <= 2.4
    assert float(r.std()) > 0.2
    # The bands end on the liver's surface.
    q = (a.attachment_liver_mm - a.liver.centre_mm) / a.liver.radii_mm
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    assert np.array_equal(build_anatomy("normal", 1).attachment_radius_mm, r)  # seeded


def test_peritoneum_leaves_lie_in_front_of_and_behind_the_triangle() -> None:
    """The anterior peritoneal leaf covers the duct and artery (towards the scope), the posterior
    leaf runs behind them; the web between them is fat."""
    a = build_anatomy("normal", 1)
    st = a.strands
    towards_scope = np.array([0.0, -1.0, 0.25]) / np.linalg.norm([0.0, -1.0, 0.25])
    cd, ca = a.structure("cystic_duct"), a.structure("cystic_artery")
    plane = np.vstack([cd.points_mm, ca.points_mm]).mean(axis=0)
    peri = st.layer == "peritoneum"
    front = peri & (st.covers >= 0)
    back = peri & (st.covers < 0)
    assert front.sum() >= 6 and back.sum() >= 1 and (st.layer == "fat").sum() >= 10
    depth = (st.midpoints_mm - plane) @ towards_scope
    assert float(np.median(depth[back])) < float(np.median(depth[front])) - 4.0


@pytest.mark.parametrize(
    ("scenario", "seed"), [("normal", 1), ("short_duct", 3), ("crossing_artery", 2)]
)
def test_peritoneum_over_a_structure_stays_over_it_at_rest_and_under_traction(
    scenario: str, seed: int
) -> None:
    """A peritoneal strand laid over the duct or the artery rides with it through the rest
    pose's fold and the expert's traction, so the structure stays hidden until the layer is
    divided (they had been left 11-18 mm away by the fold, exposing the artery undissected)."""
    from services.simulator.anatomy import point_polyline_distance_mm
    from services.simulator.scripts import opening_traction_mm
    from services.simulator.tissue import build_skin

    rest = build_anatomy(scenario, seed)
    pulled = build_skin(rest).displaced(rest, opening_traction_mm(rest))
    for a in (rest, pulled):
        st = a.strands
        covering = np.flatnonzero(st.covers >= 0)
        assert covering.size >= 10
        for i in covering:
            mid = 0.5 * (st.p0_mm[i] + st.p1_mm[i])
            poly = a.structures[int(st.covers[i])].points_mm
            assert point_polyline_distance_mm(mid[None], poly)[0] < 7.0  # laid ~5.5 mm over it


def test_liver_has_a_thin_anterior_border_and_keeps_its_surface_where_tissue_is_tied() -> None:
    """The drawn liver thins to a sharp anterior border (not an ellipsoid's round front); where
    the bands, the fat and the ducts meet it, its lower surface is the ellipsoid's."""
    from services.simulator.anatomy import build_liver

    a = build_anatomy("normal", 1)
    lv = a.liver
    plain = build_liver(lv.centre_mm, lv.radii_mm, np.random.default_rng(1)).mesh.vertices_mm
    v = lv.mesh.vertices_mm
    c, r = lv.centre_mm, lv.radii_mm
    # Thickness (z extent) near the front of the central part: an ellipsoid is 2 r_z sqrt(1-s^2)
    # there (about 19 mm at s = 0.95); the border keeps less than a third of that.
    central = np.abs(v[:, 0] - c[0]) < 0.3 * r[0]
    front = central & (-(v[:, 1] - c[1]) / r[1] > 0.93)
    assert np.ptp(v[front, 2]) < 0.33 * np.ptp(plain[front, 2])
    # Behind the border nothing moved, above all the lower surface the tissue is tied to.
    tied = np.vstack([a.attachment_liver_mm, a.strands.p0_mm, a.strands.p1_mm])
    tied = tied[lv.depth_inside_mm(tied) > -12.0]
    behind = -(plain[:, 1] - c[1]) / r[1] <= float(np.max(-(tied[:, 1] - c[1]) / r[1]))
    lower = behind & (plain[:, 2] < c[2])
    assert lower.sum() > 500
    assert np.abs(v[lower] - plain[lower]).max() < 1e-9


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_liver_edge_hangs_in_front_of_the_hilum_at_rest_and_lifts_into_the_liver(
    scenario: str,
) -> None:
    """At rest the liver's free border hangs well below its anterior border, in front of the
    triangle and clear of the gallbladder, the tubes and the fat; each stage of its lift hangs
    less, and the last lies within the liver's drawn front (nothing below the border's root)."""
    from services.simulator.anatomy import EDGE_CLEAR_MM

    a = build_anatomy(scenario, 1)
    assert a.liver_edge is not None
    stages = a.liver_edge.stages
    assert len(stages) >= 5
    lowest = [float(m.vertices_mm[:, 2].min()) for m in stages]
    assert all(np.diff(lowest) > 0)  # every stage hangs less than the one before
    rest = stages[0].vertices_mm
    liver = a.liver.mesh.vertices_mm
    border_z = float(liver[np.argmin(liver[:, 1]), 2])
    assert border_z - lowest[0] > 25.0  # hangs over the hilum
    assert lowest[-1] > border_z - 8.0  # lifted: tucked up behind the border
    assert np.max(a.gallbladder.shape.depth_inside_mm(rest)) < -EDGE_CLEAR_MM
    for s in a.structures:
        d = point_polyline_distance_mm(rest, s.points_mm) - s.radius_mm
        assert float(d.min()) > EDGE_CLEAR_MM - 0.01, s.name
    # In front of the triangle: the hepatic duct, where the lobe hangs, lies behind its front.
    chd = a.structure("common_hepatic_duct").points_mm
    assert float(rest[:, 1].min()) < float(chd[chd[:, 2] > lowest[0], 1].min())

"""The CVS time-out judges and photographs the scene at the moment it is taken."""

from __future__ import annotations

import numpy as np

from services.simulator.sim import Simulator
from services.simulator.visual_cvs import judge
from tests.simulator.scenes import dissect


def test_time_out_verdict_and_doublet_are_the_scene_at_the_time_out(sim: Simulator) -> None:
    """The time-out's verdict is the verdict of whole-frame renders of the same scene (the same
    evidence numbers), its photographs are that scene's, and they stay so while the scene
    moves on after it."""
    from services.simulator.scripts import hold_traction, patient_to_box

    hold_traction(sim)
    dissect(sim)
    for _ in range(10):  # the freed neck settles
        sim.frame()
    t_s = sim.t_s
    events = sim.cvs_timeout("right")
    assert [e.name for e in events if e.kind == "step"] == ["cvs_confirmed"], events
    stamp, seen = sim.cvs_doublets[-1]
    assert stamp == t_s
    kept = {v: (f.rgb.copy(), f.classes.copy()) for v, f in seen.frames.items()}  # type: ignore[union-attr]

    # The same scene (no frame has run since), drawn over the whole frame and not only the
    # optic's columns: the same verdict from the same evidence.
    sim.renderer.crop_segmentation = False
    try:
        whole = judge(sim)
    finally:
        sim.renderer.crop_segmentation = True
    assert whole.criteria == seen.criteria
    assert whole.summary() == seen.summary()
    # The photographs are exactly that scene's (both views, colour and classes).
    again = judge(sim)
    for view in ("anterior", "posterior"):
        assert np.array_equal(again.frames[view].rgb, seen.frames[view].rgb), view
        assert np.array_equal(again.frames[view].classes, seen.frames[view].classes), view  # type: ignore[arg-type]

    # The scene moves on (the scope pans, the traction moves): the doublet does not.
    sim.camera.move(pan_deg=8.0)
    hand = sim.box.instrument_names[0]
    tip = sim.hands[hand].tip_mm + np.array([0.0, 6.0, 4.0])
    sim.set_pose(hand, patient_to_box(sim.box.patient, tip))
    for _ in range(5):
        sim.frame()
    later = judge(sim)
    assert sim.cvs_doublets[-1] == (stamp, seen)
    for view, (rgb, cls) in kept.items():
        assert np.array_equal(seen.frames[view].rgb, rgb), view
        assert np.array_equal(seen.frames[view].classes, cls), view  # type: ignore[arg-type]
    moved = np.mean(np.abs(later.frames["anterior"].rgb.astype(int) - kept["anterior"][0]))
    assert moved > 2.0, moved  # the later scene looks different: the doublet is not a live view


def test_a_prepared_renderer_draws_nothing_in_play(box, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """``prepare_render`` (the live simulator) textures the scene and sets up the renderer while
    the scene is built: no frame of the procedure pays for a throw-away image."""
    from services.simulator.render import Renderer
    from services.simulator.sim import WARM_AFTER_S, WARM_EVERY_S, WARM_SIZES_PX, SimConfig

    drawn: list[tuple[int, int]] = []
    real = Renderer.render

    def counted(self, scope, width_px=960, height_px=540, **kw):  # type: ignore[no-untyped-def]
        drawn.append((width_px, height_px))
        return real(self, scope, width_px, height_px, **kw)

    monkeypatch.setattr(Renderer, "render", counted)
    sim = Simulator(box, SimConfig(seed=1, settle_s=0.2, prepare_render=True))
    try:
        assert drawn == list(WARM_SIZES_PX)  # every size the time-out draws, before the clock
        assert sim.renderer.prepare(0)  # and every body textured
        drawn.clear()
        while sim.t_s < WARM_AFTER_S + len(WARM_SIZES_PX) * WARM_EVERY_S + 0.2:
            sim.frame()
        assert drawn == []
    finally:
        sim.close()

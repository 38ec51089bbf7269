"""Grouping observations across cameras by capture time."""

from __future__ import annotations

import numpy as np
import pytest

from services.triangulator.grouping import Group, Grouper

MS = 1_000_000
CAMS = ("cam0", "cam1", "cam2")
FPS = (30.0, 29.97, 30.03)
PERIODS_NS = tuple(round(1e9 / f) for f in FPS)
WINDOW_NS = round(0.5e9 / max(FPS))


def _uv(c: int) -> list[float]:
    return [100.0 + c, 200.0 + c]


def test_full_group_is_emitted_as_soon_as_every_camera_reported() -> None:
    """The third camera's observation completes the group at once, with the mean time."""
    g = Grouper(CAMS, 16 * MS)
    t0 = 1_000 * MS
    assert g.add("cam0", "left", _uv(0), t0, t0 + 1, now_ns=5 * MS) == []
    assert g.add("cam1", "left", _uv(1), t0 + 3 * MS, t0 + 2, now_ns=6 * MS) == []
    out = g.add("cam2", "left", _uv(2), t0 + 6 * MS, t0 + 3, now_ns=7 * MS)
    assert len(out) == 1
    grp = out[0]
    assert grp.inst == "left" and grp.complete and grp.n_seen == 3
    assert grp.t_ns == t0 + 3 * MS
    np.testing.assert_array_equal(grp.uv_px, [_uv(0), _uv(1), _uv(2)])
    np.testing.assert_array_equal(grp.t_pub_cam_ns, [t0 + 1, t0 + 2, t0 + 3])
    assert g.n_pending == 0


def test_partial_group_is_emitted_after_the_window() -> None:
    """A silent camera costs one window: the group comes out of flush() once it expires."""
    g = Grouper(CAMS, 16 * MS)
    t0 = 2_000 * MS
    # All three cameras are live (they reported an earlier frame of another instrument).
    for c in CAMS:
        g.add(c, "right", _uv(0), t0 - 33 * MS, 0, now_ns=0)
    g.flush(1 * MS)
    g.add("cam0", "left", _uv(0), t0, 0, now_ns=10 * MS)
    g.add("cam1", "left", _uv(1), t0 + 2 * MS, 0, now_ns=11 * MS)
    assert g.flush(20 * MS) == []  # 10 ms after the first observation: still waiting
    out = g.flush(26 * MS)
    assert len(out) == 1 and not out[0].complete
    assert out[0].n_seen == 2 and np.isnan(out[0].uv_px[2]).all()
    assert out[0].t_ns == t0 + 1 * MS


def test_frame_without_the_instrument_completes_its_group() -> None:
    """add_frame with no detection of 'left' tells the grouper not to wait for that camera."""
    g = Grouper(CAMS, 16 * MS)
    t0 = 3_000 * MS
    g.add_frame("cam0", t0, 0, {"left": _uv(0), "right": _uv(0)}, now_ns=1 * MS)
    g.add_frame("cam1", t0 + 1 * MS, 0, {"left": _uv(1), "right": _uv(1)}, now_ns=2 * MS)
    out = g.add_frame("cam2", t0 + 2 * MS, 0, {"right": _uv(2)}, now_ns=3 * MS)
    by_inst = {grp.inst: grp for grp in out}
    assert set(by_inst) == {"left", "right"}
    assert by_inst["left"].complete and by_inst["left"].n_seen == 2
    assert by_inst["right"].n_seen == 3


def test_out_of_order_and_stale_observations_are_dropped_and_counted() -> None:
    """A camera going back in time, or a late camera for an emitted instant, is dropped."""
    g = Grouper(CAMS, 16 * MS)
    t0 = 4_000 * MS
    g.add("cam0", "left", _uv(0), t0, 0, now_ns=0)
    g.add("cam1", "left", _uv(1), t0 + MS, 0, now_ns=MS)
    assert len(g.flush(17 * MS)) == 1  # window expired without cam2
    # cam2's observation of that instant arrives after it was published: stale.
    assert g.add("cam2", "left", _uv(2), t0 + 5 * MS, 0, now_ns=18 * MS) == []
    assert g.dropped["stale"] == 1
    # cam0 reported for the emitted instant, so a frame 10 ms later is its next frame, not stale.
    g.add("cam0", "left", _uv(0), t0 + 10 * MS, 0, now_ns=19 * MS)
    assert g.dropped["stale"] == 1 and g.n_pending == 1
    # An older cam0 frame than the last one: out of order.
    g.add("cam0", "left", _uv(0), t0 + 8 * MS, 0, now_ns=20 * MS)
    assert g.dropped["out_of_order"] == 1
    g.add("cam9", "left", _uv(0), t0 + 40 * MS, 0, now_ns=21 * MS)
    assert g.dropped["unknown_camera"] == 1


def test_groups_of_one_instrument_come_out_in_capture_order() -> None:
    """When a newer instant completes first, the older pending one is emitted before it."""
    g = Grouper(CAMS, 16 * MS)
    t0 = 5_000 * MS
    for c in CAMS:
        g.add(c, "right", _uv(0), t0 - 100 * MS, 0, now_ns=0)
    g.add("cam0", "left", _uv(0), t0, 0, now_ns=1 * MS)  # instant 1: cam1, cam2 never come
    out = []
    for c in range(3):
        out += g.add(CAMS[c], "left", _uv(c), t0 + 33 * MS + c * MS, 0, now_ns=2 * MS + c)
    assert [grp.t_ns for grp in out] == [t0, t0 + 34 * MS]
    assert not out[0].complete and out[1].complete


def test_silent_camera_stops_being_waited_for() -> None:
    """After camera_timeout_ns without a message, groups complete without that camera."""
    g = Grouper(CAMS, 16 * MS, camera_timeout_ns=1000 * MS)
    for c in CAMS:
        g.add(c, "left", _uv(0), 0, 0, now_ns=0)
    for c in CAMS[:2]:
        g.add(c, "right", _uv(0), 1_000 * MS, 0, now_ns=1400 * MS)  # cam2 stays silent
    t = 2_000 * MS
    g.add("cam0", "left", _uv(0), t, 0, now_ns=1500 * MS)
    out = g.add("cam1", "left", _uv(1), t + MS, 0, now_ns=1501 * MS)
    assert len(out) == 1 and out[0].complete and out[0].n_seen == 2
    assert list(g.live_cameras(1501 * MS)) == [True, True, False]


def test_grouper_rejects_bad_arguments() -> None:
    """Duplicate cameras or a non-positive window are refused."""
    with pytest.raises(ValueError, match="distinct"):
        Grouper(("a", "a"), MS)
    with pytest.raises(ValueError, match="window"):
        Grouper(CAMS, 0)


@pytest.mark.parametrize("periods", [None, PERIODS_NS])
def test_timer_flushes_between_frames_emit_what_a_full_flush_emits(
    periods: tuple[int, ...] | None,
) -> None:
    """A flush that finds no window expiring and no camera timing out returns at once; frames
    from free-running cameras, one of them silent for longer than its timeout, give the same
    groups at the same instants as flushing everything every millisecond."""

    def run(skip: bool) -> list[tuple[int, str, int, bool, int]]:
        # cam2 times out mid-window
        g = Grouper(CAMS, 16 * MS, camera_timeout_ns=191 * MS, frame_period_ns=periods)
        frames = sorted(
            (round(k * 1e9 / fps + phase), c)
            for c, fps, phase in ((0, 30.0, 0), (1, 29.97, 11 * MS), (2, 30.03, 24 * MS))
            for k in range(60)
            if not (c == 2 and 20 <= k < 35)  # cam2 silent for 0.5 s, then back
        )
        out = []
        i = 0
        for now in range(0, 2_100 * MS, MS):
            while i < len(frames) and frames[i][0] <= now:
                t, c = frames[i]
                seen = {"left": _uv(c)}
                out += [(now, *x) for x in _keys(g.add_frame(CAMS[c], t, t, seen, now))]
                i += 1
            if not skip:
                g._quiet_until_ns = -1  # the reference: every flush does the whole work
            out += [(now, *x) for x in _keys(g.flush(now))]
        return out

    fast, full = run(True), run(False)
    assert fast == full
    assert len(fast) > 60
    assert any(not complete for _, _, _, complete, _ in fast)  # windows that expired
    assert any(complete and n == 2 for _, _, _, complete, n in fast)  # cam2 timed out


def _keys(groups: list[Group]) -> list[tuple[str, int, bool, int]]:
    return [(x.inst, x.t_ns, x.complete, x.n_seen) for x in groups]


def _stream(
    periods: tuple[int, ...] | None,
    phase_ms: tuple[float, float, float],
    delay_ms: tuple[float, float, float],
    duration_s: float = 2.0,
) -> tuple[Grouper, list[tuple[int, Group]]]:
    """Three free-running cameras seeing ``left`` in every frame, each message arriving
    ``delay_ms`` after capture; the triangulator's timer flushes every 5 ms. Returns the grouper
    and (emit time, group) for every group."""
    g = Grouper(CAMS, WINDOW_NS, frame_period_ns=periods)
    n = int(duration_s * 30)
    events = sorted(
        (round(k * 1e9 / FPS[c] + phase_ms[c] * MS + delay_ms[c] * MS), c, k)
        for c in range(3)
        for k in range(n)
    )
    out: list[tuple[int, Group]] = []
    i = 0
    for now in range(0, int(duration_s * 1e9), MS):
        while i < len(events) and events[i][0] <= now:
            rx, c, k = events[i]
            t = round(k * 1e9 / FPS[c] + phase_ms[c] * MS)
            out += [(now, x) for x in g.add_frame(CAMS[c], t, t, {"left": _uv(c)}, rx)]
            i += 1
        if now % (5 * MS) == 0:
            out += [(now, x) for x in g.flush(now)]
    return g, out


def test_a_lagging_camera_on_a_slower_link_is_waited_for_until_its_frame_is_due() -> None:
    """cam2 captures 14 ms after cam0 and its link is 12 ms slower: its frame arrives 26 ms
    after the group's first one, beyond the 16.7 ms window. Knowing the cameras' periods, the
    grouper waits for it (every group has all three cameras); without them it is dropped."""
    phases, delays = (0.0, 2.0, 14.0), (10.0, 10.0, 22.0)
    g, out = _stream(PERIODS_NS, phases, delays)
    late = [x for t, x in out if t > 500 * MS]  # after the first half second of history
    assert len(late) >= 40
    assert all(x.n_seen == 3 and x.complete for x in late), [x.n_seen for x in late]
    assert g.dropped["stale"] <= 1  # its very first frame, before the grouper knew its delay
    # Emitted as soon as cam2's frame is in: within one 5 ms tick of its arrival.
    for t, x in out:
        if t > 500 * MS:
            assert t - (x.t_cam_ns[2] + 22 * MS) <= 5 * MS

    legacy, out_legacy = _stream(None, phases, delays)
    assert all(x.n_seen == 2 for t, x in out_legacy if t > 500 * MS)
    assert legacy.dropped["stale"] >= 40


def test_a_camera_with_no_frame_in_the_window_is_not_waited_for() -> None:
    """Phases -11 / 0 / +13 ms span more than a window: groups are pairs. A pair is complete
    once both are in (the third camera's next frame falls outside the window), so it costs no
    waiting; without the periods every pair waits out the window."""
    phases, delays = (11.0, 0.0, 24.0), (10.0, 10.0, 10.0)
    _, out = _stream(PERIODS_NS, phases, delays)
    late = [(t, x) for t, x in out if t > 500 * MS]
    assert len(late) >= 40
    for t, x in late:
        assert x.complete and x.n_seen >= 2
        newest_rx = int(x.t_cam_ns[x.seen].max()) + 10 * MS
        assert t - newest_rx <= 1 * MS  # emitted with the frame that completed it

    _, out_legacy = _stream(None, phases, delays)
    waited = [t - (int(x.t_cam_ns[x.seen].max()) + 10 * MS) for t, x in out_legacy if t > 500 * MS]
    assert np.median(waited) >= 5 * MS


def test_a_camera_far_too_late_costs_one_window_as_a_miss_does() -> None:
    """cam2's link adds 60 ms: waiting for it would hold every pose back by more than a frame,
    so the group goes out one window after its first arrival without it (counted stale)."""
    phases, delays = (0.0, 2.0, 5.0), (10.0, 10.0, 70.0)
    g, out = _stream(PERIODS_NS, phases, delays)
    late = [(t, x) for t, x in out if t > 500 * MS]
    assert len(late) >= 40
    for t, x in late:
        assert x.n_seen == 2 and not x.complete
        first_rx = int(x.t_cam_ns[0]) + 10 * MS
        assert WINDOW_NS <= t - first_rx <= WINDOW_NS + 5 * MS
    assert g.dropped["stale"] >= 40


def test_grouper_rejects_bad_frame_periods() -> None:
    """One positive period per camera, or a clear error."""
    with pytest.raises(ValueError, match="one positive period per camera"):
        Grouper(CAMS, WINDOW_NS, frame_period_ns=(33, 33))
    with pytest.raises(ValueError, match="one positive period per camera"):
        Grouper(CAMS, WINDOW_NS, frame_period_ns=(33, 0, 33))

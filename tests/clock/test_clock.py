"""The shared clock: NTP maths and the exchange over zenoh on loopback."""

from __future__ import annotations

import json

import numpy as np
import pytest

from portcas.clock import ClockEstimator, ClockSample, HostClock, offset_delay


def _exchange(
    rng: np.random.Generator, t_true_ns: int, offset_ns: float, up_ns: float, down_ns: float
) -> ClockSample:
    """One exchange with a client clock ``offset_ns`` behind the server, given path delays."""
    t1 = t_true_ns - offset_ns
    t2 = t_true_ns + up_ns
    t3 = t2 + 20_000
    t4 = t3 + down_ns - offset_ns
    return ClockSample(round(t1), round(t2), round(t3), round(t4))


def test_offset_and_delay_from_four_timestamps() -> None:
    off, delay = offset_delay(1_000, 6_000, 7_000, 4_000)
    # Server 4 us ahead; 3 us round trip minus 1 us processing = 2 us of network.
    assert off == pytest.approx(4_000)
    assert delay == pytest.approx(2_000)


def test_min_delay_filter_rejects_queued_exchanges_and_tracks_drift() -> None:
    rng = np.random.default_rng(1)
    est = ClockEstimator()
    true_off = 50e6  # the camera host is 50 ms behind the router
    drift = 40e-6  # and loses 40 ppm
    t0 = 1_700_000_000 * 10**9
    for k in range(20):
        t = t0 + k * 2 * 10**9
        off = true_off + drift * (t - t0)
        burst = []
        for _ in range(8):
            # Mostly 0.1-0.3 ms each way, sometimes 20 ms queued on one direction only.
            up = rng.uniform(1e5, 3e5) + (2e7 if rng.random() < 0.3 else 0.0)
            down = rng.uniform(1e5, 3e5) + (2e7 if rng.random() < 0.3 else 0.0)
            burst.append(_exchange(rng, t, off, up, down))
        est.add_burst(burst)
    t_end = t0 + 40 * 10**9
    e = est.estimate(t_end - round(true_off + drift * (t_end - t0)))
    assert e.status == "ok"
    assert abs(e.offset_ns - (true_off + drift * (t_end - t0))) < 0.2e6
    assert e.drift_ppm == pytest.approx(40.0, abs=5.0)
    assert 0 < e.uncertainty_ns < 0.5e6


def test_unknown_until_an_exchange_and_stale_after() -> None:
    est = ClockEstimator(stale_s=5.0)
    assert est.estimate(10**18).status == "unknown"
    assert est.to_shared(123) == 123
    est.add_burst([ClockSample(0, 1_000, 1_000, 2_000)])  # offset 0, 2 us delay
    assert est.estimate(10**9).status == "ok"
    assert est.estimate(6 * 10**9).status == "unknown"
    # A reply that arrives before it was sent is not an exchange.
    assert est.add_burst([ClockSample(10, 5, 5, 9)]) is None
    assert est.rejected == 1


def test_host_clock_offset_and_drift_round_trip() -> None:
    clock = HostClock(offset_ns=-50_000_000, drift_ppm=100.0)
    t = clock.now_ns()
    import time

    assert abs(clock.to_true(t) - time.time_ns()) < 5e6


def test_offset_within_1ms_on_loopback(router: str) -> None:
    """A camera host 37 ms behind the router host, measured through a real zenoh router."""
    import zenoh

    from portcas.clocksync import ClockSync, serve_clock

    def conf(mode: str) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(mode))
        c.insert_json5("connect/endpoints", json.dumps([router]))
        c.insert_json5("scouting/multicast/enabled", "false")
        return c

    camera_clock = HostClock(offset_ns=-37_000_000, drift_ppm=0.0)
    with zenoh.open(conf("peer")) as server, zenoh.open(conf("peer")) as client:
        q = serve_clock(server)
        try:
            sync = ClockSync(client, "box1", clock_ns=camera_clock.now_ns)
            for _ in range(50):  # wait for the queryable to be routed
                if sync.exchange() is not None:
                    break
            for _ in range(3):
                assert sync.sync_once() is not None
            e = sync.estimate()
        finally:
            q.undeclare()
    assert e.status == "ok"
    assert abs(e.offset_ns - 37e6) < 1e6, e
    assert e.uncertainty_ns < 1e6
    t_local = camera_clock.now_ns()
    import time

    assert abs(sync.to_shared(t_local) - time.time_ns()) < 2e6

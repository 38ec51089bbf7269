"""``Node.serve``: the one loop every service runs (inbox, payload handler, tick, period)."""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass

import pytest

from lab.router import start_router
from portcas.session import Inbox, Node, ZenohSettings, open_session, wait_accepting


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class _Sample:
    key_expr: str
    payload: _Payload
    timestamp: None = None


def _sample(key: str, data: bytes) -> _Sample:
    return _Sample(key, _Payload(data))


def _node() -> Node:
    return Node("test", "box1", ZenohSettings())  # not entered: serve needs no session


def test_serve_hands_every_item_over_in_order_and_ticks_on_its_period() -> None:
    inbox = Inbox(16)
    got: list[tuple[str, bytes]] = []
    ticks: list[int] = []
    node = _node()
    for i in range(5):
        inbox(_sample(f"k/{i}", bytes([i])))
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    node.serve(inbox, lambda k, p: got.append((k, p)), ticks.append, 0.05, stop)
    assert got == [(f"k/{i}", bytes([i])) for i in range(5)]
    assert 7 <= len(ticks) <= 12  # 0.5 s at 20 Hz, on a loaded machine
    gaps = [b - a for a, b in itertools.pairwise(ticks)]
    # scheduled times one period apart (a tick late on a loaded machine restarts the schedule)
    assert sum(g == 50_000_000 for g in gaps) >= len(gaps) - 1, gaps


def test_aligned_ticks_fall_on_multiples_of_the_period() -> None:
    ticks: list[int] = []
    node = _node()
    node.serve(tick=ticks.append, period_s=0.02, stop=lambda: len(ticks) >= 5, aligned=True)
    assert len(ticks) == 5
    assert all(t % 20_000_000 == 0 for t in ticks)


def test_a_stalled_tick_is_counted_late_and_catch_up_keeps_every_tick() -> None:
    """After a 0.25 s stall at 20 Hz: without catch-up the schedule restarts from now; with it
    the missed ticks run back to back (simulated time must not skip)."""
    for catch_up, expect_min in ((False, 1), (True, 5)):
        ticks: list[int] = []

        def tick(t_ns: int, ticks: list[int] = ticks) -> None:
            ticks.append(t_ns)
            if len(ticks) == 2:
                time.sleep(0.25)

        node = _node()
        t_end = time.monotonic() + 0.4
        node.serve(
            tick=tick,
            period_s=0.05,
            stop=lambda t_end=t_end: time.monotonic() > t_end,
            catch_up=catch_up,
        )
        assert node.counters["late_ticks"] >= 1
        back_to_back = sum(1 for a, b in itertools.pairwise(ticks) if b - a == 50_000_000)
        assert back_to_back >= expect_min, (catch_up, ticks)
        if not catch_up:
            # the tick after the stall is scheduled at "now", not 0.25 s in the past
            assert ticks[2] - ticks[1] >= 200_000_000


def test_full_inbox_counts_drops_and_unbounded_stamped_inbox_keeps_all() -> None:
    small, big = Inbox(2), Inbox(0, stamped=True)
    for i in range(5):
        small(_sample("k", bytes([i])))
        big(_sample("k", bytes([i])))
    assert small.dropped == 3 and len(list(small.drain())) == 2
    items = list(big.drain())
    assert len(items) == 5 and big.dropped == 0
    key, payload, t_pub_ns, t_rx_ns = items[0]
    assert (key, payload, t_pub_ns) == ("k", b"\x00", None)
    assert abs(t_rx_ns - time.time_ns()) < 5e9


def test_publisher_congestion_is_drop_or_block() -> None:
    node = _node()
    with pytest.raises(ValueError, match="congestion"):
        node.publisher("portcas/box1/x", congestion="sometimes")


@pytest.mark.zenoh
def test_start_router_returns_once_it_accepts_and_a_node_serves_through_it() -> None:
    """A publisher with block congestion reaches a node's inbox through a started router."""
    with start_router() as router:
        assert wait_accepting(router.endpoint, 0.1)
        settings = ZenohSettings(connect=(router.endpoint,))
        got: list[bytes] = []
        with Node("test", "box1", settings) as node:
            inbox = node.inbox("portcas/box1/test/*")
            pub_session = open_session(settings)
            try:
                pub = pub_session.declare_publisher("portcas/box1/test/a")
                stop = threading.Event()

                def feed() -> None:
                    deadline = time.monotonic() + 10
                    while not stop.is_set() and time.monotonic() < deadline:
                        pub.put(b"hello")
                        time.sleep(0.05)

                feeder = threading.Thread(target=feed)
                feeder.start()
                node.serve(inbox, lambda k, p: got.append(p), None, 0.05, lambda: len(got) >= 3)
                stop.set()
                feeder.join()
                pub.undeclare()
            finally:
                pub_session.close()
    assert got[:3] == [b"hello"] * 3
    assert router.proc.poll() is not None  # stopped on exit

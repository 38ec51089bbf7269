"""Stand-ins the node tests share."""

from __future__ import annotations


class FakeClock:
    """A clock under the test's control: each call moves it on by ``step_ns`` and returns
    ``now_ns``; tests also set ``now_ns`` by hand or jump it with ``idle``."""

    def __init__(self, now_ns: int = 0, step_ns: int = 0) -> None:
        self.now_ns = now_ns
        self.step_ns = step_ns

    def __call__(self) -> int:
        self.now_ns += self.step_ns
        return self.now_ns

    def idle(self, dt_s: float) -> None:
        self.now_ns += int(dt_s * 1e9)

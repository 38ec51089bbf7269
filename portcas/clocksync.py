"""The clock exchange over zenoh: the router host serves its clock, camera hosts measure theirs.

``serve_clock(session)`` declares the ``portcas/*/clock`` queryable (``portcas router`` does, so
the router host's ``time.time_ns`` is the box's shared clock). ``ClockSync`` runs bursts of
exchanges on a background thread and keeps a ``portcas.clock.ClockEstimator``; the segmenter
converts each frame's stamp with ``to_shared`` before publishing. The maths is in
``portcas.clock``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from portcas import wire
from portcas.clock import ClockEstimate, ClockEstimator, ClockSample
from portcas.errors import WireFormatError

log = logging.getLogger("portcas.clock")

__all__ = ["ClockSync", "serve_clock"]

BURST = 8
PERIOD_S = 2.0
QUERY_TIMEOUT_S = 0.5


def serve_clock(session: Any, clock_ns: Callable[[], int] = time.time_ns) -> Any:
    """Declare the clock queryable for every box on ``session``; returns it (undeclare it)."""

    def on_query(query: Any) -> None:
        t2 = clock_ns()
        try:
            payload = query.payload
            if payload is None:
                raise WireFormatError("clock query without a payload")
            q = wire.decode(payload.to_bytes(), wire.ClockQuery)
        except WireFormatError as exc:
            query.reply_err(f"bad clock query: {exc}")
            return
        reply = wire.ClockReply(q.t1_ns, t2, 0)
        # t3 as late as possible: after encoding the rest of the reply.
        reply = wire.ClockReply(reply.t1_ns, t2, clock_ns())
        query.reply(query.key_expr, wire.encode(reply))

    return session.declare_queryable(wire.key_clock("*"), on_query)


class ClockSync:
    """Measures ``clock_ns`` (this host's clock) against the router host's clock.

    ``start()`` runs a burst at once and then every ``period_s`` on a daemon thread; ``stop()``
    ends it (call before the session closes). ``sync_once()`` is one burst, for tests and tools.
    """

    def __init__(
        self,
        session: Any,
        box_id: str,
        clock_ns: Callable[[], int] = time.time_ns,
        period_s: float = PERIOD_S,
        burst: int = BURST,
    ) -> None:
        self.session = session
        self.key = wire.key_clock(box_id)
        self.clock_ns = clock_ns
        self.period_s = period_s
        self.burst = burst
        self.estimator = ClockEstimator()
        self.failures = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def exchange(self) -> ClockSample | None:
        """One query; ``None`` if nobody answered in time."""
        import zenoh

        t1 = self.clock_ns()
        replies = self.session.get(
            self.key,
            payload=wire.encode(wire.ClockQuery(t1)),
            timeout=QUERY_TIMEOUT_S,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        sample = None
        for reply in replies:
            t4 = self.clock_ns()
            if sample is not None or reply.ok is None:
                continue
            try:
                r = wire.decode(reply.ok.payload.to_bytes(), wire.ClockReply)
            except WireFormatError as exc:
                log.warning("bad clock reply: %s", exc)
                continue
            if r.t1_ns == t1:
                sample = ClockSample(t1, r.t2_ns, r.t3_ns, t4)
        return sample

    def sync_once(self, burst: int | None = None) -> ClockSample | None:
        samples = []
        for _ in range(burst or self.burst):
            if self._stop.is_set():
                break
            sample = self.exchange()
            if sample is None:
                break  # nobody answers: do not spend the whole burst waiting
            samples.append(sample)
        with self._lock:
            best = self.estimator.add_burst(samples) if samples else None
            if best is None:
                self.failures += 1
        return best

    def estimate(self) -> ClockEstimate:
        with self._lock:
            return self.estimator.estimate(self.clock_ns())

    def to_shared(self, t_local_ns: int) -> int:
        with self._lock:
            return self.estimator.to_shared(t_local_ns)

    def _run(self) -> None:
        warned = False
        while not self._stop.is_set():
            try:
                best = self.sync_once()
            except Exception as exc:  # the session closing under us ends the thread
                if self._stop.is_set():
                    return
                best = None
                log.debug("clock exchange failed: %s", exc)
            if best is None and not warned:
                log.warning(
                    "no clock reply on %s: is `portcas router` running? stamps stay uncorrected",
                    self.key,
                )
                warned = True
            elif best is not None:
                warned = False
            self._stop.wait(self.period_s)

    def start(self) -> ClockSync:
        self._thread = threading.Thread(target=self._run, name="clock-sync", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

"""The one place where zenoh sessions are configured, opened and closed.

``ZenohSettings`` is built once from the command line (``add_zenoh_arguments`` /
``settings_from_args``) and turned into a ``zenoh.Config`` by ``build_config``. Defaults follow the
deployment design: peer mode, connect to the router at ``tcp/127.0.0.1:7447``, multicast scouting
off (turn it on only on a LAN or inside test namespaces), gossip on, fast reconnect.

``Node`` is the life of a service: one ``ExitStack`` holding the session, then publishers,
subscribers, queryables and the liveliness token, undeclared in reverse order before the session
closes; SIGTERM raises ``SystemExit`` like Ctrl-C; counters and a rate-limited reject log feed the
node's ``stats`` queryable, which ``portcas status`` reads.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import ipaddress
import json
import logging
import os
import queue
import signal
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, TypeVar

from portcas import wire
from portcas.errors import ConfigError, WireFormatError

CONGESTION = ("drop", "block")
DRAIN_MAX = 256  # items handled in one go before the serve loop looks at its tick again

log = logging.getLogger("portcas")
_P = TypeVar("_P")

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
LOOPBACK_LISTEN = "tcp/127.0.0.1:0"  # any free port, loopback only


def _loopback(endpoint: str) -> bool:
    """Whether ``endpoint`` (``proto/host:port``) names this host's loopback."""
    address = endpoint.split("/", 1)[1].split("?", 1)[0].split("#", 1)[0]  # no metadata
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class ZenohSettings:
    """How a node joins the zenoh network."""

    # None: the config file's mode (or peer without a file). Secured deployments use client mode:
    # a zenoh router does not forward between peers, and peer-to-peer links bypass its ACL.
    mode: str | None = None
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: Path | None = None
    require_router: bool = False

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"zenoh mode {self.mode!r}; expected peer, client or router")
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise ConfigError(f"zenoh endpoint {ep!r}; expected e.g. tcp/127.0.0.1:7447")


def add_zenoh_arguments(parser: argparse.ArgumentParser, box_id: bool = True) -> None:
    """The zenoh flags every networked command takes."""
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"router/peer endpoint to connect to (repeatable; default {DEFAULT_ROUTER})",
    )
    g.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        default=[],
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7448 (repeatable)",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client"),
        default=None,
        help="zenoh mode (default: the --zenoh-config file's, else peer)",
    )
    g.add_argument(
        "--scouting",
        action="store_true",
        help="enable multicast scouting (LANs and test namespaces only)",
    )
    g.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="JSON5",
        help="zenoh JSON5 config file; flags given here override it",
    )
    g.add_argument(
        "--require-router",
        action="store_true",
        help="exit at start-up if no router answers (detects failed authentication)",
    )
    if box_id:
        parser.add_argument(
            "--box-id",
            default=None,
            metavar="ID",
            help="box id in key expressions (default: the box file's id)",
        )


def settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    connect = tuple(args.connect) if args.connect else ()
    if not connect and args.zenoh_config is None and not args.scouting:
        connect = (DEFAULT_ROUTER,)
    return ZenohSettings(
        mode=args.mode,
        connect=connect,
        listen=tuple(args.listen or ()),
        multicast_scouting=bool(args.scouting),
        config_file=args.zenoh_config,
        require_router=bool(getattr(args, "require_router", False)),
    )


def build_config(s: ZenohSettings) -> Any:
    """A ``zenoh.Config`` for ``s``: the JSON5 file first, then the explicit settings."""
    import zenoh

    if s.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(s.config_file))
        except Exception as exc:  # zenoh raises its own ZError for any parse problem
            raise ConfigError(f"{s.config_file}: not a valid zenoh JSON5 config: {exc}") from None
    else:
        conf = zenoh.Config()
    mode = s.mode or ("peer" if s.config_file is None else None)
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    if s.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(s.connect)))
    if s.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(s.listen)))
    elif s.config_file is None and mode == "peer" and s.connect and all(map(_loopback, s.connect)):
        # zenoh's own peer listener is every interface (tcp/[::]:0), and gossip then links the
        # peers through the host's network address (measured: [fd00::2]); peers of a router on
        # this host listen on loopback only, where the others still reach them directly.
        conf.insert_json5("listen/endpoints", json.dumps([LOOPBACK_LISTEN]))
    if s.config_file is None or s.multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(s.multicast_scouting))
    if s.config_file is None:
        conf.insert_json5("scouting/gossip/enabled", "true")
        # Rejoin a restarted router within a fraction of a second (default backoff is ~4 s).
        retry = {"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 1.5}
        conf.insert_json5("connect/retry", json.dumps(retry))
        if mode == "peer":
            conf.insert_json5(
                "connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": 0})
            )
            conf.insert_json5(
                "connect/exit_on_failure",
                json.dumps({"router": False, "peer": False, "client": True}),
            )
    return conf


def open_session(s: ZenohSettings) -> Any:
    import zenoh

    try:
        session: Any = zenoh.open(build_config(s))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(
            f"cannot open a zenoh session ({exc}); check --connect endpoints, credentials and "
            "that the router is running"
        ) from None
    if s.require_router:
        deadline = time.monotonic() + 3.0
        while not list(session.info.routers_zid()) and time.monotonic() < deadline:
            time.sleep(0.05)
        if not list(session.info.routers_zid()):
            session.close()
            raise ConfigError(
                f"no zenoh router reachable at {list(s.connect)} within 3 s: the router is down, "
                "or it refused this node's credentials (check the certificate or user/password)"
            )
    return session


class _SigTerm(SystemExit):
    pass


def _raise_on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise _SigTerm(0)


def install_sigterm() -> None:
    """Make SIGTERM end the process like Ctrl-C does (so ``finally`` blocks close zenoh)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_on_sigterm)


@dataclass
class RateMeter:
    """Events per second over a sliding window."""

    window_s: float = 2.0
    _times: deque[float] = field(default_factory=deque)

    def tick(self, now: float | None = None) -> None:
        t = time.monotonic() if now is None else now
        self._times.append(t)
        while self._times and t - self._times[0] > self.window_s:
            self._times.popleft()

    def rate_hz(self, now: float | None = None) -> float:
        t = time.monotonic() if now is None else now
        while self._times and t - self._times[0] > self.window_s:
            self._times.popleft()
        return len(self._times) / self.window_s


def sample_timestamp_ns(sample: Any) -> int | None:
    """The publisher's zenoh timestamp of ``sample`` (ns since the epoch), if it has one."""
    ts = getattr(sample, "timestamp", None)
    if ts is None:
        return None
    try:
        return int(ts.get_time().timestamp() * 1e9)
    except (AttributeError, ValueError, OverflowError):
        return None


class Inbox:
    """Queue of ``(key, payload)`` fed by a zenoh callback (``maxsize`` 0: unbounded).

    ``get(timeout_s)`` returns as soon as a sample arrives (no polling delay) or ``None`` after
    ``timeout_s``. A full inbox drops the new sample and counts it in ``dropped``: a service that
    cannot keep up loses the newest data instead of blocking zenoh's network thread. ``stamped``
    items are ``(key, payload, t_pub_ns, t_rx_ns)``: the publisher's timestamp (or None) and the
    arrival time, taken in the callback so they stay exact while the service is busy.
    """

    def __init__(self, maxsize: int = 256, stamped: bool = False) -> None:
        self._q: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize)
        self.stamped = stamped
        self.dropped = 0

    def __call__(self, sample: Any) -> None:
        t_pub_ns = sample_timestamp_ns(sample) if self.stamped else None
        self._put(str(sample.key_expr), sample.payload.to_bytes(), t_pub_ns)

    def put(self, key: str, payload: bytes) -> None:
        """Queue a payload that came another way than this inbox's subscriber (a query's
        reply), as if it had arrived now."""
        self._put(key, payload, None)

    def _put(self, key: str, payload: bytes, t_pub_ns: int | None) -> None:
        item: tuple[Any, ...] = (key, payload)
        if self.stamped:
            item += (t_pub_ns, time.time_ns())
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def get(self, timeout_s: float) -> tuple[Any, ...] | None:
        try:
            if timeout_s <= 0:
                return self._q.get_nowait()
            return self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self, limit: int | None = None) -> Iterator[tuple[Any, ...]]:
        """What is queued now (at most ``limit`` items), without waiting."""
        n = 0
        while (limit is None or n < limit) and (item := self.get(0.0)) is not None:
            n += 1
            yield item

    def drop_counters(self) -> dict[str, int]:
        return {"inbox_dropped": self.dropped}


Stop = threading.Event | Callable[[], bool] | None


def _stopped(stop: Stop) -> bool:
    if stop is None:
        return False
    return stop.is_set() if isinstance(stop, threading.Event) else bool(stop())


class FairInbox:
    """Per-lane bounded queues (one lane per camera) read round-robin through one ``get``.

    One flooding publisher fills only its own lane: when a lane is full its *oldest* sample is
    dropped (counted in ``dropped[lane]``), and ``get`` takes one sample from each non-empty lane
    in turn, so the other lanes are never starved. ``admit(lane)``, when given, runs in the
    callback before the payload is copied (a cheap rate check); a False drops the sample.
    """

    def __init__(
        self,
        lanes: Sequence[str],
        depth: int = 8,
        admit: Callable[[str], bool] | None = None,
    ) -> None:
        self._lanes: dict[str, deque[tuple[str, bytes]]] = {
            lane: deque(maxlen=depth) for lane in lanes
        }
        self._order = list(lanes)
        self._next = 0
        self._cond = threading.Condition()
        self._admit = admit
        self.dropped: dict[str, int] = dict.fromkeys(lanes, 0)

    def lane(self, name: str) -> Callable[[Any], None]:
        """The zenoh callback feeding lane ``name``."""
        q = self._lanes[name]

        def on_sample(sample: Any) -> None:
            with self._cond:
                if self._admit is not None and not self._admit(name):
                    return
                if len(q) == q.maxlen:
                    self.dropped[name] += 1
                q.append((str(sample.key_expr), sample.payload.to_bytes()))
                self._cond.notify()

        return on_sample

    def _pop(self) -> tuple[str, bytes] | None:
        n = len(self._order)
        for k in range(n):
            q = self._lanes[self._order[(self._next + k) % n]]
            if q:
                self._next = (self._next + k + 1) % n
                return q.popleft()
        return None

    def get(self, timeout_s: float) -> tuple[str, bytes] | None:
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while True:
                item = self._pop()
                if item is not None:
                    return item
                left = deadline - time.monotonic()
                if left <= 0 or not self._cond.wait(left):
                    return self._pop()

    def drain(self, limit: int | None = None) -> Iterator[tuple[str, bytes]]:
        """What is queued now, round-robin (at most ``limit`` items), without waiting."""
        n = 0
        while limit is None or n < limit:
            with self._cond:
                item = self._pop()
            if item is None:
                return
            n += 1
            yield item

    def drop_counters(self) -> dict[str, int]:
        return {f"{lane}.inbox_dropped": n for lane, n in self.dropped.items()}


class Node:
    """A service's zenoh life: session, declarations, liveliness, stats and counters.

    Use as a context manager; everything declared through it is undeclared, in reverse order,
    before the session closes::

        with Node("filter", box_id, settings) as node:
            pub = node.publisher(wire.key_pose(box_id, "left"))
            inbox = node.inbox(wire.key_raw(box_id))
            node.serve(inbox, adapter.on_payload, tick=adapter.tick, period_s=0.02)

    A service's node is a payload adapter (``on_payload(key, payload)``, usable without zenoh)
    plus a short ``run()`` that declares what it needs and calls ``serve``.
    """

    def __init__(
        self, service: str, box_id: str, settings: ZenohSettings, node_id: str | None = None
    ) -> None:
        self.service = service
        self.box_id = box_id
        self.settings = settings
        self.node_id = (
            node_id or f"{socket.gethostname()[:16]}-{os.getpid()}-{uuid.uuid4().hex[:4]}"
        )
        self.node_id = "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in self.node_id)[
            :32
        ]
        self.started_ns = time.time_ns()
        self.counters: dict[str, int] = {"received": 0, "rejected": 0, "published": 0}
        self.rates: dict[str, RateMeter] = {}
        self.details: dict[str, str] = {}
        self.last_error = ""
        self._reject_log_t = 0.0
        self._reject_suppressed = 0
        self._lock = threading.Lock()
        self._stack = contextlib.ExitStack()
        self.session: Any = None

    # -- lifecycle
    def __enter__(self) -> Node:
        install_sigterm()
        self.session = open_session(self.settings)
        self._stack.callback(self.session.close)
        token = self.session.liveliness().declare_token(
            wire.key_alive(self.box_id, self.service, self.node_id)
        )
        self._stack.callback(token.undeclare)
        q = self.session.declare_queryable(
            wire.key_stats(self.box_id, self.service, self.node_id), self._reply_stats
        )
        self._stack.callback(q.undeclare)
        log.info(
            "%s %s up (box %s, zid %s)", self.service, self.node_id, self.box_id, self.session.zid()
        )
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()
        log.info("%s %s stopped", self.service, self.node_id)

    def _declared(self, obj: Any) -> Any:
        self._stack.callback(obj.undeclare)
        return obj

    def publisher(self, key: str, express: bool = False, congestion: str = "drop") -> Any:
        """Declare a msgpack publisher. ``congestion``: ``"drop"`` (live data: a slow link loses
        samples, never stalls the service) or ``"block"`` (every sample must arrive: replay)."""
        import zenoh

        if congestion not in CONGESTION:
            raise ValueError(f"congestion {congestion!r}; expected one of {', '.join(CONGESTION)}")
        return self._declared(
            self.session.declare_publisher(
                key,
                encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("msgpack"),
                congestion_control=getattr(zenoh.CongestionControl, congestion.upper()),
                priority=zenoh.Priority.DATA,
                express=express,
            )
        )

    def subscriber(
        self, key: str, handler: Any = None, ring: int | None = None, fifo: int | None = None
    ) -> Any:
        """Declare a subscriber: a callback, or a ``RingChannel(ring)`` / ``FifoChannel(fifo)``."""
        import zenoh

        if handler is None:
            handler = (
                zenoh.handlers.RingChannel(ring)
                if ring
                else zenoh.handlers.FifoChannel(fifo or 256)
            )
        return self._declared(self.session.declare_subscriber(key, handler))

    def inbox(self, key: str, maxsize: int = 256, stamped: bool = False) -> Inbox:
        """Subscribe ``key`` into an ``Inbox`` the service's main loop reads (see ``serve``)."""
        box = Inbox(maxsize, stamped)
        self._declared(self.session.declare_subscriber(key, box))
        return box

    def fair_inbox(
        self,
        keys: Mapping[str, str],
        depth: int = 8,
        admit: Callable[[str], bool] | None = None,
    ) -> FairInbox:
        """Subscribe each ``keys[lane]`` into its own lane of a ``FairInbox``."""
        box = FairInbox(list(keys), depth, admit)
        for lane, key in keys.items():
            self._declared(self.session.declare_subscriber(key, box.lane(lane)))
        return box

    def queryable(self, key: str, handler: Callable[[Any], None]) -> Any:
        return self._declared(self.session.declare_queryable(key, handler))

    # -- the serve loop
    def serve(
        self,
        inbox: Inbox | FairInbox | None = None,
        on_payload: Callable[..., object] | None = None,
        tick: Callable[[int], object] | None = None,
        period_s: float = 0.1,
        stop: Stop = None,
        aligned: bool = False,
        catch_up: bool = False,
    ) -> None:
        """Hand each inbox item to ``on_payload`` the moment it arrives and call ``tick(t_ns)``
        every ``period_s``, until ``stop`` (an ``Event`` or a callable) says so.

        ``t_ns`` is the tick's scheduled wall time. ``aligned``: ticks fall on multiples of the
        period (every node of a box then samples the same instants). A tick more than a period
        late is counted in ``late_ticks``; the schedule then restarts from now, or with
        ``catch_up`` ticks run back to back until it is met (simulated time must not skip).
        """
        period_ns = max(1, round(period_s * 1e9))

        def anchor(t_ns: int) -> int:
            return (t_ns // period_ns) * period_ns if aligned else t_ns

        next_ns = anchor(time.time_ns()) + (period_ns if aligned else 0)
        while not _stopped(stop):
            wait_s = (next_ns - time.time_ns()) / 1e9
            if inbox is not None:
                item = inbox.get(wait_s)
                if item is not None:
                    assert on_payload is not None
                    on_payload(*item)
                    for more in inbox.drain(DRAIN_MAX):  # a burst, before the next tick
                        on_payload(*more)
                    self.counters.update(inbox.drop_counters())
            elif wait_s > 0:
                time.sleep(wait_s)
            now_ns = time.time_ns()
            if next_ns - now_ns > 2 * period_ns:  # the wall clock stepped back
                next_ns = anchor(now_ns) + (period_ns if aligned else 0)
            if now_ns < next_ns:
                continue
            if now_ns - next_ns > period_ns:
                self.count("late_ticks")
                if not catch_up:
                    next_ns = anchor(now_ns)
            if tick is not None:
                tick(next_ns)
            next_ns += period_ns

    # -- accounting
    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] = self.counters.get(name, 0) + n
            meter = self.rates.get(name)
            if meter is None:
                meter = self.rates[name] = RateMeter()
            meter.tick()

    def reject(self, reason: str | Exception, key: str = "") -> None:
        """Count and log (at most once a second) a message we could not use."""
        text = f"{key}: {reason}" if key else str(reason)
        with self._lock:
            self.counters["rejected"] = self.counters.get("rejected", 0) + 1
            self.last_error = text[: wire.MAX_STR]
            now = time.monotonic()
            if now - self._reject_log_t >= 1.0:
                extra = f" (+{self._reject_suppressed} more)" if self._reject_suppressed else ""
                log.warning("rejected message%s: %s", extra, text)
                self._reject_log_t = now
                self._reject_suppressed = 0
            else:
                self._reject_suppressed += 1

    def decode(self, sample: Any, cls: type[wire.M]) -> wire.M | None:
        """Decode a sample as ``cls``; count it as received or rejected."""
        return self.accept(
            str(sample.key_expr), sample.payload.to_bytes(), lambda _key, b: wire.decode(b, cls)
        )

    def accept(self, key: str, payload: bytes, parse: Callable[[str, bytes], _P]) -> _P | None:
        """Count ``payload`` as received and ``parse`` it; a ``WireFormatError`` is counted and
        logged as a rejection (None)."""
        self.count("received")
        try:
            return parse(key, payload)
        except WireFormatError as exc:
            self.reject(exc, key)
            return None

    def put(self, publisher: Any, msg: wire.Message) -> None:
        publisher.put(wire.encode(msg))
        self.count("published")

    def stats(self) -> wire.Stats:
        with self._lock:
            return wire.Stats(
                box=self.box_id,
                service=self.service,
                node_id=self.node_id,
                host=socket.gethostname()[:64],
                pid=os.getpid(),
                started_ns=self.started_ns,
                counters=dict(self.counters),
                rates_hz={k: round(m.rate_hz(), 2) for k, m in self.rates.items()},
                last_error=self.last_error,
                details=dict(self.details),
            )

    def _reply_stats(self, query: Any) -> None:
        query.reply(
            wire.key_stats(self.box_id, self.service, self.node_id), wire.encode(self.stats())
        )


def query_stats(session: Any, box_id: str = "*", timeout_s: float = 1.0) -> list[wire.Stats]:
    """Ask every live node of ``box_id`` for its ``Stats``."""
    out = []
    for reply in session.get(wire.key_stats(box_id), timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            out.append(wire.decode(reply.ok.payload.to_bytes(), wire.Stats))
        except WireFormatError as exc:
            log.warning("bad stats reply from %s: %s", reply.ok.key_expr, exc)
    return out


def alive_tokens(session: Any, box_id: str = "*", timeout_s: float = 1.0) -> list[dict[str, str]]:
    """Live services of ``box_id`` from their liveliness tokens."""
    out = []
    for reply in session.liveliness().get(wire.key_alive(box_id), timeout=timeout_s):
        if reply.ok is not None:
            with contextlib.suppress(WireFormatError):
                out.append(wire.parse_key(str(reply.ok.key_expr)))
    return out


@contextlib.contextmanager
def session_scope(s: ZenohSettings) -> Iterator[Any]:
    """A plain session (tools and tests) that is always closed."""
    install_sigterm()
    session = open_session(s)
    try:
        yield session
    finally:
        session.close()


def setup_logging(verbose: int = 0, json_logs: bool = False) -> None:
    """Logs go to stderr; stdout is for results (``--json``)."""
    level = logging.DEBUG if verbose > 1 else logging.INFO if verbose >= 0 else logging.WARNING
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("zenoh").setLevel(logging.WARNING)


def fetch_box(session: Any, box_id: str, timeout_s: float = 5.0) -> Any:
    """Get the box file from the ``config/box`` queryable (served by the triangulator).

    Retries until ``timeout_s``; raises ``ConfigError`` saying what to do when nobody answers.
    """
    from portcas.box import loads_box

    deadline = time.monotonic() + timeout_s
    last = "no reply"
    while time.monotonic() < deadline:
        for reply in session.get(wire.key_config_box(box_id), timeout=1.0):
            if reply.ok is None:
                last = f"error reply: {reply.err.payload.to_string() if reply.err else '?'}"
                continue
            try:
                cfg = wire.decode(reply.ok.payload.to_bytes(), wire.BoxConfig)
                return loads_box(cfg.toml, f"config/box of {box_id}")
            except (WireFormatError, ConfigError) as exc:
                last = str(exc)
        time.sleep(0.2)
    raise ConfigError(
        f"no box file for box {box_id!r} on {wire.key_config_box(box_id)} ({last}); start the "
        "triangulator (it serves the box file) or pass --box FILE"
    )


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (for local routers in tests and benchmarks)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_accepting(endpoint: str, timeout_s: float = 10.0) -> bool:
    """Wait until ``tcp/HOST:PORT`` (or ``tls/...``) accepts TCP connections; False on timeout."""
    host, _, port = endpoint.split("/", 1)[-1].rpartition(":")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection((host, int(port)), 0.2):
            return True
        time.sleep(0.05)
    return False


def config_from_namespace(cls: type[Any], args: argparse.Namespace, **given: Any) -> Any:
    """A (frozen) config dataclass ``cls`` from the same-named command-line arguments; ``given``
    supplies the fields that are computed or nested instead of read as they are. A field with a
    default that the command has no option for keeps its default."""
    names = [f.name for f in dataclasses.fields(cls) if f.name not in given]
    return cls(**{n: getattr(args, n) for n in names if hasattr(args, n)}, **given)

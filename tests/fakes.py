"""What the node tests share: a clock under the test's control, nodes without zenoh, a node
served in a thread, a command line parsed as ``portcas`` parses it."""

from __future__ import annotations

import argparse
import contextlib
import threading
from collections.abc import Callable, Iterator

import msgpack

from portcas import wire
from portcas.box import Box
from portcas.session import Node, ZenohSettings
from services.filter.node import FilterNode, FilterNodeConfig
from services.triangulator.node import TriangulatorConfig, TriangulatorNode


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


def offline_triangulator(
    box: Box, config: TriangulatorConfig | None = None, clock: FakeClock | None = None
) -> tuple[TriangulatorNode, list[wire.Raw], Node]:
    """A triangulator node without zenoh: what it publishes collects in the list; ``Node``
    counts without opening a session."""
    out: list[wire.Raw] = []
    node = Node("triangulator", box.id, ZenohSettings())
    tri = TriangulatorNode(
        box,
        config or TriangulatorConfig(),
        node,
        lambda inst, raw: out.append(raw),
        clock or FakeClock(),
    )
    return tri, out, node


def offline_filter(
    box: Box, config: FilterNodeConfig | None = None, clock: FakeClock | None = None
) -> tuple[FilterNode, list[wire.Pose], Node]:
    """A filter node without zenoh (see ``offline_triangulator``), on ``box`` itself."""
    out: list[wire.Pose] = []
    node = Node("filter", box.id, ZenohSettings())
    flt = FilterNode(
        box,
        config or FilterNodeConfig(box="default"),
        node,
        lambda inst, pose: out.append(pose),
        clock or FakeClock(),
    )
    return flt, out, node


@contextlib.contextmanager
def serving(
    run: Callable[..., object], *args: object, join_s: float = 5.0
) -> Iterator[threading.Thread]:
    """``run(*args, stop)`` in a thread for the block; then ``stop`` is set and the thread
    joined for up to ``join_s`` (assert ``not worker.is_alive()`` to check it ended)."""
    stop = threading.Event()
    worker = threading.Thread(target=run, args=(*args, stop), daemon=True)
    worker.start()
    try:
        yield worker
    finally:
        stop.set()
        worker.join(join_s)


def cli_args(command: str, *argv: str) -> argparse.Namespace:
    """``portcas COMMAND ARGV...`` parsed by the real command line."""
    from apps.cli import build_parser

    return build_parser(command).parse_args([command, *argv])


def malformed(key: str, good: dict[str, object]) -> list[tuple[str, bytes]]:
    """On a node's own ``key``, payloads no node may accept: not msgpack, msgpack but not a
    message, and the valid message ``good`` (its wire dict) with a text stamp."""
    return [
        (key, b"\xc1\xff not msgpack"),
        (key, msgpack.packb([1, 2, 3])),
        (key, msgpack.packb(dict(good, t_ns="yesterday"))),
    ]

"""Seeded generators of valid, mutated and hostile PortCAS payloads for the fuzz tests.

Fast enough for 100 000 messages per subscriber in a few seconds: byte-level mutations (bit flips,
interesting bytes, insertions, deletions, truncation, splicing), structure-aware mutations of the
decoded msgpack map (a field replaced by a hostile value, removed, added, wrong version), random
bytes, and hand-made hostile encodings (size-bomb headers, deep nesting, trailing data, non-map
roots, non-string keys, oversized payloads).
"""

from __future__ import annotations

import random
import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import msgpack
import numpy as np

from portcas import wire
from portcas.box import dump_box, load_box
from portcas.errors import WireFormatError

BOX = load_box(None)
BOX_ID = BOX.id
CAMS = BOX.camera_ids
INSTS = BOX.instrument_names

MESSAGE_CLASSES: tuple[type[wire.Message], ...] = (
    wire.Markers,
    wire.Raw,
    wire.Pose,
    wire.Truth,
    wire.Input,
    wire.SimEvent,
    wire.SimState,
    wire.BoxConfig,
    wire.Stats,
)

_INTERESTING_BYTES = bytes(
    [
        0x00,
        0x01,
        0x7F,
        0x80,
        0xFF,
        0xC0,
        0xC1,
        0xC2,
        0xC3,
        0xC4,
        0xC6,
        0xC9,
        0xCA,
        0xCB,
        0xCF,
        0xD3,
        0xDB,
        0xDC,
        0xDD,
        0xDE,
        0xDF,
        0x90,
        0x9F,
        0x80,
        0x8F,
        0xA0,
        0xBF,
        0xD9,
    ]
)
_SIZE_BOMBS = [
    b"\xdd\xff\xff\xff\xff",  # array32 of 4 G items
    b"\xdf\xff\xff\xff\xff",  # map32 of 4 G pairs
    b"\xdb\xff\xff\xff\xff",  # str32 of 4 GB
    b"\xc6\xff\xff\xff\xff",  # bin32 of 4 GB
    b"\xc9\xff\xff\xff\xff\x01",  # ext32 of 4 GB
    b"\xdc\xff\xff",  # array16 of 65535 items
    b"\xde\xff\xff",  # map16 of 65535 pairs
]


def hostile_values(rng: random.Random) -> Any:
    """One value a decoder must survive in any field."""
    choice = rng.randrange(24)
    deep: Any = 0
    if choice == 0:
        for _ in range(rng.randrange(2, 40)):
            deep = [deep]
        return deep
    return [
        None,
        True,
        False,
        -1,
        0,
        2**64 - 1,
        -(2**63),
        2**63,
        1e308,
        -1e308,
        float("nan"),
        float("inf"),
        float("-inf"),
        "",
        "x" * rng.randrange(200, 400),
        "\u00e9\u4e2d\U0001f600",
        b"\x00\xff" * rng.randrange(1, 50),
        [],
        [0.0] * rng.randrange(1, 250),
        {},
        {"a": {"b": {"c": [1, 2, {"d": None}]}}},
        3.5,
        [float("nan")] * 3,
    ][choice - 1]


# ---------------------------------------------------------------- valid messages


def _uv_in(cam_index: int, rng: random.Random) -> np.ndarray:
    cam = BOX.cameras[cam_index]
    return np.array([rng.uniform(0, cam.width_px - 1), rng.uniform(0, cam.height_px - 1)])


def _unit(rng: random.Random) -> np.ndarray:
    v = np.array([rng.gauss(0, 1), rng.gauss(0, 1), rng.gauss(0, 1)]) + 1e-9
    return v / np.linalg.norm(v)


def _cov(rng: random.Random) -> np.ndarray:
    a = np.array([[rng.uniform(-1, 1) for _ in range(3)] for _ in range(3)])
    c = a @ a.T + 0.01 * np.eye(3)
    return (c + c.T) / 2


def valid_message(cls: type[wire.Message], rng: random.Random, seq: int = 0) -> wire.Message:
    """A random message of ``cls`` that ``wire.decode`` must accept."""
    t_ns = 1_700_000_000_000_000_000 + seq * 33_333_333
    p = np.array([rng.uniform(-60, 60), rng.uniform(-60, 60), rng.uniform(0, 80)])
    inst = rng.choice(INSTS)
    if cls is wire.Markers:
        ci = rng.randrange(len(CAMS))
        dets = tuple(
            wire.MarkerDetection(i, _uv_in(ci, rng), rng.uniform(1, 500), rng.uniform(0, 1))
            for i in rng.sample(INSTS, rng.randrange(len(INSTS) + 1))
        )
        return wire.Markers(BOX_ID, CAMS[ci], t_ns, seq, 1280, 720, dets, t_ns + 1000)
    if cls is wire.Raw:
        return wire.Raw(
            BOX_ID,
            inst,
            t_ns,
            seq,
            p,
            _cov(rng),
            rng.uniform(0, 3),
            tuple(rng.sample(CAMS, rng.randrange(2, len(CAMS) + 1))),
            rng.choice(["lsq", "paper"]),
            t_ns + 5,
        )
    if cls is wire.Pose:
        return wire.Pose(
            BOX_ID,
            inst,
            t_ns,
            seq,
            p,
            p * 2,
            _cov(rng),
            _unit(rng),
            rng.choice(wire.STATUSES),
            t_ns,
        )
    if cls is wire.Truth:
        return wire.Truth(BOX_ID, inst, t_ns, p, rng.random() < 0.5)
    if cls is wire.Input:
        return wire.Input(
            BOX_ID,
            inst,
            t_ns,
            seq,
            rng.choice(wire.TOOLS),
            rng.random() < 0.5,
            rng.random() < 0.5,
            rng.choice(wire.COMMANDS),
            (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-5, 5)),
        )
    if cls is wire.SimEvent:
        return wire.SimEvent(
            BOX_ID,
            t_ns,
            seq,
            rng.uniform(0, 600),
            rng.choice(wire.EVENT_KINDS),
            "clip_cystic_artery",
            rng.choice(wire.SEVERITIES),
            "ok",
            inst,
        )
    if cls is wire.SimState:
        tools = {
            i: wire.ToolState(
                rng.choice(wire.TOOLS),
                p,
                rng.random() < 0.5,
                rng.random() < 0.5,
                rng.random() < 0.5,
            )
            for i in INSTS
        }
        return wire.SimState(
            BOX_ID,
            t_ns,
            seq,
            rng.uniform(0, 600),
            "dissection",
            {"triangle": rng.random() < 0.5, "plate": False},
            rng.uniform(0, 100),
            rng.randrange(5),
            rng.randrange(2),
            tools,
            {"path_mm": rng.uniform(0, 1e4)},
        )
    if cls is wire.BoxConfig:
        return wire.BoxConfig(BOX_ID, _BOX_TOML)
    if cls is wire.Stats:
        return wire.Stats(
            BOX_ID,
            "filter",
            f"node-{seq % 7}",
            "host",
            1234,
            t_ns,
            {"received": seq, "rejected": 0},
            {"received": 30.0},
            "",
            {"left": "tracking"},
        )
    raise TypeError(cls)


_BOX_TOML = dump_box(BOX)


# ---------------------------------------------------------------- mutations


def mutate_bytes(data: bytes, rng: random.Random, pool: list[bytes]) -> bytes:
    """One to four byte-level mutations of ``data``."""
    b = bytearray(data)
    for _ in range(rng.randrange(1, 5)):
        op = rng.randrange(8)
        n = len(b)
        if op == 0 and n:  # bit flips
            for _ in range(rng.randrange(1, 9)):
                i = rng.randrange(n)
                b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and n:  # interesting byte
            b[rng.randrange(n)] = rng.choice(_INTERESTING_BYTES)
        elif op == 2:  # insert random bytes
            i = rng.randrange(n + 1)
            b[i:i] = rng.randbytes(rng.randrange(1, 16))
        elif op == 3 and n:  # delete a slice
            i = rng.randrange(n)
            del b[i : i + rng.randrange(1, 32)]
        elif op == 4 and n:  # truncate
            del b[rng.randrange(n) :]
        elif op == 5 and pool:  # splice with another payload
            other = rng.choice(pool)
            i, j = rng.randrange(n + 1), rng.randrange(len(other) + 1)
            b = b[:i] + bytearray(other[j:])
        elif op == 6 and n:  # duplicate a slice
            i = rng.randrange(n)
            b[i:i] = b[i : i + rng.randrange(1, 64)]
        elif op == 7 and n:  # size-bomb header in the middle
            i = rng.randrange(n)
            b[i:i] = rng.choice(_SIZE_BOMBS)
    return bytes(b)


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield (*prefix, i)
            yield from _paths(v, (*prefix, i))


def mutate_structure(base: bytes, paths: list[tuple[Any, ...]], rng: random.Random) -> bytes:
    """Re-encoded map with one field replaced, removed or added, or a wrong version.

    ``paths`` are the field paths of ``base`` (``_paths``), computed once per base payload.
    """
    d = msgpack.unpackb(base, raw=False)  # a fresh copy, much faster than deepcopy
    op = rng.randrange(10)
    if op < 6 and paths:
        path = rng.choice(paths)
        parent = d
        for k in path[:-1]:
            parent = parent[k]
        parent[path[-1]] = hostile_values(rng)
    elif op < 8 and paths:
        path = rng.choice(paths)
        parent = d
        for k in path[:-1]:
            parent = parent[k]
        if isinstance(parent, dict):
            del parent[path[-1]]
        else:
            parent.pop(path[-1])
    elif op == 8:
        d[rng.choice(["extra", "markers", "p_mm", "zz" * 100])] = hostile_values(rng)
    else:
        d["v"] = rng.choice([0, 2, -1, "1", 1.0, None, [1]])
    try:
        return msgpack.packb(d, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return msgpack.packb({"v": 1, "x": str(d)[:100]}, use_bin_type=True)


def hostile_payload(rng: random.Random, max_bytes: int) -> bytes:
    """A hand-made attack: size bombs, deep nesting, oversize, trailing data, odd roots and keys."""
    op = rng.randrange(9)
    if op == 0:
        return b"\x82\xa1v\x01\xa1x" + rng.choice(_SIZE_BOMBS)
    if op == 1:
        return rng.choice(_SIZE_BOMBS) + rng.randbytes(rng.randrange(0, 32))
    if op == 2:
        depth = rng.choice([100, 1000, 5000, 100_000])
        return b"\x81\xa1v" + b"\x91" * depth + b"\xc0"
    if op == 3:
        depth = rng.choice([500, 2000, 20_000])
        return b"\x81\xa1a" * depth + b"\xc0"
    if op == 4:
        return rng.randbytes(max_bytes + 1 + rng.randrange(64))
    if op == 5:
        return msgpack.packb({"v": 1}) + rng.randbytes(rng.randrange(1, 8))
    if op == 6:
        return msgpack.packb(rng.choice([[1, 2], 7, "v", None, b"\x01", 1.5]))
    if op == 7:
        return msgpack.packb({1: 2, "v": 1}, strict_types=False)
    nested: Any = 1
    for _ in range(rng.randrange(10, 60)):
        nested = [nested]
    return msgpack.packb({"v": 1, "k": nested})


class PayloadFuzzer:
    """Seeded stream of garbage derived from valid payloads of one message class."""

    def __init__(self, cls: type[wire.Message], seed: int, n_base: int = 64) -> None:
        self.cls = cls
        self.rng = random.Random(seed)
        self.base = [wire.encode(valid_message(cls, self.rng, i)) for i in range(n_base)]
        self.base_paths = [list(_paths(msgpack.unpackb(b, raw=False))) for b in self.base]
        self.max_bytes = cls.MAX_BYTES

    def garbage(self) -> bytes:
        r = self.rng.random()
        if r < 0.40:
            return mutate_bytes(self.rng.choice(self.base), self.rng, self.base)
        if r < 0.85:
            i = self.rng.randrange(len(self.base))
            return mutate_structure(self.base[i], self.base_paths[i], self.rng)
        if r < 0.95:
            return self.rng.randbytes(self.rng.randrange(0, 300))
        return hostile_payload(self.rng, self.max_bytes)


def is_wire_valid(payload: bytes, cls: type[wire.Message]) -> bool:
    try:
        wire.decode(payload, cls)
    except WireFormatError:
        return False
    return True


def random_key(rng: random.Random) -> str:
    """A key that is not a PortCAS key of this box's kind (random, other box, other kind)."""
    op = rng.randrange(5)
    if op == 0:
        return "".join(rng.choice("portcas/*$#?a-z0_") for _ in range(rng.randrange(0, 60)))
    if op == 1:
        return f"portcas/other/cam/{rng.choice(CAMS)}/markers"
    if op == 2:
        return f"portcas/{BOX_ID}/sim/state"
    if op == 3:
        return f"portcas/{BOX_ID}/" + "/".join(
            rng.choice(["cam", "track", "x", "**"]) for _ in range(3)
        )
    return "notportcas/" + BOX_ID


class HangError(Exception):
    pass


@contextmanager
def watchdog(seconds: float) -> Iterator[None]:
    """Turn a hang (no return within ``seconds``) into ``HangError`` in the main thread."""

    def _fire(signum: int, frame: Any) -> None:
        raise HangError(f"no progress within {seconds} s")

    old = signal.signal(signal.SIGALRM, _fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def run_stream(
    n: int, make: Callable[[int], tuple[str, bytes, bool]], feed: Callable[[str, bytes], None]
) -> dict[str, int]:
    """Feed ``n`` messages made by ``make(i) -> (key, payload, is_valid)``; counts by kind."""
    counts = {"total": 0, "valid": 0, "garbage": 0}
    for i in range(n):
        key, payload, ok = make(i)
        feed(key, payload)
        counts["total"] += 1
        counts["valid" if ok else "garbage"] += 1
    return counts

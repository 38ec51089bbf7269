"""100 000 random and mutated payloads per message class through ``portcas.wire.decode``.

Every payload either decodes or raises ``WireFormatError`` (anything else is a crash); a watchdog
turns a hang into a failure; valid messages interleaved with the garbage decode to exactly what
was sent; whatever is accepted survives re-encoding. Hostile size headers, deep nesting and
oversized payloads are refused without allocating what they claim.
"""

from __future__ import annotations

import random
import tracemalloc
import zlib

import msgpack
import numpy as np
import pytest
from fuzz_inputs import (
    MESSAGE_CLASSES,
    PayloadFuzzer,
    hostile_payload,
    valid_message,
    watchdog,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from portcas import wire
from portcas.errors import WireFormatError

N_MESSAGES = 100_000
VALID_EVERY = 10


def _same(a: wire.Message, b: wire.Message) -> bool:
    return msgpack.packb(a.to_wire()) == msgpack.packb(b.to_wire())


@pytest.mark.parametrize("cls", MESSAGE_CLASSES, ids=lambda c: c.__name__)
def test_decode_survives_100k_hostile_payloads(cls: type[wire.Message]) -> None:
    """No crash, no hang; rejections counted; interleaved valid messages all decode exactly."""
    fz = PayloadFuzzer(cls, seed=zlib.crc32(cls.__name__.encode()))
    rng = random.Random(7)
    accepted = rejected = valid_ok = valid_sent = 0
    with watchdog(60.0):
        for i in range(N_MESSAGES):
            if i % VALID_EVERY == 0:
                msg = valid_message(cls, rng, i)
                valid_sent += 1
                got = wire.decode(wire.encode(msg), cls)
                valid_ok += _same(got, msg)
                continue
            payload = fz.garbage()
            try:
                got = wire.decode(payload, cls)
            except WireFormatError:
                rejected += 1
                continue
            except Exception as exc:  # a crash: report the reproducer
                pytest.fail(
                    f"{cls.__name__} #{i}: {type(exc).__name__}: {exc}; payload {payload[:80]!r}"
                )
            accepted += 1
            again = wire.decode(wire.encode(got), cls)  # what we accept, we can re-send
            assert _same(again, got)
    assert valid_ok == valid_sent == N_MESSAGES // VALID_EVERY
    assert accepted + rejected == N_MESSAGES - valid_sent
    assert rejected > 0.5 * (N_MESSAGES - valid_sent)  # the fuzzer really produces garbage
    print(
        f"{cls.__name__}: {N_MESSAGES} messages, {rejected} rejected, {accepted} mutants accepted"
    )


BOMBS = {
    "array32 header": b"\x82\xa1v\x01\xa1x\xdd\xff\xff\xff\xff",
    "map32 header": b"\x82\xa1v\x01\xa1x\xdf\xff\xff\xff\xff",
    "str32 header": b"\x82\xa1v\x01\xa1x\xdb\xff\xff\xff\xff",
    "bin32 header": b"\x82\xa1v\x01\xa1x\xc6\xff\xff\xff\xff",
    "ext32 header": b"\x82\xa1v\x01\xa1x\xc9\xff\xff\xff\xff\x01",
    "deep nesting": b"\x81\xa1v" + b"\x91" * 200_000 + b"\xc0",
    "deep maps": b"\x81\xa1a" * 100_000 + b"\xc0",
    "array of 60000 nils": b"\x82\xa1v\x01\xa1x\xdc\xea\x60" + b"\xc0" * 60_000,
    "oversized payload": b"\x81\xa1v\x01" + b"\xc0" * (4 * 1024 * 1024),
}


@pytest.mark.parametrize("name", list(BOMBS))
@pytest.mark.parametrize(
    "cls", [wire.Markers, wire.SimState, wire.BoxConfig], ids=lambda c: c.__name__
)
def test_bombs_are_refused_before_they_cost_memory(cls: type[wire.Message], name: str) -> None:
    """Size headers claiming gigabytes, 200 000-deep nesting, huge arrays and 4 MiB payloads are
    refused with WireFormatError while allocating well under 1 MiB beyond the payload itself."""
    payload = BOMBS[name]
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        with pytest.raises(WireFormatError):
            wire.decode(payload, cls)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # BoxConfig may copy a payload up to its 1 MiB limit before parsing; nothing may scale with
    # what a header claims.
    limit = 1024 * 1024 + (len(payload) if len(payload) <= cls.MAX_BYTES else 0)
    assert peak < limit, f"{name}: peak {peak} bytes"


def test_hostile_generator_covers_every_attack_kind() -> None:
    """Each hand-made attack is rejected by every message class."""
    rng = random.Random(3)
    for _ in range(300):
        payload = hostile_payload(rng, wire.MAX_PAYLOAD_BYTES)
        for cls in MESSAGE_CLASSES:
            if len(payload) > wire.MAX_PAYLOAD_BYTES and len(payload) < cls.MAX_BYTES:
                continue  # random bytes under BoxConfig's limit are covered by the stream test
            with pytest.raises(WireFormatError):
                wire.decode(payload, cls)


_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats()
    | st.text(max_size=40)
    | st.binary(max_size=40)
)
_values = st.recursive(
    _scalars,
    lambda kids: (
        st.lists(kids, max_size=6) | st.dictionaries(st.text(max_size=8), kids, max_size=6)
    ),
    max_leaves=30,
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cls=st.sampled_from(MESSAGE_CLASSES),
    seed=st.integers(0, 2**16),
    field=st.text(max_size=12),
    value=_values,
)
def test_any_field_set_to_any_value_is_decoded_or_refused(
    cls: type[wire.Message], seed: int, field: str, value: object
) -> None:
    """Property: a valid map with any field replaced by any msgpack value never crashes decode."""
    d = valid_message(cls, random.Random(seed), 1).to_wire()
    key = field if field and seed % 2 else sorted(d)[seed % len(d)]
    d[key] = value
    try:
        payload = msgpack.packb(d, use_bin_type=True)
    except (OverflowError, ValueError):
        return
    try:
        got = wire.decode(payload, cls)
    except WireFormatError:
        return
    assert _same(wire.decode(wire.encode(got), cls), got)
    for arr in (getattr(got, "p_mm", None), getattr(got, "cov_mm2", None)):
        if arr is not None:
            assert np.all(np.isfinite(arr))

"""``portcas.audit.AuditLog`` on zenoh 1.10's own log lines (as the router's stdout carries them)."""

from __future__ import annotations

import logging

import pytest

from portcas.audit import AuditLog

T = "2026-12-16T12:54:49.334011Z TRACE  rx-1 ThreadId(09) zenoh::net::routing::interceptor::"
ZID = "e0462f24a8586de44717a466b939eb44"
SUBJ = f"Interface(lo)+CertCommonName(phone-cam0)+Transport(Tls)+{ZID}"
KEY = "portcas/lab1/cam/cam1/markers"


def test_denials_name_the_identity_and_key_and_skip_cache_filling() -> None:
    a = AuditLog()
    # zenoh fills its permission cache for a declared key: every kind is evaluated, none tried
    a.feed(f"{T}access_control: ACL (ingress): caching permissions for `{KEY}` ...")
    a.feed(f"{T}access_control: {ZID} on {SUBJ} is unauthorized to Query (ingress) on {KEY}")
    a.feed(f"{T}access_control: {ZID} on {SUBJ} is unauthorized to Put (ingress) on {KEY}")
    assert a.denials == {}
    assert a.identities[ZID] == "phone-cam0"  # learnt from the cache lines
    for _ in range(3):  # the real attempts use the cache
        a.feed(
            f"{T}access_control: Using cached result: {ZID} is unauthorized to Put (ingress) "
            f"on {KEY}"
        )
    a.feed(f"{T}access_control: Using cached result: {ZID} is authorized to Put (ingress) on x")
    a.feed(f"{T}access_control: Using cached result: {ZID} is unauthorized to Put (egress) on y")
    snap = a.snapshot()
    assert [(d["identity"], d["action"], d["key"], d["count"]) for d in snap["denials"]] == [
        ("phone-cam0", "Put", KEY, 3)
    ]
    assert snap["egress_denied"] == 1  # counted, not an attempt


def test_a_direct_decision_after_the_cache_counts() -> None:
    """A put on an undeclared key is decided without the cache, on any thread."""
    a = AuditLog()
    a.feed(f"{T}access_control: {ZID} on {SUBJ} is unauthorized to Put (ingress) on {KEY}")
    assert [d.count for d in a.denials.values()] == [1]


def test_refused_connections_with_reason_and_address() -> None:
    a = AuditLog()
    tls = "2026-12-16T12:54:53.790830Z  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: "
    a.feed(
        f"\x1b[2m{tls}\x1b[0m invalid peer certificate: BadSignature. "
        "Hint: increase the system open file limit."
    )
    a.feed(f"{tls}peer sent no certificates. Hint: increase the system open file limit.")
    acc = "2026-12-16T13:27:02.424128Z TRACE acc-0 ThreadId(05) "
    acc += "zenoh_transport::unicast::establishment::accept: "
    a.feed(
        f"{acc}Establishment Accept InitSyn: tcp/127.0.0.1:7447 => tcp/10.0.0.9:34572. Received: x"
    )
    a.feed(f"{acc}UsrPwd extension - Recv OpenSyn. Invalid password. at /root/usrpwd.rs:424.")
    a.feed(f"{acc}UsrPwd extension - Recv InitSyn. Expected extension. at /root/usrpwd.rs:1.")
    got = {(r["reason"], r["remote"]) for r in a.snapshot()["refused"]}
    assert got == {
        ("TLS: invalid peer certificate: BadSignature", "unauthenticated TLS client"),
        ("TLS: peer sent no certificates", "unauthenticated TLS client"),
        ("user/password: invalid password", "10.0.0.9:34572"),
        ("user/password: no credentials", "10.0.0.9:34572"),
    }


def test_log_is_rate_limited_per_key(caplog: pytest.LogCaptureFixture) -> None:
    a = AuditLog(summary_s=3600.0)
    line = f"{T}access_control: Using cached result: {ZID} is unauthorized to Put (ingress) on k"
    with caplog.at_level(logging.WARNING, logger="portcas.audit"):
        for _ in range(1000):
            a.feed(line)
        a.feed(line.replace(" on k", " on other"))
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs == ["ACL denied zid e0462f24: Put on k", "ACL denied zid e0462f24: Put on other"]
    assert a.denials[("zid e0462f24", "Put", "k")].count == 1000


def test_unrelated_and_garbled_lines_are_ignored() -> None:
    a = AuditLog()
    for line in ("", "hello", "ThreadId(1) zenoh::x: y", "\x00\xff garbage ThreadId("):
        a.feed(line)
    assert a.snapshot()["denials"] == [] and a.snapshot()["refused"] == []

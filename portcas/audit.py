"""The router's audit trail: refused connections and ACL denials, with the remote identity.

zenoh 1.x decides these in Rust and reports them only through its ``tracing`` logs, which
zenoh-python writes to the process's stdout (``zenoh.try_init_log_from_env``); it exposes no
callback. So the router turns on exactly the log targets that carry the decisions
(``AUDIT_LOG_DIRECTIVES``), reads its own stdout through a pipe (``capture_stdout``) and feeds every
line to an ``AuditLog``, which

- learns which zenoh id is which identity (certificate CN or user name) from the ACL's own lines,
- keeps ingress denials (what a device *tried*: put, subscribe, token, queryable, reply, query) and
  refused connections (bad certificate, no certificate, plain TCP on the TLS port, wrong user or
  password), counted per identity, action and key,
- logs each on stderr, rate-limited (the first at once, then one summary per key per
  ``summary_s``), and
- serves the recent ones as JSON (``snapshot``) on ``KEY_AUDIT`` for ``portcas status --denials``.

Egress denials (the router declining to forward something to a device) are by design and not
attempts; they are counted only.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("portcas.audit")

# Outside any box; the instructor's ACL rule (portcas/**) may read it, a box's devices may not.
KEY_AUDIT = "portcas/_router/audit"

AUDIT_LOG_DIRECTIVES = ",".join(
    (
        # every ACL decision (trace) and the subjects each zenoh id matched
        "zenoh::net::routing::interceptor::access_control=trace",
        # refused TLS handshakes (bad or missing certificate, plain TCP) are warnings here
        "zenoh_link_tls=warn",
        # refused user/password handshakes are debug lines of the accept path; its trace lines
        # ("Establishment Accept InitSyn: <local> => <remote>") name the remote end (a few per
        # connection, none per message)
        "zenoh_transport::unicast::establishment::accept=trace",
    )
)

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_HEAD = re.compile(r"ThreadId\((\d+)\)\s+([\w:]+):\s+(.*)$")
_CACHING = re.compile(r"ACL \((ingress|egress)\): caching permissions for `([^`]*)`")
_DECISION = re.compile(
    r"^(?:Using cached result: )?([0-9a-f]+)(?: on (\S+))? is (un)?authorized to (.+?) "
    r"\((ingress|egress)\) on (\S+)$"
)
_SUBJECT = re.compile(r"(CertCommonName|Username)\(([^)]*)\)")
_NO_SUBJECT = re.compile(r"^([0-9a-f]+) did not match any configured ACL subject")
_TLS_REFUSED = re.compile(r"^(.*?)\.? Hint: increase the system open file limit\.?$")
# "Invalid password." / "Invalid user." (OpenSyn), "Expected extension." (InitSyn: no credentials)
_USRPWD_REFUSED = re.compile(r"UsrPwd extension - Recv \w+\. ([A-Z][\w ]+)\.")
_ACCEPTING = re.compile(r"Establishment Accept \w+: \S+ => (?:\w+/)?(\S+?)\.? Received")


@dataclass(kw_only=True)
class _Tally:
    """How often one denial or refusal happened, when, and what of it was logged."""

    count: int = 0
    first_ns: int = 0
    last_ns: int = 0
    logged_count: int = 0
    logged_t: float = 0.0

    def times(self) -> dict[str, int]:
        return {"count": self.count, "first_ns": self.first_ns, "last_ns": self.last_ns}


@dataclass
class Denial(_Tally):
    """An ingress ACL denial: ``identity`` tried ``action`` on ``key`` (``count`` times)."""

    identity: str
    zid: str
    action: str
    key: str


@dataclass
class Refusal(_Tally):
    """A refused connection: why, and from where when zenoh says."""

    reason: str
    remote: str


@dataclass
class AuditLog:
    """Parses zenoh's log lines into denials and refusals (see the module docstring)."""

    summary_s: float = 10.0
    max_entries: int = 200
    identities: dict[str, str] = field(default_factory=dict)
    denials: dict[tuple[str, str, str], Denial] = field(default_factory=dict)
    refusals: dict[tuple[str, str], Refusal] = field(default_factory=dict)
    egress_denied: int = 0
    lines: int = 0
    _caching: dict[str, tuple[str, str]] = field(default_factory=dict)
    _last_remote: dict[str, str] = field(default_factory=dict)
    _order: deque[tuple[str, ...]] = field(default_factory=deque)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def feed(self, raw: str, now_ns: int | None = None) -> None:
        """One log line (ANSI colours allowed)."""
        self.lines += 1
        # Fast path: most lines are "... is authorized ..." for allowed traffic.
        if "Using cached result" in raw and "unauthorized" not in raw:
            return
        m = _HEAD.search(_ANSI.sub("", raw).rstrip())
        if m is None:
            return
        thread, target, msg = m.groups()
        t_ns = time.time_ns() if now_ns is None else now_ns
        with self._lock:
            if target.endswith("access_control"):
                self._acl(thread, msg, t_ns)
            elif target.startswith("zenoh_link_tls"):
                tls = _TLS_REFUSED.match(msg)
                if tls:
                    self._refused(f"TLS: {tls.group(1)}", "unauthenticated TLS client", t_ns)
            elif target.endswith("establishment::accept"):
                acc = _ACCEPTING.search(msg)
                if acc:
                    self._last_remote[thread] = acc.group(1)
                    return
                up = _USRPWD_REFUSED.search(msg)
                if up:
                    reason = up.group(1).lower()
                    if reason == "expected extension":
                        reason = "no credentials"
                    remote = self._last_remote.get(thread, "unknown address")
                    self._refused(f"user/password: {reason}", remote, t_ns)

    # -- ACL lines
    def _acl(self, thread: str, msg: str, t_ns: int) -> None:
        c = _CACHING.search(msg)
        if c:
            # The lines that follow on this thread evaluate every message kind for this key to
            # fill zenoh's cache: they are not attempts.
            self._caching[thread] = (c.group(1), c.group(2))
            return
        ns = _NO_SUBJECT.match(msg)
        if ns:
            self.identities.setdefault(ns.group(1), "no ACL subject")
            return
        d = _DECISION.match(msg)
        if d is None:
            return
        zid, subjects, un, action, flow, key = d.groups()
        if subjects:
            names = [v for _, v in _SUBJECT.findall(subjects)]
            if names:
                self.identities[zid] = ",".join(names)
        if self._caching.get(thread) == (flow, key) and not msg.startswith("Using cached"):
            return
        self._caching.pop(thread, None)
        if not un:
            return
        if flow == "egress":
            self.egress_denied += 1
            return
        identity = self.identities.get(zid, f"zid {zid[:8]}")
        k = (identity, action, key)
        entry = self.denials.get(k)
        if entry is None:
            entry = self.denials[k] = Denial(identity, zid, action, key, first_ns=t_ns)
            self._remember(("d", *k))
        self._count(entry, t_ns, f"ACL denied {identity}: {action} on {key}")

    def _refused(self, reason: str, remote: str, t_ns: int) -> None:
        k = (reason, remote)
        entry = self.refusals.get(k)
        if entry is None:
            entry = self.refusals[k] = Refusal(reason, remote, first_ns=t_ns)
            self._remember(("r", *k))
        self._count(entry, t_ns, f"refused connection from {remote}: {reason}")

    def _remember(self, k: tuple[str, ...]) -> None:
        self._order.append(k)
        while len(self._order) > self.max_entries:
            old = self._order.popleft()
            if old[0] == "d":
                self.denials.pop((old[1], old[2], old[3]), None)
            else:
                self.refusals.pop((old[1], old[2]), None)

    def _count(self, entry: _Tally, t_ns: int, text: str) -> None:
        """Count one more; log the first at once, then at most one line per ``summary_s``."""
        entry.count += 1
        entry.last_ns = t_ns
        now = time.monotonic()
        if entry.logged_count == 0 or now - entry.logged_t >= self.summary_s:
            new = entry.count - entry.logged_count
            suffix = f" ({new} times since the last report)" if entry.logged_count else ""
            log.warning("%s%s", text, suffix)
            entry.logged_count = entry.count
            entry.logged_t = now

    def snapshot(self) -> dict[str, Any]:
        """Recent denials and refusals (newest last) as plain data."""
        with self._lock:
            return {
                "t_ns": time.time_ns(),
                "denials": [
                    {
                        "identity": d.identity,
                        "zid": d.zid,
                        "action": d.action,
                        "key": d.key,
                        **d.times(),
                    }
                    for d in sorted(self.denials.values(), key=lambda d: d.last_ns)
                ],
                "refused": [
                    {
                        "reason": r.reason,
                        "remote": r.remote,
                        **r.times(),
                    }
                    for r in sorted(self.refusals.values(), key=lambda r: r.last_ns)
                ],
                "identities": dict(self.identities),
                "egress_denied": self.egress_denied,
            }


def init_zenoh_audit_logs() -> None:
    """Turn on zenoh's audit log targets (plus whatever ``RUST_LOG`` asks for) on stdout."""
    import zenoh

    user = os.environ.get("RUST_LOG", "").strip()
    os.environ["RUST_LOG"] = ",".join(x for x in (user or "error", AUDIT_LOG_DIRECTIVES) if x)
    zenoh.try_init_log_from_env()  # type: ignore[no-untyped-call]


@contextlib.contextmanager
def capture_stdout(on_line: Callable[[str], None], echo: bool = False) -> Iterator[None]:
    """Send everything written to file descriptor 1 (zenoh's Rust logs) to ``on_line``.

    Python's own ``sys.stdout`` keeps writing to the original stdout. With ``echo`` the lines are
    also copied there (``RUST_LOG`` debugging).
    """
    sys.stdout.flush()
    original = os.dup(1)
    read_fd, write_fd = os.pipe()
    os.dup2(write_fd, 1)
    os.close(write_fd)
    sys.stdout = os.fdopen(os.dup(original), "w", buffering=1)
    out = os.fdopen(os.dup(original), "w", buffering=1) if echo else None

    def pump() -> None:
        with os.fdopen(read_fd, "r", errors="replace") as f:
            for line in f:
                try:
                    on_line(line)
                except Exception:  # a parser bug must not stop the router
                    log.exception("audit: cannot parse %r", line[:200])
                if out is not None:
                    out.write(line)

    reader = threading.Thread(target=pump, name="audit-log", daemon=True)
    reader.start()
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(original, 1)  # closes the pipe's write end: the reader sees EOF
        os.close(original)
        reader.join(2.0)

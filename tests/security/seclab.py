"""The loopback security lab lives in ``lab.security`` (shared with ``portcas bench security``)."""

from lab.security import (
    BOX,
    CAMS,
    PHONES,
    RATE_S,
    SETTLE_S,
    Inbox,
    Net,
    lab,
    markers,
    plain_tcp,
    pose,
    sessions,
    sim,
    tls_without_certificate,
    wait,
)

__all__ = [
    "BOX",
    "CAMS",
    "PHONES",
    "RATE_S",
    "SETTLE_S",
    "Inbox",
    "Net",
    "lab",
    "markers",
    "plain_tcp",
    "pose",
    "sessions",
    "sim",
    "tls_without_certificate",
    "wait",
]

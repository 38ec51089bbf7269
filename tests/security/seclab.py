"""The loopback security lab lives in ``lab.security`` (shared with ``portcas bench security``)."""

from lab.security import *  # noqa: F403

"""The one exception hierarchy of PortCAS.

- ``PortcasError``: base of everything we raise on purpose.
  - ``ConfigError``: a box file, zenoh config or command-line value is wrong. The message names
    the file, the field, the value and the fix.
  - ``WireFormatError``: a received message does not follow ``portcas.wire``. Nodes count and log
    it (rate-limited) and keep running.
  - ``CalibrationError``: calibration input cannot give a trustworthy result (too few views,
    degenerate point sets, a camera that sees nothing).
  - ``SourceError``: a camera source cannot be opened or stopped delivering frames.

``read_text`` reads a file the user named and says which file could not be read, and why.
"""

from __future__ import annotations

from pathlib import Path


class PortcasError(Exception):
    """Base of every error PortCAS raises on purpose."""


class ConfigError(PortcasError):
    """A configuration value is missing or wrong; the message says which and how to fix it."""


class WireFormatError(PortcasError):
    """A message on the wire is malformed, out of range or of the wrong type."""


class CalibrationError(PortcasError):
    """Calibration input is insufficient or degenerate."""


class SourceError(PortcasError):
    """A frame source cannot be opened or read."""


def read_text(
    path: str | Path, what: str, error: type[PortcasError] = ConfigError, hint: str = ""
) -> str:
    """The text of ``path`` (UTF-8, undecodable bytes replaced so the parser can say where).

    An unreadable file raises ``error``: ``PATH: cannot read WHAT (reason)``, then ``; HINT``.
    """
    try:
        return Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        fix = f"; {hint}" if hint else ""
        raise error(f"{path}: cannot read {what} ({exc.strerror}){fix}") from None

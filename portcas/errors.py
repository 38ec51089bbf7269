"""The one exception hierarchy of PortCAS.

- ``PortcasError``: base of everything we raise on purpose.
  - ``ConfigError``: a box file, zenoh config or command-line value is wrong. The message names
    the file, the field, the value and the fix.
  - ``WireFormatError``: a received message does not follow ``portcas.wire``. Nodes count and log
    it (rate-limited) and keep running.
  - ``CalibrationError``: calibration input cannot give a trustworthy result (too few views,
    degenerate point sets, a camera that sees nothing).
  - ``SourceError``: a camera source cannot be opened or stopped delivering frames.
"""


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

"""Valid ranges declared beside a config's fields and checked in one place.

A config declares a numeric field as ``rate: float = bounded(1.5, ge=1, le=100)`` and calls
``check_bounds(self, "admission config: ")`` in ``__post_init__``. Every bounded field must be a
finite real number (not a bool) within its bounds; otherwise ``ConfigError`` names the field, the
value and the range, e.g. ``capture.exposure_ms = -1.0; expected a finite number >= 0 and <= 1000``.
Checks that span fields (``min < max``) or choices stay in the config's own ``__post_init__``.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, TypeVar

from portcas.errors import ConfigError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

__all__ = ["Bounds", "bounded", "check_bounds"]

T = TypeVar("T")
_KEY = "portcas.bounds"


@dataclass(frozen=True)
class Bounds:
    """Open (``gt``, ``lt``) and closed (``ge``, ``le``) limits; ``None`` is no limit."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None

    def admits(self, value: object) -> bool:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return False
        v = float(value)
        return (
            math.isfinite(v)
            and (self.gt is None or v > self.gt)
            and (self.ge is None or v >= self.ge)
            and (self.lt is None or v < self.lt)
            and (self.le is None or v <= self.le)
        )

    def __str__(self) -> str:
        limits = (">", self.gt), (">=", self.ge), ("<", self.lt), ("<=", self.le)
        said = " and ".join(f"{op} {limit:g}" for op, limit in limits if limit is not None)
        return f"a finite number {said}".rstrip()


def bounded(
    default: T,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> T:
    """A dataclass field with ``default`` whose value ``check_bounds`` holds to these limits."""
    return field(default=default, metadata={_KEY: Bounds(gt, ge, lt, le)})


def check_bounds(config: DataclassInstance, where: str) -> None:
    """Raise ``ConfigError`` for the first bounded field of ``config`` outside its bounds.

    ``where`` prefixes the field name in the message (``"capture."``, ``"fusion config: "``).
    """
    for f in fields(config):
        limits = f.metadata.get(_KEY)
        value = getattr(config, f.name)
        if limits is not None and not limits.admits(value):
            raise ConfigError(f"{where}{f.name} = {value!r}; expected {limits}")

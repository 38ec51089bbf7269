"""Virtual-box truth node: publishes each instrument's ground-truth tip as ``Truth``.

It evaluates the same periodic trajectory as the virtual camera sources (``--trajectory``,
``--epoch-ns``), on a frame clock of ``rate_hz`` (``t_ns = floor(now / period) * period``, the
instants the synchronised virtual cameras capture when the rates match), and puts one ``Truth``
per instrument on ``truth/<inst>``. ``visible`` is true when at least two cameras image the tip.
The node has no subscriptions.

Truth at any instant: the phones are free-running and every estimate carries its own time, so
the node also answers a query on ``truth/<inst>`` (or ``truth/*``) with the selector parameter
``t_ns=N`` (ns, the shared clock) with the ``Truth`` of each instrument at exactly that time,
e.g. ``session.get("portcas/box1/truth/left?t_ns=1765000000123456789")``.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from libs.virtualscene.trajectory import Trajectory, parse_trajectory
from portcas import wire
from portcas.box import Box, load_box
from portcas.errors import ConfigError
from portcas.session import Node, ZenohSettings

log = logging.getLogger("portcas.virtualbox")

__all__ = ["TruthSettings", "VirtualBoxNode", "truth_messages"]


@dataclass(frozen=True)
class TruthSettings:
    box_path: Path | None = None
    box_id: str | None = None
    trajectory: str = "grid"
    epoch_ns: int = 0
    rate_hz: float = 30.0
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)

    def __post_init__(self) -> None:
        if not 0.1 <= self.rate_hz <= 1000.0:
            raise ConfigError(f"--rate-hz = {self.rate_hz}; expected 0.1-1000")


def truth_messages(
    box: Box, box_id: str, trajectory: Trajectory, t_ns: int, epoch_ns: int
) -> list[wire.Truth]:
    """``Truth`` of every instrument at capture time ``t_ns`` (pure; no zenoh)."""
    tips = trajectory.tips_at((t_ns - epoch_ns) / 1e9)
    out = []
    for name, tip in tips.items():
        p = np.asarray(tip, dtype=np.float64).reshape(1, 3)
        seen = sum(bool(cam.in_image(cam.project_box(p))[0]) for cam in box.cameras)
        out.append(wire.Truth(box=box_id, inst=name, t_ns=int(t_ns), p_mm=p[0], visible=seen >= 2))
    return out


def query_t_ns(parameters: str) -> int | None:
    """``t_ns`` from a selector's parameters (``t_ns=N``, pairs split by ``;`` or ``&``)."""
    for pair in str(parameters).replace("&", ";").split(";"):
        key, sep, value = pair.partition("=")
        if sep and key.strip() == "t_ns":
            try:
                return int(value.strip())
            except ValueError:
                return None
    return None


class VirtualBoxNode:
    """Publishes ground truth until ``stop`` is set (or for ``max_ticks`` ticks)."""

    def __init__(self, settings: TruthSettings, box: Box | None = None) -> None:
        self.settings = settings
        self.box = box if box is not None else load_box(settings.box_path)
        self.box_id = settings.box_id or self.box.id
        self.trajectory = parse_trajectory(settings.trajectory, self.box)
        self.ticks = 0

    def run(
        self, stop: threading.Event | None = None, max_ticks: int | None = None
    ) -> dict[str, Any]:
        s = self.settings
        done = threading.Event()
        with Node("virtualbox", self.box_id, s.zenoh) as node:
            pubs = {
                i.name: node.publisher(wire.key_truth(self.box_id, i.name))
                for i in self.box.instruments
            }
            node.details["trajectory"] = s.trajectory
            node.details["epoch_ns"] = str(s.epoch_ns)

            def answer(query: Any) -> None:
                # Truth at the asked instant (a trivial computation: fine on zenoh's thread).
                t_ns = query_t_ns(str(query.parameters))
                if t_ns is None:
                    node.reject("truth query without t_ns=N (integer ns); e.g. truth/left?t_ns=123")
                    return
                want = str(query.key_expr).rsplit("/", 1)[-1]
                for msg in truth_messages(self.box, self.box_id, self.trajectory, t_ns, s.epoch_ns):
                    if want in ("*", "**", msg.inst):
                        query.reply(wire.key_truth(self.box_id, msg.inst), wire.encode(msg))

            node.queryable(wire.key_truth(self.box_id, "*"), answer)

            def tick(t_ns: int) -> None:
                for msg in truth_messages(self.box, self.box_id, self.trajectory, t_ns, s.epoch_ns):
                    node.put(pubs[msg.inst], msg)
                self.ticks += 1
                if max_ticks is not None and self.ticks >= max_ticks:
                    done.set()

            # Aligned: truth falls on the frame instants the virtual cameras render.
            node.serve(
                tick=tick,
                period_s=1.0 / s.rate_hz,
                stop=lambda: done.is_set() or (stop is not None and stop.is_set()),
                aligned=True,
            )
        return {"ticks": self.ticks}

"""A measuring probe: records what a box's services publish, as JSON lines, for tests and benchmarks.

``python -m lab.probe --box-id box1 --out FILE [zenoh flags]`` subscribes to pose, raw, truth
and markers of the box and to its liveliness tokens, and appends one JSON object per sample::

    {"rx_ns": ..., "kind": "pose", "inst": "left", "t_ns": ..., "seq": ..., "p_mm": [...], "status": ...}
    {"rx_ns": ..., "kind": "raw", "inst": "left", "t_ns": ..., "seq": ..., "p_mm": [...], "cameras": [...]}
    {"rx_ns": ..., "kind": "truth", "inst": "left", "t_ns": ..., "p_mm": [...], "visible": true}
    {"rx_ns": ..., "kind": "markers", "cam": "cam0", "t_ns": ..., "seq": ..., "t_pub_ns": ..., "insts": [...]}
    {"rx_ns": ..., "kind": "alive", "service": "filter", "node_id": "...", "up": true}

It is itself a node (liveliness token ``probe``, stats queryable), so it also proves that the
network carries queries and tokens both ways. It runs until SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

from portcas import wire
from portcas.errors import WireFormatError
from portcas.session import Node, add_zenoh_arguments, settings_from_args, setup_logging

# what the probe keeps of each message, in its wire form
_KEPT: dict[type[wire.Message], tuple[str, ...]] = {
    wire.Pose: ("inst", "t_ns", "seq", "p_mm", "status"),
    wire.Raw: ("inst", "t_ns", "seq", "p_mm", "cameras"),
    wire.Truth: ("inst", "t_ns", "p_mm", "visible"),
    wire.Markers: ("cam", "t_ns", "seq", "t_pub_ns"),
}


def _record(msg: wire.Message) -> dict[str, Any]:
    kept = _KEPT.get(type(msg))
    if kept is None:
        raise WireFormatError(f"probe cannot record {type(msg).__name__}")
    m = msg.to_map()
    out = {"kind": msg.KIND, **{k: m[k] for k in kept}}
    if isinstance(msg, wire.Markers):
        out["insts"] = [d.inst for d in msg.detections]
    return out


class Probe:
    def __init__(self, node: Node, out: Path) -> None:
        self.node = node
        self.out = out
        self._lines: list[str] = []
        self._lock = threading.Lock()

    def handler(self, cls: type[wire.Message]) -> Any:
        def on_sample(sample: Any) -> None:
            rx_ns = time.time_ns()
            msg = self.node.decode(sample, cls)
            if msg is None:
                return
            rec = {"rx_ns": rx_ns, **_record(msg)}
            with self._lock:
                self._lines.append(json.dumps(rec))

        return on_sample

    def on_alive(self, sample: Any) -> None:
        import zenoh

        with contextlib.suppress(WireFormatError):
            k = wire.parse_key(str(sample.key_expr))
            rec = {
                "rx_ns": time.time_ns(),
                "kind": "alive",
                "service": k.get("service", ""),
                "node_id": k.get("node_id", ""),
                "up": sample.kind == zenoh.SampleKind.PUT,
            }
            with self._lock:
                self._lines.append(json.dumps(rec))

    def flush(self, f: Any) -> None:
        with self._lock:
            lines, self._lines = self._lines, []
        if lines:
            f.write("\n".join(lines) + "\n")
            f.flush()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lab.probe", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True, help="JSON-lines file to append to")
    p.add_argument("--name", default="probe", help="node id of the probe's liveliness token")
    add_zenoh_arguments(p)
    args = p.parse_args(argv)
    setup_logging(0)
    box_id = args.box_id or "box1"
    with Node("probe", box_id, settings_from_args(args), node_id=args.name) as node:
        probe = Probe(node, args.out)
        node.subscriber(wire.key_pose(box_id), probe.handler(wire.Pose))
        node.subscriber(wire.key_raw(box_id), probe.handler(wire.Raw))
        node.subscriber(wire.key_truth(box_id), probe.handler(wire.Truth))
        node.subscriber(wire.key_markers(box_id), probe.handler(wire.Markers))
        liveliness = node.session.liveliness().declare_subscriber(
            wire.key_alive(box_id), probe.on_alive, history=True
        )
        try:
            with args.out.open("a") as f:
                f.write(json.dumps({"rx_ns": time.time_ns(), "kind": "probe", "up": True}) + "\n")
                f.flush()
                while True:
                    time.sleep(0.05)
                    probe.flush(f)
        finally:
            liveliness.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())

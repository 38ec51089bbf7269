"""Re-simulate and re-score a recording, deterministically (no zenoh, no wall clock).

A fresh simulator (same scenario and seed as the session) takes the recorded poses and inputs in
file order; it advances one frame wherever the recording has a ``sim/state`` (the frames the live
simulator published), or every 1/30 s of log time if the recording has none. Each new state is
compared with the recorded one (score, phase, criteria, errors), so an instructor can check that a
session's score follows from its recorded motion, and re-score it after a task-model change.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from portcas import wire
from portcas.box import Box, loads_box
from portcas.errors import ConfigError, WireFormatError
from services.recorder.core import read_recording

log = logging.getLogger("portcas.recorder")

FRAME_NS = 33_333_333


def _same(a: wire.SimState, b: wire.SimState) -> bool:
    return (a.score, a.phase, a.criteria, a.n_errors, a.n_critical) == (
        b.score,
        b.phase,
        b.criteria,
        b.n_errors,
        b.n_critical,
    )


def rescore(
    path: Path, scenario: str = "normal", seed: int = 0, box: Box | None = None
) -> dict[str, Any]:
    """Re-simulate ``path``; the box is ``box``, else the recorded ``config/box``, else the default.

    Returns frames, the recorded and the re-simulated final score, mismatching frames (0 means the
    recording re-scores exactly) and the re-simulated events.
    """
    from portcas.box import load_box
    from services.simulator.node import SimulatorNode
    from services.simulator.sim import SimConfig, Simulator

    messages, info = read_recording(path)
    if not messages:
        raise ConfigError(f"{path}: no messages to re-simulate")
    box_id = info.metadata.get("box") or wire.parse_key(messages[0].key)["box"]
    if box is None:
        cfg = next((m for m in messages if m.key == wire.key_config_box(box_id)), None)
        try:
            box = (
                loads_box(wire.decode(cfg.payload, wire.BoxConfig).toml, f"{path}: config/box")
                if cfg
                else None
            )
        except WireFormatError as exc:
            log.warning("%s: recorded config/box unreadable (%s); using the default box", path, exc)
        box = box or load_box(None)
    sim = Simulator(box, SimConfig(scenario=scenario, seed=seed))
    try:
        node = SimulatorNode(sim, box_id)
        has_states = any(m.key == wire.key_sim_state(box_id) for m in messages)
        recorded: list[wire.SimState] = []
        replayed: list[wire.SimState] = []
        events: list[dict[str, Any]] = []
        next_frame_ns = messages[0].log_time_ns + FRAME_NS

        def frame() -> None:
            state, evs = node.tick()
            replayed.append(state)
            events.extend(
                {"t_s": e.sim_time_s, "kind": e.kind, "name": e.name, "severity": e.severity}
                for e in evs
            )

        for m in messages:
            if not has_states:
                while m.log_time_ns >= next_frame_ns:
                    frame()
                    next_frame_ns += FRAME_NS
            kind = wire.parse_key(m.key)["kind"] if m.key.startswith("portcas/") else ""
            if kind in ("pose", "input"):
                node.on_payload(m.key, m.payload)
            elif kind == "sim/state" and has_states:
                try:
                    recorded.append(wire.decode(m.payload, wire.SimState))
                except WireFormatError:
                    continue
                frame()
        mismatched = sum(not _same(a, b) for a, b in zip(recorded, replayed, strict=False))
        final = replayed[-1] if replayed else None
        return {
            "file": str(path),
            "box": box_id,
            "scenario": scenario,
            "seed": seed,
            "frames": len(replayed),
            "recorded_frames": len(recorded),
            "mismatched_frames": mismatched,
            "final_score": final.score if final else None,
            "recorded_final_score": recorded[-1].score if recorded else None,
            "n_errors": final.n_errors if final else 0,
            "n_critical": final.n_critical if final else 0,
            "criteria": dict(final.criteria) if final else {},
            "events": events,
            "rejected": node.counters["rejected"],
        }
    finally:
        sim.close()

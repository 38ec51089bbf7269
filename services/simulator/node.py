"""The simulator's zenoh node: poses and inputs in, ``sim/state`` (every frame, 40 Hz) and
``sim/event`` (every step, criterion and error) out.

``SimulatorNode.on_payload(key, payload)`` takes every subscribed message (pose or input) as bytes:
it validates key and payload with ``portcas.wire``, checks box and instrument, and queues it; a bad
message is counted and logged (rate-limited) and never stops the simulation. ``tick()`` applies
what was queued, advances one frame and returns the messages to publish, so tests drive the node
without zenoh. ``run(node)`` is the real-time loop on a ``portcas.session.Node``.

A message takes effect at its own time: at the first frame scheduled at or after its stamp (or
its arrival, if that is earlier: a clock ahead of ours cannot hold it back). When frames run late
and then back to back to catch up, poses and inputs are replayed at the frames they belong to, so
a pedal held for 0.5 s is 0.5 s of energy in the simulation however the host stalled.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from portcas import wire
from portcas.errors import ConfigError, WireFormatError
from services.simulator.scripts import ScriptPlayer
from services.simulator.sim import Simulator
from services.simulator.task_model import Event

log = logging.getLogger("portcas.simulator")

# Tips farther than this from the box origin are not on the trainer.
MAX_TIP_MM = 1000.0
MAX_QUEUED_POSES = 256  # per instrument: 2 s of poses at 3 cameras x 30 fps, waiting for a frame
MAX_QUEUED_INPUTS = 1024  # tool, jaw and energy messages waiting for their frame


class SimulatorNode:
    """Decodes inputs into the simulator and encodes its state and events."""

    def __init__(
        self, sim: Simulator, box_id: str, reject: Callable[[str, str], None] | None = None
    ) -> None:
        self.sim = sim
        self.box_id = box_id
        self.counters = {
            "received": 0,
            "rejected": 0,
            "poses": 0,
            "inputs": 0,
            "state": 0,
            "events": 0,
            "late_frames": 0,
        }
        self.last_error = ""
        self._reject_cb = reject
        self._lock = threading.Lock()
        # Per instrument: (due_ns, p_mm, t_ns) of the poses not yet applied, oldest first.
        self._poses: dict[str, deque[tuple[int, np.ndarray, int]]] = {}
        self.pose_t_ns: dict[str, int] = {}  # capture time of the latest applied pose
        self._loop_start_s: float | None = None
        # How late into a cycle a simulator may still join it: while no input that acts has
        # come due, joining loses nothing (set from the script; tracking can start seconds late).
        self.join_window_s = 0.3
        self._inputs: deque[tuple[int, wire.Input]] = deque(
            maxlen=MAX_QUEUED_INPUTS
        )  # (due_ns, input)
        self._seq_state = 0
        self._seq_event = 0
        self.player: ScriptPlayer | None = None
        # Script clock (s); default: simulated time. Tracked demos use wall time since an epoch.
        self.script_clock: Callable[[], float] | None = None
        self.screenshots: dict[str, np.ndarray] = {}
        self.take_screenshots = False

    # ---------------------------------------------------------------- input side
    def _reject(self, reason: str, key: str) -> None:
        with self._lock:
            self.counters["rejected"] += 1
            self.last_error = f"{key}: {reason}"[: wire.MAX_STR]
        if self._reject_cb is not None:
            self._reject_cb(reason, key)
        else:
            log.debug("rejected %s: %s", key, reason)

    def on_payload(self, key: str, payload: bytes) -> None:
        """One subscribed sample (pose or input); never raises on bad input."""
        with self._lock:
            self.counters["received"] += 1
        try:
            parts = wire.parse_key(key)
            if parts["box"] != self.box_id:
                raise WireFormatError(
                    f"box {parts['box']!r} is not this simulator's box {self.box_id!r}"
                )
            inst = parts.get("inst", "")
            if inst not in self.sim.hands:
                raise WireFormatError(
                    f"unknown instrument {inst!r}; the box has {sorted(self.sim.hands)}"
                )
            if parts["kind"] == "pose":
                pose = wire.decode_on_key(key, payload, wire.Pose, self.box_id)
                if float(np.max(np.abs(pose.p_mm))) > MAX_TIP_MM:
                    raise WireFormatError(
                        f"Pose.p_mm = {list(pose.p_mm)} is outside the trainer (±{MAX_TIP_MM} mm)"
                    )
                if pose.status == "lost":
                    return
                due_ns = min(pose.t_ns, time.time_ns())
                with self._lock:
                    queue = self._poses.setdefault(inst, deque(maxlen=MAX_QUEUED_POSES))
                    queue.append((due_ns, pose.p_mm.copy(), pose.t_ns))
                    self.counters["poses"] += 1
            elif parts["kind"] == "input":
                msg = wire.decode_on_key(key, payload, wire.Input, self.box_id)
                with self._lock:
                    self._inputs.append((min(msg.t_ns, time.time_ns()), msg))
                    self.counters["inputs"] += 1
            else:
                raise WireFormatError(f"the simulator does not take {parts['kind']} messages")
        except WireFormatError as exc:
            self._reject(str(exc), key)

    def reset(self) -> Simulator:
        """Start the procedure again on a fresh scene (same box, scenario and seed)."""
        old = self.sim
        old.close()
        self.sim = Simulator(old.box, old.config, old.anatomy)
        self.screenshots.clear()
        self.counters["resets"] = self.counters.get("resets", 0) + 1
        if self.player is not None:
            self.player = ScriptPlayer(self.player.script, self.player.poses)
        log.info("scene reset (%s, seed %d)", old.anatomy.scenario, old.anatomy.seed)
        return self.sim

    def pose_clock(self, epoch_ns: int, loop_s: float | None = None) -> float:
        """Script time (s) of the oldest of the latest tracked poses: inputs then fire when the
        tracked tools are where the script put them, whatever the pipeline's latency.

        With ``loop_s`` (the trajectory loops, as the virtual box plays it) a simulator that joins
        mid-cycle waits for the next cycle to begin: the clock is negative until then.
        """
        with self._lock:
            if len(self.pose_t_ns) < len(self.sim.hands):
                return -1.0
            raw = (min(self.pose_t_ns.values()) - epoch_ns) / 1e9
        if loop_s is None:
            return raw
        if self._loop_start_s is None:
            cycle = int(raw // loop_s)
            self._loop_start_s = (
                cycle * loop_s
                if raw - cycle * loop_s < self.join_window_s
                else (cycle + 1) * loop_s
            )
        return raw - self._loop_start_s

    # ---------------------------------------------------------------- one frame
    def _state(self) -> wire.SimState:
        sim = self.sim
        tools = {
            name: wire.ToolState(
                h.inp.tool, h.tip_mm.copy(), h.inp.jaw_closed, h.inp.energy, bool(h.grasped.size)
            )
            for name, h in sim.hands.items()
        }
        self._seq_state += 1
        assessing = sim.config.mode == "assessment"
        shown = not assessing or sim.task.complete
        # Assessment: nothing live that gives the CVS away (no criteria, no dissection progress).
        criteria = {} if assessing else dict(sim.task.criteria)
        metrics = {
            k: float(v)
            for k, v in sim.live_metrics().items()
            if not assessing or k.endswith("_path_mm")
        }
        return wire.SimState(
            self.box_id,
            time.time_ns(),
            self._seq_state,
            float(sim.t_s),
            sim.task.phase,
            criteria,
            # Assessment: the score and the error counts come at the end (the report).
            float(sim.task.score) if shown else 100.0,
            len(sim.task.errors) if shown else 0,
            sim.task.n_critical if shown else 0,
            tools,
            metrics,
        )

    def _event(self, e: Event) -> wire.SimEvent:
        self._seq_event += 1
        return wire.SimEvent(
            self.box_id,
            time.time_ns(),
            self._seq_event,
            float(e.t_s),
            e.kind,
            e.name[:64],
            e.severity,
            e.message[: wire.MAX_STR],
            e.inst,
        )

    def _due(self, t_ns: int | None) -> tuple[dict[str, np.ndarray], list[wire.Input]]:
        """Take the queued poses (the latest per instrument) and inputs (in arrival order) due
        by a frame scheduled at ``t_ns`` (None: everything queued)."""
        limit = t_ns if t_ns is not None else np.iinfo(np.int64).max
        poses: dict[str, np.ndarray] = {}
        with self._lock:
            for inst, queue in self._poses.items():
                while queue and queue[0][0] <= limit:
                    _, p, stamp_ns = queue.popleft()
                    poses[inst] = p
                    self.pose_t_ns[inst] = max(self.pose_t_ns.get(inst, 0), stamp_ns)
            inputs = [msg for due, msg in self._inputs if due <= limit]
            if inputs:
                self._inputs = deque(
                    ((due, msg) for due, msg in self._inputs if due > limit),
                    maxlen=MAX_QUEUED_INPUTS,
                )
        return poses, inputs

    def tick(self, t_ns: int | None = None) -> tuple[wire.SimState, list[wire.SimEvent]]:
        """Apply the poses and inputs due by this frame's scheduled wall time ``t_ns`` (None:
        all that are queued), advance one frame; the state and events to publish."""
        sim = self.sim
        frame_s = sim.config.steps_per_frame * sim.config.dt_s
        poses, inputs = self._due(t_ns)
        if self.player is not None:
            t_script = self.script_clock() if self.script_clock is not None else sim.t_s + frame_s
            self.player.apply(sim, t_script)
        if self.player is not None and self.player.poses:
            # The script drives the tools; tracked poses are counted but do not move them.
            self.counters["poses_ignored"] = self.counters.get("poses_ignored", 0) + len(poses)
        else:
            for inst, p in poses.items():
                sim.set_pose(inst, p)
        for msg in inputs:
            if msg.command == "reset":
                sim = self.reset()
                continue
            try:
                sim.set_input(msg.inst, msg.tool, msg.jaw_closed, msg.energy)
                if msg.command:
                    sim.command(msg.inst, msg.command, msg.camera_delta)
            except ConfigError as exc:
                self._reject(str(exc), wire.key_input(self.box_id, msg.inst))
        events = sim.frame()
        if self.take_screenshots:
            if sim.n_frames == 1:
                self.screenshots["start"] = sim.render()
            screenshot_events(sim, events, self.screenshots)
        if sim.config.mode == "assessment" and not sim.task.complete:
            # Nothing live that gives the answer away: criteria, hints, the time-out's verdict.
            events = [
                e
                for e in events
                if e.kind not in ("criterion", "error") and e.name not in ("hint", "cvs_confirmed")
            ]
        out = [self._event(e) for e in events]
        self.counters["events"] += len(out)
        self.counters["state"] += 1
        return self._state(), out

    # ---------------------------------------------------------------- zenoh loop
    def run(
        self,
        node: Any,
        duration_s: float | None = None,
        stop: Callable[[], bool] | None = None,
        gui_keys: Callable[[Simulator], None] | None = None,
    ) -> None:
        """Real-time loop: one frame per frame period of wall time, publishing as it goes; poses
        and inputs are taken between frames. Frames run back to back after a stall (simulated
        time never skips); more than 3 frames behind counts a late frame."""
        inbox = node.inbox(wire.key_pose(self.box_id))
        node.subscriber(wire.key_input(self.box_id), inbox)
        pub_state = node.publisher(wire.key_sim_state(self.box_id))
        pub_event = node.publisher(wire.key_sim_event(self.box_id))
        frame_s = self.sim.config.steps_per_frame * self.sim.config.dt_s
        t0 = time.monotonic()
        n = 0

        def done() -> bool:
            return (duration_s is not None and time.monotonic() - t0 >= duration_s) or (
                stop is not None and stop()
            )

        def frame(t_ns: int) -> None:
            nonlocal n
            if time.time_ns() - t_ns > 3 * frame_s * 1e9:
                self.counters["late_frames"] += 1
            if gui_keys is not None:
                gui_keys(self.sim)
            state, events = self.tick(t_ns)
            for ev in events:
                node.put(pub_event, ev)
            node.put(pub_state, state)
            n += 1
            if n % 30 == 0:
                node.details["phase"] = state.phase
                node.details["score"] = f"{state.score:.0f}"
                node.details["sim_time_s"] = f"{state.sim_time_s:.1f}"
                node.details["rtf_ok"] = str(self.counters["late_frames"] == 0)

        node.serve(inbox, self.on_payload, frame, frame_s, done, catch_up=True)


def screenshot_events(sim: Simulator, events: list[Event], shots: dict[str, np.ndarray]) -> None:
    """Laparoscope screenshots for the report at the moments that matter."""
    for e in events:
        if e.kind == "step" and e.name in ("cvs_confirmed", "cystic_structures_divided"):
            shots.setdefault(e.name, sim.render())
        if e.kind == "error" and e.severity in ("critical", "major"):
            shots.setdefault(f"error_{e.name}", sim.render())

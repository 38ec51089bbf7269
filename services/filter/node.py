"""The filter's zenoh node: ``Raw`` tip positions in, ``Pose`` (smoothed tip, velocity, shaft) out.

Subscribes ``wire.key_raw(box)`` (every instrument) through a FIFO channel drained by one worker
loop, steps that instrument's ``core.TipFilter`` and publishes ``wire.Pose`` on
``wire.key_pose(box, inst)`` for every measurement, accepted or gated out (the pose then is the
prediction). ``t_obs_pub_ns`` of the ``Raw`` is passed through. A timer (``tick_period_s``, one
frame) publishes ``predicting`` poses for instruments whose measurements stopped, and ``lost``
poses on the transition and then once a second. Timer poses carry ``t_obs_pub_ns = 0``; their
``t_ns`` is the last capture time plus the local time elapsed since it was received.

The shaft direction is the unit vector from the instrument's port (box file) to the filtered tip.

Counters: ``init``, ``update``, ``reinit``, ``rejected_by_gate`` (outliers), ``stale``.
Rejected (counted in ``rejected``, logged at most once a second, never fatal): payloads that are
not a valid ``Raw`` (malformed msgpack, NaN, wrong types), keys that are not ``raw`` keys, a box
or instrument that differs between key and message, an instrument not in the box.

``FilterNode.on_payload(key, payload)`` is the whole data path, usable without zenoh: give it a
``session.Node`` (which counts even when not entered) and a ``publish(inst, pose)`` callable.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from portcas import wire
from portcas.box import Box, load_box
from portcas.errors import ConfigError, WireFormatError
from portcas.session import Node, ZenohSettings, fetch_box, install_sigterm, session_scope
from services.filter.core import FilterBank, FilterConfig, FilterOutput

log = logging.getLogger("portcas.filter")

SERVICE = "filter"
FIFO_DEPTH = 256
LOST_REPEAT_S = 1.0


@dataclass(frozen=True)
class FilterNodeConfig:
    """Validated settings of one filter node (built once from the command line).

    ``box``: a box file path, ``"default"`` for the built-in default box, or ``None`` to fetch the
    box from the triangulator's ``config/box`` queryable for ``fetch_timeout_s`` and fall back to
    the built-in default box with a warning.
    """

    box: str | None = None
    box_id: str | None = None
    filter: FilterConfig = field(default_factory=FilterConfig)
    tick_period_s: float = 1.0 / 30.0
    fetch_timeout_s: float = 3.0
    # True: fuse every camera's markers at their own times (fusion_node); False: filter Raw.
    fusion: bool = True

    def __post_init__(self) -> None:
        if not (0.001 <= self.tick_period_s <= 1.0):
            raise ConfigError(
                f"--tick-ms {self.tick_period_s * 1e3:g}; expected 1-1000 ms (e.g. 33)"
            )
        if not (0 <= self.fetch_timeout_s <= 60):
            raise ConfigError(f"--fetch-timeout-s {self.fetch_timeout_s}; expected 0-60 s")
        wire.check_box_id_option(self.box_id)


@dataclass
class Track:
    """Per-instrument publishing bookkeeping of a filter or fusion node (the estimator's state
    lives in the filter bank or the fusion)."""

    seq: int = 0
    last_t_ns: int = 0
    last_pose_t_ns: int = 0  # newest pose time published (predictions included)
    last_rx_ns: int = 0
    last_pub_ns: int = 0
    status: str = "waiting"


class FilterNode:
    """Decode -> filter -> publish. See the module docstring."""

    def __init__(
        self,
        box: Box,
        config: FilterNodeConfig,
        node: Node,
        publish: Callable[[str, wire.Pose], None],
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.box_id = config.box_id or box.id
        self.box = box
        self.config = config
        self.node = node
        self.publish = publish
        self.clock_ns = clock_ns
        ports = {inst.name: np.asarray(inst.port_mm, dtype=np.float64) for inst in box.instruments}
        self.bank = FilterBank(config.filter, ports)
        self.tracks = {name: Track() for name in ports}
        for name in ports:
            self.node.details[name] = "waiting"
        self.node.details["model"] = config.filter.model

    # -- input
    def on_payload(self, key: str, payload: bytes) -> None:
        """Handle one ``raw`` sample; never raises on bad input (counts and logs it)."""
        now_ns = self.clock_ns()
        self.node.count("received")
        try:
            msg = self._validate(key, payload)
            out = self.bank.step(msg.inst, msg.t_ns, msg.p_mm, msg.cov_mm2)
        except (WireFormatError, ConfigError) as exc:
            self.node.reject(exc, key)
            return
        # "rejected" is the node's counter of bad messages; gate rejections are counted apart.
        self.node.count("rejected_by_gate" if out.event == "rejected" else out.event)
        track = self.tracks[msg.inst]
        if out.event == "stale":
            return
        track.last_t_ns = msg.t_ns
        track.last_rx_ns = now_ns
        self._emit(msg.inst, out, msg.t_obs_pub_ns, now_ns)

    def _validate(self, key: str, payload: bytes) -> wire.Raw:
        msg = wire.decode_on_key(key, payload, wire.Raw, self.box_id)
        if msg.inst not in self.bank:
            raise WireFormatError(
                f"unknown instrument {msg.inst!r}; the box has {', '.join(self.bank)}"
            )
        return msg

    # -- time
    def tick(self) -> None:
        """Publish predicting / lost poses for instruments whose measurements stopped."""
        now_ns = self.clock_ns()
        timeout_ns = self.config.filter.predict_timeout_s * 1e9
        for inst, track in self.tracks.items():
            f = self.bank.filters[inst]
            if not f.initialised or now_ns - track.last_rx_ns <= timeout_ns:
                continue
            t_est_ns = track.last_t_ns + (now_ns - track.last_rx_ns)
            was = f.status
            out = f.step(t_est_ns, None)
            if (
                out.status == "lost"
                and was == "lost"
                and now_ns - track.last_pub_ns < LOST_REPEAT_S * 1e9
            ):
                continue
            self._emit(inst, out, 0, now_ns)

    # -- output
    def _emit(self, inst: str, out: FilterOutput, t_obs_pub_ns: int, now_ns: int) -> None:
        track = self.tracks[inst]
        if out.status != track.status:
            log.info("%s: %s -> %s (%s)", inst, track.status, out.status, out.event)
            track.status = out.status
            self.node.details[inst] = out.status
        if not np.all(np.isfinite(out.p_mm)):
            return
        pose = wire.Pose(
            box=self.box_id,
            inst=inst,
            t_ns=max(int(out.t_ns), 0),
            seq=track.seq,
            p_mm=out.p_mm,
            v_mm_s=out.v_mm_s,
            cov_mm2=out.cov_mm2,
            shaft_dir=self.bank.shaft_dir(inst, out.p_mm),
            status=out.status,
            t_obs_pub_ns=int(t_obs_pub_ns),
        )
        track.seq += 1
        track.last_pub_ns = now_ns
        self.publish(inst, pose)


def resolve_box(config: FilterNodeConfig, settings: ZenohSettings) -> Box:
    """The box the node filters for: the file, the default box, or the triangulator's."""
    if config.box is not None:
        return load_box(None if config.box == "default" else Path(config.box))
    default = load_box(None)
    box_id = config.box_id or default.id
    try:
        with session_scope(settings) as session:
            box: Box = fetch_box(session, box_id, timeout_s=config.fetch_timeout_s)
        log.info("box %s fetched from %s", box_id, wire.key_config_box(box_id))
        return box
    except ConfigError as exc:
        log.warning("%s; using the built-in default box", exc)
        return default


def run(
    config: FilterNodeConfig, settings: ZenohSettings, stop: threading.Event | None = None
) -> int:
    """Run the node until SIGTERM / Ctrl-C (or until ``stop`` is set, for in-process use)."""
    install_sigterm()
    box = resolve_box(config, settings)
    box_id = config.box_id or box.id
    if box.id != box_id:
        box = dataclasses.replace(box, id=box_id)
    with Node(SERVICE, box_id, settings) as node:
        pubs = {i: node.publisher(wire.key_pose(box_id, i)) for i in box.instrument_names}

        def publish(inst: str, pose: wire.Pose) -> None:
            node.put(pubs[inst], pose)

        if config.fusion:
            return _run_fusion(box, box_id, config, node, publish, stop)
        flt = FilterNode(box, config, node, publish)
        inbox = node.inbox(wire.key_raw(box_id), FIFO_DEPTH)
        log.info(
            "filtering %s of box %s (model %s)",
            ", ".join(box.instrument_names),
            box_id,
            config.filter.model,
        )
        # Wakes on each sample at once; otherwise at the next dropout tick.
        node.serve(inbox, flt.on_payload, lambda _t_ns: flt.tick(), config.tick_period_s, stop)
    return 0


def _run_fusion(
    box: Box,
    box_id: str,
    config: FilterNodeConfig,
    node: Node,
    publish: Callable[[str, wire.Pose], None],
    stop: threading.Event | None,
) -> int:
    from portcas.clocksync import ClockSync
    from services.filter.fusion_node import FusionNode

    clock = ClockSync(node.session, box_id).start()
    try:
        fus = FusionNode(
            box,
            box_id,
            node,
            publish,
            shared_now_ns=lambda: clock.to_shared(time.time_ns()),
            tick_period_s=config.tick_period_s,
        )
        inbox = node.fair_inbox(
            {c.id: wire.key_markers(box_id, c.id) for c in box.cameras}, admit=fus.take_token
        )
        log.info(
            "fusing %s of box %s from cameras %s at their own capture times",
            ", ".join(box.instrument_names),
            box_id,
            ", ".join(box.camera_ids),
        )

        def tick(_t_ns: int) -> None:
            fus.tick()
            est = clock.estimate()
            node.details["clock"] = (
                f"{est.offset_ns / 1e6:+.3f} ms +- {est.uncertainty_ns / 1e6:.3f}"
                if est.known
                else "unknown"
            )

        node.serve(inbox, fus.on_payload, tick, config.tick_period_s, stop)
    finally:
        clock.stop()
    return 0

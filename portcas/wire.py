"""Wire schema: every key expression and every message PortCAS puts on zenoh.

Payloads are msgpack maps with ``"v": 1``. Decoders validate type, shape, finiteness and range and
raise ``WireFormatError`` on anything else; nodes count, log (rate-limited) and drop such messages.
Sizes are bounded before unpacking so hostile payloads cannot cost memory.

Topic table (``<box>`` is the box id, so many trainers share one network):

===================================  ==============  ======  ===================  ====================
key expression                       message         rate    published by         subscribed by
===================================  ==============  ======  ===================  ====================
portcas/<box>/cam/<cam>/markers      ``Markers``     30 Hz   segmenter (1/cam)    triangulator
portcas/<box>/track/<inst>/raw       ``Raw``         30 Hz   triangulator         filter
portcas/<box>/track/<inst>/pose      ``Pose``        30 Hz   filter               simulator, status
portcas/<box>/truth/<inst>           ``Truth``       30 Hz   virtual box          demo, benchmarks
portcas/<box>/input/<inst>           ``Input``       events  input node, GUI      simulator
portcas/<box>/sim/state              ``SimState``    30 Hz   simulator            status, recorder
portcas/<box>/sim/event              ``SimEvent``    events  simulator            status, recorder
portcas/<box>/config/box             ``BoxConfig``   query   triangulator         segmenter
portcas/<box>/alive/<service>/<id>   liveliness      token   every node           status
portcas/<box>/stats/<service>/<id>   ``Stats``       query   every node           status
portcas/<box>/clock                  ``ClockReply``  query   router host          segmenter, filter
===================================  ==============  ======  ===================  ====================
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from portcas.errors import WireFormatError

VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024
MAX_BOX_PAYLOAD_BYTES = 1024 * 1024
MAX_ITEMS = 64
MAX_STR = 256
_NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
# Anything farther than this from the box origin is not a box coordinate but garbage.
MAX_ABS_MM = 1e5

STATUSES = ("tracking", "predicting", "lost")
TOOLS = ("grasper", "hook", "clipper", "scissors")

# ---------------------------------------------------------------- key expressions


def _check_name(kind: str, name: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise WireFormatError(f"{kind} {name!r}: use 1-32 letters, digits, '-' or '_'")
    return name


def key_markers(box: str, cam: str = "*") -> str:
    return f"portcas/{_check_name('box', box)}/cam/{cam if cam == '*' else _check_name('camera', cam)}/markers"


def key_raw(box: str, inst: str = "*") -> str:
    return f"portcas/{_check_name('box', box)}/track/{inst if inst == '*' else _check_name('instrument', inst)}/raw"


def key_pose(box: str, inst: str = "*") -> str:
    return f"portcas/{_check_name('box', box)}/track/{inst if inst == '*' else _check_name('instrument', inst)}/pose"


def key_truth(box: str, inst: str = "*") -> str:
    return f"portcas/{_check_name('box', box)}/truth/{inst if inst == '*' else _check_name('instrument', inst)}"


def key_input(box: str, inst: str = "*") -> str:
    return f"portcas/{_check_name('box', box)}/input/{inst if inst == '*' else _check_name('instrument', inst)}"


def key_sim_state(box: str) -> str:
    return f"portcas/{_check_name('box', box)}/sim/state"


def key_sim_event(box: str) -> str:
    return f"portcas/{_check_name('box', box)}/sim/event"


def key_config_box(box: str) -> str:
    return f"portcas/{_check_name('box', box)}/config/box"


def key_alive(box: str, service: str = "*", node_id: str = "*") -> str:
    return f"portcas/{box}/alive/{service}/{node_id}"


def key_stats(box: str, service: str = "*", node_id: str = "*") -> str:
    return f"portcas/{box}/stats/{service}/{node_id}"


def key_clock(box: str = "*") -> str:
    """The router host's clock queryable (``*``: the server answers for every box)."""
    return f"portcas/{box}/clock"


def key_all(box: str = "*") -> str:
    return f"portcas/{box}/**"


def parse_key(key: str) -> dict[str, str]:
    """Split a PortCAS key into its parts: ``box``, ``kind`` and ``cam`` / ``inst`` / ``service``."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != "portcas":
        raise WireFormatError(f"key {key!r} is not a PortCAS key (portcas/<box>/...)")
    out = {"box": parts[1]}
    rest = parts[2:]
    if rest[0] == "cam" and len(rest) == 3 and rest[2] == "markers":
        out.update(kind="markers", cam=rest[1])
    elif rest[0] == "track" and len(rest) == 3 and rest[2] in ("raw", "pose"):
        out.update(kind=rest[2], inst=rest[1])
    elif rest[0] in ("truth", "input") and len(rest) == 2:
        out.update(kind=rest[0], inst=rest[1])
    elif rest[0] == "sim" and len(rest) == 2:
        out.update(kind=f"sim/{rest[1]}")
    elif rest[0] in ("alive", "stats") and len(rest) == 3:
        out.update(kind=rest[0], service=rest[1], node_id=rest[2])
    elif rest[0] == "clock" and len(rest) == 1:
        out.update(kind="clock")
    elif rest[0] == "config" and len(rest) == 2:
        out.update(kind=f"config/{rest[1]}")
    else:
        raise WireFormatError(f"key {key!r} does not match any PortCAS topic")
    return out


# ---------------------------------------------------------------- field validation


def _field(d: Mapping[str, Any], key: str, cls: str) -> Any:
    if key not in d:
        raise WireFormatError(f"{cls}: missing field {key!r}")
    return d[key]


def _int(d: Mapping[str, Any], key: str, cls: str, lo: int = 0, hi: int = 2**63 - 1) -> int:
    v = _field(d, key, cls)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise WireFormatError(f"{cls}.{key} = {v!r:.60}: expected an integer in {lo}..{hi}")
    return v


def _opt_int(d: Mapping[str, Any], key: str, cls: str) -> int:
    """An optional non-negative int64 field (absent or null -> 0)."""
    if d.get(key) is None:
        return 0
    return _int(d, key, cls)


def _float(
    d: Mapping[str, Any], key: str, cls: str, lo: float = -math.inf, hi: float = math.inf
) -> float:
    v = _field(d, key, cls)
    if (
        isinstance(v, bool)
        or not isinstance(v, int | float)
        or not math.isfinite(v)
        or not lo <= v <= hi
    ):
        raise WireFormatError(f"{cls}.{key} = {v!r:.60}: expected a finite number in {lo}..{hi}")
    return float(v)


def _bool(d: Mapping[str, Any], key: str, cls: str) -> bool:
    v = _field(d, key, cls)
    if not isinstance(v, bool):
        raise WireFormatError(f"{cls}.{key} = {v!r:.60}: expected true or false")
    return v


def _str(
    d: Mapping[str, Any],
    key: str,
    cls: str,
    choices: Sequence[str] | None = None,
    name: bool = False,
    optional: bool = False,
) -> str:
    v = d.get(key) if optional else _field(d, key, cls)
    if optional and v is None:
        return ""
    if not isinstance(v, str) or len(v) > MAX_STR:
        raise WireFormatError(f"{cls}.{key} = {v!r:.60}: expected a string")
    if name and not _NAME_RE.match(v):
        raise WireFormatError(f"{cls}.{key} = {v!r:.60}: expected 1-32 letters, digits, '-', '_'")
    if choices is not None and v not in choices:
        raise WireFormatError(f"{cls}.{key} = {v!r:.60}: expected one of {list(choices)}")
    return v


def _vec(d: Mapping[str, Any], key: str, cls: str, n: int, lim: float = MAX_ABS_MM) -> np.ndarray:
    v = _field(d, key, cls)
    if not isinstance(v, list | tuple) or len(v) != n:
        raise WireFormatError(f"{cls}.{key}: expected a list of {n} numbers")
    if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
        raise WireFormatError(f"{cls}.{key}: expected numbers, got {[type(x).__name__ for x in v]}")
    a = np.asarray(v, dtype=np.float64)
    if not np.all(np.isfinite(a)) or np.any(np.abs(a) > lim):
        raise WireFormatError(f"{cls}.{key} = {v!r:.80}: expected finite values within ±{lim:g}")
    return a


def _names(d: Mapping[str, Any], key: str, cls: str) -> tuple[str, ...]:
    v = _field(d, key, cls)
    if (
        not isinstance(v, list | tuple)
        or len(v) > MAX_ITEMS
        or not all(isinstance(x, str) and _NAME_RE.match(x) for x in v)
    ):
        raise WireFormatError(f"{cls}.{key}: expected a list of names")
    return tuple(v)


def _map(d: Mapping[str, Any], key: str, cls: str) -> dict[str, Any]:
    v = d.get(key, {})
    if not isinstance(v, dict) or len(v) > MAX_ITEMS or not all(isinstance(k, str) for k in v):
        raise WireFormatError(f"{cls}.{key}: expected a map with string keys")
    return v


def _scalar_map(d: Mapping[str, Any], key: str, cls: str, kind: type) -> dict[str, Any]:
    v = _map(d, key, cls)
    for k, x in v.items():
        ok = isinstance(x, kind) and not (kind is not bool and isinstance(x, bool))
        if kind is float:
            ok = isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
        if not ok or len(k) > MAX_STR:
            raise WireFormatError(f"{cls}.{key}[{k!r:.40}] = {x!r:.40}: expected {kind.__name__}")
    return {k: (float(x) if kind is float else x) for k, x in v.items()}


def _l(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.ravel(a)]


# ---------------------------------------------------------------- messages


class Message:
    """Base: ``to_wire`` gives the msgpack map, ``from_wire`` validates one."""

    KIND: ClassVar[str] = ""
    MAX_BYTES: ClassVar[int] = MAX_PAYLOAD_BYTES

    def to_wire(self) -> dict[str, Any]:
        raise NotImplementedError

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> Message:
        raise NotImplementedError


M = TypeVar("M", bound=Message)


@dataclass(frozen=True)
class MarkerDetection:
    """One instrument's marker in one image: sub-pixel centroid, blob area and roundness."""

    inst: str
    uv_px: np.ndarray
    area_px: float
    roundness: float = 1.0


@dataclass(frozen=True)
class Markers(Message):
    """Marker centroids seen by one camera in one frame (only the markers it found)."""

    KIND: ClassVar[str] = "markers"
    box: str
    cam: str
    t_ns: int
    seq: int
    width_px: int
    height_px: int
    detections: tuple[MarkerDetection, ...]
    t_pub_ns: int = 0

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": VERSION,
            "box": self.box,
            "cam": self.cam,
            "t_ns": self.t_ns,
            "seq": self.seq,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "t_pub_ns": self.t_pub_ns,
            "markers": [
                {
                    "inst": m.inst,
                    "uv_px": _l(m.uv_px),
                    "area_px": float(m.area_px),
                    "roundness": float(m.roundness),
                }
                for m in self.detections
            ],
        }

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> Markers:
        c = "Markers"
        w = _int(d, "width_px", c, 1, 16384)
        h = _int(d, "height_px", c, 1, 16384)
        raw = _field(d, "markers", c)
        if not isinstance(raw, list) or len(raw) > MAX_ITEMS:
            raise WireFormatError(f"{c}.markers: expected a list of at most {MAX_ITEMS} maps")
        dets = []
        for i, m in enumerate(raw):
            if not isinstance(m, dict):
                raise WireFormatError(f"{c}.markers[{i}]: expected a map")
            uv = _vec(m, "uv_px", f"{c}.markers[{i}]", 2)
            if not (-0.5 <= uv[0] <= w - 0.5 and -0.5 <= uv[1] <= h - 0.5):
                raise WireFormatError(
                    f"{c}.markers[{i}].uv_px = {list(uv)} lies outside the {w}x{h} image"
                )
            dets.append(
                MarkerDetection(
                    _str(m, "inst", c, name=True),
                    uv,
                    _float(m, "area_px", c, 0.0, float(w * h)),
                    _float(m, "roundness", f"{c}.markers[{i}]", 0.0, 1.0)
                    if "roundness" in m
                    else 1.0,
                )
            )
        return cls(
            _str(d, "box", c, name=True),
            _str(d, "cam", c, name=True),
            _int(d, "t_ns", c),
            _int(d, "seq", c),
            w,
            h,
            tuple(dets),
            _opt_int(d, "t_pub_ns", c),
        )


def _cov(d: Mapping[str, Any], cls: str) -> np.ndarray:
    cov = _vec(d, "cov_mm2", cls, 9, 1e8).reshape(3, 3)
    if not np.allclose(cov, cov.T, atol=1e-6 * (1 + np.abs(cov).max())) or np.any(np.diag(cov) < 0):
        raise WireFormatError(f"{cls}.cov_mm2: expected a symmetric 3x3 covariance")
    return cov


@dataclass(frozen=True)
class Raw(Message):
    """Triangulated marker position (mm, box frame) with its covariance and evidence."""

    KIND: ClassVar[str] = "raw"
    box: str
    inst: str
    t_ns: int
    seq: int
    p_mm: np.ndarray
    cov_mm2: np.ndarray
    residual_px: float
    cameras: tuple[str, ...]
    method: str = "lsq"
    t_obs_pub_ns: int = 0

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": VERSION,
            "box": self.box,
            "inst": self.inst,
            "t_ns": self.t_ns,
            "seq": self.seq,
            "p_mm": _l(self.p_mm),
            "cov_mm2": _l(self.cov_mm2),
            "residual_px": float(self.residual_px),
            "cameras": list(self.cameras),
            "method": self.method,
            "t_obs_pub_ns": self.t_obs_pub_ns,
        }

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> Raw:
        c = "Raw"
        cams = _names(d, "cameras", c)
        if len(cams) < 2:
            raise WireFormatError(f"{c}.cameras = {list(cams)}: a triangulation needs >= 2 cameras")
        return cls(
            _str(d, "box", c, name=True),
            _str(d, "inst", c, name=True),
            _int(d, "t_ns", c),
            _int(d, "seq", c),
            _vec(d, "p_mm", c, 3),
            _cov(d, c),
            _float(d, "residual_px", c, 0.0, 1e6),
            cams,
            _str(d, "method", c, ("lsq", "paper")),
            _opt_int(d, "t_obs_pub_ns", c),
        )


@dataclass(frozen=True)
class Pose(Message):
    """Filtered instrument pose: tip, velocity, shaft direction (port -> tip) and status."""

    KIND: ClassVar[str] = "pose"
    box: str
    inst: str
    t_ns: int
    seq: int
    p_mm: np.ndarray
    v_mm_s: np.ndarray
    cov_mm2: np.ndarray
    shaft_dir: np.ndarray
    status: str
    t_obs_pub_ns: int = 0

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": VERSION,
            "box": self.box,
            "inst": self.inst,
            "t_ns": self.t_ns,
            "seq": self.seq,
            "p_mm": _l(self.p_mm),
            "v_mm_s": _l(self.v_mm_s),
            "cov_mm2": _l(self.cov_mm2),
            "shaft_dir": _l(self.shaft_dir),
            "status": self.status,
            "t_obs_pub_ns": self.t_obs_pub_ns,
        }

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> Pose:
        c = "Pose"
        shaft = _vec(d, "shaft_dir", c, 3, 1.0 + 1e-6)
        if abs(np.linalg.norm(shaft) - 1.0) > 1e-3:
            raise WireFormatError(f"{c}.shaft_dir = {list(shaft)}: expected a unit vector")
        return cls(
            _str(d, "box", c, name=True),
            _str(d, "inst", c, name=True),
            _int(d, "t_ns", c),
            _int(d, "seq", c),
            _vec(d, "p_mm", c, 3),
            _vec(d, "v_mm_s", c, 3, 1e6),
            _cov(d, c),
            shaft,
            _str(d, "status", c, STATUSES),
            _opt_int(d, "t_obs_pub_ns", c),
        )


@dataclass(frozen=True)
class Truth(Message):
    """Ground-truth tip position from the virtual box."""

    KIND: ClassVar[str] = "truth"
    box: str
    inst: str
    t_ns: int
    p_mm: np.ndarray
    visible: bool = True

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": VERSION,
            "box": self.box,
            "inst": self.inst,
            "t_ns": self.t_ns,
            "p_mm": _l(self.p_mm),
            "visible": self.visible,
        }

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> Truth:
        c = "Truth"
        return cls(
            _str(d, "box", c, name=True),
            _str(d, "inst", c, name=True),
            _int(d, "t_ns", c),
            _vec(d, "p_mm", c, 3),
            bool(d.get("visible", True)),
        )


COMMANDS = ("", "cvs_timeout", "camera", "reset", "quit")


@dataclass(frozen=True)
class Input(Message):
    """Operator input for one instrument: tool choice, jaw, energy, and one-shot commands.

    ``command`` is one of ``COMMANDS``: ``cvs_timeout`` declares the Critical View of Safety,
    ``camera`` moves the laparoscope by ``camera_delta`` (yaw_deg, pitch_deg, zoom_mm).
    """

    KIND: ClassVar[str] = "input"
    box: str
    inst: str
    t_ns: int
    seq: int
    tool: str = "grasper"
    jaw_closed: bool = False
    energy: bool = False
    command: str = ""
    camera_delta: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": VERSION,
            "box": self.box,
            "inst": self.inst,
            "t_ns": self.t_ns,
            "seq": self.seq,
            "tool": self.tool,
            "jaw_closed": self.jaw_closed,
            "energy": self.energy,
            "command": self.command,
            "camera_delta": list(self.camera_delta),
        }

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> Input:
        c = "Input"
        delta = _vec(d, "camera_delta", c, 3, 1e3) if "camera_delta" in d else np.zeros(3)
        return cls(
            _str(d, "box", c, name=True),
            _str(d, "inst", c, name=True),
            _int(d, "t_ns", c),
            _int(d, "seq", c),
            _str(d, "tool", c, TOOLS),
            _bool(d, "jaw_closed", c),
            _bool(d, "energy", c),
            _str(d, "command", c, COMMANDS, optional=True),
            (float(delta[0]), float(delta[1]), float(delta[2])),
        )


SEVERITIES = ("info", "minor", "major", "critical")
EVENT_KINDS = ("step", "criterion", "error", "info", "report")


@dataclass(frozen=True)
class SimEvent(Message):
    """A task-model event: a step done, a CVS criterion met or lost, an error."""

    KIND: ClassVar[str] = "sim/event"
    box: str
    t_ns: int
    seq: int
    sim_time_s: float
    kind: str
    name: str
    severity: str = "info"
    message: str = ""
    inst: str = ""

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": VERSION,
            "box": self.box,
            "t_ns": self.t_ns,
            "seq": self.seq,
            "sim_time_s": self.sim_time_s,
            "kind": self.kind,
            "name": self.name,
            "severity": self.severity,
            "message": self.message,
            "inst": self.inst,
        }

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> SimEvent:
        c = "SimEvent"
        return cls(
            _str(d, "box", c, name=True),
            _int(d, "t_ns", c),
            _int(d, "seq", c),
            _float(d, "sim_time_s", c, 0.0, 1e7),
            _str(d, "kind", c, EVENT_KINDS),
            _str(d, "name", c),
            _str(d, "severity", c, SEVERITIES),
            _str(d, "message", c, optional=True),
            _str(d, "inst", c, optional=True),
        )


@dataclass(frozen=True)
class ToolState:
    tool: str
    tip_mm: np.ndarray
    jaw_closed: bool
    energy: bool
    grasping: bool


@dataclass(frozen=True)
class SimState(Message):
    """Simulator snapshot: CVS criteria, progress, score and the tools (patient frame, mm)."""

    KIND: ClassVar[str] = "sim/state"
    box: str
    t_ns: int
    seq: int
    sim_time_s: float
    phase: str
    criteria: dict[str, bool]
    score: float
    n_errors: int
    n_critical: int
    tools: dict[str, ToolState] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": VERSION,
            "box": self.box,
            "t_ns": self.t_ns,
            "seq": self.seq,
            "sim_time_s": self.sim_time_s,
            "phase": self.phase,
            "criteria": dict(self.criteria),
            "score": self.score,
            "n_errors": self.n_errors,
            "n_critical": self.n_critical,
            "tools": {
                k: {
                    "tool": t.tool,
                    "tip_mm": _l(t.tip_mm),
                    "jaw_closed": t.jaw_closed,
                    "energy": t.energy,
                    "grasping": t.grasping,
                }
                for k, t in self.tools.items()
            },
            "metrics": dict(self.metrics),
        }

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> SimState:
        c = "SimState"
        tools = {}
        for k, t in _map(d, "tools", c).items():
            if not isinstance(t, dict):
                raise WireFormatError(f"{c}.tools[{k!r:.40}]: expected a map")
            tc = f"{c}.tools[{k}]"
            tools[_check_name("instrument", k)] = ToolState(
                _str(t, "tool", tc, TOOLS),
                _vec(t, "tip_mm", tc, 3),
                _bool(t, "jaw_closed", tc),
                _bool(t, "energy", tc),
                _bool(t, "grasping", tc),
            )
        return cls(
            _str(d, "box", c, name=True),
            _int(d, "t_ns", c),
            _int(d, "seq", c),
            _float(d, "sim_time_s", c, 0.0, 1e7),
            _str(d, "phase", c),
            _scalar_map(d, "criteria", c, bool),
            _float(d, "score", c, -1e6, 1e6),
            _int(d, "n_errors", c, 0, 10**6),
            _int(d, "n_critical", c, 0, 10**6),
            tools,
            _scalar_map(d, "metrics", c, float),
        )


@dataclass(frozen=True)
class BoxConfig(Message):
    """Reply of the ``config/box`` queryable: the box file as TOML text."""

    KIND: ClassVar[str] = "config/box"
    MAX_BYTES: ClassVar[int] = MAX_BOX_PAYLOAD_BYTES
    box: str
    toml: str

    def to_wire(self) -> dict[str, Any]:
        return {"v": VERSION, "box": self.box, "toml": self.toml}

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> BoxConfig:
        c = "BoxConfig"
        text = _field(d, "toml", c)
        if not isinstance(text, str) or len(text) > MAX_BOX_PAYLOAD_BYTES:
            raise WireFormatError(f"{c}.toml: expected the box file as a string")
        return cls(_str(d, "box", c, name=True), text)


@dataclass(frozen=True)
class Stats(Message):
    """Reply of a node's ``stats`` queryable: who it is and how it is doing."""

    KIND: ClassVar[str] = "stats"
    box: str
    service: str
    node_id: str
    host: str
    pid: int
    started_ns: int
    counters: dict[str, int]
    rates_hz: dict[str, float]
    last_error: str = ""
    details: dict[str, str] = field(default_factory=dict)

    def to_wire(self) -> dict[str, Any]:
        return {
            "v": VERSION,
            "box": self.box,
            "service": self.service,
            "node_id": self.node_id,
            "host": self.host,
            "pid": self.pid,
            "started_ns": self.started_ns,
            "counters": dict(self.counters),
            "rates_hz": dict(self.rates_hz),
            "last_error": self.last_error[:MAX_STR],
            "details": dict(self.details),
        }

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> Stats:
        c = "Stats"
        return cls(
            _str(d, "box", c, name=True),
            _str(d, "service", c, name=True),
            _str(d, "node_id", c),
            _str(d, "host", c),
            _int(d, "pid", c),
            _int(d, "started_ns", c),
            _scalar_map(d, "counters", c, int),
            _scalar_map(d, "rates_hz", c, float),
            _str(d, "last_error", c, optional=True),
            _scalar_map(d, "details", c, str),
        )


@dataclass(frozen=True)
class ClockQuery(Message):
    """Payload of a ``clock`` query: the client's send time ``t1_ns`` (its own clock)."""

    KIND: ClassVar[str] = "clock"
    t1_ns: int

    def to_wire(self) -> dict[str, Any]:
        return {"v": VERSION, "t1_ns": self.t1_ns}

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> ClockQuery:
        return cls(_int(d, "t1_ns", "ClockQuery"))


@dataclass(frozen=True)
class ClockReply(Message):
    """Reply of the ``clock`` queryable: ``t1_ns`` echoed, receive ``t2_ns`` and reply ``t3_ns``
    on the router host's clock (``portcas.clock``)."""

    KIND: ClassVar[str] = "clock"
    t1_ns: int
    t2_ns: int
    t3_ns: int

    def to_wire(self) -> dict[str, Any]:
        return {"v": VERSION, "t1_ns": self.t1_ns, "t2_ns": self.t2_ns, "t3_ns": self.t3_ns}

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> ClockReply:
        c = "ClockReply"
        return cls(_int(d, "t1_ns", c), _int(d, "t2_ns", c), _int(d, "t3_ns", c))


# ---------------------------------------------------------------- encode / decode


def encode(msg: Message) -> bytes:
    """msgpack bytes of ``msg``."""
    data: bytes = msgpack.packb(msg.to_wire(), use_bin_type=True)
    return data


def unpack(
    payload: bytes | bytearray | memoryview, max_bytes: int = MAX_PAYLOAD_BYTES
) -> dict[str, Any]:
    """Bounded msgpack decode of a PortCAS map (checks size, nesting and ``v`` before anything)."""
    n = len(payload)
    if n > max_bytes:
        raise WireFormatError(f"payload of {n} bytes exceeds the limit of {max_bytes}")
    try:
        d = msgpack.unpackb(
            bytes(payload),
            raw=False,
            strict_map_key=True,
            max_str_len=max_bytes,
            max_bin_len=max_bytes,
            max_array_len=4 * MAX_ITEMS,
            max_map_len=4 * MAX_ITEMS,
            max_ext_len=0,
        )
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise WireFormatError(f"not a msgpack message: {type(exc).__name__}: {exc}") from None
    except (ValueError, TypeError, UnicodeDecodeError, RecursionError) as exc:
        raise WireFormatError(f"not a valid msgpack map: {type(exc).__name__}: {exc}") from None
    if not isinstance(d, dict):
        raise WireFormatError(f"expected a msgpack map, got {type(d).__name__}")
    v = d.get("v")
    if v != VERSION or isinstance(v, bool | float):
        shown = repr(v)[:20] if isinstance(v, int | str | float | None) else type(v).__name__
        raise WireFormatError(f"schema version {shown}; this node speaks v{VERSION}")
    return d


def decode(payload: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Validate ``payload`` as a ``cls`` message or raise ``WireFormatError`` saying why."""
    d = unpack(payload, cls.MAX_BYTES)
    try:
        msg = cls.from_wire(d)
    except WireFormatError:
        raise
    except (TypeError, ValueError, KeyError, AttributeError, OverflowError) as exc:
        raise WireFormatError(f"{cls.__name__}: {type(exc).__name__}: {exc}") from None
    except RecursionError:
        # msgpack allows ~1000 nesting levels; no PortCAS field nests more than 3
        raise WireFormatError(f"{cls.__name__}: nesting too deep") from None
    return msg  # type: ignore[return-value]


def decode_on_key(
    key: str, payload: bytes | bytearray | memoryview, cls: type[M], box_id: str
) -> M:
    """Decode ``payload`` received on ``key`` and check the two agree.

    The key must be a ``cls`` topic of box ``box_id``, and the message's box, camera or instrument
    must be the one its key names: a message published on another camera's or instrument's key is
    rejected, so access rules on keys also bind the payload.
    """
    parts = parse_key(key)
    if parts["kind"] != cls.KIND:
        raise WireFormatError(f"{key}: not a {cls.KIND} key (kind {parts['kind']!r})")
    msg = decode(payload, cls)
    msg_box = getattr(msg, "box", None)
    if parts["box"] != box_id or msg_box != box_id:
        raise WireFormatError(
            f"box {msg_box!r} on key box {parts['box']!r}; this node serves box {box_id!r}"
        )
    for field_name, what in (("cam", "camera"), ("inst", "instrument")):
        if field_name in parts and getattr(msg, field_name, None) != parts[field_name]:
            raise WireFormatError(
                f"message {what} {getattr(msg, field_name, None)!r} published on {what} "
                f"{parts[field_name]!r}'s key"
            )
    return msg

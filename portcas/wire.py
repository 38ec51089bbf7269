"""Wire schema: every key expression and every message PortCAS puts on zenoh.

Payloads are msgpack maps with ``"v": 1``. Decoders validate type, shape, finiteness and range and
raise ``WireFormatError`` on anything else; nodes count, log (rate-limited) and drop such messages.
Sizes are bounded before unpacking so hostile payloads cannot cost memory.

Each message is declared once, as a frozen dataclass whose fields are annotated with their wire
spec (``Annotated[int, Int(lo=1)]``; shared header fields such as ``BoxId``, ``TimeNs``, ``Seq``
are aliases declared once). Encoding (``to_wire``) and strict decoding (``from_wire``) are derived
from those specs; ``check`` adds the few checks that span fields.

Topic table (``<box>`` is the box id, so many trainers share one network):

===================================  ==============  ======  ===================  ====================
key expression                       message         rate    published by         subscribed by
===================================  ==============  ======  ===================  ====================
portcas/<box>/cam/<cam>/markers      ``Markers``     30 Hz   segmenter (1/cam)    triangulator, filter
portcas/<box>/track/<inst>/raw       ``Raw``         30 Hz   triangulator         filter (fusion off)
portcas/<box>/track/<inst>/pose      ``Pose``        90 Hz   filter               simulator, status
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

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, TypeVar, get_args, get_type_hints

import msgpack
import numpy as np

from portcas.errors import ConfigError, WireFormatError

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


def check_box_id_option(box_id: str | None) -> None:
    """``--box-id`` as given (None: not given); a ``ConfigError`` if it cannot name a box."""
    if box_id is not None:
        try:
            _check_name("box", box_id)
        except WireFormatError as exc:
            raise ConfigError(f"--box-id: {exc}") from None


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


# ---------------------------------------------------------------- field specs
#
# Each message is a frozen dataclass whose fields are annotated with a ``Spec``
# (``Annotated[type, Spec]``): the one place that says what the field is on the wire and what a
# valid value is. ``Record.to_map`` / ``Record.from_map`` derive the msgpack map from the specs.


@dataclass(frozen=True)
class Spec:
    """One field's wire form. ``key``: msgpack key (default: the field name). ``optional``: the
    key may be absent or nil, giving the dataclass default."""

    key: str = ""
    optional: bool = False

    def load(self, v: Any, where: str) -> Any:
        """Validate a decoded msgpack value; return the field value or raise WireFormatError."""
        return v

    def dump(self, v: Any) -> Any:
        """The msgpack value of a field value."""
        return v

    def empty(self) -> Any:
        """The value of an optional field that is absent and has no dataclass default."""
        raise TypeError(f"{type(self).__name__} field: optional needs a default")


@dataclass(frozen=True)
class Int(Spec):
    lo: int = 0
    hi: int = 2**63 - 1

    def load(self, v: Any, where: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or not self.lo <= v <= self.hi:
            raise WireFormatError(
                f"{where} = {v!r:.60}: expected an integer in {self.lo}..{self.hi}"
            )
        return v


@dataclass(frozen=True)
class Float(Spec):
    lo: float = -math.inf
    hi: float = math.inf

    def load(self, v: Any, where: str) -> float:
        if (
            isinstance(v, bool)
            or not isinstance(v, int | float)
            or not math.isfinite(v)
            or not self.lo <= v <= self.hi
        ):
            raise WireFormatError(
                f"{where} = {v!r:.60}: expected a finite number in {self.lo}..{self.hi}"
            )
        return float(v)

    def dump(self, v: Any) -> float:
        return float(v)


@dataclass(frozen=True)
class Bool(Spec):
    def load(self, v: Any, where: str) -> bool:
        if not isinstance(v, bool):
            raise WireFormatError(f"{where} = {v!r:.60}: expected true or false")
        return v


@dataclass(frozen=True)
class Str(Spec):
    """A string; ``name``: 1-32 letters, digits, '-', '_'; ``choices``: one of these."""

    name: bool = False
    choices: tuple[str, ...] | None = None
    max_len: int = MAX_STR

    def load(self, v: Any, where: str) -> str:
        if not isinstance(v, str) or len(v) > self.max_len:
            raise WireFormatError(f"{where} = {v!r:.60}: expected a string")
        if self.name and not _NAME_RE.match(v):
            raise WireFormatError(f"{where} = {v!r:.60}: expected 1-32 letters, digits, '-', '_'")
        if self.choices is not None and v not in self.choices:
            raise WireFormatError(f"{where} = {v!r:.60}: expected one of {list(self.choices)}")
        return v

    def dump(self, v: Any) -> str:
        return str(v)[: self.max_len]


@dataclass(frozen=True)
class Vec(Spec):
    """``n`` finite numbers within ±``lim``; ``unit``: a unit vector; ``as_tuple``: a tuple."""

    n: int = 3
    lim: float = MAX_ABS_MM
    unit: bool = False
    as_tuple: bool = False

    def load(self, v: Any, where: str) -> Any:
        if not isinstance(v, list | tuple) or len(v) != self.n:
            raise WireFormatError(f"{where}: expected a list of {self.n} numbers")
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
            raise WireFormatError(f"{where}: expected numbers, got {[type(x).__name__ for x in v]}")
        # Checked in plain floats: a handful of numbers, where numpy's per-call cost dominates.
        f = [float(x) for x in v]
        lim = self.lim
        if not all(math.isfinite(x) and abs(x) <= lim for x in f):
            raise WireFormatError(f"{where} = {v!r:.80}: expected finite values within ±{lim:g}")
        if self.unit and abs(math.hypot(*f) - 1.0) > 1e-3:
            raise WireFormatError(f"{where} = {f}: expected a unit vector")
        return tuple(f) if self.as_tuple else np.array(f)

    def dump(self, v: Any) -> list[float]:
        out: list[float] = np.asarray(v, dtype=np.float64).ravel().tolist()
        return out


@dataclass(frozen=True)
class Cov(Vec):
    """A symmetric 3x3 covariance (mm^2), sent row-major as 9 numbers."""

    n: int = 9
    lim: float = 1e8

    def load(self, v: Any, where: str) -> np.ndarray:
        cov: np.ndarray = super().load(v, where).reshape(3, 3)
        c = [float(x) for x in v]
        # np.allclose(cov, cov.T, atol) entry by entry: |a - b| <= atol + 1e-5 |b|.
        atol = 1e-6 * (1 + max(abs(x) for x in c))
        symmetric = all(
            abs(c[3 * i + j] - c[3 * j + i]) <= atol + 1e-5 * abs(c[3 * j + i])
            for i in range(3)
            for j in range(3)
            if i != j
        )
        if not symmetric or min(c[0], c[4], c[8]) < 0:
            raise WireFormatError(f"{where}: expected a symmetric 3x3 covariance")
        return cov


@dataclass(frozen=True)
class Names(Spec):
    """A list of names (at most ``MAX_ITEMS``, at least ``min_len``, ``why`` says why)."""

    min_len: int = 0
    why: str = ""

    def load(self, v: Any, where: str) -> tuple[str, ...]:
        if (
            not isinstance(v, list | tuple)
            or len(v) > MAX_ITEMS
            or not all(isinstance(x, str) and _NAME_RE.match(x) for x in v)
        ):
            raise WireFormatError(f"{where}: expected a list of names")
        if len(v) < self.min_len:
            raise WireFormatError(f"{where} = {list(v)}: {self.why}")
        return tuple(v)

    def dump(self, v: Any) -> list[str]:
        return list(v)


def _string_map(v: Any, where: str) -> dict[str, Any]:
    if not isinstance(v, dict) or len(v) > MAX_ITEMS or not all(isinstance(k, str) for k in v):
        raise WireFormatError(f"{where}: expected a map with string keys")
    return v


@dataclass(frozen=True)
class ScalarMap(Spec):
    """A map from strings to ``kind`` (bool, int, float or str); absent means empty."""

    optional: bool = True
    kind: type = str

    def load(self, v: Any, where: str) -> dict[str, Any]:
        kind = self.kind
        for k, x in _string_map(v, where).items():
            ok = isinstance(x, kind) and not (kind is not bool and isinstance(x, bool))
            if kind is float:
                ok = isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
            if not ok or len(k) > MAX_STR:
                raise WireFormatError(f"{where}[{k!r:.40}] = {x!r:.40}: expected {kind.__name__}")
        return {k: (float(x) if kind is float else x) for k, x in v.items()}

    def empty(self) -> dict[str, Any]:
        return {}

    def dump(self, v: Any) -> dict[str, Any]:
        return dict(v)


@dataclass(frozen=True)
class Records(Spec):
    """A list of at most ``MAX_ITEMS`` nested records of type ``of``."""

    of: type[Record] | None = None

    def load(self, v: Any, where: str) -> tuple[Record, ...]:
        assert self.of is not None
        if not isinstance(v, list) or len(v) > MAX_ITEMS:
            raise WireFormatError(f"{where}: expected a list of at most {MAX_ITEMS} maps")
        return tuple(self.of.from_map(m, f"{where}[{i}]") for i, m in enumerate(v))

    def dump(self, v: Any) -> list[dict[str, Any]]:
        return [r.to_map() for r in v]


@dataclass(frozen=True)
class RecordMap(Spec):
    """A map from instrument names to nested records of type ``of``; absent means empty."""

    optional: bool = True
    of: type[Record] | None = None

    def load(self, v: Any, where: str) -> dict[str, Record]:
        assert self.of is not None
        return {
            _check_name("instrument", k): self.of.from_map(r, f"{where}[{k}]")
            for k, r in _string_map(v, where).items()
        }

    def empty(self) -> dict[str, Any]:
        return {}

    def dump(self, v: Any) -> dict[str, dict[str, Any]]:
        return {k: r.to_map() for k, r in v.items()}


# Header fields, declared once and shared by every message that carries them.
BoxId = Annotated[str, Str(name=True)]
CamId = Annotated[str, Str(name=True)]
InstId = Annotated[str, Str(name=True)]
TimeNs = Annotated[int, Int()]
Seq = Annotated[int, Int()]
PubTimeNs = Annotated[int, Int(optional=True)]  # 0: not stamped (older publishers)
SimTimeS = Annotated[float, Float(lo=0.0, hi=1e7)]
Position = Annotated[np.ndarray, Vec()]
Covariance = Annotated[np.ndarray, Cov()]
Flag = Annotated[bool, Bool()]
Text = Annotated[str, Str()]  # free text of the default bounded length

_SPECS: dict[type, tuple[tuple[str, str, Spec, Any], ...]] = {}


def _specs(cls: type) -> tuple[tuple[str, str, Spec, Any], ...]:
    """(field name, wire key, spec, default) of each field of ``cls``, from its annotations."""
    got = _SPECS.get(cls)
    if got is None:
        hints = get_type_hints(cls, include_extras=True)
        rows = []
        for f in dataclasses.fields(cls):
            spec = next(a for a in get_args(hints[f.name])[1:] if isinstance(a, Spec))
            default = f.default
            if f.default_factory is not dataclasses.MISSING:
                default = f.default_factory
            elif default is dataclasses.MISSING and spec.optional:
                default = spec.empty
            rows.append((f.name, spec.key or f.name, spec, default))
        got = _SPECS[cls] = tuple(rows)
    return got


R = TypeVar("R", bound="Record")


class Record:
    """A dataclass whose fields carry a ``Spec``: its msgpack map is derived from them."""

    def to_map(self) -> dict[str, Any]:
        return {key: spec.dump(getattr(self, name)) for name, key, spec, _ in _specs(type(self))}

    @classmethod
    def from_map(cls: type[R], d: Any, where: str = "") -> R:
        where = where or cls.__name__
        if not isinstance(d, dict):
            raise WireFormatError(f"{where}: expected a map")
        values: dict[str, Any] = {}
        for name, key, spec, default in _specs(cls):
            v = d.get(key)
            if spec.optional and v is None:
                values[name] = default() if callable(default) else default
            elif key not in d:
                raise WireFormatError(f"{where}: missing field {key!r}")
            else:
                values[name] = spec.load(v, f"{where}.{key}")
        rec = cls(**values)
        rec.check(where)
        return rec

    def check(self, where: str) -> None:
        """Checks across fields (after each field's own); raise WireFormatError."""


# ---------------------------------------------------------------- messages


class Message(Record):
    """Base: ``to_wire`` gives the msgpack map (with ``"v"``), ``from_wire`` validates one."""

    KIND: ClassVar[str] = ""
    MAX_BYTES: ClassVar[int] = MAX_PAYLOAD_BYTES

    def to_wire(self) -> dict[str, Any]:
        return {"v": VERSION, **self.to_map()}

    @classmethod
    def from_wire(cls: type[R], d: Mapping[str, Any]) -> R:
        return cls.from_map(d)


M = TypeVar("M", bound=Message)


@dataclass(frozen=True)
class CamSample(Message):
    """Header of a per-camera message: box, camera, capture time, sequence number."""

    box: BoxId
    cam: CamId
    t_ns: TimeNs
    seq: Seq


@dataclass(frozen=True)
class InstSample(Message):
    """Header of a per-instrument message: box, instrument, time, sequence number."""

    box: BoxId
    inst: InstId
    t_ns: TimeNs
    seq: Seq


@dataclass(frozen=True)
class BoxSample(Message):
    """Header of a per-box message: box, time, sequence number."""

    box: BoxId
    t_ns: TimeNs
    seq: Seq


@dataclass(frozen=True)
class MarkerDetection(Record):
    """One instrument's marker in one image: sub-pixel centroid, blob area and roundness."""

    inst: InstId
    uv_px: Annotated[np.ndarray, Vec(n=2)]
    area_px: Annotated[float, Float(lo=0.0)]
    roundness: Annotated[float, Float(lo=0.0, hi=1.0, optional=True)] = 1.0


@dataclass(frozen=True)
class Markers(CamSample):
    """Marker centroids seen by one camera in one frame (only the markers it found)."""

    KIND: ClassVar[str] = "markers"
    width_px: Annotated[int, Int(lo=1, hi=16384)]
    height_px: Annotated[int, Int(lo=1, hi=16384)]
    detections: Annotated[tuple[MarkerDetection, ...], Records(key="markers", of=MarkerDetection)]
    t_pub_ns: PubTimeNs = 0

    def check(self, where: str) -> None:
        w, h = self.width_px, self.height_px
        for i, m in enumerate(self.detections):
            uv = m.uv_px
            if not (-0.5 <= uv[0] <= w - 0.5 and -0.5 <= uv[1] <= h - 0.5):
                raise WireFormatError(
                    f"{where}.markers[{i}].uv_px = {list(uv)} lies outside the {w}x{h} image"
                )
            if m.area_px > w * h:
                raise WireFormatError(
                    f"{where}.markers[{i}].area_px = {m.area_px}: larger than the {w}x{h} image"
                )


@dataclass(frozen=True)
class Raw(InstSample):
    """Triangulated marker position (mm, box frame) with its covariance and evidence."""

    KIND: ClassVar[str] = "raw"
    p_mm: Position
    cov_mm2: Covariance
    residual_px: Annotated[float, Float(lo=0.0, hi=1e6)]
    cameras: Annotated[tuple[str, ...], Names(min_len=2, why="a triangulation needs >= 2 cameras")]
    method: Annotated[str, Str(choices=("lsq", "paper"))] = "lsq"
    t_obs_pub_ns: PubTimeNs = 0


@dataclass(frozen=True)
class Pose(InstSample):
    """Filtered instrument pose: tip, velocity, shaft direction (port -> tip) and status."""

    KIND: ClassVar[str] = "pose"
    p_mm: Position
    v_mm_s: Annotated[np.ndarray, Vec(lim=1e6)]
    cov_mm2: Covariance
    shaft_dir: Annotated[np.ndarray, Vec(lim=1.0 + 1e-6, unit=True)]
    status: Annotated[str, Str(choices=STATUSES)]
    t_obs_pub_ns: PubTimeNs = 0


@dataclass(frozen=True)
class Truth(Message):
    """Ground-truth tip position from the virtual box."""

    KIND: ClassVar[str] = "truth"
    box: BoxId
    inst: InstId
    t_ns: TimeNs
    p_mm: Position
    visible: Annotated[bool, Bool(optional=True)] = True


COMMANDS = ("", "cvs_timeout", "camera", "scope_roll", "assistant", "reset", "quit")


@dataclass(frozen=True)
class Input(InstSample):
    """Operator input for one instrument: tool choice, jaw, energy, and one-shot commands.

    ``command`` is one of ``COMMANDS``: ``cvs_timeout`` declares the Critical View of Safety,
    ``camera`` moves the laparoscope by ``camera_delta`` (yaw_deg, pitch_deg, zoom_mm),
    ``scope_roll`` turns its 30° optic by ``camera_delta[0]`` degrees, ``assistant`` asks the
    assistant to hold the fundus cephalad (or to let go).
    """

    KIND: ClassVar[str] = "input"
    tool: Annotated[str, Str(choices=TOOLS)] = "grasper"
    jaw_closed: Flag = False
    energy: Flag = False
    command: Annotated[str, Str(choices=COMMANDS, optional=True)] = ""
    camera_delta: Annotated[
        tuple[float, float, float], Vec(lim=1e3, as_tuple=True, optional=True)
    ] = (0.0, 0.0, 0.0)


SEVERITIES = ("info", "minor", "major", "critical")
EVENT_KINDS = ("step", "criterion", "error", "info", "report")


@dataclass(frozen=True)
class SimEvent(BoxSample):
    """A task-model event: a step done, a CVS criterion met or lost, an error."""

    KIND: ClassVar[str] = "sim/event"
    sim_time_s: SimTimeS
    kind: Annotated[str, Str(choices=EVENT_KINDS)]
    name: Text
    severity: Annotated[str, Str(choices=SEVERITIES)] = "info"
    message: Annotated[str, Str(optional=True)] = ""
    inst: Annotated[str, Str(optional=True)] = ""


@dataclass(frozen=True)
class ToolState(Record):
    tool: Annotated[str, Str(choices=TOOLS)]
    tip_mm: Position
    jaw_closed: Flag
    energy: Flag
    grasping: Flag


@dataclass(frozen=True)
class SimState(BoxSample):
    """Simulator snapshot: CVS criteria, progress, score and the tools (patient frame, mm)."""

    KIND: ClassVar[str] = "sim/state"
    sim_time_s: SimTimeS
    phase: Text
    criteria: Annotated[dict[str, bool], ScalarMap(kind=bool)]
    score: Annotated[float, Float(lo=-1e6, hi=1e6)]
    n_errors: Annotated[int, Int(hi=10**6)]
    n_critical: Annotated[int, Int(hi=10**6)]
    tools: Annotated[dict[str, ToolState], RecordMap(of=ToolState)] = field(default_factory=dict)
    metrics: Annotated[dict[str, float], ScalarMap(kind=float)] = field(default_factory=dict)


@dataclass(frozen=True)
class BoxConfig(Message):
    """Reply of the ``config/box`` queryable: the box file as TOML text."""

    KIND: ClassVar[str] = "config/box"
    MAX_BYTES: ClassVar[int] = MAX_BOX_PAYLOAD_BYTES
    box: BoxId
    toml: Annotated[str, Str(max_len=MAX_BOX_PAYLOAD_BYTES)]


@dataclass(frozen=True)
class Stats(Message):
    """Reply of a node's ``stats`` queryable: who it is and how it is doing."""

    KIND: ClassVar[str] = "stats"
    box: BoxId
    service: Annotated[str, Str(name=True)]
    node_id: Text
    host: Text
    pid: Annotated[int, Int()]
    started_ns: TimeNs
    counters: Annotated[dict[str, int], ScalarMap(kind=int)]
    rates_hz: Annotated[dict[str, float], ScalarMap(kind=float)]
    last_error: Annotated[str, Str(optional=True)] = ""
    details: Annotated[dict[str, str], ScalarMap(kind=str)] = field(default_factory=dict)


@dataclass(frozen=True)
class ClockQuery(Message):
    """Payload of a ``clock`` query: the client's send time ``t1_ns`` (its own clock)."""

    KIND: ClassVar[str] = "clock"
    t1_ns: TimeNs


@dataclass(frozen=True)
class ClockReply(Message):
    """Reply of the ``clock`` queryable: ``t1_ns`` echoed, receive ``t2_ns`` and reply ``t3_ns``
    on the router host's clock (``portcas.clock``)."""

    KIND: ClassVar[str] = "clock"
    t1_ns: TimeNs
    t2_ns: TimeNs
    t3_ns: TimeNs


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
    return msg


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

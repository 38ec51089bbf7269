"""The box file: cameras, instruments, workspace and the box-to-patient mapping.

A box file is TOML. ``load_box(None)`` gives the default box (``portcas/data/default_box.toml``,
the paper's layout). Every problem raises ``ConfigError`` naming the file, the field, the value and
the fix, e.g. ``box.toml: cameras[2].intrinsics.fov_deg = 0; expected 1-179 degrees``.

Schema (units in the names)::

    [box]        id, name, sync_capture (true: every virtual camera ticks on one shared frame
                 clock, the ideal scenario; real phones are free-running: false)
    [[cameras]]  id, fps
      [cameras.capture]     phase_ms, exposure_ms, readout_ms (rolling shutter, top row to
                            bottom), clock_offset_ms, clock_drift_ppm, jpeg_quality (0 = none),
                            exposure_drift, white_balance_drift, flashlight, flashlight_offset_mm,
                            flashlight_power; all optional (see ``portcas.capture``)
      [cameras.intrinsics]  model = "pinhole": width_px, height_px, and fov_deg or
                                   fx_px, fy_px, cx_px, cy_px, dist = [k1, k2, p1, p2, k3]
                            model = "ocamcalib": file = "calib_results.txt" (relative to the
                                   box file), or inline ss, invpol, center_row_px,
                                   center_col_px, affine_cde, width_px, height_px
      [cameras.pose]        one of: sphere = {centre_mm, radius_mm, polar_deg, azimuth_deg}
                                    position_mm + look_at_mm [+ up]
                                    position_mm + R_box_from_cam (3x3, camera -> box)
    [[instruments]] name, port_mm, marker_diameter_mm, marker_rgb,
                    marker_hsv_low, marker_hsv_high (OpenCV HSV, hue 0-179; low hue > high hue
                    means the range wraps through 0, as red does)
    [workspace]  min_mm, max_mm
    [patient]    scale, offset_mm, rotation_deg (box frame -> simulator patient frame)
"""

from __future__ import annotations

import math
import re
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import tomli_w
import tomllib

from portcas.camera import (
    Camera,
    CameraModel,
    CameraPose,
    FloatArray,
    OCamCalibModel,
    PinholeModel,
    load_ocamcalib,
    look_at_rotation,
)
from portcas.capture import CaptureSettings
from portcas.errors import ConfigError, read_text

_T = TypeVar("_T")

__all__ = [
    "SCENARIOS",
    "Box",
    "Instrument",
    "PatientMapping",
    "Workspace",
    "add_scenario_arguments",
    "box_from_args",
    "box_to_dict",
    "default_box_path",
    "dump_box",
    "ideal_box_path",
    "load_box",
    "loads_box",
    "override_capture",
    "parse_box",
    "scenario_box",
    "write_box",
]

_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


@dataclass(frozen=True)
class Instrument:
    """One tracked instrument: marker colour and the port (remote centre of motion)."""

    name: str
    port_mm: FloatArray
    marker_diameter_mm: float
    marker_rgb: tuple[int, int, int]
    marker_hsv_low: tuple[int, int, int]
    marker_hsv_high: tuple[int, int, int]

    @property
    def hue_wraps(self) -> bool:
        return self.marker_hsv_low[0] > self.marker_hsv_high[0]


@dataclass(frozen=True)
class Workspace:
    min_mm: FloatArray
    max_mm: FloatArray

    @property
    def centre_mm(self) -> FloatArray:
        return (self.min_mm + self.max_mm) / 2.0

    def contains(self, p_mm: FloatArray, margin_mm: float = 0.0) -> np.ndarray:
        p = np.atleast_2d(p_mm)
        lo = self.min_mm - margin_mm
        hi = self.max_mm + margin_mm
        return np.all((p >= lo) & (p <= hi), axis=1)  # type: ignore[no-any-return]


@dataclass(frozen=True)
class PatientMapping:
    """Box frame -> patient frame: ``p_patient = scale * R @ p_box + offset``."""

    scale: float = 1.0
    offset_mm: FloatArray = field(default_factory=lambda: np.zeros(3))
    rotation_deg: FloatArray = field(default_factory=lambda: np.zeros(3))

    @property
    def R_patient_from_box(self) -> FloatArray:
        rx, ry, rz = np.radians(self.rotation_deg)
        cx, sx, cy, sy, cz, sz = (
            np.cos(rx),
            np.sin(rx),
            np.cos(ry),
            np.sin(ry),
            np.cos(rz),
            np.sin(rz),
        )
        Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        return Rz @ Ry @ Rx  # type: ignore[no-any-return]

    def to_patient(self, p_box_mm: FloatArray) -> FloatArray:
        p = np.asarray(p_box_mm, dtype=np.float64)
        out: FloatArray = self.scale * p @ self.R_patient_from_box.T + self.offset_mm
        return out


@dataclass(frozen=True)
class Box:
    """A whole box: what every service needs to know about the hardware."""

    id: str
    name: str
    cameras: tuple[Camera, ...]
    instruments: tuple[Instrument, ...]
    workspace: Workspace
    patient: PatientMapping = field(default_factory=PatientMapping)
    sync_capture: bool = False
    source: str = "<memory>"

    def camera(self, camera_id: str) -> Camera:
        return self._named("camera", camera_id, {c.id: c for c in self.cameras})

    def instrument(self, name: str) -> Instrument:
        return self._named("instrument", name, {i.name: i for i in self.instruments})

    def _named(self, kind: str, name: str, by_name: Mapping[str, _T]) -> _T:
        if name not in by_name:
            known = ", ".join(by_name)
            raise ConfigError(f"{self.source}: no {kind} {name!r}; the box has {known}")
        return by_name[name]

    @property
    def camera_ids(self) -> tuple[str, ...]:
        return tuple(c.id for c in self.cameras)

    @property
    def instrument_names(self) -> tuple[str, ...]:
        return tuple(i.name for i in self.instruments)

    def with_cameras(self, cameras: Sequence[Camera]) -> Box:
        return Box(
            self.id,
            self.name,
            tuple(cameras),
            self.instruments,
            self.workspace,
            self.patient,
            self.sync_capture,
            self.source,
        )


def default_box_path() -> Path:
    return Path(str(resources.files("portcas") / "data" / "default_box.toml"))


def ideal_box_path() -> Path:
    """The ``ideal`` scenario: the default box with synchronised, instantaneous, perfect cameras."""
    return Path(str(resources.files("portcas") / "data" / "ideal_box.toml"))


_CAPTURE_FIELDS = {
    "phase_ms",
    "exposure_ms",
    "readout_ms",
    "clock_offset_ms",
    "clock_drift_ppm",
    "jpeg_quality",
    "exposure_drift",
    "white_balance_drift",
    "flashlight",
    "flashlight_offset_mm",
    "flashlight_power",
}


def _parse_capture(f: _Fields | None, fps: float) -> CaptureSettings:
    if f is None:
        return CaptureSettings()
    f.unknown(_CAPTURE_FIELDS)
    period_ms = 1e3 / fps
    exposure = f.number("exposure_ms", 0.0, 1000.0, default=0.0)
    if exposure > period_ms:
        raise f.fail("exposure_ms", exposure, f"at most one frame period ({period_ms:.2f} ms)")
    readout = f.number("readout_ms", 0.0, 1000.0, default=0.0)
    if readout > period_ms:
        raise f.fail(
            "readout_ms", readout, f"at most one frame period ({period_ms:.2f} ms at {fps:g} fps)"
        )
    off = f.vector("flashlight_offset_mm", 3, -500.0, 500.0, default=(15.0, 0.0, 0.0))
    return CaptureSettings(
        phase_ms=f.number("phase_ms", -1e4, 1e4, default=0.0),
        exposure_ms=exposure,
        readout_ms=readout,
        clock_offset_ms=f.number("clock_offset_ms", -1e7, 1e7, default=0.0),
        clock_drift_ppm=f.number("clock_drift_ppm", -1e4, 1e4, default=0.0),
        jpeg_quality=f.integer("jpeg_quality", 0, 100, default=0),
        exposure_drift=f.number("exposure_drift", 0.0, 0.9, default=0.0),
        white_balance_drift=f.number("white_balance_drift", 0.0, 0.9, default=0.0),
        flashlight=f.boolean("flashlight", False),
        flashlight_offset_mm=(float(off[0]), float(off[1]), float(off[2])),
        flashlight_power=f.number("flashlight_power", 0.0, 100.0, default=1.0),
    )


def capture_to_dict(c: CaptureSettings) -> dict[str, Any]:
    return {
        "phase_ms": c.phase_ms,
        "exposure_ms": c.exposure_ms,
        "readout_ms": c.readout_ms,
        "clock_offset_ms": c.clock_offset_ms,
        "clock_drift_ppm": c.clock_drift_ppm,
        "jpeg_quality": c.jpeg_quality,
        "exposure_drift": c.exposure_drift,
        "white_balance_drift": c.white_balance_drift,
        "flashlight": c.flashlight,
        "flashlight_offset_mm": list(c.flashlight_offset_mm),
        "flashlight_power": c.flashlight_power,
    }


class _Fields:
    """Typed access to one TOML table with errors that name the field path."""

    def __init__(self, table: Any, where: str, source: str) -> None:
        if not isinstance(table, Mapping):
            raise ConfigError(f"{source}: {where} must be a table; got {type(table).__name__}")
        self.t = table
        self.where = where
        self.source = source

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, value: object, expected: str) -> ConfigError:
        return ConfigError(f"{self.source}: {self._name(key)} = {value!r}; expected {expected}")

    def has(self, key: str) -> bool:
        return key in self.t

    def number(self, key: str, lo: float, hi: float, default: float | None = None) -> float:
        if key not in self.t:
            if default is None:
                raise ConfigError(
                    f"{self.source}: {self._name(key)} is missing; add a number in {lo}-{hi}"
                )
            return default
        v = self.t[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(key, v, f"a number in {lo}-{hi}")
        if not lo <= v <= hi:
            raise self.fail(key, v, f"{lo}-{hi}")
        return float(v)

    def integer(self, key: str, lo: int, hi: int, default: int | None = None) -> int:
        if key not in self.t and default is not None:
            return default
        v = self.t.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise self.fail(key, v, f"an integer in {lo}-{hi}")
        return int(v)

    def text(
        self, key: str, default: str | None = None, pattern: re.Pattern[str] | None = None
    ) -> str:
        if key not in self.t and default is not None:
            return default
        v = self.t.get(key)
        if not isinstance(v, str) or not v:
            raise self.fail(key, v, "a non-empty string")
        if pattern is not None and not pattern.match(v):
            raise self.fail(key, v, "letters, digits, '-' or '_' (at most 32)")
        return v

    def boolean(self, key: str, default: bool) -> bool:
        v = self.t.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(key, v, "true or false")
        return v

    def vector(
        self,
        key: str,
        n: int,
        lo: float = -1e6,
        hi: float = 1e6,
        default: Sequence[float] | None = None,
    ) -> FloatArray:
        if key not in self.t and default is not None:
            return np.asarray(default, dtype=np.float64)
        v = self.t.get(key)
        ok = (
            isinstance(v, list)
            and len(v) == n
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
        )
        if not ok or not all(math.isfinite(x) and lo <= x <= hi for x in v):  # type: ignore[union-attr]
            raise self.fail(key, v, f"a list of {n} numbers in {lo}-{hi}")
        return np.asarray(v, dtype=np.float64)

    def matrix(self, key: str) -> FloatArray:
        v = self.t.get(key)
        try:
            m = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(key, v, "a 3x3 list of numbers") from None
        if m.shape != (3, 3) or not np.all(np.isfinite(m)):
            raise self.fail(key, v, "a 3x3 list of numbers")
        return m

    def sub(self, key: str, optional: bool = False) -> _Fields | None:
        if key not in self.t:
            if optional:
                return None
            raise ConfigError(f"{self.source}: [{self._name(key)}] is missing")
        return _Fields(self.t[key], self._name(key), self.source)

    def unknown(self, allowed: set[str]) -> None:
        extra = sorted(set(self.t) - allowed)
        if extra:
            raise ConfigError(
                f"{self.source}: {self.where or 'top level'} has unknown field(s) {extra}; "
                f"allowed: {sorted(allowed)}"
            )


def _parse_intrinsics(f: _Fields, base_dir: Path | None) -> CameraModel:
    model = f.text("model")
    if model == "pinhole":
        f.unknown(
            {
                "model",
                "width_px",
                "height_px",
                "fov_deg",
                "fx_px",
                "fy_px",
                "cx_px",
                "cy_px",
                "dist",
            }
        )
        w = f.integer("width_px", 16, 16384)
        h = f.integer("height_px", 16, 16384)
        if f.has("fov_deg"):
            return PinholeModel.from_fov(w, h, f.number("fov_deg", 1.0, 179.0))
        dist = f.t.get("dist", [])
        if (
            not isinstance(dist, list)
            or len(dist) > 8
            or not all(isinstance(x, int | float) and math.isfinite(x) for x in dist)
        ):
            raise f.fail("dist", dist, "a list of up to 8 numbers (k1, k2, p1, p2, k3, ...)")
        return PinholeModel(
            w,
            h,
            f.number("fx_px", 1.0, 1e6),
            f.number("fy_px", 1.0, 1e6),
            f.number("cx_px", -w, 2 * w),
            f.number("cy_px", -h, 2 * h),
            tuple(float(x) for x in dist),
        )
    if model == "ocamcalib":
        if f.has("file"):
            rel = Path(f.text("file"))
            path = rel if rel.is_absolute() or base_dir is None else base_dir / rel
            if not path.exists():
                raise ConfigError(
                    f"{f.source}: {f.where}.file = {str(rel)!r}: {path} does not exist"
                )
            return load_ocamcalib(path)
        f.unknown(
            {
                "model",
                "width_px",
                "height_px",
                "ss",
                "invpol",
                "center_row_px",
                "center_col_px",
                "affine_cde",
            }
        )
        ss = f.t.get("ss")
        if not isinstance(ss, list) or len(ss) < 2:
            raise f.fail("ss", ss, "a list of polynomial coefficients a0, a1, a2, ...")
        invpol = f.t.get("invpol", [])
        cde = f.vector("affine_cde", 3, default=(1.0, 0.0, 0.0))
        w = f.integer("width_px", 16, 16384)
        h = f.integer("height_px", 16, 16384)
        return OCamCalibModel(
            w,
            h,
            tuple(float(x) for x in ss),
            tuple(float(x) for x in invpol),
            f.number("center_row_px", -h, 2 * h),
            f.number("center_col_px", -w, 2 * w),
            float(cde[0]),
            float(cde[1]),
            float(cde[2]),
        )
    raise f.fail("model", model, '"pinhole" or "ocamcalib"')


def _parse_pose(f: _Fields) -> CameraPose:
    f.unknown({"sphere", "position_mm", "look_at_mm", "up", "R_box_from_cam"})
    up = f.vector("up", 3, default=(0.0, 0.0, 1.0))
    sphere = f.sub("sphere", optional=True)
    if sphere is not None:
        centre = sphere.vector("centre_mm", 3)
        radius = sphere.number("radius_mm", 1.0, 1e4)
        polar = math.radians(sphere.number("polar_deg", 0.0, 180.0))
        azim = math.radians(sphere.number("azimuth_deg", -360.0, 360.0))
        pos = centre + radius * np.array(
            [math.sin(polar) * math.cos(azim), math.sin(polar) * math.sin(azim), math.cos(polar)]
        )
        return CameraPose(look_at_rotation(pos, centre, up), pos)
    pos = f.vector("position_mm", 3)
    if f.has("R_box_from_cam"):
        R = f.matrix("R_box_from_cam")
        try:
            return CameraPose(R, pos)
        except ConfigError as exc:
            raise ConfigError(f"{f.source}: {f.where}.R_box_from_cam: {exc}") from None
    if f.has("look_at_mm"):
        return CameraPose(look_at_rotation(pos, f.vector("look_at_mm", 3), up), pos)
    raise ConfigError(
        f"{f.source}: {f.where} needs a sphere table, look_at_mm or R_box_from_cam besides "
        "position_mm"
    )


def _hsv(f: _Fields, key: str) -> tuple[int, int, int]:
    v = f.vector(key, 3, 0.0, 255.0)
    if v[0] > 179:
        raise f.fail(key, list(v), "OpenCV HSV: hue 0-179, saturation and value 0-255")
    return (int(v[0]), int(v[1]), int(v[2]))


def _tables(data: Mapping[str, Any], key: str, source: str, hint: str) -> list[_Fields]:
    """The document's ``[[key]]`` tables; none at all is an error that ends with ``hint``."""
    raw = data.get(key)
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"{source}: [[{key}]] is missing; {hint}")
    return [_Fields(r, f"{key}[{i}]", source) for i, r in enumerate(raw)]


def parse_box(
    data: Mapping[str, Any], source: str = "<memory>", base_dir: Path | None = None
) -> Box:
    """Validate a parsed box document and build a ``Box``."""
    top = _Fields(data, "", source)
    top.unknown({"box", "cameras", "instruments", "workspace", "patient"})
    meta = top.sub("box")
    assert meta is not None
    meta.unknown({"id", "name", "sync_capture"})
    box_id = meta.text("id", pattern=_ID_RE)
    cameras: list[Camera] = []
    for cf in _tables(data, "cameras", source, "a box needs at least 2 cameras"):
        cf.unknown({"id", "fps", "intrinsics", "pose", "capture"})
        cam_id = cf.text("id", pattern=_ID_RE)
        if any(c.id == cam_id for c in cameras):
            raise cf.fail("id", cam_id, "a camera id used once only")
        intr = cf.sub("intrinsics")
        pose = cf.sub("pose")
        assert intr is not None and pose is not None
        fps = cf.number("fps", 1.0, 1000.0, default=30.0)
        cameras.append(
            Camera(
                cam_id,
                _parse_intrinsics(intr, base_dir),
                _parse_pose(pose),
                fps,
                capture=_parse_capture(cf.sub("capture", optional=True), fps),
            )
        )
    if len(cameras) < 2:
        raise ConfigError(f"{source}: only {len(cameras)} camera; triangulation needs at least 2")
    instruments: list[Instrument] = []
    for inf in _tables(data, "instruments", source, "add at least one instrument"):
        inf.unknown(
            {
                "name",
                "port_mm",
                "marker_diameter_mm",
                "marker_rgb",
                "marker_hsv_low",
                "marker_hsv_high",
            }
        )
        name = inf.text("name", pattern=_ID_RE)
        if any(x.name == name for x in instruments):
            raise inf.fail("name", name, "an instrument name used once only")
        rgb = inf.vector("marker_rgb", 3, 0.0, 255.0, default=(0, 200, 0))
        instruments.append(
            Instrument(
                name=name,
                port_mm=inf.vector("port_mm", 3),
                marker_diameter_mm=inf.number("marker_diameter_mm", 1.0, 50.0, default=8.0),
                marker_rgb=(int(rgb[0]), int(rgb[1]), int(rgb[2])),
                marker_hsv_low=_hsv(inf, "marker_hsv_low"),
                marker_hsv_high=_hsv(inf, "marker_hsv_high"),
            )
        )
    ws = top.sub("workspace")
    assert ws is not None
    ws.unknown({"min_mm", "max_mm"})
    ws_min, ws_max = ws.vector("min_mm", 3), ws.vector("max_mm", 3)
    if np.any(ws_min >= ws_max):
        raise ConfigError(
            f"{source}: workspace.min_mm {list(ws_min)} must be below max_mm {list(ws_max)}"
        )
    pat = top.sub("patient", optional=True)
    patient = PatientMapping()
    if pat is not None:
        pat.unknown({"scale", "offset_mm", "rotation_deg"})
        patient = PatientMapping(
            pat.number("scale", 0.01, 100.0, default=1.0),
            pat.vector("offset_mm", 3, default=(0.0, 0.0, 0.0)),
            pat.vector("rotation_deg", 3, -360.0, 360.0, default=(0.0, 0.0, 0.0)),
        )
    return Box(
        id=box_id,
        name=meta.text("name", default=box_id),
        cameras=tuple(cameras),
        instruments=tuple(instruments),
        workspace=Workspace(ws_min, ws_max),
        patient=patient,
        sync_capture=meta.boolean("sync_capture", False),
        source=source,
    )


def load_box(path: str | Path | None = None) -> Box:
    """Load and validate a box file; ``None`` loads the default box."""
    p = default_box_path() if path is None else Path(path)
    hint = "pass --box with an existing file, or omit it for the default box"
    return loads_box(read_text(p, "box file", hint=hint), str(p), p.parent)


def loads_box(text: str, source: str = "<memory>", base_dir: Path | None = None) -> Box:
    """Parse box-file TOML text (e.g. what the ``config/box`` queryable serves)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return parse_box(data, source, base_dir)


SCENARIOS = ("realistic", "ideal")


def scenario_box(
    scenario: str = "realistic", path: str | Path | None = None, capture: Sequence[str] = ()
) -> Box:
    """The box a command runs: ``path`` if given, else the scenario's built-in box, then the
    ``--capture`` overrides (see ``override_capture``).

    ``realistic`` (default) is the default box (free-running phones); ``ideal`` the same layout
    with synchronised, instantaneous, distortion-free cameras.
    """
    if scenario not in SCENARIOS:
        raise ConfigError(f"--scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")
    if path is not None:
        box = load_box(path)
    else:
        box = load_box(default_box_path() if scenario == "realistic" else ideal_box_path())
    return override_capture(box, capture)


def add_scenario_arguments(p: Any) -> None:
    """``--scenario`` and ``--capture`` (an ``argparse`` parser that already has ``--box``)."""
    p.add_argument(
        "--scenario",
        choices=SCENARIOS,
        default="realistic",
        help="built-in box when --box is not given: realistic phones (default) or ideal cameras",
    )
    p.add_argument(
        "--capture",
        action="append",
        default=[],
        metavar="[CAM.]FIELD=VALUE",
        help="override a [cameras.capture] setting (or fps), e.g. readout_ms=16 or "
        "cam1.clock_offset_ms=40; repeatable",
    )


def add_trajectory_arguments(p: Any, what: str) -> None:
    """``--trajectory`` and ``--epoch-ns``: the virtual box and every virtual camera source are
    given the same two (``portcas launch`` does) so that they move the same instruments."""
    p.add_argument(
        "--trajectory",
        default="grid",
        metavar="SPEC",
        help=f"{what}: grid (default), reach[:seed=N], circle, static or file:PATH",
    )
    p.add_argument(
        "--epoch-ns",
        type=int,
        default=0,
        metavar="N",
        help="trajectory time zero in ns since the Unix epoch (default 0); files: t_ns of frame 0",
    )


def box_from_args(args: Any) -> Box:
    """The box of ``--box`` / ``--scenario`` / ``--capture`` (see ``scenario_box``)."""
    return scenario_box(
        getattr(args, "scenario", "realistic"),
        getattr(args, "box", None),
        getattr(args, "capture", None) or (),
    )


def override_capture(box: Box, items: Sequence[str]) -> Box:
    """Apply ``[CAM.]FIELD=VALUE`` capture overrides (``--capture``) to ``box``.

    ``FIELD`` is a ``[cameras.capture]`` field (or ``fps``); without ``CAM.`` it applies to every
    camera. ``VALUE`` is a TOML value (``16``, ``true``, ``[15, 0, 0]``). Validated exactly like
    the box file; errors name the option.
    """
    if not items:
        return box
    per_cam: dict[str, dict[str, Any]] = {c.id: {} for c in box.cameras}
    for item in items:
        key, sep, value = str(item).partition("=")
        key = key.strip()
        cam_id, dot, fname = key.rpartition(".")
        where = f"--capture {item!r}"
        if not sep or not fname:
            raise ConfigError(f"{where}: expected [CAM.]FIELD=VALUE, e.g. readout_ms=16")
        if fname not in _CAPTURE_FIELDS | {"fps"}:
            raise ConfigError(
                f"{where}: unknown field {fname!r}; allowed: {sorted(_CAPTURE_FIELDS | {'fps'})}"
            )
        if dot and cam_id not in per_cam:
            raise ConfigError(f"{where}: no camera {cam_id!r}; the box has {', '.join(per_cam)}")
        try:
            parsed = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            raise ConfigError(f"{where}: {value!r} is not a number, true/false or list") from None
        for cid in [cam_id] if dot else list(per_cam):
            per_cam[cid][fname] = parsed
    cams = []
    for cam in box.cameras:
        changes = per_cam[cam.id]
        if not changes:
            cams.append(cam)
            continue
        table = capture_to_dict(cam.capture)
        fps = changes.pop("fps", cam.fps)
        table.update(changes)
        fps_f = _Fields({"fps": fps}, f"--capture {cam.id}", "command line")
        fps_v = fps_f.number("fps", 1.0, 1000.0)
        f = _Fields(table, f"--capture {cam.id}", "command line")
        capture = _parse_capture(f, fps_v)
        cams.append(Camera(cam.id, cam.model, cam.pose, fps_v, dict(cam.extra), capture))
    return box.with_cameras(cams)


def box_to_dict(box: Box) -> dict[str, Any]:
    """Canonical, self-contained form: explicit intrinsics and ``R_box_from_cam`` poses."""
    return {
        "box": {"id": box.id, "name": box.name, "sync_capture": box.sync_capture},
        "cameras": [
            {
                "id": c.id,
                "fps": c.fps,
                "capture": capture_to_dict(c.capture),
                "intrinsics": c.model.to_dict(),
                "pose": {
                    "position_mm": [float(x) for x in c.pose.position_mm],
                    "R_box_from_cam": [[float(x) for x in row] for row in c.pose.R_box_from_cam],
                },
            }
            for c in box.cameras
        ],
        "instruments": [
            {
                "name": i.name,
                "port_mm": [float(x) for x in i.port_mm],
                "marker_diameter_mm": i.marker_diameter_mm,
                "marker_rgb": list(i.marker_rgb),
                "marker_hsv_low": list(i.marker_hsv_low),
                "marker_hsv_high": list(i.marker_hsv_high),
            }
            for i in box.instruments
        ],
        "workspace": {
            "min_mm": [float(x) for x in box.workspace.min_mm],
            "max_mm": [float(x) for x in box.workspace.max_mm],
        },
        "patient": {
            "scale": box.patient.scale,
            "offset_mm": [float(x) for x in box.patient.offset_mm],
            "rotation_deg": [float(x) for x in box.patient.rotation_deg],
        },
    }


def dump_box(box: Box) -> str:
    """TOML text of ``box`` that ``loads_box`` reads back to an equal box."""
    return tomli_w.dumps(box_to_dict(box))


def write_box(box: Box, path: str | Path, backup: bool = True) -> Path | None:
    """Write ``box`` to ``path``; an existing file is kept as ``<name>.bak-<n>``. Returns the backup."""
    p = Path(path)
    text = "# PortCAS box file (written by portcas)\n" + dump_box(box)
    loads_box(text, str(p))  # never write a file we could not read back
    saved: Path | None = None
    if backup and p.exists():
        n = 1
        while p.with_name(f"{p.name}.bak-{n}").exists():
            n += 1
        saved = p.with_name(f"{p.name}.bak-{n}")
        shutil.copy2(p, saved)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(p)
    return saved

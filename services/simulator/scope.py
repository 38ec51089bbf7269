"""The laparoscope: a 30° scope through an umbilical port, pivoting there (pure numpy).

Patient frame, millimetres (x patient's left, y cephalad, z anterior). The shaft runs from the
umbilical port through the abdominal wall; the port is the pivot, so the scope moves only as a
real one can:

* ``pan`` / ``tilt`` swing the shaft about the port (yaw about the patient's z, pitch about the
  shaft's horizontal axis);
* ``zoom`` slides the tip along the shaft (insertion depth);
* ``roll`` turns the 30° optic about the shaft while the camera head keeps the horizon (the
  image's up stays the patient's anterior-cephalad), which is how a surgeon looks around a
  structure with an angled scope.

The default pose is the standard four-port LC view: the scope enters at the umbilicus looking
cephalad, the 30° optic angled down onto the hepatocystic triangle, so the patient's right is on
the screen's left and the liver at the top.

A virtual assistant can hold the fundus cephalad over the liver (``Assistant``); the simulator
applies it as an anchor at a fixed point.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

ANGLE_DEG = 30.0  # the optic's angle from the shaft axis
PORT_OFFSET_MM = (0.0, -170.0, 45.0)  # umbilicus from the target: caudal, anterior, below the
# working ports' shafts (measured: higher, the left shaft crosses the lens)
VIEW_DISTANCE_MM = 85.0  # default tip-to-target distance along the view axis
FOV_DEG = 70.0  # vertical field of view of the image (a 0°/30° HD laparoscope shows ~70-80°)


def _unit(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=np.float64) / max(float(np.linalg.norm(v)), 1e-12)


def _rotate(v: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation of ``v`` about unit ``axis``."""
    k = _unit(axis)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return v * c + np.cross(k, v) * s + k * (k @ v) * (1 - c)  # type: ignore[no-any-return]


class CameraOptics:
    """What a camera derives from where it looks: its right axis, the point it aims at and the
    pixel projection. Subclasses give ``tip_mm``, unit ``view_dir`` and image-up ``up_dir`` (as
    fields or properties) and the vertical field of view ``fov_deg``."""

    if TYPE_CHECKING:

        @property
        def tip_mm(self) -> np.ndarray: ...
        @property
        def view_dir(self) -> np.ndarray: ...
        @property
        def up_dir(self) -> np.ndarray: ...

        fov_deg: float

    @property
    def right_dir(self) -> np.ndarray:
        return _unit(np.cross(self.view_dir, self.up_dir))

    def look_at_mm(self, distance_mm: float = VIEW_DISTANCE_MM) -> np.ndarray:
        return self.tip_mm + distance_mm * self.view_dir  # type: ignore[no-any-return]

    def project(
        self, p_mm: np.ndarray, width_px: int, height_px: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) (x right, y down) of points (N, 3) and their depth (N,) mm."""
        p = np.atleast_2d(np.asarray(p_mm, dtype=np.float64)) - self.tip_mm
        z = p @ self.view_dir
        x = p @ self.right_dir
        y = p @ self.up_dir
        f = 0.5 * height_px / np.tan(np.radians(self.fov_deg) / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            px = np.stack([width_px / 2 + f * x / z, height_px / 2 - f * y / z], axis=1)
        return px, z


@dataclass
class Laparoscope(CameraOptics):
    """A 30° laparoscope pivoting at ``port_mm``.

    State: shaft yaw / pitch (deg, about the port), insertion ``depth_mm`` (port -> tip), optic
    ``roll_deg`` (0 = the 30° view angled towards the patient's posterior, i.e. down onto the
    hilum), ``fov_deg``.
    """

    port_mm: np.ndarray
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    depth_mm: float = 100.0
    roll_deg: float = 0.0
    fov_deg: float = FOV_DEG
    angle_deg: float = ANGLE_DEG
    min_depth_mm: float = 20.0
    max_depth_mm: float = 260.0
    home: tuple[float, float, float, float] = field(default=(0.0, 0.0, 100.0, 0.0))

    @classmethod
    def aimed_at(
        cls,
        target_mm: np.ndarray,
        port_mm: np.ndarray | None = None,
        view_distance_mm: float = VIEW_DISTANCE_MM,
    ) -> Laparoscope:
        """The scope in its umbilical port with the 30° view axis through ``target_mm``.

        Triangle port - tip - target: the angle at the tip is 180° - 30°, so with the view
        distance D and the port-target distance L the insertion depth is
        d = -D cos30 + sqrt(L² - D² sin²30), and the shaft points sin⁻¹(D sin30 / L) above the
        port-to-target line.
        """
        target = np.asarray(target_mm, dtype=np.float64)
        port = target + PORT_OFFSET_MM if port_mm is None else np.asarray(port_mm, float)
        u = target - port
        length = float(np.linalg.norm(u))
        a = np.radians(ANGLE_DEG)
        dist = min(view_distance_mm, 0.9 * length)
        depth = -dist * np.cos(a) + np.sqrt(length**2 - (dist * np.sin(a)) ** 2)
        above = np.arcsin(dist * np.sin(np.pi - a) / length)
        yaw = np.degrees(np.arctan2(-u[0], u[1]))  # 0 = cephalad (+y), positive towards -x
        pitch = np.degrees(np.arctan2(u[2], np.hypot(u[0], u[1]))) + np.degrees(above)
        scope = cls(port, float(yaw), float(pitch), float(depth), 0.0)
        scope.home = (scope.yaw_deg, scope.pitch_deg, scope.depth_mm, scope.roll_deg)
        return scope

    @classmethod
    def standard_view(cls, anatomy: object) -> Laparoscope:
        """The start-of-case view: the hepatocystic triangle and the whole gallbladder bed in the
        field (the hook's work stays in view), from the umbilical port."""
        target = np.asarray(anatomy.view_target_mm, dtype=np.float64)  # type: ignore[attr-defined]
        shape = anatomy.gallbladder.shape  # type: ignore[attr-defined]
        body = shape.point(np.array([0.5]), np.array([0.0]))[0]
        aim = 0.65 * target + 0.35 * body
        port = getattr(anatomy, "scope_port_mm", None)
        return cls.aimed_at(aim, None if port is None else port, view_distance_mm=105.0)

    # ---------------------------------------------------------------- geometry
    @property
    def shaft_dir(self) -> np.ndarray:
        """Unit vector from the port into the abdomen."""
        y, p = np.radians(self.yaw_deg), np.radians(self.pitch_deg)
        return np.array([-np.sin(y) * np.cos(p), np.cos(y) * np.cos(p), np.sin(p)])

    @property
    def tip_mm(self) -> np.ndarray:
        return self.port_mm + self.depth_mm * self.shaft_dir  # type: ignore[no-any-return]

    @property
    def view_dir(self) -> np.ndarray:
        """Unit view axis: the shaft tilted by the optic angle, turned by the roll."""
        s = self.shaft_dir
        horizontal = np.cross(s, [0.0, 0.0, 1.0])
        if np.linalg.norm(horizontal) < 1e-6:
            horizontal = np.array([1.0, 0.0, 0.0])
        down = _unit(np.cross(horizontal, s))  # perpendicular to the shaft, towards -z
        down = -down if down[2] > 0 else down
        tilt_axis = _unit(np.cross(s, down))
        v = _rotate(s, tilt_axis, np.radians(self.angle_deg))
        return _unit(_rotate(v, s, np.radians(self.roll_deg)))

    @property
    def up_dir(self) -> np.ndarray:
        """Image up: the patient's anterior (z) made perpendicular to the view (horizon kept)."""
        v = self.view_dir
        up = np.array([0.0, 0.0, 1.0]) - v[2] * v
        if np.linalg.norm(up) < 1e-6:
            up = np.array([0.0, 1.0, 0.0]) - v[1] * v
        return _unit(up)

    def frame_axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(tip, right, up, view) for this pose, computed once (the renderer's per-frame call)."""
        v = self.view_dir
        up = np.array([0.0, 0.0, 1.0]) - v[2] * v
        if np.linalg.norm(up) < 1e-6:
            up = np.array([0.0, 1.0, 0.0]) - v[1] * v
        up = _unit(up)
        return self.tip_mm, _unit(np.cross(v, up)), up, v

    # ---------------------------------------------------------------- moves
    def move(
        self,
        pan_deg: float = 0.0,
        tilt_deg: float = 0.0,
        zoom_mm: float = 0.0,
        roll_deg: float = 0.0,
    ) -> None:
        """Pan / tilt about the port, zoom (insert) along the shaft, roll the angled optic."""
        self.yaw_deg = float(np.clip(self.yaw_deg + pan_deg, -70.0, 70.0))
        self.pitch_deg = float(np.clip(self.pitch_deg + tilt_deg, -75.0, 30.0))
        self.depth_mm = float(
            np.clip(self.depth_mm + zoom_mm, self.min_depth_mm, self.max_depth_mm)
        )
        self.roll_deg = (self.roll_deg + roll_deg + 180.0) % 360.0 - 180.0

    def reset(self) -> None:
        self.yaw_deg, self.pitch_deg, self.depth_mm, self.roll_deg = self.home


@dataclass
class Assistant:
    """The assistant's grasper on the fundus, held cephalad over the liver when asked."""

    holding: bool = False
    # Cephalad, over the liver, a little anterior; it rolls the liver's free border up off the
    # hilum (``Simulator._liver_edge_step``). Bounded by the expert's critical view (seed 1):
    # with the neck held, a longer lift draws the wall at the cystic artery's entry away from
    # the artery's end, which rides on the neck's displacement, and the photographs see one
    # structure entering ((0, 12, 18) and (0, 6, 9): normal; (0, 10, 4): low_parallel and
    # anterior_artery). 28 mm cephalad drove the fundus into the liver's old collider.
    lift_mm: tuple[float, float, float] = (0.0, 6.0, 2.0)

"""Render what one camera of the virtual box sees: markers, shafts, plywood, blur, noise, exposure.

Geometry goes through the same camera models the tracker uses (``Camera.model.pixel_to_ray`` and
``Camera.project_box``), so a rendered marker lands where the tracker's model says it should.

- Markers are matte spheres (diameter from the box, colour ``marker_rgb``, Lambert shading) centred
  on the instrument tip. Inside each marker's bounding box every pixel's ray is intersected with the
  sphere exactly, with analytic edge coverage, so the blob centroid is right to ~0.1 px (what is left
  is the true perspective offset between a sphere's silhouette centre and its projected centre).
- Shafts are cylinders (``shaft_diameter_mm``, dark metal grey with a highlight) from the port to
  just behind the tip. Away from markers they are filled polygons; inside a marker's box they are
  ray-traced with a depth test, so a shaft in front of a marker hides it.
- The background (ground board and walls of plywood, an optional distractor blob) is rendered once
  per camera, blurred, and stored as a small bank of noisy frames that the renderer cycles through;
  a frame costs one copy, a few polygons and a few small patches (~1-3 ms at 1280x720).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from portcas.box import Box
from portcas.camera import Camera, FloatArray, PinholeModel
from portcas.errors import ConfigError

__all__ = ["Distractor", "VirtualCamera", "parse_distractor"]

# uint8 BGR images (H, W, 3) and masks (H, W); OpenCV returns untyped arrays, so no dtype here.
U8Image = np.ndarray
F32 = np.ndarray  # float32 arrays

SHAFT_BGR = (72.0, 70.0, 68.0)  # dark metal grey
PLYWOOD_RGB = (206.0, 172.0, 124.0)
_POLY_SHIFT = 4  # sub-pixel bits for cv2 polygon vertices


@dataclass(frozen=True)
class Distractor:
    """A static blob of a marker colour in the background (robustness tests).

    ``shape`` is ``"disc"`` (radius ``size_px``) or ``"stripe"`` (width ``size_px``, length
    ``length_px``, rotated by ``angle_deg``), centred at ``uv_px``; ``rgb`` is its colour.
    """

    rgb: tuple[int, int, int]
    uv_px: tuple[float, float]
    shape: str = "disc"
    size_px: float = 18.0
    length_px: float = 320.0
    angle_deg: float = 25.0

    def __post_init__(self) -> None:
        if self.shape not in ("disc", "stripe"):
            raise ConfigError(f"distractor shape {self.shape!r}; expected 'disc' or 'stripe'")
        if not self.size_px > 0 or not self.length_px > 0:
            raise ConfigError("distractor size_px and length_px must be positive")


def parse_distractor(spec: str, box: Box, camera: Camera) -> Distractor:
    """``INST[:disc|stripe]``: a blob of instrument ``INST``'s colour, left of the image centre."""
    name, _, shape = spec.partition(":")
    inst = box.instrument(name)
    u = 0.22 * camera.width_px
    v = 0.7 * camera.height_px
    return Distractor(inst.marker_rgb, (u, v), shape or "disc")


@dataclass(frozen=True)
class _Sphere:
    c_cam_mm: NDArray[np.float64]
    r_mm: float
    bgr: NDArray[np.float64]
    bbox: tuple[int, int, int, int] | None  # x0, y0, x1, y1 (exclusive), clipped to the image


@dataclass(frozen=True)
class _Shaft:
    a_cam_mm: NDArray[np.float64]  # start (port side), clipped to the near plane
    b_cam_mm: NDArray[np.float64]  # end (just behind the tip)
    r_mm: float
    depth_mm: float
    left_px: NDArray[np.float64]  # (K, 2) silhouette edges
    right_px: NDArray[np.float64]
    bbox: tuple[int, int, int, int] | None
    # Shaded strips for the polygon fill: ((K, 2) edge, (K, 2) next edge, BGR colour) each.
    strips: tuple[tuple[NDArray[np.float64], NDArray[np.float64], tuple[float, float, float]], ...]


def _plywood(u_mm: FloatArray, v_mm: FloatArray, rng: np.random.Generator) -> FloatArray:
    """Brightness factor (~0.8-1.1) of a plywood veneer with grain running along ``u``."""
    p = rng.uniform(0, 2 * np.pi, size=6)
    warp = 4.0 * np.sin(u_mm / 41.0 + p[0]) + 2.0 * np.sin(u_mm / 13.0 + p[1])
    rings = np.sin(2 * np.pi * (v_mm + warp) / 7.5 + p[2])
    fine = np.sin(2 * np.pi * (v_mm + 0.5 * warp) / 1.3 + p[3])
    blotch = np.sin(u_mm / 57.0 + p[4]) * np.sin(v_mm / 33.0 + p[5])
    return 0.95 + 0.06 * rings + 0.02 * fine + 0.05 * blotch  # type: ignore[no-any-return]


class VirtualCamera:
    """Renderer for one camera of the virtual box.

    ``render(tips_box_mm)`` takes ``{instrument: (3,) tip in mm}`` (instruments left out are not
    drawn) and returns an ``(H, W, 3)`` uint8 BGR frame. ``noise_dn`` is the sensor noise standard
    deviation in digital numbers, ``blur_px`` the Gaussian blur sigma, ``exposure`` a gain on every
    surface's brightness (1.0 = nominal; saturates at 255).
    """

    _bg_scale = 1  # background grid step in pixels (subclasses may render it coarser)

    def __init__(
        self,
        camera: Camera,
        box: Box,
        seed: int = 0,
        noise_dn: float = 2.0,
        blur_px: float = 0.7,
        distractor: Distractor | None = None,
        exposure: float = 1.0,
        noise_frames: int = 6,
        shaft_diameter_mm: float = 5.0,
        light_dir_box: tuple[float, float, float] = (0.3, -0.4, 1.0),
    ) -> None:
        for name, value, lo, hi in (
            ("noise_dn", noise_dn, 0.0, 64.0),
            ("blur_px", blur_px, 0.0, 10.0),
            ("exposure", exposure, 0.01, 20.0),
            ("shaft_diameter_mm", shaft_diameter_mm, 0.1, 30.0),
        ):
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ConfigError(f"VirtualCamera: {name} = {value}; expected {lo}-{hi}")
        if noise_frames < 1:
            raise ConfigError(f"VirtualCamera: noise_frames = {noise_frames}; expected >= 1")
        self.camera = camera
        self.box = box
        self.noise_dn = float(noise_dn)
        self.blur_px = float(blur_px)
        self.exposure = float(exposure)
        self.shaft_r_mm = shaft_diameter_mm / 2.0
        self.distractor = distractor
        self.width_px = camera.width_px
        self.height_px = camera.height_px
        R = camera.pose.R_box_from_cam
        light = np.asarray(light_dir_box, dtype=np.float64)
        self._light_cam: FloatArray = np.asarray((light / np.linalg.norm(light)) @ R)  # box -> cam
        self._frame_index = 0
        rng = np.random.default_rng(seed)

        h, w = self.height_px, self.width_px
        # The background may be computed on a coarser grid and interpolated (its detail does not
        # matter to any marker); the per-pixel rays are only kept at full resolution.
        sc = self._bg_scale
        hs, ws = -(-h // sc), -(-w // sc)
        uu, vv = np.meshgrid(
            np.arange(ws, dtype=np.float64) * sc + (sc - 1) / 2.0,
            np.arange(hs, dtype=np.float64) * sc + (sc - 1) / 2.0,
        )
        uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
        rays = self._pixel_rays(uv)
        if sc == 1:
            self._rays_cam: F32 = rays.reshape(h, w, 3).astype(np.float32)
        bg = self._background(rays @ R.T, rng, (hs, ws))
        if sc > 1:
            bg = cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)
        if self.distractor is not None:
            self._draw_distractor(bg, self.distractor)
        self._bg_clean: U8Image = bg
        if self.blur_px > 0:
            bg_blur = cv2.GaussianBlur(self._bg_clean, (0, 0), self.blur_px)
        else:
            bg_blur = self._bg_clean.copy()
        self._bg_blur: U8Image = bg_blur
        # One noise field, a few rows taller than the image; frame k uses the rows from 5 k on, so
        # every pixel gets an independent value in each frame of the bank (and sampling is cheap).
        shift = 5
        field_ = rng.standard_normal((h + shift * noise_frames, w, 3), dtype=np.float32)
        field_ *= np.float32(self.noise_dn)
        base = bg_blur.astype(np.float32) + np.float32(0.5)
        self._noisy: list[U8Image] = []
        for k in range(noise_frames):
            noisy = base + field_[k * shift : k * shift + h]
            self._noisy.append(np.clip(noisy, 0, 255, out=noisy).astype(np.uint8))
        # Widest tangent of the image (corners), with room: beyond it nothing is drawn.
        corners = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
        cr = self._pixel_rays(corners)
        self._max_r2 = float(np.max((cr[:, 0] ** 2 + cr[:, 1] ** 2) / cr[:, 2] ** 2)) * 1.2**2
        self._margin_px = math.ceil(3.0 * self.blur_px) + 2
        if self.blur_px > 0:
            k = 2 * math.ceil(3.0 * self.blur_px) + 1
            self._blur_ksize: tuple[int, int] = (k, k)

    def _pixel_rays(self, uv_px: FloatArray) -> FloatArray:
        """(N, 3) unit rays of pixel centres: OpenCV's undistortion for pinhole lenses (fast, and
        independent of the tracker's own inverse), the camera model otherwise."""
        model = self.camera.model
        if not isinstance(model, PinholeModel) or not any(model.dist):
            return model.pixel_to_ray(uv_px)
        xy = cv2.undistortPoints(
            np.ascontiguousarray(uv_px, dtype=np.float64).reshape(-1, 1, 2),
            model.K,
            np.asarray(model.dist, dtype=np.float64),
            R=np.eye(3),
            P=np.eye(3),
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12),
        ).reshape(-1, 2)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        out: FloatArray = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        return out

    # ------------------------------------------------------------ background

    def _background(
        self, rays_box: FloatArray, rng: np.random.Generator, shape: tuple[int, int]
    ) -> U8Image:
        """Plywood ground board and walls as seen from this camera (uint8 BGR, exposure applied)."""
        o = self.camera.pose.position_mm
        ws = self.box.workspace
        half = float(max(np.max(np.abs(ws.min_mm[:2])), np.max(np.abs(ws.max_mm[:2])))) + 90.0
        half = max(half, float(np.max(np.abs(o[:2]))) + 25.0)
        d = rays_box
        t_best = np.full(len(d), np.inf)
        surface = np.zeros(len(d), dtype=np.int8)
        with np.errstate(divide="ignore", invalid="ignore"):
            candidates = [(0, (0.0 - o[2]) / d[:, 2])]  # ground z = 0
            for i, axis in enumerate((0, 0, 1, 1)):
                wall = half if i % 2 == 0 else -half
                candidates.append((1 + axis, (wall - o[axis]) / d[:, axis]))
        for sid, t in candidates:
            better = (t > 1e-6) & (t < t_best)
            t_best = np.where(better, t, t_best)
            surface = np.where(better, sid, surface).astype(np.int8)
        t_best = np.where(np.isfinite(t_best), t_best, 1e4)
        p = o + d * t_best[:, None]
        u_mm = np.where(surface == 0, p[:, 0], np.where(surface == 1, p[:, 1], p[:, 0]))
        v_mm = np.where(surface == 0, p[:, 1], p[:, 2])
        grain = _plywood(u_mm, v_mm, rng)
        shade = self._surface_light(p, surface, half)
        rgb = np.asarray(PLYWOOD_RGB) * (grain * shade)[:, None] * self.exposure
        bgr = rgb[:, ::-1].reshape(shape[0], shape[1], 3)
        img: U8Image = np.clip(bgr + 0.5, 0, 255).astype(np.uint8)
        return img

    def _surface_light(
        self, p_box_mm: FloatArray, surface: NDArray[np.int8], half_mm: float
    ) -> FloatArray:
        """Brightness factor of the board (surface 0) and walls (1: x walls, 2: y walls) at ``p``."""
        # Walls get less light than the board; a soft falloff towards the corners.
        out: FloatArray = np.where(surface == 0, 1.0, 0.78) * (
            1.0 - 0.12 * (np.hypot(p_box_mm[:, 0], p_box_mm[:, 1]) / half_mm)
        )
        return out

    def _draw_distractor(self, img: U8Image, dis: Distractor) -> None:
        bgr = tuple(float(min(255.0, c * self.exposure)) for c in dis.rgb[::-1])
        s = 1 << _POLY_SHIFT
        if dis.shape == "disc":
            centre = (round(dis.uv_px[0] * s), round(dis.uv_px[1] * s))
            cv2.circle(img, centre, round(dis.size_px * s), bgr, -1, cv2.LINE_AA, _POLY_SHIFT)
        else:
            rect = ((dis.uv_px[0], dis.uv_px[1]), (dis.length_px, dis.size_px), dis.angle_deg)
            pts = np.round(cv2.boxPoints(rect) * s).astype(np.int32)
            cv2.fillConvexPoly(img, pts, bgr, cv2.LINE_AA, _POLY_SHIFT)

    # ------------------------------------------------------------ geometry per frame

    def _clip_bbox(
        self, x0: float, y0: float, x1: float, y1: float
    ) -> tuple[int, int, int, int] | None:
        m = self._margin_px
        bx0 = max(0, math.floor(x0) - m)
        by0 = max(0, math.floor(y0) - m)
        bx1 = min(self.width_px, math.ceil(x1) + m + 1)
        by1 = min(self.height_px, math.ceil(y1) + m + 1)
        if bx0 >= bx1 or by0 >= by1:
            return None
        return bx0, by0, bx1, by1

    def _sphere(
        self, tip_box_mm: FloatArray, r_mm: float, rgb: tuple[int, int, int]
    ) -> _Sphere | None:
        c = self.camera.pose.cam_from_box(np.asarray(tip_box_mm, dtype=np.float64).reshape(1, 3))[0]
        d = float(np.linalg.norm(c))
        if d <= r_mm * 1.01:
            return None
        # Tangent circle of the viewing cone: its projection is the sphere's silhouette.
        n = c / d
        e1 = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        rho = r_mm * math.sqrt(1.0 - (r_mm / d) ** 2) * 1.05
        ring = c * (1.0 - (r_mm / d) ** 2) + rho * (
            np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
        )
        uv = self.camera.model.project(ring)
        bgr = np.asarray(rgb[::-1], dtype=np.float64) * self.exposure
        if not np.all(np.isfinite(uv)):
            return _Sphere(c, r_mm, bgr, None)
        bbox = self._clip_bbox(uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max())
        return _Sphere(c, r_mm, bgr, bbox)

    def _shaft(
        self, port_box_mm: FloatArray, tip_box_mm: FloatArray, marker_r_mm: float
    ) -> _Shaft | None:
        pose = self.camera.pose
        a = pose.cam_from_box(np.asarray(port_box_mm, dtype=np.float64).reshape(1, 3))[0]
        tip = pose.cam_from_box(np.asarray(tip_box_mm, dtype=np.float64).reshape(1, 3))[0]
        axis = tip - a
        length = float(np.linalg.norm(axis))
        if length < 1e-6:
            return None
        u = axis / length
        b = tip - u * marker_r_mm  # ends just behind the marker
        z_near = 5.0
        if a[2] < z_near and b[2] < z_near:
            return None
        if a[2] < z_near:
            a = a + (b - a) * ((z_near - a[2]) / (b[2] - a[2]))
        elif b[2] < z_near:
            b = b + (a - b) * ((z_near - b[2]) / (a[2] - b[2]))
        # A lens polynomial folds points far outside its field of view back into the image, so
        # only the part of the shaft within a little more than the field of view is drawn.
        fine = a + (b - a) * np.linspace(0.0, 1.0, 64)[:, None]
        r2 = (fine[:, 0] ** 2 + fine[:, 1] ** 2) / np.maximum(fine[:, 2], 1e-9) ** 2
        inside = np.flatnonzero(r2 <= self._max_r2)
        if not len(inside):
            return None
        a, b = fine[inside[0]], fine[inside[-1]]
        s = np.linspace(0.0, 1.0, 12)[:, None]
        pts = a + (b - a) * s
        view = pts / np.linalg.norm(pts, axis=1, keepdims=True)
        side = np.cross(u, view)
        side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
        toward = np.cross(side, u)  # surface normal facing the camera
        toward *= np.sign(np.einsum("ij,ij->i", toward, -view))[:, None]
        # Lateral positions across the visible half of the cylinder: -1 (left) .. +1 (right).
        lateral = np.linspace(1.0, -1.0, 9)
        across = np.sqrt(np.maximum(0.0, 1.0 - lateral * lateral))
        # Every lateral line of the visible half at once: (9, 12, 3) -> one projection.
        surf = pts[None] + self.shaft_r_mm * (
            lateral[:, None, None] * side[None] + across[:, None, None] * toward[None]
        )
        proj = self.camera.model.project(surf.reshape(-1, 3)).reshape(len(lateral), len(pts), 2)
        edges = list(proj)
        ok = np.isfinite(proj).all(axis=2).all(axis=0)
        if ok.sum() < 2:
            return None
        lim = 4.0 * max(self.width_px, self.height_px)
        edges = [np.clip(e[ok], -lim, lim) for e in edges]
        left, right = edges[0], edges[-1]
        both = np.vstack([left, right])
        bbox = self._clip_bbox(
            both[:, 0].min(), both[:, 1].min(), both[:, 0].max(), both[:, 1].max()
        )
        mid = len(pts) // 2
        strips = []
        f = 0.5 * (lateral[:-1] + lateral[1:])
        nrms = (
            side[mid][None] * f[:, None]
            + toward[mid][None] * np.sqrt(np.maximum(0.0, 1.0 - f * f))[:, None]
        )
        for k, col in enumerate(self._shaft_colours(nrms, view[mid])):
            strips.append((edges[k], edges[k + 1], col))
        depth = float(np.linalg.norm((a + b) / 2.0))
        return _Shaft(a, b, self.shaft_r_mm, depth, left, right, bbox, tuple(strips))

    def _shaft_colours(self, nrm: FloatArray, view: FloatArray) -> list[tuple[float, float, float]]:
        """``_shaft_colour`` of normals ``nrm`` (K, 3), vectorised."""
        light = self._light_cam
        nl = nrm @ light
        lam = np.clip(nl, 0.0, 1.0)
        refl = 2.0 * nl[:, None] * nrm - light
        spec = np.clip(-(refl @ view), 0.0, 1.0) ** 16
        base = np.asarray(SHAFT_BGR) * self.exposure
        col = base[None] * (0.55 + 0.6 * lam)[:, None] + (110.0 * self.exposure * spec)[:, None]
        col = np.minimum(col, 255.0)
        return [(float(c[0]), float(c[1]), float(c[2])) for c in col]

    # ------------------------------------------------------------ drawing

    def _fill_shaft(self, frame: U8Image, sh: _Shaft) -> None:
        s = float(1 << _POLY_SHIFT)
        for edge_a, edge_b, bgr in sh.strips:
            poly = np.vstack([edge_a, edge_b[::-1]])
            cv2.fillPoly(
                frame, [np.round(poly * s).astype(np.int32)], bgr, cv2.LINE_AA, _POLY_SHIFT
            )

    def _pixel_angle(self, x: int, y: int) -> float:
        x2 = x + 1 if x + 1 < self.width_px else x - 1
        r1 = self._rays_cam[y, x].astype(np.float64)
        r2 = self._rays_cam[y, x2].astype(np.float64)
        return float(np.arccos(np.clip(np.dot(r1, r2), -1.0, 1.0)))

    def _patch(
        self,
        frame: U8Image,
        bbox: tuple[int, int, int, int],
        spheres: list[_Sphere],
        shafts: list[_Shaft],
        noisy: U8Image,
    ) -> None:
        """Ray-trace every sphere and shaft inside ``bbox`` with a depth test; blur, noise, paste."""
        x0, y0, x1, y1 = bbox
        d = self._rays_cam[y0:y1, x0:x1].reshape(-1, 3)
        colour = self._bg_clean[y0:y1, x0:x1].reshape(-1, 3).astype(np.float32)
        zbuf = np.full(len(d), np.inf, dtype=np.float32)
        footprint = self._pixel_angle((x0 + x1) // 2, (y0 + y1) // 2)
        light = self._light_cam.astype(np.float32)
        layers: list[tuple[float, F32, F32, F32]] = []  # depth, alpha, t, colour
        for sp in spheres:
            if sp.bbox is None or not _overlap(sp.bbox, bbox):
                continue
            c = sp.c_cam_mm.astype(np.float32)
            b = d @ c
            c2 = float(c @ c)
            perp2 = np.maximum(c2 - b * b, 0.0)
            disc = np.maximum(sp.r_mm**2 - perp2, 0.0)
            t = b - np.sqrt(disc)
            alpha = np.clip((sp.r_mm - np.sqrt(perp2)) / (b * footprint) + 0.5, 0.0, 1.0)
            nrm = (d * t[:, None] - c) / sp.r_mm
            lam = np.clip(nrm @ light, 0.0, 1.0)
            shade = 0.42 + 0.58 * lam
            col = shade[:, None] * sp.bgr.astype(np.float32)[None, :]
            layers.append((math.sqrt(c2), alpha, t, col))
        for sh in shafts:
            if sh.bbox is None or not _overlap(sh.bbox, bbox) or not _near_shaft(sh, bbox):
                continue
            layers.append(self._trace_shaft(sh, d, footprint, light))
        if not layers:
            return
        layers.sort(key=lambda layer: -layer[0])
        for _depth, alpha, t, col in layers:
            a = np.where(t <= zbuf, alpha, 0.0).astype(np.float32)[:, None]
            colour = colour * (1.0 - a) + col * a
            zbuf = np.where(a[:, 0] >= 0.5, t, zbuf).astype(np.float32)
        img: np.ndarray = np.clip(colour, 0.0, 255.0).reshape(y1 - y0, x1 - x0, 3)
        if self.blur_px > 0:
            img = cv2.GaussianBlur(
                img, self._blur_ksize, self.blur_px, borderType=cv2.BORDER_REPLICATE
            )
        noise = noisy[y0:y1, x0:x1].astype(np.float32) - self._bg_blur[y0:y1, x0:x1]
        frame[y0:y1, x0:x1] = np.clip(img + noise + 0.5, 0, 255).astype(np.uint8)

    def _trace_shaft(
        self, sh: _Shaft, d: F32, footprint: float, light: F32
    ) -> tuple[float, F32, F32, F32]:
        a = sh.a_cam_mm.astype(np.float32)
        axis = (sh.b_cam_mm - sh.a_cam_mm).astype(np.float32)
        length = float(np.linalg.norm(axis))
        u = axis / length
        du = d @ u
        d_perp = d - du[:, None] * u
        w_perp = -a + float(a @ u) * u  # component of (0 - a) perpendicular to the axis
        qa = np.maximum(np.einsum("ij,ij->i", d_perp, d_perp), 1e-12)
        qb = d_perp @ w_perp
        qc = float(w_perp @ w_perp)
        t_close = -qb / qa
        dist = np.sqrt(np.maximum(qc - qb * qb / qa, 0.0))
        disc = np.maximum(qb * qb - qa * (qc - sh.r_mm**2), 0.0)
        t = (-qb - np.sqrt(disc)) / qa
        s_axis = t * du - float(a @ u)
        inside = (s_axis >= 0.0) & (s_axis <= length) & (t > 0)
        alpha = np.clip((sh.r_mm - dist) / (np.maximum(t_close, 1.0) * footprint) + 0.5, 0.0, 1.0)
        alpha = np.where(inside, alpha, 0.0).astype(np.float32)
        p = d * t[:, None]
        nrm = (p - a - s_axis[:, None] * u) / sh.r_mm
        lam = np.clip(nrm @ light, 0.0, 1.0)
        refl = 2.0 * (nrm @ light)[:, None] * nrm - light
        spec = np.clip(-np.einsum("ij,ij->i", refl, d), 0.0, 1.0) ** 16
        base = np.asarray(SHAFT_BGR, dtype=np.float32) * self.exposure
        col = base[None, :] * (0.55 + 0.6 * lam)[:, None] + (110.0 * self.exposure * spec)[:, None]
        return sh.depth_mm, alpha, t.astype(np.float32), col.astype(np.float32)

    def render(self, tips_box_mm: Mapping[str, FloatArray]) -> U8Image:
        """One BGR frame with every instrument whose tip is in ``tips_box_mm``."""
        noisy = self._noisy[self._frame_index % len(self._noisy)]
        self._frame_index += 1
        frame = noisy.copy()
        spheres: list[_Sphere] = []
        shafts: list[_Shaft] = []
        for inst in self.box.instruments:
            tip = tips_box_mm.get(inst.name)
            if tip is None:
                continue
            tip_arr = np.asarray(tip, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(tip_arr)):
                continue
            r = inst.marker_diameter_mm / 2.0
            sp = self._sphere(tip_arr, r, inst.marker_rgb)
            if sp is not None:
                spheres.append(sp)
            sh = self._shaft(inst.port_mm, tip_arr, r)
            if sh is not None:
                shafts.append(sh)
        for sh in sorted(shafts, key=lambda x: -x.depth_mm):
            if sh.bbox is not None:
                self._fill_shaft(frame, sh)
        for sp in sorted(spheres, key=lambda x: -float(np.linalg.norm(x.c_cam_mm))):
            if sp.bbox is not None:
                self._patch(frame, sp.bbox, spheres, shafts, noisy)
        return frame

    def project_tips(self, tips_box_mm: Mapping[str, FloatArray]) -> dict[str, FloatArray]:
        """Projected tip centres ``{inst: (2,) uv_px}`` (NaN when the camera cannot image them)."""
        out = {}
        for name, tip in tips_box_mm.items():
            out[name] = self.camera.project_box(np.asarray(tip, dtype=np.float64).reshape(1, 3))[0]
        return out


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _near_shaft(sh: _Shaft, bbox: tuple[int, int, int, int]) -> bool:
    """Whether the shaft's image strip can reach the box (distance from box centre to its axis)."""
    x0, y0, x1, y1 = bbox
    centre = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0])
    reach = 0.5 * math.hypot(x1 - x0, y1 - y0)
    mid = (sh.left_px + sh.right_px) / 2.0
    half_width = float(np.max(np.linalg.norm(sh.left_px - sh.right_px, axis=1))) / 2.0
    a, b = mid[:-1], mid[1:]
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    s = np.clip(np.einsum("ij,ij->i", centre - a, ab) / denom, 0.0, 1.0)
    dist = np.linalg.norm(a + s[:, None] * ab - centre, axis=1)
    return float(dist.min()) <= reach + half_width + 2.0

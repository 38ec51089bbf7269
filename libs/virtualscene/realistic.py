"""A phone camera of the virtual box: what the tracker really gets from a free-running phone.

``RealisticCamera.render(tips_at, t_s)`` renders the frame whose middle row was exposed (mid-
exposure) at trajectory time ``t_s``, with everything ``CaptureSettings`` describes:

- **Motion blur and rolling shutter.** Each sample of the image is taken at its own instant: its
  row's time (``readout_ms``, top row to bottom, the middle row at ``t_s``) plus a stratified
  offset within the exposure (``exposure_ms``). The moving markers and shafts are ray-traced at
  that instant, so a frame integrates the moving scene over the exposure and a tall marker is
  skewed by the readout.
- **An independent lens path.** The tracker maps pixels to rays by inverting the lens distortion
  (Newton). Here nothing is inverted: samples are laid on a fine grid in the ideal pinhole image
  plane (their rays are exact), pushed forward through the distortion polynomial (our own forward
  formula; other models use ``project``) to where they land on the sensor, and averaged into
  the pixels they land in (``supersample`` x ``supersample`` samples per pixel). So a rendered
  centroid carries the supersampling, forward-warp and coverage of a real sensor, not the
  triangulator's model of it.
- **Lighting.** The box's light from above plus each phone's flashlight (a point light with a
  spot fall-off beside each lens, ``flashlight_offset_mm``), with inverse-square fall-off and a
  weak specular sheen: markers show highlights (off-centre for the other phones' torches).
- **Auto-exposure and white-balance drift** (slow per-channel gain changes), sensor noise, optical
  blur, then **JPEG** at ``jpeg_quality``.

The background (board, walls, torch pools) is rendered once per camera on a 2-pixel grid through
OpenCV's ``undistortPoints`` and interpolated (its detail does not affect any centroid). Timing and clocks (free-running
``fps``/``phase_ms``, host ``clock_offset_ms``/``clock_drift_ppm``) are the caller's business:
``services/segmenter/sources.py`` and ``frame_plan`` below.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from libs.virtualscene.render import (
    _POLY_SHIFT,
    SHAFT_BGR,
    U8Image,
    VirtualCamera,
    _near_shaft,
    _overlap,
    _Shaft,
)
from libs.virtualscene.trajectory import Trajectory
from portcas.box import Box
from portcas.camera import Camera, FloatArray, PinholeModel
from portcas.errors import ConfigError

__all__ = ["Light", "RealisticCamera", "box_lights"]

TipsAt = Callable[[float], Mapping[str, FloatArray]]

# Lighting (relative radiance; 1.0 = the marker's nominal colour).
AMBIENT = 0.34  # light the torches throw back off the plywood walls
ROOM_LIGHT = 0.3  # the directional light from above (``light_dir_box``)
FLASH_REF_MM = 150.0  # a torch at this distance gives ``FLASH_GAIN`` x power
FLASH_GAIN = 0.33
FLASH_DIFFUSE = 0.5  # on a marker (its paint is brighter than plywood)
FLASH_SPOT_POWER = 2.0  # cos^n fall-off around the phone's axis
SPECULAR = 0.32  # matte paint: a weak, broad sheen
SHININESS = 18.0
TIME_BIN_S = 0.5e-3  # motion is evaluated on this grid (+-0.04 mm at 150 mm/s, unbiased)
DRIFT_PERIODS_S = (7.3, 11.9, 5.1)  # exposure, red/blue balance, ... (incommensurate)
BG_STRIPS = 8  # the live background's gains are refreshed one of these strips per frame
# Ordered dither (0..15) of a pixel's one instant within the exposure at 1 sample per pixel.
BAYER_4 = np.array([[0, 8, 2, 10], [12, 4, 14, 6], [3, 11, 1, 9], [15, 7, 13, 5]])


@dataclass(frozen=True)
class Light:
    """A phone flashlight in the box frame: position, the direction it points, power."""

    pos_box_mm: FloatArray
    axis_box: FloatArray
    power: float


def box_lights(box: Box) -> list[Light]:
    """Every camera's flashlight that is on (``capture.flashlight``)."""
    out = []
    for cam in box.cameras:
        cap = cam.capture
        if not cap.flashlight or cap.flashlight_power <= 0:
            continue
        pos = cam.pose.box_from_cam(np.asarray(cap.flashlight_offset_mm).reshape(1, 3))[0]
        out.append(Light(pos, cam.pose.R_box_from_cam[:, 2].copy(), cap.flashlight_power))
    return out


@dataclass(frozen=True)
class _Motion:
    """The markers' centres (camera frame, mm) on a frame's time grid: bin ``k`` is at
    ``t0_s + k * TIME_BIN_S``; (n, 3) per instrument, NaN rows where it is absent."""

    t0_s: float
    centres: dict[str, FloatArray]


def _tips_many(tips_at: TipsAt, times: FloatArray) -> dict[str, FloatArray]:
    """``{instrument: (T, 3)}`` at ``times``: vectorised when ``tips_at`` is a trajectory's."""
    owner = getattr(tips_at, "__self__", None)
    if isinstance(owner, Trajectory):
        return owner.tips_many(times)
    out: dict[str, FloatArray] = {}
    for k, t in enumerate(times):
        for name, p in tips_at(float(t)).items():
            out.setdefault(name, np.full((len(times), 3), np.nan))[k] = p
    return out


def _gained(img: U8Image, gains: FloatArray) -> U8Image:
    """``img`` with per-channel (BGR) ``gains`` applied (rounded, saturated)."""
    if np.all(np.abs(gains - 1.0) <= 1e-4):
        return img
    lut = np.clip(np.arange(256.0)[:, None] * gains[None, :] + 0.5, 0, 255).astype(np.uint8)
    out: U8Image = cv2.LUT(img, lut.reshape(1, 256, 3))
    return out


def _merge_boxes(boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Union overlapping rectangles until none overlap."""
    out = list(boxes)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    out[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out


class RealisticCamera(VirtualCamera):
    """A free-running phone camera (see the module docstring). ``render_at(tips_at, t_s)``."""

    _bg_scale = 2

    def __init__(
        self,
        camera: Camera,
        box: Box,
        seed: int = 0,
        *,
        blur_px: float = 0.6,
        supersample: int = 3,
        **sensor: Any,
    ) -> None:
        """``supersample``: samples per pixel along each axis (1-8); a phone's optics blur
        ``blur_px`` = 0.6 px by default; ``sensor``: the rest of ``VirtualCamera``'s options
        (``noise_dn``, ``distractor``, ``exposure``, ...)."""
        if not 1 <= supersample <= 8:
            raise ConfigError(f"RealisticCamera: supersample = {supersample}; expected 1-8")
        self.capture = camera.capture
        self.supersample = int(supersample)
        self.lights = box_lights(box)
        R = camera.pose.R_box_from_cam
        # Lights in this camera's frame, for the per-sample shading of markers.
        self._lights_cam = [
            (camera.pose.cam_from_box(li.pos_box_mm.reshape(1, 3))[0], li.axis_box @ R, li.power)
            for li in self.lights
        ]
        super().__init__(camera, box, seed=seed, blur_px=blur_px, **sensor)
        # What a phone sends of the static scene: the noisy background bank, JPEG-compressed once.
        # A live frame only re-compresses the 16-pixel-aligned blocks around the markers (JPEG
        # blocks are independent, so those come out as a whole-frame JPEG would give them).
        self._sent_bank = [self._jpeg_roundtrip(n) for n in self._noisy]
        self._bg_sent: U8Image = self._sent_bank[0].copy()
        self._bg_strip = 0
        rng = np.random.default_rng(seed + 7919)
        self._drift_phase = rng.uniform(0.0, 2.0 * math.pi, size=3)
        s = self.supersample
        self._strata = rng.permutation(s * s)
        self._model = camera.model
        self._pinhole = isinstance(camera.model, PinholeModel)
        self._instruments = {i.name: i for i in box.instruments}
        self._rays_table: NDArray[np.float32] | None = None
        self._ports_cam = {
            i.name: camera.pose.cam_from_box(np.asarray(i.port_mm).reshape(1, 3))[0]
            for i in box.instruments
        }

    # ------------------------------------------------------------ static parts

    def _surface_light(
        self, p_box_mm: FloatArray, surface: NDArray[np.int8], half_mm: float
    ) -> FloatArray:
        base = super()._surface_light(p_box_mm, surface, half_mm)
        normals = np.zeros_like(p_box_mm)
        normals[surface == 0] = (0.0, 0.0, 1.0)
        # Walls face the box centre.
        wx = surface == 1
        wy = surface == 2
        normals[wx, 0] = -np.sign(p_box_mm[wx, 0])
        normals[wy, 1] = -np.sign(p_box_mm[wy, 1])
        flash = np.zeros(len(p_box_mm))
        for li in self.lights:
            to_l = li.pos_box_mm - p_box_mm
            dist = np.linalg.norm(to_l, axis=1)
            l_hat = to_l / dist[:, None]
            lam = np.clip(np.einsum("ij,ij->i", normals, l_hat), 0.0, 1.0)
            spot = np.clip(-l_hat @ li.axis_box, 0.0, 1.0) ** FLASH_SPOT_POWER
            flash += li.power * FLASH_GAIN * lam * spot * (FLASH_REF_MM / dist) ** 2
        out: FloatArray = 0.75 * base + flash
        return out

    # ------------------------------------------------------------ per frame

    def gains(self, t_s: float) -> FloatArray:
        """BGR gains of auto-exposure and white-balance drift at time ``t_s``."""
        cap = self.capture
        ph = self._drift_phase
        g = 1.0 + cap.exposure_drift * math.sin(2 * math.pi * t_s / DRIFT_PERIODS_S[0] + ph[0])
        wb = cap.white_balance_drift * math.sin(2 * math.pi * t_s / DRIFT_PERIODS_S[1] + ph[1])
        return np.array([g * (1.0 - wb), g, g * (1.0 + wb)])

    def _row_span_s(self, v0: float, v1: float, t_s: float) -> tuple[float, float]:
        """Earliest and latest exposure instant of rows ``v0..v1`` of the frame at ``t_s``."""
        cap = self.capture
        h = self.height_px
        ro = cap.readout_ms * 1e-3
        ex = cap.exposure_ms * 1e-3
        a = t_s + (v0 / (h - 1) - 0.5) * ro - ex / 2.0
        b = t_s + (v1 / (h - 1) - 0.5) * ro + ex / 2.0
        return a, b

    def _motion(self, tips_at: TipsAt, t_s: float) -> _Motion:
        """Each marker's centre (camera frame) on the frame's time grid (one trajectory call)."""
        a, b = self._row_span_s(-1.0, float(self.height_px), t_s)
        t0 = a - TIME_BIN_S
        n = math.ceil((b - t0) / TIME_BIN_S) + 2
        times: FloatArray = t0 + np.arange(n, dtype=np.float64) * TIME_BIN_S
        tips = _tips_many(tips_at, times)
        pose = self.camera.pose
        centres = {}
        for inst in self.box.instruments:
            p = tips.get(inst.name)
            if p is not None and np.any(np.all(np.isfinite(p), axis=1)):
                centres[inst.name] = pose.cam_from_box(p)
        return _Motion(t0, centres)

    def _marker_boxes(
        self, tips_at: TipsAt, t_s: float, motion: _Motion
    ) -> tuple[list[tuple[int, int, int, int]], dict[str, tuple[int, int, int, int]]]:
        """Patches to ray-trace (merged) and each marker's box over the frame's exposure."""
        per_inst: dict[str, tuple[int, int, int, int]] = {}
        f_px = float(getattr(self._model, "fx_px", 0.0))
        if not f_px:  # other lens models: the exact silhouette at the start, middle and end
            a, b = self._row_span_s(0.0, self.height_px - 1.0, t_s)
            tips = [tips_at(float(t)) for t in (a, 0.5 * (a + b), b)]
        for inst in self.box.instruments:
            r_mm = inst.marker_diameter_mm / 2.0
            if not f_px:
                pts = [tp.get(inst.name) for tp in tips]
                if any(p is None or not np.all(np.isfinite(p)) for p in pts):
                    continue
                boxes = [self._sphere(np.asarray(p), r_mm, inst.marker_rgb) for p in pts]
                bbs = [sp.bbox for sp in boxes if sp is not None and sp.bbox is not None]
                if bbs:
                    per_inst[inst.name] = (
                        min(x[0] for x in bbs),
                        min(x[1] for x in bbs),
                        max(x[2] for x in bbs),
                        max(x[3] for x in bbs),
                    )
                continue
            c_cam = motion.centres.get(inst.name)
            if c_cam is None:
                continue
            c_cam = c_cam[np.all(np.isfinite(c_cam), axis=1)]
            if np.any(c_cam[:, 2] <= 2.0 * r_mm):
                continue
            uv = self._model.project(c_cam)
            if not np.all(np.isfinite(uv)):
                continue
            # Radius with room for perspective and the lens's local stretch; every time step of
            # the frame is covered, so a curving move stays inside.
            rad = 1.3 * f_px * r_mm / float(c_cam[:, 2].min()) + 2.0
            bbox = self._clip_bbox(
                float(uv[:, 0].min()) - rad,
                float(uv[:, 1].min()) - rad,
                float(uv[:, 0].max()) + rad,
                float(uv[:, 1].max()) + rad,
            )
            if bbox is not None:
                per_inst[inst.name] = bbox
        return _merge_boxes(list(per_inst.values())), per_inst

    def _shade(
        self,
        d: tuple[FloatArray, FloatArray, FloatArray],
        t: FloatArray,
        c: tuple[FloatArray, FloatArray, FloatArray],
        r_mm: float,
        albedo: FloatArray,
    ) -> FloatArray:
        """Colour (M, 3) of sphere points hit along rays ``d`` at ``t`` (centres ``c``).

        Component arrays (x, y, z) throughout: numpy reduces (M, 3) rows slowly.
        """
        px, py, pz = d[0] * t, d[1] * t, d[2] * t
        nx, ny, nz = (px - c[0]) / r_mm, (py - c[1]) / r_mm, (pz - c[2]) / r_mm
        room = self._light_cam
        lam_room = np.clip(nx * room[0] + ny * room[1] + nz * room[2], 0.0, 1.0)
        diffuse = AMBIENT + ROOM_LIGHT * lam_room
        spec = np.zeros(len(t))
        for pos, axis, power in self._lights_cam:
            lx, ly, lz = pos[0] - px, pos[1] - py, pos[2] - pz
            dist = np.sqrt(lx * lx + ly * ly + lz * lz)
            lx, ly, lz = lx / dist, ly / dist, lz / dist
            spot = np.clip(-(lx * axis[0] + ly * axis[1] + lz * axis[2]), 0.0, 1.0)
            fall = power * (FLASH_REF_MM / dist) ** 2 * spot**FLASH_SPOT_POWER
            lam = np.clip(nx * lx + ny * ly + nz * lz, 0.0, 1.0)
            diffuse += FLASH_DIFFUSE * fall * lam
            hx, hy, hz = lx - d[0], ly - d[1], lz - d[2]
            hn = np.sqrt(hx * hx + hy * hy + hz * hz)
            nh = np.clip((nx * hx + ny * hy + nz * hz) / hn, 0.0, 1.0)
            spec += fall * nh**SHININESS
        out: FloatArray = diffuse[:, None] * albedo[None, :] + (SPECULAR * 255.0) * spec[:, None]
        return out

    def _trace(
        self,
        bbox: tuple[int, int, int, int],
        t_s: float,
        motion: _Motion,
        traced: list[str],
    ) -> FloatArray:
        """Clean colour (h, w, 3) of pixel box ``bbox``: samples ray-traced at their instants.

        Each pixel takes ``supersample`` x ``supersample`` samples centred in it (their rays from
        OpenCV's undistortion, converged to 1e-12), so a patch gives exactly the pixels a
        whole-frame trace gives there (``render_full_at``) and no sample pattern shifts a
        marker.
        """
        x0, y0, x1, y1 = bbox
        s = self.supersample
        w, h = x1 - x0, y1 - y0
        offs = (np.arange(s) + 0.5) / s - 0.5
        # Sample order: pixel by pixel (row-major), then sub-row j, then sub-column i.
        u = (x0 + np.arange(w))[None, :, None, None] + offs[None, None, None, :]
        v = (y0 + np.arange(h))[:, None, None, None] + offs[None, None, :, None]
        shape = (h, w, s, s)
        uv = np.stack([np.broadcast_to(u, shape).ravel(), np.broadcast_to(v, shape).ravel()], 1)
        if s == 1:  # pixel centres: from a table made once per camera
            d_all = self._centre_rays()[y0:y1, x0:x1].reshape(-1, 3).astype(np.float64)
        else:
            d_all = self._pixel_rays(uv)
        d = (d_all[:, 0], d_all[:, 1], d_all[:, 2])
        v_s = uv[:, 1]
        if s == 1:
            # One instant per pixel, dithered over the exposure (a 4 x 4 ordered pattern).
            yy, xx = np.meshgrid(np.arange(y0, y1) % 4, np.arange(x0, x1) % 4, indexing="ij")
            frac = (BAYER_4[yy, xx].ravel() + 0.5) / 16.0
        else:
            frac = (np.tile(self._strata, h * w) + 0.5) / (s * s)
        m = len(v_s)
        # Each sample's instant: its row's time under the rolling shutter, plus its stratum's
        # offset within the exposure (stratified, so S*S samples of a pixel span the exposure).
        cap = self.capture
        t_row = t_s + (v_s / (self.height_px - 1) - 0.5) * cap.readout_ms * 1e-3
        t_smp = t_row + (frac - 0.5) * cap.exposure_ms * 1e-3
        # Only what is hit gets a colour here; the rest is the background (added per pixel).
        colour = np.zeros((m, 3))
        zbuf = np.full(m, np.inf)
        bins = np.round((t_smp - motion.t0_s) / TIME_BIN_S).astype(np.int64)
        for name in traced:
            centres = motion.centres[name]
            cb = centres[np.clip(bins, 0, len(centres) - 1)]
            valid = np.isfinite(cb[:, 0])
            c = (cb[:, 0], cb[:, 1], cb[:, 2])
            inst = self._instruments[name]
            r = inst.marker_diameter_mm / 2.0
            # Shaft first (it may be in front of the marker: depth test below).
            self._trace_moving_shaft(d, c, valid, self._ports_cam[name], r, colour, zbuf)
            b = d[0] * c[0] + d[1] * c[1] + d[2] * c[2]
            c2 = c[0] * c[0] + c[1] * c[1] + c[2] * c[2]
            perp2 = c2 - b * b
            hit = valid & (perp2 < r * r) & (b > 0)
            t_hit = b - np.sqrt(np.maximum(r * r - perp2, 0.0))
            front = np.flatnonzero(hit & (t_hit < zbuf))
            if len(front):
                albedo = np.asarray(inst.marker_rgb[::-1], dtype=np.float64) * self.exposure
                colour[front] = self._shade(
                    (d[0][front], d[1][front], d[2][front]),
                    t_hit[front],
                    (c[0][front], c[1][front], c[2][front]),
                    r,
                    albedo,
                )
                zbuf[front] = t_hit[front]
        # Average each pixel's samples; what nothing hit is the background.
        bg = self._bg_clean[y0:y1, x0:x1].reshape(-1, 3).astype(np.float64)
        hit = zbuf < np.inf
        if s == 1:
            img = np.where(hit[:, None], colour, bg)
        else:
            per = s * s
            colour[~hit] = np.repeat(bg, per, axis=0)[~hit]
            img = colour.reshape(h * w, per, 3).mean(axis=1)
        out: FloatArray = img.reshape(h, w, 3)
        return out

    def _centre_rays(self) -> NDArray[np.float32]:
        """(H, W, 3) unit rays of every pixel centre (``_pixel_rays``), made on first use."""
        if self._rays_table is None:
            h, w = self.height_px, self.width_px
            uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
            rays = self._pixel_rays(np.stack([uu.ravel(), vv.ravel()], axis=1))
            self._rays_table = rays.reshape(h, w, 3).astype(np.float32)
        return self._rays_table

    def _composite(
        self,
        frame: U8Image,
        bbox: tuple[int, int, int, int],
        clean: FloatArray,
        noisy: U8Image,
        origin: tuple[int, int] = (0, 0),
    ) -> None:
        """Optics blur and sensor noise on traced region ``bbox`` (frame pixels), written into
        ``frame`` whose pixel (0, 0) is the frame's ``origin``."""
        x0, y0, x1, y1 = bbox
        patch: np.ndarray = np.clip(clean, 0.0, 255.0).astype(np.float32)
        if self.blur_px > 0:
            patch = cv2.GaussianBlur(
                patch, self._blur_ksize, self.blur_px, borderType=cv2.BORDER_REPLICATE
            )
        noise = noisy[y0:y1, x0:x1].astype(np.float32) - self._bg_blur[y0:y1, x0:x1]
        ox, oy = origin
        frame[y0 - oy : y1 - oy, x0 - ox : x1 - ox] = np.clip(patch + noise + 0.5, 0, 255).astype(
            np.uint8
        )

    def _traced_near(
        self,
        bbox: tuple[int, int, int, int],
        motion: _Motion,
        spheres: dict[str, tuple[int, int, int, int]],
        shafts: dict[str, _Shaft],
    ) -> list[str]:
        """Instruments whose marker or shaft can reach ``bbox`` (a shaft moves a few px)."""
        x0, y0, x1, y1 = bbox
        wide = (x0 - 24, y0 - 24, x1 + 24, y1 + 24)
        return [
            name
            for name in motion.centres
            if (name in spheres and _overlap(spheres[name], bbox))
            or (name in shafts and _near_shaft(shafts[name], wide))
        ]

    def _trace_moving_shaft(
        self,
        d: tuple[FloatArray, FloatArray, FloatArray],
        tip_c: tuple[FloatArray, FloatArray, FloatArray],
        valid: NDArray[np.bool_],
        port_cam: FloatArray,
        marker_r_mm: float,
        colour: FloatArray,
        zbuf: FloatArray,
    ) -> None:
        """Ray-trace the shaft from ``port_cam`` to just behind each sample's tip ``tip_c``."""
        a0, a1, a2 = float(port_cam[0]), float(port_cam[1]), float(port_cam[2])
        ux, uy, uz = tip_c[0] - a0, tip_c[1] - a1, tip_c[2] - a2
        length_full = np.maximum(np.sqrt(ux * ux + uy * uy + uz * uz), 1e-9)
        ux, uy, uz = ux / length_full, uy / length_full, uz / length_full
        length = length_full - marker_r_mm
        du = d[0] * ux + d[1] * uy + d[2] * uz
        px, py, pz = d[0] - du * ux, d[1] - du * uy, d[2] - du * uz  # ray part across the axis
        au = a0 * ux + a1 * uy + a2 * uz
        wx, wy, wz = -a0 + au * ux, -a1 + au * uy, -a2 + au * uz  # (0 - a) across the axis
        qa = np.maximum(px * px + py * py + pz * pz, 1e-12)
        qb = px * wx + py * wy + pz * wz
        qc = wx * wx + wy * wy + wz * wz
        disc = qb * qb - qa * (qc - self.shaft_r_mm**2)
        t = (-qb - np.sqrt(np.maximum(disc, 0.0))) / qa
        s_axis = t * du - au
        hit = valid & (disc > 0) & (t > 0) & (s_axis >= 0) & (s_axis <= length) & (t < zbuf)
        idx = np.flatnonzero(hit)
        if not len(idx):
            return
        th = t[idx]
        dh = np.stack([d[0][idx], d[1][idx], d[2][idx]], axis=1)
        uh = np.stack([ux[idx], uy[idx], uz[idx]], axis=1)
        p = dh * th[:, None]
        nrm = (p - port_cam - s_axis[idx][:, None] * uh) / self.shaft_r_mm
        light = self._light_cam
        lam = np.clip(nrm @ light, 0.0, 1.0)
        refl = 2.0 * (nrm @ light)[:, None] * nrm - light
        spec = np.clip(-np.einsum("ij,ij->i", refl, dh), 0.0, 1.0) ** 16
        base = np.asarray(SHAFT_BGR) * self.exposure
        colour[idx] = base[None, :] * (0.55 + 0.6 * lam)[:, None] + (110.0 * spec)[:, None]
        zbuf[idx] = th

    def _scene(
        self, tips_at: TipsAt, t_s: float
    ) -> tuple[
        _Motion,
        list[_Shaft],
        dict[str, _Shaft],
        list[tuple[int, int, int, int]],
        dict[str, tuple[int, int, int, int]],
    ]:
        """The frame's geometry: motion, shafts (far to near, and by instrument), patches."""
        motion = self._motion(tips_at, t_s)
        tips_mid = tips_at(t_s)
        shafts: dict[str, _Shaft] = {}
        for inst in self.box.instruments:
            tip = tips_mid.get(inst.name)
            if tip is None or not np.all(np.isfinite(tip)):
                continue
            sh = self._shaft(inst.port_mm, np.asarray(tip), inst.marker_diameter_mm / 2.0)
            if sh is not None:
                shafts[inst.name] = sh
        order = [sh for sh in sorted(shafts.values(), key=lambda x: -x.depth_mm) if sh.bbox]
        patches, spheres = self._marker_boxes(tips_at, t_s, motion)
        return motion, order, shafts, patches, spheres

    def _draw(
        self, frame: U8Image, noisy: U8Image, tips_at: TipsAt, t_s: float
    ) -> list[tuple[int, int, int, int]]:
        """Shafts and ray-traced marker patches into ``frame``; returns the patches."""
        motion, order, shafts, patches, spheres = self._scene(tips_at, t_s)
        for sh in order:
            self._fill_shaft(frame, sh)
        for bbox in patches:
            traced = self._traced_near(bbox, motion, spheres, shafts)
            self._composite(frame, bbox, self._trace(bbox, t_s, motion, traced), noisy)
        return patches

    def _apply_gains(self, frame: U8Image, t_s: float) -> U8Image:
        return _gained(frame, self.gains(t_s))

    def _sent_background(self, gains: FloatArray) -> U8Image:
        """The static background as sent (JPEG) at the drift's ``gains``, kept up to date one
        strip of rows per frame (``BG_STRIPS``): nothing away from the markers is measured, and
        over that many frames the drift moves the gains by 1.5 % at most."""
        h = self.height_px
        j = self._bg_strip % BG_STRIPS
        self._bg_strip += 1
        y0, y1 = j * h // BG_STRIPS, (j + 1) * h // BG_STRIPS
        self._bg_sent[y0:y1] = _gained(self._sent_bank[0][y0:y1], gains)
        return self._bg_sent

    def _fill_shaft(
        self,
        frame: U8Image,
        sh: _Shaft,
        gains: FloatArray | None = None,
        origin: tuple[int, int] = (0, 0),
    ) -> None:
        """The shaft's shaded polygons into ``frame`` (pixel (0, 0) = the frame's ``origin``);
        with ``gains``, its flat silhouette in the drift's colours."""
        sc = float(1 << _POLY_SHIFT)
        if gains is not None:
            # Away from the markers: one flat polygon in the drift's colours (cheaper; nothing
            # there is measured).
            poly = np.round(np.vstack([sh.left_px, sh.right_px[::-1]]) * sc).astype(np.int32)
            bgr = np.mean([c for _, _, c in sh.strips], axis=0) * gains
            cv2.fillPoly(frame, [poly], tuple(np.minimum(bgr, 255.0)), cv2.LINE_8, _POLY_SHIFT)
            return
        shift = np.array(origin, dtype=np.int32) << _POLY_SHIFT
        for edge_a, edge_b, col in sh.strips:
            poly = np.round(np.vstack([edge_a, edge_b[::-1]]) * sc).astype(np.int32) - shift
            cv2.fillPoly(frame, [poly], col, cv2.LINE_AA, _POLY_SHIFT)

    def _jpeg_roundtrip(self, img: U8Image) -> U8Image:
        q = self.capture.jpeg_quality
        if q <= 0:
            return img
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(q)])
        decoded: U8Image | None = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
        if decoded is None:
            raise RuntimeError("JPEG round trip of a virtual frame failed")
        return decoded

    def render_raw_at(self, tips_at: TipsAt, t_s: float) -> U8Image:
        """The frame at trajectory time ``t_s`` (middle row, mid-exposure) before compression."""
        noisy = self._noisy[self._frame_index % len(self._noisy)]
        self._frame_index += 1
        frame = noisy.copy()
        self._draw(frame, noisy, tips_at, t_s)
        return self._apply_gains(frame, t_s)

    def encode(self, frame: U8Image) -> bytes:
        """The phone's JPEG of ``frame`` at ``jpeg_quality`` (PNG, lossless, when it is 0)."""
        q = self.capture.jpeg_quality
        if q > 0:
            ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(q)])
        else:
            ok, buf = cv2.imencode(".png", frame, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise RuntimeError("encoding a virtual frame failed")
        return bytes(buf.tobytes())

    def render_at(self, tips_at: TipsAt, t_s: float, out: U8Image | None = None) -> U8Image:
        """What the tracker receives of the frame at ``t_s`` (JPEG-compressed if the phone does),
        rendered into ``out`` (an (H, W, 3) uint8 array, e.g. a live phone's shared-memory slot:
        no frame-sized copy made and copied again) and returned.

        The cheap path of a live phone: the static background comes pre-compressed (with the
        drift's gains to 1/256) and the shafts away from the markers are filled polygons. The
        16-pixel-aligned blocks around the markers are made exactly as ``render_raw_at`` makes
        them and compressed on their own: JPEG blocks are independent, so there the pixels are
        a whole-frame JPEG's (but for the blocks' edge pixels, which the decoder's chroma
        upsampling blends with their neighbours).
        """
        k = self._frame_index % len(self._noisy)
        self._frame_index += 1
        noisy = self._noisy[k]
        if self.capture.jpeg_quality <= 0:
            frame = noisy.copy()
            self._draw(frame, noisy, tips_at, t_s)
            img = self._apply_gains(frame, t_s)
            if out is None:
                return img
            np.copyto(out, img)
            return out
        gains = self.gains(t_s)
        motion, order, shafts, patches, spheres = self._scene(tips_at, t_s)
        if out is None:
            frame = self._sent_background(gains).copy()
        else:
            np.copyto(out, self._sent_background(gains))
            frame = out
        for sh in order:
            self._fill_shaft(frame, sh, gains)
        h, w = self.height_px, self.width_px
        blocks = _merge_boxes(
            [
                (x0 // 16 * 16, y0 // 16 * 16, min(w, -(-x1 // 16) * 16), min(h, -(-y1 // 16) * 16))
                for x0, y0, x1, y1 in patches
            ]
        )
        for blk in blocks:
            bx0, by0, bx1, by1 = blk
            raw = self._sent_bank[k][by0:by1, bx0:bx1].copy()
            for sh in order:
                if sh.bbox is not None and _overlap(sh.bbox, blk):
                    self._fill_shaft(raw, sh, None, (bx0, by0))
            for bbox in patches:
                if _overlap(bbox, blk):
                    traced = self._traced_near(bbox, motion, spheres, shafts)
                    clean = self._trace(bbox, t_s, motion, traced)
                    self._composite(raw, bbox, clean, noisy, (bx0, by0))
            frame[by0:by1, bx0:bx1] = self._jpeg_roundtrip(_gained(raw, gains))
        return frame

    def render_full_at(self, tips_at: TipsAt, t_s: float, strip_px: int = 48) -> U8Image:
        """Reference render of the frame at ``t_s``: every pixel ray-traced, whole-frame JPEG.

        Markers and shafts are traced at each sample's own instant everywhere (no patches, no
        shaft polygons, no cached background JPEG): what ``render_at`` must match where the
        markers are. Seconds per frame; for tests.
        """
        k = self._frame_index % len(self._noisy)
        self._frame_index += 1
        noisy = self._noisy[k]
        motion = self._motion(tips_at, t_s)
        h, w = self.height_px, self.width_px
        clean = np.empty((h, w, 3), dtype=np.float64)
        for y0 in range(0, h, strip_px):
            bbox = (0, y0, w, min(h, y0 + strip_px))
            clean[bbox[1] : bbox[3]] = self._trace(bbox, t_s, motion, list(motion.centres))
        frame = np.empty_like(noisy)
        self._composite(frame, (0, 0, w, h), clean, noisy)
        return self._jpeg_roundtrip(self._apply_gains(frame, t_s))

    def render(self, tips_box_mm: Mapping[str, FloatArray]) -> U8Image:
        """A still scene (no motion): the same path with a constant trajectory."""
        tips = {k: np.asarray(v, dtype=np.float64) for k, v in tips_box_mm.items()}
        return self.render_at(lambda _t: tips, 0.0)

"""Colour segmentation of instrument markers: one BGR frame in, one detection per instrument out.

Pipeline per instrument (OpenCV HSV: hue 0-179):

1. Search region: with ROI tracking, a square around the last position (moved by the last image
   velocity) whose half-size grows with the marker's radius; if the marker is not found there, or
   it was not seen in the previous frame, the whole frame is searched on a 2x-downsampled image and
   each candidate is refined at full resolution in a small ROI.
2. Mask: ``inRange`` of the instrument's HSV range; when ``marker_hsv_low[0] > marker_hsv_high[0]``
   the hue range wraps through 0 (red) and two ranges are OR-ed. Then a morphological open
   (removes speckle) and close (fills small gaps).
3. Blobs: external contours only (holes from specular highlights do not bias the centroid). Blobs
   outside ``[min_area_px, max_area_px]`` are dropped. A clean disc (roundness = minor / major axis
   of the second moments >= ``clean_roundness``, circularity ``4 pi A / P^2`` >= ``min_circularity``,
   clear of the image border) takes the centroid of step 4. Any other blob is fitted: RANSAC on its
   outline finds the marker's circle (a cone of rays with the camera model, exact for a sphere
   under any lens), which recovers markers that a shaft or the image border cuts (``occluded``)
   and rejects stripes and other non-circular blobs; if no circle fits, the blob is dropped unless
   it passes ``min_circularity`` and ``min_roundness``. The largest blob wins (in an ROI, the
   distance to the prediction breaks ties).
4. Centroid of a clean disc: sub-pixel, from the contour's moments (``centroid="contour"``), or
   weighted by saturation inside the filled contour (``centroid="weighted"``).

Everything here is pure: numpy / OpenCV on arrays, no capture, no zenoh.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from portcas.bounds import bounded, check_bounds
from portcas.box import Instrument
from portcas.camera import CameraModel
from portcas.errors import ConfigError

__all__ = [
    "ColourRange",
    "Detection",
    "RoiState",
    "Segmenter",
    "SegmenterConfig",
    "fit_partial_marker",
    "hsv_mask",
]

# uint8 BGR images (H, W, 3) and masks (H, W); OpenCV returns untyped arrays, so no dtype here.
U8Image = np.ndarray


@dataclass(frozen=True)
class ColourRange:
    """An instrument's marker colour as an OpenCV HSV box (hue 0-179; low hue > high hue wraps)."""

    inst: str
    hsv_low: tuple[int, int, int]
    hsv_high: tuple[int, int, int]

    @property
    def wraps(self) -> bool:
        return self.hsv_low[0] > self.hsv_high[0]

    @classmethod
    def from_instrument(cls, inst: Instrument) -> ColourRange:
        return cls(inst.name, tuple(inst.marker_hsv_low), tuple(inst.marker_hsv_high))  # type: ignore[arg-type]


@dataclass(frozen=True)
class SegmenterConfig:
    """Blob limits and tracking parameters (pixels refer to the full-resolution frame)."""

    min_area_px: float = bounded(20.0, gt=0)
    max_area_px: float = 60000.0
    min_circularity: float = bounded(0.55, ge=0, le=1)
    min_roundness: float = bounded(0.75, ge=0, le=1)
    open_px: int = bounded(3, ge=0)
    close_px: int = bounded(3, ge=0)
    centroid: str = "contour"
    use_roi: bool = True
    roi_min_half_px: int = bounded(24, ge=4)
    roi_radius_factor: float = 1.8
    downsample: int = 2
    candidates: int = 3
    fit_occluded: bool = True
    clean_roundness: float = 0.95

    def __post_init__(self) -> None:
        check_bounds(self, "segmenter config: ")
        if self.centroid not in ("contour", "weighted"):
            raise ConfigError(f"centroid = {self.centroid!r}; expected 'contour' or 'weighted'")
        if not self.min_area_px < self.max_area_px:
            raise ConfigError(
                f"min_area_px = {self.min_area_px}, max_area_px = {self.max_area_px}; "
                "expected 0 < min < max"
            )
        if self.downsample not in (1, 2, 4):
            raise ConfigError(f"downsample = {self.downsample}; expected 1, 2 or 4")


@dataclass(frozen=True)
class Detection:
    """One marker in one frame: centroid (u = column, v = row), area, roundness, circularity.

    ``occluded`` marks a blob that failed the shape tests (a shaft or the image border cut it)
    whose centre came from a circle fitted to the marker's remaining outline; ``radius_px`` is that
    circle's radius (else the radius of a disc of the blob's area).
    """

    inst: str
    uv_px: NDArray[np.float64]
    area_px: float
    roundness: float
    circularity: float
    from_roi: bool = False
    occluded: bool = False
    radius_px: float = 0.0


@dataclass
class RoiState:
    """Tracking state of one instrument: last centroid, image velocity and blob radius."""

    uv_px: NDArray[np.float64] | None = None
    velocity_px: NDArray[np.float64] = field(default_factory=lambda: np.zeros(2))
    radius_px: float = 0.0
    misses: int = 0

    def predicted(self) -> NDArray[np.float64] | None:
        return None if self.uv_px is None else self.uv_px + self.velocity_px


def _kernel(size: int) -> U8Image | None:
    if size <= 1:
        return None
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def hsv_mask(hsv: U8Image, colour: ColourRange) -> U8Image:
    """Binary mask (0 / 255) of pixels inside ``colour``'s range, with red hue wrap-around."""
    lo = np.array(colour.hsv_low, dtype=np.uint8)
    hi = np.array(colour.hsv_high, dtype=np.uint8)
    if not colour.wraps:
        return cv2.inRange(hsv, lo, hi)
    upper = cv2.inRange(hsv, lo, np.array([179, hi[1], hi[2]], dtype=np.uint8))
    lower = cv2.inRange(hsv, np.array([0, lo[1], lo[2]], dtype=np.uint8), hi)
    return cv2.bitwise_or(upper, lower)


class Segmenter:
    """Finds each instrument's marker in BGR frames; keeps ROI state between frames.

    ``process(frame_bgr)`` returns the detections of this frame (instruments not found are left
    out). ``reset()`` forgets the tracking state. Counters ``full_searches`` and ``roi_hits`` say
    how often each path ran. With the camera's ``camera_model`` (``pixel_to_ray`` / ``project``),
    partly hidden markers are fitted as a cone of rays (exact for a sphere under any lens, where a
    pixel-space circle is stretched near the image edge); without it, as a circle in pixels.
    """

    def __init__(
        self,
        colours: Sequence[ColourRange],
        config: SegmenterConfig | None = None,
        camera_model: CameraModel | None = None,
    ) -> None:
        if not colours:
            raise ConfigError("the segmenter needs at least one instrument colour range")
        self.colours = tuple(colours)
        self.config = config or SegmenterConfig()
        self.camera_model = camera_model
        self._rays: _RayTable | None = None  # whole pixels' rays, for the outline fits
        self.state: dict[str, RoiState] = {c.inst: RoiState() for c in self.colours}
        self._open = _kernel(self.config.open_px)
        self._close = _kernel(self.config.close_px)
        self.frames = 0
        self.full_searches = 0
        self.roi_hits = 0

    @classmethod
    def for_instruments(
        cls,
        instruments: Sequence[Instrument],
        config: SegmenterConfig | None = None,
        camera_model: CameraModel | None = None,
    ) -> Segmenter:
        return cls([ColourRange.from_instrument(i) for i in instruments], config, camera_model)

    def reset(self) -> None:
        self.state = {c.inst: RoiState() for c in self.colours}

    def prepare(self) -> None:
        """Make the cone fit's whole-frame ray table now (a live node, before its first frame):
        made tile by tile on first use it costs 1-3 ms in the frame that first meets a tile."""
        if self.camera_model is not None and self.config.fit_occluded:
            if self._rays is None:
                self._rays = _RayTable(self.camera_model)
            self._rays.fill_all()

    # ------------------------------------------------------------ public

    def process(self, frame_bgr: U8Image) -> list[Detection]:
        """Detections in ``frame_bgr`` (``(H, W, 3)`` uint8 BGR), at most one per instrument."""
        if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
            raise ValueError(
                f"frame must be (H, W, 3) uint8 BGR; got {frame_bgr.shape} {frame_bgr.dtype}"
            )
        cfg = self.config
        self.frames += 1
        found: dict[str, Detection] = {}
        pending: list[ColourRange] = []
        for colour in self.colours:
            st = self.state[colour.inst]
            pred = st.predicted() if cfg.use_roi else None
            det = None
            if pred is not None and st.misses == 0:
                half = max(cfg.roi_min_half_px, int(cfg.roi_radius_factor * st.radius_px) + 4)
                half += int(min(0.5 * np.abs(st.velocity_px).max(), 4 * half))
                det = self._search_roi(frame_bgr, colour, pred, half)
                if det is not None:
                    self.roi_hits += 1
            if det is None:
                pending.append(colour)
            else:
                found[colour.inst] = det
        if pending:
            self.full_searches += 1
            found.update(self._search_full(frame_bgr, pending))
        for colour in self.colours:
            self._update_state(colour.inst, found.get(colour.inst))
        return [found[c.inst] for c in self.colours if c.inst in found]

    # ------------------------------------------------------------ internals

    def _update_state(self, inst: str, det: Detection | None) -> None:
        st = self.state[inst]
        if det is None:
            st.misses += 1
            st.velocity_px = np.zeros(2)
            if st.misses > 1:
                st.uv_px = None
            return
        if st.uv_px is not None and st.misses == 0:
            st.velocity_px = det.uv_px - st.uv_px
        else:
            st.velocity_px = np.zeros(2)
        st.uv_px = det.uv_px.copy()
        st.radius_px = det.radius_px or math.sqrt(det.area_px / math.pi)
        st.misses = 0

    def _mask(self, bgr: U8Image, colour: ColourRange) -> tuple[U8Image, U8Image]:
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        mask = hsv_mask(hsv, colour)
        if self._open is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._open)
        if self._close is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._close)
        return mask, hsv

    def _search_roi(
        self, frame: U8Image, colour: ColourRange, centre_px: NDArray[np.float64], half: int
    ) -> Detection | None:
        h, w = frame.shape[:2]
        cu, cv_ = round(centre_px[0]), round(centre_px[1])
        x0, y0 = max(0, cu - half), max(0, cv_ - half)
        x1, y1 = min(w, cu + half + 1), min(h, cv_ + half + 1)
        if x1 - x0 < 3 or y1 - y0 < 3:
            return None
        return self._best_blob(frame, colour, (x0, y0, x1, y1), centre_px, from_roi=True)

    def _best_blob(
        self,
        frame: U8Image,
        colour: ColourRange,
        roi: tuple[int, int, int, int],
        near_px: NDArray[np.float64] | None,
        from_roi: bool,
    ) -> Detection | None:
        """Best accepted blob in the full-resolution ``roi`` (x0, y0, x1, y1)."""
        cfg = self.config
        x0, y0, x1, y1 = roi
        h, w = frame.shape[:2]
        sub = frame[y0:y1, x0:x1]
        mask, hsv = self._mask(sub, colour)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        best: Detection | None = None
        best_score = -math.inf
        for cnt in contours:
            m = cv2.moments(cnt)
            area = m["m00"]
            if area < cfg.min_area_px or area > cfg.max_area_px:
                continue
            bx, by, bw, bh = cv2.boundingRect(cnt)
            if from_roi and (bx <= 0 or by <= 0 or bx + bw >= x1 - x0 or by + bh >= y1 - y0):
                # The ROI clipped this blob; if it was the marker, the full-frame search finds it.
                continue
            # A blob cut by the image border has a biased centroid; an ROI edge is not a border.
            on_border = bx + x0 <= 0 or by + y0 <= 0 or bx + x0 + bw >= w or by + y0 + bh >= h
            perimeter = cv2.arcLength(cnt, True)
            circularity = (
                min(1.0, 4.0 * math.pi * area / (perimeter * perimeter)) if perimeter > 0 else 0.0
            )
            mu20, mu02, mu11 = m["mu20"] / area, m["mu02"] / area, m["mu11"] / area
            common = math.sqrt(max(0.0, (mu20 - mu02) ** 2 + 4.0 * mu11 * mu11))
            lam_major = (mu20 + mu02 + common) / 2.0
            lam_minor = (mu20 + mu02 - common) / 2.0
            roundness = math.sqrt(max(lam_minor, 0.0) / lam_major) if lam_major > 0 else 0.0
            passes = circularity >= cfg.min_circularity and roundness >= cfg.min_roundness
            radius = math.sqrt(area / math.pi)
            occluded = fitted = False
            uv = np.array([m["m10"] / area + x0, m["m01"] / area + y0])
            if on_border or not passes or roundness < cfg.clean_roundness:
                # Not a clean disc: a shaft or the border may have cut it (its moments would be
                # biased), or it is a stretched outline near the image edge. Fit the outline.
                fit = None
                if cfg.fit_occluded:
                    outline = cnt[:, 0, :].astype(np.float64) + np.array([x0, y0])
                    if self.camera_model is not None:
                        if self._rays is None:
                            self._rays = _RayTable(self.camera_model)
                        fit = _fit_partial_cone(
                            outline,
                            area,
                            self.camera_model,
                            self._rays.rays(outline),
                            self._rays.pixel_angle_rad(outline.mean(axis=0)),
                        )
                    else:
                        fit = _fit_partial_circle(outline, area)
                if fit is not None and 0.0 <= fit[0][0] <= w - 1 and 0.0 <= fit[0][1] <= h - 1:
                    uv, radius, on_circle = fit
                    occluded = on_border or on_circle < 0.9
                    fitted = True
                elif on_border or not passes:
                    continue
            score = area
            if near_px is not None:
                score -= 0.1 * float(np.hypot(*(uv - near_px))) ** 2
            if score > best_score:
                if cfg.centroid == "weighted" and not fitted:
                    uv = self._weighted_centroid(hsv, mask, cnt, colour) + np.array([x0, y0])
                best_score = score
                best = Detection(
                    colour.inst,
                    uv,
                    float(area),
                    float(roundness),
                    float(circularity),
                    from_roi,
                    occluded,
                    float(radius),
                )
        return best

    @staticmethod
    def _weighted_centroid(
        hsv: U8Image, mask: U8Image, cnt: np.ndarray, colour: ColourRange
    ) -> NDArray[np.float64]:
        """Centroid weighted by saturation above the range's floor inside the (dilated) blob."""
        blob = np.zeros_like(mask)
        cv2.drawContours(blob, [cnt], -1, 255, thickness=-1)
        blob = cv2.dilate(blob, np.ones((3, 3), np.uint8))
        sat = hsv[:, :, 1].astype(np.float32)
        floor = float(colour.hsv_low[1])
        weight = np.clip((sat - floor) / max(1.0, 255.0 - floor), 0.0, 1.0) * (blob > 0)
        total = float(weight.sum())
        if total <= 0:
            m = cv2.moments(cnt)
            return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
        ys, xs = np.indices(weight.shape)
        return np.array([(weight * xs).sum() / total, (weight * ys).sum() / total])

    def _search_full(self, frame: U8Image, colours: Sequence[ColourRange]) -> dict[str, Detection]:
        """Whole-frame search on a downsampled image; refine candidates at full resolution."""
        cfg = self.config
        k = cfg.downsample
        h, w = frame.shape[:2]
        small = (
            frame
            if k == 1
            else cv2.resize(frame, (w // k, h // k), interpolation=cv2.INTER_NEAREST)
        )
        hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
        out: dict[str, Detection] = {}
        min_area_small = max(1.0, cfg.min_area_px / (k * k) * 0.5)
        for colour in colours:
            mask = hsv_mask(hsv, colour)
            if self._open is not None and k == 1:
                mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._open)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cands: list[tuple[float, int, int, int, int]] = []
            for cnt in contours:
                bx, by, bw, bh = cv2.boundingRect(cnt)
                area = cv2.contourArea(cnt)
                if max(bw, bh) < 2 and area < min_area_small:
                    continue
                if area * k * k > cfg.max_area_px * 1.5:
                    continue
                # Cheap shape pre-filter at low resolution: long thin blobs are not markers.
                if min(bw, bh) > 0 and max(bw, bh) / min(bw, bh) > 4.0 and max(bw, bh) > 8:
                    continue
                cands.append((area, bx, by, bw, bh))
            cands.sort(reverse=True)
            best: Detection | None = None
            for _area, bx, by, bw, bh in cands[: cfg.candidates]:
                pad = 4 + max(bw, bh) * k // 2
                roi = (
                    max(0, bx * k - pad),
                    max(0, by * k - pad),
                    min(w, (bx + bw) * k + pad),
                    min(h, (by + bh) * k + pad),
                )
                det = self._best_blob(frame, colour, roi, None, from_roi=False)
                if det is not None and (best is None or det.area_px > best.area_px):
                    best = det
            if best is not None:
                out[colour.inst] = best
        return out


def fit_partial_marker(
    outline_px: NDArray[np.float64], area_px: float, camera_model: CameraModel | None
) -> tuple[NDArray[np.float64], float, float] | None:
    """(centre, radius, fraction on the circle) of a blob that is not a clean disc, or None.

    The fit ``Segmenter`` uses for such blobs: a cone of rays with the camera model, else a circle
    in pixels. ``outline_px`` is the blob's external contour, point for point as
    ``cv2.findContours`` (``CHAIN_APPROX_NONE``) gives it, in full-frame pixels.
    """
    if camera_model is not None:
        return _fit_partial_cone(outline_px, area_px, camera_model)
    return _fit_partial_circle(outline_px, area_px)


# Fixed hypothesis table for the circle fit: deterministic results, no random state.
_TRIPLES = np.random.default_rng(12345).random((64, 3))


def _fit_partial_circle(
    pts: NDArray[np.float64], area_px: float
) -> tuple[NDArray[np.float64], float, float] | None:
    """(centre, radius, fraction of the outline on the circle) of a partly hidden marker, or None.

    RANSAC over circles through three outline points (a fixed table of 64 triples), inliers within
    1 px, refined by an algebraic least-squares fit to the inliers. Accepted only when the inliers
    are >= 40 % of the outline and cover >= 210 degrees of arc, the radius is 0.9-2.2 times that of
    a disc of the blob's area, at least 30 % of the circle is visible, and the blob lies inside it.
    """
    n = len(pts)
    if n < 12:
        return None
    idx = np.minimum((_TRIPLES * n).astype(np.int64), n - 1)
    a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    d = 2.0 * (
        a[:, 0] * (b[:, 1] - c[:, 1])
        + b[:, 0] * (c[:, 1] - a[:, 1])
        + c[:, 0] * (a[:, 1] - b[:, 1])
    )
    valid = np.abs(d) > 1e-6
    d = np.where(valid, d, 1.0)
    a2, b2, c2 = (a * a).sum(1), (b * b).sum(1), (c * c).sum(1)
    ux = (a2 * (b[:, 1] - c[:, 1]) + b2 * (c[:, 1] - a[:, 1]) + c2 * (a[:, 1] - b[:, 1])) / d
    uy = (a2 * (c[:, 0] - b[:, 0]) + b2 * (a[:, 0] - c[:, 0]) + c2 * (b[:, 0] - a[:, 0])) / d
    r = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
    r_area = math.sqrt(area_px / math.pi)
    valid &= (r > 0.9 * r_area) & (r < 2.2 * r_area)
    if not valid.any():
        return None
    dist = np.hypot(pts[None, :, 0] - ux[:, None], pts[None, :, 1] - uy[:, None])
    inliers = np.abs(dist - r[:, None]) < 1.0
    counts = np.where(valid, inliers.sum(axis=1), 0)
    h = int(np.argmax(counts))
    if counts[h] < 0.4 * n:
        return None
    on_circle = float(counts[h]) / n
    p = pts[inliers[h]]
    A = np.column_stack([2.0 * p, np.ones(len(p))])
    sol = np.linalg.lstsq(A, (p * p).sum(axis=1), rcond=None)[0]
    centre = sol[:2]
    radius = math.sqrt(max(0.0, float(sol[2] + centre @ centre)))
    if not 0.9 * r_area < radius < 2.2 * r_area or area_px < 0.3 * math.pi * radius * radius:
        return None
    ang = np.arctan2(p[:, 1] - centre[1], p[:, 0] - centre[0])
    arc_bins = len(np.unique(((ang + math.pi) / (2 * math.pi) * 12).astype(np.int64) % 12))
    if arc_bins < 7:
        return None
    inside = np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1]) < radius + 1.5
    if inside.mean() < 0.95:
        return None
    return centre, radius, on_circle


def _cross3(
    a: Sequence[float] | NDArray[np.float64], b: Sequence[float] | NDArray[np.float64]
) -> NDArray[np.float64]:
    """``np.cross`` of two 3-vectors (the same products), without its per-call overhead."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _solve3(m: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """``np.linalg.solve`` of one 3x3 system by Cramer's rule (a tenth of its call overhead);
    None if ``m`` is singular."""
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    y0, y1, y2 = y.tolist()
    c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g  # cofactors of the first row
    det = a * c0 + b * c1 + c * c2
    if not abs(det) > 1e-300:
        return None
    x = [
        y0 * c0 + y1 * (c * h - b * i) + y2 * (b * f - c * e),
        y0 * c1 + y1 * (a * i - c * g) + y2 * (c * d - a * f),
        y0 * c2 + y1 * (b * g - a * h) + y2 * (a * e - b * d),
    ]
    out: NDArray[np.float64] = np.array(x) / det
    return out


class _RayTable:
    """Rays of whole pixels (contour points are whole pixels), made on first use tile by tile.

    The cone fit needs the rays of each blob's outline, about 120 points a frame and marker: a
    table lookup instead of undistorting them again every frame. A tile's rays come from the
    model's own ``pixel_to_ray`` (equal to a per-blob call within its 1e-13 convergence).
    """

    TILE = 64

    def __init__(self, model: CameraModel) -> None:
        self.model = model
        self.width, self.height = model.width_px, model.height_px
        t = self.TILE
        self.table = np.zeros((self.height, self.width, 3))
        self.done = np.zeros(((self.height + t - 1) // t, (self.width + t - 1) // t), dtype=bool)

    def rays(self, pts_px: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """Rays of ``pts_px`` (N, 2) whole pixels inside the image, else None (fit them anew)."""
        u, v = pts_px[:, 0].astype(np.intp), pts_px[:, 1].astype(np.intp)
        if (
            not len(u)
            or u.min() < 0
            or v.min() < 0
            or u.max() >= self.width
            or v.max() >= self.height
            or not (np.array_equal(u, pts_px[:, 0]) and np.array_equal(v, pts_px[:, 1]))
        ):
            return None
        t = self.TILE
        self._made(set(zip((v // t).tolist(), (u // t).tolist(), strict=True)))
        out: NDArray[np.float64] = self.table[v, u]
        return out

    def pixel_angle_rad(self, uv_px: NDArray[np.float64]) -> float | None:
        """Angle between the rays of the whole pixel nearest ``uv_px`` and of its right-hand
        neighbour (the cone fit's pixel size), or None outside the image."""
        u, v = round(float(uv_px[0])), round(float(uv_px[1]))
        if not (0 <= u < self.width - 1 and 0 <= v < self.height):
            return None
        t = self.TILE
        self._made({(v // t, u // t), (v // t, (u + 1) // t)})
        cos_px = float(self.table[v, u] @ self.table[v, u + 1])
        return math.acos(min(1.0, max(-1.0, cos_px)))

    def _made(self, tiles: set[tuple[int, int]]) -> None:
        """Make the tiles ``(tv, tu)`` not made yet."""
        for tv, tu in tiles:
            if not self.done[tv, tu]:
                self._fill(tv, tu)

    def fill_all(self) -> None:
        """Every tile not made yet (each as a first use would make it: the same rays)."""
        for tv, tu in zip(*np.nonzero(~self.done), strict=True):
            self._fill(int(tv), int(tu))

    def _fill(self, tv: int, tu: int) -> None:
        t = self.TILE
        v0, u0 = tv * t, tu * t
        v1, u1 = min(self.height, v0 + t), min(self.width, u0 + t)
        uu, vv = np.meshgrid(np.arange(u0, u1), np.arange(v0, v1))
        pix = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
        self.table[v0:v1, u0:u1] = self.model.pixel_to_ray(pix).reshape(v1 - v0, u1 - u0, 3)
        self.done[tv, tu] = True


def _fit_partial_cone(
    pts_px: NDArray[np.float64],
    area_px: float,
    model: CameraModel,
    rays: NDArray[np.float64] | None = None,
    px_rad: float | None = None,
) -> tuple[NDArray[np.float64], float, float] | None:
    """``_fit_partial_circle`` in ray space: a sphere's outline is a cone of rays ``r . a = cos b``.

    Returns the projected cone axis (the sphere centre's pixel), the radius in pixels and the
    fraction of the outline on the cone. ``rays``: the outline's rays if known (``_RayTable``);
    ``px_rad``: the angle one pixel subtends at the outline's centre, if known.

    It runs on most markers of an oblique camera every frame (about 0.3 ms each), so the small
    solves are written out: the 3x3 hypotheses by Cramer's rule, the refit by its normal
    equations (rays within a few degrees of each other: condition number ~1e4, far from harm).
    """
    n = len(pts_px)
    if n < 12:
        return None
    if rays is None:
        rays = model.pixel_to_ray(pts_px)
    if px_rad is None:
        mid = pts_px.mean(axis=0)
        pair = model.pixel_to_ray(np.array([mid, mid + [1.0, 0.0]]))
        px_rad = math.acos(min(1.0, max(-1.0, float(pair[0] @ pair[1]))))
    if not np.all(np.isfinite(rays)) or px_rad <= 0:
        return None
    idx = np.minimum((_TRIPLES * n).astype(np.int64), n - 1)
    # x with r_i . x = 1 for the hypothesis' three rays: x = (r2 x r3 + r3 x r1 + r1 x r2) / det.
    # (np.cross costs more than its products on 64 rows: they are written out, column-wise.)
    ax, ay, az = rays[idx[:, [1, 2, 0]].ravel()].T
    bx, by, bz = rays[idx[:, [2, 0, 1]].ravel()].T
    crosses = np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=1)
    crosses = crosses.reshape(len(idx), 3, 3)  # per hypothesis: r2 x r3, r3 x r1, r1 x r2
    det = np.einsum("ij,ij->i", rays[idx[:, 0]], crosses[:, 0])
    valid = np.abs(det) > 1e-12
    x = crosses.sum(axis=1) / np.where(valid, det, 1.0)[:, None]
    norm = np.sqrt(np.einsum("ij,ij->i", x, x))
    valid &= norm > 1.0  # cos b < 1
    norm = np.where(valid, norm, 2.0)
    axis = x / norm[:, None]
    beta = np.arccos(1.0 / norm)
    b_area = math.sqrt(area_px / math.pi) * px_rad
    valid &= (beta > 0.9 * b_area) & (beta < 2.2 * b_area) & (axis @ rays.mean(axis=0) > 0)
    if not valid.any():
        return None
    # |angle(ray, axis) - beta| < one pixel, compared as cosines (no arccos on (H, N)).
    dots = axis @ rays.T
    cos_hi = np.cos(np.maximum(beta - px_rad, 0.0))[:, None]
    cos_lo = np.cos(beta + px_rad)[:, None]
    inliers = (dots <= cos_hi) & (dots >= cos_lo)
    counts = np.where(valid, np.count_nonzero(inliers, axis=1), 0)
    h = int(np.argmax(counts))
    if counts[h] < 0.4 * n:
        return None
    on_circle = float(counts[h]) / n
    r_in = rays[inliers[h]]
    sol = _solve3(r_in.T @ r_in, r_in.sum(axis=0))  # least squares r . sol = 1
    if sol is None:
        return None
    sol_norm = math.sqrt(float(sol @ sol))
    a = sol / sol_norm
    b = math.acos(min(1.0, 1.0 / sol_norm))
    radius_px = b / px_rad
    if not 0.9 * b_area < b < 2.2 * b_area or area_px < 0.3 * math.pi * radius_px**2:
        return None
    e1 = _cross3(a, (0.0, 0.0, 1.0) if abs(a[2]) < 0.9 else (1.0, 0.0, 0.0))
    e1 /= math.sqrt(float(e1 @ e1))
    e2 = _cross3(a, e1)
    phi = np.arctan2(r_in @ e2, r_in @ e1)
    arc_bins = len(set((((phi + math.pi) / (2 * math.pi) * 12).astype(np.int64) % 12).tolist()))
    if arc_bins < 7:
        return None
    # Inside the cone (plus 1.5 pixels): angle < b + 1.5 px, compared as cosines.
    if np.count_nonzero(rays @ a > math.cos(b + 1.5 * px_rad)) < 0.95 * n:
        return None
    jac = getattr(model, "project_jacobian", None)
    # One point: the pinhole's float projection (the same u, v as ``project``), else the model's.
    uv = np.array(jac(a.tolist())[:2]) if jac is not None else model.project(a[None, :])[0]
    if not np.all(np.isfinite(uv)):
        return None
    return uv, radius_px, on_circle

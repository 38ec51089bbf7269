"""The laparoscope's image: pybullet's OpenGL renderer (headless via EGL) + our own shading.

One renderer for the GUI's screenshots, the report and the tests. pybullet draws the scene once
per frame into three buffers (colour, depth, segmentation); everything that makes it look like
laparoscopy is numpy / OpenCV post-processing on those buffers:

* per-pixel **class ids** from the segmentation buffer through ``body_classes`` (the one place that
  maps pybullet bodies to anatomy: see ``/work/notes/sim-interface.md``);
* **procedural tissue textures** (liver lobules, gallbladder wall with vessels, fat lobules,
  areolar tissue) sampled tri-planar in patient coordinates rebuilt from the depth buffer, so the
  texture sticks to the tissue when the scope moves;
* **the light at the scope tip**: Lambert with inverse-square fall-off from the tip, computed from
  normals and distances rebuilt from the depth buffer, plus **wet speculars** (Blinn-Phong with a
  sharp lobe, light and eye at the tip) modulated by a wetness map;
* **smoke** from energy (puffs that rise and spread, drawn as soft fog) and **blood that pools**
  (sources that grow and run to the dependent, posterior side as decals);
* the **laparoscopic field**: the round image of the scope's optic in a 16:9 frame, black outside,
  with vignette.

``Renderer.render(scope, w, h)`` returns a ``Frame`` (rgb uint8, class ids, depth mm, patient-frame
points), so the visual CVS judges exactly the image the trainee sees.

pybullet's EGL plugin crashes on meshes created from vertex lists (measured: segfault in
``eglRendererVisualShapeConverter``), so physics creates mesh visuals from OBJ files.
"""

from __future__ import annotations

import functools
import logging
import pkgutil
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.simulator.scope import Laparoscope

log = logging.getLogger("portcas.simulator.render")

# The ducts and arteries (the structures the CVS judges), in class-id order.
TUBULAR = (
    "cystic_duct",
    "cystic_artery",
    "common_hepatic_duct",
    "common_bile_duct",
    "right_hepatic_artery",
    "other_duct",
    "other_artery",
)
# Class ids of the segmentation image (Endoscapes2023-style names).
CLASSES = (
    "background",
    "liver",
    "gallbladder",
    "cystic_plate",
    *TUBULAR,
    "fat",
    "peritoneum",
    "tool",
    "clip",
    "blood",
    "burn",
    "wall",
)
CLASS_ID = {name: i for i, name in enumerate(CLASSES)}

NEAR_MM = 10.0  # also the depth buffer's precision: ~z²/(near·2¹⁶) mm per step
FAR_MM = 500.0

# Colour pairs per texture (display sRGB 0-255): texture value 0 -> first, 1 -> second. Picked from
# laparoscopic footage of the right upper quadrant under a xenon headlight: a dark red-brown liver,
# a pale grey-green gallbladder wall, yellow fat, a whitish film of peritoneum, duct and artery the
# same dull cream under their fat (nothing marks the common bile duct out), pink-tan bowel.
_SRGB: dict[str, tuple[tuple[int, int, int], tuple[int, int, int]]] = {
    "liver": ((56, 24, 17), (112, 50, 35)),
    "gallbladder": ((80, 100, 90), (138, 156, 136)),
    # Acute cholecystitis: an oedematous, hyperaemic wall, dusky red-grey with whitish fibrin.
    "gallbladder_inflamed": ((92, 58, 56), (170, 134, 118)),
    "cystic_plate": ((138, 108, 78), (204, 178, 140)),
    "cystic_duct": ((146, 126, 98), (196, 178, 144)),
    "cystic_artery": ((146, 126, 98), (196, 178, 144)),
    "common_hepatic_duct": ((146, 126, 98), (196, 178, 144)),
    "common_bile_duct": ((146, 126, 98), (196, 178, 144)),
    "right_hepatic_artery": ((146, 126, 98), (196, 178, 144)),
    "other_duct": ((146, 126, 98), (196, 178, 144)),
    "other_artery": ((146, 126, 98), (196, 178, 144)),
    "fat": ((178, 124, 36), (244, 200, 96)),
    "peritoneum": ((196, 178, 160), (238, 228, 214)),
    "blood": ((60, 0, 4), (112, 6, 12)),
    "burn": ((30, 22, 15), (84, 62, 42)),
    "wall": ((92, 54, 46), (150, 104, 90)),
    # The backdrop (``backdrop.py``): what lies below and beside the gallbladder in a patient.
    "bowel": ((150, 88, 74), (222, 160, 136)),
    "colon": ((134, 96, 84), (206, 170, 150)),
    "omentum": ((176, 122, 40), (240, 196, 96)),
}
# Which procedural pattern each texture uses (tubes: striae).
_TEXTURE = {
    "liver": "lobules",
    "gallbladder": "vessels",
    "gallbladder_inflamed": "vessels",
    "cystic_plate": "areolar",
    "fat": "globules",
    "peritoneum": "areolar",
    "wall": "serosa",
    "burn": "areolar",
    "blood": "areolar",
    "bowel": "serosa",
    "colon": "serosa",
    "omentum": "omentum",
}
_TUBE_TEXTURE = "striae"
# Thin films: drawn translucent over what lies behind them (pybullet blends bodies whose alpha < 1;
# the segmentation still sees them whole).
_ALPHA = {"peritoneum": 0.42, "cystic_plate": 0.9}
# Fine vessels painted over a texture: (mask, sRGB colour, opacity).
_VESSELS = {
    "gallbladder": ("vessel_mask", (118, 52, 62), 0.55),
    "gallbladder_inflamed": ("vessel_mask", (140, 30, 40), 0.8),
    "bowel": ("serosa_vessels", (150, 40, 44), 0.5),
    "colon": ("serosa_vessels", (140, 52, 56), 0.35),
    "omentum": ("omentum_vessels", (160, 60, 40), 0.45),
    "fat": ("fat_vessels", (176, 84, 40), 0.35),
    "wall": ("serosa_vessels", (120, 42, 40), 0.3),
}
TILE_MM = 24.0
GAIN_STEPS = 128.0  # the light's gain in 8 bits: 0 to 255/128
TEX_PX = 256


# ---------------------------------------------------------------- procedural textures
def _blur_noise(rng: np.random.Generator, n: int, sigma_px: float) -> np.ndarray:
    import cv2

    # Tileable: blur a noise tile wrapped three by three, keep the centre.
    raw = rng.standard_normal((n, n)).astype(np.float32)
    big = np.tile(raw, (3, 3))
    k = int(6 * sigma_px) | 1
    out = cv2.GaussianBlur(big, (k, k), sigma_px)[n : 2 * n, n : 2 * n]
    out -= out.mean()
    return out / max(float(out.std()), 1e-6)  # type: ignore[no-any-return]


def _cells(rng: np.random.Generator, n: int, n_cells: int) -> np.ndarray:
    """Tileable cell field: distance to the nearest seed over that to the second nearest (0 at
    seeds, ~1 on cell borders)."""
    pts = rng.uniform(0, n, (n_cells, 2))
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    best = np.full((n, n), np.inf, dtype=np.float32)
    second = np.full((n, n), np.inf, dtype=np.float32)
    for px, py in pts:
        dx = np.abs(xx - px)
        dy = np.abs(yy - py)
        d = np.hypot(np.minimum(dx, n - dx), np.minimum(dy, n - dy))
        second = np.where(d < best, best, np.minimum(second, d))
        best = np.minimum(best, d)
    return (best / np.maximum(second, 1e-3)).astype(np.float32)  # type: ignore[no-any-return]


def _vessel_tree(
    rng: np.random.Generator, n: int, count: int, step_px: float, width_px: int, wiggle: float
) -> np.ndarray:
    """Tileable mask (0-1) of thin branching vessels: random walks that fork once in a while."""
    import cv2

    canvas = np.zeros((3 * n, 3 * n), np.float32)
    todo = [
        (rng.uniform(n, 2 * n, 2), rng.uniform(0, 2 * np.pi), width_px, 18) for _ in range(count)
    ]
    while todo:
        p, ang, wpx, steps = todo.pop()
        pts = [p.copy()]
        for _ in range(steps):
            ang += rng.normal(0, wiggle)
            p = p + step_px * np.array([np.cos(ang), np.sin(ang)])
            pts.append(p.copy())
            if wpx > 1 and rng.random() < 0.12:  # a thinner branch
                todo.append((p.copy(), ang + rng.choice([-1, 1]) * rng.uniform(0.5, 1.1), 1, 8))
        poly = np.asarray(pts, np.int32)
        for dx in (-n, 0, n):
            for dy in (-n, 0, n):
                cv2.polylines(canvas, [poly + [dx, dy]], False, 1.0, int(wpx), cv2.LINE_AA)
    return np.clip(cv2.GaussianBlur(canvas, (3, 3), 0.7)[n : 2 * n, n : 2 * n], 0, 1)  # type: ignore[no-any-return]


@functools.lru_cache(maxsize=1)
def textures() -> dict[str, np.ndarray]:
    """Tileable textures (TEX_PX², float32 0-1), one per tissue pattern (seeded, built once)."""
    import cv2

    rng = np.random.default_rng(1995)  # Strasberg's year: any fixed seed
    n = TEX_PX
    out: dict[str, np.ndarray] = {}
    # Liver: blotchy mottle (congestion), fine lobules with darker portal specks, a few pale
    # capsule flecks: what a wet liver shows under the scope's light.
    lob = _cells(rng, n, 260)
    specks = np.clip(_blur_noise(rng, n, 1.0) - 1.8, 0, None)
    out["lobules"] = np.clip(
        0.55
        + 0.16 * (1 - lob)
        + 0.2 * _blur_noise(rng, n, 22)
        + 0.1 * _blur_noise(rng, n, 6)
        - 0.25 * specks,
        0,
        1,
    )
    # Gallbladder wall: a pale, slightly blotchy serosa; the fine vessels are painted on.
    out["vessels"] = np.clip(
        0.55 + 0.16 * _blur_noise(rng, n, 20) + 0.06 * _blur_noise(rng, n, 3), 0, 1
    )
    out["vessel_mask"] = _vessel_tree(rng, n, 9, 8.0, 2, 0.3)
    # Fat: domed lobules (each one bulges and catches the light) parted by darker septa.
    cell = _cells(rng, n, 48)
    dome = np.sqrt(np.clip(1.0 - cell**1.5, 0, 1))
    out["globules"] = np.clip(0.2 + 0.75 * dome + 0.06 * _blur_noise(rng, n, 4), 0, 1)
    out["fat_vessels"] = _vessel_tree(rng, n, 3, 9.0, 1, 0.25)
    # Omentum: larger fat lobules in a veil, with vessels running through it.
    cell = _cells(rng, n, 26)
    dome = np.sqrt(np.clip(1.0 - cell**1.6, 0, 1))
    out["omentum"] = np.clip(0.15 + 0.8 * dome + 0.08 * _blur_noise(rng, n, 10), 0, 1)
    out["omentum_vessels"] = _vessel_tree(rng, n, 5, 10.0, 2, 0.2)
    # Serosa of the bowel: smooth, glossy, gently mottled; vessels come from the mesentery.
    out["serosa"] = np.clip(
        0.55 + 0.1 * _blur_noise(rng, n, 16) + 0.05 * _blur_noise(rng, n, 2), 0, 1
    )
    out["serosa_vessels"] = _vessel_tree(rng, n, 7, 9.0, 1, 0.35)
    # Areolar tissue / peritoneum: fibrous streaks.
    streak = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (1, 31), 0, 6)
    streak = (streak - streak.mean()) / max(float(streak.std()), 1e-6)
    out["areolar"] = np.clip(0.5 + 0.2 * streak + 0.1 * _blur_noise(rng, n, 8), 0, 1)
    # Tubes: faint longitudinal striae and a slow mottle (the chains' links carry texture
    # coordinates that run on along the structure: ``meshes``).
    out["striae"] = np.clip(0.55 + 0.06 * _blur_noise(rng, n, 10) + 0.05 * streak, 0, 1)
    return {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in out.items()}


# ---------------------------------------------------------------- classes
def body_classes(physics: Any) -> dict[int, str]:
    """pybullet body id -> class name for every body the renderer may see.

    The one function that knows how the physics builds the scene (see the interface note); when
    the physics provides ``body_classes()`` itself, that is used.
    """
    own = getattr(physics, "body_classes", None)
    if callable(own):
        return dict(own())
    out: dict[int, str] = {}
    out[int(physics.liver_body)] = "liver"
    out[int(physics.gb)] = "gallbladder"
    for b in (getattr(physics, "wall_body", -1), getattr(physics, "back_body", -1)):
        if b >= 0:
            out[int(b)] = "wall"
    for s, bodies in zip(physics.anatomy.structures, physics.structure_bodies, strict=True):
        name = (
            s.name if s.name in CLASS_ID else ("other_duct" if s.kind == "duct" else "other_artery")
        )
        for b in bodies:
            out[int(b)] = name
    for b in physics.strand_bodies:
        if b >= 0:
            out[int(b)] = "fat"
    for b in physics.attachment_bodies:
        if b >= 0:
            out[int(b)] = "cystic_plate"
    for b in physics.tool_body.values():
        out[int(b)] = "tool"
    for b, kind in getattr(physics, "mark_kinds", {}).items():
        out[int(b)] = kind
    for b in physics.marks:
        out.setdefault(int(b), "clip")
    return out


def class_lut(classes: dict[int, str]) -> np.ndarray:
    n = max(classes, default=0) + 2
    lut = np.zeros(n, dtype=np.uint8)
    for b, name in classes.items():
        lut[b] = CLASS_ID[name]
    return lut


# ---------------------------------------------------------------- effects state
@dataclass
class Puff:
    p_mm: np.ndarray
    t0_s: float


@dataclass
class BloodSource:
    p_mm: np.ndarray
    t0_s: float
    rate: float = 1.0  # relative growth speed
    stopped_s: float | None = None


@dataclass
class Effects:
    """Smoke and blood, advanced from the simulator's state every frame."""

    puffs: list[Puff] = field(default_factory=list)
    blood: list[BloodSource] = field(default_factory=list)
    t_s: float = 0.0
    smoke_life_s: float = 5.0
    max_puffs: int = 40

    def energy_at(self, p_mm: np.ndarray, t_s: float) -> None:
        """Energy in contact at ``p_mm``: a new puff (at most one per 0.1 s)."""
        if self.puffs and t_s - self.puffs[-1].t0_s < 0.1:
            return
        self.puffs.append(Puff(np.asarray(p_mm, float).copy(), t_s))
        del self.puffs[: -self.max_puffs]

    def bleed_at(self, p_mm: np.ndarray, t_s: float, rate: float = 1.0) -> None:
        self.blood.append(BloodSource(np.asarray(p_mm, float).copy(), t_s, rate))

    def advance(self, t_s: float) -> None:
        self.t_s = t_s
        self.puffs = [p for p in self.puffs if t_s - p.t0_s < self.smoke_life_s]

    def pool_radius_mm(self, b: BloodSource) -> float:
        end = self.t_s if b.stopped_s is None else b.stopped_s
        return float(min(22.0, 2.5 + 3.2 * np.sqrt(max(0.0, end - b.t0_s) * b.rate)))


@dataclass
class Frame:
    """One rendered laparoscope image and the buffers it came from."""

    rgb: np.ndarray  # (H, W, 3) uint8
    classes: np.ndarray | None  # (H, W) uint8 class ids (CLASSES); with segmentation only
    depth_mm: np.ndarray | None  # (H, W) float32 mm along the view axis; with segmentation only
    field: np.ndarray  # (H, W) bool: inside the scope's round field
    instances: np.ndarray | None = (
        None  # (H, W) int32 pybullet body id (-1 none); with segmentation
    )


# ---------------------------------------------------------------- the renderer
def load_egl(client: Any) -> bool:
    """Load pybullet's headless OpenGL (EGL) renderer into ``client``; False if unavailable.

    Must run before the scene's bodies are created (the plugin only draws bodies made after it).
    """
    loader = pkgutil.get_loader("eglRenderer")
    if loader is None:
        log.warning("pybullet's eglRenderer is not installed; using the software renderer")
        return False
    from services.simulator.physics import _stdout_to_stderr

    try:
        with _stdout_to_stderr():
            plugin = client.loadPlugin(loader.get_filename(), "_eglRendererPlugin")  # type: ignore[attr-defined]
    except Exception as exc:
        log.warning("pybullet's EGL renderer did not load (%s); using the software renderer", exc)
        return False
    if plugin < 0:
        log.warning("pybullet's EGL renderer did not load; using the software renderer")
        return False
    egl_shadow_map_off(loader.get_filename())
    return True


@functools.cache
def _elf_symbol(path: str, name: str) -> tuple[int, int] | None:
    """(value, size) of the symbol ``name`` in an ELF64 little-endian file's ``.symtab``."""
    import struct

    with open(path, "rb") as fh:
        data = fh.read()
    if data[:6] != b"\x7fELF\x02\x01":
        return None
    (shoff,) = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
    sections = [
        struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)
    ]
    key = name.encode()
    for sh in sections:
        if sh[1] != 2:  # SHT_SYMTAB (the full table: the plugin's statics are not exported)
            continue
        strtab = sections[sh[6]]
        str0, off, size, entsize = strtab[4], sh[4], sh[5], sh[9] or 24
        for k in range(off, off + size, entsize):
            st_name, _, _, _, value, sym_size = struct.unpack_from("<IBBHQQ", data, k)
            end = data.find(b"\0", str0 + st_name)
            if data[str0 + st_name : end] == key:
                return int(value), int(sym_size)
    return None


def egl_shadow_map_off(path: str) -> bool:
    """Switch off the shadow map of pybullet's EGL renderer (loaded from ``path``); True if done.

    The plugin's OpenGL renderer draws the whole scene into a 4096x4096 shadow map before every
    image, whatever ``getCameraImage(shadow=0)`` says (that flag does not reach it, and the
    renderer's ``useShadowMap`` switch is set only by pybullet's GUI). Our light is a headlight at
    the scope tip, which casts no visible shadows, so the pass is pure cost: measured 11 ms of a
    16x16 image's 12 ms, and 54 -> 25 ms for the full scene at 624x540 (same image within 0.25
    levels on average). The switch is a one-byte global in the plugin; it is found through the
    library's symbol table and the address it is mapped at (again at every load: a client that
    disconnects may unload the plugin), and written only if it reads 0 or 1.
    """
    import ctypes
    import os

    try:
        sym = _elf_symbol(path, "useShadowMap")
        real = os.path.realpath(path)
        base = None
        with open("/proc/self/maps", encoding="ascii", errors="replace") as maps:
            for line in maps:
                parts = line.split()
                if len(parts) >= 6 and parts[5] == real and int(parts[2], 16) == 0:
                    base = int(parts[0].split("-")[0], 16)
                    break
    except OSError as exc:
        log.info("EGL shadow map left on (%s)", exc)
        return False
    if sym is None or sym[1] != 1 or base is None:
        log.info("EGL shadow map left on (no useShadowMap flag found in %s)", path)
        return False
    flag = ctypes.c_uint8.from_address(base + sym[0])
    if flag.value not in (0, 1):
        log.info("EGL shadow map left on (useShadowMap reads %d)", flag.value)
        return False
    flag.value = 0
    return True


# The textures are mapped by a planar projection along the scope's usual line of sight, so the
# surfaces the trainee looks at are the least stretched (mm -> texture repeats).
UV_AXIS = np.array([0.0, 0.82, -0.57])
_UV_E1 = np.array([1.0, 0.0, 0.0])
_UV_E2 = np.cross(UV_AXIS, _UV_E1)


def planar_uvs(vertices_mm: np.ndarray, tile_mm: float = TILE_MM) -> np.ndarray:
    """Texture coordinates (V, 2) of vertices (V, 3) mm: projection along ``UV_AXIS``."""
    v = np.asarray(vertices_mm, dtype=np.float64)
    return np.stack([v @ _UV_E1, v @ _UV_E2], axis=1) / tile_mm  # type: ignore[no-any-return]


def write_textured_obj(
    path: Any,
    vertices: np.ndarray,
    faces: np.ndarray,
    vertices_mm: np.ndarray,
    texture: str | None = None,
    uv: np.ndarray | None = None,
    smooth: bool = False,
    normals: np.ndarray | None = None,
) -> Any:
    """Wavefront OBJ with texture coordinates (``vertices`` as pybullet gets them; UVs (V, 2) as
    given, else the planar projection of the vertices in mm); with ``smooth``, vertex normals
    (area-weighted face normals: pybullet shades a mesh without normals flat, facet by facet);
    ``normals`` (V, 3): those vertex normals instead.

    With ``texture`` (a class name) the OBJ names a material whose map is that class's texture:
    the only way a soft body gets a texture in pybullet's EGL renderer (``changeVisualShape``
    does not reach it; without a map it renders black).
    """
    from pathlib import Path

    import cv2

    p = Path(path)
    uv = planar_uvs(vertices_mm) if uv is None else np.asarray(uv, dtype=np.float64)
    lines = []
    if texture is not None:
        png = p.with_name(f"{p.stem}_{texture}.png")
        cv2.imwrite(str(png), texture_image(texture)[:, :, ::-1])
        mtl = p.with_suffix(".mtl")
        mtl.write_text(f"newmtl tissue\nKd 1 1 1\nmap_Kd {png.name}\n", encoding="ascii")
        lines += [f"mtllib {mtl.name}", "usemtl tissue"]
    lines += [f"v {q[0]:.7f} {q[1]:.7f} {q[2]:.7f}" for q in np.asarray(vertices, dtype=np.float64)]
    lines += [f"vt {t[0]:.5f} {t[1]:.5f}" for t in uv]
    fs = np.asarray(faces, dtype=np.int64)
    if smooth or normals is not None:
        if normals is not None:
            vn = np.asarray(normals, dtype=np.float64)
        else:
            v = np.asarray(vertices_mm, dtype=np.float64)
            fn = np.cross(v[fs[:, 1]] - v[fs[:, 0]], v[fs[:, 2]] - v[fs[:, 0]])
            vn = np.zeros_like(v)
            for k in range(3):
                np.add.at(vn, fs[:, k], fn)
            vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        lines += [f"vn {q[0]:.4f} {q[1]:.4f} {q[2]:.4f}" for q in vn]
        lines += [
            f"f {a + 1}/{a + 1}/{a + 1} {b + 1}/{b + 1}/{b + 1} {c + 1}/{c + 1}/{c + 1}"
            for a, b, c in fs
        ]
    else:
        lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in fs]
    p.write_text("\n".join(lines) + "\n", encoding="ascii")
    return p


def texture_image(name: str) -> np.ndarray:
    """The colour texture (TEX_PX, TEX_PX, 3) uint8 RGB of texture ``name`` (sRGB): a class name
    or a backdrop tissue (``bowel``, ``colon``, ``omentum``)."""
    tex = textures()
    lo, hi = (np.array(c, np.float32) for c in _SRGB.get(name, _SRGB["wall"]))
    t = tex[_TEXTURE.get(name, _TUBE_TEXTURE)]
    img = lo + (hi - lo) * t[:, :, None]
    if name in _VESSELS:
        mask, colour, opacity = _VESSELS[name]
        vm = opacity * tex[mask][:, :, None]
        img = img * (1 - vm) + vm * np.array(colour, np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)  # type: ignore[no-any-return]


class Renderer:
    """Renders the laparoscope view of one ``Physics`` (see the module docstring)."""

    def __init__(
        self,
        physics: Any,
        shading_scale: int = 2,
        effects: Effects | None = None,
        gl_scale: float = 1.0,
    ) -> None:
        self.physics = physics
        # < 1: pybullet draws at gl_scale x the output size and the image is upscaled (faster on
        # llvmpipe, softer); the visual CVS always renders at full size.
        self.gl_scale = float(np.clip(gl_scale, 0.25, 1.0))
        self.effects = effects if effects is not None else Effects()
        self.hardware = bool(getattr(physics, "egl", False))
        self.shading_scale = max(1, int(shading_scale))
        self.textures = textures()
        self._rays: dict[tuple[int, int, float], np.ndarray] = {}
        self._field: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._textured: dict[int, str] = {}
        self._n_bodies = -1
        self._prepared_bodies = -1
        # Segmentation images over the field's columns too (outside them: background, as the
        # scope shows nothing there). Measured: the visual CVS judges the 24 labelled states of
        # the bench exactly as on whole frames (same verdicts, same evidence numbers).
        self.crop_segmentation = True
        self.last_gl_s = 0.0  # wall time of the last pybullet (OpenGL) pass
        self._tex_ids: dict[str, int] = {}
        x = np.arange(256, dtype=np.float32) / 255.0
        # Display curve: a soft shoulder so wet highlights bloom instead of clipping hard.
        self._lut = np.clip(255.0 * x * 1.2 / (1.0 + 0.2 * x), 0, 255).astype(np.uint8)

    # ---------------------------------------------------------------- textures on bodies
    def _texture_id(self, name: str) -> int:
        if name not in self._tex_ids:
            import cv2

            path = self.physics._dir / f"tex_{name}.png"
            cv2.imwrite(str(path), texture_image(name)[:, :, ::-1])
            self._tex_ids[name] = int(self.physics.c.loadTexture(str(path)))
        return self._tex_ids[name]

    def prepare(self, max_bodies: int) -> bool:
        """Texture up to ``max_bodies`` more bodies (and load at most one new texture); True
        once every body is textured. The simulator calls this once a frame until it is done, so
        the first image (often the CVS time-out's doublet) does not stall a frame with it."""
        if self._prepared_bodies == self.physics.c.getNumBodies():
            return True
        self._apply_textures(body_classes(self.physics), max_bodies, max_new_textures=1)
        pending = self._apply_textures(body_classes(self.physics), 0, max_new_textures=0)
        if not pending:
            self._prepared_bodies = self.physics.c.getNumBodies()
        return not pending

    def _apply_textures(
        self,
        classes: dict[int, str],
        max_bodies: int | None = None,
        max_new_textures: int | None = None,
    ) -> int:
        """Give each body its class's texture (a backdrop body its own: ``physics.backdrop``),
        at most ``max_bodies`` bodies and ``max_new_textures`` textures loaded now; returns how
        many are still to do."""
        c = self.physics.c
        own: dict[int, str] = getattr(self.physics, "backdrop", {})
        done = 0
        todo = 0
        for b, cls in classes.items():
            name = own.get(b, cls)
            # Metal keeps its own colour.
            if self._textured.get(b) == name or name in ("tool", "clip", "background"):
                continue
            new = name not in self._tex_ids
            if (max_bodies is not None and done >= max_bodies) or (
                new and max_new_textures is not None and max_new_textures <= 0
            ):
                todo += 1
                continue
            if new and max_new_textures is not None:
                max_new_textures -= 1
            done += 1
            self._textured[b] = name
            try:
                c.changeVisualShape(
                    b,
                    -1,
                    textureUniqueId=self._texture_id(name),
                    rgbaColor=[1, 1, 1, _ALPHA.get(name, 1.0)],
                )
            except self.physics.pb.error:  # a body removed since: nothing to texture
                continue
        return todo

    # ---------------------------------------------------------------- pybullet pass
    def _buffers(
        self, scope: Laparoscope, w: int, h: int, segmentation: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        import cv2

        from services.simulator.physics import _stdout_to_stderr

        pb, c = self.physics.pb, self.physics.c
        eye = scope.tip_mm * 1e-3
        target = scope.look_at_mm() * 1e-3
        view = c.computeViewMatrix(eye.tolist(), target.tolist(), scope.up_dir.tolist())
        proj = c.computeProjectionMatrixFOV(scope.fov_deg, w / h, NEAR_MM * 1e-3, FAR_MM * 1e-3)
        # The segmentation pass costs pybullet a second draw (measured: ~40 % of the frame at
        # 960x540); the trainee's live image does not need it, the visual CVS does.
        flags = (
            pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX
            if segmentation
            else pb.ER_NO_SEGMENTATION_MASK
        )
        with _stdout_to_stderr():  # the EGL plugin prints on stdout (ours is --json)
            _, _, rgba, depth, seg = c.getCameraImage(
                w,
                h,
                view,
                proj,
                renderer=pb.ER_BULLET_HARDWARE_OPENGL if self.hardware else pb.ER_TINY_RENDERER,
                flags=flags,
                shadow=0,
                # The light is at the scope tip: shade against the view direction (a headlight).
                lightDirection=(-scope.view_dir).tolist(),
                lightAmbientCoeff=0.25,
                lightDiffuseCoeff=0.75,
                lightSpecularCoeff=0.0,
            )
        # Contiguous RGB (OpenCV copies a strided view slowly: measured 2.7 -> 1.2 ms a frame).
        rgb = cv2.cvtColor(
            np.reshape(np.asarray(rgba, dtype=np.uint8), (h, w, 4)), cv2.COLOR_RGBA2RGB
        )
        d = np.reshape(np.asarray(depth, dtype=np.float32), (h, w))
        s = np.reshape(np.asarray(seg, dtype=np.int32), (h, w)) if segmentation else None
        return rgb, d, s

    def _ray_z(self, w: int, h: int, fov_deg: float) -> np.ndarray:
        """Per-pixel camera-frame ray (x right, y up, z forward) scaled to z = 1: (h, w, 3)."""
        key = (w, h, fov_deg)
        if key not in self._rays:
            f = 0.5 * h / np.tan(np.radians(fov_deg) / 2)
            xs = (np.arange(w, dtype=np.float32) + 0.5 - w / 2) / f
            ys = (h / 2 - np.arange(h, dtype=np.float32) - 0.5) / f
            X, Y = np.meshgrid(xs, ys)
            self._rays[key] = np.stack([X, Y, np.ones_like(X)], axis=2).astype(np.float32)
        return self._rays[key]

    def _field_mask(self, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
        """The round optic field (bool) and its vignette (float32) for a w x h frame."""
        key = (w, h)
        if key not in self._field:
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            radius = 0.56 * h if w > h else 0.5 * w  # a 16:9 frame crops the circle top and bottom
            r = np.hypot(xx - w / 2 + 0.5, yy - h / 2 + 0.5) / radius
            edge = np.clip((1.0 - r) / 0.012, 0.0, 1.0)
            vignette = (1.0 - 0.45 * r**2.4) * edge
            self._field[key] = (r < 1.0, vignette.astype(np.float32))
        return self._field[key]

    def classes_image(self, seg: np.ndarray) -> np.ndarray:
        """Class ids (H, W) uint8 from pybullet's segmentation buffer."""
        lut = class_lut(body_classes(self.physics))
        uid = seg & 0xFFFFFF
        uid = np.where((seg < 0) | (uid >= len(lut)), len(lut) - 1, uid)
        return lut[uid]  # type: ignore[no-any-return]

    # ---------------------------------------------------------------- the image
    def field_columns(self, w: int, h: int) -> tuple[int, int]:
        """The first column and the width of the optic's round field in a w x h frame.

        Outside the field the image is black, so the live image is drawn over these columns
        only: the same rays (same vertical field of view, the frustum cropped at the sides), the
        same pixels. The crop starts on a multiple of 8 columns so the coarser shading and smoke
        grids are sub-grids of the whole frame's.
        """
        if w <= h:
            return 0, w
        half = int(np.ceil(0.56 * h)) + 8  # the field's radius and a margin for the upsampling
        k = max(0, (w - 2 * half) // 16)
        return 8 * k, w - 16 * k

    def _statics(self, ws: int, hs: int, fov_deg: float) -> tuple[np.ndarray, ...]:
        """Per shading-grid size: the rays' slopes x, y (z = 1) and length, the light's spot
        cone and the vignette."""
        key = (ws, hs, fov_deg, "statics")
        if key not in self._rays:
            rays = self._ray_z(ws, hs, fov_deg)
            x, y = np.ascontiguousarray(rays[:, :, 0]), np.ascontiguousarray(rays[:, :, 1])
            length = np.sqrt(x * x + y * y + 1.0)
            spot = (1.0 - 0.3 * (x * x + y * y)).astype(np.float32)
            vig = self._field_mask(ws, hs)[1]
            self._rays[key] = np.stack([x, y, length, spot, vig]).astype(np.float32)  # type: ignore[index]
        x, y, length, spot, vig = self._rays[key]  # type: ignore[index]
        return x, y, length, spot, vig

    def render(
        self,
        scope: Laparoscope,
        width_px: int = 960,
        height_px: int = 540,
        segmentation: bool = False,
    ) -> Frame:
        """The laparoscope image; with ``segmentation`` also the class-id image (visual CVS).

        pybullet draws only the field's columns (``field_columns``); the image is pasted into a
        black frame, and the segmentation buffers into background (``crop_segmentation``
        False: the whole frame).
        """
        import cv2

        w, h = int(width_px), int(height_px)
        if hasattr(scope, "frame_axes"):
            # The scope's axes once per image: the laparoscope recomputes its rotations at every
            # call, and the pass, the shading, smoke and blood each ask for them.
            from services.simulator.visual_cvs import FreeCamera

            tip, _, up, view = scope.frame_axes()
            scope = FreeCamera(tip, view, up, scope.fov_deg)
        if self._n_bodies != self.physics.c.getNumBodies() or segmentation:
            self._apply_textures(body_classes(self.physics))
            self._n_bodies = self.physics.c.getNumBodies()
        full = segmentation and not self.crop_segmentation
        x0, wc = (0, w) if full else self.field_columns(w, h)
        t0 = time.perf_counter()
        if self.gl_scale < 1.0 and not segmentation:
            gw, gh = max(16, round(wc * self.gl_scale)), max(9, round(h * self.gl_scale))
            rgb_pb, d, seg = self._buffers(scope, gw, gh, False)
            rgb_pb = cv2.resize(rgb_pb, (wc, h), interpolation=cv2.INTER_LINEAR)
            d = cv2.resize(d, (wc, h), interpolation=cv2.INTER_NEAREST)
        else:
            rgb_pb, d, seg = self._buffers(scope, wc, h, segmentation)
        self.last_gl_s = time.perf_counter() - t0
        shaded = self._shade(rgb_pb, d, scope, wc, h)

        def whole(a: np.ndarray, fill: float) -> np.ndarray:
            """The w-wide frame from the field's columns (``fill`` outside them)."""
            if wc == w:
                return a
            shape = (h, w, *a.shape[2:])
            out = np.zeros(shape, a.dtype) if fill == 0 else np.full(shape, fill, a.dtype)
            out[:, x0 : x0 + wc] = a
            return out

        out = whole(shaded, 0)
        if segmentation:  # outside the field: nothing seen (background, far, no body)
            d = whole(d, 1.0)
            seg = whole(seg, -1) if seg is not None else None
        inside, _ = self._field_mask(w, h)
        cls = self.classes_image(seg) if seg is not None else None
        n, f = NEAR_MM, FAR_MM
        z = (f * n / (f - (f - n) * d)).astype(np.float32) if segmentation else None
        inst = None if seg is None else np.where(seg < 0, -1, seg & 0xFFFFFF).astype(np.int32)
        return Frame(out, cls, z, inside, inst)

    def _shade(
        self, rgb_pb: np.ndarray, d: np.ndarray, scope: Laparoscope, w: int, h: int
    ) -> np.ndarray:
        """Light at the scope tip, wet speculars, blood, smoke and the field on pybullet's
        colour and depth buffers (w x h): the displayed image (h, w, 3) uint8.

        float32 throughout; the light varies smoothly, so it is computed on a grid
        ``shading_scale`` times coarser and upsampled (3 channels in one resize).
        """
        import cv2

        k = self.shading_scale
        ds = d[::k, ::k]
        n, f = NEAR_MM, FAR_MM
        z_raw = np.float32(f * n) / (np.float32(f) - np.float32(f - n) * ds)
        # The depth buffer is quantised: smooth it before differentiating, or far, grazing
        # surfaces show stair-step normals. The light's fall-off takes the sharp depth (smoothed,
        # a near edge over a far background would get a dark rim, like an ink outline).
        zs = cv2.GaussianBlur(z_raw, (9, 9), 2.5)
        hs, ws = zs.shape
        a, b, rn, spot, vig = self._statics(ws, hs, scope.fov_deg)
        # Normals from the depth's gradient: with P = z (a, b, 1) (a, b the ray's slopes, f_s the
        # grid's focal length in pixels), dP/du x dP/dv is parallel to (z_u, -z_v, b z_v - a z_u
        # - z / f_s), and its dot with the ray (a, b, 1) is -z / f_s. The Sobel taps (ksize 1)
        # give 2 z_u and 2 z_v.
        two_z_f = zs * np.float32(1.0 / (0.25 * hs / np.tan(np.radians(scope.fov_deg) / 2)))
        sx = cv2.Sobel(zs, cv2.CV_32F, 1, 0, ksize=1)
        sy = cv2.Sobel(zs, cv2.CV_32F, 0, 1, ksize=1)
        nz = b * sy - a * sx - two_z_f
        nn = cv2.sqrt(sx * sx + sy * sy + nz * nz)
        ndl = two_z_f / (nn * rn + np.float32(1e-6))
        dist = z_raw * rn
        # Inverse-square fall-off from the tip (the camera's gain is set for ~80 mm), and a light
        # cone a little narrower than the optic's field.
        q = np.float32(80.0) / np.maximum(dist, np.float32(12.0))
        irr = np.minimum(q * q * spot, np.float32(3.0))
        # Crevices and what lies behind an edge (the bed under the liver's inferior border, the
        # gaps between bowel loops) get less of the headlight's scattered light: darken where a
        # point is deeper than its neighbourhood (depth unsharp masking, a cheap ambient
        # occlusion).
        behind = (zs - cv2.blur(zs, (31, 31))) / zs
        irr *= 1.0 - 0.45 * np.clip(12.5 * behind, 0.0, 1.0)
        # An edge standing in front of what lies behind it (the liver's thin inferior border, a
        # bowel loop's flank) catches the light on its wet rim.
        irr *= 1.0 + 0.35 * np.clip(-20.0 * behind - 0.5, 0.0, 1.0)
        # The wet film follows the tissue's relief: the texture's fine detail (lobules, vessels,
        # fat lobules) tilts the mirror a little, so the glints break up along it.
        lum = np.ascontiguousarray(rgb_pb[::k, ::k, 0])  # red: the textures' widest range
        relief = cv2.subtract(lum, cv2.blur(lum, (5, 5)), dtype=cv2.CV_32F)
        ndl = np.clip(cv2.scaleAdd(relief, 0.0016, ndl), 0.0, 1.0)
        # Wet tissue: a broad sheen plus a sharp glint (the fluid film is a mirror): powers by
        # repeated squaring (ndl^16 and ndl^140 = ndl^128 ndl^8 ndl^4).
        n2 = ndl * ndl
        n4 = n2 * n2
        n8 = n4 * n4
        n16 = n8 * n8
        n128 = n16 * n16
        n128 *= n128
        n128 *= n128
        spec = (0.12 * n16 + 0.55 * (n128 * n8 * n4)) * np.minimum(irr, 2.0)
        # Gain in display space: (albedo * irr)^(1/2.2) = rgb * irr^(1/2.2).
        gain = cv2.pow(0.8 * irr, 1 / 2.2) * vig
        # In display space, with a toe: the faintest sheen (below ~0.4 % linear) would lift every
        # surface by ~15 levels, and its absence along silhouettes (normals turned away by the
        # smoothed depth) drew dark outlines round every tube.
        spec = (255.0 / 0.92) * np.maximum(cv2.pow(np.clip(spec, 0, 1), 1 / 2.2) - 0.08, 0) * vig
        # Nothing drawn there: black (under any smoke too), decided on the shading grid.
        bg = ds >= 0.99999
        gain[bg] = 0.0
        spec[bg] = 0.0
        # Everything folds into two maps on the shading grid, per channel: the displayed colour
        # is rgb * G + S, so the full-resolution work is one multiply and one add. The gain is
        # grey; the specular light has a colour per channel (single-channel maps until merged).
        sc = [spec, spec * np.float32(0.97), spec * np.float32(0.92)]
        if self.effects.blood:
            # Pooled blood replaces the tissue's colour (albedo) and is glossier than tissue.
            m = self._blood(zs, scope)
            gloss = 1.0 + 1.5 * m
            mg = m * gain
            sc = [
                c * gloss + np.float32(v) * mg for c, v in zip(sc, (150.0, 8.0, 12.0), strict=True)
            ]
            gain = gain * (1.0 - m)
        if self.effects.puffs:
            # Smoke over everything: col (1 - fog) + grey fog.
            fog = cv2.resize(self._fog(scope, w, h), (ws, hs), interpolation=cv2.INTER_LINEAR)
            keep = 1.0 - fog
            gain = gain * keep
            sc = [
                c * keep + np.float32(v) * fog
                for c, v in zip(sc, (150.0, 144.0, 140.0), strict=True)
            ]
        g3 = cv2.merge((gain, gain, gain))
        s3 = cv2.merge(sc)
        # Full resolution in 8 bits (OpenCV, saturating): the gain in steps of 1/GAIN_STEPS (it
        # stays below 2), the specular light in display levels; upsampled, then rgb * G + S.
        size = (w, h)
        g8 = cv2.resize(
            cv2.convertScaleAbs(g3, alpha=GAIN_STEPS), size, interpolation=cv2.INTER_LINEAR
        )
        s8 = cv2.resize(cv2.convertScaleAbs(s3), size, interpolation=cv2.INTER_LINEAR)
        col = cv2.add(cv2.multiply(rgb_pb, g8, scale=1.0 / GAIN_STEPS), s8)
        return cv2.LUT(col, self._lut)  # type: ignore[no-any-return]

    @staticmethod
    def _rotation(scope: Laparoscope) -> np.ndarray:
        """Patient-from-camera rotation (columns: right, up, view)."""
        return np.stack([scope.right_dir, scope.up_dir, scope.view_dir], axis=1).astype(np.float32)

    def _blood(self, zs: np.ndarray, scope: Laparoscope) -> np.ndarray:
        """Blood pools (mask 0-1 at the shading grid): round each source and down towards the
        dependent (posterior, -z) side."""
        fx = self.effects
        hs, ws = zs.shape
        P = self._ray_z(ws, hs, scope.fov_deg) * zs[:, :, None]
        Pw = P @ self._rotation(scope).T + scope.tip_mm.astype(np.float32)
        pool = np.zeros(zs.shape, np.float32)
        for b in fx.blood:
            r = fx.pool_radius_mm(b)
            d = Pw - b.p_mm.astype(np.float32)
            horiz = np.hypot(d[:, :, 0], d[:, :, 1])
            # Blood runs down: the pool reaches further below the source than above it.
            below = np.clip(-d[:, :, 2], 0.0, 3 * r)
            above = np.clip(d[:, :, 2], 0.0, None)
            reach = horiz + 2.5 * above - 0.5 * below
            pool = np.maximum(pool, np.clip((r - reach) / 1.5, 0.0, 1.0))
        pool[zs >= 0.999 * FAR_MM] = 0.0
        return pool.astype(np.float32)  # type: ignore[no-any-return]

    def _fog(self, scope: Laparoscope, w: int, h: int) -> np.ndarray:
        """Surgical smoke at 1/8 of w x h: each puff rises (anterior) and spreads, soft grey fog
        (0-0.85, faded with the vignette)."""
        import cv2

        fx = self.effects
        sw, sh = max(w // 8, 8), max(h // 8, 8)
        age = fx.t_s - np.array([p.t0_s for p in fx.puffs])
        centres = np.array([p.p_mm for p in fx.puffs]) + age[:, None] * np.array([0.0, 3.0, 6.0])
        px, zc = scope.project(centres, sw, sh)  # puffs rise towards the wall and spread
        ok = zc > 1.0
        f_px = 0.5 * sh / np.tan(np.radians(scope.fov_deg) / 2)
        radius_px = (3.0 + 9.0 * age[ok]) * f_px / zc[ok]
        density = 0.3 * np.exp(-age[ok] / 2.0)
        xs = np.arange(sw, dtype=np.float32)
        ys = np.arange(sh, dtype=np.float32)
        gx = np.exp(-((xs[None] - px[ok, :1]) ** 2) / (2 * radius_px[:, None] ** 2 + 1e-3))
        gy = np.exp(-((ys[None] - px[ok, 1:]) ** 2) / (2 * radius_px[:, None] ** 2 + 1e-3))
        fog = np.einsum("p,py,px->yx", density, gy, gx).astype(np.float32)
        key = (w, h, "fog")
        if key not in self._field:
            vig = cv2.resize(self._field_mask(w, h)[1], (sw, sh), interpolation=cv2.INTER_AREA)
            self._field[key] = (vig, vig)
        fog *= self._field[key][0]
        return np.clip(fog, 0, 0.85)  # type: ignore[no-any-return]

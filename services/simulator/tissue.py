"""Connected anatomy: the cystic duct, the artery and the fat follow the gallbladder (pure numpy).

The structures entering the gallbladder are fixed at their far end (the junction with the bile
duct, the branch from the hepatic artery) and carried at their gallbladder end by the neck
(Hartmann's pouch). They are skinned to the neck's displacement ``d_neck`` (3,): a point at arc
fraction ``s`` (0 at the gallbladder) moves by ``(1 - s) ** SKIN_POWER * d_neck``, so lateral
traction on the infundibulum swings the duct and artery out and opens the hepatocystic triangle,
as in a real LC. Strand (fat) ends ride on the structure point or the gallbladder wall they are
tied to. The duct's far end tents the junction, and the common hepatic / bile ducts near it move
with it (``JUNCTION_TENT``); the hepatic artery stays put.

``d_neck`` is measured by the simulator from the gallbladder's nodes (``neck_displacement_mm``);
the scripted procedures predict it from the traction they apply (``Skin.apply`` with the
traction), which is what a trainee sees and aims at.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from services.simulator.anatomy import Anatomy, Strands, Structure

SKIN_POWER = 0.6
# Traction on the infundibulum tents the cystic duct's junction with the bile duct: the junction
# moves this share of the neck's displacement, and the common hepatic / bile duct with it,
# fading over TENT_MM along them (in a real LC this is how the bile duct gets pulled up into the
# cystic duct's line).
JUNCTION_TENT = 0.2
TENT_MM = 12.0
TENTING = ("common_hepatic_duct", "common_bile_duct")
NECK_T = 0.35  # wall points beyond this axial fraction do not follow the neck
STRAND_BIND_MM = 6.0


@dataclass(frozen=True)
class Skin:
    """Weights of every moving point on the neck displacement."""

    structure_w: tuple[np.ndarray, ...]  # per structure (K,) (zeros for fixed structures)
    strand_w0: np.ndarray  # (S,) weight of each strand's first end
    strand_w1: np.ndarray  # (S,)
    neck_nodes: np.ndarray  # gallbladder node indices whose mean displacement is d_neck

    def apply(
        self, anatomy: Anatomy, d_neck_mm: np.ndarray
    ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """Structure polylines, strand first and second ends for a neck displacement (3,)."""
        d = np.asarray(d_neck_mm, dtype=np.float64)
        pts = [
            s.points_mm + w[:, None] * d
            for s, w in zip(anatomy.structures, self.structure_w, strict=True)
        ]
        st = anatomy.strands
        return pts, st.p0_mm + self.strand_w0[:, None] * d, st.p1_mm + self.strand_w1[:, None] * d

    def displaced(self, anatomy: Anatomy, d_neck_mm: np.ndarray) -> Anatomy:
        """A copy of ``anatomy`` with the structures and strands where the traction puts them."""
        pts, p0, p1 = self.apply(anatomy, d_neck_mm)
        structures = tuple(
            replace(s, points_mm=p) for s, p in zip(anatomy.structures, pts, strict=True)
        )
        strands: Strands = replace(anatomy.strands, p0_mm=p0, p1_mm=p1)
        return replace(anatomy, structures=structures, strands=strands)


def _structure_weights(s: Structure, junction_mm: np.ndarray) -> np.ndarray:
    """Skin weights (K,) of a structure's points: the entering ones follow the neck, fading
    towards their far end, which moves with the junction; the common hepatic and bile ducts tent
    at the junction (``JUNCTION_TENT``), fading over ``TENT_MM`` along them to where the liver
    and the duodenum hold them."""
    if s.cls in TENTING:
        arc = s.arc_lengths_mm()
        d0 = float(np.linalg.norm(s.points_mm[0] - junction_mm))
        from_junction = arc if d0 < 1.0 else arc[-1] - arc
        held = 1.0 - from_junction / max(float(arc[-1]), 1e-9)  # 0 where liver / duodenum hold it
        return JUNCTION_TENT * np.exp(-((from_junction / TENT_MM) ** 2)) * held  # type: ignore[no-any-return]
    if not s.enters_gallbladder:
        return np.zeros(len(s.points_mm))
    arc = s.arc_lengths_mm()
    frac = arc / max(float(arc[-1]), 1e-9)
    tent = JUNCTION_TENT if s.kind == "duct" else 0.0  # the duct's far end is the junction
    return (1.0 - tent) * (1.0 - frac) ** SKIN_POWER + tent  # type: ignore[no-any-return]


def build_skin(anatomy: Anatomy) -> Skin:
    gb = anatomy.gallbladder
    junction = anatomy.structure("cystic_duct").points_mm[-1]
    weights = tuple(_structure_weights(s, junction) for s in anatomy.structures)
    moving = [(s.points_mm, w) for s, w in zip(anatomy.structures, weights, strict=True)]
    all_pts = np.vstack([p for p, _ in moving])
    all_w = np.concatenate([w for _, w in moving])
    nodes = gb.mesh.nodes_mm
    node_w = np.clip(1.0 - gb.t_axial / NECK_T, 0.0, 1.0)

    owner = np.concatenate([np.full(len(p), i) for i, (p, _) in enumerate(moving)])
    st = anatomy.strands

    # A peritoneal strand over a structure rides on that structure however far its ends lie,
    # both ends with the structure's point under its middle (the strand moves with that point,
    # not askew): traction must not pull the structure out from under the layer that hides it.
    d_mid = np.linalg.norm(st.midpoints_mm[:, None, :] - all_pts[None], axis=2)
    k_own = np.argmin(np.where(owner[None, :] == st.covers[:, None], d_mid, np.inf), axis=1)

    def end_weight(p: np.ndarray) -> np.ndarray:
        d_s = np.linalg.norm(p[:, None, :] - all_pts[None], axis=2)
        k = np.argmin(d_s, axis=1)
        w_s = np.where(d_s[np.arange(len(p)), k] < STRAND_BIND_MM, all_w[k], 0.0)
        w_s = np.where(st.covers >= 0, all_w[k_own], w_s)
        d_n = np.linalg.norm(p[:, None, :] - nodes[None], axis=2)
        m = np.argmin(d_n, axis=1)
        w_n = np.where(d_n[np.arange(len(p)), m] < STRAND_BIND_MM, node_w[m], 0.0)
        return np.where(st.covers >= 0, w_s, np.maximum(w_s, w_n))  # type: ignore[no-any-return]

    neck = np.flatnonzero(gb.t_axial < 0.15)
    return Skin(weights, end_weight(st.p0_mm), end_weight(st.p1_mm), neck)


def neck_displacement_mm(
    skin: Skin, nodes_mm: np.ndarray, rest_nodes_mm: np.ndarray, grasped: list[np.ndarray]
) -> np.ndarray:
    """How far the neck has moved (3,): the mean displacement of the grasped nodes when a jaw
    holds the neck (they follow the jaw exactly), otherwise of the neck's nodes."""
    disp = nodes_mm - rest_nodes_mm
    for g in grasped:
        if g.size and np.isin(g, skin.neck_nodes).mean() > 0.5:
            return disp[g].mean(axis=0)  # type: ignore[no-any-return]
    return disp[skin.neck_nodes].mean(axis=0)  # type: ignore[no-any-return]

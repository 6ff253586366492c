"""From a :class:`HeadModel` to the mass-spring :class:`Network` of eq. (1).

Nodes are the skin vertices (free) and the bone vertices the tissue hangs
on (kinematic: they move rigidly with their skull part). Springs:

* **skin**: every edge of the skin mesh (the paper: "every edge is a
  nonlinear spring"), stiffness the mean of its two vertices' region
  stiffness (``model.regions``);
* the lips hang on their own jaw: no support joins the maxilla (or cranium)
  to skin below the oral fissure, or the mandible to skin above it;
* **support** (the soft-tissue layer): each of the model's bone-to-skin
  springs is spread over the skin vertices within ``support_radius_mm`` of
  its skin end, with cosine falloff weights summing to one (one spring per
  skin vertex, stiffness ``k·w``). The model's springs sit every ~5 mm on the
  bone while skin vertices are 1-3 mm apart; spreading them supports every
  skin vertex over bone instead of one in five, so no vertex is held by the
  skin membrane alone (whose out-of-plane stiffness is near zero);
* **fill**: skin no support reaches (lips, nose, ears, under the chin) is
  tied to the nearest bone at its depth L (stiffness ∝ 1/L); skin beyond
  ``fill_max_depth_mm`` (the lower neck) is held. With ``far_tissue_hold``
  the filled skin is also tied to its rest place on the head, in the ratio
  (L / L_held)² (L_held its distance to the held skin), so it follows its
  bone the less the nearer the held neck is, instead of switching from
  "with the bone" to "held" at one depth (squared, not the 1-D column's
  L / L_held: the neck reaches skin through tissue that spreads in 3-D, and
  with the linear ratio a smile's mouth corners, filled skin 60-80 mm from
  the neck, lost 12 % of their motion; squared 2 %);
* **muscles**: a radial muscle pulls every skin vertex of its zone of
  influence (within ``influence_radius_mm`` of the insertion) toward the mean
  of its origin vertices (bone) by a tension-only spring of stiffness
  ``k · w / Σw``, ``w = cos(π/2 · d/R)`` (Waters 1987's falloff, the insertion
  vertices at full weight); contracting shortens the rest lengths by
  ``max_shortening · C_r``. A sphincter (Waters' elliptic model) draws the
  skin around its ring toward the ring's centre, a point carried by its
  origin part, by the same kind of springs, weighted by the distance from
  the ring (not a ring of springs in series: it compresses the skin it
  encloses, which buckles, and the static solve stalls). Each
  spring joins one skin vertex to bone, so the tangent stays sparse and is
  factorised exactly.

Masses: each skin vertex carries the tissue under it, density × its area
(a third of its faces') × the local tissue depth (the support springs'
rest length; the nearest supported vertex's where it has none). Damping
(eq. 1's R) is proportional to the area, so it does not depend on the mesh
resolution.

The mouth: a closed-lipped skin mesh is continuous across the lips, so a
jaw opening would stretch skin instead of parting the lips. With
``open_mouth`` the skin is cut along the oral fissure (the mesh path from
Ch_R through Sto to Ch_L along the groove between the lips), duplicating the
path's inner vertices for the lower lip; ``skin_vertex`` maps the simulated
skin back to the model's vertices.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import scipy.sparse as sp
from pydantic import Field
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from pipeline.data import HeadModel, Mesh
from pipeline.stage import Params
from stages.mesh.geometry import face_areas
from stages.physics.loads import head_coords
from stages.physics.network import KIND_MUSCLE, KIND_SHEAR, KIND_SKIN, KIND_SUPPORT, Network

__all__ = ["PhysicsParams", "SimModel", "build_network", "open_fissure", "restrict_to_active"]

log = logging.getLogger("headmodel.stages.physics")

#: soft tissue density, t/mm³ (1.05 g/cm³: muscle and fat average, ICRP 89)
TISSUE_DENSITY_T_PER_MM3 = 1.05e-9


class PhysicsParams(Params):
    """How a HeadModel becomes a mass-spring network (shared by the simulation stages)."""

    support_radius_mm: float = Field(
        4.0, gt=0, le=20, description="Each soft-tissue spring is spread over the skin within this radius."
    )
    tissue_density_g_cm3: float = Field(1.05, gt=0, description="Soft-tissue density for the node masses.")
    damping_n_s_per_mm3: float = Field(
        4e-4,
        ge=0,
        description="Eq. (1)'s viscosity R per mm² of skin (R_i = this × area_i); the default lets the tissue "
        "settle in ~10-20 ms.",
    )
    skin_switch_cr: float = Field(
        0.5, ge=0, le=1, description="C_r of a muscle at which the skin of its zone switches to stage 2."
    )
    muscle_switch_cr: float = Field(
        0.02, ge=0, le=1, description="C_r at which a muscle switches from passive (stage 1) to active (stage 2)."
    )
    switch_band: float = Field(0.05, gt=0, le=1, description="C_r range over which stage 2 is reached.")
    skin_stage2_ratio: float = Field(
        1.5, ge=1, description="Stage-2 / stage-1 stiffness of skin springs in a contracting muscle's zone."
    )
    muscle_passive_ratio: float = Field(
        0.05, gt=0, le=1, description="A relaxed muscle's stiffness relative to its active stiffness (stage 1)."
    )
    skin_compression_ratio: float = Field(
        1.0,
        ge=0,
        le=1,
        description="Skin springs' stiffness when compressed, relative to stretched: skin wrinkles and folds "
        "rather than carrying compression (at 0.2 the static solves converged slower and the upper lip "
        "buckled upward in a smile; 1 by default).",
    )
    muscle_gain: float = Field(
        20.0,
        gt=0,
        description="Scales the table's muscle stiffness to the active stiffness. Calibrated on the bundled "
        "phantom: the smile preset (zygomaticus major at 0.8) moves the mouth corners ~6 mm up, back and "
        "outward (12: 4.8 mm, 30: 7.8 mm; the muscles' shortening caps the travel).",
    )
    support_gain: float = Field(
        1.0,
        gt=0,
        description="Scales the soft-tissue springs. Tissue between skin and bone is nearly incompressible, so "
        "a column resists being pushed onto the bone far more than its Young's modulus suggests; at 0.1 a "
        "smile pushes the lips 15 mm into the mouth.",
    )
    skin_gain: float = Field(
        0.3,
        gt=0,
        description="Scales the skin's edge springs (model region stiffness). At 0.3 the skin's membrane "
        "stiffness E·t is ~0.35 N/mm (E ≈ 0.2 MPa, t ≈ 1.7 mm, in-vivo facial skin); at 1 the lips and cheeks "
        "resisted a smile's lateral pull of the mouth corners 3× more.",
    )
    fill_unsupported: bool = Field(
        True, description="Tie skin no soft-tissue spring reaches (lips, nose, ears) to the nearest bone."
    )
    fill_max_depth_mm: float = Field(
        35.0, gt=0, description="Skin farther than this from any bone (the lower neck) is held in place."
    )
    far_tissue_hold: bool = Field(
        True,
        description="Skin filled to a bone at depth L is also held, in the ratio (L / its distance to the held "
        "skin)², so it follows the bone the less the nearer the held neck (off: fully up to fill_max_depth_mm, "
        "not at all beyond).",
    )
    bending_ratio: float = Field(
        0.3, ge=0, description="Flexion springs (across each edge) relative to the skin's edge springs."
    )
    shear_ratio: float = Field(
        1.0 / 3.0,
        ge=0,
        description="Shear stiffness of the tissue under the skin relative to its compression stiffness "
        "(G/E = 1/3 for incompressible tissue); 0 lets the skin slide freely over the bone.",
    )
    open_mouth: Literal["auto", "always", "never"] = Field(
        "auto",
        description="Cut the skin along the oral fissure so the lips can part: 'auto' when the jaw moves (a "
        "closed-mouth expression keeps the lips joined, which also spares the solver the cut's free corners).",
    )


@dataclass(frozen=True, eq=False)
class SimModel:
    """A network plus how its nodes map back to the model.

    skin_faces : (F, 3) faces of the simulated skin (nodes 0..n_skin−1);
    skin_vertex : (n_skin,) the model skin vertex each simulated skin node is
    (duplicates for the opened mouth repeat an index); bone_nodes : part ->
    (node indices, vertex indices of that part); muscle_zone : muscle name ->
    skin node indices of its zone of influence.
    """

    network: Network
    n_skin: int
    skin_faces: np.ndarray
    skin_vertex: np.ndarray
    bone_nodes: dict[str, tuple[np.ndarray, np.ndarray]]
    muscle_zone: dict[str, np.ndarray]
    fissure: np.ndarray
    report: dict[str, object]

    def skin_node(self, model_vertex: int) -> int:
        """The simulated node of a model skin vertex: the same index (the mouth's cut appends its
        lower-lip copies after the model's vertices, so vertex i stays node i, on the upper lip)."""
        if not 0 <= model_vertex < len(self.skin_vertex):
            raise IndexError(f"skin vertex {model_vertex} out of range")
        return int(model_vertex)


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def fissure_path(model: HeadModel, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Skin vertex path Ch_R -> Sto -> Ch_L along the lip groove (empty if a landmark is missing)."""
    names = ("Ch_R", "Sto", "Ch_L")
    if any(n not in model.landmarks or model.landmarks[n].mesh != "skin" for n in names):
        return np.zeros(0, np.int64)
    ids = [model.landmarks[n].vertex for n in names]
    h = head_coords(model, vertices)
    ref = h[ids]
    e = _edges(faces)
    mid = 0.5 * (h[e[:, 0]] + h[e[:, 1]])
    length = np.linalg.norm(h[e[:, 0]] - h[e[:, 1]], axis=1)
    # stay in the groove: the piecewise-linear line through the three landmarks (head x increasing)
    order = np.argsort(ref[:, 0])
    xs = ref[order, 0]
    y_line = np.interp(mid[:, 0], xs, ref[order, 1])
    z_line = np.interp(mid[:, 0], xs, ref[order, 2])
    w = length * (1.0 + 2.0 * (np.abs(mid[:, 1] - y_line) + np.abs(mid[:, 2] - z_line)))
    n = len(vertices)
    g = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    path: list[int] = []
    for a, b in ((ids[0], ids[1]), (ids[1], ids[2])):
        _, pred = dijkstra(g, indices=a, return_predecessors=True)
        seg = [b]
        while seg[-1] != a:
            p = int(pred[seg[-1]])
            if p < 0:
                return np.zeros(0, np.int64)
            seg.append(p)
        seg = seg[::-1]
        path.extend(seg if not path else seg[1:])
    return np.asarray(path, np.int64)


def open_fissure(
    vertices: np.ndarray, faces: np.ndarray, path: np.ndarray, up: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut a mesh along a vertex path: the inner path vertices are duplicated for the faces below it.

    Around each inner path vertex the path's two edges split its fan of faces
    in two; the fan whose centroid is lower along ``up`` (a unit vector, LPS)
    gets the copy. Returns (vertices (N+P, 3), faces, source (N+P,) original
    vertex of each vertex).
    """
    faces = faces.copy()
    inner = path[1:-1]
    new_vertices = [vertices]
    source = list(range(len(vertices)))
    n = len(vertices)
    for k, v in enumerate(inner):
        prev_v, next_v = int(path[k]), int(path[k + 2])
        inc = np.flatnonzero((faces == v).any(axis=1))
        # faces adjacent across an edge (v, w), w not on the path, are on the same side
        parent = {int(f): int(f) for f in inc}

        def root(f: int, parent: dict[int, int] = parent) -> int:
            while parent[f] != f:
                parent[f] = parent[parent[f]]
                f = parent[f]
            return f

        by_edge: dict[int, int] = {}
        for f in inc:
            for w in faces[f]:
                w = int(w)
                if w in (v, prev_v, next_v):
                    continue
                if w in by_edge:
                    parent[root(int(f))] = root(by_edge[w])
                else:
                    by_edge[w] = int(f)
        groups: dict[int, list[int]] = {}
        for f in inc:
            groups.setdefault(root(int(f)), []).append(int(f))
        if len(groups) != 2:
            continue  # not a clean two-sided fan (boundary or non-manifold): leave this vertex joined
        sides = list(groups.values())
        src = np.asarray(source)
        heights = [float(vertices[src[faces[s]]].reshape(-1, 3).mean(axis=0) @ up) for s in sides]
        lower = sides[int(np.argmin(heights))]
        faces[lower] = np.where(faces[lower] == v, n, faces[lower])
        new_vertices.append(vertices[v][None])
        source.append(int(v))
        n += 1
    return np.vstack(new_vertices), faces, np.asarray(source, np.int64)


#: bone parts above and below the mouth: the upper lip hangs on the first, the lower lip on the second
UPPER_PARTS = ("cranium", "maxilla", "teeth_upper", "skull")
LOWER_PARTS = ("mandible", "teeth_lower")


def lip_sides(model: HeadModel, vertices: np.ndarray) -> np.ndarray:
    """(N,) +1 for skin over the upper lip, −1 over the lower lip, 0 elsewhere.

    The lips' region: within 10 mm beyond the mouth corners (head x), 25 mm above or below the
    line through Ch_R, Sto, Ch_L, in front of the corners (head y). Without those landmarks, all 0.
    """
    side = np.zeros(len(vertices), np.int8)
    names = ("Ch_R", "Sto", "Ch_L")
    if any(n not in model.landmarks for n in names):
        return side
    h = head_coords(model, vertices)
    ref = head_coords(model, np.array([model.landmarks[n].position_mm for n in names]))
    order = np.argsort(ref[:, 0])
    z_line = np.interp(h[:, 0], ref[order, 0], ref[order, 2])
    reach = np.abs(ref[:, 0]).max() + 10.0
    region = (np.abs(h[:, 0]) <= reach) & (np.abs(h[:, 2] - z_line) <= 25.0) & (h[:, 1] <= ref[:, 1].max() + 5.0)
    side[region & (h[:, 2] > z_line)] = 1
    side[region & (h[:, 2] < z_line)] = -1
    return side


def _falloff(d: np.ndarray, radius: float) -> np.ndarray:
    """Waters' cosine falloff: 1 at the centre, 0 at ``radius``."""
    return np.cos(0.5 * np.pi * np.clip(d / radius, 0.0, 1.0))


def build_network(model: HeadModel, params: PhysicsParams | None = None, *, jaw_moves: bool = True) -> SimModel:
    """The mass-spring network of a HeadModel (see module docstring); ``jaw_moves`` for ``open_mouth='auto'``."""
    params = params or PhysicsParams()
    skin = model.skin
    verts, faces, skin_vertex = skin.vertices_mm, skin.faces, np.arange(skin.n_vertices)
    fissure = np.zeros(0, np.int64)
    if params.open_mouth == "always" or (params.open_mouth == "auto" and jaw_moves):
        fissure = fissure_path(model, verts, faces)
        if len(fissure) > 2:
            up = np.asarray(model.frame["z"]) if model.frame else np.array([0.0, 0.0, 1.0])
            verts, faces, skin_vertex = open_fissure(verts, faces, fissure, up)
        else:
            log.warning("mouth not opened: landmarks Ch_R, Sto, Ch_L are not all on the skin")
    n_skin = len(verts)
    region = np.asarray(skin.point_arrays.get("region", np.zeros(skin.n_vertices, int)))[skin_vertex]
    k_region = np.array(list(model.regions.values()) or [1.0])
    k_vertex = k_region[np.clip(region, 0, len(k_region) - 1)]

    # kinematic bone nodes: (part, vertex) pairs the supports and muscle origins use
    parts = tuple(model.skull)
    bone_keys: dict[tuple[int, int], int] = {}
    virtual: dict[int, np.ndarray] = {}  # node -> position of points that are no vertex (sphincter centres)

    def bone_node(part: str, vertex: int) -> int:
        key = (parts.index(part), int(vertex))
        if key not in bone_keys:
            bone_keys[key] = n_skin + len(bone_keys)
        return bone_keys[key]

    rows_i: list[np.ndarray] = []  # (row, node, weight) triplets per block of springs
    rest, shorten, k1, k2, driver, tension, kind = [], [], [], [], [], [], []
    n_rows = 0

    def add(
        r_nodes: np.ndarray, r_rows: np.ndarray, r_w: np.ndarray, count: int, *, r_rest, r_k1, r_k2, r_kind,
        r_shorten=0.0, r_driver=-1, r_tension=False,
    ) -> None:  # fmt: skip
        nonlocal n_rows
        rows_i.append(np.c_[r_rows + n_rows, r_nodes, r_w])
        for lst, val in (
            (rest, r_rest), (k1, r_k1), (k2, r_k2), (kind, r_kind), (shorten, r_shorten),
            (driver, r_driver), (tension, r_tension),
        ):  # fmt: skip
            lst.append(np.broadcast_to(np.asarray(val, float), (count,)).astype(float))
        n_rows += count

    tree = cKDTree(verts)
    side = lip_sides(model, verts)
    # --- muscles first: their zones decide the skin springs' drivers
    muscle_names = tuple(m.name for m in model.muscles)
    zone_weight = np.zeros(n_skin)
    zone_owner = np.full(n_skin, -1)
    muscle_zone: dict[str, np.ndarray] = {}
    skull_v = {p: m.vertices_mm for p, m in model.skull.items()}
    gain = params.muscle_gain
    for mi, mus in enumerate(model.muscles):
        ins_nodes = np.asarray(mus.insertion_vertices, np.int64)  # model vertex i is node i
        R = float(mus.influence_radius_mm)
        if mus.kind == "sphincter":
            # Waters' sphincter: the skin around the ring is drawn toward the ring's centre (a point
            # carried by the origin part), weight falling off with the distance from the ring
            ring = ins_nodes
            zone = np.unique(np.concatenate(tree.query_ball_point(verts[ring], 0.5 * R)))
            d_zone = np.min(np.linalg.norm(verts[zone][:, None] - verts[ring][None], axis=2), axis=1)
            w_zone = _falloff(d_zone, 0.5 * R)
            centre = np.asarray(mus.centre_mm if mus.centre_mm is not None else verts[ring].mean(axis=0), float)
            c_node = bone_node(mus.origin_part, -1 - mi)
            virtual[c_node] = centre
            cnt = len(zone)
            rr = np.arange(cnt)
            k = mus.stiffness * gain * w_zone / w_zone.sum()
            add(
                np.r_[zone, np.full(cnt, c_node)], np.r_[rr, rr], np.r_[np.ones(cnt), -np.ones(cnt)], cnt,
                r_rest=np.linalg.norm(verts[zone] - centre, axis=1), r_k1=k * params.muscle_passive_ratio, r_k2=k,
                r_kind=KIND_MUSCLE, r_shorten=mus.max_shortening, r_driver=mi, r_tension=True,
            )  # fmt: skip
        else:
            centre = verts[ins_nodes].mean(axis=0)
            zone = np.asarray(tree.query_ball_point(centre, R), np.int64)
            zone = np.union1d(zone, ins_nodes)
            w_zone = _falloff(np.linalg.norm(verts[zone] - centre, axis=1), R)
            w_zone[np.isin(zone, ins_nodes)] = 1.0
            w_ins = w_zone / w_zone.sum()
            o_nodes = np.array([bone_node(mus.origin_part, v) for v in mus.origin_vertices])
            o_pos = skull_v[mus.origin_part][list(mus.origin_vertices)].mean(axis=0)
            cnt = len(zone)
            rr = np.repeat(np.arange(cnt), len(o_nodes))
            L0 = np.linalg.norm(verts[zone] - o_pos, axis=1)
            k = mus.stiffness * gain * w_ins
            add(
                np.r_[zone, np.tile(o_nodes, cnt)], np.r_[np.arange(cnt), rr],
                np.r_[np.ones(cnt), -np.full(len(rr), 1.0 / len(o_nodes))], cnt,
                r_rest=L0, r_k1=k * params.muscle_passive_ratio, r_k2=k,
                r_kind=KIND_MUSCLE, r_shorten=mus.max_shortening, r_driver=mi, r_tension=True,
            )  # fmt: skip
        muscle_zone[mus.name] = zone
        better = w_zone > zone_weight[zone]
        zone_weight[zone[better]] = w_zone[better]
        zone_owner[zone[better]] = mi

    # --- skin springs: mesh edges
    e = _edges(faces)
    cnt = len(e)
    rr = np.arange(cnt)
    L0 = np.linalg.norm(verts[e[:, 1]] - verts[e[:, 0]], axis=1)
    ks = params.skin_gain * 0.5 * (k_vertex[e[:, 0]] + k_vertex[e[:, 1]])
    pick = np.where(zone_weight[e[:, 0]] >= zone_weight[e[:, 1]], e[:, 0], e[:, 1])
    add(
        np.r_[e[:, 1], e[:, 0]], np.r_[rr, rr], np.r_[np.ones(cnt), -np.ones(cnt)], cnt,
        r_rest=L0, r_k1=ks, r_k2=ks * params.skin_stage2_ratio, r_kind=KIND_SKIN, r_driver=zone_owner[pick],
    )  # fmt: skip

    # --- flexion springs: across every interior edge, between the two opposite vertices, so the
    # skin resists folding (a membrane of edge springs alone buckles under compression)
    if params.bending_ratio > 0:
        fe = np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
        opp = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
        key = fe[:, 0] * (n_skin + 1) + fe[:, 1]
        order = np.argsort(key, kind="stable")
        ks_sorted = key[order]
        pair = np.flatnonzero(ks_sorted[1:] == ks_sorted[:-1])
        a, b = opp[order[pair]], opp[order[pair + 1]]
        keep = a != b
        a, b = a[keep], b[keep]
        cnt = len(a)
        rr = np.arange(cnt)
        kb = params.skin_gain * params.bending_ratio * 0.5 * (k_vertex[a] + k_vertex[b])
        add(
            np.r_[b, a], np.r_[rr, rr], np.r_[np.ones(cnt), -np.ones(cnt)], cnt,
            r_rest=np.linalg.norm(verts[b] - verts[a], axis=1), r_k1=kb, r_k2=kb, r_kind=KIND_SKIN,
        )  # fmt: skip

    # --- support springs: the soft-tissue layer, spread over the skin around each spring's end
    depth_sum = np.zeros(n_skin)
    depth_w = np.zeros(n_skin)
    k_sum = np.zeros(n_skin)  # support stiffness per skin node, and the part of its strongest support
    k_best = np.zeros(n_skin)
    part_best = np.full(n_skin, -1)
    n_support_model = 0
    if model.springs is not None and len(model.springs):
        s = model.springs
        n_support_model = len(s)
        ends = s.skin_vertex
        near = tree.query_ball_point(verts[ends], params.support_radius_mm)
        sk_nodes, b_nodes, kk, rl = [], [], [], []
        for q in range(len(s)):
            part = s.parts[int(s.part[q])]
            b = bone_node(part, int(s.skull_vertex[q]))
            bpos = skull_v[part][int(s.skull_vertex[q])]
            zn = np.union1d(np.asarray(near[q], np.int64), [ends[q]])
            # a lip hangs on its own jaw: no spring from the maxilla to the lower lip, or back
            wrong = -1 if part in UPPER_PARTS else (1 if part in LOWER_PARTS else 0)
            zn = zn[side[zn] != wrong] if wrong else zn
            if not len(zn):
                continue
            w = _falloff(np.linalg.norm(verts[zn] - verts[ends[q]], axis=1), params.support_radius_mm) + 1e-3
            w /= w.sum()
            lengths = np.linalg.norm(verts[zn] - bpos, axis=1)
            sk_nodes.append(zn)
            b_nodes.append(np.full(len(zn), b))
            kk.append(float(s.stiffness[q]) * params.support_gain * w)
            rl.append(lengths)
            depth_sum[zn] += w * lengths
            depth_w[zn] += w
            kw = float(s.stiffness[q]) * params.support_gain * w
            k_sum[zn] += kw
            better = kw > k_best[zn]
            k_best[zn[better]] = kw[better]
            part_best[zn[better]] = parts.index(part)
        skn, bn = np.concatenate(sk_nodes), np.concatenate(b_nodes)
        cnt = len(skn)
        rr = np.arange(cnt)
        kcat = np.concatenate(kk)
        add(
            np.r_[skn, bn], np.r_[rr, rr], np.r_[np.ones(cnt), -np.ones(cnt)], cnt,
            r_rest=np.concatenate(rl), r_k1=kcat, r_k2=kcat, r_kind=KIND_SUPPORT,
        )  # fmt: skip

    # --- skin no model spring reaches (lips over the teeth, nose, ears): a column of tissue to the
    # nearest bone vertex, as stiff per mm² of skin as the model's springs (region k × 10 mm / depth
    # per 25 mm², their 5 mm sampling); beyond ``fill_max_depth_mm`` from any bone the skin is held
    sim_mesh = Mesh(verts, faces)
    area = np.bincount(faces.ravel(), weights=np.repeat(face_areas(sim_mesh) / 3.0, 3), minlength=n_skin)
    unsupported = np.flatnonzero(depth_w == 0)
    held = np.zeros(0, np.int64)
    n_filled = 0
    if len(unsupported) and params.fill_unsupported:
        bone_parts = [p for p in parts if model.skull[p].n_vertices]
        all_v = np.vstack([skull_v[p] for p in bone_parts])
        owner = np.concatenate([np.full(len(skull_v[p]), i) for i, p in enumerate(bone_parts)])
        first = np.cumsum([0] + [len(skull_v[p]) for p in bone_parts])
        dist = np.full(len(unsupported), np.inf)
        j = np.zeros(len(unsupported), np.int64)
        for sd, allowed in ((0, bone_parts), (1, UPPER_PARTS), (-1, LOWER_PARTS)):
            sel = side[unsupported] == sd
            cand = np.flatnonzero(np.isin(np.array(bone_parts)[owner], [p for p in allowed if p in bone_parts]))
            if sel.any() and len(cand):
                d_s, j_s = cKDTree(all_v[cand]).query(verts[unsupported[sel]])
                dist[sel], j[sel] = d_s, cand[j_s]
        ok = dist <= params.fill_max_depth_mm
        held = unsupported[~ok]
        fill = unsupported[ok]
        n_filled = len(fill)
        if n_filled:
            jj = j[ok]
            b = np.array([bone_node(bone_parts[owner[q]], int(q - first[owner[q]])) for q in jj])
            lengths = dist[ok]
            k = params.support_gain * k_vertex[fill] * 10.0 / np.maximum(lengths, 1.0) * area[fill] / 25.0
            rr = np.arange(n_filled)
            add(
                np.r_[fill, b], np.r_[rr, rr], np.r_[np.ones(n_filled), -np.ones(n_filled)], n_filled,
                r_rest=lengths, r_k1=k, r_k2=k, r_kind=KIND_SUPPORT,
            )  # fmt: skip
            depth_sum[fill] += lengths
            depth_w[fill] += 1.0
            k_sum[fill] += k
            part_best[fill] = [parts.index(bone_parts[owner[q]]) for q in jj]

    # --- shear: the tissue column under a skin node resists sliding over the bone as well as being
    # pushed onto it; a zero-length spring to the node's rest position carried by that bone, of
    # stiffness G·A/L = k_support · shear_ratio (G = E/3 for incompressible tissue)
    tethered = np.flatnonzero((k_sum > 0) & (part_best >= 0))

    def rest_tethers(nodes: np.ndarray, carriers: list[str], key: int, k: np.ndarray) -> None:
        # zero-length springs from skin nodes to their rest positions, carried by the named parts
        anchors = np.array([bone_node(c, -(key + int(n))) for c, n in zip(carriers, nodes, strict=True)])
        for a_node, n in zip(anchors, nodes, strict=True):
            virtual[int(a_node)] = verts[n]
        rr = np.arange(len(nodes))
        add(
            np.r_[nodes, anchors], np.r_[rr, rr], np.r_[np.ones(len(nodes)), -np.ones(len(nodes))], len(nodes),
            r_rest=0.0, r_k1=k, r_k2=k, r_kind=KIND_SHEAR,
        )  # fmt: skip

    if params.shear_ratio > 0 and len(tethered):
        rest_tethers(tethered, [parts[part_best[n]] for n in tethered], 1_000_000, params.shear_ratio * k_sum[tethered])

    # --- far tissue: skin filled at depth L from its bone is also held, with stiffness in the ratio
    # (L / L_held)² (L_held: the distance to the held skin; see the module docstring), instead of following
    # the bone fully up to fill_max_depth_mm and not at all beyond (the hard switch moved submental skin
    # 20-30 mm under the mandible with it: 5-6 mm in a 6 mm setback, where the FEM gives 0.3-3 mm)
    n_far = 0
    if params.far_tissue_hold and len(held) and n_filled and "cranium" in parts:
        d_held, _ = cKDTree(verts[held]).query(verts[fill])
        kh = k_sum[fill] * (1.0 + params.shear_ratio) * (lengths / np.maximum(d_held, 1.0)) ** 2
        rest_tethers(fill, ["cranium"] * n_filled, 2_000_000, kh)
        n_far = n_filled

    n_nodes = n_skin + len(bone_keys)
    trip = np.vstack(rows_i)
    G = sp.csr_matrix((trip[:, 2], (trip[:, 0].astype(np.int64), trip[:, 1].astype(np.int64))), (n_rows, n_nodes))
    x0 = np.zeros((n_nodes, 3))
    x0[:n_skin] = verts
    node_part = np.full(n_nodes, -1, np.int64)
    bone_nodes: dict[str, tuple[list[int], list[int]]] = {}
    for (pi, v), node in bone_keys.items():
        node_part[node] = pi
        if v < 0:
            x0[node] = virtual[node]
            continue
        x0[node] = skull_v[parts[pi]][v]
        nodes, vs = bone_nodes.setdefault(parts[pi], ([], []))
        nodes.append(node)
        vs.append(v)

    # --- masses and damping from the area and depth of tissue under each skin vertex
    supported = depth_w > 0
    depth = np.full(n_skin, 5.0)
    if supported.any():
        depth[supported] = depth_sum[supported] / depth_w[supported]
        if (~supported).any():
            _, j = cKDTree(verts[supported]).query(verts[~supported])
            depth[~supported] = depth[supported][j]
    depth = np.clip(depth, 1.0, 40.0)
    free = np.zeros(n_nodes, bool)
    free[:n_skin] = True
    if len(held):
        free[held] = False
        node_part[held] = parts.index("cranium") if "cranium" in parts else 0
    # skin pieces tied to no bone would float: hold them with the cranium (reported)
    n_comp, comp = connected_components(abs(G.T @ G) > 0, directed=False)
    anchored = np.zeros(n_comp, bool)
    anchored[np.unique(comp[n_skin:])] = True
    floating = np.flatnonzero(~anchored[comp[:n_skin]])
    if len(floating):
        log.warning("%d skin vertices are tied to no bone (no spring path): held fixed", len(floating))
        free[floating] = False
        node_part[floating] = parts.index("cranium") if "cranium" in parts else 0
    rho = params.tissue_density_g_cm3 * 1e-9
    mass = np.where(free, rho * np.r_[area * depth, np.zeros(n_nodes - n_skin)], 0.0)
    damping = np.where(free, params.damping_n_s_per_mm3 * np.r_[area, np.zeros(n_nodes - n_skin)], 0.0)

    net = Network(
        x0_mm=x0,
        free=free,
        mass_t=mass,
        damping_n_s_per_mm=damping,
        node_part=node_part,
        parts=parts,
        G=G,
        rest_mm=np.concatenate(rest),
        shorten=np.concatenate(shorten),
        k1=np.concatenate(k1),
        k2=np.concatenate(k2),
        driver=np.concatenate(driver).astype(np.int64),
        tension_only=np.concatenate(tension).astype(bool),
        kind=np.concatenate(kind).astype(np.int8),
        muscles=muscle_names,
        compression_ratio=None
        if params.skin_compression_ratio == 1.0
        else np.where(np.concatenate(kind) == KIND_SKIN, params.skin_compression_ratio, 1.0),
        switch_cr=np.where(np.concatenate(kind) == KIND_MUSCLE, params.muscle_switch_cr, params.skin_switch_cr),
        switch_band=params.switch_band,
    )
    report = {
        "skin_nodes": n_skin,
        "bone_nodes": len(bone_keys),
        "springs": {
            "skin": int((net.kind == KIND_SKIN).sum()),
            "support": int((net.kind == KIND_SUPPORT).sum()),
            "support_from_model_springs": n_support_model,
            "muscle_segments": int((net.kind == KIND_MUSCLE).sum()),
            "shear": int((net.kind == KIND_SHEAR).sum()),
        },
        "mouth_opened_vertices": int(n_skin - skin.n_vertices),
        "skin_vertices_filled_to_nearest_bone": n_filled,
        "skin_vertices_held_far_from_bone": len(held),
        "filled_skin_vertices_also_held": n_far,
        "floating_skin_vertices": len(floating),
        "mass_g": round(float(mass.sum()) * 1e6, 1),
    }
    return SimModel(
        network=net,
        n_skin=n_skin,
        skin_faces=faces,
        skin_vertex=skin_vertex,
        bone_nodes={k: (np.array(a), np.array(b)) for k, (a, b) in bone_nodes.items()},
        muscle_zone=muscle_zone,
        fissure=fissure,
        report=report,
    )


def restrict_to_active(
    sim: SimModel, x_rest_mm: np.ndarray, muscles: list[str], parts: tuple[str, ...], margin_mm: float
) -> tuple[Network, np.ndarray]:
    """The part of the network near the action: a region of interest.

    Free stay the skin nodes within ``margin_mm`` of the zone of a contracting
    muscle (``muscles``) or of a skin node tied to a moving part (``parts``);
    the sub-network keeps the springs touching them and the nodes those
    springs reach, the others held at ``x_rest_mm`` (the face at rest).
    Returns (sub-network, node_map (n_sub,) full-network index of each node).
    Far from the action the skin moves by well under 0.1 mm (checked in the
    tests), and a smile's solve shrinks ~3× in nodes and springs.
    """
    net = sim.network
    seeds = [sim.muscle_zone[m] for m in muscles if m in sim.muscle_zone]
    if parts:
        idx = [net.parts.index(p) for p in parts if p in net.parts]
        tied = np.isin(net.node_part, idx)
        rows = np.unique(net.G[:, np.flatnonzero(tied)].nonzero()[0])
        nodes = np.unique(net.G[rows].nonzero()[1])
        seeds.append(nodes[nodes < sim.n_skin])
    if not seeds:
        return replace(net, x0_mm=x_rest_mm.copy(), _cache={}), np.arange(net.n_nodes)
    seed = np.unique(np.concatenate(seeds))
    d, _ = cKDTree(x_rest_mm[seed]).query(x_rest_mm[: sim.n_skin], distance_upper_bound=margin_mm)
    active = np.zeros(net.n_nodes, bool)
    active[: sim.n_skin] = np.isfinite(d)
    free = net.free & active
    rows = np.unique(net.G[:, np.flatnonzero(free)].nonzero()[0])
    G = net.G[rows]
    node_map = np.unique(G.nonzero()[1])
    sub_free = free[node_map]
    node_part = net.node_part[node_map].copy()
    held = ~sub_free & (node_part < 0)
    node_part[held] = net.parts.index("cranium") if "cranium" in net.parts else 0
    sub = Network(
        x0_mm=x_rest_mm[node_map].copy(),
        free=sub_free,
        mass_t=np.where(sub_free, net.mass_t[node_map], 0.0),
        damping_n_s_per_mm=np.where(sub_free, net.damping_n_s_per_mm[node_map], 0.0),
        node_part=node_part,
        parts=net.parts,
        G=G[:, node_map].tocsr(),
        rest_mm=net.rest_mm[rows],
        shorten=net.shorten[rows],
        k1=net.k1[rows],
        k2=net.k2[rows],
        driver=net.driver[rows],
        tension_only=net.tension_only[rows],
        kind=net.kind[rows],
        muscles=net.muscles,
        compression_ratio=None if net.compression_ratio is None else net.compression_ratio[rows],
        switch_cr=net.switch_cr[rows] if isinstance(net.switch_cr, np.ndarray) else net.switch_cr,
        switch_band=net.switch_band,
    )
    return sub, node_map

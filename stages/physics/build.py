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

from pipeline.data import HeadModel, Mesh, Muscle
from pipeline.stage import Params
from stages.mesh.geometry import face_areas
from stages.physics.loads import head_coords
from stages.physics.network import KIND_MUSCLE, KIND_SHEAR, KIND_SKIN, KIND_SUPPORT, Network

__all__ = ["PhysicsParams", "SimModel", "build_network", "open_fissure", "restrict_to_active"]

log = logging.getLogger("headmodel.stages.physics")

#: the head's up direction (LPS superior) when the model has no head frame: it tells the upper lip from the lower
SUPERIOR_LPS = (0.0, 0.0, 1.0)
#: lip-groove path cost per mm an edge's midpoint lies off the Ch_R–Sto–Ch_L line, keeping the path in the groove
FISSURE_OFF_LINE_COST_PER_MM = 2.0

#: bone parts above and below the mouth: the upper lip hangs on the first, the lower lip on the second
UPPER_PARTS = ("cranium", "maxilla", "teeth_upper", "skull")
LOWER_PARTS = ("mandible", "teeth_lower")
#: the lips' region reaches this far beyond the mouth corners (head x), taking in the skin around the corners
LIP_REGION_SIDE_MARGIN_MM = 10.0
#: the lips' region reaches this far above and below the lip line (head z): up to the nose, down to the chin
LIP_REGION_HALF_HEIGHT_MM = 25.0
#: the lips' region ends this far behind the mouth corners (head y): skin farther back is cheek
LIP_REGION_BACK_MARGIN_MM = 5.0

#: stiffness (N/mm per spring) of all skin when the model lists no regions: the skin is one uniform region
DEFAULT_REGION_STIFFNESS_N_PER_MM = 1.0
#: a sphincter's zone: the skin within this fraction of its influence radius from its ring (a band R wide)
SPHINCTER_ZONE_RATIO = 0.5
#: added to each support's falloff weights, so skin on the rim of the support radius (cosine 0) is supported too
SUPPORT_WEIGHT_FLOOR = 1e-3
#: depth at which a filled column is as stiff as its region: the model springs' SpringRules.depth_reference_mm
FILL_REFERENCE_DEPTH_MM = 10.0
#: skin area one model spring supports: the square of their sampling, SpringRules.sample_mm = 5 mm
FILL_SPRING_AREA_MM2 = 25.0
#: shortest column in the fill's stiffness ∝ 1/depth, so skin touching the bone gets a finite stiffness
FILL_MIN_DEPTH_MM = 1.0
#: shortest distance to the held skin in the far hold's ratio, so skin beside it gets a finite stiffness
FAR_HOLD_MIN_DISTANCE_MM = 1.0
#: shear tethers' virtual bone nodes are (part, −(this + skin node)): clear of sphincter centres (−1 − muscle)
SHEAR_ANCHOR_KEY = 1_000_000
#: far holds' virtual bone nodes are (part, −(this + skin node)): clear of the shear tethers' below 1e6 skin nodes
FAR_HOLD_ANCHOR_KEY = 2_000_000

#: tissue depth for the masses where no skin is supported at all: a typical facial soft-tissue thickness
DEFAULT_TISSUE_DEPTH_MM = 5.0
#: shallowest tissue under a skin vertex for the masses, as the model springs' stiffness floor (1 mm)
MASS_DEPTH_MIN_MM = 1.0
#: deepest tissue under a skin vertex for the masses: the model springs' longest, SpringRules.max_depth_mm
MASS_DEPTH_MAX_MM = 40.0
#: density unit conversion: 1 g/cm³ = 1e-9 t/mm³ (1 g = 1e-6 t, 1 cm³ = 1e3 mm³)
DENSITY_G_CM3_TO_T_PER_MM3 = 1e-9
#: grams per tonne, for the report's total mass
GRAMS_PER_TONNE = 1e6


class PhysicsParams(Params):
    """How a HeadModel becomes a mass-spring network (shared by the simulation stages)."""

    support_radius_mm: float = Field(
        4.0, gt=0, le=20, description="Each soft-tissue spring is spread over the skin within this radius."
    )
    # 1.05 g/cm³: the muscle and fat average (ICRP 89)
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


def _face_edges(faces: np.ndarray) -> np.ndarray:
    """Every face's three edges as sorted vertex pairs, (3F, 2): all faces' first edges, then second, then third."""
    return np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)


def _edges(faces: np.ndarray) -> np.ndarray:
    """The mesh's edges, each once as a sorted vertex pair, (E, 2) in lexicographic order."""
    return np.unique(_face_edges(faces), axis=0)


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
    w = length * (1.0 + FISSURE_OFF_LINE_COST_PER_MM * (np.abs(mid[:, 1] - y_line) + np.abs(mid[:, 2] - z_line)))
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
    reach = np.abs(ref[:, 0]).max() + LIP_REGION_SIDE_MARGIN_MM
    region = (
        (np.abs(h[:, 0]) <= reach)
        & (np.abs(h[:, 2] - z_line) <= LIP_REGION_HALF_HEIGHT_MM)
        & (h[:, 1] <= ref[:, 1].max() + LIP_REGION_BACK_MARGIN_MM)
    )
    side[region & (h[:, 2] > z_line)] = 1
    side[region & (h[:, 2] < z_line)] = -1
    return side


def _falloff(d: np.ndarray, radius: float) -> np.ndarray:
    """Waters' cosine falloff: 1 at the centre, 0 at ``radius``."""
    return np.cos(0.5 * np.pi * np.clip(d / radius, 0.0, 1.0))


class _SpringBlocks:
    """A network under construction: its kinematic bone nodes and its springs, one block per call.

    Skin nodes are ``0 .. n_skin − 1``; bone nodes follow, numbered in the
    order the spring families first use them. A bone node is a (part,
    vertex) pair; a negative vertex is a point the part carries that is no
    vertex (a sphincter's centre, a skin node's rest position), its
    position in ``virtual``. Each block appends its rows of the incidence
    matrix as (row, node, weight) triplets and its per-spring columns.
    """

    def __init__(self, model: HeadModel, n_skin: int) -> None:
        self.n_skin = n_skin
        self.parts = tuple(model.skull)
        self.bone_vertices = {p: m.vertices_mm for p, m in model.skull.items()}
        self.bone_keys: dict[tuple[int, int], int] = {}
        self.virtual: dict[int, np.ndarray] = {}
        self.triplets: list[np.ndarray] = []
        self.columns: dict[str, list[np.ndarray]] = {
            name: [] for name in ("rest", "k1", "k2", "kind", "shorten", "driver", "tension")
        }
        self.n_rows = 0

    @property
    def n_nodes(self) -> int:
        """Skin and bone nodes made so far."""
        return self.n_skin + len(self.bone_keys)

    def bone_node(self, part: str, vertex: int) -> int:
        """The node of a bone part's vertex, made on first use.

        Parameters
        ----------
        part : str
            Bone part name (a key of ``model.skull``).
        vertex : int
            Vertex index of that part; negative for a virtual point the part carries.

        Returns
        -------
        int
            Node index (``n_skin`` or more).
        """
        key = (self.parts.index(part), int(vertex))
        if key not in self.bone_keys:
            self.bone_keys[key] = self.n_skin + len(self.bone_keys)
        return self.bone_keys[key]

    def add(
        self,
        nodes: np.ndarray,
        rows: np.ndarray,
        weights: np.ndarray,
        count: int,
        *,
        rest: np.ndarray | float,
        k1: np.ndarray | float,
        k2: np.ndarray | float,
        kind: int,
        shorten: np.ndarray | float = 0.0,
        driver: np.ndarray | int = -1,
        tension: bool = False,
    ) -> None:
        """Append a block of ``count`` springs.

        Parameters
        ----------
        nodes, rows, weights : (T,) np.ndarray
            Incidence triplets: node index, spring row within the block (``0 .. count − 1``), weight.
        count : int
            Springs in the block.
        rest : (count,) np.ndarray or float
            Rest lengths at C_r = 0, mm.
        k1, k2 : (count,) np.ndarray or float
            Stage-1 and stage-2 stiffness, N/mm.
        kind : int
            ``KIND_*`` of the block.
        shorten : (count,) np.ndarray or float
            Fraction of the rest length the springs shorten by at C_r = 1.
        driver : (count,) np.ndarray or int
            Index of the muscle whose contraction switches each spring's stage, −1 for none.
        tension : bool
            Tension-only springs (muscles).
        """
        self.triplets.append(np.c_[rows + self.n_rows, nodes, weights])
        for name, value in (
            ("rest", rest), ("k1", k1), ("k2", k2), ("kind", kind), ("shorten", shorten),
            ("driver", driver), ("tension", tension),
        ):  # fmt: skip
            self.columns[name].append(np.broadcast_to(np.asarray(value, float), (count,)).astype(float))
        self.n_rows += count

    def add_pairs(
        self,
        heads: np.ndarray,
        tails: np.ndarray,
        *,
        rest: np.ndarray | float,
        k1: np.ndarray | float,
        k2: np.ndarray | float,
        kind: int,
        shorten: np.ndarray | float = 0.0,
        driver: np.ndarray | int = -1,
        tension: bool = False,
    ) -> None:
        """Append springs each joining two nodes: +1 at ``heads[i]``, −1 at ``tails[i]``.

        Parameters
        ----------
        heads, tails : (count,) np.ndarray
            Node indices of the springs' two ends.
        rest, k1, k2, kind, shorten, driver, tension
            As for :meth:`add`.
        """
        count = len(heads)
        rows = np.arange(count)
        self.add(
            np.r_[heads, tails], np.r_[rows, rows], np.r_[np.ones(count), -np.ones(count)], count,
            rest=rest, k1=k1, k2=k2, kind=kind, shorten=shorten, driver=driver, tension=tension,
        )  # fmt: skip

    def add_rest_tethers(
        self, nodes: np.ndarray, carriers: list[str], key: int, k: np.ndarray, verts: np.ndarray
    ) -> None:
        """Zero-length springs from skin nodes to their rest positions, carried by bone parts.

        Parameters
        ----------
        nodes : (K,) np.ndarray
            Skin node indices.
        carriers : list of str, length K
            The bone part carrying each node's rest position.
        key : int
            Offset of the rest positions' virtual vertices (``SHEAR_ANCHOR_KEY``, ``FAR_HOLD_ANCHOR_KEY``).
        k : (K,) np.ndarray
            Stiffness, N/mm.
        verts : (n_skin, 3) np.ndarray
            Skin node rest positions, LPS mm.
        """
        anchors = np.array([self.bone_node(c, -(key + int(n))) for c, n in zip(carriers, nodes, strict=True)])
        for anchor, node in zip(anchors, nodes, strict=True):
            self.virtual[int(anchor)] = verts[node]
        self.add_pairs(nodes, anchors, rest=0.0, k1=k, k2=k, kind=KIND_SHEAR)

    def column(self, name: str) -> np.ndarray:
        """A per-spring column of all blocks, (S,) float (``rest``, ``k1``, ``kind``, ...)."""
        return np.concatenate(self.columns[name])

    def incidence(self) -> sp.csr_matrix:
        """The incidence matrix ``G``, (S, N) sparse."""
        trip = np.vstack(self.triplets)
        rows, nodes = trip[:, 0].astype(np.int64), trip[:, 1].astype(np.int64)
        return sp.csr_matrix((trip[:, 2], (rows, nodes)), (self.n_rows, self.n_nodes))

    def node_positions(
        self, verts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
        """Rest positions and bone parts of all nodes.

        Parameters
        ----------
        verts : (n_skin, 3) np.ndarray
            Skin node rest positions, LPS mm.

        Returns
        -------
        x0 : (N, 3) np.ndarray
            Rest positions, LPS mm.
        node_part : (N,) np.ndarray of int64
            Index into ``parts`` of each bone node's part, −1 for skin nodes.
        bone_nodes : dict
            Part name -> ((n,) node indices, (n,) vertex indices of that part), for the bone vertices used.
        """
        x0 = np.zeros((self.n_nodes, 3))
        x0[: self.n_skin] = verts
        node_part = np.full(self.n_nodes, -1, np.int64)
        bone_nodes: dict[str, tuple[list[int], list[int]]] = {}
        for (part_index, vertex), node in self.bone_keys.items():
            node_part[node] = part_index
            if vertex < 0:
                x0[node] = self.virtual[node]
                continue
            x0[node] = self.bone_vertices[self.parts[part_index]][vertex]
            nodes, vertices = bone_nodes.setdefault(self.parts[part_index], ([], []))
            nodes.append(node)
            vertices.append(vertex)
        return x0, node_part, {k: (np.array(a), np.array(b)) for k, (a, b) in bone_nodes.items()}


@dataclass(eq=False)
class _TissueColumns:
    """What the soft-tissue springs hold each skin node by, (n_skin,) arrays filled by the support and fill.

    depth_sum : weighted sum of the tissue depths (the springs' rest lengths), mm;
    depth_weight : sum of the weights (0: no spring reaches the node);
    k_sum : total support stiffness, N/mm;
    part_best : index into ``parts`` of the part of the node's stiffest support, −1 for none.
    """

    depth_sum: np.ndarray
    depth_weight: np.ndarray
    k_sum: np.ndarray
    part_best: np.ndarray

    @classmethod
    def empty(cls, n_skin: int) -> _TissueColumns:
        """No support for any of ``n_skin`` skin nodes."""
        return cls(np.zeros(n_skin), np.zeros(n_skin), np.zeros(n_skin), np.full(n_skin, -1))


def _cut_mouth(
    model: HeadModel, params: PhysicsParams, jaw_moves: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The simulated skin: the model's, cut along the oral fissure when the mouth is to open.

    Parameters
    ----------
    model : HeadModel
    params : PhysicsParams
        ``open_mouth`` decides the cut.
    jaw_moves : bool
        Whether the jaw moves (``open_mouth='auto'`` cuts then).

    Returns
    -------
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm (the model's vertices, then the lower lip's copies).
    faces : (F, 3) np.ndarray
        Skin faces.
    skin_vertex : (n_skin,) np.ndarray
        The model skin vertex of each node.
    fissure : (P,) np.ndarray
        The fissure's vertex path, empty when the mouth is not to open.
    """
    skin = model.skin
    verts, faces, skin_vertex = skin.vertices_mm, skin.faces, np.arange(skin.n_vertices)
    fissure = np.zeros(0, np.int64)
    if params.open_mouth == "always" or (params.open_mouth == "auto" and jaw_moves):
        fissure = fissure_path(model, verts, faces)
        if len(fissure) > 2:
            up = np.asarray(model.frame["z"]) if model.frame else np.array(SUPERIOR_LPS)
            verts, faces, skin_vertex = open_fissure(verts, faces, fissure, up)
        else:
            log.warning("mouth not opened: landmarks Ch_R, Sto, Ch_L are not all on the skin")
    return verts, faces, skin_vertex, fissure


def _vertex_stiffness(model: HeadModel, skin_vertex: np.ndarray) -> np.ndarray:
    """The region stiffness of each skin node.

    Parameters
    ----------
    model : HeadModel
        Its skin's ``region`` point array indexes ``model.regions``.
    skin_vertex : (n_skin,) np.ndarray
        The model skin vertex of each node.

    Returns
    -------
    (n_skin,) np.ndarray
        Stiffness, N/mm per spring.
    """
    skin = model.skin
    region = np.asarray(skin.point_arrays.get("region", np.zeros(skin.n_vertices, int)))[skin_vertex]
    k_region = np.array(list(model.regions.values()) or [DEFAULT_REGION_STIFFNESS_N_PER_MM])
    return k_region[np.clip(region, 0, len(k_region) - 1)]


def _vertex_areas(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Each skin node's share of the skin area: a third of each of its faces'.

    Parameters
    ----------
    verts : (n_skin, 3) np.ndarray
        Positions, mm.
    faces : (F, 3) np.ndarray

    Returns
    -------
    (n_skin,) np.ndarray
        Area, mm².
    """
    per_corner = np.repeat(face_areas(Mesh(verts, faces)) / 3.0, 3)
    return np.bincount(faces.ravel(), weights=per_corner, minlength=len(verts))


def _add_sphincter(
    net: _SpringBlocks, index: int, muscle: Muscle, verts: np.ndarray, tree: cKDTree, params: PhysicsParams
) -> tuple[np.ndarray, np.ndarray]:
    """Waters' sphincter: the skin around the ring drawn toward the ring's centre.

    The centre is a point carried by the origin part; each skin node of the
    zone gets a tension-only spring to it, weighted by its distance from the
    ring.

    Parameters
    ----------
    net : _SpringBlocks
    index : int
        The muscle's index (its springs' driver).
    muscle : Muscle
        A sphincter; ``insertion_vertices`` is its ring.
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm.
    tree : cKDTree
        Of ``verts``.
    params : PhysicsParams

    Returns
    -------
    zone : (Z,) np.ndarray
        Skin nodes of the zone of influence.
    weight : (Z,) np.ndarray
        Their falloff weights, 0-1.
    """
    ring = np.asarray(muscle.insertion_vertices, np.int64)  # model vertex i is node i
    reach = SPHINCTER_ZONE_RATIO * float(muscle.influence_radius_mm)
    zone = np.unique(np.concatenate(tree.query_ball_point(verts[ring], reach)))
    d_ring = np.min(np.linalg.norm(verts[zone][:, None] - verts[ring][None], axis=2), axis=1)
    weight = _falloff(d_ring, reach)
    centre = np.asarray(muscle.centre_mm if muscle.centre_mm is not None else verts[ring].mean(axis=0), float)
    centre_node = net.bone_node(muscle.origin_part, -1 - index)
    net.virtual[centre_node] = centre
    k = muscle.stiffness * params.muscle_gain * weight / weight.sum()
    net.add_pairs(
        zone, np.full(len(zone), centre_node), rest=np.linalg.norm(verts[zone] - centre, axis=1),
        k1=k * params.muscle_passive_ratio, k2=k,
        kind=KIND_MUSCLE, shorten=muscle.max_shortening, driver=index, tension=True,
    )  # fmt: skip
    return zone, weight


def _add_radial_muscle(
    net: _SpringBlocks, index: int, muscle: Muscle, verts: np.ndarray, tree: cKDTree, params: PhysicsParams
) -> tuple[np.ndarray, np.ndarray]:
    """A radial muscle: each skin node of its zone pulled toward the mean of its origin vertices.

    The zone is the skin within the influence radius of the insertion's
    centre, plus the insertion vertices (full weight); each zone node gets a
    tension-only spring to the origin's mean, stiffness ``k · w / Σw``.

    Parameters
    ----------
    net : _SpringBlocks
    index : int
        The muscle's index (its springs' driver).
    muscle : Muscle
        A radial muscle.
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm.
    tree : cKDTree
        Of ``verts``.
    params : PhysicsParams

    Returns
    -------
    zone : (Z,) np.ndarray
        Skin nodes of the zone of influence.
    weight : (Z,) np.ndarray
        Their falloff weights, 0-1.
    """
    insertion = np.asarray(muscle.insertion_vertices, np.int64)  # model vertex i is node i
    radius = float(muscle.influence_radius_mm)
    centre = verts[insertion].mean(axis=0)
    zone = np.asarray(tree.query_ball_point(centre, radius), np.int64)
    zone = np.union1d(zone, insertion)
    weight = _falloff(np.linalg.norm(verts[zone] - centre, axis=1), radius)
    weight[np.isin(zone, insertion)] = 1.0
    share = weight / weight.sum()
    origin = np.array([net.bone_node(muscle.origin_part, v) for v in muscle.origin_vertices])
    origin_mm = net.bone_vertices[muscle.origin_part][list(muscle.origin_vertices)].mean(axis=0)
    count = len(zone)
    origin_rows = np.repeat(np.arange(count), len(origin))
    k = muscle.stiffness * params.muscle_gain * share
    net.add(
        np.r_[zone, np.tile(origin, count)], np.r_[np.arange(count), origin_rows],
        np.r_[np.ones(count), -np.full(len(origin_rows), 1.0 / len(origin))], count,
        rest=np.linalg.norm(verts[zone] - origin_mm, axis=1), k1=k * params.muscle_passive_ratio, k2=k,
        kind=KIND_MUSCLE, shorten=muscle.max_shortening, driver=index, tension=True,
    )  # fmt: skip
    return zone, weight


def _add_muscles(
    net: _SpringBlocks, model: HeadModel, params: PhysicsParams, verts: np.ndarray, tree: cKDTree
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """All muscles' springs, and which muscle's zone each skin node is most in.

    Parameters
    ----------
    net : _SpringBlocks
    model : HeadModel
    params : PhysicsParams
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm.
    tree : cKDTree
        Of ``verts``.

    Returns
    -------
    muscle_zone : dict
        Muscle name -> (Z,) skin nodes of its zone of influence.
    zone_weight : (n_skin,) np.ndarray
        Each node's highest falloff weight over the muscles, 0 outside every zone.
    zone_owner : (n_skin,) np.ndarray
        The muscle of that weight, −1 outside every zone.
    """
    zone_weight = np.zeros(net.n_skin)
    zone_owner = np.full(net.n_skin, -1)
    muscle_zone: dict[str, np.ndarray] = {}
    for index, muscle in enumerate(model.muscles):
        add_muscle = _add_sphincter if muscle.kind == "sphincter" else _add_radial_muscle
        zone, weight = add_muscle(net, index, muscle, verts, tree, params)
        muscle_zone[muscle.name] = zone
        better = weight > zone_weight[zone]
        zone_weight[zone[better]] = weight[better]
        zone_owner[zone[better]] = index
    return muscle_zone, zone_weight, zone_owner


def _add_skin_edges(
    net: _SpringBlocks,
    params: PhysicsParams,
    verts: np.ndarray,
    faces: np.ndarray,
    k_vertex: np.ndarray,
    zone_weight: np.ndarray,
    zone_owner: np.ndarray,
) -> None:
    """A spring on every skin mesh edge, stiffness the mean of its ends' region stiffness × ``skin_gain``.

    Each edge is driven by the muscle whose zone its more weighted end is in
    (stage 2 at ``skin_stage2_ratio`` × the stiffness).

    Parameters
    ----------
    net : _SpringBlocks
    params : PhysicsParams
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm.
    faces : (F, 3) np.ndarray
    k_vertex : (n_skin,) np.ndarray
        Region stiffness per node, N/mm.
    zone_weight, zone_owner : (n_skin,) np.ndarray
        From :func:`_add_muscles`.
    """
    edges = _edges(faces)
    k = params.skin_gain * 0.5 * (k_vertex[edges[:, 0]] + k_vertex[edges[:, 1]])
    driving_end = np.where(zone_weight[edges[:, 0]] >= zone_weight[edges[:, 1]], edges[:, 0], edges[:, 1])
    net.add_pairs(
        edges[:, 1], edges[:, 0], rest=np.linalg.norm(verts[edges[:, 1]] - verts[edges[:, 0]], axis=1),
        k1=k, k2=k * params.skin_stage2_ratio, kind=KIND_SKIN, driver=zone_owner[driving_end],
    )  # fmt: skip


def _add_flexion(
    net: _SpringBlocks, params: PhysicsParams, verts: np.ndarray, faces: np.ndarray, k_vertex: np.ndarray
) -> None:
    """Flexion springs: across every interior edge, between the two vertices opposite it.

    The skin resists folding (a membrane of edge springs alone buckles
    under compression); stiffness ``bending_ratio`` × the edge springs'.

    Parameters
    ----------
    net : _SpringBlocks
    params : PhysicsParams
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm.
    faces : (F, 3) np.ndarray
    k_vertex : (n_skin,) np.ndarray
        Region stiffness per node, N/mm.
    """
    face_edges = _face_edges(faces)
    opposite = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    key = face_edges[:, 0] * (net.n_skin + 1) + face_edges[:, 1]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    pair = np.flatnonzero(sorted_key[1:] == sorted_key[:-1])
    a, b = opposite[order[pair]], opposite[order[pair + 1]]
    keep = a != b
    a, b = a[keep], b[keep]
    k = params.skin_gain * params.bending_ratio * 0.5 * (k_vertex[a] + k_vertex[b])
    net.add_pairs(b, a, rest=np.linalg.norm(verts[b] - verts[a], axis=1), k1=k, k2=k, kind=KIND_SKIN)


def _add_support(
    net: _SpringBlocks,
    model: HeadModel,
    params: PhysicsParams,
    verts: np.ndarray,
    tree: cKDTree,
    side: np.ndarray,
    tissue: _TissueColumns,
) -> int:
    """The soft-tissue layer: each model spring spread over the skin within ``support_radius_mm`` of its end.

    One spring per skin node of the spread, from the bone vertex, stiffness
    ``k · w`` (cosine falloff weights summing to one); a lip's skin is
    spread to only from its own jaw. Adds each node's depth, stiffness and
    part to ``tissue``.

    Parameters
    ----------
    net : _SpringBlocks
    model : HeadModel
    params : PhysicsParams
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm.
    tree : cKDTree
        Of ``verts``.
    side : (n_skin,) np.ndarray
        :func:`lip_sides` of the nodes.
    tissue : _TissueColumns
        Updated in place.

    Returns
    -------
    int
        The model's springs, 0 without any.
    """
    springs = model.springs
    if springs is None or not len(springs):
        return 0
    ends = springs.skin_vertex
    near = tree.query_ball_point(verts[ends], params.support_radius_mm)
    k_best = np.zeros(net.n_skin)
    skin_nodes, bone_nodes, stiffness, rest = [], [], [], []
    for q in range(len(springs)):
        part = springs.parts[int(springs.part[q])]
        bone = net.bone_node(part, int(springs.skull_vertex[q]))
        bone_mm = net.bone_vertices[part][int(springs.skull_vertex[q])]
        zone = np.union1d(np.asarray(near[q], np.int64), [ends[q]])
        # a lip hangs on its own jaw: no spring from the maxilla to the lower lip, or back
        wrong = -1 if part in UPPER_PARTS else (1 if part in LOWER_PARTS else 0)
        zone = zone[side[zone] != wrong] if wrong else zone
        if not len(zone):
            continue
        weight = _falloff(np.linalg.norm(verts[zone] - verts[ends[q]], axis=1), params.support_radius_mm)
        weight += SUPPORT_WEIGHT_FLOOR
        weight /= weight.sum()
        lengths = np.linalg.norm(verts[zone] - bone_mm, axis=1)
        k = float(springs.stiffness[q]) * params.support_gain * weight
        skin_nodes.append(zone)
        bone_nodes.append(np.full(len(zone), bone))
        stiffness.append(k)
        rest.append(lengths)
        tissue.depth_sum[zone] += weight * lengths
        tissue.depth_weight[zone] += weight
        tissue.k_sum[zone] += k
        better = k > k_best[zone]
        k_best[zone[better]] = k[better]
        tissue.part_best[zone[better]] = net.parts.index(part)
    k = np.concatenate(stiffness)
    net.add_pairs(
        np.concatenate(skin_nodes), np.concatenate(bone_nodes), rest=np.concatenate(rest), k1=k, k2=k,
        kind=KIND_SUPPORT,
    )  # fmt: skip
    return len(springs)


def _add_fill(
    net: _SpringBlocks,
    model: HeadModel,
    params: PhysicsParams,
    verts: np.ndarray,
    side: np.ndarray,
    k_vertex: np.ndarray,
    area: np.ndarray,
    tissue: _TissueColumns,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Skin no model spring reaches (lips over the teeth, nose, ears): a column of tissue to the nearest bone.

    The nearest bone vertex on the skin's own jaw (for the lips), at depth
    L; as stiff per mm² of skin as the model's springs: region k ×
    ``FILL_REFERENCE_DEPTH_MM`` / L per ``FILL_SPRING_AREA_MM2``. Skin beyond
    ``fill_max_depth_mm`` from any bone is left to be held. Nothing is
    filled unless ``fill_unsupported``.

    Parameters
    ----------
    net : _SpringBlocks
    model : HeadModel
    params : PhysicsParams
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm.
    side : (n_skin,) np.ndarray
        :func:`lip_sides` of the nodes.
    k_vertex : (n_skin,) np.ndarray
        Region stiffness per node, N/mm.
    area : (n_skin,) np.ndarray
        Skin area per node, mm².
    tissue : _TissueColumns
        Read for the unsupported nodes; updated in place for the filled ones.

    Returns
    -------
    held : (H,) np.ndarray
        Unsupported skin nodes too far from bone, to be held.
    fill : (K,) np.ndarray
        Filled skin nodes.
    fill_depth : (K,) np.ndarray
        Their depth L, mm.
    """
    unsupported = np.flatnonzero(tissue.depth_weight == 0)
    if not (len(unsupported) and params.fill_unsupported):
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    bone_parts = [p for p in net.parts if model.skull[p].n_vertices]
    bone_mm = np.vstack([net.bone_vertices[p] for p in bone_parts])
    owner = np.concatenate([np.full(len(net.bone_vertices[p]), i) for i, p in enumerate(bone_parts)])
    first = np.cumsum([0] + [len(net.bone_vertices[p]) for p in bone_parts])
    depth = np.full(len(unsupported), np.inf)
    nearest = np.zeros(len(unsupported), np.int64)
    for lip, allowed in ((0, bone_parts), (1, UPPER_PARTS), (-1, LOWER_PARTS)):
        here = side[unsupported] == lip
        candidates = np.flatnonzero(np.isin(np.array(bone_parts)[owner], [p for p in allowed if p in bone_parts]))
        if here.any() and len(candidates):
            d, j = cKDTree(bone_mm[candidates]).query(verts[unsupported[here]])
            depth[here], nearest[here] = d, candidates[j]
    ok = depth <= params.fill_max_depth_mm
    held, fill, fill_depth = unsupported[~ok], unsupported[ok], depth[ok]
    if not len(fill):
        return held, fill, fill_depth
    fill_part = [bone_parts[owner[q]] for q in nearest[ok]]
    bone = np.array([net.bone_node(p, int(q - first[owner[q]])) for p, q in zip(fill_part, nearest[ok], strict=True)])
    k = (
        params.support_gain * k_vertex[fill] * FILL_REFERENCE_DEPTH_MM / np.maximum(fill_depth, FILL_MIN_DEPTH_MM)
        * area[fill] / FILL_SPRING_AREA_MM2
    )  # fmt: skip
    net.add_pairs(fill, bone, rest=fill_depth, k1=k, k2=k, kind=KIND_SUPPORT)
    tissue.depth_sum[fill] += fill_depth
    tissue.depth_weight[fill] += 1.0
    tissue.k_sum[fill] += k
    tissue.part_best[fill] = [net.parts.index(p) for p in fill_part]
    return held, fill, fill_depth


def _add_shear(net: _SpringBlocks, params: PhysicsParams, verts: np.ndarray, tissue: _TissueColumns) -> None:
    """Shear: the tissue column under a skin node resists sliding over the bone as well as being pushed onto it.

    A zero-length spring from each supported node to its rest position,
    carried by its stiffest support's bone, of stiffness ``G·A/L = k_support
    · shear_ratio`` (G = E/3 for incompressible tissue).

    Parameters
    ----------
    net : _SpringBlocks
    params : PhysicsParams
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm.
    tissue : _TissueColumns
        After the support and fill.
    """
    tethered = np.flatnonzero((tissue.k_sum > 0) & (tissue.part_best >= 0))
    if not len(tethered):
        return
    carriers = [net.parts[tissue.part_best[n]] for n in tethered]
    net.add_rest_tethers(tethered, carriers, SHEAR_ANCHOR_KEY, params.shear_ratio * tissue.k_sum[tethered], verts)


def _add_far_tissue_hold(
    net: _SpringBlocks,
    params: PhysicsParams,
    verts: np.ndarray,
    held: np.ndarray,
    fill: np.ndarray,
    fill_depth: np.ndarray,
    tissue: _TissueColumns,
) -> int:
    """Far tissue: filled skin is also tied to its rest place on the cranium, the more the nearer the held skin.

    Stiffness: the node's support and shear × (L / L_held)², L its fill
    depth, L_held its distance to the held skin (see the module docstring),
    instead of following the bone fully up to ``fill_max_depth_mm`` and not
    at all beyond (such a hard switch moves submental skin 20-30 mm under
    the mandible with it: 5-6 mm in a 6 mm setback, where the FEM gives
    0.3-3 mm). Only with ``far_tissue_hold``, held skin and a cranium.

    Parameters
    ----------
    net : _SpringBlocks
    params : PhysicsParams
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm.
    held, fill, fill_depth : np.ndarray
        From :func:`_add_fill`: (H,) held nodes, (K,) filled nodes, (K,) their depth, mm.
    tissue : _TissueColumns
        After the support and fill.

    Returns
    -------
    int
        Filled nodes so held, 0 or K.
    """
    if not (params.far_tissue_hold and len(held) and len(fill) and "cranium" in net.parts):
        return 0
    d_held, _ = cKDTree(verts[held]).query(verts[fill])
    ratio = fill_depth / np.maximum(d_held, FAR_HOLD_MIN_DISTANCE_MM)
    k = tissue.k_sum[fill] * (1.0 + params.shear_ratio) * ratio**2
    net.add_rest_tethers(fill, ["cranium"] * len(fill), FAR_HOLD_ANCHOR_KEY, k, verts)
    return len(fill)


def _holding_part(parts: tuple[str, ...]) -> int:
    """Index of the part held skin moves with: the cranium, else the first part."""
    return parts.index("cranium") if "cranium" in parts else 0


def _hold_skin(
    G: sp.csr_matrix, n_skin: int, parts: tuple[str, ...], held: np.ndarray, node_part: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Which nodes are free: skin nodes, except the held ones and skin tied to no bone.

    Skin pieces no spring path joins to a bone would float: they are held
    too (and logged). Held skin moves with :func:`_holding_part`.

    Parameters
    ----------
    G : (S, N) sparse matrix
        Incidence.
    n_skin : int
        Skin nodes (the first ``n_skin``).
    parts : tuple of str
        Bone part names.
    held : (H,) np.ndarray
        Skin nodes to hold.
    node_part : (N,) np.ndarray
        Updated in place for the held skin.

    Returns
    -------
    free : (N,) np.ndarray of bool
    floating : (M,) np.ndarray
        The skin nodes held for being tied to no bone.
    """
    free = np.zeros(G.shape[1], bool)
    free[:n_skin] = True
    if len(held):
        free[held] = False
        node_part[held] = _holding_part(parts)
    n_comp, comp = connected_components(abs(G.T @ G) > 0, directed=False)
    anchored = np.zeros(n_comp, bool)
    anchored[np.unique(comp[n_skin:])] = True
    floating = np.flatnonzero(~anchored[comp[:n_skin]])
    if len(floating):
        log.warning("%d skin vertices are tied to no bone (no spring path): held fixed", len(floating))
        free[floating] = False
        node_part[floating] = _holding_part(parts)
    return free, floating


def _tissue_depth(verts: np.ndarray, tissue: _TissueColumns) -> np.ndarray:
    """The depth of tissue under each skin node, for its mass.

    The weighted mean of its supports' rest lengths; the nearest supported
    node's where it has none; clipped to the model springs' range.

    Parameters
    ----------
    verts : (n_skin, 3) np.ndarray
        Skin node positions, LPS mm.
    tissue : _TissueColumns
        After the support and fill.

    Returns
    -------
    (n_skin,) np.ndarray
        Depth, mm.
    """
    supported = tissue.depth_weight > 0
    depth = np.full(len(verts), DEFAULT_TISSUE_DEPTH_MM)
    if supported.any():
        depth[supported] = tissue.depth_sum[supported] / tissue.depth_weight[supported]
        if (~supported).any():
            _, nearest = cKDTree(verts[supported]).query(verts[~supported])
            depth[~supported] = depth[supported][nearest]
    return np.clip(depth, MASS_DEPTH_MIN_MM, MASS_DEPTH_MAX_MM)


def _masses(
    params: PhysicsParams, free: np.ndarray, area: np.ndarray, depth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Node masses and damping: the tissue under each free skin node, and its area (eq. 1's R).

    Parameters
    ----------
    params : PhysicsParams
    free : (N,) np.ndarray of bool
    area : (n_skin,) np.ndarray
        Skin area per node, mm².
    depth : (n_skin,) np.ndarray
        Tissue depth per node, mm.

    Returns
    -------
    mass : (N,) np.ndarray
        t; 0 on kinematic nodes.
    damping : (N,) np.ndarray
        N·s/mm; 0 on kinematic nodes.
    """
    n_bone = len(free) - len(area)
    density = params.tissue_density_g_cm3 * DENSITY_G_CM3_TO_T_PER_MM3
    mass = np.where(free, density * np.r_[area * depth, np.zeros(n_bone)], 0.0)
    damping = np.where(free, params.damping_n_s_per_mm3 * np.r_[area, np.zeros(n_bone)], 0.0)
    return mass, damping


def build_network(model: HeadModel, params: PhysicsParams | None = None, *, jaw_moves: bool = True) -> SimModel:
    """The mass-spring network of a HeadModel (see module docstring); ``jaw_moves`` for ``open_mouth='auto'``."""
    params = params or PhysicsParams()
    verts, faces, skin_vertex, fissure = _cut_mouth(model, params, jaw_moves)
    n_skin = len(verts)
    k_vertex = _vertex_stiffness(model, skin_vertex)
    net = _SpringBlocks(model, n_skin)
    tree = cKDTree(verts)
    side = lip_sides(model, verts)
    # muscles first: their zones decide the skin springs' drivers
    muscle_zone, zone_weight, zone_owner = _add_muscles(net, model, params, verts, tree)
    _add_skin_edges(net, params, verts, faces, k_vertex, zone_weight, zone_owner)
    if params.bending_ratio > 0:
        _add_flexion(net, params, verts, faces, k_vertex)
    tissue = _TissueColumns.empty(n_skin)
    n_support_model = _add_support(net, model, params, verts, tree, side, tissue)
    area = _vertex_areas(verts, faces)
    held, fill, fill_depth = _add_fill(net, model, params, verts, side, k_vertex, area, tissue)
    if params.shear_ratio > 0:
        _add_shear(net, params, verts, tissue)
    n_far = _add_far_tissue_hold(net, params, verts, held, fill, fill_depth, tissue)

    G = net.incidence()
    x0, node_part, bone_nodes = net.node_positions(verts)
    free, floating = _hold_skin(G, n_skin, net.parts, held, node_part)
    mass, damping = _masses(params, free, area, _tissue_depth(verts, tissue))
    kind = net.column("kind")
    network = Network(
        x0_mm=x0,
        free=free,
        mass_t=mass,
        damping_n_s_per_mm=damping,
        node_part=node_part,
        parts=net.parts,
        G=G,
        rest_mm=net.column("rest"),
        shorten=net.column("shorten"),
        k1=net.column("k1"),
        k2=net.column("k2"),
        driver=net.column("driver").astype(np.int64),
        tension_only=net.column("tension").astype(bool),
        kind=kind.astype(np.int8),
        muscles=tuple(m.name for m in model.muscles),
        compression_ratio=None
        if params.skin_compression_ratio == 1.0
        else np.where(kind == KIND_SKIN, params.skin_compression_ratio, 1.0),
        switch_cr=np.where(kind == KIND_MUSCLE, params.muscle_switch_cr, params.skin_switch_cr),
        switch_band=params.switch_band,
    )
    report = {
        "skin_nodes": n_skin,
        "bone_nodes": len(net.bone_keys),
        "springs": {
            "skin": int((network.kind == KIND_SKIN).sum()),
            "support": int((network.kind == KIND_SUPPORT).sum()),
            "support_from_model_springs": n_support_model,
            "muscle_segments": int((network.kind == KIND_MUSCLE).sum()),
            "shear": int((network.kind == KIND_SHEAR).sum()),
        },
        "mouth_opened_vertices": int(n_skin - model.skin.n_vertices),
        "skin_vertices_filled_to_nearest_bone": len(fill),
        "skin_vertices_held_far_from_bone": len(held),
        "filled_skin_vertices_also_held": n_far,
        "floating_skin_vertices": len(floating),
        "mass_g": round(float(mass.sum()) * GRAMS_PER_TONNE, 1),
    }
    return SimModel(
        network=network,
        n_skin=n_skin,
        skin_faces=faces,
        skin_vertex=skin_vertex,
        bone_nodes=bone_nodes,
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

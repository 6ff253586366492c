"""Assemble the layered :class:`HeadModel` from a route's surfaces and landmarks (the paper's four layers).

Shared by every route:

1. **Landmarks snapped** to vertex indices of the final (decimated) meshes:
   the nearest vertex of the landmark's surface is moved onto the landmark
   (when that flips no face and moves it less than
   ``AssembleParams.max_snap_mm``), so index and position agree.
2. **Muscles** from the table (``stages/model/tables.py``): anchors computed
   from the landmarks, origin vertices on the skull part, insertion vertices
   on the skin, sphincters as ordered rings. A muscle whose landmarks are
   missing is listed as missing, never guessed. Each radial muscle's line is
   checked not to pass through bone.
3. **Skin regions** (nearest region seed) with their stiffness, and
   **soft-tissue springs** from skull vertices along the bone normal to the
   skin.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from pipeline.data import SKULL_PART_NAMES, HeadModel, Landmarks, Mesh, ModelLandmark, Muscle, SoftTissueSprings
from pipeline.errors import StageError
from pipeline.stage import Params, stage
from stages.mesh.geometry import grid_subsample, vertex_normals
from stages.mesh.query import MeshQuery
from stages.model.fit import model_frame
from stages.model.landmarks import RULES
from stages.model.register import Similarity
from stages.model.tables import INCISOR_TIPS, OTHER_REGION, REGIONS, SPRINGS, Anchor, muscle_specs

__all__ = [
    "AssembleParams",
    "assemble_model",
    "attach_muscles",
    "muscle_lines",
    "skin_regions",
    "soft_tissue_springs",
]

log = logging.getLogger("headmodel.stages.model.assemble")

SKULL_PARTS = (*SKULL_PART_NAMES, "skull")
BONE_PARTS = ("cranium", "maxilla", "mandible", "skull")


class AssembleParams(Params):
    """Switches for the model layers."""

    muscles: bool = Field(True, description="Attach the muscle table's muscles (needs landmarks).")
    springs: bool = Field(True, description="Build soft-tissue springs from bone to skin.")
    snap_landmarks: bool = Field(True, description="Move each landmark's nearest vertex onto the landmark.")
    max_snap_mm: float = Field(
        1.5,
        ge=0,
        description="A landmark's nearest vertex is moved onto it when closer than this (mm): about half the edge "
        "length in the decimated meshes' detail regions, so the surface changes by less than the decimation error.",
    )
    muscle_end_clearance_mm: float = Field(
        3.0, ge=0, description="A muscle line may run in bone within this of its ends without counting as a bone "
        "crossing (mm): its origin patch is on a curved bone that the line leaves at a grazing angle, its insertion a "
        "few mm above the bone on the thin skin of the lips and eyelids.",
    )  # fmt: skip
    absent_parts: list[Literal["teeth_upper", "teeth_lower"]] = Field(
        default_factory=list,
        description="Skull parts the patient does not have, left out with their landmarks: the teeth of an "
        "edentulous patient on a route that fits the template's dentate skull (cephalograms, scan, photos; "
        "a CT finds none by itself).",
    )


class _Placer:
    """Anchors -> LPS points: landmark mean plus an offset in the head frame, scaled like the head."""

    def __init__(self, landmarks: Landmarks, frame: dict[str, Any], scale: float):
        self.lm = {p.name: np.asarray(p.position_mm, float) for p in landmarks.points}
        self.missing = dict(landmarks.missing)
        self.axes = np.column_stack([frame["x"], frame["y"], frame["z"]])
        self.scale = scale

    def lacks(self, a: Anchor) -> list[str]:
        return [k for k in a.landmarks if k not in self.lm]

    def point(self, a: Anchor) -> np.ndarray:
        w = np.array(list(a.landmarks.values()), float)
        p = sum(wi * self.lm[k] for k, wi in zip(a.landmarks, w, strict=True)) / w.sum()
        return p + self.scale * self.axes @ np.asarray(a.offset_mm, float)


def _near(mesh: Mesh, tree: cKDTree, p: np.ndarray, radius_mm: float) -> tuple[int, ...]:
    idx = tree.query_ball_point(p, radius_mm)
    if not idx:
        idx = [int(tree.query(p)[1])]
    return tuple(sorted(int(i) for i in idx))


def attach_muscles(
    skin: Mesh,
    skull: dict[str, Mesh],
    landmarks: Landmarks,
    frame: dict[str, Any],
    scale: float,
    end_clearance_mm: float = 3.0,
) -> tuple[list[Muscle], dict[str, str], dict[str, Any]]:
    """Muscles of the table attached to the meshes by vertex indices.

    Each muscle's anchors are placed from the landmarks (with the origin's fallback anchor where
    its landmarks are missing) and projected onto their surfaces: the origin patch is the skull
    vertices within ``origin_radius_mm`` (scaled), the insertion the skin vertices within
    ``insertion_radius_mm``; a sphincter's insertion is its ordered ring of skin vertices. A maxilla
    origin moves to the cranium on a split skull without a maxilla.

    Parameters
    ----------
    skin : Mesh
        The model's skin (LPS mm).
    skull : dict of str to Mesh
        The skull parts (LPS mm).
    landmarks : Landmarks
        The model's landmarks (LPS mm), with ``missing``.
    frame : dict
        The head frame (``x``, ``y``, ``z`` axes in LPS), for the anchors' offsets.
    scale : float
        The head's scale against the generic one (the template fit's), for offsets and radii.
    end_clearance_mm : float, optional
        How far from its ends a muscle line may run in bone without counting as a crossing (mm).

    Returns
    -------
    muscles : list of Muscle
        The attached muscles, in the table's order.
    missing : dict of str to str
        ``muscle:<name>`` -> why it could not be attached (its lacking landmarks, or its part).
    checks : dict of str to dict
        Per muscle: anchor-to-surface distances (mm), length (mm) and bone crossings (radial), or the
        ring's vertex count (sphincter).
    """
    placer = _Placer(landmarks, frame, scale)
    trees = {"skin": cKDTree(skin.vertices_mm), **{k: cKDTree(m.vertices_mm) for k, m in skull.items()}}
    queries = {"skin": MeshQuery(skin), **{k: MeshQuery(m) for k, m in skull.items()}}
    meshes = {"skin": skin, **skull}
    muscles: list[Muscle] = []
    missing: dict[str, str] = {}
    checks: dict[str, Any] = {}
    for spec in muscle_specs():
        o_spec = spec.origin
        if placer.lacks(o_spec) and spec.origin_fallback is not None and not placer.lacks(spec.origin_fallback):
            o_spec = spec.origin_fallback  # e.g. no molars (edentulous): the same place from other landmarks
        anchors = [a for a in (o_spec, spec.insertion, spec.ring_centre) if a is not None]
        lacking = sorted({k for a in anchors for k in placer.lacks(a)})
        if lacking:
            why = "; ".join(f"{k}: {placer.missing.get(k, 'not located')}" for k in lacking)
            missing[f"muscle:{spec.name}"] = f"needs landmarks {', '.join(lacking)} ({why})"
            continue
        part = o_spec.part
        if part == "maxilla" and part not in skull and {"cranium", "mandible"} <= set(skull):
            # a split skull without a maxilla (no upper teeth: an edentulous CT): the maxilla is in the cranium
            part = "cranium"
        if part not in skull:
            missing[f"muscle:{spec.name}"] = f"the model has no {part} surface"
            continue
        o_anchor = placer.point(o_spec)
        o_point = queries[part].project(o_anchor)
        origin = _near(skull[part], trees[part], o_point, spec.origin_radius_mm * scale)
        check: dict[str, Any] = {"origin_anchor_to_bone_mm": round(float(np.linalg.norm(o_point - o_anchor)), 2)}
        if o_spec is not spec.origin:
            check["origin_from"] = "+".join(o_spec.landmarks) + f" (no {', '.join(placer.lacks(spec.origin))})"
        if spec.kind == "radial":
            assert spec.insertion is not None
            i_anchor = placer.point(spec.insertion)
            i_point = queries["skin"].project(i_anchor)
            insertion = _near(skin, trees["skin"], i_point, spec.insertion_radius_mm * scale)
            # the line of action: from the origin patch (its centroid put back on the bone surface,
            # a convex patch's centroid lies inside the bone) to the insertion patch
            a = queries[part].project(meshes[part].vertices_mm[list(origin)].mean(axis=0))
            b = skin.vertices_mm[list(insertion)].mean(axis=0)
            check["insertion_anchor_to_skin_mm"] = round(float(np.linalg.norm(i_point - i_anchor)), 2)
            check["length_mm"] = round(float(np.linalg.norm(b - a)), 2)
            check["bone_crossings"] = _bone_crossings(a, b, queries, skull, end_clearance_mm)
            centre = None
        else:
            assert spec.ring_centre is not None
            c = placer.point(spec.ring_centre)
            insertion = _ring(spec, c, placer, queries["skin"], trees["skin"])
            centre = (float(c[0]), float(c[1]), float(c[2]))
            check["ring_vertices"] = len(insertion)
        checks[spec.name] = check
        muscles.append(
            Muscle(
                name=spec.name,
                kind=spec.kind,
                origin_part=part,
                origin_vertices=origin,
                insertion_vertices=insertion,
                stiffness=spec.stiffness_n_per_mm,
                max_shortening=spec.max_shortening,
                influence_radius_mm=spec.influence_radius_mm * scale,
                action_units=spec.action_units,
                centre_mm=centre,
            )
        )
    return muscles, missing, checks


def _ring(spec: Any, c: np.ndarray, placer: _Placer, skin: MeshQuery, tree: cKDTree) -> tuple[int, ...]:
    """Ordered skin vertices on the ellipse around ``c`` in the head frame's x-z plane (duplicates dropped)."""
    ax, az = spec.ring_axes_mm
    t = np.linspace(0, 2 * np.pi, spec.ring_points, endpoint=False)
    local = np.column_stack([ax * np.cos(t), np.zeros_like(t), az * np.sin(t)])
    pts = c + placer.scale * local @ placer.axes.T
    # the ring lies on the face: each point goes to the nearest skin vertex of its projection
    out: list[int] = []
    for p in pts:
        v = int(tree.query(skin.project(p))[1])
        if not out or (v != out[-1] and v != out[0]):
            out.append(v)
    return tuple(out)


def _bone_crossings(
    a: np.ndarray, b: np.ndarray, queries: dict[str, MeshQuery], skull: dict[str, Mesh], end_clearance_mm: float
) -> int:
    """How many times the segment a -> b passes through bone (in and out), away from its ends.

    Crossings of the skull surfaces beyond ``end_clearance_mm`` from either
    end are counted per part, two (entering and leaving) making one pass: leaving
    the origin's bone at a grazing angle is not a pass; going through a cheekbone is.
    """
    length = float(np.linalg.norm(b - a))
    c = end_clearance_mm / max(length, 1e-9)
    n = 0
    for k in skull:
        t = queries[k].segment_hits(a, b)
        n += int(((t > c) & (t < 1 - c)).sum()) // 2
    return n


def skin_regions(
    skin: Mesh, landmarks: Landmarks, frame: dict[str, Any], scale: float
) -> tuple[np.ndarray, dict[str, float]]:
    """Region index per skin vertex and region name -> stiffness, by the nearest region seed.

    A vertex belongs to the region of its nearest seed within that region's reach (scaled); the
    others to the scalp/neck region, the last.

    Parameters
    ----------
    skin : Mesh
        The skin (LPS mm).
    landmarks : Landmarks
        The landmarks the seeds are placed from; seeds whose landmarks are missing are skipped.
    frame : dict
        The head frame (``x``, ``y``, ``z`` axes in LPS).
    scale : float
        The head's scale against the generic one.

    Returns
    -------
    region : (N,) int32 ndarray
        Each skin vertex's index into the names.
    stiffness : dict of str to float
        Region name -> spring stiffness (N/mm), in index order.
    """
    placer = _Placer(landmarks, frame, scale)
    names = [r.name for r in REGIONS] + [OTHER_REGION[0]]
    stiffness = {r.name: r.stiffness_n_per_mm for r in REGIONS}
    stiffness[OTHER_REGION[0]] = OTHER_REGION[1]
    seeds, owner, reach = [], [], []
    for i, r in enumerate(REGIONS):
        for a in r.seeds:
            if placer.lacks(a):
                continue
            seeds.append(placer.point(a))
            owner.append(i)
            reach.append(r.reach_mm * scale)
    region = np.full(skin.n_vertices, len(REGIONS), np.int32)
    if seeds:
        d, j = cKDTree(np.array(seeds)).query(skin.vertices_mm)
        ok = d <= np.array(reach)[j]
        region[ok] = np.array(owner)[j[ok]]
    return region, {n: stiffness[n] for n in names}


def soft_tissue_springs(
    skin: Mesh, skull: dict[str, Mesh], region: np.ndarray, stiffness: dict[str, float]
) -> SoftTissueSprings:
    """Springs from sampled bone vertices along their outward normal to the skin (see ``SpringRules``).

    From each bone vertex sampled on a ``SPRINGS.sample_mm`` grid, a ray along the outward normal
    that meets the skin within ``max_depth_mm`` before any other bone gives a spring to the skin
    vertex nearest the hit; its stiffness is its region's, scaled by ``depth_reference_mm`` over its
    rest length.

    Parameters
    ----------
    skin : Mesh
        The skin (LPS mm).
    skull : dict of str to Mesh
        The skull parts (LPS mm).
    region : (N,) int ndarray
        Each skin vertex's region index (:func:`skin_regions`).
    stiffness : dict of str to float
        Region name -> stiffness (N/mm), in index order.

    Returns
    -------
    SoftTissueSprings
        One row per spring: part, skull vertex, skin vertex, rest length (mm), stiffness (N/mm).
    """
    names = list(stiffness)
    k_region = np.array([stiffness[n] for n in names])
    skin_q = MeshQuery(skin)
    skin_tree = cKDTree(skin.vertices_mm)
    bone_q = {k: MeshQuery(m) for k, m in skull.items() if k in BONE_PARTS}
    parts = tuple(k for k in SPRINGS.parts if k in skull) or tuple(k for k in skull if k in BONE_PARTS)
    rows: list[tuple[int, int, int, float, float]] = []
    for pi, part in enumerate(parts):
        m = skull[part]
        nrm = vertex_normals(m)
        for v in grid_subsample(m.vertices_mm, SPRINGS.sample_mm):
            a = m.vertices_mm[v] + SPRINGS.bone_clearance_mm * nrm[v]
            b = a + SPRINGS.max_depth_mm * nrm[v]
            ts = skin_q.segment_hits(a, b)
            if not len(ts):
                continue
            t_skin = float(ts[0])
            # another bone in between (the inner table seen from the outer, the teeth): no spring
            blocked = any(len(h := q.segment_hits(a, b)) and float(h[0]) < t_skin for q in bone_q.values())
            if blocked:
                continue
            hit = a + t_skin * (b - a)
            sv = int(skin_tree.query(hit)[1])
            rest = float(np.linalg.norm(skin.vertices_mm[sv] - m.vertices_mm[v]))
            k = k_region[region[sv]] * SPRINGS.depth_reference_mm / max(rest, 1.0)
            rows.append((pi, int(v), sv, rest, k))
    arr = np.array(rows, float).reshape(-1, 5)
    return SoftTissueSprings(parts, arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4])


def snap_landmarks(
    skin: Mesh, skull: dict[str, Mesh], landmarks: Landmarks, move: bool = True, max_move_mm: float = 1.5
) -> tuple[Mesh, dict[str, Mesh], dict[str, ModelLandmark], dict[str, float]]:
    """Landmarks as vertex indices of the final meshes; moves each nearest vertex onto its landmark.

    A vertex is moved only when the landmark lies on the surface (not a
    construction point such as sella), the move is under
    ``max_move_mm``, the vertex is no other landmark's and no adjacent face turns over.

    Parameters
    ----------
    skin : Mesh
        The skin (LPS mm).
    skull : dict of str to Mesh
        The skull parts (LPS mm).
    landmarks : Landmarks
        The landmarks (LPS mm); each goes to its rule's part (unknown names: the skin), and is
        skipped when the model lacks that part.
    move : bool, optional
        Move vertices onto landmarks (False: only find the nearest vertices).
    max_move_mm : float, optional
        The longest move (mm).

    Returns
    -------
    skin : Mesh
        The skin with moved vertices.
    skull : dict of str to Mesh
        The skull parts with moved vertices.
    landmarks : dict of str to ModelLandmark
        Name -> (mesh, vertex, position, confidence, source).
    snap_mm : dict of str to float
        Name -> distance from the landmark to its vertex after snapping (0 where moved; mm).
    """
    verts = {"skin": skin.vertices_mm.copy(), **{k: m.vertices_mm.copy() for k, m in skull.items()}}
    faces = {"skin": skin.faces, **{k: m.faces for k, m in skull.items()}}
    trees = {k: cKDTree(v) for k, v in verts.items()}
    out: dict[str, ModelLandmark] = {}
    dist: dict[str, float] = {}
    taken: set[tuple[str, int]] = set()
    for p in landmarks.points:
        part = RULES[p.name].part if p.name in RULES else "skin"
        if part not in verts:
            continue
        x = np.asarray(p.position_mm, float)
        d, v = trees[part].query(x)
        v = int(v)
        dist[p.name] = round(float(d), 3)
        movable = move and p.name in RULES and RULES[p.name].on_surface and (part, v) not in taken
        if movable and 0 < d <= max_move_mm and _move_ok(verts[part], faces[part], v, x):
            verts[part][v] = x
            dist[p.name] = 0.0
        taken.add((part, v))
        out[p.name] = ModelLandmark(p.name, part, v, tuple(float(c) for c in x), p.confidence, p.source)
    new_skin = Mesh(verts["skin"], skin.faces, skin.point_arrays, skin.cell_arrays, skin.name)
    new_skull = {k: Mesh(verts[k], m.faces, m.point_arrays, m.cell_arrays, m.name) for k, m in skull.items()}
    return new_skin, new_skull, out, dist


def _move_ok(v: np.ndarray, f: np.ndarray, i: int, x: np.ndarray) -> bool:
    adj = f[(f == i).any(axis=1)]
    before = np.cross(v[adj[:, 1]] - v[adj[:, 0]], v[adj[:, 2]] - v[adj[:, 0]])
    w = v.copy()
    w[i] = x
    after = np.cross(w[adj[:, 1]] - w[adj[:, 0]], w[adj[:, 2]] - w[adj[:, 0]])
    return bool((np.einsum("ij,ij->i", before, after) > 0).all())


def muscle_lines(model: HeadModel) -> list[np.ndarray]:
    """Each muscle as a polyline: origin -> insertion centroids, or its closed ring.

    Parameters
    ----------
    model : HeadModel
        The model.

    Returns
    -------
    list of (K, 3) float64 ndarray
        One per muscle in ``model.muscles``' order (LPS mm): two points for a radial muscle, the ring
        closed on its first vertex for a sphincter.
    """
    meshes = {"skin": model.skin, **model.skull}
    out = []
    for m in model.muscles:
        skin = model.skin.vertices_mm
        if m.kind == "sphincter":
            ring = skin[list(m.insertion_vertices)]
            out.append(np.vstack([ring, ring[:1]]))
        else:
            o = meshes[m.origin_part].vertices_mm[list(m.origin_vertices)].mean(axis=0)
            out.append(np.vstack([o, skin[list(m.insertion_vertices)].mean(axis=0)]))
    return out


def unseen_teeth(skull: dict[str, Mesh], fit_report: dict[str, Any] | None) -> list[str]:
    """Warnings for the template's teeth kept in a model whose cephalograms show no incisor tip of that arch.

    An X-ray or scan route fits the dentate template: without UIT (LIT) nothing measured the upper (lower)
    teeth, which an edentulous patient does not have (``absent_parts`` leaves them out). Empty for
    the routes that do not report which tips were measured (CT, photos).

    Parameters
    ----------
    skull : dict of str to Mesh
        The model's skull parts.
    fit_report : dict or None
        The route's fit report (``skull.incisor_tips_measured`` lists the tips measured).

    Returns
    -------
    list of str
        At most one warning.
    """
    seen = ((fit_report or {}).get("skull") or {}).get("incisor_tips_measured")
    if seen is None:
        return []
    parts = [part for part, tip in INCISOR_TIPS.items() if part in skull and tip not in seen]
    if not parts:
        return []
    tips = ", ".join(INCISOR_TIPS[p] for p in parts)
    return [
        f"no {tips} on the cephalograms: {', '.join(parts)} {'is' if len(parts) == 1 else 'are'} the template's, "
        f"placed by the fit; if the patient has none, set stages.assemble_model.absent_parts: [{', '.join(parts)}]"
    ]


@stage(
    name="assemble_model",
    version="7",
    params=AssembleParams,
    consumes={
        "surfaces": "surfaces",
        "route": "plan.route",
        "landmarks": "landmarks?",
        "fit_report": "report.fit?",
    },
    produces=("head_model", "report.assembly"),
)
def assemble_model(
    surfaces: dict[str, Mesh],
    route: dict[str, Any],
    params: AssembleParams,
    landmarks: Landmarks | None = None,
    fit_report: dict[str, Any] | None = None,
) -> tuple[HeadModel, dict[str, Any]]:
    """Put skin, skull parts, landmarks, muscles, regions and springs into a HeadModel.

    Parts in ``absent_parts`` are left out with their landmarks; landmarks are snapped to vertices
    (:func:`snap_landmarks`), the skin gets its ``region`` point array (:func:`skin_regions`), muscles
    are attached (:func:`attach_muscles`) and springs built (:func:`soft_tissue_springs`). Without
    landmarks the model has skin and skull only.

    Parameters
    ----------
    surfaces : dict of str to Mesh
        The final surfaces (``surfaces``), LPS mm: ``skin`` and skull parts.
    route : dict
        The plan's route (``plan.route``): its ``name`` and ``accuracy_class``.
    params : AssembleParams
        Layer switches, snap and clearance limits (mm), absent parts.
    landmarks : Landmarks, optional
        The landmarks (``landmarks``), LPS mm.
    fit_report : dict, optional
        The template fit's report (``report.fit``): the head's scale and, without porions and
        orbitales, its frame.

    Returns
    -------
    model : HeadModel
        The layered model; what could not be built is in ``model.missing``.
    report : dict
        Snap distances, muscle checks (bone crossings, anchor distances),
        spring and region counts, the frame's source and warnings.

    Raises
    ------
    StageError
        The route produced no skin or no skull surface, or no head frame can be found.

    Examples
    --------
    >>> from stages.model.assemble import assemble_model
    >>> route = {"name": "ct", "accuracy_class": "high"}
    >>> model, report = assemble_model(surfaces, route, landmarks=landmarks, fit_report=fit_report,
    ...                                springs=False)  # doctest: +SKIP
    >>> len(model.muscles), sorted(model.missing)[:2]  # doctest: +SKIP
    (29, [])
    """
    if "skin" not in surfaces:
        raise StageError("assemble_model", None, "the route produced no skin surface")
    absent = {p for p in params.absent_parts if p in surfaces}
    why_absent = "the patient has none (stages.assemble_model.absent_parts)"
    if absent:
        # the patient has no such part (an edentulous patient, the template's teeth fitted): leave it
        # out, and its landmarks, so that nothing (a ratio, a muscle) is measured on what is not there
        surfaces = {k: m for k, m in surfaces.items() if k not in absent}
        if landmarks is not None:
            gone = [p.name for p in landmarks.points if p.name in RULES and RULES[p.name].part in absent]
            landmarks = Landmarks(
                tuple(p for p in landmarks.points if p.name not in gone),
                {**landmarks.missing, **dict.fromkeys(gone, why_absent)},
            )
        log.info("left out (absent_parts): %s", ", ".join(sorted(absent)))
    skull = {k: m for k, m in surfaces.items() if k in SKULL_PARTS}
    if not skull:
        raise StageError("assemble_model", None, "the route produced no skull surface")
    skin = surfaces["skin"]
    report: dict[str, Any] = {}
    unseen = unseen_teeth(skull, fit_report)
    if unseen:
        report["warnings"] = unseen
        for w in unseen:
            log.warning("%s", w)
    missing: dict[str, str] = {}
    if "skull" not in skull:  # a skull split into parts: say which the route could not give
        for part in ("maxilla", "mandible", "teeth_upper", "teeth_lower"):
            if part in params.absent_parts:
                missing[f"part:{part}"] = why_absent
            elif part not in skull:
                missing[f"part:{part}"] = "no surface (outside the CT's field of view, or no dentition)"
    if landmarks is None:
        missing.update({"landmarks": "the route produced no landmarks", "muscles": "need landmarks"})
        return (
            HeadModel(skin, skull, str(route["name"]), str(route["accuracy_class"]), missing=missing),
            report,
        )
    missing.update({f"landmark:{k}": v for k, v in landmarks.missing.items()})
    frame = model_frame(landmarks, fit_report)
    scale = Similarity.from_dict(fit_report["global"]).scale if fit_report else 1.0
    skin, skull, model_lms, snap = snap_landmarks(
        skin, skull, landmarks, move=params.snap_landmarks, max_move_mm=params.max_snap_mm
    )
    report["landmark_snap_mm"] = snap
    region, stiffness = skin_regions(skin, landmarks, frame, scale)
    skin = Mesh(skin.vertices_mm, skin.faces, {**skin.point_arrays, "region": region}, skin.cell_arrays, skin.name)
    report["regions"] = {n: int((region == i).sum()) for i, n in enumerate(stiffness)}
    muscles: list[Muscle] = []
    if params.muscles:
        muscles, m_missing, checks = attach_muscles(
            skin, skull, landmarks, frame, scale, params.muscle_end_clearance_mm
        )
        missing.update(m_missing)
        report["muscles"] = checks
    springs = None
    if params.springs:
        springs = soft_tissue_springs(skin, skull, region, stiffness)
        report["springs"] = {
            "count": len(springs),
            "mean_rest_length_mm": round(float(springs.rest_length_mm.mean()), 2),
        }
    log.info(
        "model: %d landmarks, %d muscles, %d springs; missing: %s",
        len(model_lms),
        len(muscles),
        0 if springs is None else len(springs),
        ", ".join(missing) or "nothing",
    )
    model = HeadModel(
        skin=skin,
        skull=skull,
        route=str(route["name"]),
        accuracy_class=str(route["accuracy_class"]),
        landmarks=model_lms,
        muscles=tuple(muscles),
        springs=springs,
        regions=stiffness,
        frame={k: v for k, v in frame.items() if k != "source"},
        missing=missing,
    )
    report["frame_source"] = frame.get("source", "")
    return model, report

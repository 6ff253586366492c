"""The surgical plan: bone segments, their rigid moves, and the collision check.

Segments (head frame: x left, y posterior, z up; landmarks of ``model.json``):

* ``mandible``: the whole mandible with the lower teeth (condyles included);
* ``mandible_distal``: the distal segment of a bilateral sagittal split
  osteotomy (BSSO): the tooth-bearing body with the lower teeth. The
  proximal segments (condyles, coronoids, rami) stay: everything behind a
  coronal plane 4 mm behind the last lower tooth, or above the lower teeth's
  occlusal level + 2 mm (the coronoid processes);
* ``chin``: a genioplasty segment: the mandible below a horizontal cut
  30 % of the way from B down to Me (below the incisor apices) and in front
  of the first molars (L6, else 35 mm behind Pog);
* ``maxilla``: a Le Fort I segment: the maxilla below a horizontal cut 2 mm
  above ANS, with the upper teeth.

A move is a rotation (degrees, about the head axes x, y, z in that order)
about a pivot followed by a translation (mm, head axes). A chin move is
relative to the mandible segment it sits on (as genioplasties are planned):
its motion is that segment's motion after its own.

:func:`check_collisions` moves the parts and measures how deep any moved
piece enters another part (signed distance of its vertices to the other's
closed surface), against the same measure before the move (parts that touch
in the model, like teeth in occlusion, are not a new collision).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.data import HeadModel, Mesh
from pipeline.errors import ConfigError, ConfigProblem
from stages.mesh.distance import depth_inside_mm
from stages.physics.loads import apply_rigid, condylar_axis, frame_axes, head_coords

__all__ = [
    "SEGMENTS",
    "SurgicalPlan",
    "check_collisions",
    "moved_parts",
    "resolve_plan",
    "segment_labels",
]

SEGMENTS = ("mandible", "mandible_distal", "chin", "maxilla")
#: which segment a more specific one sits on (its move is relative to it)
_PARENT = {"chin": ("mandible_distal", "mandible")}


def _h(model: HeadModel, name: str) -> np.ndarray | None:
    lm = model.landmarks.get(name)
    return None if lm is None else head_coords(model, np.array([lm.position_mm]))[0]


def segment_labels(model: HeadModel) -> dict[str, np.ndarray]:
    """Part name -> array of piece names per vertex (``mandible_distal``, ``chin``, …, or the part).

    Pieces: the mandible is ``mandible_proximal`` / ``mandible_distal`` /
    ``chin`` (the chin lies inside the distal segment), the maxilla
    ``maxilla_upper`` / ``maxilla_lefort``; teeth are one piece each. The cuts are those of the
    module docstring; without lower teeth the BSSO cut lies halfway between gonion and B.

    Parameters
    ----------
    model : HeadModel
        The model (its skull parts, landmarks and head frame).

    Returns
    -------
    dict of str to (V,) object ndarray
        Part name -> the piece of each of its vertices.
    """
    out: dict[str, np.ndarray] = {}
    for part, mesh in model.skull.items():
        out[part] = np.full(mesh.n_vertices, part, dtype=object)
    if "mandible" in model.skull:
        h = head_coords(model, model.skull["mandible"].vertices_mm)
        if "teeth_lower" in model.skull and model.skull["teeth_lower"].n_vertices:
            t = head_coords(model, model.skull["teeth_lower"].vertices_mm)
            y_split, z_top = float(t[:, 1].max()) + 4.0, float(t[:, 2].max()) + 2.0
        else:  # no teeth: halfway between gonion and B, below the top of the body
            go = [p for p in (_h(model, "Go_L"), _h(model, "Go_R")) if p is not None]
            b = _h(model, "B")
            y_split = 0.5 * (np.mean([p[1] for p in go]) + b[1]) if go and b is not None else float(np.median(h[:, 1]))
            z_top = float(np.quantile(h[:, 2], 0.6))
        lab = np.where((h[:, 1] > y_split) | (h[:, 2] > z_top), "mandible_proximal", "mandible_distal").astype(object)
        b, me, pog = _h(model, "B"), _h(model, "Me"), _h(model, "Pog")
        if b is not None and me is not None:
            z_cut = b[2] - 0.3 * (b[2] - me[2])
            l6 = [p for p in (_h(model, "L6_L"), _h(model, "L6_R")) if p is not None]
            y_back = float(np.mean([p[1] for p in l6])) if l6 else (pog[1] if pog is not None else b[1]) + 35.0
            lab[(h[:, 2] < z_cut) & (h[:, 1] < y_back) & (lab == "mandible_distal")] = "chin"
        out["mandible"] = lab
    if "maxilla" in model.skull:
        h = head_coords(model, model.skull["maxilla"].vertices_mm)
        ans = _h(model, "ANS")
        z_cut = ans[2] + 2.0 if ans is not None else float(np.quantile(h[:, 2], 0.6))
        out["maxilla"] = np.where(h[:, 2] < z_cut, "maxilla_lefort", "maxilla_upper").astype(object)
    return out


# which pieces each segment moves
_SEGMENT_PIECES = {
    "mandible": ("mandible_proximal", "mandible_distal", "chin", "teeth_lower"),
    "mandible_distal": ("mandible_distal", "chin", "teeth_lower"),
    "chin": ("chin",),
    "maxilla": ("maxilla_lefort", "teeth_upper"),
}


@dataclass(frozen=True)
class SurgicalPlan:
    """Resolved moves: segment -> 4×4 LPS motion, and piece -> the motion it ends up with."""

    name: str
    procedure: str
    segment_motion: dict[str, np.ndarray]
    piece_motion: dict[str, np.ndarray]
    moves: list[dict[str, object]]

    def vertex_motion(self, labels: np.ndarray) -> np.ndarray:
        """The motion of each vertex of a part, from its piece labels.

        Parameters
        ----------
        labels : (V,) object ndarray
            The part's piece per vertex (:func:`segment_labels`).

        Returns
        -------
        (V, 4, 4) float64 ndarray
            Each vertex's rigid motion (LPS mm); the identity for pieces that do not move.
        """
        out = np.broadcast_to(np.eye(4), (len(labels), 4, 4)).copy()
        for piece, T in self.piece_motion.items():
            out[labels == piece] = T
        return out

    @property
    def moving_pieces(self) -> tuple[str, ...]:
        return tuple(sorted(self.piece_motion))


#: an incisor tip -> the alveolar crest point where it stands, which stands in for it without teeth
#: (an edentulous model): infradentale for the lower, prosthion for the upper
CREST_STAND_IN = {"LIT": "Id", "UIT": "Pr"}


def with_crest_stand_ins(names: tuple[str, ...]) -> tuple[str, ...]:
    """``names`` with each incisor tip followed by its crest stand-in (:data:`CREST_STAND_IN`).

    Parameters
    ----------
    names : tuple of str
        Landmark names.

    Returns
    -------
    tuple of str
        The names, stand-ins inserted.

    Examples
    --------
    >>> with_crest_stand_ins(("LIT", "Pog"))
    ('LIT', 'Id', 'Pog')
    """
    return tuple(m for n in names for m in (n, CREST_STAND_IN.get(n)) if m is not None)


def _pivot_lps(model: HeadModel, seg: str, pivot: object, labels: dict[str, np.ndarray]) -> np.ndarray:
    o, R = frame_axes(model)
    if isinstance(pivot, list | tuple):
        return o + np.asarray(pivot, float) @ R
    if pivot == "condyles":
        return condylar_axis(model)[0]
    if pivot == "incisors":
        names = with_crest_stand_ins(({"maxilla": "UIT", "chin": "Pog"}.get(seg, "LIT"),))
        lm = next((model.landmarks[n] for n in names if n in model.landmarks), None)
        if lm is None:
            raise ConfigError(
                [ConfigProblem("simulate.surgery.moves.pivot", f"the model has no landmark {' or '.join(names)}")]
            )
        return np.asarray(lm.position_mm, float)
    # centroid of the segment's bone vertices
    pts = [model.skull[p].vertices_mm[np.isin(labels[p], _SEGMENT_PIECES[seg])] for p in model.skull if p in labels]
    pts = [p for p in pts if len(p)]
    return np.vstack(pts).mean(axis=0)


def _motion(model: HeadModel, rotation_deg: tuple, translation_mm: tuple, pivot_lps: np.ndarray) -> np.ndarray:
    _, R = frame_axes(model)
    rot_head = Rotation.from_euler("xyz", rotation_deg, degrees=True).as_matrix()
    rot = R.T @ rot_head @ R  # head-frame rotation expressed in LPS
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = pivot_lps - rot @ pivot_lps + np.asarray(translation_mm, float) @ R
    return T


def resolve_plan(model: HeadModel, surgery: dict) -> SurgicalPlan:
    """The plan (``simulate.surgery`` as a dict) in LPS motions, checked against the model.

    ``setback_mm`` becomes a move of the distal segment along the head's y axis (posterior
    positive). Each move's rotation (deg, head axes x, y, z) about its pivot (``condyles``, the
    segment's ``centroid``, its ``incisors`` or a head-frame point) and translation (mm, head
    axes) become a 4×4 LPS motion; a chin's motion is composed with that of the mandible segment it
    sits on.

    Parameters
    ----------
    model : HeadModel
        The model.
    surgery : dict
        ``name``, ``procedure``, ``setback_mm`` and ``moves`` (``segment``, ``rotation_deg``,
        ``translation_mm``, ``pivot``).

    Returns
    -------
    SurgicalPlan
        Segment and piece motions (4×4 LPS) and the resolved moves (with their pivots in LPS mm).

    Raises
    ------
    ConfigError
        A segment the model lacks, a segment moved twice, the whole mandible and its distal segment
        both moved, ``setback_mm`` beside a mandible move, a procedure without the move it implies, or
        an ``incisors`` pivot without the landmark.

    Examples
    --------
    >>> plan = resolve_plan(model, {"procedure": "mandibular_setback", "setback_mm": 6.0})  # doctest: +SKIP
    >>> plan.moving_pieces  # doctest: +SKIP
    ('chin', 'mandible_distal', 'teeth_lower')
    """
    labels = segment_labels(model)
    moves = [dict(m) for m in surgery.get("moves") or []]
    procedure = str(surgery.get("procedure", "custom"))
    setback = surgery.get("setback_mm")
    problems: list[ConfigProblem] = []
    if setback is not None:
        if any(m["segment"] in ("mandible", "mandible_distal") for m in moves):
            problems.append(
                ConfigProblem("simulate.surgery.setback_mm", "give setback_mm or a mandible move in moves, not both")
            )
        moves.append(
            {"segment": "mandible_distal", "translation_mm": (0.0, float(setback), 0.0), "rotation_deg": (0, 0, 0),
             "pivot": "condyles"}
        )  # fmt: skip
    needs = {
        "mandibular_setback": ("mandible", "mandible_distal"),
        "mandibular_advancement": ("mandible", "mandible_distal"),
        "bsso": ("mandible_distal",),
        "genioplasty": ("chin",),
        "le_fort_1": ("maxilla",),
    }
    segs = [m["segment"] for m in moves]
    if procedure in needs and not set(needs[procedure]) & set(segs):
        problems.append(
            ConfigProblem(
                "simulate.surgery.moves", f"procedure {procedure} moves {' or '.join(needs[procedure])}: add that move"
            )
        )
    for s in set(segs):
        if segs.count(s) > 1:
            problems.append(ConfigProblem("simulate.surgery.moves", f"segment {s} is moved twice"))
    if "mandible" in segs and "mandible_distal" in segs:
        problems.append(ConfigProblem("simulate.surgery.moves", "move the whole mandible or its distal segment"))
    for s in segs:
        part = "maxilla" if s == "maxilla" else "mandible"
        if part not in model.skull:
            problems.append(ConfigProblem("simulate.surgery.moves", f"segment {s} needs the model's {part}"))
    if problems:
        raise ConfigError(problems)
    seg_T: dict[str, np.ndarray] = {}
    resolved = []
    for m in moves:
        s = m["segment"]
        pivot = m.get("pivot", "condyles")
        p = _pivot_lps(model, s, pivot, labels)
        rot = tuple(float(v) for v in m.get("rotation_deg", (0, 0, 0)))
        tr = tuple(float(v) for v in m.get("translation_mm", (0, 0, 0)))
        seg_T[s] = _motion(model, rot, tr, p)
        resolved.append({"segment": s, "rotation_deg": list(rot), "translation_mm": list(tr), "pivot": pivot,
                         "pivot_lps_mm": [round(float(v), 3) for v in p]})  # fmt: skip
    # pieces: the most specific segment's motion, composed with its parent's
    piece_T: dict[str, np.ndarray] = {}
    for s in ("mandible", "mandible_distal", "maxilla", "chin"):
        if s not in seg_T:
            continue
        T = seg_T[s]
        for parent in _PARENT.get(s, ()):
            if parent in seg_T:
                T = seg_T[parent] @ T
                break
        for piece in _SEGMENT_PIECES[s]:
            piece_T[piece] = T
    name = str(surgery.get("name", "plan"))
    return SurgicalPlan(name, procedure, seg_T, piece_T, resolved)


def moved_parts(model: HeadModel, plan: SurgicalPlan, labels: dict[str, np.ndarray]) -> dict[str, Mesh]:
    """Every skull part after the move (vertex by vertex: a split part stretches across its cut).

    Parameters
    ----------
    model : HeadModel
        The model.
    plan : SurgicalPlan
        The resolved plan.
    labels : dict of str to ndarray
        Piece labels per part (:func:`segment_labels`).

    Returns
    -------
    dict of str to Mesh
        Part name -> the moved mesh (LPS mm), same faces.
    """
    out = {}
    for part, mesh in model.skull.items():
        out[part] = Mesh(apply_rigid(plan.vertex_motion(labels[part]), mesh.vertices_mm), mesh.faces, name=part)
    return out


def depth_inside_moved_mm(
    points_mm: np.ndarray, model: HeadModel, plan: SurgicalPlan, labels: dict[str, np.ndarray], part: str
) -> np.ndarray:
    """How deep each point lies inside ``part`` after the move; 0 outside.

    Piece by piece: a point is inside a piece when, moved back by the piece's motion, it lies inside the
    part's own (closed) mesh nearest a vertex of that piece. The moved mesh of a split part
    (:func:`moved_parts`) stretches across its cut and, once the distal segment slides past the ramus,
    overlaps itself, so a ray-casting inside test on it is wrong at random: on the prognathic phantom it
    finds the maxilla or the cranium "11-31 mm inside" the mandible at setbacks of 6.8, 6.9 and 7.5 mm
    and refuses the plan, while 6.75, 7 and 9 mm pass.

    Parameters
    ----------
    points_mm : (N, 3) float ndarray
        Points (LPS mm).
    model : HeadModel
        The model.
    plan : SurgicalPlan
        The resolved plan.
    labels : dict of str to ndarray
        Piece labels per part.
    part : str
        The skull part tested.

    Returns
    -------
    (N,) float64 ndarray
        Depth inside the moved part (mm), 0 outside.
    """
    from scipy.spatial import cKDTree

    mesh, lab = model.skull[part], labels[part]
    out = np.zeros(len(points_mm))
    if not len(points_mm) or not mesh.n_faces:
        return out
    pieces = np.unique(lab)
    tree = cKDTree(mesh.vertices_mm) if len(pieces) > 1 else None
    for piece in pieces:
        T = plan.piece_motion.get(piece, np.eye(4))
        q = apply_rigid(np.linalg.inv(T), points_mm)
        d = depth_inside_mm(q, mesh)
        inside = np.flatnonzero(d > 0)
        if tree is not None and len(inside):
            _, j = tree.query(q[inside])
            inside = inside[lab[j] == piece]
        out[inside] = np.maximum(out[inside], d[inside])
    return out


def piece_meshes(model: HeadModel, plan: SurgicalPlan, labels: dict[str, np.ndarray]) -> dict[str, Mesh]:
    """The moved pieces as separate meshes, named by piece.

    A face belongs to the piece of at least two of its vertices. Parts none of whose pieces move are
    left out (they are the model's own meshes).

    Parameters
    ----------
    model : HeadModel
        The model.
    plan : SurgicalPlan
        The resolved plan.
    labels : dict of str to ndarray
        Piece labels per part.

    Returns
    -------
    dict of str to Mesh
        Piece name (``mandible_distal``, ``chin``, ``teeth_lower``, ``mandible_proximal``, ...) -> its
        mesh after the move (LPS mm); pieces that stay are included at rest.
    """
    from stages.mesh.topology import compact

    out = {}
    for part, mesh in model.skull.items():
        lab = labels[part]
        if not mesh.n_vertices:
            continue
        pieces = sorted(set(lab))
        if not set(pieces) & set(plan.piece_motion):
            continue  # a part that does not move is the model's own mesh
        fl = lab[mesh.faces]
        for piece in pieces:
            keep = (fl == piece).sum(axis=1) >= 2
            if not keep.any():
                continue
            sub = compact(mesh, np.flatnonzero(keep))
            T = plan.piece_motion.get(piece, np.eye(4))
            out[piece] = Mesh(apply_rigid(T, sub.vertices_mm), sub.faces, name=piece)
    return out


def check_collisions(
    model: HeadModel,
    plan: SurgicalPlan,
    labels: dict[str, np.ndarray],
    *,
    teeth_contact_mm: float,
    bone_contact_mm: float,
) -> list[dict[str, object]]:
    """Pairs of parts where a moved piece enters another part deeper than before the move.

    Every ordered pair of different parts of which one moves is checked: the deepest vertex of the
    first inside the second, before and after the move; a pair is a collision when the depth grows by
    more than the allowed contact (teeth against teeth, or bone). Pieces of one part (the two sides of
    an osteotomy) are not checked against each other: they slide along the cut.

    Parameters
    ----------
    model : HeadModel
        The model.
    plan : SurgicalPlan
        The resolved plan.
    labels : dict of str to ndarray
        Piece labels per part.
    teeth_contact_mm : float
        Allowed new depth between teeth (mm).
    bone_contact_mm : float
        Allowed new depth otherwise (mm).

    Returns
    -------
    list of dict
        One record per pair (``part``, ``into``, ``depth_before_mm``, ``depth_after_mm``,
        ``allowed_mm``, ``collision``), the colliding ones first, then by depth after the move.

    Examples
    --------
    >>> labels = segment_labels(model)  # doctest: +SKIP
    >>> rec = check_collisions(model, plan, labels, teeth_contact_mm=1.0, bone_contact_mm=0.5)  # doctest: +SKIP
    >>> [r for r in rec if r["collision"]]  # doctest: +SKIP
    []
    """
    post = moved_parts(model, plan, labels)
    pre = dict(model.skull)
    moving = {p for p in model.skull if np.isin(labels[p], plan.moving_pieces).any()}
    records = []
    for a in model.skull:
        for b in model.skull:
            if a == b or not (a in moving or b in moving):
                continue
            if not pre[a].n_vertices or not pre[b].n_vertices:
                continue
            depth = []
            for meshes in (pre, post):
                va, mb = meshes[a].vertices_mm, meshes[b]
                lo, hi = mb.vertices_mm.min(0) - 1, mb.vertices_mm.max(0) + 1
                near = np.all((va >= lo) & (va <= hi), axis=1)
                if not near.any():
                    depth.append(0.0)
                    continue
                inside = (
                    depth_inside_mm(va[near], mb)
                    if meshes is pre
                    else depth_inside_moved_mm(va[near], model, plan, labels, b)
                )
                depth.append(float(inside.max()))
            teeth = a.startswith("teeth") and b.startswith("teeth")
            allowed = teeth_contact_mm if teeth else bone_contact_mm
            new = depth[1] - depth[0]
            records.append(
                {"part": a, "into": b, "depth_before_mm": round(depth[0], 2), "depth_after_mm": round(depth[1], 2),
                 "allowed_mm": allowed, "collision": bool(new > allowed)}
            )  # fmt: skip
    records.sort(key=lambda r: (not r["collision"], -float(r["depth_after_mm"])))  # type: ignore[arg-type]
    return records

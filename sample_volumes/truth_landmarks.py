"""Ground-truth landmarks of a phantom: the shared rules run on the exact SDF surfaces.

Seeds are the rules' nominal positions mapped through the phantom's known
deformation (size factors, mandibular warp), so every variant gets its
landmarks by the same definitions; results are exact surface points (Newton
projection onto the SDF), in the head frame and in scanner LPS.
"""

from __future__ import annotations

import numpy as np

from pipeline.data import Landmark, Landmarks
from sample_volumes.anatomy import Anatomy, _mandible_warp
from sample_volumes.raster import PRIORITY
from sample_volumes.sdf import SDF, Subtraction, Union
from sample_volumes.sdf_query import SdfQuery
from stages.model.landmarks import LANDMARKS, Rule, head_frame, locate_all

__all__ = ["MANDIBULAR", "frame_of", "phantom_landmarks", "transform_landmarks", "visible_parts"]

# landmarks that ride on the mandible (their seeds follow the mandibular warp)
MANDIBULAR = {
    "LIT", "L6_L", "L6_R", "Id", "B", "Pog", "Me", "Gn", "Go_L", "Go_R", "Co_L", "Co_R",
    "Ar_L", "Ar_R", "Cor_L", "Cor_R", "Li", "B'", "Pog'", "Me'", "Gn'",
}  # fmt: skip


def _seed_fn(anatomy: Anatomy):
    shape = anatomy.shape
    warp = _mandible_warp(shape)
    f = shape.scale * np.array([shape.width, shape.depth, shape.height])

    def seed(rule: Rule) -> np.ndarray:
        q = np.asarray(rule.seed, float).reshape(1, 3)
        if rule.name in MANDIBULAR:
            p = q.copy()
            for _ in range(5):  # solve p - warp(p) = q
                p = q + warp(p)
            q = p
        return (q * f)[0]

    return seed


def visible_parts(anatomy: Anatomy) -> dict[str, SDF]:
    """Each part as imaging sees it: its solid minus the parts that win where they overlap.

    The solids overlap (the alveolar bone around the tooth roots, the maxilla
    against the cranium); the label map gives each voxel to the part of
    highest priority (``sample_volumes.raster.PRIORITY``), so a landmark on the
    mandible must lie on the mandible's *visible* surface, not inside a tooth.
    """
    out: dict[str, SDF] = {}
    order = [p for p in PRIORITY if p in anatomy.parts and p not in ("air_cavity", "skin")]
    for i, name in enumerate(order):
        above = order[:i]
        out[name] = (
            anatomy.parts[name]
            if not above
            else Subtraction(anatomy.parts[name], Union([anatomy.parts[a] for a in above]))
        )
    out["skin"] = anatomy.parts["skin"]
    return out


def phantom_landmarks(anatomy: Anatomy) -> tuple[Landmarks, dict[str, str]]:
    """Exact landmarks of a phantom in its head frame.

    Returns
    -------
    landmarks : head frame, mm; ``source`` is the part name.
    missing : name -> reason, for rules that found nothing.

    Computed once per anatomy (they take ~5 s; the tests and the phantom
    writer ask for them several times).
    """
    lms, missing = anatomy.derive("truth_landmarks", lambda: _locate_landmarks(anatomy))
    return lms, dict(missing)


def _locate_landmarks(anatomy: Anatomy) -> tuple[Landmarks, dict[str, str]]:
    queries = {k: SdfQuery(v) for k, v in visible_parts(anatomy).items()}
    shape = anatomy.shape
    f = shape.scale * np.array([shape.width, shape.depth, shape.height])
    res = locate_all(queries, _seed_fn(anatomy), box_scale=f)
    by_name = {r.name: r for r in LANDMARKS}
    pts, missing = [], {}
    for name, r in res.items():
        if not r.ok:
            missing[name] = r.why
            continue
        p = r.position_mm
        pts.append(Landmark(name, (float(p[0]), float(p[1]), float(p[2])), by_name[name].part, 1.0))
    return Landmarks(tuple(pts)), missing


def transform_landmarks(lms: Landmarks, R: np.ndarray, t: np.ndarray) -> Landmarks:
    """Landmarks moved rigidly: p -> R p + t."""
    out = []
    for p in lms.points:
        q = np.asarray(R) @ np.array(p.position_mm) + np.asarray(t)
        out.append(Landmark(p.name, (float(q[0]), float(q[1]), float(q[2])), p.source, p.confidence))
    return Landmarks(tuple(out))


def frame_of(lms: Landmarks) -> dict:
    """The Frankfort head frame of a landmark set (needs Po_L, Po_R, Or_L, Or_R)."""
    return head_frame(*(np.array(lms[n].position_mm) for n in ("Po_L", "Po_R", "Or_L", "Or_R")))

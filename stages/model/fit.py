"""Model-building stages shared by the routes: template fitting and automatic landmarks.

``fit_template`` registers the generic model (``stages/model/generic``) to
the route's surfaces; ``locate_landmarks`` transfers the generic model's
landmarks through the fit and refines them with the geometric rules of
``stages/model/landmarks.py`` (profile extremes and curvature sign changes,
cephalometric definitions), each with a confidence; user landmarks override
per landmark; landmarks outside the field of view are listed as missing,
never invented.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from pydantic import Field

from pipeline.data import LabelMap, Landmark, Landmarks, Mesh
from pipeline.errors import StageError
from pipeline.stage import Params, stage
from stages.mesh.query import MeshQuery
from stages.model.generic import load_generic
from stages.model.landmarks import LANDMARKS, RULES, Rule, head_frame, locate_all
from stages.model.register import DEFAULT_REGISTRATION, RegistrationSettings, Similarity, warp_points
from stages.model.register import fit_template as _fit

__all__ = ["FitParams", "LandmarkParams", "fit_template", "locate_landmarks"]

log = logging.getLogger("headmodel.stages.model.fit")


class FitParams(Params):
    """Which surfaces the template is fitted to, and how."""

    parts: list[str] = Field(
        default_factory=lambda: ["skin", "cranium", "maxilla", "mandible", "teeth_upper", "teeth_lower"],
        description="Template surfaces to fit (those the route has).",
    )
    registration: RegistrationSettings = Field(
        default_factory=RegistrationSettings,
        description="The fit's samplings, trims, multi-start search and membrane stiffnesses "
        "(stages.fit_template.registration.<name>; `headmodel stages` lists them).",
    )


@stage(
    name="fit_template",
    version="2",
    params=FitParams,
    consumes={"surfaces": "surfaces_smooth", "labels": "labels?"},
    produces=("template_fit", "report.fit"),
)
def fit_template(
    surfaces: dict[str, Mesh], params: FitParams, labels: LabelMap | None = None
) -> tuple[dict[str, Mesh], dict[str, Any]]:
    """Fit the generic model's surfaces to the patient's (similarity, per part, then non-rigid).

    The template surfaces listed in ``parts`` that the route has are fitted
    (:func:`stages.model.register.fit_template`); with a label map, the CT's field of view and its
    largest voxel size shape the fit.

    Parameters
    ----------
    surfaces : dict of str to Mesh
        The patient's smoothed surfaces (``surfaces_smooth``), LPS mm.
    params : FitParams
        ``parts`` and the ``registration`` settings.
    labels : LabelMap, optional
        The CT route's label map (``labels``), for the field of view and voxel size.

    Returns
    -------
    template_fit : dict of str to Mesh
        The template's surfaces moved onto the patient (LPS mm; the
        generic's faces, so its landmark faces and vertex numbers carry over).
    report : dict
        The global similarity (generic -> patient), per-part similarity,
        residual distances (mm), flipped faces, the stiffness schedule and voxel size used.

    Raises
    ------
    StageError
        The route produced no skin surface.

    Examples
    --------
    >>> from stages.model.fit import fit_template
    >>> fitted, report = fit_template(smooth, labels=labels)  # doctest: +SKIP
    >>> round(report["global"]["scale"], 3)  # doctest: +SKIP
    1.012
    """
    g = load_generic()
    template = {k: m for k, m in g.surfaces.items() if k in params.parts and k in surfaces}
    if "skin" not in template:
        raise StageError("fit_template", None, "the route produced no skin surface to fit the template to")
    voxel = max(labels.image.GetSpacing()) if labels is not None else params.registration.reference_voxel_mm
    res = _fit(
        template, {k: surfaces[k] for k in template}, _fov_box(labels), voxel_mm=float(voxel),
        settings=params.registration,
    )  # fmt: skip
    rep = res.report
    log.info(
        "template fit: scale %.3f, rotation %s deg; residual mean %s mm",
        res.global_similarity.scale,
        rep["global"]["rotation_deg_xyz"],
        {k: v["residual_mean_mm"] for k, v in rep["parts"].items()},
    )
    return res.surfaces, rep


class LandmarkParams(Params):
    """How automatic landmarks are refined and checked."""

    refine: bool = Field(True, description="Refine transferred landmarks with the geometric rules.")
    gate_mm: float = Field(
        7.0,
        gt=0,
        description="A rule's result farther than this from the transferred landmark is a different feature (the "
        "rule's box met something else): the transfer is kept (mm).",
    )
    fov_margin_mm: float = Field(
        3.0,
        ge=0,
        description="Landmarks closer than this to the edge of the CT's field of view sit on the cap that closes the "
        "cut surface, not on anatomy: missing (mm).",
    )
    transfer_confidence: float = Field(
        0.6, gt=0, le=1, description="Confidence of a transferred-only landmark, divided by 1 + its part's fit "
        "residual (mm).",
    )  # fmt: skip
    max_rule_voxel_mm: float = Field(
        3.0, gt=0, description="The rules run on scans whose largest voxel is at most this (mm): on 5 mm slices a rule "
        "finds the staircase of the slices, not the feature (5-9 mm off on the thick-slices phantom), and the "
        "transfer from the stiffer fit is better.",
    )  # fmt: skip
    max_projection_mm: float = Field(
        1.5, ge=0, description="A transferred landmark is moved onto the patient's surface when that moves it less "
        "than this (mm): the fitted template lies within ~0.5 mm of the surface, and a longer move is the nearest "
        "point jumping across a concavity (into an eye corner).",
    )  # fmt: skip
    max_template_gap_mm: float = Field(
        8.0, gt=0, description="A transferred landmark farther than this from the patient's surface means the "
        "patient lacks that region (a scan without the chin): missing (mm). Above the ~5 mm by which an eye corner "
        "the CT does not resolve can lie off the CT's skin.",
    )  # fmt: skip
    transfer_only: tuple[str, ...] = Field(
        ("Ch_L", "Ch_R", "En_L", "En_R", "Ex_L", "Ex_R", "V'", "Op", "G'", "Go'_L", "Go'_R", "PNS"),
        description="Landmarks whose rule is ill-conditioned on CT surfaces, kept where the fit transfers them "
        "(projected onto the surface): corners of slits a ~1.5 mm CT barely resolves (eye and mouth corners: the "
        "rule jumps by 2-6 mm), extremes of flat regions (vertex, opisthocranion, soft glabella), the skin point "
        "nearest gonion (the cheek is flat there), and the posterior nasal spine (where the route's geometric "
        "maxilla/cranium cut runs, not bone).",
    )


def _normalised(surfaces: dict[str, Mesh], S_inv: Similarity) -> dict[str, Mesh]:
    return {k: Mesh(S_inv.apply(m.vertices_mm), m.faces, name=k) for k, m in surfaces.items()}


def _fov_box(labels: LabelMap | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The CT's field of view as an LPS box (voxel centres' extent), for an axis-aligned grid."""
    if labels is None:
        return None
    img = labels.image
    size = np.array(img.GetSize())
    corners = [img.TransformContinuousIndexToPhysicalPoint([float(c) for c in (size - 1) * np.array(b)])
               for b in np.ndindex(2, 2, 2)]  # fmt: skip
    c = np.array(corners)
    return c.min(axis=0), c.max(axis=0)


@stage(
    name="locate_landmarks",
    version="1",
    params=LandmarkParams,
    consumes={
        "surfaces": "surfaces_smooth",
        "fit": "template_fit",
        "fit_report": "report.fit",
        "labels": "labels?",
        "user": "input.landmarks?",
    },
    produces=("landmarks",),
)
def locate_landmarks(
    surfaces: dict[str, Mesh],
    fit: dict[str, Mesh],
    fit_report: dict[str, Any],
    params: LandmarkParams,
    labels: LabelMap | None = None,
    user: Any = None,
) -> Landmarks:
    """The 55 landmarks of the vocabulary on the patient's surfaces (LPS mm), with confidences.

    Each landmark is first *transferred*: its place on the generic model, moved
    by the fit. Where its rule is well conditioned (``transfer_only``
    lists those that are not: corners the CT does not resolve, extremes of flat
    regions) the rule then runs on the patient's surfaces, in the generic frame
    (the fit's similarity undone, so the rules' axis-aligned sections apply),
    from the rule's seed carried by the fit; its result is kept when it lies
    within ``gate_mm`` of the transferred point (farther, the rule met another
    feature). Rules run only on scans that resolve them (voxels up to
    ``max_rule_voxel_mm``); on coarser scans the transfer from a
    stiffer fit is kept. Confidence: 1 when the rule agrees with the transfer to
    1 mm, falling off with the difference; 0.6 / (1 + fit residual) for a
    transferred-only landmark. User landmarks replace automatic ones by name (confidence 1).
    Landmarks near the CT's field-of-view edge, or where the fitted template found no patient
    surface, are missing, with the reason.

    Parameters
    ----------
    surfaces : dict of str to Mesh
        The patient's smoothed surfaces (``surfaces_smooth``), LPS mm.
    fit : dict of str to Mesh
        The fitted template (``template_fit``).
    fit_report : dict
        The fit's report (``report.fit``): global similarity, per-part residuals, voxel size.
    params : LandmarkParams
        Gate, margins (mm), confidences and the transfer-only list.
    labels : LabelMap, optional
        The CT's label map (``labels``), for the field of view.
    user : InputPath, optional
        The user's landmark file (``input.landmarks``).

    Returns
    -------
    Landmarks
        The landmarks found (LPS mm; ``source`` says ``rule``, ``transferred`` or ``user``), and
        ``missing``: name -> reason.

    Raises
    ------
    InputError
        The user's landmark file cannot be read.

    Examples
    --------
    >>> from stages.model.fit import fit_template, locate_landmarks
    >>> fitted, report = fit_template(smooth, labels=labels)  # doctest: +SKIP
    >>> lms = locate_landmarks(smooth, fitted, report, labels=labels, gate_mm=5.0)  # doctest: +SKIP
    >>> lms["N"].source, lms.missing  # doctest: +SKIP
    ('rule', {})
    """
    g = load_generic()
    S = Similarity.from_dict(fit_report["global"])
    S_inv = S.inverse()
    fit_n = _normalised(fit, S_inv)
    pat_n = _normalised(surfaces, S_inv)
    transferred = g.landmark_positions(fit_n)
    residual = {k: v["residual_mean_mm"] for k, v in fit_report.get("parts", {}).items()}

    refined: dict[str, Any] = {}
    queries = {k: MeshQuery(m) for k, m in pat_n.items() if k in fit_n}
    voxel = float(fit_report.get("voxel_mm", DEFAULT_REGISTRATION.reference_voxel_mm))
    use_rules = params.refine and voxel <= params.max_rule_voxel_mm
    if params.refine and not use_rules:
        log.warning(
            "voxels of %.1f mm: landmarks are transferred from the template fit, not refined by the rules "
            "(they need voxels of at most %.1f mm)",
            voxel,
            params.max_rule_voxel_mm,
        )
    if use_rules:

        def seed(rule: Rule) -> np.ndarray:
            part = rule.part
            return warp_points(np.asarray(rule.seed, float), g.surfaces[part].vertices_mm, fit_n[part].vertices_mm)[0]

        names = [r.name for r in LANDMARKS if r.part in queries and r.name not in params.transfer_only]
        refined = locate_all(queries, seed, names)

    box = _fov_box(labels)
    points: list[Landmark] = []
    missing: dict[str, str] = {}
    user_lms = _user_landmarks(user)
    for rule in LANDMARKS:
        name = rule.name
        if name in user_lms:
            points.append(user_lms[name])
            continue
        if rule.part not in fit_n or name not in transferred:
            missing[name] = f"the route has no {rule.part} surface"
            continue
        t = transferred[name]
        p, conf, how = t, 0.0, "transferred"
        r = refined.get(name)
        delta = None if r is None or not r.ok else r.position_mm - t
        if delta is not None and np.linalg.norm(delta) <= params.gate_mm:
            p = r.position_mm
            dev = float(np.linalg.norm(delta))
            conf = float(np.clip(1.0 - max(0.0, dev - 1.0) / params.gate_mm, 0.3, 1.0))
            how = "rule"
        else:
            if rule.on_surface:
                # onto the patient's surface, unless that jumps (a concavity the fit did not follow)
                q_s = queries[rule.part].project(t)
                if np.linalg.norm(q_s - t) <= params.max_projection_mm:
                    p = q_s
            conf = params.transfer_confidence / (1.0 + residual.get(rule.part, 0.0))
            if delta is not None:
                how = f"transferred (the rule moves it {np.linalg.norm(delta):.1f} mm: not trusted)"
        q = S.apply(p)
        if box is not None:
            lo, hi = box
            if np.any(q < lo + params.fov_margin_mm) or np.any(q > hi - params.fov_margin_mm):
                missing[name] = "outside the CT's field of view"
                continue
        # the fitted template must have found the patient's surface here (not a part the scan lacks)
        gap = float(np.linalg.norm(queries[rule.part].project(t) - t)) if rule.on_surface else 0.0
        if gap > params.max_template_gap_mm:
            missing[name] = f"no {rule.part} surface near the fitted template ({gap:.1f} mm away)"
            continue
        points.append(Landmark(name, (float(q[0]), float(q[1]), float(q[2])), how, round(conf, 3)))
    if missing:
        log.warning("landmarks missing: %s", ", ".join(f"{k} ({v})" for k, v in missing.items()))
    return Landmarks(tuple(points), missing)


def _user_landmarks(user: Any) -> dict[str, Landmark]:
    """User landmarks (Slicer .mrk.json or .fcsv, or CSV), by name, for the vocabulary's names."""
    if user is None:
        return {}
    from stages.io.landmark_files import read_landmarks

    lms = read_landmarks(user.path)
    unknown = [p.name for p in lms.points if p.name not in RULES]
    if unknown:
        log.warning("user landmarks not in the vocabulary, ignored: %s", ", ".join(unknown))
    return {p.name: Landmark(p.name, p.position_mm, "user", 1.0) for p in lms.points if p.name in RULES}


def model_frame(landmarks: Landmarks, fit_report: dict[str, Any] | None = None) -> dict[str, Any]:
    """The head frame: from the porions and orbitales when present, else the fit's similarity.

    Parameters
    ----------
    landmarks : Landmarks
        The model's landmarks (LPS mm).
    fit_report : dict, optional
        A template fit's report, whose global similarity gives the frame when landmarks are missing.

    Returns
    -------
    dict
        ``origin_mm``, unit axes ``x``, ``y``, ``z`` (LPS) and ``source``.

    Raises
    ------
    StageError
        Porions or orbitales missing and no template fit.
    """
    need = ("Po_L", "Po_R", "Or_L", "Or_R")
    if all(n in landmarks for n in need):
        f = head_frame(*(np.array(landmarks[n].position_mm) for n in need))
        return {**f, "source": "landmarks Po_L, Po_R, Or_L, Or_R (Frankfort horizontal)"}
    if fit_report is not None:
        S = Similarity.from_dict(fit_report["global"])
        R = S.rotation
        return {
            "origin_mm": S.apply(np.zeros(3)).tolist(),
            "x": R[:, 0].tolist(),
            "y": R[:, 1].tolist(),
            "z": R[:, 2].tolist(),
            "source": "template fit (porions or orbitales missing)",
        }
    raise StageError("assemble_model", None, "no head frame: porions/orbitales missing and no template fit")

"""Fit the generic model to 3D cephalometric landmarks (the paper's X-ray route: fitting the skull and face).

Skull, two methods (``skull_method``):

* ``tps`` (default) — a thin-plate spline per bone group, from the generic
  model's landmarks to the measured ones: the upper skull (cranium, maxilla,
  upper teeth) and the mandible with the lower teeth as its own part, so
  that the mandible's position (prognathism, asymmetry) is fitted on its own
  and surgery can move it. A light smoothing absorbs landmark noise.
* ``piecewise`` — the paper's piecewise-linear fitting: width first, the
  ratio of measured to model width at two levels (bizygomatic, bigonial)
  interpolated linearly in height between them (eq. 6); then height and
  depth by the linear interpolation of the displacements of two measured
  points (eq. 7) in three regions: maxilla and above (N, Pr), anterior
  mandible (Id, Me), posterior mandible (Co, Go), the two mandible regions
  blended along the body.

Skin (both methods): each skin node first follows its nearest bone group
(a distance-weighted blend of the two groups' fields, so soft tissue keeps
its template thickness), then the measured soft-tissue points correct it
— soft landmarks (3D), the lateral soft-tissue profile (y, z), the PA face
outline (x) and the frontal photo's eye, nose and mouth points (x, z) —
by Gaussian radial basis interpolation of their residuals (σ = ``skin_rbf_sigma_mm``),
each coordinate from the points that measure it.

Frames: everything in the head frame (LPS axes, mm), as the generic model.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import Field
from scipy.interpolate import RBFInterpolator
from scipy.spatial import cKDTree

from pipeline.data import Cephalogram, Landmark, Landmarks, Mesh, Photo
from pipeline.errors import StageError
from pipeline.stage import Params, stage
from stages.model.register import umeyama
from stages.model.tables import INCISOR_TIPS
from stages.photo.features import photo_landmarks

__all__ = ["LOWER", "UPPER", "SkinTargets", "bone_group", "correct_skin", "fit_ceph_model", "fit_skull", "follow_bone"]

log = logging.getLogger("headmodel.stages.ceph")

UPPER = ("cranium", "maxilla", "teeth_upper")
LOWER = ("mandible", "teeth_lower")
DisplacementField = Callable[[np.ndarray], np.ndarray]  # (N, 3) points -> (N, 3) displacements, mm


def bone_group(part: str) -> str:
    """The bone group a skull part moves with.

    Parameters
    ----------
    part : str
        A skull part name.

    Returns
    -------
    {'upper', 'lower'}
        ``lower`` for the mandible and the lower teeth, ``upper`` for the rest.

    Examples
    --------
    >>> bone_group("teeth_lower"), bone_group("maxilla")
    ('lower', 'upper')
    """
    return "lower" if part in LOWER else "upper"


def _mirror(name: str) -> str | None:
    for a, b in (("_L", "_R"), ("_R", "_L")):
        if name.endswith(a):
            return name[: -len(a)] + b
    return None


def symmetric_completion(measured: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], list[str]]:
    """Add the missing partner of a measured bilateral landmark by mirroring (x -> -x).

    Parameters
    ----------
    measured : dict of str to (3,) ndarray
        Landmarks in the head frame (mm); bilateral names end in ``_L``/``_R``.

    Returns
    -------
    landmarks : dict of str to (3,) ndarray
        ``measured`` with the mirrored partners added.
    added : list of str
        The names added, sorted.

    Examples
    --------
    >>> pts, added = symmetric_completion({"Go_L": np.array([48.0, 70.0, -60.0])})
    >>> added, pts["Go_R"]
    (['Go_R'], array([-48.,  70., -60.]))
    """
    out = dict(measured)
    added = []
    for n, p in measured.items():
        m = _mirror(n)
        if m is not None and m not in measured:
            out[m] = np.asarray(p) * np.array([-1.0, 1.0, 1.0])
            added.append(m)
    return out, sorted(added)


def _tps_field(src: np.ndarray, dst: np.ndarray, smoothing: float) -> Field:
    if len(src) < 5:  # too few for a spline: the best similarity
        S = umeyama(src, dst)
        return lambda p: S.apply(p) - p
    f = RBFInterpolator(src, dst - src, kernel="thin_plate_spline", degree=1, smoothing=smoothing)
    return lambda p: f(np.asarray(p, float).reshape(-1, 3))


@dataclass
class SkullFit:
    """The fitted skull parts and the two bone groups' displacement fields."""

    surfaces: dict[str, Mesh]
    fields: dict[str, DisplacementField]
    report: dict[str, Any] = field(default_factory=dict)


def fit_skull(
    template: dict[str, Mesh],
    template_landmarks: dict[str, tuple[str, np.ndarray]],
    measured: dict[str, np.ndarray],
    method: Literal["tps", "piecewise"] = "tps",
    smoothing: float = 1.0,
) -> SkullFit:
    """Move the template's skull parts onto the measured landmarks.

    Each skull part moves with its bone group's displacement field: a thin-plate spline per group
    (a similarity with fewer than 5 landmarks) or the paper's piecewise-linear fields.

    Parameters
    ----------
    template : dict of str to Mesh
        Part name -> template mesh (generic frame = head frame, mm); ``skin`` is skipped.
    template_landmarks : dict of str to (str, (3,) ndarray)
        Name -> (part, position mm) on the template.
    measured : dict of str to (3,) ndarray
        Name -> measured position, head frame (mm); skin ones ignored here.
    method : {'tps', 'piecewise'}, optional
        The fitting method (module docstring).
    smoothing : float, optional
        TPS smoothing (RBFInterpolator's; 0 interpolates exactly).

    Returns
    -------
    SkullFit
        The fitted parts (head frame, mm), the ``upper`` and ``lower`` displacement fields ((N, 3) ->
        (N, 3) mm) and a report (method, landmarks per group, ``landmark_rms_mm`` per group).

    Raises
    ------
    ValueError
        Fewer than 3 measured landmarks in a group (``tps``), the piecewise fit's reference points not
        measured, or an unknown method.
    """
    groups: dict[str, list[str]] = {"upper": [], "lower": []}
    for n, (part, _p) in template_landmarks.items():
        if part != "skin" and n in measured:
            groups[bone_group(part)].append(n)
    fields: dict[str, DisplacementField] = {}
    rep: dict[str, Any] = {"method": method, "landmarks": {g: sorted(v) for g, v in groups.items()}}
    if method == "tps":
        for g, names in groups.items():
            if len(names) < 3:
                raise ValueError(f"too few measured {g} skull landmarks ({names}) to fit the template")
            src = np.array([template_landmarks[n][1] for n in names])
            dst = np.array([measured[n] for n in names])
            fields[g] = _tps_field(src, dst, smoothing)
    elif method == "piecewise":
        fields = _piecewise_fields(template_landmarks, measured)
    else:
        raise ValueError(f"unknown skull fitting method {method!r} (tps or piecewise)")
    out = {}
    for part, m in template.items():
        if part == "skin":
            continue
        v = m.vertices_mm + fields[bone_group(part)](m.vertices_mm)
        out[part] = Mesh(v, m.faces, name=part)
    # how well the fitted template reproduces the measured landmarks (0 for an interpolating spline)
    res = {}
    for g, names in groups.items():
        if names:
            src = np.array([template_landmarks[n][1] for n in names])
            d = src + fields[g](src) - np.array([measured[n] for n in names])
            res[g] = round(float(np.sqrt((d**2).sum(1).mean())), 3)
    rep["landmark_rms_mm"] = res
    return SkullFit(out, fields, rep)


# ------------------------------------------------------------------ the paper's piecewise fit


def _lerp_field(z_or_t: Callable[[np.ndarray], np.ndarray], d1: np.ndarray, d2: np.ndarray) -> Field:
    """Eq. 7: Δr_i = (i p2 + (s_n - i) p1) / s_n, i/s_n = t(point) clamped to [0, 1]."""

    def f(p: np.ndarray) -> np.ndarray:
        t = np.clip(z_or_t(np.asarray(p, float).reshape(-1, 3)), 0.0, 1.0)[:, None]
        return (1.0 - t) * d1 + t * d2

    return f


def _param_between(a: np.ndarray, b: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Position of points between a and b along the line a -> b (0 at a, 1 at b)."""
    d = b - a
    return lambda p: (p - a) @ d / (d @ d)


def _piecewise_fields(
    tl: dict[str, tuple[str, np.ndarray]], meas: dict[str, np.ndarray]
) -> dict[str, DisplacementField]:
    def pair(*names: str) -> tuple[np.ndarray, np.ndarray] | None:
        for n in names:
            if n in tl and n in meas:
                return tl[n][1], meas[n]
        return None

    def width(left: str, right: str) -> tuple[float, float] | None:
        if all(n in tl and n in meas for n in (left, right)):
            w_t = abs(tl[left][1][0] - tl[right][1][0])
            w_m = abs(meas[left][0] - meas[right][0])
            z = 0.5 * (tl[left][1][2] + tl[right][1][2])
            return w_m / w_t, z
        return None

    # eq. 6: width ratio at two levels, linear in height between them (constant beyond)
    w1 = width("Zy_L", "Zy_R") or width("Po_L", "Po_R") or (1.0, 0.0)
    w2 = width("Go_L", "Go_R") or (w1[0], w1[1] - 60.0)
    (r1, z1), (r2, z2) = w1, w2

    def widen(p: np.ndarray) -> np.ndarray:
        t = np.clip((p[:, 2] - z1) / (z2 - z1), 0.0, 1.0) if z2 != z1 else np.zeros(len(p))
        ratio = (1.0 - t) * r1 + t * r2
        return np.column_stack([p[:, 0] * (ratio - 1.0), np.zeros(len(p)), np.zeros(len(p))])

    def region(top: tuple[str, ...], bottom: tuple[str, ...]) -> Field:
        a, b = pair(*top), pair(*bottom)
        if a is None or b is None:
            raise ValueError(f"the piecewise fit needs one of {top} and one of {bottom} measured")
        # displacements after the width step, so that eq. 7 fits height and depth only
        da = a[1] - (a[0] + widen(a[0][None])[0])
        db = b[1] - (b[0] + widen(b[0][None])[0])
        return _lerp_field(_param_between(a[0], b[0]), da, db)

    upper = region(("N", "G"), ("Pr", "UIT", "A", "ANS"))
    anterior = region(("Id", "B", "LIT"), ("Me", "Gn", "Pog"))
    side = "_L" if "Go_L" in meas else "_R"
    posterior = region((f"Co{side}", f"Ar{side}"), (f"Go{side}", "Go_R", "Go_L"))
    go, pog = pair(f"Go{side}", "Go_R", "Go_L"), pair("Pog", "Gn", "Me")
    along = _param_between(go[0], pog[0]) if go and pog else (lambda p: np.full(len(p), 0.5))

    def lower(p: np.ndarray) -> np.ndarray:
        t = np.clip(along(p), 0.0, 1.0)[:, None]  # 0 at the gonion (posterior region), 1 at the chin
        return widen(p) + (1.0 - t) * posterior(p) + t * anterior(p)

    return {"upper": lambda p: widen(p) + upper(p), "lower": lower}


# ------------------------------------------------------------------------------------- skin


@dataclass
class SkinTargets:
    """Measured skin points, each with the coordinates it measures (head frame, mm).

    Attributes
    ----------
    points : (N, 3) float64 ndarray
        Target positions (mm).
    template : (N, 3) float64 ndarray
        The corresponding points' current positions on the skin being corrected (mm).
    mask : (N, 3) bool ndarray
        Which of x, y, z each point measures.
    kind : list of str
        A label per point, for the report.
    """

    points: np.ndarray
    template: np.ndarray
    mask: np.ndarray
    kind: list[str]

    @staticmethod
    def empty() -> SkinTargets:
        """No targets.

        Returns
        -------
        SkinTargets
            Empty (0, 3) arrays and no labels.
        """
        return SkinTargets(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), bool), [])

    def extend(self, points: np.ndarray, template: np.ndarray, mask: np.ndarray, kind: str) -> SkinTargets:
        """These targets with more appended.

        Parameters
        ----------
        points : (K, 3) float ndarray
            The new targets (mm).
        template : (K, 3) float ndarray
            Their current positions on the skin (mm).
        mask : (3,) or (K, 3) bool array_like
            The coordinates they measure (one mask for all, or one per point).
        kind : str
            Their label.

        Returns
        -------
        SkinTargets
            A new object; ``self`` is unchanged.
        """
        m = np.broadcast_to(np.asarray(mask, bool), (len(points), 3))
        return SkinTargets(
            np.vstack([self.points, points]),
            np.vstack([self.template, template]),
            np.vstack([self.mask, m]),
            self.kind + [kind] * len(points),
        )


def follow_bone(
    points: np.ndarray, template: dict[str, Mesh], fields: dict[str, DisplacementField], power: float = 4.0
) -> np.ndarray:
    """Template skin points moved with their nearest bone group (distance-weighted blend).

    The lower group's weight is ``1 / (1 + (d_lower / d_upper) ** power)``, ``d`` the distance to
    the group's nearest template vertex, so soft tissue keeps its template thickness.

    Parameters
    ----------
    points : (N, 3) float ndarray
        Points on the template skin (head frame, mm).
    template : dict of str to Mesh
        The template's skull parts (head frame, mm).
    fields : dict of str to callable
        ``upper`` and ``lower`` displacement fields ((N, 3) -> (N, 3) mm).
    power : float, optional
        The blend's sharpness.

    Returns
    -------
    (N, 3) float64 ndarray
        The moved points (mm).
    """
    d = {}
    for g, parts in (("upper", UPPER), ("lower", LOWER)):
        verts = np.vstack([template[p].vertices_mm for p in parts if p in template])
        d[g], _ = cKDTree(verts).query(points)
    w_low = 1.0 / (1.0 + (d["lower"] / np.maximum(d["upper"], 1e-6)) ** power)
    return points + w_low[:, None] * fields["lower"](points) + (1.0 - w_low[:, None]) * fields["upper"](points)


# midline soft landmarks and the bony points under them (soft-tissue depth pairs)
DEPTH_PAIRS = (("G'", "G"), ("N'", "N"), ("Sn", "A"), ("B'", "B"), ("Pog'", "Pog"), ("Gn'", "Gn"), ("Me'", "Me"))


def depth_ratio(
    template_landmarks: dict[str, tuple[str, np.ndarray]], measured: dict[str, np.ndarray]
) -> tuple[float, dict[str, Any]]:
    """This face's soft-tissue depth over the template's.

    The median ratio over :data:`DEPTH_PAIRS` measured on both (pairs whose template depth is
    2 mm or less are skipped), clamped to 0.6-1.8; 1 with fewer than 3 pairs.

    Parameters
    ----------
    template_landmarks : dict of str to (str, (3,) ndarray)
        Name -> (part, position mm) on the template.
    measured : dict of str to (3,) ndarray
        Measured landmarks (head frame, mm).

    Returns
    -------
    ratio : float
        The depth ratio.
    report : dict
        ``ratio`` and the per-pair ratios (``pairs``), or why there are none (``why``).
    """
    ratios = {}
    for soft, hard in DEPTH_PAIRS:
        if all(n in measured and n in template_landmarks for n in (soft, hard)):
            t = np.linalg.norm(template_landmarks[soft][1] - template_landmarks[hard][1])
            if t > 2.0:
                ratios[soft] = float(np.linalg.norm(measured[soft] - measured[hard]) / t)
    if len(ratios) < 3:
        return 1.0, {"ratio": 1.0, "why": f"only {len(ratios)} soft/hard pairs measured"}
    r = float(np.clip(np.median(list(ratios.values())), 0.6, 1.8))
    return r, {"ratio": round(r, 3), "pairs": {k: round(v, 3) for k, v in ratios.items()}}


def thicken(points: np.ndarray, skull: cKDTree, ratio: float, max_depth_mm: float = 40.0) -> np.ndarray:
    """Skin points moved away from (or toward) their nearest skull point so that the depth scales by ``ratio``.

    Depths beyond ``max_depth_mm`` (the neck far from bone) are scaled as that depth.

    Parameters
    ----------
    points : (N, 3) float ndarray
        Skin points (mm).
    skull : scipy.spatial.cKDTree
        A tree of the skull's vertices (mm).
    ratio : float
        The depth ratio (:func:`depth_ratio`); 1 returns ``points``.
    max_depth_mm : float, optional
        The largest depth scaled (mm).

    Returns
    -------
    (N, 3) float64 ndarray
        The moved points (mm).
    """
    if ratio == 1.0:
        return points
    d, j = skull.query(points)
    off = points - skull.data[j]
    scale = np.minimum(d, max_depth_mm) / np.maximum(d, 1e-9)
    return points + (ratio - 1.0) * off * scale[:, None]


def gaussian_correction(
    at: np.ndarray, residual: np.ndarray, mask: np.ndarray, sigma_mm: float, regular: float = 1e-3
) -> Callable[[np.ndarray], np.ndarray]:
    """A smooth displacement field that takes each control point's residual, per measured coordinate.

    Gaussian radial basis functions (σ = ``sigma_mm``) vanish away from the
    measured points, so unmeasured regions keep the bone-following fit.
    ``regular`` (relative ridge) keeps nearby, slightly inconsistent targets
    (a landmark on a measured profile) from ringing.

    Parameters
    ----------
    at : (N, 3) float ndarray
        The control points (mm).
    residual : (N, 3) float ndarray
        The displacement each should get (mm).
    mask : (N, 3) bool ndarray
        Which coordinates each control point measures.
    sigma_mm : float
        The Gaussian's σ (mm).
    regular : float, optional
        The ridge added to the kernel matrix's diagonal.

    Returns
    -------
    callable ((M, 3) ndarray) -> (M, 3) ndarray
        The displacement field (mm), zero in a coordinate no control point measures.
    """
    coefs = []
    for a in range(3):
        sel = mask[:, a]
        if not sel.any():
            coefs.append(None)
            continue
        c = at[sel]
        K = np.exp(-((c[:, None, :] - c[None, :, :]) ** 2).sum(-1) / (2 * sigma_mm**2))
        coefs.append((c, np.linalg.solve(K + regular * np.eye(len(c)), residual[sel, a])))

    def f(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float).reshape(-1, 3)
        out = np.zeros_like(p)
        for a, cf in enumerate(coefs):
            if cf is None:
                continue
            c, w = cf
            for i in range(0, len(p), 20000):  # bounded memory for dense skins
                q = p[i : i + 20000]
                out[i : i + 20000, a] = np.exp(-((q[:, None, :] - c[None, :, :]) ** 2).sum(-1) / (2 * sigma_mm**2)) @ w
        return out

    return f


def correct_skin(
    skin: Mesh, targets: SkinTargets, sigma_mm: float = 15.0, regular: float = 1e-3
) -> tuple[Mesh, dict[str, Any], DisplacementField]:
    """``skin`` moved so that each target's current position reaches its target, in the coordinates it measures.

    The correction is the Gaussian RBF interpolation of the residuals (:func:`gaussian_correction`).

    Parameters
    ----------
    skin : Mesh
        The skin to correct (head frame, mm).
    targets : SkinTargets
        The targets and their current positions on ``skin``.
    sigma_mm : float, optional
        The correction's reach (mm).
    regular : float, optional
        The relative ridge.

    Returns
    -------
    skin : Mesh
        The corrected skin (named ``skin`` when ``skin`` has no name).
    report : dict
        Target counts per kind and the RMS residual before and after (mm).
    field : callable
        The correction ((N, 3) -> (N, 3) mm), to apply to other points (a finer skin).
    """
    rep: dict[str, Any] = {"targets": {k: targets.kind.count(k) for k in dict.fromkeys(targets.kind)}}
    if not len(targets.points):
        return skin, rep, lambda p: np.zeros_like(np.asarray(p, float).reshape(-1, 3))
    at = targets.template
    res = np.where(targets.mask, targets.points - at, 0.0)
    corr = gaussian_correction(at, res, targets.mask, sigma_mm, regular)
    v = skin.vertices_mm + corr(skin.vertices_mm)
    err = np.where(targets.mask, targets.points - (at + corr(at)), 0.0)
    rep["residual_before_mm"] = round(float(np.sqrt((res**2).sum(1).mean())), 3)
    rep["residual_after_mm"] = round(float(np.sqrt((err**2).sum(1).mean())), 3)
    return Mesh(v, skin.faces, name=skin.name or "skin"), rep, corr


def subdivide(mesh: Mesh, levels: int) -> Mesh:
    """Linear subdivision (each triangle into four, ``levels`` times): the same surface, finer.

    Parameters
    ----------
    mesh : Mesh
        The surface.
    levels : int
        Subdivision rounds; 0 or less returns ``mesh``.

    Returns
    -------
    Mesh
        The subdivided surface, same name, without point or cell arrays.

    Raises
    ------
    ToolkitError
        VTK reported an error.
    """
    if levels <= 0:
        return mesh
    from vtkmodules.vtkFiltersModeling import vtkLinearSubdivisionFilter

    from pipeline.toolkit_logs import vtk_errors_raise

    f = vtkLinearSubdivisionFilter()
    f.SetInputData(mesh.to_vtk())
    f.SetNumberOfSubdivisions(levels)
    with vtk_errors_raise("linear subdivision"):
        f.Update()
    return Mesh.from_vtk(f.GetOutput()).with_name(mesh.name)


# ------------------------------------------------------------------------------ photo points


def similarity_2d(src: np.ndarray, dst: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Least-squares 2D similarity (scale, rotation, shift) mapping src onto dst.

    Parameters
    ----------
    src : (N, 2) float ndarray
        Source points.
    dst : (N, 2) float ndarray
        Their targets.

    Returns
    -------
    callable ((M, 2) ndarray) -> (M, 2) ndarray
        The similarity.

    Examples
    --------
    >>> f = similarity_2d(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
    ...                   np.array([[1.0, 1.0], [3.0, 1.0], [1.0, 3.0]]))
    >>> f(np.array([[1.0, 1.0]])).round(6)
    array([[3., 3.]])
    """
    a = np.c_[np.asarray(src, float), np.zeros(len(src))]
    b = np.c_[np.asarray(dst, float), np.zeros(len(dst))]
    S = umeyama(a, b)
    return lambda p: S.apply(np.c_[np.asarray(p, float).reshape(-1, 2), np.zeros(len(p))])[:, :2]


# ------------------------------------------------------------------------------------ stage


class CephFitParams(Params):
    """How the template is fitted to the cephalometric landmarks and outlines."""

    skull_method: Literal["tps", "piecewise"] = Field(
        "tps",
        description="tps: a thin-plate spline per bone group (default, better: docs/validation.md); piecewise: the "
        "paper's piecewise-linear width, height and depth fitting (eqs. 6, 7).",
    )
    tps_smoothing: float = Field(
        1000.0,
        ge=0,
        description="Thin-plate spline smoothing (RBFInterpolator; 0 interpolates the landmarks). 1000 absorbs "
        "σ = 0.5 mm landmark noise best on the phantom variants (tests/bench/bench_xray.py).",
    )
    skin_rbf_sigma_mm: float = Field(15.0, gt=1, description="Reach of a measured skin point's correction (mm).")
    profile: bool = Field(True, description="Fit the skin to the lateral soft-tissue profile (given or traced).")
    profile_step_mm: float = Field(2.0, gt=0.2, description="Spacing of the profile's control points (mm).")
    outline_regular: float = Field(
        0.1,
        gt=0,
        description="Ridge of the profile/photo correction (relative to the RBF's diagonal): dense, slightly "
        "inconsistent outline points are approximated, not interpolated.",
    )
    skin_subdivide: int = Field(
        1, ge=0, le=2, description="Linear subdivisions of the template's skin (each quadruples its 16 k faces)."
    )
    pa_outline: bool = Field(True, description="Fit the skin's width to the head outline traced on the PA image.")
    outline_step_mm: float = Field(4.0, gt=0.5, description="Height between the PA outline's control points (mm).")
    outline_outlier_mm: float = Field(
        4.0, gt=0, description="PA outline points farther than this from the skin (ears, ear rods) are not used (mm)."
    )
    photo_outlier_mm: float = Field(
        3.0, gt=0, description="Frontal-photo points farther than this from the aligned face are not used (mm)."
    )
    profile_max_landmark_distance_mm: float = Field(
        1.5, gt=0, description="A traced profile farther than this (median) from the soft landmarks is not used."
    )


def _profile_targets(
    skin: Mesh, ceph: Cephalogram, to_head: tuple[np.ndarray, np.ndarray], params: CephFitParams
) -> tuple[np.ndarray, np.ndarray, str]:
    """(targets (K, 3), their current positions on ``skin`` (K, 3), how): the mid-sagittal profile."""
    prof, how = profile_head_mm(ceph, to_head, params.profile_max_landmark_distance_mm)
    if prof is None:
        return np.zeros((0, 3)), np.zeros((0, 3)), how
    from stages.mesh.geometry import resample_polyline

    q = resample_polyline(prof, step=params.profile_step_mm)
    tgt, at, how2 = midline_targets(skin, q)
    return tgt, at, how + how2


def profile_head_mm(
    ceph: Cephalogram, to_head: tuple[np.ndarray, np.ndarray], max_landmark_distance_mm: float
) -> tuple[np.ndarray | None, str]:
    """The lateral soft-tissue profile (given or traced) as mid-sagittal points, head frame mm; and how.

    The profile's pixels are de-magnified at the mid-sagittal plane (k = 0 of eq. 3) and moved into
    the head frame.

    Parameters
    ----------
    ceph : Cephalogram
        The lateral cephalogram.
    to_head : tuple of ((3, 3) ndarray, (3,) ndarray)
        (R, origin): the cephalostat-to-head transform, ``head = R @ (p - origin)``.
    max_landmark_distance_mm : float
        The largest median distance of the marked soft landmarks from the profile (mm).

    Returns
    -------
    profile : (K, 3) float64 ndarray or None
        The profile points (head frame, mm), or None when there is none.
    how : str
        How it was found, or why there is none.
    """
    from stages.ceph.contours import lateral_profile_px
    from stages.ceph.geometry import CephView

    prof_px, how = lateral_profile_px(ceph, max_landmark_distance_mm)
    if prof_px is None:
        return None, how
    view = CephView.from_dict(ceph.geometry or {})
    R, o = to_head
    return (view.point_at_depth(prof_px, 0, 0.0) - o) @ R.T, how  # the midline: k = 0 (eq. 3)


def midline_targets(skin: Mesh, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """Targets and their current positions on ``skin`` for mid-sagittal profile points ``q``.

    Each point's current position is its closest point on the skin's mid-sagittal section (within
    15 mm of the profile's box), so that the residual is normal to the profile (a vertex-to-vertex
    match would also pull the skin along it); a match farther than 12 mm is the wrong branch, dropped.

    Parameters
    ----------
    skin : Mesh
        The skin (head frame, mm).
    q : (K, 3) float ndarray
        Profile points (head frame, mm).

    Returns
    -------
    targets : (K', 3) float64 ndarray
        The points of ``q`` kept.
    current : (K', 3) float64 ndarray
        Their matches on the skin's section (x = 0).
    how : str
        ``, N control points``, or ``; no midline section of the skin``.
    """
    from stages.mesh.query import MeshQuery

    lo, hi = q.min(0) - 15.0, q.max(0) + 15.0
    lo[1] = -200.0
    polys = MeshQuery(skin).section("x", 0.0, lo, hi)
    if not polys:
        return np.zeros((0, 3)), np.zeros((0, 3)), "; no midline section of the skin"
    a = np.vstack([p[:-1] for p in polys])[:, 1:]
    b = np.vstack([p[1:] for p in polys])[:, 1:]
    ab = b - a
    L2 = np.maximum((ab**2).sum(1), 1e-12)
    t = np.clip((((q[:, None, 1:] - a[None]) * ab[None]).sum(-1)) / L2[None], 0.0, 1.0)
    foot = a[None] + t[..., None] * ab[None]
    j = np.argmin(((foot - q[:, None, 1:]) ** 2).sum(-1), axis=1)
    at = np.column_stack([np.zeros(len(q)), foot[np.arange(len(q)), j]])
    keep = np.linalg.norm(at[:, 1:] - q[:, 1:], axis=1) < 12.0
    return q[keep], at[keep], f", {int(keep.sum())} control points"


def _outline_targets(
    skin: Mesh,
    ceph: Cephalogram,
    to_head: tuple[np.ndarray, np.ndarray],
    theta_deg: float,
    z_range_mm: tuple[float, float],
    params: CephFitParams,
) -> tuple[np.ndarray, np.ndarray, str]:
    """(targets, current positions, how): the skin's PA silhouette moved (in x) onto the traced outline.

    Horizontal sections of ``skin`` every ``outline_step_mm`` give, on each side, the point whose
    projection is outermost (the silhouette point); the traced outline at its image row gives the
    column it should project to, i.e. the x it should have at its depth. Points farther than
    ``outline_outlier_mm`` (ears, ear rods, positioning devices) are not used.
    """
    from stages.ceph.contours import pa_outline_px
    from stages.ceph.geometry import CephView, rotation_x
    from stages.mesh.query import MeshQuery

    view = CephView.from_dict(ceph.geometry or {})
    R, o = to_head
    Rt = rotation_x(theta_deg)
    query = MeshQuery(skin)
    cur, rows, side = [], [], []
    for z in np.arange(z_range_mm[1], z_range_mm[0], -params.outline_step_mm):
        polys = query.section("z", float(z), np.array([-300.0, -300.0, z - 1]), np.array([300.0, 300.0, z + 1]))
        if not polys:
            continue
        P = np.vstack(polys)
        px = view.project(P @ R + o, Rt)  # head -> cephalostat (p = R^T h + o) -> the rotated PA view
        for s, j in ((0, int(np.argmin(px[:, 0]))), (1, int(np.argmax(px[:, 0])))):
            cur.append(P[j])
            rows.append(px[j, 1])
            side.append(s)
    if not cur:
        return np.zeros((0, 3)), np.zeros((0, 3)), "no skin sections"
    cur_a, rows_a = np.array(cur), np.array(rows)
    _, cols = pa_outline_px(ceph, np.rint(rows_a))
    col_t = cols[np.arange(len(cur_a)), np.array(side)]
    ok = np.isfinite(col_t)
    if not ok.any():
        return np.zeros((0, 3)), np.zeros((0, 3)), "outline not traced (no tissue edge on the rows)"
    p_ceph = cur_a @ R + o
    depth = (p_ceph @ Rt.T)[:, 1]
    tgt = np.full_like(cur_a, np.nan)
    hit = view.point_at_depth(np.column_stack([col_t[ok], rows_a[ok]]), 1, depth[ok]) @ Rt  # un-rotate
    tgt[ok] = (hit - o) @ R.T
    dx = np.abs(tgt[:, 0] - cur_a[:, 0])
    good = ok & (dx <= params.outline_outlier_mm)
    if good.sum() < 6 or float(np.median(dx[ok])) > params.outline_outlier_mm:
        log.warning("the PA outline does not follow the face (median %.1f mm off): not used", float(np.median(dx[ok])))
        return np.zeros((0, 3)), np.zeros((0, 3)), f"rejected: median {float(np.median(dx[ok])):.2f} mm off the skin"
    how = (
        f"traced on the PA image, {int(good.sum())} silhouette points (median {float(np.median(dx[good])):.2f} mm "
        f"correction, {int((ok & ~good).sum())} outliers dropped)"
    )
    return tgt[good], cur_a[good], how


@dataclass
class CephSkull:
    """The template's skull fitted to the 3D cephalometric landmarks, with what it was fitted to."""

    template: dict[str, tuple[str, np.ndarray]]  # template landmark name -> (part, position mm)
    measured: dict[str, np.ndarray]  # the ceph landmarks the template has (head frame, mm)
    bony: dict[str, np.ndarray]  # the bony ones, bilateral partners mirrored in
    mirrored: list[str]
    fit: SkullFit


def skull_from_ceph(
    g: Any, ceph_landmarks: Landmarks, method: Literal["tps", "piecewise"], smoothing: float, stage_name: str
) -> CephSkull:
    """``fit_skull`` on the cephalometric landmarks (shared by the X-ray and the scan route).

    The bony landmarks the template has are completed by symmetry and fitted; the report also lists
    the incisor tips the cephalograms show.

    Parameters
    ----------
    g : GenericModel
        The generic model (:func:`stages.model.generic.load_generic`).
    ceph_landmarks : Landmarks
        The 3D cephalometric landmarks (head frame, mm).
    method : {'tps', 'piecewise'}
        The skull fitting method.
    smoothing : float
        TPS smoothing.
    stage_name : str
        The calling stage, named in the error.

    Returns
    -------
    CephSkull
        The template landmarks, the measured ones, the bony ones with mirrored partners, the names
        mirrored, and the :class:`SkullFit`.

    Raises
    ------
    StageError
        Too few bony landmarks for the method (named ``stage_name``).
    """
    tl = {p.name: (p.source, np.asarray(p.position_mm)) for p in g.landmarks.points}
    meas = {p.name: np.asarray(p.position_mm) for p in ceph_landmarks.points if p.name in tl}
    bony = {n: p for n, p in meas.items() if tl[n][0] != "skin"}
    bony_all, mirrored = symmetric_completion(bony)
    try:
        sk = fit_skull(g.surfaces, tl, bony_all, method, smoothing)
    except ValueError as exc:
        raise StageError(stage_name, None, str(exc)) from None
    # which arches the cephalograms show (an edentulous patient's have no incisor tips): the assembly
    # warns about template teeth placed where none was seen
    sk.report["incisor_tips_measured"] = [n for n in INCISOR_TIPS.values() if n in meas]
    return CephSkull(tl, meas, bony_all, mirrored, sk)


@stage(
    name="fit_ceph_model",
    version="3",
    params=CephFitParams,
    consumes={
        "ceph_landmarks": "ceph_landmarks",
        "ceph_report": "report.cephalometry",
        "cephalograms": "cephalograms",
        "photo": "photo_frontal?",
    },
    produces=("surfaces", "landmarks", "report.fit"),
    route="ceph_photo",
)
def fit_ceph_model(
    ceph_landmarks: Landmarks,
    ceph_report: dict[str, Any],
    cephalograms: dict[str, Cephalogram],
    params: CephFitParams,
    photo: Photo | None = None,
) -> tuple[dict[str, Mesh], Landmarks, dict[str, Any]]:
    """The generic model fitted to the 3D cephalometric landmarks, profile and photo (head frame, mm).

    The skull is fitted per bone group (:func:`skull_from_ceph`); the skin follows the bones with this
    face's soft-tissue depth, is corrected to the soft landmarks, then to the lateral profile, the PA
    outline and the frontal photo's points (each in the coordinates it measures), and finally carried
    over to the template skin's subdivision. Landmarks are the measured ones, else mirrored, else the
    template's on the fitted surfaces.

    Parameters
    ----------
    ceph_landmarks : Landmarks
        The 3D cephalometric landmarks (``ceph_landmarks``, head frame mm).
    ceph_report : dict
        The cephalometry's report (``report.cephalometry``): the cephalostat-to-head transform and the
        PA rotation.
    cephalograms : dict of str to Cephalogram
        ``lateral`` and optionally ``pa`` (``cephalograms``).
    params : CephFitParams
        Skull method, smoothing, skin correction reach (mm), outlines and subdivision.
    photo : Photo, optional
        The frontal photo with its feature points (``photo_frontal``).

    Returns
    -------
    surfaces : dict of str to Mesh
        ``skin`` and the skull parts (head frame, mm).
    landmarks : Landmarks
        Every template landmark: measured (their confidence), mirrored (0.4) or template (0.5).
    report : dict
        Skull fit, mirrored landmarks, global similarity, soft-tissue depth, the skin corrections and
        how the profile, PA outline and photo were used.

    Raises
    ------
    StageError
        Too few bony landmarks to fit the skull.

    Examples
    --------
    >>> from stages.ceph.cephalometry import cephalometry
    >>> from stages.ceph.fit import fit_ceph_model
    >>> lms, ceph_report = cephalometry(cephs)  # doctest: +SKIP
    >>> surfaces, landmarks, report = fit_ceph_model(lms, ceph_report, cephs,
    ...                                              skull_method="piecewise")  # doctest: +SKIP
    >>> report["skull"]["landmark_rms_mm"]  # doctest: +SKIP
    {'upper': 1.12, 'lower': 0.87}
    """
    from stages.model.generic import load_generic

    g = load_generic()
    cs = skull_from_ceph(g, ceph_landmarks, params.skull_method, params.tps_smoothing, "fit_ceph_model")
    tl, meas0, bony_all, mirrored, sk = cs.template, cs.measured, cs.bony, cs.mirrored, cs.fit
    names = sorted(bony_all)
    glob = umeyama(np.array([tl[n][1] for n in names]), np.array([bony_all[n] for n in names]))
    rep: dict[str, Any] = {"skull": sk.report, "mirrored_landmarks": mirrored, "global": glob.to_dict()}
    # skin pass 1: follow the bones, with this face's soft-tissue depth, then the measured soft landmarks
    depth, rep["soft_tissue_depth"] = depth_ratio(tl, meas0)
    skull_tree = cKDTree(np.vstack([m.vertices_mm for m in sk.surfaces.values()]))

    def place(points: np.ndarray) -> np.ndarray:
        return thicken(follow_bone(points, g.surfaces, sk.fields), skull_tree, depth)

    skin0 = Mesh(place(g.surfaces["skin"].vertices_mm), g.surfaces["skin"].faces)
    conf = {p.name: p.confidence for p in ceph_landmarks.points}
    soft = [n for n in meas0 if tl[n][0] == "skin"]
    T = SkinTargets.empty()
    if soft:  # one placement for all (each builds the bone groups' KD-trees)
        # a soft landmark seen on one view measures its x only on the midline
        mask = np.array([[conf[n] >= 1.0 or abs(tl[n][1][0]) < 2.0, True, True] for n in soft])
        T = T.extend(
            np.array([meas0[n] for n in soft]), place(np.array([tl[n][1] for n in soft])), mask, "soft landmarks"
        )
    skin1, rep["skin_landmarks"], corr1 = correct_skin(skin0, T, params.skin_rbf_sigma_mm)
    # skin pass 2: profile and photo on the landmark-corrected skin; the landmarks stay where they are
    T2 = SkinTargets.empty()
    if len(T.points):
        fixed = T.points.copy()
        T2 = T2.extend(fixed, fixed, T.mask, "soft landmarks (held)")
    prof_how = "off"
    if params.profile:
        cl = cephalograms["lateral"]
        frame = ceph_report["cephalostat_to_head"]
        R, o = np.array(frame["rotation"]), np.array(frame["origin_mm"])
        q, at, prof_how = _profile_targets(skin1, cl, (R, o), params)
        if len(q):
            T2 = T2.extend(q, at, [False, True, True], "lateral profile")
    rep["profile"] = prof_how
    rep["pa_outline"] = "off (no PA cephalogram)" if "pa" not in cephalograms else "off"
    if params.pa_outline and "pa" in cephalograms:
        frame = ceph_report["cephalostat_to_head"]
        zs = [p[2] for n, p in meas0.items() if n in ("Me'", "Gn'", "Me")]
        z_lo = min(zs) + 3.0 if zs else float(skin1.vertices_mm[:, 2].min()) + 40.0
        z_range = (z_lo, float(skin1.vertices_mm[:, 2].max()) - 3.0)
        theta = float(ceph_report.get("pa_rotation_deg") or 0.0)
        q, at, rep["pa_outline"] = _outline_targets(
            skin1,
            cephalograms["pa"],
            (np.array(frame["rotation"]), np.array(frame["origin_mm"])),
            theta,
            z_range,
            params,
        )
        if len(q):
            T2 = T2.extend(q, at, [True, False, False], "PA outline")
    if photo is not None and photo.points is not None:
        T2, rep["photo"] = _photo_targets(T2, photo, g, skin1, params.photo_outlier_mm)
    skin2, rep["skin_outline"], corr2 = correct_skin(skin1, T2, params.skin_rbf_sigma_mm * 0.5, params.outline_regular)
    surfaces = {"skin": skin2.with_name("skin"), **sk.surfaces}
    # landmarks: measured where measured, else transferred from the template onto the fitted surfaces
    moved = g.landmark_positions(surfaces)
    pts = []
    for n in tl:
        if n in meas0:
            pts.append(ceph_landmarks[n])
        elif n in bony_all:
            pts.append(Landmark(n, tuple(float(a) for a in bony_all[n]), "mirrored (symmetry)", 0.4))
        elif n in moved:
            pts.append(Landmark(n, tuple(float(a) for a in moved[n]), "template (fitted)", 0.5))
    if params.skin_subdivide:
        # the template's skin is coarse (16 k faces): the same fit on its subdivision, for the FEM, the muscles'
        # attachment and the landmarks' vertices (the landmarks above were found on the coarse fit)
        fine = subdivide(g.surfaces["skin"], params.skin_subdivide)
        v = place(fine.vertices_mm)
        v = v + corr1(v)
        v = v + corr2(v)
        surfaces["skin"] = Mesh(v, fine.faces, name="skin")
    rep["skin_faces"] = surfaces["skin"].n_faces
    log.info(
        "ceph fit (%s): skull landmark RMS %s mm; skin %s; profile: %s; PA outline: %s; photo points used: %s",
        params.skull_method,
        sk.report["landmark_rms_mm"],
        rep["skin_outline"].get("residual_after_mm"),
        prof_how,
        rep["pa_outline"],
        ", ".join(f"{k} {v}" for k, v in rep.get("photo", {}).get("groups", {}).items()) or "none",
    )
    return surfaces, Landmarks(tuple(pts)), rep


def _photo_targets(
    T: SkinTargets, photo: Photo, g: Any, skin: Mesh, outlier_mm: float
) -> tuple[SkinTargets, dict[str, Any]]:
    """The photo's eye, nose and mouth feature points in x and z, aligned on the fitted skin.

    Each is tied to the template skin's own feature point (``frontal_points.json``), which moves with
    the fit; without that file, the landmarks derived from them (eye corners, alae, mouth corners)."""
    from stages.model.generic import frontal_point_faces
    from stages.photo.features import FRONTAL_GROUPS

    pts = photo.points.points_px if photo.points else {}
    faces = {n: fb for n, fb in frontal_point_faces().items() if not n.startswith("outline_")}
    if faces:
        marks = {n: np.asarray(v, float) for n, v in pts.items() if n in faces}
        cur = {n: np.asarray(b) @ skin.vertices_mm[skin.faces[f]] for n, (f, b) in faces.items()}
    else:
        marks = photo_landmarks(pts)
        cur = g.landmark_positions({"skin": skin})
    shared = [n for n in marks if n in cur]
    if len(shared) < 4:
        return T, {"used": False, "why": f"only {len(shared)} photo points map to skin landmarks"}
    # image rows grow downward: (column, row) -> (x, -z) up to the similarity (it absorbs the sign);
    # a point the similarity cannot place within photo_outlier_mm is a misplaced annotation: dropped
    src = np.array([marks[n] for n in shared])
    dst = np.array([[cur[n][0], cur[n][2]] for n in shared])
    keep = np.ones(len(shared), bool)
    for _ in range(3):
        to_xz = similarity_2d(src[keep], dst[keep])
        resid = np.linalg.norm(to_xz(src) - dst, axis=1)
        new_keep = resid <= outlier_mm
        if new_keep.sum() < 4 or (new_keep == keep).all():
            break
        keep = new_keep
    used = [n for n, k in zip(shared, keep, strict=True) if k]
    xz = to_xz(src[keep])
    tgt = np.array([[x, cur[n][1], z] for n, (x, z) in zip(used, xz, strict=True)])
    at = np.array([cur[n] for n in used])
    T = T.extend(tgt, at, [True, False, True], "frontal photo")
    dropped = sorted(set(shared) - set(used))
    if dropped:
        log.warning("frontal photo points that do not fit the face (> %.1f mm), not used: %s", outlier_mm, dropped)
    resid = resid[keep]
    groups = {grp: sum(n.startswith(grp + "_") for n in used) for grp in FRONTAL_GROUPS}
    return T, {
        "used": True,
        "points": used,
        "groups": {k: v for k, v in groups.items() if v} or {"landmarks": len(used)},
        "dropped": dropped,
        "residual_mean_mm": round(float(resid.mean()), 3),
    }

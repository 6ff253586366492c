"""Fuse a frontal and a profile photo and fit the generic model (the paper's photo route; route ``photos``).

Fusion (the head frame is the template's: photos show no porion or orbitale):

* frontal points → (x, z): the eye line made level (head roll), pixels to mm
  by the photo's scale (perspective-corrected with each point's depth when a
  camera is given), then per axis the paper's rough scaling: a least-squares
  line ``x_measured = s_x x_template + x_0`` (and z) from the template's own
  63 feature points (eyes, nose, mouth; ``frontal_points.json``) to the
  measured ones, which gives the face's width and height scale and places it;
* profile → (y, z): its pitch undone (the upper face G′, N′, Prn, Sn rotated
  onto the template's, the traced landmarks named again on the levelled
  contour); its scale from its own reference or else from the vertical
  alignment with the frontal view on the shared features (subnasale, the
  mouth's line, the chin's bottom); with its own reference, its landmarks'
  heights against the template's give the height scale s_z instead of the
  frontal points (a longer span, less biased by a detector); depth scale
  ``s_y`` the mean of s_x and s_z; its depth offset on the upper face's
  landmarks.

Skin, two methods (``skin_method``): the template scaled by (s_x, s_y, s_z),
then the measured points — profile landmarks (y, z on the midline), the
profile contour (normal residuals), the frontal eye, nose and mouth points
tied to the template's (x, z), the frontal outline as a
silhouette (x at its height) — move their skin points and every other node
follows by

* ``linear``: the paper's linear vector interpolation of the displacements
  of the nearby feature points (weights falling linearly to 0 at
  ``linear_radius_mm``, normalised where they sum to more than 1), or
* ``rbf``: the Gaussian radial-basis correction of the X-ray route.

Skull, two methods (``skull_method``): ``scaling`` — the paper's rough
scaling of the template skull by (s_x, s_y, s_z); ``depths`` (default) — the
bony landmarks under the measured midline soft landmarks placed at a
soft-tissue depth (``depth_table``) along the template's skin-to-bone
direction, the rest scaled, then the thin-plate-spline fit per bone group of
the X-ray route (the mandible as its own part).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from pipeline.data import Landmark, Landmarks, Mesh, Photo
from pipeline.errors import StageError
from pipeline.stage import Params, stage
from stages.ceph.fit import (
    DEPTH_PAIRS,
    SkinTargets,
    bone_group,
    fit_skull,
    midline_targets,
    subdivide,
    symmetric_completion,
)
from stages.mesh.geometry import resample_polyline
from stages.model.register import Similarity
from stages.photo.features import photo_landmarks

if TYPE_CHECKING:
    from stages.model.generic import GenericModel

__all__ = ["SOFT_TISSUE_DEPTHS_MM", "PhotoFitParams", "fit_photo_model", "linear_interpolation"]

log = logging.getLogger("headmodel.stages.photo")

# Mean adult facial soft-tissue depths (mm) at the midline, bone to skin: the pooled grand means of
# Stephan's T-Table (Stephan & Simpson 2008, J Forensic Sci 53:1257; updated as the 2013 T-Table),
# rounded to 0.5 mm, for our landmark pairs: glabella, nasion, mid-philtrum (A), mentolabial sulcus (B),
# pogonion, gnathion, menton. "template" uses the generic model's own depths instead.
SOFT_TISSUE_DEPTHS_MM: dict[str, dict[str, float]] = {
    "t-table": {"G": 5.5, "N": 6.5, "A": 12.0, "B": 11.0, "Pog": 11.0, "Gn": 8.0, "Me": 7.0},
}
# the frontal feature points tied to template points (the outline is a silhouette: fitted as one)
TIED_GROUPS = ("eye_R_", "eye_L_", "nose_", "mouth_")
# the shared vertical features of the two views (frontal, profile): the subnasale, the mouth's line
# (its corners' height) and the chin's bottom. Not the lips: the frontal view's labrale is the top
# of the vermilion border, the profile's the lip's most anterior point, lower down.
SHARED_Z = (("Sn", "Sn"), ("mouth", "Sto"), ("chin", "Me'"))
UPPER_PROFILE = ("G'", "N'", "Prn", "Sn")
#: the profile sets the height scale when its landmarks span at least this much of the template's height
PROFILE_SCALE_MIN_SPAN_MM = 60.0
#: ... and number at least this many: a line through fewer is too easily tilted by one
PROFILE_SCALE_MIN_LANDMARKS = 4
#: the fewest tied frontal points (eyes, nose, mouth) for the rough scaling's two lines, also after rejection
MIN_FRONTAL_POINTS = 6
#: rounds of the rough scaling's outlier rejection (it stops earlier once the kept points do not change)
FRONTAL_FIT_ROUNDS = 4
#: rounds of the two views' vertical alignment: one more after one disagreeing feature is dropped
ALIGNMENT_ROUNDS = 2
#: a shared vertical feature whose heights in the two views differ by more than this (a detector's chin)
#: is left out of their alignment
SHARED_Z_OUTLIER_MM = 3.0
#: a profile scale from the frontal view at or above this (mm/px), or not positive, is a failed alignment
PROFILE_MAX_MM_PER_PX = 10.0
#: the frontal landmarks (``photo_landmarks``) whose perspective depth is the template landmark's own
PERSPECTIVE_LANDMARKS = ("En_R", "En_L", "Ex_R", "Ex_L", "Al_R", "Al_L", "Sn", "Ch_R", "Ch_L")
#: the floor of a skin-to-bone vector's length when it is made a unit direction (coincident landmarks)
MIN_DEPTH_DIRECTION_MM = 1e-9
#: the profile contour is fitted between its top and bottom landmarks' heights, widened by this on each end
PROFILE_CONTOUR_MARGIN_MM = 1.0
#: the fewest contour points in that span for the contour to be fitted
PROFILE_CONTOUR_MIN_POINTS = 6
#: the fewest frontal outline points for the outline to be fitted as a silhouette
OUTLINE_MIN_POINTS = 5
#: a silhouette target measures a coordinate where it differs from the skin's current point by more than this
MOVED_MM = 1e-9
#: the confidence of a landmark measured on the profile photo (on the silhouette: within ~1.5 mm)
PROFILE_LANDMARK_CONFIDENCE = 0.6
#: the confidence of a landmark carried by the fitted template (where the photos do not see it)
TEMPLATE_LANDMARK_CONFIDENCE = 0.3


def _tied(names: Any) -> list[str]:
    return [n for n in names if n.startswith(TIED_GROUPS)]


class PhotoFitParams(Params):
    """How the two photos are fused and the generic model fitted."""

    skin_method: Literal["linear", "rbf"] = Field(
        "linear",
        description="linear (default: slightly better on the phantom, docs/validation.md): the paper's "
        "linear vector interpolation of the feature points' displacements; rbf: Gaussian radial basis.",
    )
    linear_radius_mm: float = Field(35.0, gt=5, description="Reach of a feature point in the linear method (mm).")
    skin_rbf_sigma_mm: float = Field(15.0, gt=1, description="Reach of a feature point in the rbf method (mm).")
    skull_method: Literal["scaling", "depths"] = Field(
        "depths", description="scaling: the paper's rough scaling; depths: placed by soft-tissue depths (default)."
    )
    depth_table: Literal["t-table", "template"] = Field(
        "t-table",
        description="Soft-tissue depths for skull_method depths: 't-table' (published means, "
        "SOFT_TISSUE_DEPTHS_MM) or 'template' (the generic model's own, scaled with the face).",
    )
    tps_smoothing: float = Field(1000.0, ge=0, description="Thin-plate spline smoothing of the skull fit.")
    outline: bool = Field(True, description="Fit the face's width to the frontal outline (silhouette).")
    frontal_outlier_mm: float = Field(
        6.0, gt=0, description="Frontal points farther than this from the face's scaled template are dropped (mm)."
    )
    outline_outlier_mm: float = Field(
        6.0, gt=0, description="Outline points farther than this from the fitted face are dropped (mm)."
    )
    profile_contour: bool = Field(True, description="Fit the midline to the profile's contour.")
    profile_step_mm: float = Field(2.0, gt=0.2, description="Spacing of the profile contour's control points (mm).")
    skin_subdivide: int = Field(1, ge=0, le=2, description="Linear subdivisions of the template's skin.")


# ------------------------------------------------------------------------------ interpolation


def linear_interpolation(at: np.ndarray, residual: np.ndarray, mask: np.ndarray, radius_mm: float) -> Any:
    """The paper's linear vector interpolation: a node's displacement is the weighted mean of the
    nearby feature points' displacements, each weight ``1 - r / radius`` (0 beyond), per measured
    coordinate; where the weights sum to less than 1 the mean fades out (far nodes stay)."""
    parts = []
    for a in range(3):
        sel = mask[:, a]
        parts.append((cKDTree(at[sel]), residual[sel, a]) if sel.any() else None)

    def f(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float).reshape(-1, 3)
        out = np.zeros_like(p)
        for a, part in enumerate(parts):
            if part is None:
                continue
            tree, r = part
            k = min(8, len(r))
            d, j = tree.query(p, k=k, distance_upper_bound=radius_mm)
            d, j = d.reshape(len(p), k), j.reshape(len(p), k)
            ok = np.isfinite(d)
            w = np.where(ok, np.clip(1.0 - d / radius_mm, 0.0, 1.0), 0.0)
            vals = np.where(ok, r[np.minimum(j, len(r) - 1)], 0.0)
            out[:, a] = (w * vals).sum(1) / np.maximum(w.sum(1), 1.0)
        return out

    return f


# ------------------------------------------------------------------------------------ fusion


def _level(points: dict[str, np.ndarray], marks: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], float]:
    """Points rotated about the eyes' midpoint so that the eye line is level: (points, roll in degrees)."""
    if not all(k in marks for k in ("En_R", "Ex_R", "En_L", "Ex_L")):
        return points, 0.0
    c_r, c_l = (marks["En_R"] + marks["Ex_R"]) / 2, (marks["En_L"] + marks["Ex_L"]) / 2
    d = c_l - c_r
    ang = np.arctan2(d[1], d[0])
    c, s = np.cos(-ang), np.sin(-ang)
    R = np.array([[c, -s], [s, c]])
    mid = (c_r + c_l) / 2
    return {k: (np.asarray(v) - mid) @ R.T + mid for k, v in points.items()}, float(np.degrees(ang))


def _line_fit(t: np.ndarray, m: np.ndarray) -> tuple[float, float]:
    """Least-squares m = s t + o: (s, o)."""
    A = np.column_stack([t, np.ones_like(t)])
    (s, o), *_ = np.linalg.lstsq(A, m, rcond=None)
    return float(s), float(o)


def _frontal_mm(photo: Photo, depth_mm: dict[str, float]) -> tuple[dict[str, np.ndarray], float]:
    """Frontal points (level) in mm relative to the image centre: (X right = patient's left, Z up).

    With a camera, each point's scale is that of its own depth (``depth_mm``: its offset behind the
    eye corners' plane, mm; 0 when unknown). Also the head's roll (degrees) that was levelled."""
    pts = {k: np.asarray(v, float) for k, v in (photo.points.points_px if photo.points else {}).items()}
    marks = photo_landmarks(photo.points.points_px if photo.points else {})
    allp, roll = _level({**pts, **{f"@{k}": v for k, v in marks.items()}}, marks)
    h, w = photo.image.shape[:2]
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    out = {}
    if not photo.mm_per_px:
        raise StageError("fit_photo_model", None, "the frontal photo has no scale (the reader gives one or fails)")
    for k, v in allp.items():
        s = float(photo.mm_per_px)
        if photo.camera:
            s *= 1.0 + depth_mm.get(k.lstrip("@"), 0.0) / photo.camera["distance_mm"]
        out[k] = np.array([(v[0] - c[0]) * s, -(v[1] - c[1]) * s])
    return out, roll


class _RoughScaling(NamedTuple):
    """The paper's rough scaling of the frontal view: per axis ``measured = s template + offset`` (mm)."""

    sx: float  # width scale (unitless)
    x0: float  # x offset (mm)
    sz: float  # height scale (unitless)
    z0: float  # z offset (mm)
    tz: np.ndarray  # (n,) the tied points' template heights (mm)
    mz: np.ndarray  # (n,) their measured heights (mm)
    keep: np.ndarray  # (n,) bool: the points the last rejection round kept
    dropped: list[str]  # the points left out as off the scaled template


class _ProfileAlignment(NamedTuple):
    """The profile photo's scale and height offset, from the features it shares with the frontal one."""

    mm_per_px: float  # the profile's scale (mm/px)
    z0: float  # the height (mm, head frame) of the profile image's row 0
    how: str  # where the scale is from (the report's words)
    resid: np.ndarray  # (k,) the kept features' frontal minus profile heights (mm)
    features: list[str]  # the kept features' names (SHARED_Z's frontal names)


def fuse(
    frontal: Photo,
    profile: Photo,
    template: dict[str, np.ndarray],
    template_features: dict[str, np.ndarray],
    depth_mm: dict[str, float] | None = None,
    outlier_mm: float = 6.0,
    levelled: tuple[dict[str, np.ndarray], np.ndarray, float] | None = None,
) -> dict[str, Any]:
    """The two views in the template's head frame (module docstring).

    Parameters
    ----------
    frontal, profile : Photo
        The frontal and the profile photo, with their points (px).
    template : dict of str to (3,) ndarray
        Template landmark name -> position (head frame, mm).
    template_features : dict of str to (3,) ndarray
        The template's frontal feature points -> position (head frame, mm).
    depth_mm : dict of str to float, optional
        Frontal point name -> its depth behind the eye corners' plane (mm), for the perspective; 0 when absent.
    outlier_mm : float
        Frontal points farther than this from the face's scaled template are dropped (mm).
    levelled : tuple, optional
        The profile's levelled landmarks (px), contour (K, 2) (px) and pitch (degrees) from an earlier
        call (they do not depend on the frontal depths), else computed.

    Returns
    -------
    dict
        ``scale`` (3,) (s_x, s_y, s_z); ``frontal`` name -> (x, z) mm; ``profile`` name -> (y, z) mm;
        ``contour`` (K, 2) (y, z) mm; ``levelled`` (see above); ``report`` (roll, pitch, scales, what was
        dropped).
    """
    F, roll = _frontal_mm(frontal, depth_mm or {})
    rough = _rough_scaling(F, template_features, outlier_mm)
    fr = {k: np.array([v[0] - rough.x0, v[1] - rough.z0]) for k, v in F.items() if k not in rough.dropped}
    # the profile: anterior a = column (facing right) or -column; rows down
    sign = 1.0 if profile.provenance.get("facing", "right") == "right" else -1.0
    if levelled is None:
        pp0 = {k: np.asarray(v, float) for k, v in (profile.points.points_px if profile.points else {}).items()}
        levelled = _level_profile(profile, pp0, sign, template)
    pp, front_px, pitch = levelled
    al = _align_profile(profile, _frontal_heights(fr), pp)
    prof = {k: _profile_yz(v[None], sign, al)[0] for k, v in pp.items()}
    contour = _profile_yz(front_px, sign, al)
    sz, dz, height_from = _height_scale(profile, rough, prof, template)
    if dz is not None:  # the frontal points placed again with the profile's height scale, the profile with them
        fr = {k: v + dz for k, v in fr.items()}
        prof = {k: v + dz for k, v in prof.items()}
        contour = contour + dz if len(contour) else contour
    # depth scale: the mean of the width and height scales. Not the head's length on the profile (glabella
    # to the back of the head): exact on the scaled-down phantom, but hair and the ears hide the
    # back of the head on photos and the image often cuts it (docs/routes/photos.md)
    sy = 0.5 * (rough.sx + sz)
    prof, contour = _depth_offset(prof, contour, template, sy)
    return {
        "scale": np.array([rough.sx, sy, sz]),
        "frontal": {k: v for k, v in fr.items() if not k.startswith("@")},
        "profile": prof,
        "contour": contour,
        "levelled": levelled,
        "report": _fusion_report(rough, al, sy, sz, height_from, roll, pitch),
    }


def _rough_scaling(
    F: dict[str, np.ndarray], template_features: dict[str, np.ndarray], outlier_mm: float
) -> _RoughScaling:
    """The paper's rough scaling: least-squares lines from the template's tied frontal points to the measured.

    A point the two lines leave farther than ``outlier_mm`` from its template point is a misplaced
    annotation or detection: dropped, at most a third of them, over ``FRONTAL_FIT_ROUNDS`` rounds.

    Parameters
    ----------
    F : dict of str to (2,) ndarray
        The frontal points (x, z) in mm about the image centre, levelled (``_frontal_mm``).
    template_features : dict of str to (3,) ndarray
        The template's frontal feature points (head frame, mm).
    outlier_mm : float
        The rejection distance (mm).

    Returns
    -------
    _RoughScaling
        The scales, offsets and which points were kept.
    """
    names = [n for n in _tied(F) if n in template_features]
    if len(names) < MIN_FRONTAL_POINTS:
        raise StageError(
            "fit_photo_model", None, f"only {len(names)} frontal feature points (eyes, nose, mouth) are given"
        )
    tx = np.array([template_features[n][0] for n in names])
    tz = np.array([template_features[n][2] for n in names])
    mx = np.array([F[n][0] for n in names])
    mz = np.array([F[n][1] for n in names])
    keep = np.ones(len(names), bool)
    for _ in range(FRONTAL_FIT_ROUNDS):
        sx, x0 = _line_fit(tx[keep], mx[keep])
        sz, z0 = _line_fit(tz[keep], mz[keep])
        resid = np.hypot(mx - (sx * tx + x0), mz - (sz * tz + z0))
        new = resid <= outlier_mm
        if new.sum() < max(MIN_FRONTAL_POINTS, (2 * len(names)) // 3) or (new == keep).all():
            break
        keep = new
    dropped = [n for n, k in zip(names, keep, strict=True) if not k]
    if dropped:
        log.warning("frontal points off the face's scaled template by > %.0f mm, not used: %s", outlier_mm, dropped)
    return _RoughScaling(sx, x0, sz, z0, tz, mz, keep, dropped)


def _frontal_heights(fr: dict[str, np.ndarray]) -> dict[str, float]:
    """The frontal view's shared vertical features (``SHARED_Z``): their heights.

    Parameters
    ----------
    fr : dict of str to (2,) ndarray
        The frontal points (x, z) in the head frame (mm); its landmarks' names start with ``@``.

    Returns
    -------
    dict of str to float
        ``Sn``, ``mouth`` (the corners' mean) and ``chin`` (the outline's lowest point) -> z (mm), where given.
    """
    zf: dict[str, float] = {"Sn": float(fr["@Sn"][1])} if "@Sn" in fr else {}
    if "@Ch_R" in fr and "@Ch_L" in fr:
        zf["mouth"] = float((fr["@Ch_R"][1] + fr["@Ch_L"][1]) / 2)
    outline = [v for k, v in fr.items() if k.startswith("outline_")]
    if outline:
        zf["chin"] = float(min(v[1] for v in outline))
    return zf


def _align_profile(profile: Photo, zf: dict[str, float], pp: dict[str, np.ndarray]) -> _ProfileAlignment:
    """The profile's scale and height offset: its own scale reference, or else the line through the shared
    vertical features' rows and their frontal heights; the offset on the shared features either way.

    A feature that disagrees by more than ``SHARED_Z_OUTLIER_MM`` (a detector's chin) is dropped, once.

    Parameters
    ----------
    profile : Photo
        The profile photo (its ``mm_per_px`` when it has a reference).
    zf : dict of str to float
        The frontal view's shared features' heights (head frame, mm; ``_frontal_heights``).
    pp : dict of str to (2,) ndarray
        The profile's levelled landmarks (column, row) in px.

    Returns
    -------
    _ProfileAlignment
        The scale, the offset, and the kept features with their residuals.
    """
    pairs = [(zf[a], pp[b][1]) for a, b in SHARED_Z if a in zf and b in pp]
    if len(pairs) < 2:
        raise StageError("fit_photo_model", None, "the two photos share fewer than 2 vertical features")
    zfa, rows = np.array(pairs).T
    pair_names = [a for a, b in SHARED_Z if a in zf and b in pp]
    how = "its own reference"
    keep_z = np.ones(len(rows), bool)
    for _ in range(ALIGNMENT_ROUNDS):
        if profile.mm_per_px:
            sp = float(profile.mm_per_px)
            zo = float(np.mean(zfa[keep_z] + rows[keep_z] * sp))
        else:
            if keep_z.sum() < 2:
                break
            k, zo = _line_fit(rows[keep_z], zfa[keep_z])
            sp, how = -k, "the frontal photo (shared vertical features)"
            if not 0 < sp < PROFILE_MAX_MM_PER_PX:
                raise StageError("fit_photo_model", None, f"the profile's scale from the frontal is {sp:.3f} mm/px")
        resid = zfa - (zo - rows * sp)
        worst = int(np.argmax(np.abs(resid) * keep_z))
        if keep_z.sum() < 3 or abs(resid[worst]) <= SHARED_Z_OUTLIER_MM:
            break
        keep_z[worst] = False
        log.warning("the frontal and profile photos disagree on the %s's height by %.1f mm: left out of their "
                    "alignment", pair_names[worst], abs(resid[worst]))  # fmt: skip
    kept = [n for n, k in zip(pair_names, keep_z, strict=True) if k]
    return _ProfileAlignment(sp, zo, how, resid[keep_z], kept)


def _profile_yz(px: np.ndarray, sign: float, al: _ProfileAlignment) -> np.ndarray:
    """Profile pixels to the head frame's midline plane.

    Parameters
    ----------
    px : (..., 2) ndarray
        Levelled profile points (column, row) in px.
    sign : float
        1 where the face looks right in the image (anterior = +column), -1 where it looks left.
    al : _ProfileAlignment
        The profile's scale and height offset.

    Returns
    -------
    (N, 2) ndarray
        (y, z) in mm: y posterior, before the depth offset; z up.
    """
    sp, zo = al.mm_per_px, al.z0
    return np.column_stack([-sign * px[..., 0] * sp, zo - px[..., 1] * sp])


def _height_scale(
    profile: Photo, rough: _RoughScaling, prof: dict[str, np.ndarray], template: dict[str, np.ndarray]
) -> tuple[float, np.ndarray | None, str]:
    """The height scale s_z: the profile's landmarks' where the profile has its own scale reference and
    they span enough of the template's height, else the frontal points'.

    The profile's landmarks span glabella to menton (~120 mm, traced on the silhouette within 1.5 mm), the
    frontal points' eyes-to-mouth only half that, and a detector's points on it can be biased (MediaPipe's
    gave the template's own head 0.97 where its profile measured 0.999; the fitted skin 2.88 -> 1.78 mm).
    With the profile's scale the frontal points' height offset is refitted, and the profile moves with them.

    Parameters
    ----------
    profile : Photo
        The profile photo (its ``mm_per_px`` when it has a reference: a camera, a ruler).
    rough : _RoughScaling
        The frontal view's rough scaling.
    prof : dict of str to (2,) ndarray
        The profile's landmarks (y, z) in mm (``_profile_yz``).
    template : dict of str to (3,) ndarray
        Template landmark name -> position (head frame, mm).

    Returns
    -------
    sz : float
        The height scale (unitless).
    dz : (2,) ndarray or None
        The (0, z) shift (mm) of the frontal points and the profile with the profile's scale; None with the
        frontal points' (nothing moves).
    height_from : str
        Where the scale is from (the report's words).
    """
    pz = [n for n in prof if n in template]
    tz_p = np.array([template[n][2] for n in pz])
    if profile.mm_per_px and len(pz) >= PROFILE_SCALE_MIN_LANDMARKS and np.ptp(tz_p) >= PROFILE_SCALE_MIN_SPAN_MM:
        sz, _ = _line_fit(tz_p, np.array([prof[n][1] for n in pz]))
        dz = np.array([0.0, rough.z0 - float(np.mean(rough.mz[rough.keep] - sz * rough.tz[rough.keep]))])
        return sz, dz, f"the profile ({len(pz)} landmarks)"
    return rough.sz, None, "the frontal points"


def _depth_offset(
    prof: dict[str, np.ndarray], contour: np.ndarray, template: dict[str, np.ndarray], sy: float
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The profile placed in depth on the upper face's landmarks (as cephalometry references the cranial
    base): the lower face's shape is what varies most between patients (a prognathic chin would pull the
    whole profile forward). Every shared landmark where the upper face's are missing.

    Parameters
    ----------
    prof : dict of str to (2,) ndarray
        The profile's landmarks (y, z) in mm, before the depth offset.
    contour : (K, 2) ndarray
        The profile's front contour (y, z) in mm, before the depth offset.
    template : dict of str to (3,) ndarray
        Template landmark name -> position (head frame, mm).
    sy : float
        The depth scale (unitless).

    Returns
    -------
    prof : dict of str to (2,) ndarray
        The landmarks (y, z) in the head frame (mm).
    contour : (K, 2) ndarray
        The contour (y, z) in the head frame (mm).
    """
    pn = [n for n in UPPER_PROFILE if n in prof and n in template] or [n for n in prof if n in template]
    y0 = float(np.median([prof[n][0] - sy * template[n][1] for n in pn]))
    prof = {k: np.array([v[0] - y0, v[1]]) for k, v in prof.items()}
    contour = contour - np.array([y0, 0.0]) if len(contour) else contour
    return prof, contour


def _fusion_report(
    rough: _RoughScaling,
    al: _ProfileAlignment,
    sy: float,
    sz: float,
    height_from: str,
    roll: float,
    pitch: float,
) -> dict[str, Any]:
    """The fusion's report (``fuse``'s ``report``), rounded for run.json.

    Parameters
    ----------
    rough : _RoughScaling
        The frontal view's rough scaling.
    al : _ProfileAlignment
        The profile's scale and its alignment with the frontal view.
    sy, sz : float
        The depth and height scales (unitless).
    height_from : str
        Where the height scale is from.
    roll, pitch : float
        The head's roll on the frontal and pitch on the profile photo, undone (degrees).

    Returns
    -------
    dict
        The scales, where they are from, the frontal points kept and dropped, the alignment's residual
        (mm) and features, the roll and the pitch (degrees).
    """
    return {
        "scale": [round(rough.sx, 4), round(sy, 4), round(sz, 4)],
        "height_scale_from": height_from,
        "frontal_height_scale": round(rough.sz, 4),
        "frontal_fit_points": int(rough.keep.sum()),
        "frontal_dropped": rough.dropped,
        "profile_scale_from": al.how,
        "profile_mm_per_px": round(al.mm_per_px, 5),
        "vertical_alignment_residual_mm": round(float(np.sqrt((al.resid**2).mean())), 3),
        "vertical_alignment_features": al.features,
        "roll_deg": round(roll, 2),
        "pitch_deg": round(pitch, 2),
    }


def _pitch(pp: dict[str, np.ndarray], sign: float, template: dict[str, np.ndarray]) -> float | None:
    """The rotation (degrees) taking the profile's upper face (G', N', Prn, Sn; px) onto the template's,
    in (anterior, up) coordinates: a 2D Procrustes rotation; None with fewer than 3 points."""
    names = [n for n in UPPER_PROFILE if n in pp and n in template]
    if len(names) < 3:
        return None
    P = np.array([[sign * pp[n][0], -pp[n][1]] for n in names])
    Q = np.array([[-template[n][1], template[n][2]] for n in names])
    H = (P - P.mean(0)).T @ (Q - Q.mean(0))
    return float(np.degrees(np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])))


def _level_profile(
    profile: Photo, pp: dict[str, np.ndarray], sign: float, template: dict[str, np.ndarray]
) -> tuple[dict[str, np.ndarray], np.ndarray, float]:
    """The profile's landmarks and front contour (px) in a frame where its upper face lies as the
    template's does: the head's pitch (nodding) undone; (landmarks, contour, pitch in degrees).

    The contour is rotated about the image centre, and landmarks traced by curvature are named again on
    the rotated contour (the "most anterior" and "deepest" points depend on the direction), twice; given
    landmarks are rotated with it. The upper face only, as for the depth offset (the lower face is what
    varies between patients). A pitch over 25° (a wrong landmark, not a nod) is left alone.
    """
    from stages.photo.profile import name_contour

    front = np.asarray(profile.contours_px.get("front", np.zeros((0, 2))), float)
    h, w = profile.image.shape[:2]
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    traced = str(profile.provenance.get("landmarks", "")).startswith("curvature")
    total = 0.0
    for _ in range(2 if traced and len(front) else 1):
        ang = _pitch(pp, sign, template)
        if ang is None or abs(total + ang) > 25.0:
            if ang is not None:
                log.warning("the profile's upper face is %.0f° off the template's: pitch not corrected", total + ang)
            break
        if abs(ang) < 0.2:
            break
        total += ang
        R = _rotation(ang, sign)
        pp = {k: (np.asarray(v) - centre) @ R.T + centre for k, v in pp.items()}
        if len(front):
            front = (front - centre) @ R.T + centre
        if traced and len(front):
            px_mm = float(profile.mm_per_px or profile.provenance["traced_mm_per_px"])
            lm, _k, _c, missing = name_contour(front, sign > 0, px_mm, float(profile.provenance.get("sigma_mm", 3.0)))
            if not missing:
                pp = {**pp, **{k: np.asarray(v, float) for k, v in lm.items()}}
    return pp, front, total


def _rotation(angle_deg: float, sign: float) -> np.ndarray:
    """The (x, row) pixel rotation that turns the profile by ``angle_deg`` in (anterior, up) coordinates
    (anterior = sign x, up = -row); points rotate as (p - c) @ R.T + c about the image centre c."""
    t = np.radians(angle_deg)
    return np.array([[np.cos(t), sign * np.sin(t)], [-sign * np.sin(t), np.cos(t)]])


# ------------------------------------------------------------------------------- targets


def _outline_targets(skin: Mesh, outline: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The frontal outline as a silhouette: each point (x, z) moves the skin's extreme point on its side
    at its height in x (or, under the chin where the outline runs across, the lowest point at its x in z)."""
    from stages.mesh.query import MeshQuery

    q = MeshQuery(skin)
    v = skin.vertices_mm
    tgt, at = [], []
    front = v[v[:, 1] < np.percentile(v[:, 1], 60)]  # the face half: the ears and the back stay out
    for i, p in enumerate(outline):
        prev, nxt = outline[max(i - 1, 0)], outline[min(i + 1, len(outline) - 1)]
        steep = abs(nxt[1] - prev[1]) > abs(nxt[0] - prev[0])
        if steep:
            band = front[np.abs(front[:, 2] - p[1]) < 1.5]
            if not len(band):
                continue
            j = np.argmax(band[:, 0]) if p[0] > 0 else np.argmin(band[:, 0])
            cur = band[j]
            tgt.append([p[0], cur[1], cur[2]])
            at.append(cur)
        else:
            polys = q.section("x", float(p[0]), np.array([p[0] - 1, -200, -200.0]), np.array([p[0] + 1, 60, 0.0]))
            if not polys:
                continue
            P = np.vstack(polys)
            cur = P[np.argmin(P[:, 2])]
            tgt.append([cur[0], cur[1], p[1]])
            at.append(cur)
    return np.array(tgt).reshape(-1, 3), np.array(at).reshape(-1, 3)


def _depths(tl: dict[str, tuple[str, np.ndarray]], table: str, scale: float) -> dict[str, float]:
    """Bony landmark -> soft-tissue depth (mm) over it: the published table, or the template's own scaled."""
    if table == "template":
        return {b: float(np.linalg.norm(tl[s][1] - tl[b][1])) * scale for s, b in DEPTH_PAIRS if s in tl and b in tl}
    return dict(SOFT_TISSUE_DEPTHS_MM[table])


# ------------------------------------------------------------------------------------ stage


@stage(
    name="fit_photo_model",
    version="2",
    params=PhotoFitParams,
    consumes={"frontal": "photo_frontal", "profile": "photo_profile"},
    produces=("surfaces", "landmarks", "report.fit"),
    route="photos",
)
def fit_photo_model(
    frontal: Photo, profile: Photo, params: PhotoFitParams
) -> tuple[dict[str, Mesh], Landmarks, dict[str, Any]]:
    """The generic model fitted to a frontal and a profile photo (template head frame, mm).

    Parameters
    ----------
    frontal, profile : Photo
        The frontal photo with its feature points and the profile photo with its landmarks and contour.
    params : PhotoFitParams
        How the photos are fused and the model fitted.

    Returns
    -------
    surfaces : dict of str to Mesh
        The fitted skin and skull parts (head frame, mm).
    landmarks : Landmarks
        The profile's soft landmarks where measured, else the fitted template's (mm).
    report : dict
        The fusion, the global scale, the skull's and the skin's fits.
    """
    g, faces = _template()
    tl = {p.name: (p.source, np.asarray(p.position_mm)) for p in g.landmarks.points}
    tpos = {n: p for n, (_s, p) in tl.items()}
    fu = _fuse_views(frontal, profile, tpos, _features(g.surfaces["skin"], faces), params.frontal_outlier_mm)
    S = fu["scale"]
    # the template's frame, scaled (the assembly's muscles and regions scale with it)
    rep: dict[str, Any] = {
        "fusion": fu["report"],
        "global": Similarity(float(np.mean(S)), np.eye(3), np.zeros(3)).to_dict(),
    }
    glob = {part: Mesh(_scaled(m.vertices_mm, S), m.faces, name=part) for part, m in g.surfaces.items()}
    tl_s = {n: (src, _scaled(p, S)) for n, (src, p) in tl.items()}
    soft3 = {n: np.array([0.0, v[0], v[1]]) for n, v in fu["profile"].items() if n in tl}
    skull, rep["skull"] = _fit_skull_to_photos(glob, tl, tl_s, soft3, S, params)
    # skin: the scaled template, then the measured points
    skin0 = glob["skin"]
    cur, curf = g.landmark_positions({"skin": skin0}), _features(skin0, faces)
    T, rep["skin_first"] = _point_targets(fu["frontal"], fu["profile"], soft3, cur, curf)
    corr1 = _interpolator(T, params)
    skin1 = Mesh(skin0.vertices_mm + corr1(skin0.vertices_mm), skin0.faces, name="skin")
    # pass 2: contours (profile, outline) on the corrected skin, the points held
    T2, how_prof, how_out = _contour_targets(T, corr1, skin1, fu, params)
    corr2 = _interpolator(T2, params, second=True)
    v2 = skin1.vertices_mm + corr2(skin1.vertices_mm)
    rep["skin"] = {
        "method": params.skin_method,
        "targets": {k: T2.kind.count(k) for k in dict.fromkeys(T2.kind)},
        "profile": how_prof,
        "outline": how_out,
    }
    surfaces = {"skin": Mesh(v2, skin0.faces, name="skin"), **skull}
    # the landmarks on the fitted template (its faces index the template's skin, not its subdivision)
    moved_l = g.landmark_positions(surfaces)
    if params.skin_subdivide:
        surfaces["skin"] = _fine_skin(g.surfaces["skin"], params.skin_subdivide, S, corr1, corr2)
    rep["skin_faces"] = surfaces["skin"].n_faces
    log.info(
        "photo fit: scale %s; skin %s (%s); skull %s; profile %s; outline %s",
        rep["fusion"]["scale"], params.skin_method, rep["skin"]["targets"], params.skull_method, how_prof, how_out,
    )  # fmt: skip
    return surfaces, _fitted_landmarks(tl, soft3, moved_l), rep


def _template() -> tuple[GenericModel, dict[str, tuple[int, tuple[float, float, float]]]]:
    """The generic model and its skin's frontal feature points.

    Returns
    -------
    model : GenericModel
        The generic model (template head frame, mm).
    faces : dict of str to (int, (3,) tuple)
        Frontal feature point name -> (face index, barycentric coordinates) on the template skin.
    """
    from stages.model.generic import frontal_point_faces, load_generic

    g = load_generic()
    faces = frontal_point_faces()
    if not faces:
        raise StageError("fit_photo_model", None, "the generic model has no frontal_points.json: rebuild it")
    return g, faces


def _features(skin: Mesh, faces: dict[str, tuple[int, tuple[float, float, float]]]) -> dict[str, np.ndarray]:
    """The frontal feature points on a copy of the template skin (same faces).

    Parameters
    ----------
    skin : Mesh
        The template skin, or a deformed copy of it (mm).
    faces : dict of str to (int, (3,) tuple)
        Name -> (face index, barycentric coordinates).

    Returns
    -------
    dict of str to (3,) ndarray
        Name -> position on ``skin`` (mm).
    """
    return {n: np.asarray(b) @ skin.vertices_mm[skin.faces[f]] for n, (f, b) in faces.items()}


def _scaled(p: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Points ``p`` (..., 3) in mm scaled about the head frame's origin by ``S`` (3,) (s_x, s_y, s_z)."""
    return np.asarray(p, float) * S


def _fuse_views(
    frontal: Photo,
    profile: Photo,
    template: dict[str, np.ndarray],
    template_features: dict[str, np.ndarray],
    outlier_mm: float,
) -> dict[str, Any]:
    """``fuse``, then, with a frontal camera, once more with each frontal point's depth from the first
    fusion's scale (perspective).

    Parameters
    ----------
    frontal, profile : Photo
        The two photos.
    template, template_features : dict of str to (3,) ndarray
        The template's landmarks and frontal feature points (head frame, mm).
    outlier_mm : float
        The frontal points' rejection distance (mm).

    Returns
    -------
    dict
        ``fuse``'s result.
    """
    fu = fuse(frontal, profile, template, template_features, outlier_mm=outlier_mm)
    if frontal.camera:
        depth = _perspective_depths(template, template_features, fu["scale"][1])
        fu = fuse(frontal, profile, template, template_features, depth, outlier_mm, fu["levelled"])
    return fu


def _perspective_depths(
    template: dict[str, np.ndarray], template_features: dict[str, np.ndarray], sy: float
) -> dict[str, float]:
    """Each frontal point's depth behind the eyes' plane, the template's scaled in depth.

    Parameters
    ----------
    template, template_features : dict of str to (3,) ndarray
        The template's landmarks (``PERSPECTIVE_LANDMARKS`` among them) and frontal feature points (mm).
    sy : float
        The depth scale (unitless).

    Returns
    -------
    dict of str to float
        Frontal point or landmark name -> depth (mm, posterior positive) behind the eye points' mean.
    """
    eye = float(np.mean([p[1] for n, p in template_features.items() if n.startswith("eye_")])) * sy
    depth = {n: float(p[1] * sy - eye) for n, p in template_features.items()}
    for n in PERSPECTIVE_LANDMARKS:
        depth[n] = float(template[n][1] * sy - eye)
    return depth


def _fit_skull_to_photos(
    glob: dict[str, Mesh],
    tl: dict[str, tuple[str, np.ndarray]],
    tl_s: dict[str, tuple[str, np.ndarray]],
    soft3: dict[str, np.ndarray],
    S: np.ndarray,
    params: PhotoFitParams,
) -> tuple[dict[str, Mesh], dict[str, Any]]:
    """The skull: the scaled template's, or (``depths``) fitted to bony landmarks placed by soft-tissue depth.

    Parameters
    ----------
    glob : dict of str to Mesh
        The template's surfaces scaled by ``S`` (mm).
    tl, tl_s : dict of str to (str, (3,) ndarray)
        Template landmark name -> (source surface, position), unscaled and scaled (mm).
    soft3 : dict of str to (3,) ndarray
        The profile's landmarks on the midline, (0, y, z) in mm.
    S : (3,) ndarray
        The scales (s_x, s_y, s_z).
    params : PhotoFitParams
        ``skull_method``, ``depth_table``, ``tps_smoothing``.

    Returns
    -------
    skull : dict of str to Mesh
        The skull parts (mm).
    report : dict
        How they were fitted.
    """
    bony: dict[str, np.ndarray] = {n: p for n, (src, p) in tl_s.items() if src != "skin"}
    placed: list[str] = []
    rep_depth: dict[str, Any] = {}
    if params.skull_method == "depths":
        bony, placed, rep_depth = _place_by_depth(tl, tl_s, soft3, bony, params.depth_table, float(np.mean(S)))
    try:
        if placed:
            bony_all, _ = symmetric_completion(bony)
            sk = fit_skull(glob, tl_s, bony_all, "tps", params.tps_smoothing)
            return sk.surfaces, {**sk.report, "placed_by_depth": placed, "depth_table": params.depth_table, **rep_depth}
        return {k: v for k, v in glob.items() if k != "skin"}, {"method": "scaling", "scale": S.round(4).tolist()}
    except ValueError as exc:
        raise StageError("fit_photo_model", None, str(exc)) from None


def _place_by_depth(
    tl: dict[str, tuple[str, np.ndarray]],
    tl_s: dict[str, tuple[str, np.ndarray]],
    soft3: dict[str, np.ndarray],
    bony: dict[str, np.ndarray],
    table: str,
    scale: float,
) -> tuple[dict[str, np.ndarray], list[str], dict[str, Any]]:
    """The bony landmarks under the measured midline soft landmarks, a soft-tissue depth behind them along
    the scaled template's skin-to-bone direction; the mandible's taken, the upper skull's reported.

    The upper skull keeps the rough scaling, which places it on the face's eyes, nose and mouth: the
    midline points G, N, A alone cannot bend the vault and the base, which the photos do not see, and
    moving it as one by them is worse on every phantom variant (docs/validation.md); their disagreement
    with it is reported. The mandible, whose position varies most between patients, is fitted as its own
    part to its points placed by depth (B, Pog, Gn, Me), its condyles and gonia where the scaling put them.

    Parameters
    ----------
    tl, tl_s : dict of str to (str, (3,) ndarray)
        Template landmark name -> (source surface, position), unscaled and scaled (mm).
    soft3 : dict of str to (3,) ndarray
        The profile's landmarks on the midline, (0, y, z) in mm.
    bony : dict of str to (3,) ndarray
        The scaled template's bony landmarks (mm).
    table : str
        The depth table (``PhotoFitParams.depth_table``).
    scale : float
        The mean scale, for the template's own depths (unitless).

    Returns
    -------
    bony : dict of str to (3,) ndarray
        The bony landmarks, the mandible's placed by depth (mm).
    placed : list of str
        The landmarks placed, sorted.
    report : dict
        ``upper_depth_vs_scaling_mm``: the upper skull's placed points' distance to the scaled ones (mm).
    """
    depth = _depths(tl, table, scale)
    at_depth = {}
    for s_name, b_name in DEPTH_PAIRS:
        if s_name in soft3 and b_name in depth and b_name in tl_s:
            u = tl_s[s_name][1] - tl_s[b_name][1]
            u /= max(np.linalg.norm(u), MIN_DEPTH_DIRECTION_MM)
            at_depth[b_name] = soft3[s_name] - depth[b_name] * u
    bony = dict(bony)
    upper_gap = {}
    for n, p in at_depth.items():
        if bone_group(tl[n][0]) == "lower":
            bony[n] = p
        else:
            upper_gap[n] = round(float(np.linalg.norm(p - bony[n])), 2)
    placed = sorted(n for n in at_depth if n not in upper_gap)
    return bony, placed, {"upper_depth_vs_scaling_mm": upper_gap}


def _point_targets(
    frontal: dict[str, np.ndarray],
    profile: dict[str, np.ndarray],
    soft3: dict[str, np.ndarray],
    cur: dict[str, np.ndarray],
    curf: dict[str, np.ndarray],
) -> tuple[SkinTargets, dict[str, Any]]:
    """The first pass's targets: the tied frontal points in (x, z), the profile landmarks in (y, z).

    Parameters
    ----------
    frontal : dict of str to (2,) ndarray
        The fused frontal points (x, z) in mm.
    profile : dict of str to (2,) ndarray
        The fused profile landmarks (y, z) in mm.
    soft3 : dict of str to (3,) ndarray
        The profile's landmarks on the midline, (0, y, z) in mm.
    cur, curf : dict of str to (3,) ndarray
        The scaled template skin's landmarks and frontal feature points (mm).

    Returns
    -------
    targets : SkinTargets
        The targets (mm).
    report : dict
        ``frontal``: how many frontal points; ``profile``: which landmarks.
    """
    T = SkinTargets.empty()
    fn = [n for n in _tied(frontal) if n in curf]
    if fn:
        T = T.extend(
            np.array([[frontal[n][0], curf[n][1], frontal[n][1]] for n in fn]), np.array([curf[n] for n in fn]),
            [True, False, True], "frontal points",
        )  # fmt: skip
    pn = [n for n in profile if n in cur]
    if pn:
        T = T.extend(
            np.array([soft3[n] for n in pn]), np.array([cur[n] for n in pn]), [False, True, True], "profile landmarks"
        )
    return T, {"frontal": len(fn), "profile": pn}


def _contour_targets(
    T: SkinTargets, corr1: Any, skin1: Mesh, fu: dict[str, Any], params: PhotoFitParams
) -> tuple[SkinTargets, str, str]:
    """The second pass's targets: the first pass's points held, the profile contour and the frontal outline.

    Parameters
    ----------
    T : SkinTargets
        The first pass's targets (mm).
    corr1 : callable
        The first pass's correction, (N, 3) mm -> (N, 3) mm.
    skin1 : Mesh
        The skin after the first pass (mm).
    fu : dict
        ``fuse``'s result.
    params : PhotoFitParams
        ``profile_contour``, ``profile_step_mm``, ``outline``, ``outline_outlier_mm``.

    Returns
    -------
    targets : SkinTargets
        The targets (mm).
    how_prof, how_out : str
        How the profile contour and the outline were used ("off" where not).
    """
    T2 = SkinTargets.empty()
    if len(T.points):
        held = T.points.copy()
        moved = T.template + corr1(T.template)
        T2 = T2.extend(held, np.where(T.mask, moved, held), T.mask, "points (held)")
    how_prof, how_out = "off", "off"
    if params.profile_contour and len(fu["contour"]):
        T2, how_prof = _profile_contour_targets(T2, skin1, fu["contour"], fu["profile"], params.profile_step_mm)
    if params.outline:
        T2, how_out = _outline_silhouette_targets(T2, skin1, fu["frontal"], params.outline_outlier_mm)
    return T2, how_prof, how_out


def _profile_contour_targets(
    T2: SkinTargets, skin: Mesh, contour: np.ndarray, prof: dict[str, np.ndarray], step_mm: float
) -> tuple[SkinTargets, str]:
    """The profile contour between its top (G' or N') and bottom (Me' or Pog') landmarks as midline targets.

    Parameters
    ----------
    T2 : SkinTargets
        The targets so far (mm).
    skin : Mesh
        The skin the targets' current positions are found on (mm).
    contour : (K, 2) ndarray
        The fused profile contour (y, z) in mm.
    prof : dict of str to (2,) ndarray
        The fused profile landmarks (y, z) in mm.
    step_mm : float
        The control points' spacing along the contour (mm).

    Returns
    -------
    targets : SkinTargets
        ``T2`` with the contour's targets.
    how : str
        How the contour was used ("off" where it was not).
    """
    top = prof.get("G'", prof.get("N'"))
    bottom = prof.get("Me'", prof.get("Pog'"))
    if top is None or bottom is None:
        return T2, "off"
    c = contour
    sel = c[(c[:, 1] <= top[1] + PROFILE_CONTOUR_MARGIN_MM) & (c[:, 1] >= bottom[1] - PROFILE_CONTOUR_MARGIN_MM)]
    if len(sel) < PROFILE_CONTOUR_MIN_POINTS:
        return T2, "off"
    yz_q = resample_polyline(sel, step=step_mm)
    q = np.column_stack([np.zeros(len(yz_q)), yz_q])
    tq, aq, how = midline_targets(skin, q)
    if len(tq):
        T2 = T2.extend(tq, aq, [False, True, True], "profile contour")
    return T2, "profile contour" + how


def _outline_silhouette_targets(
    T2: SkinTargets, skin: Mesh, frontal: dict[str, np.ndarray], outlier_mm: float
) -> tuple[SkinTargets, str]:
    """The frontal outline as silhouette targets, those off the fitted face by more than ``outlier_mm`` dropped.

    Parameters
    ----------
    T2 : SkinTargets
        The targets so far (mm).
    skin : Mesh
        The skin after the first pass (mm).
    frontal : dict of str to (2,) ndarray
        The fused frontal points (x, z) in mm; the outline's named ``outline_*``.
    outlier_mm : float
        The rejection distance (mm).

    Returns
    -------
    targets : SkinTargets
        ``T2`` with the outline's targets.
    how : str
        How the outline was used ("off" with too few points).
    """
    ol = [frontal[k] for k in sorted(frontal) if k.startswith("outline_")]
    if len(ol) < OUTLINE_MIN_POINTS:
        return T2, "off"
    tq, aq = _outline_targets(skin, ol)
    far = np.linalg.norm(tq - aq, axis=1) > outlier_mm
    if len(tq) and not far.all():
        T2 = T2.extend(tq[~far], aq[~far], np.abs(tq - aq)[~far] > MOVED_MM, "frontal outline")
    if far.any():
        log.warning("frontal outline: %d of %d points off the fitted face by > %.0f mm, not used",
                    int(far.sum()), len(far), outlier_mm)  # fmt: skip
    return T2, f"{int((~far).sum())} silhouette points ({int(far.sum())} dropped)"


def _fine_skin(skin_t: Mesh, levels: int, S: np.ndarray, corr1: Any, corr2: Any) -> Mesh:
    """The template skin subdivided, then scaled and corrected as the coarse skin was.

    Parameters
    ----------
    skin_t : Mesh
        The template skin (mm).
    levels : int
        Linear subdivisions.
    S : (3,) ndarray
        The scales (s_x, s_y, s_z).
    corr1, corr2 : callable
        The two passes' corrections, (N, 3) mm -> (N, 3) mm.

    Returns
    -------
    Mesh
        The fitted fine skin (head frame, mm).
    """
    fine = subdivide(skin_t, levels)
    v = _scaled(fine.vertices_mm, S)
    v = v + corr1(v)
    v = v + corr2(v)
    return Mesh(v, fine.faces, name="skin")


def _fitted_landmarks(
    tl: dict[str, tuple[str, np.ndarray]], soft3: dict[str, np.ndarray], moved: dict[str, np.ndarray]
) -> Landmarks:
    """The model's landmarks: the profile's measured soft landmarks, else the fitted template's.

    Parameters
    ----------
    tl : dict of str to (str, (3,) ndarray)
        The template's landmarks, in their order.
    soft3 : dict of str to (3,) ndarray
        The profile's landmarks on the midline, (0, y, z) in mm.
    moved : dict of str to (3,) ndarray
        The landmarks on the fitted template's surfaces (mm).

    Returns
    -------
    Landmarks
        The landmarks (head frame, mm) with their source and confidence.
    """
    pts = []
    for n in tl:
        if n in soft3:
            xyz, source, confidence = soft3[n], "profile photo", PROFILE_LANDMARK_CONFIDENCE
        elif n in moved:
            xyz, source, confidence = moved[n], "template (fitted to photos)", TEMPLATE_LANDMARK_CONFIDENCE
        else:
            continue
        pts.append(Landmark(n, tuple(float(a) for a in xyz), source, confidence))
    return Landmarks(tuple(pts))


def _interpolator(T: SkinTargets, params: PhotoFitParams, second: bool = False) -> Any:
    if not len(T.points):
        return lambda p: np.zeros_like(np.asarray(p, float).reshape(-1, 3))
    res = np.where(T.mask, T.points - T.template, 0.0)
    if params.skin_method == "linear":
        return linear_interpolation(T.template, res, T.mask, params.linear_radius_mm * (0.6 if second else 1.0))
    from stages.ceph.fit import gaussian_correction

    sigma = params.skin_rbf_sigma_mm * (0.5 if second else 1.0)
    return gaussian_correction(T.template, res, T.mask, sigma, 0.1 if second else 1e-3)

"""The model checks itself: sizes, shapes, pieces, midline and symmetry, landmarks on their tissue.

Every route ends in this stage (``check_model``). Each check compares one measured figure of the
model with a limit and gives ``pass``, ``warn`` or ``fail`` (``skip`` when the figure cannot be
measured, e.g. a skull cut by the field of view), with the reason for the limit. The model's
status is the worst of its checks; ``model.json`` records them (``qc``), the console shows the ones
that did not pass, ``report.html`` opens with them, and a model that fails is still written (to be
inspected) but the run ends with exit code 6 (docs/cli.md).

The checks and where their limits come from:

* **pieces**: the skin is one closed surface (a second piece is an object that is not the patient,
  or a broken surface); the mandible one bone (two rami when the field of view cuts its body; else
  two: a fracture or a split; more: fragments of something else), apart from the skull's bone but
  at the condyles (a mandible sharing a face with the maxilla was cut out of it).
* **head scale**: the template (an average adult head) scaled to the patient. Adult head length
  and breadth vary with a standard deviation of about 4 % of their mean (Farkas, *Anthropometry of
  the Head and Face*, 1994), so ±15 % is about four standard deviations; beyond ±30 % the object is
  not an adult head (a plastic insert fitted by a template shrunk to 0.35).
* **cranial length and breadth**: the cranium's extent along the fitted head frame's front-back and
  left-right axes, against Howells's worldwide adult series (*Cranial Variation in Man*, 1973:
  maximum cranial length GOL about 178–186 mm, SD 6–7; maximum breadth XCB about 137–140 mm,
  SD 5–6): ``pass`` within about three standard deviations of the pooled mean, ``fail`` beyond
  about six.
* **mandible**: when the field of view holds the template's mandible but the model has none, the
  mandible was not separated (it is in the cranium); a mandible must reach up to the condyles
  on both sides (the template's condyles, placed by the fit, are the second cue: a slab cut at the
  bite is not a mandible) and span both sides of the midline (the rami).
* **template fit per part**: the mean distance after each part's own similarity; the template and
  the patient differ by a few millimetres on real anatomy, a wrong part by much more.
* **midline**: midline landmarks of the skull base and upper face lie on the mid-sagittal plane of
  the template fit (an independent estimate: the whole head's surfaces, not the landmarks); 3 mm is
  the accuracy asked of a landmark, beyond 8 mm a landmark is on another feature. Lower-face points
  follow a real asymmetry (a deviated chin is a reason for surgery): they warn, never fail.
* **bilateral symmetry**: each left landmark against its right partner mirrored in that plane;
  cranial pairs (porion, orbitale, zygion) fail beyond 15 mm, jaw and soft pairs only warn.
* **landmarks on their tissue** (with a CT): a bony landmark has bone (the segmentation's bone
  threshold) within 2 mm, sella (the centre of the pituitary fossa) is not in air, a soft landmark
  has air and tissue within 2 mm (it is on the skin).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any, Literal

import numpy as np
import SimpleITK as sitk
from pydantic import Field
from scipy.spatial import cKDTree

from pipeline.data import HeadModel, LabelMap, Landmarks, Volume, image_view_zyx
from pipeline.stage import Params, stage
from stages.ct.arrays import lps_to_index
from stages.mesh.topology import component_labels
from stages.model.landmarks import RULES
from stages.model.register import Similarity

__all__ = ["Check", "CheckParams", "check_model", "lowered_class", "qc_status", "run_checks"]

log = logging.getLogger("headmodel.stages.model.qc")

Status = Literal["pass", "warn", "fail", "skip"]

_ORDER = {"skip": 0, "pass": 1, "warn": 2, "fail": 3}
_CLASSES = ("low", "medium-low", "medium", "medium-high", "high")

#: Howells's adult means (mm) pooled over sexes and series, and the SD used for the ranges
CRANIAL_LENGTH_MM = (182.0, 7.0)
CRANIAL_BREADTH_MM = (138.0, 6.0)
#: pass within this many SDs of the mean, fail beyond the second
CRANIAL_PASS_SD, CRANIAL_FAIL_SD = 3.0, 6.0

#: midline landmarks of the skull base and upper face (fail when far off the plane) and of the lower face
#: (a real asymmetry moves them: warn only)
UPPER_MIDLINE = ("S", "N", "G", "Op", "ANS", "PNS", "A", "G'", "N'", "Prn", "Sn", "V'")
#: bilateral pairs of the cranium, whose asymmetry beyond the limit is an error of the model
CRANIAL_PAIRS = ("Po", "Or", "Zy")
#: landmarks whose point is not on bone: sella is the centre of the pituitary fossa
FOSSA_CENTRES = ("S",)
#: HU below which a voxel is air (the lungs' and sinuses' air reads -1000 to -900; partial volume raises
#: the air next to the skin)
AIR_HU = -400
#: the skin's surface is the 50 % point between air and skin (segment_ct's skin threshold): a landmark on
#: the skin has voxels on both sides of it within the probe
SKIN_LEVEL_HU = -500
#: more than this fraction of the soft landmarks off the skin (and at least SKIN_MIN_OFF of them) is a skin
#: surface that is not the skin (cut into the face, or around an object)
SKIN_OFF_FAIL_FRACTION = 0.2
SKIN_MIN_OFF = 3
#: a mandible's rami lie this far (mm, template frame at unit scale) from the midline; the dental arch does not
RAMUS_LATERAL_MM = 35.0
#: a side counts as having a ramus when this fraction of the mandible's vertices lie beyond RAMUS_LATERAL_MM
RAMUS_MIN_FRACTION = 0.05
#: the template's mandible away from its other bones (farther than MANDIBLE_APART_MM: the rami, the body)
#: must be this much in the field of view for a missing mandible to be judged
MANDIBLE_APART_MM = 5.0
MANDIBLE_MIN_IN_VIEW = 0.1
#: a model without a mandible fails when bone lies (within MANDIBLE_BONE_NEAR_MM) at this fraction of that
#: part in view: the bone is a mandible left in the cranium
MANDIBLE_BONE_FRACTION = 0.5
MANDIBLE_BONE_NEAR_MM = 4.0
#: the mandible's surface within this of the cranium, maxilla or upper teeth (mm) is an interface with them;
#: across the joint spaces a correct split leaves 1-3 % of it there (phantom 0.7 %, a real CT 2.9 %), a
#: slab cut out of the maxilla its whole upper face
MANDIBLE_CONTACT_MM = 2.0
MANDIBLE_CONTACT_PASS, MANDIBLE_CONTACT_FAIL = 0.1, 0.2
#: the median skin-to-bone distance below which the model has no soft tissue (mm; adults: scalp 5-7,
#: face 3-15)
SOFT_TISSUE_MIN_MM = 2.0
#: a measurement touching the field of view's border within this many voxels is cut by it
FOV_MARGIN_VOXELS = 2.0


class CheckParams(Params):
    """Limits of the model's checks (module docstring: where each comes from)."""

    enabled: bool = Field(
        True, description="Run the checks (off: model.json records none and the run cannot fail them)."
    )
    scale_pass: tuple[float, float] = Field(
        (0.85, 1.18), description="The template's scale to the patient that passes (about four SDs of adult head size)."
    )
    scale_fail: tuple[float, float] = Field(
        (0.7, 1.4), description="The template's scale beyond which the object is not an adult head (fail)."
    )
    midline_pass_mm: float = Field(
        3.0, gt=0, description="Distance of a midline landmark to the mid-sagittal plane that passes (mm)."
    )
    midline_fail_mm: float = Field(
        8.0, gt=0, description="Distance of an upper-face midline landmark beyond which it fails (mm)."
    )
    pair_pass_mm: float = Field(
        8.0, gt=0, description="A left landmark's distance to its mirrored right partner that passes (mm)."
    )
    pair_fail_mm: float = Field(15.0, gt=0, description="The same distance beyond which a cranial pair fails (mm).")
    fit_pass_mm: float = Field(
        4.0, gt=0, description="A part's mean distance to the template after its own similarity that passes (mm)."
    )
    fit_fail_mm: float = Field(
        7.0, gt=0, description="The same distance beyond which the part is not the template's part (mm)."
    )
    condyle_pass_mm: float = Field(
        12.0, gt=0, description="Height of the mandible's top below the template's condyles that passes (mm)."
    )
    condyle_fail_mm: float = Field(
        20.0,
        gt=0,
        description="The same height beyond which the part is not a mandible (mm; an open mouth lowers the "
        "condyles about 10 mm).",
    )
    probe_mm: float = Field(
        2.0, gt=0, description="Radius around a landmark in which its tissue is looked for in the CT (mm)."
    )


@dataclass(frozen=True)
class Check:
    """One check: its name, the figure measured, the limit, the status and why the limit."""

    name: str
    value: Any
    limit: str
    status: Status
    why: str

    def to_dict(self) -> dict[str, Any]:
        """The check as JSON-ready data (``model.json``'s ``qc.checks``)."""
        return asdict(self)


def _grade(value: float, pass_max: float, fail_above: float | None) -> Status:
    if value <= pass_max:
        return "pass"
    return "fail" if fail_above is not None and value > fail_above else "warn"


def qc_status(checks: list[Check] | list[dict[str, Any]]) -> str:
    """The worst status of the checks (``pass`` when none ran).

    Parameters
    ----------
    checks : list of Check or of dict
        The checks (or their ``to_dict()``).

    Returns
    -------
    str
        ``pass``, ``warn`` or ``fail``.

    Examples
    --------
    >>> qc_status([Check("a", 1, "<= 2", "pass", ""), Check("b", 3, "<= 2", "warn", "")])
    'warn'
    """
    worst = "pass"
    for c in checks:
        s = c["status"] if isinstance(c, dict) else c.status
        if _ORDER[s] > _ORDER[worst]:
            worst = s
    return worst


def lowered_class(accuracy_class: str, n_failed: int) -> str:
    """The accuracy class lowered by one step per failed check (``low`` at the least).

    Parameters
    ----------
    accuracy_class : str
        The route's accuracy class.
    n_failed : int
        The number of failed checks.

    Returns
    -------
    str
        The class the model may claim.

    Examples
    --------
    >>> lowered_class("high", 2)
    'medium'
    """
    if accuracy_class not in _CLASSES:
        return accuracy_class
    return _CLASSES[max(0, _CLASSES.index(accuracy_class) - n_failed)]


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class _Frame:
    """The template fit's head frame in the patient's LPS frame: the template's axes and origin."""

    fit: Similarity

    def to_template(self, p: np.ndarray) -> np.ndarray:
        """Patient points (N, 3) into the template frame at unit scale (x left, y back, z up; mm)."""
        return self.fit.inverse().apply(np.asarray(p, float).reshape(-1, 3))

    def msp_distance_mm(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (patient mm) of points to the mid-sagittal plane (the template's x = 0)."""
        return self.to_template(p)[:, 0] * self.fit.scale


class _Fov:
    """The CT's field of view: which points lie in it and how near its border."""

    def __init__(self, image: sitk.Image):
        self.image = image
        self.size = np.array(image.GetSize(), float)

    def index(self, p: np.ndarray) -> np.ndarray:
        """Continuous (x, y, z) voxel indices of LPS points (N, 3)."""
        return lps_to_index(self.image, np.asarray(p, float).reshape(-1, 3))

    def inside(self, p: np.ndarray, margin: float = 0.0) -> np.ndarray:
        i = self.index(p)
        return np.all((i >= margin) & (i <= self.size - 1 - margin), axis=1)


def _probe(volume: Volume, fov: _Fov, p_lps: np.ndarray, radius_mm: float) -> tuple[float, float] | None:
    """Min and max HU within ``radius_mm`` of a point (None outside the volume; ``fov`` is the volume's)."""
    img = volume.image
    c = fov.index(p_lps)[0]
    if not fov.inside(p_lps)[0]:
        return None
    sp = np.array(img.GetSpacing())
    r = np.ceil(radius_mm / sp).astype(int)
    lo = np.maximum(np.floor(c).astype(int) - r, 0)
    hi = np.minimum(np.ceil(c).astype(int) + r, fov.size.astype(int) - 1)
    a = image_view_zyx(img)[lo[2] : hi[2] + 1, lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
    zz, yy, xx = np.meshgrid(*(np.arange(lo[k], hi[k] + 1) for k in (2, 1, 0)), indexing="ij")
    d2 = sum(((g - c[k]) * sp[k]) ** 2 for k, g in ((0, xx), (1, yy), (2, zz)))
    near = a[d2 <= radius_mm**2]
    if near.size == 0:
        near = a.reshape(-1)
    return float(near.min()), float(near.max())


# --------------------------------------------------------------------------- the checks


def _cut_pieces(mesh: Any, fov: _Fov | None) -> tuple[int, int]:
    """A surface's pieces, and how many of them the field of view cuts (they reach its border)."""
    n, lab = component_labels(mesh.faces, len(mesh.vertices_mm))
    if fov is None:
        return int(n), 0
    at_edge = ~fov.inside(mesh.vertices_mm, FOV_MARGIN_VOXELS)
    return int(n), len(np.unique(lab[at_edge]))


def _piece_checks(model: HeadModel, fov: _Fov | None) -> list[Check]:
    n = _cut_pieces(model.skin, None)[0]
    out = [
        Check(
            "skin pieces",
            n,
            "1",
            "pass" if n == 1 else "fail",
            "the skin is one closed surface; another piece is an object that is not the patient, or a broken surface",
        )
    ]
    if "mandible" in model.skull:
        n, cut = _cut_pieces(model.skull["mandible"], fov)
        rami = n == 2 and cut == 2
        out.append(
            Check(
                "mandible pieces",
                n,
                "1; 2 when the field of view cuts both (the rami); 2 otherwise warns",
                "pass" if n == 1 or rami else ("warn" if n == 2 else "fail"),
                "the mandible is one bone (its two rami when the field of view cuts its body); two pieces are a "
                "fracture or a split, more are fragments of something else",
            )
        )
        others = [model.skull[k].vertices_mm for k in ("cranium", "maxilla", "teeth_upper") if k in model.skull]
        if others:
            d = cKDTree(np.concatenate(others)).query(model.skull["mandible"].vertices_mm)[0]
            frac = float(np.mean(d <= MANDIBLE_CONTACT_MM))
            out.append(
                Check(
                    "mandible apart from the skull",
                    round(frac, 3),
                    f"≤ {MANDIBLE_CONTACT_PASS} of its surface within {MANDIBLE_CONTACT_MM} mm of the cranium, "
                    f"maxilla or upper teeth (fail > {MANDIBLE_CONTACT_FAIL})",
                    _grade(frac, MANDIBLE_CONTACT_PASS, MANDIBLE_CONTACT_FAIL),
                    "the mandible meets the skull only at its condyles (across the joint spaces): a mandible that "
                    "shares a face with the skull's bone was cut out of it (a slab of the maxilla at the bite)",
                )
            )
    return out


def _soft_tissue_check(model: HeadModel, fov: _Fov | None) -> list[Check]:
    """The skin's median distance to the bone: a head has 3-15 mm of soft tissue over its skull; a dry
    skull or a bone phantom has none, and its 'skin' is the bone's surface."""
    bone = [m.vertices_mm for k, m in model.skull.items() if k in ("cranium", "maxilla", "mandible", "skull")]
    if not bone:
        return []
    skin = model.skin.vertices_mm
    if fov is not None:
        skin = skin[fov.inside(skin, FOV_MARGIN_VOXELS)]  # the caps that close the skin at the cut apart
    if not len(skin):
        return []
    d = float(np.median(cKDTree(np.concatenate(bone)).query(skin)[0]))
    return [
        Check(
            "soft tissue",
            round(d, 1),
            f"median skin-to-bone distance ≥ {SOFT_TISSUE_MIN_MM} mm (warns below)",
            "pass" if d >= SOFT_TISSUE_MIN_MM else "warn",
            "a head has 3-15 mm of soft tissue over its skull (scalp 5-7 mm); none is a dry skull or a bone "
            "phantom: its skin is the bone's, and no expression or surgery of the face can be simulated on it",
        )
    ]


def _scale_check(fit: Similarity, p: CheckParams) -> Check:
    s = fit.scale
    lo, hi = p.scale_pass
    flo, fhi = p.scale_fail
    status: Status = "pass" if lo <= s <= hi else ("fail" if s < flo or s > fhi else "warn")
    return Check(
        "head scale",
        round(s, 3),
        f"{lo}–{hi} (fail outside {flo}–{fhi})",
        status,
        "the template is an average adult head; adult head sizes vary by about 4 % (one SD), an object scaled "
        "far beyond that is not an adult head",
    )


def _cranial_checks(model: HeadModel, frame: _Frame, fov: _Fov | None) -> list[Check]:
    if "cranium" not in model.skull:
        return []
    v = model.skull["cranium"].vertices_mm
    t = frame.to_template(v) * frame.fit.scale  # patient mm along the template's axes
    out = []
    for name, axis, (mean, sd), why in (
        ("cranial length", 1, CRANIAL_LENGTH_MM, "maximum cranial length of adults (Howells: GOL 178–186 mm, SD 6–7)"),
        (
            "cranial breadth",
            0,
            CRANIAL_BREADTH_MM,
            "maximum cranial breadth of adults (Howells: XCB 137–140 mm, SD 5–6)",
        ),
    ):
        lo_i, hi_i = int(np.argmin(t[:, axis])), int(np.argmax(t[:, axis]))
        value = round(float(t[hi_i, axis] - t[lo_i, axis]), 1)
        limit = f"{mean - CRANIAL_PASS_SD * sd:.0f}–{mean + CRANIAL_PASS_SD * sd:.0f} mm"
        if fov is not None and not fov.inside(v[[lo_i, hi_i]], FOV_MARGIN_VOXELS).all():
            out.append(Check(name, value, limit, "skip", "the cranium is cut by the field of view along this axis"))
            continue
        dev = abs(value - mean) / sd
        status: Status = "pass" if dev <= CRANIAL_PASS_SD else ("fail" if dev > CRANIAL_FAIL_SD else "warn")
        out.append(Check(name, value, limit, status, why))
    return out


@lru_cache(maxsize=1)
def _template_jaw() -> tuple[np.ndarray, np.ndarray] | None:
    """The template's mandible vertices (template frame, mm), and which lie away from its other bones
    (farther than MANDIBLE_APART_MM): bone found there can only be a mandible."""
    from stages.model.generic import load_generic

    g = load_generic()
    m = g.surfaces.get("mandible")
    if m is None:
        return None
    others = [g.surfaces[k].vertices_mm for k in ("cranium", "maxilla", "teeth_upper") if k in g.surfaces]
    apart = np.ones(len(m.vertices_mm), bool)
    if others:
        apart = cKDTree(np.concatenate(others)).query(m.vertices_mm)[0] > MANDIBLE_APART_MM
    return m.vertices_mm, apart


def _mandible_checks(model: HeadModel, frame: _Frame, fov: _Fov | None, p: CheckParams) -> list[Check]:
    jaw = _template_jaw()
    if jaw is None:
        return []
    te, apart = jaw  # the template's mandible in its own frame, and where it lies placed by the fit
    expected = frame.fit.apply(te)
    if "mandible" not in model.skull and model.skull and model.route == "ct":
        # where the template's mandible lies away from its other bones, the image has bone (a mandible left
        # in the cranium) or not (the field of view ends above the jaw)
        in_view = apart & (fov.inside(expected) if fov is not None else True)
        if in_view.sum() < MANDIBLE_MIN_IN_VIEW * apart.sum():
            return [Check("mandible found", "none", "", "skip", "the field of view holds (almost) none of the jaw")]
        bone = np.concatenate([m.vertices_mm for m in model.skull.values()])
        near = cKDTree(bone).query(expected[in_view], distance_upper_bound=MANDIBLE_BONE_NEAR_MM)[0]
        frac = float((near <= MANDIBLE_BONE_NEAR_MM).mean())
        value = f"none; bone at {100 * frac:.0f} % of the template's mandible in view"
        limit = f"a mandible when bone lies at ≥ {100 * MANDIBLE_BONE_FRACTION:.0f} % of it"
        if frac >= MANDIBLE_BONE_FRACTION:
            why = "bone lies where the mandible is: it was not separated from the cranium (it is in its surface)"
            return [Check("mandible found", value, limit, "fail", why)]
        return [Check("mandible found", value, limit, "pass", "the field of view holds no mandible")]
    if "mandible" not in model.skull:
        return []
    mand = model.skull["mandible"].vertices_mm
    t = frame.to_template(mand)
    s = frame.fit.scale
    sides = [float((t[:, 0] > RAMUS_LATERAL_MM).mean()), float((t[:, 0] < -RAMUS_LATERAL_MM).mean())]
    out = [
        Check(
            "mandible rami",
            [round(x, 3) for x in sides],
            f"≥ {RAMUS_MIN_FRACTION} of the vertices on each side",
            "pass" if min(sides) >= RAMUS_MIN_FRACTION else "fail",
            f"a mandible has a ramus on each side, beyond {RAMUS_LATERAL_MM:.0f} mm of the midline (the dental arch "
            "lies within it)",
        )
    ]
    drops = []
    for sign in (1.0, -1.0):
        mine = t[sign * t[:, 0] > RAMUS_LATERAL_MM]
        theirs = te[sign * te[:, 0] > RAMUS_LATERAL_MM]
        if len(theirs) == 0:
            continue
        top = float(theirs[:, 2].max())
        drops.append(float("inf") if len(mine) == 0 else (top - float(mine[:, 2].max())) * s)
    if drops:
        drop = max(drops)
        top_in_view = fov is None or bool(fov.inside(expected[np.argmax(te[:, 2])][None])[0])
        if not top_in_view:
            out.append(
                Check("mandible condyles", None, "", "skip", "the template's condyles are outside the field of view")
            )
        else:
            out.append(
                Check(
                    "mandible condyles",
                    round(drop, 1),
                    f"≤ {p.condyle_pass_mm} mm below the template's (fail > {p.condyle_fail_mm})",
                    _grade(drop, p.condyle_pass_mm, p.condyle_fail_mm),
                    "the mandible reaches up to its condyles in the glenoid fossae; the template's condyles, placed by "
                    "the fit of the whole head, are the second cue",
                )
            )
    return out


def _fit_checks(fit_report: dict[str, Any], p: CheckParams) -> list[Check]:
    out = []
    for part, rep in (fit_report.get("parts") or {}).items():
        d = rep.get("similarity_mean_distance_mm")
        if d is None:
            continue
        frac = rep.get("matched_fraction")
        if frac is not None and frac < 0.1:
            out.append(
                Check(
                    f"fit {part}",
                    round(float(d), 2),
                    f"≤ {p.fit_pass_mm} mm",
                    "skip",
                    f"too little of the template's {part} overlaps the patient's ({100 * frac:.0f} %)",
                )
            )
            continue
        out.append(
            Check(
                f"fit {part}",
                round(float(d), 2),
                f"≤ {p.fit_pass_mm} mm (fail > {p.fit_fail_mm})",
                _grade(float(d), p.fit_pass_mm, p.fit_fail_mm),
                f"the template's {part} after its own similarity: real anatomy differs from it by a few mm, "
                "a wrong part by much more",
            )
        )
    return out


def _pair_name(name: str) -> tuple[str, str] | None:
    for side in ("_L", "_R"):
        if name.endswith(side):
            return name[: -len(side)], side
    return None


def _midline_checks(pos: dict[str, np.ndarray], frame: _Frame, p: CheckParams) -> list[Check]:
    mid = {k: x for k, x in pos.items() if _pair_name(k) is None}
    out = []
    for group, names, fail in (
        ("upper face", [k for k in mid if k in UPPER_MIDLINE], p.midline_fail_mm),
        ("lower face", [k for k in mid if k not in UPPER_MIDLINE], None),
    ):
        if not names:
            continue
        d = np.abs(frame.msp_distance_mm(np.array([mid[k] for k in names])))
        worst = int(np.argmax(d))
        status = _grade(float(d[worst]), p.midline_pass_mm, fail)
        limit = f"≤ {p.midline_pass_mm} mm" + (f" (fail > {fail})" if fail else " (warns beyond)")
        why = (
            "midline landmarks lie on the mid-sagittal plane of the whole head's fit"
            if fail
            else "lower-face midline landmarks follow a real asymmetry of the jaw: warned, never failed"
        )
        out.append(
            Check(
                f"midline, {group}",
                {"max_mm": round(float(d[worst]), 1), "landmark": names[worst], "mean_mm": round(float(d.mean()), 1)},
                limit,
                status,
                why,
            )
        )
    pairs = []
    for k, x in pos.items():
        pn = _pair_name(k)
        if pn is None or pn[1] != "_L" or f"{pn[0]}_R" not in pos:
            continue
        tl, tr = frame.to_template(np.array([x, pos[f"{pn[0]}_R"]]))
        tr = tr * np.array([-1.0, 1.0, 1.0])
        pairs.append((pn[0], float(np.linalg.norm(tl - tr) * frame.fit.scale)))
    for group, members, fail in (
        ("cranial", [q for q in pairs if q[0] in CRANIAL_PAIRS], p.pair_fail_mm),
        ("face and jaw", [q for q in pairs if q[0] not in CRANIAL_PAIRS], None),
    ):
        if not members:
            continue
        name, d = max(members, key=lambda q: q[1])
        limit = f"≤ {p.pair_pass_mm} mm" + (f" (fail > {fail})" if fail else " (warns beyond)")
        why = (
            "a left landmark and its right partner mirrored in the mid-sagittal plane: the cranium is nearly symmetric"
            if fail
            else "the face and jaw may be truly asymmetric: warned, never failed"
        )
        out.append(
            Check(
                f"symmetry, {group}", {"max_mm": round(d, 1), "pair": name}, limit, _grade(d, p.pair_pass_mm, fail), why
            )
        )
    return out


def _positions(model: HeadModel, located: Landmarks | None) -> dict[str, np.ndarray]:
    """Each model landmark's position: where it was located (a fossa's centre is not on a surface), else its vertex."""
    pos = {k: np.asarray(v.position_mm, float) for k, v in model.landmarks.items()}
    if located is not None:
        pos.update({p.name: np.asarray(p.position_mm, float) for p in located.points if p.name in pos})
    return pos


def _tissue_checks(pos: dict[str, np.ndarray], volume: Volume, labels: LabelMap | None, p: CheckParams) -> list[Check]:
    bone_hu = float((labels.min_hu or {}).get("bone", 226)) if labels is not None else 226.0
    fov = _Fov(volume.image)
    radius = max(p.probe_mm, float(max(volume.image.GetSpacing())))
    off_bone, in_air, off_skin, probed, n_soft = [], [], [], 0, 0
    for name, x in pos.items():
        rule = RULES.get(name)
        if rule is None:
            continue
        hu = _probe(volume, fov, x, radius)
        if hu is None:
            continue
        probed += 1
        lo, hi = hu
        if name in FOSSA_CENTRES:
            if hi < AIR_HU:
                in_air.append(f"{name} ({hi:.0f} HU)")
        elif rule.part == "skin":
            if not (lo < SKIN_LEVEL_HU < hi):
                off_skin.append(name)
            n_soft += 1
        elif hi < bone_hu:
            (in_air if hi < AIR_HU else off_bone).append(f"{name} ({hi:.0f} HU)")
    if not probed:
        return []
    out = [
        Check(
            "landmarks on bone",
            {"in air": in_air, "off bone": off_bone},
            f"bone (≥ {bone_hu:.0f} HU) within {p.probe_mm} mm; sella not in air",
            "fail" if in_air else ("warn" if off_bone else "pass"),
            "a bony landmark is on bone; one in air (sella in a sinus, a molar point outside the teeth) is on the "
            "wrong feature",
        ),
        Check(
            "landmarks on skin",
            off_skin,
            f"voxels on both sides of the skin's level ({SKIN_LEVEL_HU} HU) within {p.probe_mm} mm; fail when "
            f"more than {100 * SKIN_OFF_FAIL_FRACTION:.0f} % are not",
            "pass"
            if not off_skin
            else ("fail" if len(off_skin) >= max(SKIN_MIN_OFF, SKIN_OFF_FAIL_FRACTION * n_soft) else "warn"),
            "a soft-tissue landmark lies on the skin; many off it mean a skin surface that is not the skin's "
            "(cut into the face, or drawn around an object)",
        ),
    ]
    return out


def run_checks(
    model: HeadModel,
    params: CheckParams,
    fit_report: dict[str, Any] | None = None,
    volume: Volume | None = None,
    labels: LabelMap | None = None,
    located: Landmarks | None = None,
) -> list[Check]:
    """Every check that the model and the data at hand allow (module docstring).

    Parameters
    ----------
    model : HeadModel
        The assembled model (LPS mm).
    params : CheckParams
        The limits.
    fit_report : dict, optional
        The template fit's report (``report.fit``): its global similarity gives the head frame and
        the template's parts; without it only the pieces are checked.
    volume : Volume, optional
        The CT (HU), for the tissue under each landmark.
    labels : LabelMap, optional
        The CT's labels: the field of view and the bone threshold.
    located : Landmarks, optional
        The landmarks where they were located (before they were snapped to vertices), LPS mm.

    Returns
    -------
    list of Check
    """
    fov_img = labels.image if labels is not None else (volume.image if volume is not None else None)
    fov = _Fov(fov_img) if fov_img is not None else None
    checks = _piece_checks(model, fov) + _soft_tissue_check(model, fov)
    if fit_report is None or "global" not in fit_report:
        return checks
    frame = _Frame(Similarity.from_dict(fit_report["global"]))
    checks.append(_scale_check(frame.fit, params))
    checks += _cranial_checks(model, frame, fov)
    checks += _mandible_checks(model, frame, fov, params)
    checks += _fit_checks(fit_report, params)
    if model.landmarks:
        pos = _positions(model, located)
        checks += _midline_checks(pos, frame, params)
        if volume is not None:
            checks += _tissue_checks(pos, volume, labels, params)
    return checks


@stage(
    name="check_model",
    version="8",
    params=CheckParams,
    consumes={
        "model": "head_model",
        "fit_report": "report.fit?",
        "volume": "ct_volume?",
        "labels": "labels?",
        "located": "landmarks?",
    },
    produces=("report.qc",),
)
def check_model(
    model: HeadModel,
    params: CheckParams,
    fit_report: dict[str, Any] | None = None,
    volume: Volume | None = None,
    labels: LabelMap | None = None,
    located: Landmarks | None = None,
) -> dict[str, Any]:
    """Check the model against adult anatomy, its own symmetry and the image (module docstring).

    Parameters
    ----------
    model : HeadModel
        The assembled model (``head_model``).
    params : CheckParams
        The checks' limits.
    fit_report : dict, optional
        The template fit's report (``report.fit``).
    volume : Volume, optional
        The CT (``ct_volume``), CT route only.
    labels : LabelMap, optional
        The CT's labels (``labels``), CT route only.
    located : Landmarks, optional
        The located landmarks (``landmarks``), before snapping.

    Returns
    -------
    dict
        ``status`` (``pass``, ``warn`` or ``fail``), ``accuracy_class`` (the route's, lowered one step
        per failed check), ``route_accuracy_class`` and ``checks``: each check's ``name``, ``value``,
        ``limit``, ``status`` and ``why``.

    Examples
    --------
    >>> from stages.model.qc import check_model
    >>> qc = check_model(model, fit_report=fit_report)  # doctest: +SKIP
    >>> qc["status"], [c["name"] for c in qc["checks"]][:2]  # doctest: +SKIP
    ('pass', ['skin pieces', 'mandible pieces'])
    """
    checks = run_checks(model, params, fit_report, volume, labels, located) if params.enabled else []
    n_failed = sum(c.status == "fail" for c in checks)
    qc = {
        "status": qc_status(checks),
        "accuracy_class": lowered_class(model.accuracy_class, n_failed),
        "route_accuracy_class": model.accuracy_class,
        "checks": [c.to_dict() for c in checks],
    }
    for c in checks:
        if c.status in ("warn", "fail"):
            (log.error if c.status == "fail" else log.warning)(
                "QC %s: %s = %s (limit %s): %s", c.status.upper(), c.name, c.value, c.limit, c.why
            )
    return qc

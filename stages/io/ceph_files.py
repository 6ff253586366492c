"""Read cephalograms, their 2D landmark files and their geometry (the paper's X-ray route).

Images: DICOM (pixels and only the geometry tags: ImagerPixelSpacing,
PixelSpacing, DistanceSourceToDetector, DistanceSourceToPatient; never a
patient identifier), 16-bit PNG or TIFF.

Landmark files (:func:`read_image_points`), by content:

* **ISBI 2015 challenge** text (``.txt``): one ``x,y`` pixel pair per line,
  the 19 lateral landmarks in the challenge's order (1 sella ... 19
  articulare); further lines (the challenge's files may carry more) ignored
  with a note.
* **labelme** JSON: ``shapes`` with ``label`` and ``points``; a ``point``
  shape per landmark, labelled by our name (``S``, ``Pog'``), the ISBI
  number (``1``..``19``) or the ISBI name (``sella``, ``soft tissue
  pogonion``); ``linestrip``/``polygon`` shapes are contours (polylines) kept
  by label.
* **CSV** ``name,x_px,y_px`` (header required; names as for labelme), and
  rows ``contour:<label>,x,y`` append to a polyline.
* the phantom's sidecar JSON (``landmarks_px``; ``contours_px``).

Unknown names are listed (and ignored); which of the ISBI 19 are missing is
listed too. Pixels are (column, row) from the top-left pixel's centre.
"""

from __future__ import annotations

import csv
import json
import logging
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.data import Cephalogram, ImagePoints, InputPath
from pipeline.errors import InputError
from pipeline.stage import Params, stage
from stages.ceph.geometry import DEFAULT_SOURCE_FILM_MM, DEFAULT_SOURCE_MIDSAGITTAL_MM, CephView, standard_view
from stages.model.landmarks import ISBI_LATERAL, RULES

__all__ = ["ISBI_NAMES", "ImageFile", "PointFile", "read_geometry_sidecar", "read_image_points", "read_radiograph"]

log = logging.getLogger("headmodel.stages.io.ceph")

# The ISBI 2015 challenge's landmark names (Wang et al. 2016, Table 1), by number.
ISBI_NAMES = {
    1: "sella",
    2: "nasion",
    3: "orbitale",
    4: "porion",
    5: "subspinale",
    6: "supramentale",
    7: "pogonion",
    8: "menton",
    9: "gnathion",
    10: "gonion",
    11: "lower incisal incision",
    12: "upper incisal incision",
    13: "upper lip",
    14: "lower lip",
    15: "subnasale",
    16: "soft tissue pogonion",
    17: "posterior nasal spine",
    18: "anterior nasal spine",
    19: "articulare",
}
_BY_LOWER = {n.lower(): n for n in RULES}
_BY_LOWER.update({name: ISBI_LATERAL[i] for i, name in ISBI_NAMES.items()})
_BY_LOWER.update({"a point": "A", "b point": "B", "point a": "A", "point b": "B"})


def vocabulary_name(label: str) -> str | None:
    """Our landmark name for a label (our name, ISBI number or ISBI name), or None.

    ISBI numbers may carry a letter prefix (``l1``, ``L1``, ``p1``: labelme annotations of the ISBI
    order); ISBI names and a few aliases (``point A``) match ignoring case, ``_`` and ``-``.

    Parameters
    ----------
    label : str
        A label from a landmark file.

    Returns
    -------
    str or None
        The vocabulary name, or None for a label we do not know.

    Examples
    --------
    >>> vocabulary_name("1"), vocabulary_name("l1"), vocabulary_name("Soft tissue pogonion"), vocabulary_name("ear")
    ('S', 'S', "Pog'", None)
    """
    s = label.strip()
    if s in RULES:
        return s
    # the ISBI number, bare or after a letter prefix as annotation tools write it (l1, L1, p1, lm12)
    m = re.fullmatch(r"[A-Za-z]{0,3}(\d+)", s)
    if m and int(m.group(1)) in ISBI_LATERAL:
        return ISBI_LATERAL[int(m.group(1))]
    return _BY_LOWER.get(s.lower().replace("_", " ").replace("-", " ")) or _BY_LOWER.get(s.lower())


@dataclass
class ImageFile:
    """A radiograph's pixels (rows, cols) and what its header says about geometry."""

    image: np.ndarray
    pixel_spacing_mm: tuple[float, float] | None = None  # (column, row) at the film
    spacing_source: str = ""
    source_film_mm: float | None = None
    source_patient_mm: float | None = None


@dataclass
class PointFile:
    """What a landmark file gave: points (vocabulary names), contours, and what it could not use."""

    points_px: dict[str, tuple[float, float]]
    contours_px: dict[str, np.ndarray] = field(default_factory=dict)
    unknown: list[str] = field(default_factory=list)
    format: str = ""
    geometry: dict[str, Any] | None = None


def _dicom_float(ds: Any, tag: str) -> list[float] | None:
    v = getattr(ds, tag, None)
    if v is None:
        return None
    try:  # a multi-valued tag iterates, a single value does not
        return [float(x) for x in (v if hasattr(v, "__iter__") and not isinstance(v, str) else [v])]
    except (TypeError, ValueError):
        return None


def read_radiograph(path: str | Path) -> ImageFile:
    """Pixels and header geometry of a cephalogram (DICOM, PNG, TIFF).

    A DICOM file (by suffix or its ``DICM`` preamble) is read with its rescale applied and MONOCHROME1
    inverted, and only its geometry tags (ImagerPixelSpacing, else PixelSpacing;
    DistanceSourceToDetector, DistanceSourceToPatient); grey stored as RGB is taken as grey.

    Parameters
    ----------
    path : str or pathlib.Path
        The cephalogram file.

    Returns
    -------
    ImageFile
        The image (rows, cols) (DICOM: float32 after a rescale, else its stored type; PNG/TIFF as
        stored), the pixel spacing (column, row) mm and its source when the header gives it, and the
        header's source-film and source-patient distances (mm) or None.

    Raises
    ------
    InputError
        The file is missing, not an image, truncated, in colour, or not a single 2D image of at
        least 16 px (the file named).

    Examples
    --------
    >>> img = read_radiograph("data/s01/lateral.dcm")  # doctest: +SKIP
    >>> img.image.shape, img.pixel_spacing_mm  # doctest: +SKIP
    ((2400, 1935), (0.1, 0.1))
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "the cephalogram file does not exist.", "Check inputs.cephalograms.")
    head = p.read_bytes()[:132]
    if p.suffix.lower() in (".dcm", ".dicom") or head[128:132] == b"DICM":
        return _read_dicom(p)
    try:
        from PIL import Image

        with Image.open(p) as im:
            im.load()
            arr = np.asarray(im)
    except (OSError, ValueError, SyntaxError) as exc:
        raise InputError(
            p, f"cannot be read as an image ({exc}).", "Give a DICOM, 16-bit PNG or TIFF cephalogram."
        ) from None
    if arr.ndim == 3:
        if arr.shape[2] in (3, 4) and np.ptp(arr[..., :3].astype(float), axis=2).max() == 0:
            arr = arr[..., 0]  # grey stored as RGB
        else:
            raise InputError(p, f"is a colour image {arr.shape}; a radiograph is grey.", "Export it as greyscale.")
    if arr.ndim != 2 or min(arr.shape) < 16:
        raise InputError(p, f"has shape {arr.shape}, not a 2D radiograph.", "Give the cephalogram image itself.")
    return ImageFile(np.ascontiguousarray(arr))


def _read_dicom(p: Path) -> ImageFile:
    import pydicom

    try:
        ds = pydicom.dcmread(p)
        arr = ds.pixel_array
    except Exception as exc:  # pydicom raises many types for broken files
        raise InputError(
            p, f"is not a readable DICOM image ({type(exc).__name__}: {exc}).", "Export the cephalogram again."
        ) from None
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2:
        raise InputError(p, f"holds pixel data of shape {arr.shape}, not one radiograph.", "Give a single image.")
    slope = float(getattr(ds, "RescaleSlope", 1.0) or 1.0)
    icept = float(getattr(ds, "RescaleIntercept", 0.0) or 0.0)
    img = arr.astype(np.float32) * slope + icept if (slope, icept) != (1.0, 0.0) else arr
    if str(getattr(ds, "PhotometricInterpretation", "")).upper() == "MONOCHROME1":  # bright = air: invert
        img = img.max() - img
    out = ImageFile(np.ascontiguousarray(img))
    for tag, src in (("ImagerPixelSpacing", "DICOM ImagerPixelSpacing (film plane)"), ("PixelSpacing", "")):
        v = _dicom_float(ds, tag)
        if v and len(v) == 2 and min(v) > 0:
            out.pixel_spacing_mm = (v[1], v[0])  # DICOM gives (row, column) spacing
            out.spacing_source = src or "DICOM PixelSpacing (may be calibrated at the patient, not the film)"
            break
    sd = _dicom_float(ds, "DistanceSourceToDetector")
    sp = _dicom_float(ds, "DistanceSourceToPatient")
    out.source_film_mm = sd[0] if sd else None
    out.source_patient_mm = sp[0] if sp else None
    return out


def _add(points: dict, unknown: list, label: str, xy: Any, p: Path, names: Callable[[str], str | None]) -> None:
    name = names(label)
    if name is None:
        unknown.append(label)
        return
    try:
        x, y = (float(a) for a in xy)
    except (TypeError, ValueError):
        raise InputError(p, f"landmark '{label}' has no valid x, y pixel pair ({xy!r}).", "Fix the file.") from None
    if not (np.isfinite(x) and np.isfinite(y)):
        raise InputError(p, f"landmark '{label}' is not finite.", "Fix the file.")
    if name in points:
        x0, y0 = points[name]
        raise InputError(
            p,
            f"landmark {name} is given twice (label '{label}'): at ({x0:.1f}, {y0:.1f}) px and at ({x:.1f}, {y:.1f}) "
            "px; which one is meant cannot be told.",
            "Keep one of the two points (in labelme, delete the other) and run again.",
        )
    points[name] = (x, y)


def read_image_points(
    path: str | Path,
    names: Callable[[str], str | None] | None = None,
    *,
    run_key: str = "inputs.cephalograms.*_landmarks",
    formats_fix: str | None = None,
) -> PointFile:
    """2D landmarks (and contours) from an ISBI txt, labelme JSON, CSV or our sidecar JSON.

    The format is found from the content (module docstring). Unknown labels are a warning and are
    listed in the result; for a CSV, rows ``contour:<label>,x,y`` append to a polyline.

    Parameters
    ----------
    path : str or pathlib.Path
        The landmark file.
    names : callable (str) -> str or None, optional
        Maps a label to our name or None (unknown); default: the landmark vocabulary with ISBI numbers
        and names (:func:`vocabulary_name`).
    run_key : str, optional
        The run-file key that named the file, for the errors; default a cephalogram's.
    formats_fix : str, optional
        The formats the caller accepts, for the errors; default a cephalogram's.

    Returns
    -------
    PointFile
        ``points_px``: name -> (column, row) px from the top-left pixel's centre; ``contours_px``:
        label -> (K, 2) float64 px; ``unknown`` labels; ``format``; ``geometry`` (a sidecar's, else None).

    Raises
    ------
    InputError
        The file is missing, malformed (JSON, CSV header, a row too short, a point that is not a finite
        x, y pair) or holds no landmark (the file named).

    Examples
    --------
    >>> pf = read_image_points("data/s01/lateral.txt")  # doctest: +SKIP
    >>> pf.format, pf.points_px["S"]  # doctest: +SKIP
    ('ISBI 2015', (835.0, 996.0))
    """
    p = Path(path)
    names = names or vocabulary_name
    fix = formats_fix or _FORMATS_FIX
    if not p.is_file():
        raise InputError(p, "the landmark file does not exist.", f"Check {run_key}.")
    text = p.read_text(errors="replace")
    points: dict[str, tuple[float, float]] = {}
    contours: dict[str, list[tuple[float, float]]] = {}
    unknown: list[str] = []
    geometry = None
    if p.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except ValueError as exc:
            raise InputError(p, f"is not valid JSON ({exc}).", "Fix or re-export the landmark file.") from None
        if isinstance(doc, dict) and "shapes" in doc:
            fmt = "labelme"
            for s in doc["shapes"]:
                label, pts = str(s.get("label", "")), s.get("points") or []
                kind = s.get("shape_type", "point")
                if kind == "point" and len(pts) == 1:
                    _add(points, unknown, label, pts[0], p, names)
                elif kind in ("linestrip", "polygon", "line") and len(pts) >= 2:
                    contours[label] = [tuple(map(float, q)) for q in pts]  # type: ignore[misc]
                else:
                    unknown.append(f"{label} ({kind})")
        elif isinstance(doc, dict) and ("landmarks_px" in doc or "points_px" in doc):
            fmt = "headmodel sidecar"
            for label, xy in (doc.get("landmarks_px") or doc["points_px"]).items():
                _add(points, unknown, label, xy, p, names)
            for label, pl in (doc.get("contours_px") or {}).items():
                contours[label] = [tuple(map(float, q)) for q in pl]  # type: ignore[misc]
            geometry = doc.get("geometry")
        else:
            raise InputError(p, "is JSON but neither labelme (shapes) nor a headmodel sidecar (landmarks_px).", fix)
    elif _looks_isbi(text):
        fmt = "ISBI 2015"
        rows = [ln.strip() for ln in text.splitlines() if ln.strip()]
        for i, ln in enumerate(rows[:19], 1):
            _add(points, unknown, str(i), ln.replace(" ", "").split(","), p, names)
        if len(rows) > 19:
            log.info("%s: %d lines after the 19 ISBI landmarks ignored", p.name, len(rows) - 19)
    else:
        fmt = "CSV"
        try:
            rows = list(csv.reader(text.splitlines()))
        except csv.Error as exc:
            raise InputError(p, f"is not a CSV file ({exc}).", fix) from None
        header = [h.strip().lower() for h in rows[0]] if rows else []
        if header[:1] != ["name"] or len(header) < 3:
            raise InputError(p, f"has header {rows[0] if rows else '(empty)'}, not name,x_px,y_px.", fix)
        for r in rows[1:]:
            if not r or not r[0].strip():
                continue
            if len(r) < 3:
                raise InputError(p, f"row {r} has fewer than 3 columns.", fix)
            if r[0].startswith("contour:"):
                try:
                    xy = (float(r[1]), float(r[2]))
                except ValueError:
                    raise InputError(p, f"contour row {r} has a coordinate that is not a number.", fix) from None
                contours.setdefault(r[0][len("contour:") :], []).append(xy)
            else:
                _add(points, unknown, r[0], r[1:3], p, names)
    if not points:
        raise InputError(p, f"holds no landmark we know ({fmt}; unknown: {unknown[:5]}).", fix)
    if unknown:
        log.warning("%s: labels not in the landmark vocabulary, ignored: %s", p.name, ", ".join(unknown))
    return PointFile(points, {k: np.asarray(v, float) for k, v in contours.items()}, unknown, fmt, geometry)


_FORMATS_FIX = (
    "Use an ISBI 2015 text file (19 'x,y' lines), labelme JSON (a point shape per landmark) "
    "or a CSV with header name,x_px,y_px; label the points by our names (S, N, Or, Po, ANS, A, B, Pog, "
    "Me, Gn, Go, UIT, LIT, Sn, Ls, Li, Pog', ...: docs/model.md), by ISBI number 1-19 (bare or with a "
    "letter prefix: 1, l1, L1, p1) or by ISBI name (sella, nasion, orbitale, porion, ...)."
)


def _looks_isbi(text: str) -> bool:
    rows = [ln.strip() for ln in text.splitlines() if ln.strip()]
    pair = re.compile(r"^-?\d+(\.\d+)?\s*,\s*-?\d+(\.\d+)?$")
    return len(rows) >= 19 and all(pair.match(r) for r in rows[:19])


def read_geometry_sidecar(path: str | Path) -> dict[str, Any]:
    """Read a cephalogram's geometry sidecar.

    The sidecar is ours (``pixel_mm``, ``source_midsagittal_mm``, ``source_film_mm``, ``ear_rod_px``,
    or a full ``source_mm``/``film_point_mm``/axes view) or the phantom's ``geometry`` block.

    Parameters
    ----------
    path : str or pathlib.Path
        The sidecar JSON.

    Returns
    -------
    dict
        The geometry, with the phantom's axis names normalised (:func:`normalise_geometry`).

    Raises
    ------
    InputError
        The file is missing, not valid JSON or not a JSON object.

    Examples
    --------
    >>> read_geometry_sidecar("data/s01/lateral_geometry.json")  # doctest: +SKIP
    {'pixel_mm': [0.1, 0.1], 'source_midsagittal_mm': 1524.0, 'source_film_mm': 1674.0}
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "the geometry sidecar does not exist.", "Check inputs.cephalograms.*_geometry.")
    try:
        doc = json.loads(p.read_text())
    except ValueError as exc:
        raise InputError(p, f"is not valid JSON ({exc}).", "Fix the sidecar.") from None
    if not isinstance(doc, dict):
        raise InputError(p, "is not a JSON object.", "Fix the sidecar.")
    return normalise_geometry(doc.get("geometry", doc))


def normalise_geometry(g: dict[str, Any]) -> dict[str, Any]:
    """Map the phantom's sidecar keys onto :class:`stages.ceph.geometry.CephView` keys.

    Parameters
    ----------
    g : dict
        A geometry sidecar's content.

    Returns
    -------
    dict
        A copy with ``film_u_axis``/``film_v_axis`` also as ``u``/``v`` and a scalar ``pixel_mm`` as
        a pair.

    Examples
    --------
    >>> normalise_geometry({"pixel_mm": 0.1})
    {'pixel_mm': [0.1, 0.1]}
    """
    out = dict(g)
    if "film_u_axis" in g:
        out["u"], out["v"] = g["film_u_axis"], g["film_v_axis"]
    if isinstance(out.get("pixel_mm"), int | float):
        out["pixel_mm"] = [float(out["pixel_mm"])] * 2
    return out


# ------------------------------------------------------------------------------------ stages


class Ruler(BaseModel):
    """Two pixel points of a ruler visible on the image and their distance."""

    model_config = ConfigDict(extra="forbid")

    p1_px: tuple[float, float]
    p2_px: tuple[float, float]
    distance_mm: float = Field(gt=0)
    plane: str = Field(
        "midsagittal",
        pattern="^(midsagittal|film)$",
        description="Where the ruler is: at the mid-sagittal plane (the nasal positioner's scale, magnified "
        "like the midline) or on the film.",
    )


class ReadCephParams(Params):
    """Cephalostat geometry where the image, its header and its sidecar do not give it."""

    source_midsagittal_mm: float = Field(
        DEFAULT_SOURCE_MIDSAGITTAL_MM, gt=100, description="L1: source to mid-sagittal plane (standard 5 ft)."
    )
    source_film_mm: float = Field(DEFAULT_SOURCE_FILM_MM, gt=100, description="L2: source to film.")
    lateral_pixel_mm: float | None = Field(None, gt=0, description="Lateral pixel spacing at the film (override).")
    pa_pixel_mm: float | None = Field(None, gt=0, description="PA pixel spacing at the film (override).")
    lateral_ruler: Ruler | None = Field(None, description="A ruler on the lateral image giving its pixel spacing.")
    pa_ruler: Ruler | None = Field(None, description="A ruler on the PA image giving its pixel spacing.")
    lateral_ear_rod_px: tuple[float, float] | None = Field(
        None, description="Where the ear rods (central ray) are on the lateral image; default: the marked porions."
    )
    pa_ear_rod_px: tuple[float, float] | None = Field(
        None, description="Where the central ray (mid ear rods) is on the PA image; default: mid-porions."
    )


def _spacing(
    view: str, img: ImageFile, side: dict[str, Any], params: ReadCephParams, L1: float, L2: float, path: Path
) -> tuple[tuple[float, float], str]:
    override = params.lateral_pixel_mm if view == "lateral" else params.pa_pixel_mm
    ruler = params.lateral_ruler if view == "lateral" else params.pa_ruler
    if override is not None:
        return (override, override), f"stages.read_cephalograms.{view}_pixel_mm"
    if "pixel_mm" in side:
        s = side["pixel_mm"]
        return (float(s[0]), float(s[1])), "geometry sidecar"
    if img.pixel_spacing_mm is not None:
        return img.pixel_spacing_mm, img.spacing_source
    if ruler is not None:
        px = float(np.hypot(*np.subtract(ruler.p2_px, ruler.p1_px)))
        if px <= 0:
            raise InputError(path, f"the {view} ruler's two points coincide.", "Give two distinct ruler points.")
        mm = ruler.distance_mm * (L2 / L1 if ruler.plane == "midsagittal" else 1.0)  # its image at the film
        return (mm / px, mm / px), f"ruler ({ruler.distance_mm} mm at the {ruler.plane} plane)"
    raise InputError(
        path,
        f"the {view} cephalogram's pixel spacing is unknown (no DICOM ImagerPixelSpacing, no sidecar).",
        f"Give inputs.cephalograms.{view}_geometry with pixel_mm, stages.read_cephalograms.{view}_pixel_mm, "
        f"or a ruler (stages.read_cephalograms.{view}_ruler).",
    )


def _ear_rods(view: str, pts: dict[str, tuple[float, float]], explicit: Any, side: dict, shape: tuple) -> tuple:
    if explicit is not None:
        return tuple(explicit), "parameter"
    if "ear_rod_px" in side:
        return tuple(side["ear_rod_px"]), "geometry sidecar"
    po = [pts[n] for n in ("Po_L", "Po_R") if n in pts]
    if po and (view == "lateral" or len(po) == 2):
        return tuple(np.mean(po, axis=0)), "marked porion(s)"
    log.warning("%s cephalogram: ear rods not located; the central ray is taken at the image centre", view)
    return ((shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0), "image centre (assumed)"


def load_cephalogram(
    image: InputPath,
    view: str,
    landmarks: InputPath,
    geometry: InputPath | None,
    params: ReadCephParams,
) -> Cephalogram:
    """One view: pixels, 2D landmarks and contours, and the projection geometry.

    A sidecar with a full projection (source, film point, axes, pixel spacing, principal point) is
    used as it is; otherwise a standard cephalostat is set up from L1 and L2 (sidecar, DICOM header or
    parameters), the pixel spacing (parameter, sidecar, DICOM header or ruler, in that order) and the
    ear rods (parameter, sidecar, marked porions or, with a warning, the image centre); the lateral
    face direction follows S and N.

    Parameters
    ----------
    image : InputPath
        The radiograph.
    view : {'lateral', 'pa'}
        The view.
    landmarks : InputPath
        Its 2D landmark file.
    geometry : InputPath or None
        Its geometry sidecar; without it, a geometry the landmark file carries (phantom sidecar).
    params : ReadCephParams
        Default distances, overrides and rulers.

    Returns
    -------
    Cephalogram
        The image, the view, pixel spacing (mm), L1 and L2 (mm), the landmarks (px), the geometry
        (:class:`~stages.ceph.geometry.CephView` as a dict), contours (px) and provenance.

    Raises
    ------
    InputError
        A file cannot be read, landmarks lie outside the image, L2 is not beyond L1, or the pixel
        spacing is unknown.
    """
    img = read_radiograph(image.path)
    pf = read_image_points(landmarks.path)
    side = read_geometry_sidecar(geometry.path) if geometry is not None else normalise_geometry(pf.geometry or {})
    # the file by its role, not its name: files are named after patients as folders are
    prov = {"landmarks": f"inputs.cephalograms.{view}_landmarks ({pf.format})"}
    if view == "lateral":  # the ISBI 19 are the lateral cephalogram's standard set: say which are absent
        absent = [ISBI_LATERAL[i] for i in sorted(ISBI_LATERAL) if ISBI_LATERAL[i] not in pf.points_px]
        if absent:
            prov["missing_isbi_landmarks"] = ", ".join(absent)
            log.warning("%s: ISBI landmarks not marked (their 3D positions come from the template): %s",
                        landmarks.path.name, ", ".join(absent))  # fmt: skip
    if pf.unknown:
        prov["unknown_labels"] = ", ".join(pf.unknown)
    rows, cols = img.image.shape[:2]
    outside = [n for n, (c, r) in pf.points_px.items() if not (-0.5 <= c <= cols - 0.5 and -0.5 <= r <= rows - 0.5)]
    if outside:
        raise InputError(
            landmarks.path,
            f"landmarks {', '.join(outside)} lie outside the {cols} x {rows} image {image.path.name}.",
            "Check that the landmark file belongs to this image (pixels are column, row).",
        )
    if all(k in side for k in ("source_mm", "film_point_mm", "u", "v", "pixel_mm", "center_px")):
        cv = CephView.from_dict({**side, "view": view})
        prov["geometry"] = "geometry sidecar (full projection)"
        L1 = float(abs(cv.source_mm[0] if view == "lateral" else cv.source_mm[1]))
        L2 = cv.source_film_mm
    else:
        L1 = float(side.get("source_midsagittal_mm", img.source_patient_mm or params.source_midsagittal_mm))
        L2 = float(side.get("source_film_mm", img.source_film_mm or params.source_film_mm))
        if L2 <= L1:
            raise InputError(
                geometry.path if geometry else image.path,
                f"source-film distance {L2} mm is not beyond the source-mid-sagittal distance {L1} mm.",
                "Check source_film_mm (L2) and source_midsagittal_mm (L1).",
            )
        spacing, prov["pixel_spacing"] = _spacing(view, img, side, params, L1, L2, image.path)
        explicit = params.lateral_ear_rod_px if view == "lateral" else params.pa_ear_rod_px
        ear, prov["ear_rods"] = _ear_rods(view, pf.points_px, explicit, side, img.image.shape)
        face = "right"
        if view == "lateral" and "S" in pf.points_px and "N" in pf.points_px:
            face = "right" if pf.points_px["N"][0] > pf.points_px["S"][0] else "left"
        cv = standard_view(view, spacing, ear, L1, L2, face_toward=face)  # type: ignore[arg-type]
        prov["geometry"] = f"standard cephalostat (L1 {L1:g} mm, L2 {L2:g} mm), face toward the {face}"
    return Cephalogram(
        img.image,
        view,
        tuple(cv.pixel_mm),  # type: ignore[arg-type]
        L1,
        L2,
        ImagePoints(dict(pf.points_px), tuple(cv.pixel_mm)),  # type: ignore[arg-type]
        cv.to_dict(),
        dict(pf.contours_px),
        prov,
    )


@stage(
    name="read_cephalograms",
    version="2",
    params=ReadCephParams,
    consumes={
        "lateral": "input.ceph_lateral",
        "lateral_landmarks": "input.ceph_lateral_landmarks",
        "lateral_geometry": "input.ceph_lateral_geometry?",
        "pa": "input.ceph_pa?",
        "pa_landmarks": "input.ceph_pa_landmarks?",
        "pa_geometry": "input.ceph_pa_geometry?",
    },
    produces=("cephalograms",),
)
def read_cephalograms(
    lateral: InputPath,
    lateral_landmarks: InputPath,
    params: ReadCephParams,
    lateral_geometry: InputPath | None = None,
    pa: InputPath | None = None,
    pa_landmarks: InputPath | None = None,
    pa_geometry: InputPath | None = None,
) -> dict[str, Cephalogram]:
    """Read the lateral (and PA) cephalograms with their 2D landmarks and geometry (view -> Cephalogram).

    Parameters
    ----------
    lateral : InputPath
        The lateral cephalogram (``input.ceph_lateral``).
    lateral_landmarks : InputPath
        Its 2D landmarks (``input.ceph_lateral_landmarks``).
    params : ReadCephParams
        Cephalostat distances (L1, L2; mm), pixel-spacing overrides, rulers and ear-rod positions.
    lateral_geometry : InputPath, optional
        The lateral view's geometry sidecar.
    pa : InputPath, optional
        The PA cephalogram.
    pa_landmarks : InputPath, optional
        Its 2D landmarks (required with ``pa``).
    pa_geometry : InputPath, optional
        The PA view's geometry sidecar.

    Returns
    -------
    dict of str to Cephalogram
        ``lateral`` and, when given, ``pa`` (see :func:`load_cephalogram`).

    Raises
    ------
    InputError
        A PA image without its landmarks, or a view that cannot be read (:func:`load_cephalogram`).

    Examples
    --------
    >>> from pipeline.data import InputPath
    >>> from stages.io.ceph_files import read_cephalograms
    >>> cephs = read_cephalograms(InputPath(Path("data/lateral.dcm"), "ceph_lateral"),
    ...                           InputPath(Path("data/lateral.txt"), "ceph_lateral_landmarks"),
    ...                           lateral_pixel_mm=0.1)  # doctest: +SKIP
    >>> cephs["lateral"].provenance["geometry"]  # doctest: +SKIP
    'standard cephalostat (L1 1524 mm, L2 1674 mm), face toward the right'
    """
    out = {"lateral": load_cephalogram(lateral, "lateral", lateral_landmarks, lateral_geometry, params)}
    if pa is not None:
        if pa_landmarks is None:
            raise InputError(
                pa.path, "a PA cephalogram is given without its landmarks.", "Add inputs.cephalograms.pa_landmarks."
            )
        out["pa"] = load_cephalogram(pa, "pa", pa_landmarks, pa_geometry, params)
    for v, c in out.items():
        log.info("%s cephalogram: %d landmarks, %s", v, len(c.points.points_px if c.points else {}), c.provenance)
    return out
